//! The trained policy as a controller: keeps the image history (the backbone features of the
//! last T frames, so each step encodes only the newest frame), predicts a K-step chunk every
//! step and executes either the newest chunk's first action or the temporal ensemble of every
//! chunk that covers this step. Actions are absolute tip positions (metres).

use crate::learn::data::normalise::Normalisation;
use crate::learn::data::pixels::{push_depth, push_rgb, resize_depth_mm, resize_rgb};
use crate::learn::model::{FrameFeatures, Mact};
use crate::run::config::TrainConfig;
use crate::run::{RunDir, RunError};
use burn::prelude::*;
use std::collections::VecDeque;
use std::path::Path;

/// How the executed action is chosen from the predicted chunks.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Execution {
    /// The first action of the newest chunk.
    FirstAction,
    /// ACT's temporal ensemble: weights `exp(-alpha * i)` with `i = 0` the oldest chunk that
    /// still covers this step.
    TemporalEnsemble {
        /// Decay rate.
        alpha: f64,
    },
}

/// Temporal-ensemble weights for `n` predictions of one step, oldest first, normalised.
pub fn ensemble_weights(n: usize, alpha: f64) -> Vec<f64> {
    let raw: Vec<f64> = (0..n).map(|i| (-alpha * i as f64).exp()).collect();
    let sum: f64 = raw.iter().sum();
    raw.into_iter().map(|w| w / sum).collect()
}

/// What the policy sees each step.
pub struct PolicyInput<'a> {
    /// Tip position (m).
    pub position: [f32; 3],
    /// Wrist RGB, `side * side * 3` bytes.
    pub rgb: &'a [u8],
    /// Wrist depth (m, 0 = invalid), `side * side`, if the environment renders it.
    pub depth: Option<&'a [f32]>,
    /// Image side.
    pub side: usize,
}

/// Errors of a policy: a run that cannot be loaded, or an observation it cannot use.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// Loading the run.
    #[error(transparent)]
    Run(#[from] RunError),
    /// An observation that does not fit the checkpoint.
    #[error("{0}")]
    Observation(String),
}

/// A trained MACT/ACT policy.
pub struct Policy {
    model: Mact,
    config: TrainConfig,
    norm: Normalisation,
    execution: Execution,
    device: Device,
    /// Features of the last T frames, oldest first (one frame each).
    history: VecDeque<FrameFeatures>,
    /// Chunks still covering future steps: (step they were predicted at, K targets).
    chunks: VecDeque<(usize, Vec<[f32; 3]>)>,
    step: usize,
}

impl Policy {
    /// Loads the newest checkpoint of the run in `dir`.
    pub fn load(dir: &Path, execution: Execution, device: &Device) -> Result<Self, PolicyError> {
        let run = RunDir(dir.to_path_buf());
        let config = run.load_config()?;
        let model = run.load_model(&config.model, device)?;
        let norm = config
            .normalisation
            .clone()
            .ok_or_else(|| PolicyError::Observation(format!("{}: no normalisation", run.config().display())))?;
        Ok(Self::new(model, config, norm, execution, device))
    }

    /// A policy over an in-memory model.
    pub fn new(model: Mact, config: TrainConfig, norm: Normalisation, execution: Execution, device: &Device) -> Self {
        Policy {
            model,
            config,
            norm,
            execution,
            device: device.clone(),
            history: VecDeque::new(),
            chunks: VecDeque::new(),
            step: 0,
        }
    }

    /// The run's config.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// Forgets the episode (call at every reset).
    pub fn reset(&mut self) {
        self.history.clear();
        self.chunks.clear();
        self.step = 0;
    }

