//! The trained policy as a controller: keeps the image history (the backbone features of the
//! last T frames, so each step encodes only the newest frame) and executes its K-step chunks in
//! one of three ways ([`Execution`]): the newest chunk's first action (a chunk every step), ACT's
//! open-loop chunk (a chunk every K steps, executed whole), or the temporal ensemble of every
//! chunk that covers this step (a chunk every step). Actions are absolute tip positions (metres).

use crate::learn::config::TrainConfig;
use crate::learn::data::normalise::Normalisation;
use crate::learn::data::pixels::{push_depth, push_rgb, resize_depth_mm, resize_rgb};
use crate::learn::model::{FrameFeatures, Mact};
pub use crate::run::ExecutionMode;
use crate::run::{RunDir, RunError, Weights};
use burn::prelude::*;
use std::collections::VecDeque;
use std::path::Path;

/// How the executed action is chosen from the predicted chunks.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Execution {
    /// The first action of the newest chunk (a chunk predicted every step).
    FirstAction,
    /// ACT without temporal aggregation: a chunk predicted every K steps and executed open loop,
    /// the image history still updated every step.
    Chunk,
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
    /// Features of the frames the memory spans (the last (T - 1) x stride + 1), oldest first.
    history: VecDeque<FrameFeatures>,
    /// Tip positions of the steps the past-position tokens reach back to (current included),
    /// oldest first.
    positions: VecDeque<[f32; 3]>,
    /// Chunks still covering future steps: (step they were predicted at, K targets).
    chunks: VecDeque<(usize, Vec<[f32; 3]>)>,
    step: usize,
}

