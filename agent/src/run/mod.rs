//! A training run's folder, and the one place that knows its files:
//!
//! ```text
//! config.json     every hyperparameter, the data, the normalisation (learn::config::TrainConfig)
//! checkpoint/     model.bpk, optimizer.bpk, state.json of the newest checkpoint
//! best/           model.bpk, best.json: the best weights by validation rollout score
//! best-MODE/      the same for each further execution mode the run validates in (`--val-also`)
//! metrics.csv     the training log (metrics)
//! loss.png        its curves (learn::plot)
//! ```
//!
//! This module owns the folder's layout and its plain records (loop state, best record, metrics);
//! the files that hold the network (`config.json`, the weights, the optimizer) are read and
//! written by `learn::checkpoint`, which adds those methods to [`RunDir`]: `learn` imports `run`,
//! never the other way. The policy, evaluation jobs and reproduce read a run without importing
//! the training loop.

pub mod metrics;

use std::path::{Path, PathBuf};

/// A run file that cannot be read or written, or does not fit: the file and why.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct RunError {
    /// The file.
    pub path: PathBuf,
    /// What went wrong.
    pub reason: String,
}

/// A [`RunError`] about `path`.
pub fn run_error(path: &Path, reason: impl std::fmt::Display) -> RunError {
    RunError { path: path.to_path_buf(), reason: reason.to_string() }
}

/// A fingerprint of the model file at `path` (`fnv1a:` and 16 hex digits).
pub fn fingerprint_of(path: &Path) -> Result<String, RunError> {
    let bytes = std::fs::read(path).map_err(|e| run_error(path, e))?;
    Ok(format!("fnv1a:{:016x}", crate::files::fnv1a(&bytes)))
}

/// Loop state saved with each checkpoint.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct LoopState {
    /// Optimizer steps taken.
    pub step: u64,
    /// Epochs finished.
    pub epoch: usize,
    /// Training seconds so far (over all sessions of the run).
    pub seconds: f64,
    /// Best validation L1 so far.
    pub best_val_l1: Option<f64>,
    /// Best validation rollout score so far (the weights in `best/`).
    #[serde(default)]
    pub best_rollout_score: Option<f64>,
    /// Best score so far in each further execution mode validated (the weights in `best-MODE/`).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub best_also: std::collections::BTreeMap<ExecutionMode, f64>,
}

impl LoopState {
    /// The best validation score so far in `mode`, for a run whose own execution is `own`.
    pub fn best_score(&self, mode: ExecutionMode, own: ExecutionMode) -> Option<f64> {
        if mode == own { self.best_rollout_score } else { self.best_also.get(&mode).copied() }
    }

    /// Records `score` as the best in `mode`.
    pub fn set_best_score(&mut self, mode: ExecutionMode, own: ExecutionMode, score: f64) {
        if mode == own {
            self.best_rollout_score = Some(score);
        } else {
            self.best_also.insert(mode, score);
        }
    }
}

/// Which weights of a run a policy uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum Weights {
    /// The best by validation rollout score (`best/`), or the newest checkpoint's when the run
    /// has none (trained without rollout validation).
    Best,
    /// The newest checkpoint's.
    Last,
}

/// How a policy executes its chunks, by name, as `--execution` takes it and `config.json` and
/// `best.json` store it (the policy's `Execution` adds the ensemble's decay).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionMode {
    /// The newest chunk's first action: a chunk every step.
    First,
    /// ACT's open loop: a chunk every K steps, executed whole.
    Chunk,
    /// ACT's temporal ensemble of every chunk covering the step.
    Ensemble,
}

impl ExecutionMode {
    /// The name `--execution` takes.
    pub fn name(self) -> &'static str {
        match self {
            ExecutionMode::First => "first",
            ExecutionMode::Chunk => "chunk",
            ExecutionMode::Ensemble => "ensemble",
        }
    }
}

impl std::fmt::Display for ExecutionMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What `best/best.json` says of the weights beside it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BestRecord {
    /// Optimizer step the weights are from.
    pub step: u64,
    /// Their mean validation rollout score.
    pub score: f64,
    /// Share of validation episodes that succeeded.
    pub success: f64,
    /// Validation episodes (seeds `seed ..`).
    pub episodes: usize,
    /// Seed of the first validation episode.
    pub seed: u64,
    /// How the rollouts executed chunks.
    pub execution: ExecutionMode,
}

/// The record of the best weights in `dir`, if it holds one that reads.
fn read_best(dir: &Path) -> Option<BestRecord> {
    serde_json::from_str(&std::fs::read_to_string(dir.join("best.json")).ok()?).ok()
}

/// Files of a run folder.
pub struct RunDir(pub PathBuf);

