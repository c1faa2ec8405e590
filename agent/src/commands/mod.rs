//! One module per `mact` command: its flags and what it runs. Flags mean one thing across
//! commands (and agree with `tissue-scan` and the Python package): `--image-size` is the side
//! the environment renders, `--input-size` the side the network sees, `--max-episode-steps`
//! steps per episode, `--max-steps` optimizer steps, `--servers` the servers to use.

pub mod bench;
pub mod collect;
pub mod dagger;
pub mod dataset;
pub mod eval;
pub mod reproduce;
pub mod train;

/// What every command returns.
pub type Result = std::result::Result<(), Box<dyn std::error::Error>>;

/// Which task, on which tissue (`mact collect` and `mact eval`).
#[derive(clap::Args)]
pub struct TaskArgs {
    /// contour or raster (the default, as in `tissue-scan` and the Python package: contour).
    #[arg(long, default_value = "contour")]
    pub task: String,
    /// Tissue name or "all".
    #[arg(long, default_value = "liver")]
    pub tissue: String,
    /// Shift the tissue once per episode.
    #[arg(long)]
    pub dynamic: bool,
}
