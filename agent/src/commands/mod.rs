//! One module per `mact` command: its flags and what it runs. Flags mean one thing across
//! commands (and agree with `tissue-scan` and the Python package; `docs/commands.md` lists them
//! all): `--image-size` is the side the environment renders, `--input-size` the side the
//! network sees, `--seed` the first episode's seed (`--train-seed` the trainer's random seed),
//! `--max-episode-steps` steps per episode, `--max-steps` optimizer steps in total,
//! `--train-steps` / `--retrain-steps` optimizer steps measured / per DAgger round, `--workers`
//! data-parallel training workers, `--sessions` parallel environment sessions, `--servers` the
//! servers to use, `--val-*` the validation rollouts and `--execution` how a network's chunks
//! are executed wherever it is rolled out (default `chunk`). Hidden aliases keep the spellings
//! of archived command lines in `docs/results/` working.

use mact::eval::policy::{Execution, ExecutionMode};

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
    #[arg(long, hide = true, conflicts_with = "keep_idle")]
    trim_idle: bool,
}

impl IdleTailArgs {
    /// Whether the idle tails are trimmed.
    pub fn trim(&self) -> bool {
        self.trim_idle || !self.keep_idle
    }
}

/// How a network's chunks are executed when it is rolled out (`mact eval`, `mact dagger` and
/// the validation rollouts of `mact train`): one default everywhere.
#[derive(clap::Args)]
pub struct ExecutionArgs {
    /// first (the newest chunk's first action, a chunk every step), chunk (ACT's open loop: a
    /// chunk every K steps, executed whole) or ensemble (ACT's temporal ensemble of every chunk
    /// covering the step).
    #[arg(long, alias = "rollout-execution", value_enum, default_value_t = ExecutionMode::Chunk)]
    pub execution: ExecutionMode,
    /// The temporal ensemble's decay alpha (weights exp(-alpha i), i = 0 the oldest chunk); ACT's
    /// default.
    #[arg(long, default_value_t = 0.01)]
    pub ensemble_decay: f64,
}

impl ExecutionArgs {
    /// The execution the flags name.
    pub fn execution(&self) -> std::result::Result<Execution, String> {
        Execution::new(self.execution, self.ensemble_decay)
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
