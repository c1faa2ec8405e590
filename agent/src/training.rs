//! `mact train`: L1 on the (masked) chunk + `kl_weight` x KL, AdamW, seeded augmentations,
//! validation each epoch, atomic resumable checkpoints, `metrics.csv` and `loss.png`.
//!
//! A run folder holds `config.json` (every hyperparameter, the data, the normalisation),
//! `checkpoint/` (model, optimizer and loop state of the newest checkpoint), `metrics.csv` and
//! `loss.png`.

use crate::data::{Batch, DataError, FrameStore, Normalisation, WindowSampler};
use crate::model::cvae::kl_divergence;
use crate::model::resnet::{NormKind, ResNetConfig};
use crate::model::{Mact, MactConfig};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tissue_scan_core::rng::Rng;

/// Errors of training and of loading runs; each names its file.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Data preparation.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A run file.
    #[error("{path}: {reason}")]
    Run {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// Settings that cannot work.
    #[error("{0}")]
    Invalid(String),
}

pub(crate) fn run_error(path: &Path, reason: impl std::fmt::Display) -> TrainError {
    TrainError::Run { path: path.to_path_buf(), reason: reason.to_string() }
}

/// The named starting points.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum Preset {
    /// 240 px, ResNet-18, d = 512, T = 15, K = 5, batch 6 (the paper's, for a GPU).
    Paper,
    /// 64 px, ResNet-18 layout at width 16, d = 128, batch 16: minutes on 2 CPU cores.
    Cpu,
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
    /// Consecutive windows per group in a batch (1: independent random windows).
    #[config(default = 1)]
    pub window_group: usize,
    /// Run frames that overlapping windows share through the backbone once.
    #[config(default = true)]
    pub share_frames: bool,
    /// Share of episodes held out for validation.
    #[config(default = 0.1)]
    pub val_fraction: f64,
    /// Seed of initialisation, split, sampling and augmentation.
    #[config(default = 0)]
    pub seed: u64,
    /// Checkpoint every this many seconds (and at every epoch end).
    #[config(default = 120.0)]
    pub checkpoint_seconds: f64,
    /// Dataset folders.
    pub data: Vec<PathBuf>,
    /// Side the datasets were recorded at (what the environment must render for this policy).
    pub source_image_size: usize,
    /// Position normalisation.
    pub normalisation: Option<Normalisation>,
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
        match self {
            Preset::Paper => MactConfig::new(240, history, chunk, 512, 3200, ResNetConfig::new(64))
                .with_decoder_layers(1)
                .with_depth(depth),
            Preset::Cpu => {
                MactConfig::new(64, history, chunk, 128, 512, ResNetConfig::new(16).with_norm(NormKind::Batch))
                    .with_depth(depth)
            }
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

/// The loss of one batch: `(total, l1, kl)`, the latent sampled from the CVAE's posterior.
pub fn loss(model: &Mact, batch: &Batch, kl_weight: f64) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let noise = Tensor::random(
        [batch.windows, model.latent_dim()],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &batch.state.device(),
    );
    loss_with_noise(model, batch, kl_weight, noise)
}

/// [`loss`] with the reparameterisation noise given (`[B, latent]`): `z = mu + exp(logvar / 2) * noise`.
pub fn loss_with_noise(
    model: &Mact,
    batch: &Batch,
    kl_weight: f64,
    noise: Tensor<2>,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let features = model.encode_frames(batch.rgb.clone(), batch.depth.clone());
    let windows = features.windows(batch.index.clone(), batch.windows);
    let (mu, logvar) = model.posterior(batch.state.clone(), batch.actions.clone(), batch.pad.clone());
    let z = mu.clone() + (logvar.clone() * 0.5).exp() * noise;
    let pred = model.decode(windows, batch.state.clone(), z);
    let l1 = masked_l1(pred, batch.actions.clone(), batch.mask.clone());
    let kl = kl_divergence(mu, logvar);
    (l1.clone() + kl.clone() * kl_weight, l1, kl)
}

