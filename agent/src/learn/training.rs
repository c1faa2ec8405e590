//! `mact train`: AdamW on the loss of [`super::loss`], seeded augmentations, validation each
//! epoch (of the weights' moving average when the run keeps one), atomic resumable checkpoints,
//! `metrics.csv` and `loss.png`. [`train`] is three parts: [`prepare`] (config, data,
//! normalisation), [`resume`] (model, optimizer, loop state, moving average) and one epoch at a
//! time ([`Trainer::epoch`]).

use super::data::frames::{DataError, FrameStore};
use super::data::normalise::Normalisation;
use super::data::windows::{Window, WindowSampler};
use super::ema::Ema;
use super::kernels::TrainingOptimizer;
use super::loss::{inference_chunks, masked_l1, scalar};
use super::model::Mact;
use super::step::{StepInput, Workers, train_step_prefetching};
use crate::learn::config::TrainConfig;
use crate::run::metrics::{MetricsRow, MetricsWriter};
use crate::run::{ExecutionMode, LoopState, RunDir, RunError, run_error};
use burn::optim::AdamWConfig;
use burn::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;
use tissue_scan_core::rng::Rng;

/// Errors of training; each names its file or setting.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Data preparation.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A run file.
    #[error(transparent)]
    Run(#[from] RunError),
    /// Settings that cannot work.
    #[error("{0}")]
    Invalid(String),
}

/// The training optimizer: AdamW with `weight_decay` for parameters on `device`, over the whole
/// model at once on flex ([`TrainingOptimizer`]).
pub fn optimizer(weight_decay: f64, device: &Device) -> TrainingOptimizer {
    TrainingOptimizer::new(AdamWConfig::new().with_weight_decay(weight_decay as f32), device)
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

/// What `train` reports (`mact train --json` prints it).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct TrainSummary {
    /// Optimizer steps in total.
    pub steps: u64,
    /// Epochs finished.
    pub epochs: usize,
    /// Training L1 of the first logged row of this session.
    pub first_l1: f64,
    /// Training L1 of the last epoch.
    pub last_l1: f64,
    /// Validation L1 (z = 0) of the last epoch.
    pub val_l1: Option<f64>,
    /// Windows per second in this session.
    pub samples_per_s: f64,
    /// Best validation rollout score so far (the weights in `best/`).
    pub best_rollout_score: Option<f64>,
}

/// The mean outcome of one round of validation rollouts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RolloutScore {
    /// Mean score.
    pub score: f64,
    /// Share of episodes that succeeded.
    pub success: f64,
    /// Episodes that finished.
    pub episodes: usize,
}

