//! `mact dagger`: interactive imitation (DAgger, Ross et al. 2011) through the server's expert.
//! From a trained run, each round rolls the current policy out on fresh training seeds (the
//! expert acting instead with probability beta, decaying per round), labels every visited state
//! with the expert's chunk from it ([`rollout`]), appends the episodes to one LeRobot-layout
//! dataset, retrains warm-started on demonstrations + all labels, and scores the new network on
//! validation seeds. Everything is on disk as it finishes (each episode, the round's checkpoints,
//! `rounds.csv`, `dagger.json`), so `--resume` continues in the round and phase it stopped in.
//!
//! ```text
//! OUT/dagger.json     the plan, the source run, every finished round
//! OUT/rounds.csv      one row per round (score, labels, loss on the new states, compute)
//! OUT/rounds.png      validation score vs round and vs labelled frames
//! OUT/data/           the labelled episodes of every round (`dagger.round`, `dagger.expert_acted`)
//! OUT/round-RR/       round RR's training run (its `last` weights are the round's policy)
//! ```
//!
//! The run's policy is the round that scored best on the validation seeds
//! ([`DaggerState::best_round`]): a later round can be worse.

pub mod report;
pub mod rollout;

use crate::demos::dataset::{Dataset, Recording, check_seeds_unused};
use crate::eval::policy::{Execution, Policy};
use crate::eval::queue::WorkQueue;
use crate::eval::servers::client_options;
use crate::eval::validation::{EVALUATION_SEEDS, ValidationRollouts};
use crate::learn::config::TrainConfig;
use crate::learn::training::{RolloutJudge, TrainOptions, l1_on_episodes, prepare, train_judged, training_frames};
use crate::run::{RunDir, Weights, fingerprint_of};
use burn::prelude::*;
use rollout::{Mixture, labelled_episode};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;
use tissue_scan_client::EnvClient;
use tissue_scan_core::EnvConfig;

/// beta of round 0 by default. MACT T = 5 on raster/1, 4 rounds of 20 episodes and 700 steps, 50
/// held-out seeds: beta 0.5 halving a round gave rounds that fell as the policy drove more
/// (round 3 at 59.0, 24.8 with the expert before it followed a probe that rejoined its path),
/// and labels the network could not fit (L1 on a round's new states 0.35 -> 1.2 over the
/// rounds); beta 0.8 decaying by 0.8 kept that L1 at 0.19-0.34 and its rounds scored 83.3 /
/// 77.3 / 70.6 / 89.7 (see docs/agent.md).
pub const DEFAULT_BETA: f64 = 0.8;
/// beta's decay a round by default (see [`DEFAULT_BETA`]).
pub const DEFAULT_BETA_DECAY: f64 = 0.8;
/// Retraining's learning rate as a share of the network's, by default. ACT on contour/1 (its BC
/// network 90.2 on the 10 validation seeds): warm-started on the demonstrations alone, with no
/// label added, for 1,950 steps at the network's 1e-4 it fell to 53.5 / 62.2 / 79.3 (steps 650 /
/// 1,300 / 1,950), and a DAgger round at that rate to 48-60; at 2e-5 it held 85.2 / 92.6 while
/// its training L1 still fell (0.118 -> 0.097). A fresh AdamW takes near full-size steps on every
/// parameter at first, which shakes a converged policy (see docs/agent.md).
pub const DEFAULT_LR_SCALE: f64 = 0.2;

/// Validation episodes after each round, by default. Ten left the choice of round to chance:
/// their 95% interval is about +-20 points on raster, wider than the spread between rounds. MACT
/// T = 5 + DAgger on raster/5 validated 64.7 / 43.5 / 53.2 / 60.6 over its rounds on 10 seeds
/// and so kept round 0, while the 50 held-out seeds scored its rounds 53.8 / 51.4 / 53.1 / 71.2;
/// 50 episodes narrow the interval to about +-8 at ~25 s more a round (docs/agent.md).
pub const DEFAULT_VAL_EPISODES: usize = 50;