/// One optimizer step on `windows`. Returns the model and the batch's `(l1, kl, distinct
/// frames)`. (Splitting the batch over threads deadlocks in burn 0.22.1's autodiff: two
/// backward passes over one model's parameters take its graph locks in opposite orders.)
#[allow(clippy::too_many_arguments)]
pub fn train_step(
    model: Mact,
    optim: &mut burn::optim::ModuleOptimizer,
    sampler: &WindowSampler,
    windows: &[crate::data::Window],
    lr: f64,
    kl_weight: f64,
    rng: &mut Rng,
    device: &Device,
) -> (Mact, f64, f64, usize) {
    let batch = sampler.batch(windows, Some(rng), device);
    let (total, l1, kl) = loss(&model, &batch, kl_weight);
    let grads = GradientsParams::from_grads(total.backward(), &model);
    (optim.step(lr, model, grads), scalar(l1), scalar(kl), batch.frames)
}

/// Mean absolute error over the real (unpadded) actions.
pub fn masked_l1(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<3>) -> Tensor<1> {
    let err = (pred - target).abs() * mask.clone();
    err.sum() / (mask.sum() * 3.0)
}

/// The L1 with z = 0 (what the policy sees), no gradients: validation.
pub fn inference_l1(model: &Mact, batch: &Batch) -> f64 {
    let features = model.encode_frames(batch.rgb.clone(), batch.depth.clone());
    let windows = features.windows(batch.index.clone(), batch.windows);
    let z = Tensor::zeros([batch.windows, model.latent_dim()], &batch.state.device());
    let pred = model.decode(windows, batch.state.clone(), z);
    scalar(masked_l1(pred, batch.actions.clone(), batch.mask.clone()))
}

/// A one-element tensor's value.
pub fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data")[0] as f64
}

/// Episode split: every `1 / val_fraction`-th episode (at least one, and one left to train on)
/// is held out, chosen by a seeded shuffle.
pub fn split(episodes: usize, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut order: Vec<usize> = (0..episodes).collect();
    let mut rng = Rng::new(seed ^ 0x5EED_5717);
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let n_val =
        if episodes < 2 { 0 } else { ((episodes as f64 * val_fraction).round() as usize).clamp(1, episodes - 1) };
    let mut val = order[..n_val].to_vec();
    let mut train = order[n_val..].to_vec();
    val.sort_unstable();
    train.sort_unstable();
    (train, val)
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
    /// The loop state of the newest checkpoint, if there is one.
    pub fn state(&self) -> Option<LoopState> {
        let text = std::fs::read_to_string(self.checkpoint().join("state.json")).ok()?;
        serde_json::from_str(&text).ok()
    }
    /// A fingerprint of the newest checkpoint's weights (`fnv1a:` and 16 hex digits).
    pub fn fingerprint(&self) -> Result<String, TrainError> {
        let path = self.model();
        let bytes = std::fs::read(&path).map_err(|e| run_error(&path, e))?;
        Ok(format!("fnv1a:{:016x}", crate::fnv1a(&bytes)))
    }
    /// `metrics.csv`.
    pub fn metrics(&self) -> PathBuf {
        self.0.join("metrics.csv")
    }

    /// Reads `config.json`.
    pub fn load_config(&self) -> Result<TrainConfig, TrainError> {
        let path = self.config();
        let text = std::fs::read_to_string(&path).map_err(|e| run_error(&path, format!("not a training run ({e})")))?;
        serde_json::from_str(&text).map_err(|e| run_error(&path, format!("not a MACT training config: {e}")))
    }

    /// Loads the newest checkpoint's model onto `device`; the error names the file and says
    /// when it was made for another config.
    pub fn load_model(&self, config: &MactConfig, device: &Device) -> Result<Mact, TrainError> {
        let path = self.model();
        if !path.exists() {
            return Err(run_error(&path, "no checkpoint yet (train first)"));
        }
        config
            .init(device)
            .try_load_file(&path)
            .map_err(|e| run_error(&path, format!("does not fit the run's config.json (another config?): {e}")))
    }

    /// Writes the checkpoint atomically: into a fresh folder, then renamed over the old one.
    fn save(&self, model: &Mact, optim: &burn::optim::ModuleOptimizer, state: &LoopState) -> Result<(), TrainError> {
        let tmp = self.0.join("checkpoint.tmp");
        let old = self.0.join("checkpoint.old");
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| run_error(&tmp, e))?;
        model.clone().save_file(tmp.join("model.bpk")).map_err(|e| run_error(&tmp, e))?;
        optim.save(tmp.join("optimizer.bpk")).map_err(|e| run_error(&tmp, e))?;
        std::fs::write(tmp.join("state.json"), serde_json::to_string_pretty(state).unwrap())
            .map_err(|e| run_error(&tmp, e))?;
        let current = self.checkpoint();
        let _ = std::fs::remove_dir_all(&old);
        if current.exists() {
            std::fs::rename(&current, &old).map_err(|e| run_error(&current, e))?;
        }
        std::fs::rename(&tmp, &current).map_err(|e| run_error(&current, e))?;
        let _ = std::fs::remove_dir_all(&old);
        Ok(())
    }
}

