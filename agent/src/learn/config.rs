//! Everything a training run is: every hyperparameter of the network and of its training, the
//! data it trained on and the normalisation ([`TrainConfig`], a run's `config.json`, read and
//! written by [`crate::learn::checkpoint`]); and the named starting points ([`Preset`]).

use crate::learn::data::normalise::Normalisation;
use crate::learn::data::windows::AugmentScope;
use crate::learn::model::MactConfig;
use crate::learn::model::resnet::{NormKind, ResNetConfig};
use crate::run::ExecutionMode;
use burn::prelude::*;
use std::path::PathBuf;

/// The named starting points.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum Preset {
    /// 240 px, ResNet-18, d = 512, T = 15, K = 5, batch 6 (the paper's, for a GPU).
    Paper,
    /// 64 px, ResNet-18 layout at width 16, d = 128, batch 16: minutes on 2 CPU cores.
    Cpu,
}

/// How the learning rate moves over a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `lr` throughout (ACT's).
    Constant,
    /// From `lr` down a half cosine to `lr_floor` x `lr` at the end of the budget: the run's
    /// steps, else its minutes, else its epochs.
    Cosine,
}

/// Everything a run needs (saved as `config.json`).
#[derive(Config, Debug)]
pub struct TrainConfig {
    /// The network.
    pub model: MactConfig,
    /// Windows per batch.
    pub batch_size: usize,
    /// AdamW learning rate.
    #[config(default = 1e-4)]
    pub lr: f64,
    /// How the learning rate moves over the run's budget (a run saved before the setting reads
    /// as constant).
    #[config(default = "LrSchedule::Constant")]
    pub lr_schedule: LrSchedule,
    /// The cosine schedule's last learning rate, as a share of `lr`.
    #[config(default = 0.1)]
    pub lr_floor: f64,
    /// AdamW weight decay.
    #[config(default = 1e-4)]
    pub weight_decay: f64,
    /// KL weight (ACT and the paper: 10).
    #[config(default = 10.0)]
    pub kl_weight: f64,
    /// Epochs (one epoch = as many windows as training frames).
    #[config(default = 100)]
    pub epochs: usize,
    /// Stop after this many minutes of training (0: no limit); resumable like any stop.
    #[config(default = 0.0)]
    pub max_minutes: f64,
    /// Stop after this many optimizer steps in total (0: no limit); a fixed budget that,
    /// unlike minutes, gives the same run on any machine.
    #[config(default = 0)]
    pub max_steps: u64,
    /// Augmentation strength, 0-1 (0: none).
    #[config(default = 0.5)]
    pub augment: f32,
    /// One augmentation per window (all T frames alike) or one per frame.
    #[config(default = "AugmentScope::Window")]
    pub augment_scope: AugmentScope,
    /// Random translation of the network's input by up to this many pixels on each axis, edges
    /// repeated, drawn with the augmentation (per window or per frame; 0: none).
    #[config(default = 0)]
    pub shift: usize,
    /// Consecutive windows per group in a batch (1: independent random windows).
    #[config(default = 1)]
    pub window_group: usize,
    /// Train on no window of an episode's idle tail, where the expert stays put after its plan
    /// ([`crate::learn::data::frames::FrameStore::drop_idle_frames`]); a run saved before reads
    /// as false.
    #[config(default = false)]
    pub trim_idle: bool,
    /// Train the backbone through every memory frame (false: through each window's current
    /// frame only, the memory frames run forward without gradients; a run saved before the
    /// setting reads as true).
    #[config(default = true)]
    pub memory_grad: bool,
    /// Run frames that overlapping windows share through the backbone once.
    #[config(default = true)]
    pub share_frames: bool,
    /// Data-parallel workers per step (the batch split over forked copies of the model, one
    /// core each; BatchNorm statistics per worker's part).
    #[config(default = 2)]
    pub workers: usize,
    /// Share of episodes held out for validation.
    #[config(default = 0.1)]
    pub val_fraction: f64,
    /// Seed of initialisation, split, sampling and augmentation.
    #[config(default = 0)]
    pub seed: u64,
    /// Roll the network out every this many optimizer steps (and at the end) on held-out
    /// validation seeds, keeping the best checkpoint by score (0: never; a run saved before
    /// rollout validation reads as 0).
    #[config(default = 0)]
    pub rollout_every: u64,
    /// Validation episodes per rollout check.
    #[config(default = 10)]
    pub rollout_episodes: usize,
    /// Seed of the first validation episode (episode i: seed + i); disjoint from the datasets'
    /// seeds and from evaluation's (1000 on).
    #[config(default = 700)]
    pub rollout_seed: u64,
    /// How the rollouts execute chunks: as the network is evaluated (a run saved before the
    /// setting existed always has it).
    #[config(default = "ExecutionMode::Chunk")]
    pub rollout_execution: ExecutionMode,
    /// Further execution modes each rollout check also validates in, each keeping its own best
    /// weights (`best-MODE/`): a network scored in several executions is chosen in each by the
    /// execution it is scored in.
    #[config(default = "Vec::new()")]
    pub rollout_also: Vec<ExecutionMode>,
    /// The temporal ensemble's decay alpha (ensemble rollouts).
    #[config(default = 0.01)]
    pub ensemble_decay: f64,
    /// Validate, keep and evaluate a moving average of the weights instead of the weights
    /// themselves, with this decay at most ([`crate::learn::ema`]; 0: off, and a run saved before
    /// the average reads as 0).
    #[config(default = 0.0)]
    pub ema_decay: f64,
    /// Checkpoint every this many seconds (and at every epoch end).
    #[config(default = 120.0)]
    pub checkpoint_seconds: f64,
    /// Weights to start from instead of a fresh init (a warm start, e.g. a DAgger round from
    /// the last round's network); a resumed run continues its own checkpoint.
    #[config(default = "None")]
    pub init_from: Option<PathBuf>,
    /// Dataset folders.
    pub data: Vec<PathBuf>,
    /// Side the datasets were recorded at (what the environment must render for this policy).
    pub source_image_size: usize,
    /// Position normalisation.
    pub normalisation: Option<Normalisation>,
}

