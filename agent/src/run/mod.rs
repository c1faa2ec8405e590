//! A training run's folder, and the one place that knows its files:
//!
//! ```text
//! config.json     every hyperparameter, the data, the normalisation (config::TrainConfig)
//! checkpoint/     model.bpk, optimizer.bpk, state.json of the newest checkpoint
//! best/           model.bpk, best.json: the best weights by validation rollout score
//! metrics.csv     the training log (metrics)
//! loss.png        its curves (learn::plot)
//! ```
//!
//! Training writes a run; the policy, evaluation jobs and reproduce read it through [`RunDir`]
//! without importing the training loop.

pub mod config;
pub mod metrics;

use crate::learn::kernels::TrainingOptimizer;
use crate::learn::model::{Mact, MactConfig};
use burn::prelude::*;
use config::TrainConfig;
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
    pub execution: String,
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
    /// The loop state of the newest checkpoint, if there is one.
    pub fn state(&self) -> Option<LoopState> {
        let text = std::fs::read_to_string(self.checkpoint().join("state.json")).ok()?;
        serde_json::from_str(&text).ok()
    }
    /// The folder of the best weights by validation rollout score.
    pub fn best(&self) -> PathBuf {
        self.0.join("best")
    }
    /// What `best/best.json` says, if the run has best weights (or, in an archive of the table's
    /// small files, had them).
    pub fn best_record(&self) -> Option<BestRecord> {
        let text = std::fs::read_to_string(self.best().join("best.json")).ok()?;
        serde_json::from_str(&text).ok()
    }
    /// The model file `weights` resolves to, and its description for reports ("best (step S,
    /// score X on N validation seeds)" or "last (step S)").
    pub fn weights_file(&self, weights: Weights) -> Result<(PathBuf, String), RunError> {
        if weights == Weights::Best
            && let Some(b) = self.best_record().filter(|_| self.best().join("model.bpk").exists())
        {
            let about = format!(
                "best (step {}, score {:.1} on {} validation seeds from {}, {})",
                b.step, b.score, b.episodes, b.seed, b.execution
            );
            return Ok((self.best().join("model.bpk"), about));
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
    /// Saves `model` as the best weights (atomically: a fresh folder renamed over the old).
    pub fn save_best(&self, model: &Mact, record: &BestRecord) -> Result<(), RunError> {
        let (tmp, best) = (self.0.join("best.tmp"), self.best());
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| run_error(&tmp, e))?;
        model.clone().save_file(tmp.join("model.bpk")).map_err(|e| run_error(&tmp, e))?;
        let json = serde_json::to_string_pretty(record).expect("best record serialises");
        std::fs::write(tmp.join("best.json"), json).map_err(|e| run_error(&tmp, e))?;
        crate::files::sync_tree(&tmp).map_err(|e| run_error(&tmp, e))?;
        let _ = std::fs::remove_dir_all(&best);
        std::fs::rename(&tmp, &best).map_err(|e| run_error(&best, e))?;
        crate::files::sync_dir(&self.0).map_err(|e| run_error(&self.0, e))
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

    /// Reads `config.json`.
    pub fn load_config(&self) -> Result<TrainConfig, RunError> {
        let path = self.config();
        let text = std::fs::read_to_string(&path).map_err(|e| run_error(&path, format!("not a training run ({e})")))?;
        let not_a_config = |e: serde_json::Error| run_error(&path, format!("not a MACT training config: {e}"));
        let mut value: serde_json::Value = serde_json::from_str(&text).map_err(not_a_config)?;
        // burn's `Config` refuses missing fields: a setting added after a run was saved reads
        // as its default, which is what that run trained with (a new setting's default must be
        // the old behaviour).
        fill_missing(&mut value, &defaults());
        serde_json::from_value(value).map_err(not_a_config)
    }

    /// Writes `config.json` (atomically), creating the folder.
    pub fn save_config(&self, config: &TrainConfig) -> Result<(), RunError> {
        std::fs::create_dir_all(&self.0).map_err(|e| run_error(&self.0, e))?;
        crate::files::atomic_write(&self.config(), config.to_string().as_bytes())
            .map_err(|e| run_error(&self.config(), e))
    }

    /// Loads the newest checkpoint's model onto `device`; the error names the file and says
    /// when it was made for another config.
    pub fn load_model(&self, config: &MactConfig, device: &Device) -> Result<Mact, RunError> {
        self.recover_interrupted_save()?;
        self.load_model_file(config, &self.model(), device)
    }

    /// Loads the model file at `path` (a checkpoint's or the best weights).
    pub fn load_model_file(&self, config: &MactConfig, path: &Path, device: &Device) -> Result<Mact, RunError> {
        let path = path.to_path_buf();
        if !path.exists() {
            return Err(run_error(&path, "no checkpoint yet (train first)"));
        }
        config
            .init(device)
            .try_load_file(&path)
            .map_err(|e| run_error(&path, format!("does not fit the run's config.json (another config?): {e}")))
    }

    /// The newest checkpoint's moving average of the weights, if it has one, loaded into a copy
    /// of `model` (the network it averages): a record does not keep the ids of BatchNorm's
    /// running statistics, and the average finds each parameter by id.
    pub fn load_ema(&self, model: &Mact) -> Result<Option<Mact>, RunError> {
        self.recover_interrupted_save()?;
        let path = self.ema_model();
        if !path.exists() {
            return Ok(None);
        }
        let average = model.valid().try_load_file(&path);
        average.map(Some).map_err(|e| run_error(&path, format!("does not fit the run's network: {e}")))
    }

    /// The newest checkpoint's optimizer state, loaded into `optim`.
    pub fn load_optimizer(&self, optim: TrainingOptimizer) -> Result<TrainingOptimizer, RunError> {
        let path = self.checkpoint().join("optimizer.bpk");
        optim.load(&path).map_err(|e| run_error(&path, e))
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
    fn recover_interrupted_save(&self) -> Result<(), RunError> {
        let (current, old) = (self.checkpoint(), self.0.join("checkpoint.old"));
        if !current.exists() && old.join("state.json").exists() {
            std::fs::rename(&old, &current).map_err(|e| run_error(&current, e))?;
        }
        Ok(())
    }

    /// Writes the checkpoint (the weights, their moving average when the run keeps one, the
    /// optimizer and the loop state) atomically: into a fresh folder (every file fsynced), then
    /// renamed over the old one.
    pub fn save(
        &self,
        model: &Mact,
        ema: Option<&Mact>,
        optim: &TrainingOptimizer,
        state: &LoopState,
    ) -> Result<(), RunError> {
        let tmp = self.0.join("checkpoint.tmp");
        let old = self.0.join("checkpoint.old");
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| run_error(&tmp, e))?;
        model.clone().save_file(tmp.join("model.bpk")).map_err(|e| run_error(&tmp, e))?;
        if let Some(ema) = ema {
            ema.clone().save_file(tmp.join("ema.bpk")).map_err(|e| run_error(&tmp, e))?;
        }
        optim.save(&tmp.join("optimizer.bpk")).map_err(|e| run_error(&tmp, e))?;
        std::fs::write(tmp.join("state.json"), serde_json::to_string_pretty(state).expect("loop state serialises"))
            .map_err(|e| run_error(&tmp, e))?;
        crate::files::sync_tree(&tmp).map_err(|e| run_error(&tmp, e))?;
        let current = self.checkpoint();
        let _ = std::fs::remove_dir_all(&old);
        if current.exists() {
            std::fs::rename(&current, &old).map_err(|e| run_error(&current, e))?;
        }
        std::fs::rename(&tmp, &current).map_err(|e| run_error(&current, e))?;
        crate::files::sync_dir(&self.0).map_err(|e| run_error(&self.0, e))?;
        let _ = std::fs::remove_dir_all(&old);
        Ok(())
    }
}

/// A config whose every defaulted setting, nested ones included, is its default (the required
/// ones are arbitrary: a saved run always has them).
fn defaults() -> serde_json::Value {
    use crate::learn::model::resnet::ResNetConfig;
    let model = MactConfig::new(64, 1, 1, 1, 1, ResNetConfig::new(1));
    serde_json::to_value(TrainConfig::new(model, 1, Vec::new(), 1)).expect("a config serialises")
}

/// Adds to `saved` every field of `reference` it lacks, through nested objects.
fn fill_missing(saved: &mut serde_json::Value, reference: &serde_json::Value) {
    let (Some(saved), Some(reference)) = (saved.as_object_mut(), reference.as_object()) else { return };
    for (key, value) in reference {
        match saved.get_mut(key) {
            Some(present) => fill_missing(present, value),
            None => {
                saved.insert(key.clone(), value.clone());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run saved before the moving average existed (a Table I cell's archived config) loads,
    /// and reads as trained without it.
    #[test]
    fn a_config_saved_before_a_setting_existed_reads_as_trained_without_it() {
        let cell = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/results/untrimmed/cpu/runs/act_t1_k5-contour_1");
        let text = std::fs::read_to_string(cell.join("config.json")).unwrap();
        assert!(!text.contains("ema_decay"), "the archived config predates the setting");
        let config = RunDir(cell).load_config().unwrap();
        assert_eq!((config.ema_decay, config.max_steps), (0.0, 5850));
    }

    /// Any setting, nested ones too, missing from a saved config reads as its default; what
    /// the config has is kept.
    #[test]
    fn every_missing_setting_reads_as_its_default() {
        let dir = std::env::temp_dir().join(format!("mact-config-fill-{}", std::process::id()));
        let run = RunDir(dir.clone());
        let saved = TrainConfig::new(crate::run::config::Preset::Cpu.model(5, 5, false), 16, vec![], 240)
            .with_lr(3e-4)
            .with_augment(0.25)
            .with_rollout_every(500);
        run.save_config(&saved).unwrap();
        let mut value: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.config()).unwrap()).unwrap();
        let fields = value.as_object_mut().unwrap();
        for key in ["rollout_every", "window_group", "ema_decay"] {
            fields.remove(key);
        }
        fields["model"].as_object_mut().unwrap().remove("temporal_embedding");
        fields["model"]["backbone"].as_object_mut().unwrap().remove("norm");
        std::fs::write(run.config(), value.to_string()).unwrap();
        let loaded = run.load_config().unwrap();
        assert_eq!((loaded.rollout_every, loaded.window_group, loaded.ema_decay), (0, 1, 0.0));
        assert!(loaded.model.temporal_embedding);
        assert_eq!(loaded.model.backbone.norm, crate::learn::model::resnet::NormKind::Batch);
        assert_eq!((loaded.lr, loaded.augment, loaded.model.d_model), (3e-4, 0.25, 128));
        let _ = std::fs::remove_dir_all(dir);
    }
}