impl RunDir {
    /// `config.json`.
    pub fn config(&self) -> PathBuf {
        self.0.join("config.json")
    }
    /// The newest checkpoint's folder.
    pub fn checkpoint(&self) -> PathBuf {
        self.0.join("checkpoint")
    }
    /// The model weights of the newest checkpoint.
    pub fn model(&self) -> PathBuf {
        self.checkpoint().join("model.bpk")
    }
    /// The moving average of the weights at the newest checkpoint (runs with `ema_decay > 0`):
    /// what the run's last weights are for validation and evaluation.
    pub fn ema_model(&self) -> PathBuf {
        self.checkpoint().join("ema.bpk")
    }
    /// The loop state of the newest checkpoint, if there is one that reads.
    pub fn state(&self) -> Option<LoopState> {
        self.load_state().ok()
    }
    /// The folder of the best weights by validation rollout score in the run's own execution.
    pub fn best(&self) -> PathBuf {
        self.0.join("best")
    }
    /// The folder of the best weights by validation rollouts executed in `mode`, when the run
    /// validates in more than its own execution (`best-MODE/`).
    pub fn best_also(&self, mode: ExecutionMode) -> PathBuf {
        self.0.join(format!("best-{mode}"))
    }
    /// What `best/best.json` says, if the run has best weights (or, in an archive of the table's
    /// small files, had them).
    pub fn best_record(&self) -> Option<BestRecord> {
        read_best(&self.best())
    }
    /// The records of every best the run keeps: `best/`'s, then each further execution's.
    pub fn best_records(&self) -> Vec<BestRecord> {
        let modes = [ExecutionMode::First, ExecutionMode::Chunk, ExecutionMode::Ensemble];
        std::iter::once(self.best()).chain(modes.map(|m| self.best_also(m))).filter_map(|d| read_best(&d)).collect()
    }
    /// The best weights' folder and record for a policy executed in `mode`: those validated in
    /// `mode` (`best-MODE/`, else `best/` when the run validated in `mode`), else `best/`, the
    /// run's only best (its record says which execution chose it).
    pub fn best_for(&self, mode: ExecutionMode) -> Option<(PathBuf, BestRecord)> {
        [self.best_also(mode), self.best()]
            .into_iter()
            .find_map(|dir| read_best(&dir).filter(|_| dir.join("model.bpk").exists()).map(|b| (dir, b)))
    }
    /// The model file `weights` resolves to for a policy executed in `mode`, and its
    /// description for reports ("best (step S, score X on N validation seeds from F, MODE)" or
    /// "last (step S)").
    pub fn weights_file(&self, weights: Weights, mode: ExecutionMode) -> Result<(PathBuf, String), RunError> {
        if weights == Weights::Best
            && let Some((dir, b)) = self.best_for(mode)
        {
            let about = format!(
                "best (step {}, score {:.1} on {} validation seeds from {}, {})",
                b.step, b.score, b.episodes, b.seed, b.execution
            );
            return Ok((dir.join("model.bpk"), about));
        }
        self.recover_interrupted_save()?;
        let step = self.state().map_or("?".to_string(), |s| s.step.to_string());
        let (file, averaged) = match self.ema_model() {
            ema if ema.exists() => (ema, ", moving average"),
            _ => (self.model(), ""),
        };
        let about = match weights {
            Weights::Best => format!("last (step {step}{averaged}; the run has no rollout-validated best)"),
            Weights::Last => format!("last (step {step}{averaged})"),
        };
        Ok((file, about))
    }
    /// A fingerprint of the newest checkpoint's weights.
    pub fn fingerprint(&self) -> Result<String, RunError> {
        fingerprint_of(&self.model())
    }
    /// `metrics.csv`.
    pub fn metrics(&self) -> PathBuf {
        self.0.join("metrics.csv")
    }

    /// The run's plot of `metrics.csv`.
    pub fn loss_plot(&self) -> PathBuf {
        self.0.join("loss.png")
    }

    /// Whether the folder holds a run's config (a run was started here).
    pub fn exists(&self) -> bool {
        self.config().exists()
    }

    /// The newest checkpoint's loop state, or an error naming `state.json`.
    pub fn load_state(&self) -> Result<LoopState, RunError> {
        self.recover_interrupted_save()?;
        let path = self.checkpoint().join("state.json");
        let text = std::fs::read_to_string(&path).map_err(|e| run_error(&path, e))?;
        serde_json::from_str(&text).map_err(|e| run_error(&path, e))
    }

    /// Whether a checkpoint exists to resume from.
    pub fn has_checkpoint(&self) -> bool {
        self.checkpoint().join("state.json").exists() || self.0.join("checkpoint.old/state.json").exists()
    }

    /// A save stopped between moving the old checkpoint aside and moving the new one in leaves
    /// only `checkpoint.old`: put it back.
    pub(crate) fn recover_interrupted_save(&self) -> Result<(), RunError> {
        let (current, old) = (self.checkpoint(), self.0.join("checkpoint.old"));
        if !current.exists() && old.join("state.json").exists() {
            std::fs::rename(&old, &current).map_err(|e| run_error(&current, e))?;
        }
        Ok(())
    }
}