/// What a DAgger run does (saved in `dagger.json`; a resumed run must ask the same, apart from
/// its validation: see [`run`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DaggerPlan {
    /// Rounds.
    pub rounds: usize,
    /// Labelled episodes per round.
    pub episodes: usize,
    /// Optimizer steps of retraining per round (warm-started from the last round's network).
    pub steps: u64,
    /// beta of round 0: the probability that the expert acts at a step.
    pub beta: f64,
    /// beta of round i is `beta * beta_decay^i`.
    pub beta_decay: f64,
    /// Seed of the first DAgger episode (episode i: seed + i); disjoint from the demonstrations',
    /// validation's and evaluation's.
    pub seed: u64,
    /// How the policy executes its chunks in the rollouts.
    pub execution: Execution,
    /// Which weights of the source run round 0 starts from.
    pub weights: Weights,
    /// Validation episodes scored after each round (seeds `val_seed..`).
    pub val_episodes: usize,
    /// Seed of the first validation episode.
    pub val_seed: u64,
    /// Also validate each round with the temporal ensemble at this decay: the policies that
    /// execute with it take the round it scores best (a run saved before this setting has none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_ensemble_decay: Option<f64>,
    /// Retraining's learning rate as a share of the source network's (a run saved before this
    /// setting read as 1: it retrained at the network's rate).
    #[serde(default = "unscaled")]
    pub lr_scale: f64,
    /// Retraining skips every frame whose expert label keeps the tip still
    /// ([`FrameStore::drop_idle_frames`](crate::learn::data::frames::FrameStore::drop_idle_frames)),
    /// the only rule now. A run saved before it reads as false: it trained on the still labels
    /// that came before a moving one (after the expert had finished, the policy's steps move the
    /// probe and the expert's labels bring it back), which taught MACT on contour to stay put.
    #[serde(default)]
    pub skip_still_labels: bool,
}

fn unscaled() -> f64 {
    1.0
}

impl DaggerPlan {
    /// Whether `other` is this plan with another validation (episodes or seeds): validation
    /// steers no round (each starts from the previous round's last weights), so the rounds
    /// stay and only their scores need judging again.
    pub fn differs_only_in_validation(&self, other: &DaggerPlan) -> bool {
        let with_validation_of_other = DaggerPlan {
            val_episodes: other.val_episodes,
            val_seed: other.val_seed,
            val_ensemble_decay: other.val_ensemble_decay,
            ..self.clone()
        };
        with_validation_of_other == *other
    }

    /// beta of `round`.
    pub fn beta_of(&self, round: usize) -> f64 {
        self.beta * self.beta_decay.powi(round as i32)
    }

    /// Seeds of every DAgger episode of the plan.
    fn seeds(&self) -> std::ops::Range<u64> {
        self.seed..self.seed + (self.rounds * self.episodes) as u64
    }
}

/// One finished round (a row of `rounds.csv`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RoundRecord {
    /// Round (0-based).
    pub round: usize,
    /// Its beta.
    pub beta: f64,
    /// Episodes labelled this round.
    pub episodes: usize,
    /// Labelled frames over all rounds so far.
    pub labelled_frames: usize,
    /// Share of this round's steps the expert acted.
    pub expert_share: f64,
    /// Mean score of this round's (mixed) rollouts.
    pub rollout_score: f64,
    /// L1 (normalised, z = 0) of the round's starting network on this round's new states.
    pub new_states_l1_before: f64,
    /// The same after the round's retraining.
    pub new_states_l1_after: f64,
    /// Optimizer steps of retraining over all rounds so far.
    pub train_steps: u64,
    /// Mean validation score of the retrained network.
    pub val_score: f64,
    /// Its success rate.
    pub val_success: f64,
    /// Its mean validation score with the temporal ensemble (plans with `val_ensemble_decay`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_score_ensemble: Option<f64>,
    /// Wall seconds of this round's labelled rollouts, retraining and validation (2 cores).
    pub rollout_seconds: f64,
    /// Retraining.
    pub train_seconds: f64,
    /// Validation.
    pub validation_seconds: f64,
    /// The temporal ensemble's validation (plans with `val_ensemble_decay`): the rows that
    /// execute with it count this instead of `validation_seconds`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_seconds_ensemble: Option<f64>,
}