/// What `train` reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainSummary {
    /// Optimizer steps in total.
    pub steps: u64,
    /// Epochs finished.
    pub epochs: usize,
    /// Training L1 of the first and the last logged epoch.
    pub first_l1: f64,
    /// Training L1 of the last epoch.
    pub last_l1: f64,
    /// Validation L1 (z = 0) of the last epoch.
    pub val_l1: Option<f64>,
    /// Windows per second in this session.
    pub samples_per_s: f64,
}

/// Options of one `train` call that are not part of the run's config.
pub struct TrainOptions {
    /// Continue the run in `out` from its newest checkpoint.
    pub resume: bool,
    /// Show progress bars.
    pub progress: bool,
    /// Where tensors live (flex CPU unless a GPU backend is built in and chosen).
    pub device: Device,
}

/// Trains (or resumes) the run in `out`.
pub fn train(out: &Path, config: TrainConfig, options: &TrainOptions) -> Result<TrainSummary, TrainError> {
    let run = RunDir(out.to_path_buf());
    let resuming = options.resume && run.checkpoint().join("state.json").exists();
    let mut config = if resuming {
        let saved = run.load_config()?;
        // A resumed run keeps its own settings except for how long it may still run.
        TrainConfig {
            epochs: config.epochs.max(saved.epochs),
            max_minutes: config.max_minutes,
            max_steps: config.max_steps,
            ..saved
        }
    } else {
        if run.config().exists() && !options.resume {
            return Err(run_error(
                &run.config(),
                "a run already exists here: pass --resume to continue it, or choose another --out",
            ));
        }
        config
    };
    if config.data.is_empty() {
        return Err(TrainError::Invalid("no dataset given (--data DIR[,DIR])".into()));
    }
    let m = &config.model;
    if m.history == 0 || m.chunk == 0 || m.d_model % m.n_heads != 0 || m.d_model % 4 != 0 {
        return Err(TrainError::Invalid(format!(
            "invalid model: T = {}, K = {}, d = {}, heads = {} (T, K >= 1; d divisible by 4 and by the heads)",
            m.history, m.chunk, m.d_model, m.n_heads
        )));
    }
    let store = FrameStore::load(&config.data, config.model.image_size, options.progress)?;
    let (train_eps, val_eps) = split(store.episodes.len(), config.val_fraction, config.seed);
    if config.normalisation.is_none() {
        config.normalisation = Some(Normalisation::compute(&config.data, &store, &train_eps, config.model.chunk)?);
    }
    config.source_image_size = store.source_size;
    std::fs::create_dir_all(out).map_err(|e| run_error(out, e))?;
    crate::atomic_write(&run.config(), config.to_string().as_bytes()).map_err(|e| run_error(&run.config(), e))?;
    let norm = config.normalisation.clone().expect("set above");
    let device = options.device.clone().autodiff();
    device.seed(config.seed);
    let mut model = config.model.init(&device);
    let mut optim = AdamWConfig::new().with_weight_decay(config.weight_decay as f32).init();
    let mut state = LoopState::default();
    if resuming {
        model = run.load_model(&config.model, &device)?;
        let opt_path = run.checkpoint().join("optimizer.bpk");
        optim = optim.load(&opt_path).map_err(|e| run_error(&opt_path, e))?;
        let state_path = run.checkpoint().join("state.json");
        let text = std::fs::read_to_string(&state_path).map_err(|e| run_error(&state_path, e))?;
        state = serde_json::from_str(&text).map_err(|e| run_error(&state_path, e))?;
    }
    let sampler = WindowSampler {
        store: &store,
        norm: &norm,
        history: config.model.history,
        chunk: config.model.chunk,
        depth: config.model.depth,
        share_frames: config.share_frames,
        augment: config.augment,
    };
    let train_frames: usize = train_eps.iter().map(|&e| store.episodes[e].len()).sum();
    let steps_per_epoch = train_frames.div_ceil(config.batch_size).max(1);
    let val_windows = sampler.all(&val_eps, 5);
    let mut metrics = open_metrics(&run.metrics(), resuming)?;
    let session = Instant::now();
    let seconds_before = state.seconds;
    let mut last_checkpoint = Instant::now();
    let (mut first_l1, mut last_l1, mut val_l1) = (None, f64::NAN, None);
    let mut samples = 0usize;
    let out_of_time = |state: &LoopState| {
        (config.max_minutes > 0.0 && state.seconds >= config.max_minutes * 60.0)
            || (config.max_steps > 0 && state.step >= config.max_steps)
    };
    let mut total_steps = (config.epochs * steps_per_epoch) as u64;
    if config.max_steps > 0 {
        total_steps = total_steps.min(config.max_steps);
    }
    let bar = crate::progress::bar(total_steps, "training", options.progress);
    bar.set_position(state.step.min(total_steps));
    while state.epoch < config.epochs && !out_of_time(&state) {
        let (mut sum_l1, mut sum_kl, mut n) = (0.0, 0.0, 0usize);
        let epoch_step0 = state.step as usize % steps_per_epoch;
        for _ in epoch_step0..steps_per_epoch {
            // Each step's draws (windows, augmentations, dropout, the CVAE's noise) follow from the
            // seed and the step alone, so a resumed run repeats an uninterrupted one exactly.
            let seed = step_seed(config.seed, state.step);
            device.seed(seed);
            let mut rng = Rng::new(seed);
            let windows = sampler.sample(&train_eps, config.batch_size, config.window_group, &mut rng);
            let (next, l1, kl, _) =
                train_step(model, &mut optim, &sampler, &windows, config.lr, config.kl_weight, &mut rng, &device);
            model = next;
            sum_l1 += l1;
            sum_kl += kl;
            n += 1;
            // (the epoch's and the run's last step are logged by the closing row, with the
            // validation L1)
            let closing = (state.step as usize + 1).is_multiple_of(steps_per_epoch)
                || (config.max_steps > 0 && state.step + 1 >= config.max_steps);
            if n == LOG_EVERY && !closing {
                let epoch =
                    state.epoch as f64 + (state.step as usize % steps_per_epoch + 1) as f64 / steps_per_epoch as f64;
                let (l1, kl) = (sum_l1 / n as f64, sum_kl / n as f64);
                first_l1.get_or_insert(l1);
                let row = MetricsRow { epoch, step: state.step + 1, seconds: state.seconds, l1, kl, val_l1: None };
                row.write(&mut metrics).map_err(|e| run_error(&run.metrics(), e))?;
                (sum_l1, sum_kl, n) = (0.0, 0.0, 0);
            }
            samples += windows.len();
            state.step += 1;
            state.seconds = seconds_before + session.elapsed().as_secs_f64();
            bar.inc(1);
            bar.set_message(format!(
                "epoch {} l1 {l1:.4} kl {kl:.3} {:.1} samples/s",
                state.epoch + 1,
                samples as f64 / session.elapsed().as_secs_f64()
            ));
            if out_of_time(&state) {
                break;
            }
            if last_checkpoint.elapsed().as_secs_f64() > config.checkpoint_seconds {
                run.save(&model, &optim, &state)?;
                last_checkpoint = Instant::now();
            }
        }
        let finished_epoch = (state.step as usize).is_multiple_of(steps_per_epoch);
        if finished_epoch {
            state.epoch += 1;
        }
        if n > 0 {
            let l1 = sum_l1 / n as f64;
            first_l1.get_or_insert(l1);
            last_l1 = l1;
            let v = validate(&model.valid(), &sampler, &val_windows, &options.device);
            val_l1 = v;
            if let Some(v) = v {
                state.best_val_l1 = Some(state.best_val_l1.map_or(v, |b: f64| b.min(v)));
            }
            // A run stopped mid-epoch (minutes or steps) logs the fraction it reached.
            let into_epoch = (state.step as usize % steps_per_epoch) as f64 / steps_per_epoch as f64;
            let row = MetricsRow {
                epoch: state.epoch as f64 + into_epoch,
                step: state.step,
                seconds: state.seconds,
                l1,
                kl: sum_kl / n as f64,
                val_l1: v,
            };
            row.write(&mut metrics).map_err(|e| run_error(&run.metrics(), e))?;
        }
        run.save(&model, &optim, &state)?;
        last_checkpoint = Instant::now();
    }
    bar.finish_and_clear();
    crate::plot::loss_curve(&run.metrics(), &out.join("loss.png")).map_err(|e| run_error(&out.join("loss.png"), e))?;
    Ok(TrainSummary {
        steps: state.step,
        epochs: state.epoch,
        first_l1: first_l1.unwrap_or(f64::NAN),
        last_l1,
        val_l1,
        samples_per_s: samples as f64 / session.elapsed().as_secs_f64().max(1e-9),
    })
}