/// Scores the network being trained by rolling it out (in inference mode): given by the caller,
/// since the rollouts (servers, the policy) live above training. `Err` is reported and the
/// training goes on.
pub trait RolloutJudge {
    /// Rolls `model` out executing its chunks in `mode` and scores it.
    fn judge(&mut self, model: &Mact, mode: ExecutionMode) -> Result<RolloutScore, String>;
    /// The first validation seed, for `best.json`.
    fn first_seed(&self) -> u64;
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

/// Training rows are written every `LOG_EVERY` steps and at each epoch's end (the latter with
/// the validation L1).
const LOG_EVERY: usize = 50;

/// A run ready to train: its config as it will be saved, and its data.
pub struct Prepared {
    /// The run's folder.
    pub run: RunDir,
    /// The config (the saved one when resuming, with the new limits).
    pub config: TrainConfig,
    /// Whether a checkpoint is continued.
    pub resuming: bool,
    /// The decoded frames.
    pub store: FrameStore,
    /// Training episodes.
    pub train_episodes: Vec<usize>,
    /// Validation episodes.
    pub val_episodes: Vec<usize>,
}

/// Checks the settings, loads the data, computes the normalisation and saves `config.json`.
pub fn prepare(out: &Path, config: TrainConfig, options: &TrainOptions) -> Result<Prepared, TrainError> {
    let run = RunDir(out.to_path_buf());
    let resuming = options.resume && run.has_checkpoint();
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
        if run.exists() && !options.resume {
            return Err(run_error(
                &run.config(),
                "a run already exists here: pass --resume to continue it, or choose another --out",
            )
            .into());
        }
        config
    };
    if config.data.is_empty() {
        return Err(TrainError::Invalid("no dataset given (--data DIR[,DIR])".into()));
    }
    let m = &config.model;
    for (flag, stride) in [("--frame-stride", m.frame_stride), ("--position-stride", m.position_stride)] {
        if stride == 0 {
            return Err(TrainError::Invalid(format!("invalid `{flag}` 0: at least 1")));
        }
    }
    if m.history == 0 || m.chunk == 0 || m.d_model % m.n_heads != 0 || m.d_model % 4 != 0 {
        return Err(TrainError::Invalid(format!(
            "invalid model: T = {}, K = {}, d = {}, heads = {} (T, K >= 1; d divisible by 4 and by the heads)",
            m.history, m.chunk, m.d_model, m.n_heads
        )));
    }
    if !(0.0..=1.0).contains(&config.lr_floor) {
        return Err(TrainError::Invalid(format!(
            "invalid `--lr-floor` {}: a share of --lr in [0, 1]",
            config.lr_floor
        )));
    }
    if !(config.lr > 0.0 && config.lr.is_finite()) {
        return Err(TrainError::Invalid(format!("invalid `--lr` {}: a positive learning rate", config.lr)));
    }
    if !(0.0..1.0).contains(&config.ema_decay) {
        return Err(TrainError::Invalid(format!("ema_decay {} must be in [0, 1)", config.ema_decay)));
    }
    let store = training_frames(&config.data, &config, options.progress)?;
    let (train_episodes, val_episodes) = split(store.episodes.len(), config.val_fraction, config.seed);
    if config.normalisation.is_none() {
        config.normalisation = Some(Normalisation::compute(&config.data, &store, &train_episodes, config.model.chunk)?);
    }
    config.source_image_size = store.source_size;
    run.save_config(&config)?;
    Ok(Prepared { run, config, resuming, store, train_episodes, val_episodes })
}

/// The frames of `roots` as `config` trains on them: decoded at its image size, without the
/// idle frames when it trims them (the training data, and DAgger's new states judged alike).
pub fn training_frames(roots: &[PathBuf], config: &TrainConfig, progress: bool) -> Result<FrameStore, TrainError> {
    let mut store = FrameStore::load(roots, config.model.image_size, progress)?;
    if config.trim_idle {
        let dropped = store.drop_idle_frames(config.model.chunk);
        if progress {
            let total = dropped + store.trained_frames();
            eprintln!("trim_idle: {dropped} of {total} frames keep the tip still (idle), not trained on");
        }
        if store.trained_frames() == 0 {
            return Err(TrainError::Invalid("trim_idle: every frame of the data keeps the tip still".into()));
        }
    }
    Ok(store)
}

/// What a session of training starts from.
pub struct Start {
    /// The network.
    pub model: Mact,
    /// Its optimizer.
    pub optim: TrainingOptimizer,
    /// Steps, epochs, seconds.
    pub state: LoopState,
    /// The moving average of its weights (runs with `ema_decay > 0`).
    pub ema: Option<Ema>,
}

/// The model, optimizer, loop state and moving average to start from: fresh (the init seeded by
/// the run's seed, the average at the init) or the newest checkpoint's.
pub fn resume(prepared: &Prepared, device: &burn::prelude::Device) -> Result<Start, TrainError> {
    let config = &prepared.config;
    device.seed(config.seed);
    let model = config.model.init(device);
    let optim = optimizer(config.weight_decay, device);
    let run = &prepared.run;
    let averaged = config.ema_decay > 0.0;
    if !prepared.resuming {
        let model = match &config.init_from {
            Some(weights) => run.load_model_file(&config.model, weights, device)?,
            None => model,
        };
        let ema = averaged.then(|| Ema::new(&model));
        return Ok(Start { model, optim, state: LoopState::default(), ema });
    }
    let model = run.load_model(&config.model, device)?;
    let ema = match run.load_ema(&model)? {
        Some(average) => Some(Ema::resumed(average)),
        None => averaged.then(|| Ema::new(&model)),
    };
    Ok(Start { model, optim: run.load_optimizer(optim)?, state: run.load_state()?, ema })
}

