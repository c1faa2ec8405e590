//! `mact bench`: training samples/s of the `cpu` preset at T = 1, 5, 15 with naive and
//! shared-frame batches, and the policy's per-step latency at T = 1, 5, 15, for a memory of
//! consecutive or strided frames, trained through or not. Synthetic frames, so it needs no
//! dataset; the model and the batch shapes are the real ones.

use crate::eval::policy::{Execution, Policy, PolicyInput};
use crate::learn::config::{Preset, TrainConfig};
use crate::learn::data::frames::FrameStore;
use crate::learn::data::normalise::Normalisation;
use crate::learn::data::windows::{AugmentScope, WindowSampler};
use crate::learn::ema::Ema;
use crate::learn::step::{StepInput, Workers, train_step_prefetching};
use burn::prelude::*;
use std::time::Instant;
use tissue_scan_core::rng::Rng;

/// One measurement.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchResult {
    /// "train" or "policy".
    pub what: String,
    /// T.
    pub history: usize,
    /// Steps the memory spans ((T - 1) x stride + 1).
    #[serde(default)]
    pub span: usize,
    /// Whether the backbone trains through the memory frames (training; true for the policy).
    #[serde(default)]
    pub memory_grad: bool,
    /// Side of the images the network sees.
    #[serde(default)]
    pub input_size: usize,
    /// Side of each frame's feature map (its tokens: the square of it).
    #[serde(default)]
    pub feature_side: usize,
    /// Whether a depth backbone runs beside the RGB one (its tokens beside the RGB tokens).
    #[serde(default)]
    pub depth: bool,
    /// The moving average's decay each training step also updates (0: none).
    #[serde(default)]
    pub ema_decay: f64,
    /// Batching ("naive", "shared" or "adjacent-pairs"), empty for the policy.
    pub batching: String,
    /// Data-parallel workers (training; 0 for the policy).
    #[serde(default)]
    pub workers: usize,
    /// Windows per second (training).
    pub samples_per_s: Option<f64>,
    /// Distinct frames per batch through the backbone (training).
    pub frames_per_batch: Option<f64>,
    /// Milliseconds per step (policy).
    pub ms_per_step: Option<f64>,
    /// Cores busy over the measured steps: the process's CPU seconds (user + system, from
    /// `/proc/self/stat`) over the wall seconds (training; Linux).
    #[serde(default)]
    pub cores: Option<f64>,
}

/// The process's user + system CPU seconds so far (Linux: `/proc/self/stat`, in the kernel's
/// USER_HZ = 100 ticks per second), or `None` elsewhere.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which may hold spaces, inside parentheses): utime and stime
    // are the 12th and 13th of them.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn unit_norm() -> Normalisation {
    Normalisation { state_mean: [0.0; 3], state_std: [0.05; 3], offset_mean: [0.0; 3], offset_std: [0.01; 3] }
}

/// The network a measurement runs: T frames, `frame_stride` steps apart, the backbone trained
/// through them or (`grad` false) through each window's current frame only, seen at
/// `input_size` through `backbone_stages` ResNet stages (`None`: the preset's).
#[derive(Clone, Copy, Debug)]
pub struct Network {
    /// T.
    pub history: usize,
    /// Steps between memory frames.
    pub frame_stride: usize,
    /// Gradients through the memory frames.
    pub grad: bool,
    /// Side of the images the network sees.
    pub input_size: Option<usize>,
    /// ResNet stages kept.
    pub backbone_stages: Option<usize>,
    /// A depth backbone beside the RGB one.
    pub depth: bool,
}

impl Network {
    /// The `cpu` preset's network with this memory and perception (K = 5).
    fn model(self) -> crate::learn::model::MactConfig {
        let mut model = Preset::Cpu.model(self.history, 5, self.depth).with_frame_stride(self.frame_stride);
        if let Some(s) = self.input_size {
            model.image_size = s;
        }
        if let Some(n) = self.backbone_stages {
            model.backbone.stages = n;
        }
        model
    }
}

