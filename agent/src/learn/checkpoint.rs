//! The network's files in a run folder: `config.json` ([`TrainConfig`], with settings added
//! after a run was saved read as their defaults), the weights (`model.bpk`, `ema.bpk`, the best
//! weights) and the optimizer, each saved atomically. Methods of [`RunDir`], whose folder layout
//! `run` owns.

use crate::learn::config::TrainConfig;
use crate::learn::kernels::TrainingOptimizer;
use crate::learn::model::{Mact, MactConfig};
use crate::run::{BestRecord, LoopState, RunDir, RunError, run_error};
use burn::prelude::*;
use std::path::Path;

impl RunDir {
    /// Saves `model` as the best weights in `best` ([`RunDir::best`] or [`RunDir::best_also`];
    /// atomically: a fresh folder renamed over the old).
    pub fn save_best(&self, model: &Mact, record: &BestRecord, best: &Path) -> Result<(), RunError> {
        let tmp = self.0.join("best.tmp");
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| run_error(&tmp, e))?;
        model.clone().save_file(tmp.join("model.bpk")).map_err(|e| run_error(&tmp, e))?;
        let json = serde_json::to_string_pretty(record).expect("best record serialises");
        std::fs::write(tmp.join("best.json"), json).map_err(|e| run_error(&tmp, e))?;
        crate::files::sync_tree(&tmp).map_err(|e| run_error(&tmp, e))?;
        let _ = std::fs::remove_dir_all(best);
        std::fs::rename(&tmp, best).map_err(|e| run_error(best, e))?;
        crate::files::sync_dir(&self.0).map_err(|e| run_error(&self.0, e))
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
    serde_json::to_value(TrainConfig::new(MactConfig::new(), 1, Vec::new(), 1)).expect("a config serialises")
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
        let saved = TrainConfig::new(crate::learn::config::Preset::Cpu.model(5, 5, false), 16, vec![], 240)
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