/// The loop's working state over one session.
pub struct Trainer<'a, 'j> {
    config: &'a TrainConfig,
    run: &'a RunDir,
    sampler: WindowSampler<'a>,
    train_episodes: &'a [usize],
    val_windows: Vec<Window>,
    steps_per_epoch: usize,
    metrics: MetricsWriter,
    device: Device,
    inference_device: Device,
    session: Instant,
    seconds_before: f64,
    last_checkpoint: Instant,
    samples: usize,
    workers: Workers,
    judge: Option<&'j mut dyn RolloutJudge>,
    bar: indicatif::ProgressBar,
    /// The model being trained (taken and put back by each step).
    pub model: Option<Mact>,
    /// Its optimizer.
    pub optim: TrainingOptimizer,
    /// The moving average of its weights, when the run keeps one.
    pub ema: Option<Ema>,
    /// Steps, epochs, seconds.
    pub state: LoopState,
    /// Training L1 of the first row written this session.
    pub first_l1: Option<f64>,
    /// Training L1 of the last epoch (or part of one) finished.
    pub last_l1: f64,
    /// Validation L1 of the last epoch.
    pub val_l1: Option<f64>,
}

impl Trainer<'_, '_> {
    fn out_of_time(&self) -> bool {
        (self.config.max_minutes > 0.0 && self.state.seconds >= self.config.max_minutes * 60.0)
            || (self.config.max_steps > 0 && self.state.step >= self.config.max_steps)
    }

    /// The share of the run's budget spent: of its steps, else its minutes, else its epochs.
    fn progress(&self) -> f64 {
        if self.config.max_steps > 0 {
            self.state.step as f64 / self.config.max_steps as f64
        } else if self.config.max_minutes > 0.0 {
            self.state.seconds / (self.config.max_minutes * 60.0)
        } else {
            self.state.step as f64 / (self.config.epochs * self.steps_per_epoch) as f64
        }
    }

    /// Whether another epoch is to run.
    pub fn more(&self) -> bool {
        self.state.epoch < self.config.epochs && !self.out_of_time()
    }