/// Training throughput: `steps` optimizer steps after one warm-up step, on `workers`
/// data-parallel workers, windows augmented as training's default does them when `augmented`
/// (the PyTorch twin augments nothing, so the comparison with it passes false), with a moving
/// average of the weights updated after each step as training does when `ema_decay > 0`.
pub fn train_rate(
    network: Network,
    batching: &str,
    steps: usize,
    workers: usize,
    augmented: bool,
    ema_decay: f64,
    device: &Device,
) -> BenchResult {
    let preset = Preset::Cpu;
    let model_config = network.model();
    let history = network.history;
    let store = FrameStore::synthetic(model_config.image_size, 20, 150, 1);
    let norm = unit_norm();
    let augment = match augmented {
        true => TrainConfig::new(model_config.clone(), preset.batch_size(), vec![], model_config.image_size).augment,
        false => 0.0,
    };
    let (share, group) = match batching {
        "naive" => (false, 1),
        "shared" => (true, 1),
        _ => (true, 2),
    };
    let sampler = WindowSampler {
        store: &store,
        norm: &norm,
        model: &model_config,
        memory_grad: network.grad,
        share_frames: share,
        augment,
        augment_scope: AugmentScope::Window,
        shift: 0,
    };
    let device = device.clone().autodiff();
    let mut model = model_config.init(&device);
    let mut optim = crate::learn::training::optimizer(1e-4, &device);
    let episodes: Vec<usize> = (0..store.episodes.len()).collect();
    let batch_size = preset.batch_size();
    let (mut windows, mut frames) = (0usize, 0usize);
    let pool = Workers::new(workers);
    let latent_dim = model.latent_dim();
    let mut ema = (ema_decay > 0.0).then(|| Ema::new(&model));
    // As training runs its steps: each step's input built while the previous step runs.
    let input_for = |i: usize| {
        StepInput::sampled(&sampler, &episodes, batch_size, group, i as u64, pool.len(), latent_dim, &device)
    };
    let mut pending = Some(input_for(0));
    let (mut start, mut cpu_start) = (Instant::now(), None);
    for i in 0..=steps {
        if i == 1 {
            (start, windows, frames, cpu_start) = (Instant::now(), 0, 0, process_cpu_seconds());
        }
        let input = pending.take().expect("the step's input");
        windows += input.windows();
        let next = (i < steps).then_some(|| input_for(i + 1));
        let (next_model, stats, prefetched) =
            train_step_prefetching(model, &mut optim, input, next, 1e-4, 10.0, i as u64, &pool);
        (model, pending) = (next_model, prefetched);
        if let Some(ema) = &mut ema {
            ema.update(&model, ema_decay, i as u64 + 1);
        }
        frames += stats.frames;
    }
    let secs = start.elapsed().as_secs_f64();
    let cores = cpu_start.zip(process_cpu_seconds()).map(|(a, b)| (b - a) / secs);
    BenchResult {
        what: "train".into(),
        history,
        span: model_config.span(),
        input_size: model_config.image_size,
        feature_side: model_config.backbone.out_side(model_config.image_size),
        depth: model_config.depth,
        memory_grad: network.grad,
        ema_decay,
        batching: batching.into(),
        workers,
        samples_per_s: Some(windows as f64 / secs),
        frames_per_batch: Some(frames as f64 / steps as f64),
        ms_per_step: None,
        cores,
    }
}