/// The seed of a step's random draws.
fn step_seed(seed: u64, step: u64) -> u64 {
    Rng::new(seed ^ step.wrapping_mul(0xD1B5_4A32_D192_ED03)).next_u64()
}

/// Training rows are written every `LOG_EVERY` steps and at each epoch's end (the latter with
/// the validation L1).
const LOG_EVERY: usize = 50;

/// One line of `metrics.csv`.
struct MetricsRow {
    epoch: f64,
    step: u64,
    seconds: f64,
    l1: f64,
    kl: f64,
    val_l1: Option<f64>,
}

impl MetricsRow {
    fn write(&self, w: &mut impl Write) -> std::io::Result<()> {
        let val = self.val_l1.map_or(String::new(), |v| format!("{v:.6}"));
        writeln!(w, "{:.3},{},{:.1},{:.6},{:.6},{val}", self.epoch, self.step, self.seconds, self.l1, self.kl)?;
        w.flush()
    }
}

fn open_metrics(path: &Path, append: bool) -> Result<std::io::BufWriter<std::fs::File>, TrainError> {
    let exists = append && path.exists();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(exists)
        .write(true)
        .truncate(!exists)
        .open(path)
        .map_err(|e| run_error(path, e))?;
    let mut w = std::io::BufWriter::new(file);
    if !exists {
        writeln!(w, "epoch,step,seconds,train_l1,train_kl,val_l1").map_err(|e| run_error(path, e))?;
    }
    Ok(w)
}

/// Mean inference L1 over `windows` (batches of 32), or None without validation episodes.
fn validate(model: &Mact, sampler: &WindowSampler, windows: &[crate::data::Window], device: &Device) -> Option<f64> {
    if windows.is_empty() {
        return None;
    }
    let device = device.clone().without_autodiff();
    let (mut sum, mut n) = (0.0, 0usize);
    for chunk in windows.chunks(32) {
        let batch = sampler.batch(chunk, None, &device);
        sum += inference_l1(model, &batch) * chunk.len() as f64;
        n += chunk.len();
    }
    Some(sum / n as f64)
}