    /// Runs the rest of the current epoch (or until the time or step limit), logs it with the
    /// validation L1 and checkpoints.
    pub fn epoch(&mut self) -> Result<(), TrainError> {
        let config = self.config;
        let steps_per_epoch = self.steps_per_epoch;
        let (mut sum_l1, mut sum_kl, mut n) = (0.0, 0.0, 0usize);
        let epoch_step0 = self.state.step as usize % steps_per_epoch;
        // Each step's draws (windows, augmentations, dropout, the CVAE's noise) follow from the
        // seed and the step alone, so a resumed run repeats an uninterrupted one exactly, and the
        // next step's input can be built while this one runs.
        let latent_dim = self.config.model.latent_dim;
        let (sampler, episodes, parts, device) =
            (self.sampler.clone(), self.train_episodes, self.workers.len(), self.device.clone());
        let input_for = |step: u64| {
            let seed = step_seed(config.seed, step);
            StepInput::sampled(
                &sampler,
                episodes,
                config.batch_size,
                config.window_group,
                seed,
                parts,
                latent_dim,
                &device,
            )
        };
        let mut pending = None;
        for epoch_step in epoch_step0..steps_per_epoch {
            let step = self.state.step;
            let input = pending.take().unwrap_or_else(|| input_for(step));
            let windows = input.windows();
            let last = epoch_step + 1 == steps_per_epoch || (config.max_steps > 0 && step + 1 >= config.max_steps);
            let model = self.model.take().expect("a model between steps");
            let lr = config.lr_at(self.progress());
            let (next, stats, prefetched) = train_step_prefetching(
                model,
                &mut self.optim,
                input,
                (!last).then_some(|| input_for(step + 1)),
                lr,
                config.kl_weight,
                step_seed(config.seed, step),
                &self.workers,
            );
            pending = prefetched;
            let (l1, kl) = (stats.l1, stats.kl);
            if let Some(ema) = &mut self.ema {
                ema.update(&next, config.ema_decay, step + 1);
            }
            self.model = Some(next);
            sum_l1 += l1;
            sum_kl += kl;
            n += 1;
            // (the epoch's and the run's last step are logged by the closing row, with the
            // validation L1)
            let closing = (self.state.step as usize + 1).is_multiple_of(steps_per_epoch)
                || (config.max_steps > 0 && self.state.step + 1 >= config.max_steps);
            // A row also where validation rollouts are due, so they run at their step.
            let rollouts_due = config.rollout_every > 0 && (self.state.step + 1).is_multiple_of(config.rollout_every);
            if (n == LOG_EVERY || rollouts_due) && !closing {
                let epoch = self.state.epoch as f64
                    + (self.state.step as usize % steps_per_epoch + 1) as f64 / steps_per_epoch as f64;
                let (train_l1, train_kl) = (sum_l1 / n as f64, sum_kl / n as f64);
                self.first_l1.get_or_insert(train_l1);
                let step = self.state.step + 1;
                let rollout_score = self.judge_if_due(step, false)?;
                let row = MetricsRow {
                    epoch,
                    step,
                    seconds: self.seconds_now(),
                    train_l1,
                    train_kl,
                    val_l1: None,
                    rollout_score,
                    val_mm: Vec::new(),
                };
                self.metrics.write(&row)?;
                (sum_l1, sum_kl, n) = (0.0, 0.0, 0);
            }
            self.samples += windows;
            self.state.step += 1;
            self.state.seconds = self.seconds_now();
            self.bar.inc(1);
            self.bar.set_message(format!(
                "epoch {} l1 {l1:.4} kl {kl:.3} {:.1} samples/s",
                self.state.epoch + 1,
                self.samples as f64 / self.session.elapsed().as_secs_f64()
            ));
            if self.out_of_time() {
                break;
            }
            if self.last_checkpoint.elapsed().as_secs_f64() > config.checkpoint_seconds {
                self.checkpoint()?;
            }
        }
        if (self.state.step as usize).is_multiple_of(steps_per_epoch) {
            self.state.epoch += 1;
        }
        if n > 0 {
            let train_l1 = sum_l1 / n as f64;
            self.first_l1.get_or_insert(train_l1);
            self.last_l1 = train_l1;
            let validation = validate(&self.judged_model(), &self.sampler, &self.val_windows, &self.inference_device);
            let (v, val_mm) = match validation {
                Some((l1, per_k)) => (Some(l1), per_k),
                None => (None, Vec::new()),
            };
            self.val_l1 = v;
            if let Some(v) = v {
                self.state.best_val_l1 = Some(self.state.best_val_l1.map_or(v, |b: f64| b.min(v)));
            }
            // The run's last row always has rollouts (when they are on), so `best/` has seen
            // the final weights.
            let rollout_score = self.judge_if_due(self.state.step, !self.more())?;
            // A run stopped mid-epoch (minutes or steps) logs the fraction it reached.
            let into_epoch = (self.state.step as usize % steps_per_epoch) as f64 / steps_per_epoch as f64;
            let row = MetricsRow {
                epoch: self.state.epoch as f64 + into_epoch,
                step: self.state.step,
                seconds: self.seconds_now(),
                train_l1,
                train_kl: sum_kl / n as f64,
                val_l1: v,
                rollout_score,
                val_mm,
            };
            self.metrics.write(&row)?;
        }
        self.checkpoint()
    }

    /// Training seconds of the run so far (rollout validation included: it is part of the cost).
    fn seconds_now(&self) -> f64 {
        self.seconds_before + self.session.elapsed().as_secs_f64()
    }