impl RoundRecord {
    /// Wall seconds the round took: its labelled rollouts, retraining and every validation.
    pub fn seconds(&self) -> f64 {
        self.rollout_seconds
            + self.train_seconds
            + self.validation_seconds
            + self.validation_seconds_ensemble.unwrap_or(0.0)
    }
}

/// `dagger.json`.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct DaggerState {
    /// The run DAgger started from.
    pub source: PathBuf,
    /// Fingerprint of the source weights round 0 started from.
    pub source_weights: String,
    /// The plan.
    pub plan: DaggerPlan,
    /// Finished rounds.
    pub rounds: Vec<RoundRecord>,
}

impl DaggerState {
    /// The round whose network scored best on the validation seeds (the earliest of equals):
    /// DAgger's policy (Ross et al. return the best of the rounds' policies on validation, not
    /// the last).
    pub fn best_round(&self) -> Option<usize> {
        best_of(self.rounds.iter().map(|r| r.val_score))
    }

    /// The round that scored best with the temporal ensemble on the validation seeds, for the
    /// policies that execute with it; the rounds' [`DaggerState::best_round`] when they were not
    /// all validated so.
    pub fn best_round_ensemble(&self) -> Option<usize> {
        let scores: Option<Vec<f64>> = self.rounds.iter().map(|r| r.val_score_ensemble).collect();
        scores.map_or_else(|| self.best_round(), |s| best_of(s.into_iter()))
    }
}

/// The position of the highest score (the earliest of equals).
fn best_of(scores: impl Iterator<Item = f64> + Clone) -> Option<usize> {
    let best = scores.clone().fold(f64::NEG_INFINITY, f64::max);
    scores.into_iter().position(|s| s == best)
}

/// Where a DAgger run keeps its files.
pub struct DaggerDir(pub PathBuf);