impl Policy {
    /// Loads `weights` (best or last) of the run in `dir`.
    pub fn load(dir: &Path, weights: Weights, execution: Execution, device: &Device) -> Result<Self, PolicyError> {
        let run = RunDir(dir.to_path_buf());
        let config = run.load_config()?;
        let (file, _) = run.weights_file(weights, execution.mode())?;
        let model = run.load_model_file(&config.model, &file, device)?;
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
            positions: VecDeque::new(),
            chunks: VecDeque::new(),
            step: 0,
        }
    }

    /// The run's config.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The newest predicted chunk (K absolute tip targets), once a step was taken.
    pub fn last_chunk(&self) -> Option<&[[f32; 3]]> {
        self.chunks.back().map(|(_, c)| c.as_slice())
    }

    /// Forgets the episode (call at every reset).
    pub fn reset(&mut self) {
        self.history.clear();
        self.positions.clear();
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
        while self.history.len() > m.span() {
            self.history.pop_front();
        }
        self.positions.push_back(input.position);
        while self.positions.len() > m.position_history * m.position_stride + 1 {
            self.positions.pop_front();
        }
        let k = m.chunk;
        if self.execution == Execution::Chunk && !self.step.is_multiple_of(k) {
            // Open loop: the rest of the chunk predicted at the last multiple of K.
            let (t, chunk) = self.chunks.back().expect("a chunk at step 0");
            let action = chunk[self.step - t];
            self.step += 1;
            return Ok(action);
        }
        // Every stride-th frame back from the newest; before the episode's start, its first
        // frame (as training's windows pad).
        let newest = self.history.len() - 1;
        let frames: Vec<&FrameFeatures> = (0..m.history)
            .map(|j| &self.history[newest.saturating_sub((m.history - 1 - j) * m.frame_stride)])
            .collect();
        let rgb = Tensor::cat(frames.iter().map(|f| f.rgb.clone()).collect(), 1);
        let tokens = match frames[0].depth {
            Some(_) => Tensor::cat(
                vec![rgb, Tensor::cat(frames.iter().map(|f| f.depth.clone().expect("depth")).collect(), 1)],
                1,
            ),
            None => rgb,
        };
        let state = Tensor::from_data(TensorData::new(self.norm.state(input.position).to_vec(), [1, 3]), &self.device);
        let past = (m.position_history > 0).then(|| {
            // Newest first, position_stride steps apart; before the episode's start, its first.
            let newest = self.positions.len() - 1;
            let past: Vec<f32> = (1..=m.position_history)
                .flat_map(|p| self.norm.state(self.positions[newest.saturating_sub(p * m.position_stride)]))
                .collect();
            Tensor::from_data(TensorData::new(past, [1, m.position_history, 3]), &self.device)
        });
        let z = Tensor::zeros([1, self.model.latent_dim()], &self.device);
        let pred =
            self.model.decode(tokens, state, past, z).into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
        let chunk: Vec<[f32; 3]> =
            pred.chunks_exact(3).map(|o| self.norm.target([o[0], o[1], o[2]], input.position)).collect();
        self.chunks.push_back((self.step, chunk));
        while self.chunks.front().is_some_and(|(t, _)| t + k <= self.step) {
            self.chunks.pop_front();
        }
        let action = match self.execution {
            Execution::FirstAction | Execution::Chunk => self.chunks.back().expect("just pushed").1[0],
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

impl Execution {
    /// The execution `mode` names, with `decay` as the ensemble's alpha.
    pub fn new(mode: ExecutionMode, decay: f64) -> Result<Execution, String> {
        match mode {
            ExecutionMode::First => Ok(Execution::FirstAction),
            ExecutionMode::Chunk => Ok(Execution::Chunk),
            ExecutionMode::Ensemble if decay >= 0.0 && decay.is_finite() => {
                Ok(Execution::TemporalEnsemble { alpha: decay })
            }
            ExecutionMode::Ensemble => Err(format!("invalid `--ensemble-decay` {decay}: a number >= 0")),
        }
    }

    /// Its mode.
    pub fn mode(self) -> ExecutionMode {
        match self {
            Execution::FirstAction => ExecutionMode::First,
            Execution::Chunk => ExecutionMode::Chunk,
            Execution::TemporalEnsemble { .. } => ExecutionMode::Ensemble,
        }
    }

    /// The ensemble's decay, if it is the ensemble.
    pub fn decay(self) -> Option<f64> {
        match self {
            Execution::TemporalEnsemble { alpha } => Some(alpha),
            _ => None,
        }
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

#[cfg(test)]
mod execution_tests {
    use super::*;
    use crate::learn::model::MactConfig;
    use crate::learn::model::resnet::{NormKind, ResNetConfig};

    /// Policies over one model (cloned: the backend's generator is shared by parallel tests).
    fn policies(executions: [Execution; 2]) -> [Policy; 2] {
        let device = Device::flex();
        let model_config = MactConfig::new()
            .with_image_size(32)
            .with_history(2)
            .with_chunk(3)
            .with_d_model(32)
            .with_d_ff(64)
            .with_backbone(ResNetConfig::new(8).with_stages(2).with_norm(NormKind::Group))
            .with_n_heads(4)
            .with_encoder_layers(1)
            .with_cvae_layers(1);
        let model = model_config.init(&device);
        let config = TrainConfig::new(model_config, 4, vec![], 32);
        let norm =
            Normalisation { state_mean: [0.0; 3], state_std: [0.05; 3], offset_mean: [0.0; 3], offset_std: [0.01; 3] };
        executions.map(|e| Policy::new(model.clone(), config.clone(), norm.clone(), e, &device))
    }

    /// Actions of `steps` steps along a fixed path, the wrist image of step t all `grey(t)`.
    fn actions(policy: &mut Policy, steps: usize, grey: impl Fn(usize) -> u8) -> Vec<[f32; 3]> {
        (0..steps)
            .map(|t| {
                let rgb = vec![grey(t); 32 * 32 * 3];
                let input = PolicyInput { position: [t as f32 * 0.005, 0.0, 0.05], rgb: &rgb, depth: None, side: 32 };
                policy.act(&input).unwrap()
            })
            .collect()
    }

    #[test]
    fn chunk_execution_replans_every_k_steps_and_first_action_every_step() {
        assert_eq!(Execution::new(ExecutionMode::Chunk, 0.01), Ok(Execution::Chunk));
        assert_eq!(Execution::new(ExecutionMode::Ensemble, 0.01), Ok(Execution::TemporalEnsemble { alpha: 0.01 }));
        assert!(Execution::new(ExecutionMode::Ensemble, -1.0).unwrap_err().contains("--ensemble-decay"));
        assert_eq!(serde_json::from_str::<ExecutionMode>("\"ensemble\"").unwrap(), ExecutionMode::Ensemble);
        // Two episodes whose images agree at steps 0 and 3 but not in between (K = 3, T = 2).
        let same = |_| 128;
        let other = |t: usize| if t.is_multiple_of(3) { 128 } else { 20 };
        let [mut a, mut b] = policies([Execution::Chunk; 2]);
        let (run_a, run_b) = (actions(&mut a, 5, same), actions(&mut b, 5, other));
        assert_eq!(run_a[..3], run_b[..3], "steps 1 and 2 execute the chunk of step 0 whatever they see");
        assert_ne!(run_a[3], run_b[3], "step 3 plans anew, from a history (step 2's frame) that differs");
        let [mut c, mut d] = policies([Execution::FirstAction; 2]);
        assert_ne!(actions(&mut c, 3, same)[1], actions(&mut d, 3, other)[1], "first action re-plans every step");
    }
}