    /// Rolls the network out at the rows of multiples of `rollout_every` (a row is written at
    /// each) and at the run's `last` row, in the run's execution and each of `rollout_also`,
    /// keeping it in that execution's best folder when it beats the best so far there; its score
    /// in the run's own execution.
    fn judge_if_due(&mut self, step: u64, last: bool) -> Result<Option<f64>, TrainError> {
        let every = self.config.rollout_every;
        let due = every > 0 && (last || step.is_multiple_of(every));
        if !due || self.judge.is_none() {
            return Ok(None);
        }
        let model = self.judged_model();
        let primary = self.config.rollout_execution;
        let mut modes = vec![primary];
        modes.extend(self.config.rollout_also.iter().filter(|m| **m != primary));
        modes.dedup();
        let mut primary_score = None;
        for mode in modes {
            let judge = self.judge.as_deref_mut().expect("checked above");
            self.bar.set_message(format!("step {step}: validation rollouts ({mode})"));
            let result = match judge.judge(&model, mode) {
                Ok(r) => r,
                Err(e) => {
                    self.bar.println(format!("mact: validation rollouts ({mode}) at step {step} failed: {e}"));
                    continue;
                }
            };
            if self.state.best_score(mode, primary).is_none_or(|b| result.score > b) {
                let record = crate::run::BestRecord {
                    step,
                    score: result.score,
                    success: result.success,
                    episodes: result.episodes,
                    seed: judge.first_seed(),
                    execution: mode,
                };
                let dir = if mode == primary { self.run.best() } else { self.run.best_also(mode) };
                self.run.save_best(&model, &record, &dir)?;
                self.state.set_best_score(mode, primary, result.score);
            }
            let best = self.state.best_score(mode, primary);
            self.bar.println(format!(
                "step {step}: validation rollouts ({mode}) score {:.1} (success {:.0}%, {} episodes; best {:.1})",
                result.score,
                result.success * 100.0,
                result.episodes,
                best.unwrap_or(f64::NAN)
            ));
            if mode == primary {
                primary_score = Some(result.score);
            }
        }
        Ok(primary_score)
    }

    /// The network that validation judges and `best/` keeps: the moving average when the run
    /// keeps one, else the weights, in inference mode.
    fn judged_model(&self) -> Mact {
        match &self.ema {
            Some(ema) => ema.model().clone(),
            None => self.model.as_ref().expect("a model between steps").valid(),
        }
    }

    fn checkpoint(&mut self) -> Result<(), TrainError> {
        let model = self.model.as_ref().expect("a model between steps");
        self.run.save(model, self.ema.as_ref().map(Ema::model), &self.optim, &self.state)?;
        self.last_checkpoint = Instant::now();
        Ok(())
    }
}

/// Trains (or resumes) the run in `out`, without rollout validation.
pub fn train(out: &Path, config: TrainConfig, options: &TrainOptions) -> Result<TrainSummary, TrainError> {
    train_judged(prepare(out, config, options)?, options, None)
}

/// Trains a prepared run; with a judge (and `rollout_every > 0`), rolls the network out every
/// `rollout_every` steps and at the end, and keeps the best weights in `best/`.
pub fn train_judged(
    prepared: Prepared,
    options: &TrainOptions,
    judge: Option<&mut dyn RolloutJudge>,
) -> Result<TrainSummary, TrainError> {
    let device = options.device.clone().autodiff();
    let Start { model, optim, state, ema } = resume(&prepared, &device)?;
    let config = &prepared.config;
    let norm = config.normalisation.clone().expect("set by prepare");
    let sampler = WindowSampler {
        store: &prepared.store,
        norm: &norm,
        model: &config.model,
        memory_grad: config.memory_grad,
        share_frames: config.share_frames,
        augment: config.augment,
        augment_scope: config.augment_scope,
        shift: config.shift,
    };
    let train_frames: usize = prepared.train_episodes.iter().map(|&e| prepared.store.episodes[e].steps.len()).sum();
    let steps_per_epoch = train_frames.div_ceil(config.batch_size).max(1);
    let mut total_steps = (config.epochs * steps_per_epoch) as u64;
    if config.max_steps > 0 {
        total_steps = total_steps.min(config.max_steps);
    }
    let bar = crate::progress::bar(total_steps, "training", options.progress);
    bar.set_position(state.step.min(total_steps));
    let mut trainer = Trainer {
        config,
        run: &prepared.run,
        val_windows: sampler.all(&prepared.val_episodes, 5),
        sampler,
        train_episodes: &prepared.train_episodes,
        steps_per_epoch,
        metrics: MetricsWriter::open(&prepared.run.metrics(), prepared.resuming, config.model.chunk)?,
        device,
        inference_device: options.device.clone(),
        session: Instant::now(),
        seconds_before: state.seconds,
        last_checkpoint: Instant::now(),
        samples: 0,
        workers: Workers::new(config.workers),
        judge,
        bar,
        model: Some(model),
        optim,
        ema,
        state,
        first_l1: None,
        last_l1: f64::NAN,
        val_l1: None,
    };
    while trainer.more() {
        trainer.epoch()?;
    }
    trainer.bar.finish_and_clear();
    let plot = prepared.run.loss_plot();
    super::plot::loss_curve(&prepared.run.metrics(), &plot).map_err(|e| run_error(&plot, e))?;
    Ok(TrainSummary {
        steps: trainer.state.step,
        epochs: trainer.state.epoch,
        first_l1: trainer.first_l1.unwrap_or(f64::NAN),
        last_l1: trainer.last_l1,
        val_l1: trainer.val_l1,
        samples_per_s: trainer.samples as f64 / trainer.session.elapsed().as_secs_f64().max(1e-9),
        best_rollout_score: trainer.state.best_rollout_score,
    })
}