impl DaggerDir {
    /// `dagger.json`.
    pub fn state(&self) -> PathBuf {
        self.0.join("dagger.json")
    }
    /// The labelled episodes.
    pub fn data(&self) -> PathBuf {
        self.0.join("data")
    }
    /// Round `r`'s training run.
    pub fn round(&self, r: usize) -> RunDir {
        RunDir(self.0.join(format!("round-{r:02}")))
    }
    /// `rounds.csv`.
    pub fn csv(&self) -> PathBuf {
        self.0.join("rounds.csv")
    }
    /// `rounds.png`.
    pub fn plot(&self) -> PathBuf {
        self.0.join("rounds.png")
    }
    /// The files worth keeping of a finished run: its plan and rounds, their table and plot.
    pub fn summary_files(&self) -> [PathBuf; 3] {
        [self.state(), self.csv(), self.plot()]
    }
    /// The state, if a run started here.
    pub fn load(&self) -> Result<Option<DaggerState>, String> {
        let path = self.state();
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        serde_json::from_str(&text).map(Some).map_err(|e| format!("{}: {e}", path.display()))
    }
    fn save(&self, state: &DaggerState) -> Result<(), String> {
        let path = self.state();
        let text = serde_json::to_string_pretty(state).expect("the state serialises");
        crate::files::atomic_write(&path, text.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// Runs (or resumes) DAgger from the run `source` in `out` on `servers`; the finished rounds.
pub fn run(
    source: &Path,
    out: &Path,
    plan: &DaggerPlan,
    servers: &[String],
    resume: bool,
    progress: bool,
    device: &Device,
) -> Result<Vec<RoundRecord>, String> {
    let dir = DaggerDir(out.to_path_buf());
    let source_run = RunDir(source.to_path_buf());
    let base = source_run.load_config().map_err(|e| e.to_string())?;
    let (source_file, _) = source_run.weights_file(plan.weights, plan.execution.mode()).map_err(|e| e.to_string())?;
    let source_weights = fingerprint_of(&source_file).map_err(|e| e.to_string())?;
    let mut state = match dir.load()? {
        Some(_) if !resume => {
            return Err(format!(
                "{}: a DAgger run already exists here: pass --resume to continue it, or choose another --out",
                dir.state().display()
            ));
        }
        Some(saved) => {
            if !saved.plan.differs_only_in_validation(plan) || saved.source_weights != source_weights {
                return Err(format!(
                    "{}: started with another plan or source weights ({:?} from {}); resume with the same flags",
                    dir.state().display(),
                    saved.plan,
                    saved.source.display()
                ));
            }
            saved
        }
        None => DaggerState { source: source.to_path_buf(), source_weights, plan: plan.clone(), rounds: Vec::new() },
    };
    check_plan(plan, &base)?;
    let recording = Dataset::open(base.data.first().ok_or("the source run has no dataset")?)
        .map_err(|e| e.to_string())?
        .recording()
        .clone();
    let labels = Recording { seed: plan.seed, chunk: base.model.chunk as u32, action_noise: 0.0, ..recording.clone() };
    let dataset = Dataset::create_or_resume(&dir.data(), labels).map_err(|e| e.to_string())?;
    dir.save(&state)?;
    let env = EnvConfig {
        task: recording.task.parse().map_err(|e| format!("{e}"))?,
        tissue: recording.tissue.parse().map_err(|e| format!("{e}"))?,
        dynamic: recording.dynamic,
        image_size: base.source_image_size as u32,
        max_episode_steps: Some(recording.episode_steps),
        ..EnvConfig::default()
    };
    let servers = crate::eval::servers::Servers::from_flags(servers, None)?;
    if state.plan != *plan {
        // Another validation: judge the finished rounds again on it (with the executions whose
        // validation changed). Saved once all are judged, so a run stopped midway judges them
        // all again rather than mixing two validations.
        let same_seeds = (state.plan.val_episodes, state.plan.val_seed) == (plan.val_episodes, plan.val_seed);
        let same_ensemble = same_seeds && state.plan.val_ensemble_decay == plan.val_ensemble_decay;
        state.plan = plan.clone();
        for i in 0..state.rounds.len() {
            let run = dir.round(state.rounds[i].round);
            let config = run.load_config().map_err(|e| e.to_string())?;
            let record = &mut state.rounds[i];
            if !same_seeds {
                let judged = validate(&run, &config, plan, plan.execution, &servers.addresses, device)?;
                println!(
                    "round {}: validation score {:.1} on {} episodes (was {:.1})",
                    record.round, judged.score, plan.val_episodes, record.val_score
                );
                (record.val_score, record.val_success, record.validation_seconds) =
                    (judged.score, judged.success, judged.seconds);
            }
            if !(same_ensemble && record.val_score_ensemble.is_some()) {
                let ensemble = validate_ensemble(&run, &config, plan, &servers.addresses, device)?;
                (record.val_score_ensemble, record.validation_seconds_ensemble) = ensemble.unzip();
                if let Some(score) = record.val_score_ensemble {
                    println!("round {}: validation score {score:.1} with the temporal ensemble", record.round);
                }
            }
        }
        dir.save(&state)?;
        report::write(&dir, &state.rounds)?;
    }
    for round in state.rounds.len()..plan.rounds {
        let start = match round {
            0 => (source.to_path_buf(), plan.weights),
            r => (dir.round(r - 1).0, Weights::Last),
        };
        let record = run_round(&dir, &dataset, &base, plan, round, start, &env, &servers.addresses, progress, device)?;
        let labelled_frames = record.labelled_frames;
        println!(
            "round {round}: beta {:.2}, {} episodes (rollout score {:.1}, expert acted {:.0}%), {labelled_frames} labelled frames, \
             L1 on the new states {:.4} -> {:.4}, validation score {:.1} (success {:.0}%)",
            record.beta,
            record.episodes,
            record.rollout_score,
            record.expert_share * 100.0,
            record.new_states_l1_before,
            record.new_states_l1_after,
            record.val_score,
            record.val_success * 100.0
        );
        state.rounds.push(record);
        dir.save(&state)?;
        report::write(&dir, &state.rounds)?;
    }
    Ok(state.rounds)
}

/// Refuses DAgger seeds that overlap the demonstrations', validation's or evaluation's.
fn check_plan(plan: &DaggerPlan, base: &TrainConfig) -> Result<(), String> {
    if plan.rounds == 0 || plan.episodes == 0 {
        return Err("invalid `--rounds` / `--episodes`: at least one of each".into());
    }
    if !(0.0..=1.0).contains(&plan.beta) || !(0.0..=1.0).contains(&plan.beta_decay) {
        return Err(format!("invalid `--beta` {} / `--beta-decay` {}: each within 0..1", plan.beta, plan.beta_decay));
    }
    if !(plan.lr_scale > 0.0 && plan.lr_scale.is_finite()) {
        return Err(format!("invalid `--lr-scale` {}: a positive number", plan.lr_scale));
    }
    if !plan.skip_still_labels {
        return Err("invalid plan: `skip_still_labels` false (retraining on still labels, the rule before it) no longer runs: retraining skips them".into());
    }
    let seeds = plan.seeds();
    let val = plan.val_seed..plan.val_seed + plan.val_episodes as u64;
    let evaluation = EVALUATION_SEEDS..EVALUATION_SEEDS + 1000;
    let overlaps = |r: &std::ops::Range<u64>| seeds.start < r.end && r.start < seeds.end;
    if overlaps(&val) || overlaps(&evaluation) {
        return Err(format!(
            "invalid `--seed` {}: DAgger seeds {}..{} overlap validation's {}..{} or evaluation's {}..{}",
            plan.seed, seeds.start, seeds.end, val.start, val.end, evaluation.start, evaluation.end
        ));
    }
    check_seeds_unused("--seed", plan.seed, "DAgger", &seeds, &base.data)
}

/// One round: labelled rollouts, retraining, validation.
#[allow(clippy::too_many_arguments)]
fn run_round(
    dir: &DaggerDir,
    dataset: &Dataset,
    base: &TrainConfig,
    plan: &DaggerPlan,
    round: usize,
    start: (PathBuf, Weights),
    env: &EnvConfig,
    servers: &[String],
    progress: bool,
    device: &Device,
) -> Result<RoundRecord, String> {
    let beta = plan.beta_of(round);
    let mixture = Mixture { beta, chunk: base.model.chunk, round: round as u32 };
    let indices: Vec<usize> = (round * plan.episodes..(round + 1) * plan.episodes).collect();

    // 1. Labelled rollouts of the round's missing episodes.
    let clock = Instant::now();
    let done: std::collections::HashSet<usize> = dataset.episodes().iter().map(|e| e.index).collect();
    let todo: VecDeque<usize> = indices.iter().copied().filter(|i| !done.contains(i)).collect();
    if !todo.is_empty() {
        label_episodes(dataset, todo, plan, mixture, &start, env, servers, progress, device)?;
    }
    let rollout_seconds = clock.elapsed().as_secs_f64();

    // 2. Retraining, warm-started from the round's starting network.
    let clock = Instant::now();
    let run = dir.round(round);
    let (init, _) = RunDir(start.0.clone()).weights_file(start.1, plan.execution.mode()).map_err(|e| e.to_string())?;
    let config = TrainConfig {
        data: base.data.iter().cloned().chain([dir.data()]).collect(),
        init_from: Some(init.clone()),
        max_steps: plan.steps,
        max_minutes: 0.0,
        lr: base.lr * plan.lr_scale,
        // (every epoch has at least one step: the step limit is what stops)
        epochs: plan.steps as usize,
        rollout_every: 0,
        seed: base.seed + round as u64 + 1,
        ..base.clone()
    };
    let options = TrainOptions { resume: true, progress, device: device.clone() };
    let prepared = prepare(&run.0, config, &options).map_err(|e| e.to_string())?;
    let config = prepared.config.clone();
    // The labels alone (their frames decoded by `prepare` already, read from its cache), as the
    // retraining sees them: this round's episodes are the last `episodes` of them.
    let labels = training_frames(&[dir.data()], &config, false).map_err(|e| e.to_string())?;
    let new_states: Vec<usize> = (round * plan.episodes..(round + 1) * plan.episodes).collect();
    let l1 = |model: &crate::learn::model::Mact| {
        l1_on_episodes(model, &config, &labels, &new_states, device).unwrap_or(f64::NAN)
    };
    let new_states_l1_before = l1(&run.load_model_file(&config.model, &init, device).map_err(|e| e.to_string())?);
    train_judged(prepared, &options, None).map_err(|e| e.to_string())?;
    let train_seconds = clock.elapsed().as_secs_f64();

    // 3. Validation of the retrained network.
    let judged = validate(&run, &config, plan, plan.execution, servers, device)?;
    let ensemble = validate_ensemble(&run, &config, plan, servers, device)?;
    let new_states_l1_after = l1(&judged.model);

    let all = dataset.episodes();
    let labelled_frames = all.iter().map(|e| e.length).sum();
    let round_episodes: Vec<_> = all.into_iter().filter(|e| indices.contains(&e.index)).collect();
    let mut acted = (0usize, 0usize);
    for e in &round_episodes {
        for f in dataset.read_episode(e.index).map_err(|e| e.to_string())?.frames {
            acted.0 += f.label.is_some_and(|l| l.expert_acted) as usize;
            acted.1 += 1;
        }
    }
    Ok(RoundRecord {
        round,
        beta,
        episodes: round_episodes.len(),
        labelled_frames,
        expert_share: acted.0 as f64 / acted.1.max(1) as f64,
        rollout_score: round_episodes.iter().map(|e| e.score).sum::<f64>() / round_episodes.len().max(1) as f64,
        new_states_l1_before,
        new_states_l1_after,
        train_steps: plan.steps * (round as u64 + 1),
        val_score: judged.score,
        val_success: judged.success,
        val_score_ensemble: ensemble.map(|(score, _)| score),
        rollout_seconds,
        train_seconds,
        validation_seconds: judged.seconds,
        validation_seconds_ensemble: ensemble.map(|(_, seconds)| seconds),
    })
}

/// A round's network as validation judged it.
struct Judged {
    /// Its last weights (the moving average when the run keeps one: what the next round starts
    /// from).
    model: crate::learn::model::Mact,
    score: f64,
    success: f64,
    seconds: f64,
}

/// Rolls round `run`'s network (trained with `config`) out on the plan's validation seeds.
fn validate(
    run: &RunDir,
    config: &TrainConfig,
    plan: &DaggerPlan,
    execution: Execution,
    servers: &[String],
    device: &Device,
) -> Result<Judged, String> {
    let clock = Instant::now();
    let (last, _) = run.weights_file(Weights::Last, execution.mode()).map_err(|e| e.to_string())?;
    let model = run.load_model_file(&config.model, &last, device).map_err(|e| e.to_string())?;
    let judged = TrainConfig {
        rollout_episodes: plan.val_episodes,
        rollout_seed: plan.val_seed,
        rollout_execution: execution.mode(),
        ensemble_decay: execution.decay().unwrap_or(config.ensemble_decay),
        ..config.clone()
    };
    let score = ValidationRollouts::new(&judged, servers, device)?.judge(&model, execution.mode())?;
    Ok(Judged { model, score: score.score, success: score.success, seconds: clock.elapsed().as_secs_f64() })
}

/// The temporal ensemble's validation score of round `run` and its seconds, when the plan asks
/// for it.
fn validate_ensemble(
    run: &RunDir,
    config: &TrainConfig,
    plan: &DaggerPlan,
    servers: &[String],
    device: &Device,
) -> Result<Option<(f64, f64)>, String> {
    let Some(alpha) = plan.val_ensemble_decay else { return Ok(None) };
    let judged = validate(run, config, plan, Execution::TemporalEnsemble { alpha }, servers, device)?;
    Ok(Some((judged.score, judged.seconds)))
}

/// Rolls out and labels the episodes in `todo` over `servers` (one session and one policy per
/// server), adding each to `dataset` as it finishes. A server that fails gives its episode back
/// to the queue and stops taking work; episodes already added are kept whatever happens.
#[allow(clippy::too_many_arguments)]
fn label_episodes(
    dataset: &Dataset,
    todo: VecDeque<usize>,
    plan: &DaggerPlan,
    mixture: Mixture,
    start: &(PathBuf, Weights),
    env: &EnvConfig,
    servers: &[String],
    progress: bool,
    device: &Device,
) -> Result<(), String> {
    let bar = crate::progress::bar(todo.len() as u64, "labelled episodes", progress);
    bar.set_message(format!("round {} beta {:.2}", mixture.round, mixture.beta));
    let queue = WorkQueue::<()>::new(todo);
    let failures = Mutex::new(Vec::new());
    let options = client_options(60.0)?;
    std::thread::scope(|s| {
        for server in servers {
            let (queue, failures, bar, options) = (&queue, &failures, &bar, &options);
            s.spawn(move || {
                let work = || -> Result<(), String> {
                    let mut policy =
                        Policy::load(&start.0, start.1, plan.execution, device).map_err(|e| e.to_string())?;
                    let mut client = EnvClient::connect(server, options.clone()).map_err(|e| e.to_string())?;
                    let env_id = client.create_env(env).map_err(|e| e.to_string())?.env_id;
                    while let Some(index) = queue.take() {
                        let seed = plan.seed + index as u64;
                        let added = labelled_episode(&mut client, &env_id, index, seed, &mut policy, mixture)
                            .map_err(|e| e.to_string())
                            .and_then(|episode| dataset.add(&episode).map_err(|e| e.to_string()));
                        if let Err(e) = added {
                            queue.give_back(index, |_| ());
                            return Err(format!("episode {index} (seed {seed}): {e}"));
                        }
                        queue.done(|_| ());
                        bar.inc(1);
                    }
                    let _ = client.close_env(&env_id);
                    Ok(())
                };
                if let Err(e) = work() {
                    failures.lock().unwrap().push(format!("{server}: {e}"));
                }
            });
        }
    });
    bar.finish_and_clear();
    let (left, ()) = queue.into_parts();
    let failures = failures.into_inner().unwrap();
    if !left.is_empty() {
        return Err(format!(
            "round {}: {} episodes not labelled (every server failed: {}); --resume labels only those",
            mixture.round,
            left.len(),
            failures.join("; ")
        ));
    }
    for f in failures {
        eprintln!("mact: a server failed and its work went to the others: {f}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_policy_is_the_round_that_validated_best_not_the_last() {
        let round = |round, val_score| RoundRecord {
            round,
            beta: 0.5,
            episodes: 20,
            labelled_frames: 3000,
            expert_share: 0.5,
            rollout_score: 90.0,
            new_states_l1_before: 0.4,
            new_states_l1_after: 0.3,
            train_steps: 700,
            val_score,
            val_success: 0.5,
            val_score_ensemble: None,
            rollout_seconds: 20.0,
            train_seconds: 220.0,
            validation_seconds: 17.0,
            validation_seconds_ensemble: None,
        };
        let plan = DaggerPlan {
            rounds: 4,
            episodes: 20,
            steps: 700,
            beta: 0.5,
            beta_decay: 0.5,
            seed: 5000,
            execution: Execution::Chunk,
            weights: Weights::Best,
            val_episodes: 10,
            val_seed: 700,
            val_ensemble_decay: None,
            lr_scale: 1.0,
            skip_still_labels: true,
        };
        let mut state = DaggerState { source: "run".into(), source_weights: String::new(), plan, rounds: vec![] };
        assert_eq!(state.best_round(), None);
        state.rounds = vec![round(0, 80.3), round(1, 81.8), round(2, 75.4), round(3, 30.2)];
        assert_eq!(state.best_round(), Some(1));
        state.rounds.push(round(4, 81.8));
        assert_eq!(state.best_round(), Some(1), "the earliest of equals");
        assert_eq!(state.best_round_ensemble(), Some(1), "without the ensemble's scores: the plan's choice");
        for (r, te) in state.rounds.iter_mut().zip([70.0, 60.0, 85.0, 50.0, 85.0]) {
            r.val_score_ensemble = Some(te);
        }
        assert_eq!(state.best_round_ensemble(), Some(2), "the ensemble's own choice");
        assert_eq!((state.plan.beta_of(0), state.plan.beta_of(3)), (0.5, 0.0625));
    }
}
