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

/// Whether training skips the idle tails, the frames after the scripted expert's plan has ended
/// where it stays put (`mact train` and `mact reproduce`; DAgger's retraining inherits it).
#[derive(clap::Args)]
pub struct IdleTailArgs {
    /// Train on every frame, idle tails included: the recipe of the tables made before trimming
    /// became the default (a probe still at the start of a contour loop looks like one at its end).
    #[arg(long)]
    keep_idle: bool,
    /// Train on no frame of an idle tail: the default (kept so that older command lines run).
    #[arg(long, conflicts_with = "keep_idle")]
    trim_idle: bool,
}

impl IdleTailArgs {
    /// Whether the idle tails are trimmed.
    pub fn trim(&self) -> bool {
        self.trim_idle || !self.keep_idle
    }
}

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