/// The inference L1 (z = 0, normalised) of `model` over every window of `episodes` of `store`,
/// with `config`'s T, K and normalisation; None without windows. (DAgger's "did the retraining
/// learn the new states".)
pub fn l1_on_episodes(
    model: &Mact,
    config: &TrainConfig,
    store: &FrameStore,
    episodes: &[usize],
    device: &Device,
) -> Option<f64> {
    let norm = config.normalisation.clone()?;
    let sampler = WindowSampler {
        store,
        norm: &norm,
        model: &config.model,
        memory_grad: config.memory_grad,
        share_frames: config.share_frames,
        augment: 0.0,
        augment_scope: config.augment_scope,
        shift: 0,
    };
    validate(model, &sampler, &sampler.all(episodes, 1), device).map(|(l1, _)| l1)
}

/// The seed of a step's random draws.
fn step_seed(seed: u64, step: u64) -> u64 {
    Rng::new(seed ^ step.wrapping_mul(0xD1B5_4A32_D192_ED03)).next_u64()
}

/// Mean inference L1 over `windows` (batches of 32), and per chunk step k in millimetres of tip
/// position (the normalised error times the offsets' scale, averaged over the axes); None
/// without validation episodes.
fn validate(model: &Mact, sampler: &WindowSampler, windows: &[Window], device: &Device) -> Option<(f64, Vec<f64>)> {
    if windows.is_empty() {
        return None;
    }
    let device = device.clone().without_autodiff();
    let k = sampler.model.chunk;
    let scale = sampler.norm.offset_std.map(|s| s as f64 * 1000.0);
    let (mut sum, mut n) = (0.0, 0usize);
    let (mut mm, mut real) = (vec![0.0; k], vec![0usize; k]);
    for chunk in windows.chunks(32) {
        let batch = sampler.batch(chunk, None, &device);
        let pred = inference_chunks(model, &batch);
        let floats = |t: Tensor<3>| t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data");
        let (p, a, m) = (floats(pred.clone()), floats(batch.actions.clone()), floats(batch.mask.clone()));
        sum += scalar(masked_l1(pred, batch.actions.clone(), batch.mask.clone())) * chunk.len() as f64;
        n += chunk.len();
        // `m` has one entry per (window, chunk step); `p` and `a` three.
        for i in (0..m.len()).filter(|&i| m[i] > 0.0) {
            let step = i % k;
            mm[step] +=
                (0..3).map(|axis| (p[3 * i + axis] - a[3 * i + axis]).abs() as f64 * scale[axis]).sum::<f64>() / 3.0;
            real[step] += 1;
        }
    }
    let per_k = mm.iter().zip(&real).map(|(e, &r)| e / r.max(1) as f64).collect();
    Some((sum / n as f64, per_k))
}