/// Policy latency: mean over `steps` steps of one episode (after its first, which compiles
/// nothing here but fills caches).
pub fn policy_latency(network: Network, steps: usize, device: &Device) -> BenchResult {
    let model_config = network.model();
    let history = network.history;
    let size = 240;
    let config = TrainConfig::new(model_config.clone(), 16, vec![], size);
    let model = model_config.init(device);
    let mut policy = Policy::new(model, config, unit_norm(), Execution::TemporalEnsemble { alpha: 0.1 }, device);
    let mut rng = Rng::new(3);
    let rgb: Vec<u8> = (0..size * size * 3).map(|_| rng.below(256) as u8).collect();
    let depth: Vec<f32> = (0..size * size).map(|_| (70 + rng.below(230)) as f32 / 1000.0).collect();
    let depth = model_config.depth.then_some(&depth[..]);
    let input = PolicyInput { position: [0.0, 0.0, 0.05], rgb: &rgb, depth, side: size };
    policy.act(&input).expect("policy step");
    let start = Instant::now();
    for _ in 0..steps {
        policy.act(&input).expect("policy step");
    }
    BenchResult {
        what: "policy".into(),
        history,
        span: model_config.span(),
        input_size: model_config.image_size,
        feature_side: model_config.backbone.out_side(model_config.image_size),
        depth: model_config.depth,
        memory_grad: true,
        ema_decay: 0.0,
        batching: String::new(),
        workers: 0,
        samples_per_s: None,
        frames_per_batch: None,
        ms_per_step: Some(start.elapsed().as_secs_f64() * 1000.0 / steps as f64),
        cores: None,
    }
}

/// The PyTorch twin of the `cpu` preset network (`scripts/pytorch_twin.py`, run by `python` from
/// its own venv, `scripts/setup-pytorch.sh`): its training windows/s over `steps` steps (after
/// warm-up) or its policy's ms per step, at `history` T, with 2 threads.
pub fn pytorch(
    python: &std::path::Path,
    script: &std::path::Path,
    what: &str,
    history: usize,
    steps: usize,
) -> Result<BenchResult, String> {
    let mut command = std::process::Command::new(python);
    command.arg(script).arg(what).args(["--T", &history.to_string(), "--json"]);
    if what == "train" {
        command.args(["--steps", &steps.to_string(), "--warmup", "2"]);
    }
    let out = command.output().map_err(|e| format!("{}: {e} (run scripts/setup-pytorch.sh)", python.display()))?;
    if !out.status.success() {
        return Err(format!("{} {what}: {}", script.display(), String::from_utf8_lossy(&out.stderr).trim()));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .ok_or_else(|| format!("{}: no JSON line in {text:?}", script.display()))?;
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| format!("{}: {e}: {line}", script.display()))?;
    // The twin is the `cpu` preset's network.
    let twin = Preset::Cpu.model(history, 5, false);
    Ok(BenchResult {
        what: format!("pytorch-{what}"),
        history,
        span: history,
        memory_grad: true,
        input_size: twin.image_size,
        feature_side: twin.backbone.out_side(twin.image_size),
        depth: false,
        ema_decay: 0.0,
        batching: if what == "train" { "naive".into() } else { String::new() },
        workers: 0,
        samples_per_s: v["samples_per_s"].as_f64(),
        frames_per_batch: None,
        ms_per_step: v["ms_per_step"].as_f64(),
        cores: v["cores"].as_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A depth network is measured on depth frames and says so (its policy refuses a step
    /// without them).
    #[test]
    fn a_depth_network_is_measured_with_its_depth_frames() {
        let network = Network {
            history: 2,
            frame_stride: 1,
            grad: false,
            input_size: Some(32),
            backbone_stages: None,
            depth: true,
        };
        let device = Device::default();
        let policy = policy_latency(network, 2, &device);
        assert!(policy.depth && policy.ms_per_step.is_some_and(|ms| ms > 0.0), "{policy:?}");
        let train = train_rate(network, "shared", 1, 1, false, 0.0, &device);
        assert!(train.depth && train.samples_per_s.is_some_and(|r| r > 0.0), "{train:?}");
        let plain = train_rate(Network { depth: false, ..network }, "shared", 1, 1, false, 0.0, &device);
        assert!(!plain.depth);
    }
}