    fn encode(&self, input: &PolicyInput) -> Result<FrameFeatures, PolicyError> {
        let m = &self.config.model;
        let (from, s) = (input.side, m.image_size);
        if from != self.config.source_image_size {
            return Err(PolicyError::Observation(format!(
                "the environment renders {from} px images, this checkpoint was trained on {} px recordings \
                 (create the environment with image_size {})",
                self.config.source_image_size, self.config.source_image_size
            )));
        }
        if input.rgb.len() != from * from * 3 {
            return Err(PolicyError::Observation(format!("rgb has {} bytes, not {from}x{from}x3", input.rgb.len())));
        }
        let mut rgb = Vec::with_capacity(3 * s * s);
        push_rgb(&mut rgb, &resize_rgb(input.rgb, from, s), s);
        let rgb = Tensor::from_data(TensorData::new(rgb, [1, 3, s, s]), &self.device);
        let depth = if m.depth {
            let d = input.depth.ok_or_else(|| {
                PolicyError::Observation(
                    "this checkpoint needs depth images (create the environment with depth on)".into(),
                )
            })?;
            let mm: Vec<u16> = d.iter().map(|&v| (v * 1000.0).round().clamp(0.0, 65535.0) as u16).collect();
            let mut out = Vec::with_capacity(3 * s * s);
            push_depth(&mut out, &resize_depth_mm(&mm, from, s), s);
            Some(Tensor::from_data(TensorData::new(out, [1, 3, s, s]), &self.device))
        } else {
            None
        };
        Ok(self.model.encode_frames(rgb, depth))
    }

    /// The next tip target for this observation.
    pub fn act(&mut self, input: &PolicyInput) -> Result<[f32; 3], PolicyError> {
        let m = &self.config.model;
        let features = self.encode(input)?;
        self.history.push_back(features);
        while self.history.len() > m.history {
            self.history.pop_front();
        }
        // Pad missing history with the earliest frame of the episode.
        let missing = m.history - self.history.len();
        let frames: Vec<&FrameFeatures> =
            std::iter::repeat_n(&self.history[0], missing).chain(self.history.iter()).collect();
        let rgb = Tensor::cat(frames.iter().map(|f| f.rgb.clone()).collect(), 1);
        let tokens = match frames[0].depth {
            Some(_) => Tensor::cat(
                vec![rgb, Tensor::cat(frames.iter().map(|f| f.depth.clone().expect("depth")).collect(), 1)],
                1,
            ),
            None => rgb,
        };
        let state = Tensor::from_data(TensorData::new(self.norm.state(input.position).to_vec(), [1, 3]), &self.device);
        let z = Tensor::zeros([1, self.model.latent_dim()], &self.device);
        let pred = self.model.decode(tokens, state, z).into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
        let chunk: Vec<[f32; 3]> =
            pred.chunks_exact(3).map(|o| self.norm.target([o[0], o[1], o[2]], input.position)).collect();
        self.chunks.push_back((self.step, chunk));
        let k = m.chunk;
        while self.chunks.front().is_some_and(|(t, _)| t + k <= self.step) {
            self.chunks.pop_front();
        }
        let action = match self.execution {
            Execution::FirstAction => self.chunks.back().expect("just pushed").1[0],
            Execution::TemporalEnsemble { alpha } => {
                let weights = ensemble_weights(self.chunks.len(), alpha);
                let mut a = [0.0f64; 3];
                for ((t, chunk), w) in self.chunks.iter().zip(weights) {
                    let target = chunk[self.step - t];
                    (0..3).for_each(|i| a[i] += w * target[i] as f64);
                }
                a.map(|v| v as f32)
            }
        };
        self.step += 1;
        Ok(action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ensemble_weights_decay_from_the_oldest_prediction_and_sum_to_one() {
        let w = ensemble_weights(5, 0.1);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(w.windows(2).all(|p| p[0] > p[1]), "oldest first, largest first: {w:?}");
        assert!((w[1] / w[0] - (-0.1f64).exp()).abs() < 1e-12);
        assert_eq!(ensemble_weights(1, 0.3), vec![1.0]);
        assert!(ensemble_weights(4, 0.0).iter().all(|&x| (x - 0.25).abs() < 1e-12));
    }
}