impl TrainConfig {
    /// The learning rate at a point of the run: `progress` is the share of the budget spent
    /// (0 at the start, 1 at the end).
    pub fn lr_at(&self, progress: f64) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Cosine => {
                let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress.clamp(0.0, 1.0)).cos());
                self.lr * (self.lr_floor + (1.0 - self.lr_floor) * cosine)
            }
        }
    }
}

impl Preset {
    /// The name `--preset` takes.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Cpu => "cpu",
        }
    }

    /// The preset's network for `history` T and `chunk` K.
    pub fn model(self, history: usize, chunk: usize, depth: bool) -> MactConfig {
        let cpu = MactConfig::new().with_history(history).with_chunk(chunk).with_depth(depth);
        match self {
            Preset::Paper => {
                cpu.with_image_size(240).with_d_model(512).with_d_ff(3200).with_backbone(ResNetConfig::new(64))
            }
            Preset::Cpu => cpu.with_backbone(ResNetConfig::new(16).with_norm(NormKind::Batch)),
        }
    }

    /// Windows per batch.
    pub fn batch_size(self) -> usize {
        match self {
            Preset::Paper => 6,
            Preset::Cpu => 16,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cosine_schedule_falls_from_lr_to_its_floor_and_constant_stays() {
        let model = Preset::Cpu.model(5, 5, false);
        let constant = TrainConfig::new(model.clone(), 16, vec![], 240).with_lr(1e-3);
        assert_eq!(constant.lr_at(0.0), 1e-3);
        assert_eq!(constant.lr_at(0.7), 1e-3);
        let cosine = constant.with_lr_schedule(LrSchedule::Cosine).with_lr_floor(0.1);
        assert!((cosine.lr_at(0.0) - 1e-3).abs() < 1e-12);
        assert!((cosine.lr_at(0.5) - 0.55e-3).abs() < 1e-12, "halfway: the mean of lr and floor");
        assert!((cosine.lr_at(1.0) - 1e-4).abs() < 1e-12);
        assert!((cosine.lr_at(3.0) - 1e-4).abs() < 1e-12, "past the budget (a resumed run): the floor");
        let lrs: Vec<f64> = (0..=20).map(|i| cosine.lr_at(i as f64 / 20.0)).collect();
        assert!(lrs.windows(2).all(|w| w[1] < w[0]), "strictly falling: {lrs:?}");
    }
}
