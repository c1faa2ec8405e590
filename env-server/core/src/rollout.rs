//! Episode loops over [`TissueScanEnv`]: one scripted-expert episode ([`run_episode`]) and the
//! expert's mean results over many seeded episodes on all cores ([`run_expert`]).

use crate::env::{EnvConfig, ResetOptions, TissueScanEnv};
use crate::error::EnvError;
use crate::observation::StepInfo;
use crate::tissue::TissueLibrary;
use std::sync::Arc;

/// Mean results of a policy (the expert's here, a trained one in the agent) over a set of
/// episodes: the fields of `tissue-scan expert --json`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EpisodesSummary {
    /// Task name.
    pub task: &'static str,
    /// Tissue name or "all".
    pub tissue: &'static str,
    /// Dynamic episodes.
    pub dynamic: bool,
    /// Number of episodes.
    pub episodes: usize,
    /// Mean final score.
    pub mean_score: f64,
    /// Mean final coverage (percent).
    pub mean_coverage: f64,
    /// Mean final penalty.
    pub mean_penalty: f64,
    /// Lowest final score.
    pub min_score: f64,
    /// Share of episodes with `is_success`.
    pub success_rate: f64,
    /// Mean episode length (steps).
    pub mean_steps: f64,
}

/// Runs the expert in-process for `episodes` episodes seeded `seed, seed + 1, ...`, on all
/// cores; the result does not depend on the number of threads.
pub fn run_expert(
    config: &EnvConfig,
    library: &Arc<TissueLibrary>,
    episodes: usize,
    seed: u64,
) -> Result<EpisodesSummary, EnvError> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(episodes.max(1));
    let finals: Vec<StepInfo> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|t| {
                s.spawn(move || {
                    let mut env = TissueScanEnv::new(config.clone(), library.clone())?;
                    (t..episodes)
                        .step_by(threads)
                        .map(|i| run_episode(&mut env, seed + i as u64).map(|info| (i, info)))
                        .collect::<Result<Vec<_>, _>>()
                })
            })
            .collect();
        let mut all: Vec<(usize, StepInfo)> = Vec::new();
        for w in workers {
            all.extend(w.join().expect("expert worker panicked")?);
        }
        all.sort_by_key(|(i, _)| *i);
        Ok::<_, EnvError>(all.into_iter().map(|(_, info)| info).collect())
    })?;
    let outcomes: Vec<Outcome> = finals.iter().map(Outcome::from).collect();
    Ok(EpisodesSummary::new(config, &outcomes))
}

/// What the summary needs of one finished episode (its final info, or a report's row).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outcome {
    /// Final score.
    pub score: f64,
    /// Final coverage (percent).
    pub coverage: f64,
    /// Final penalty.
    pub penalty: f64,
    /// Coverage >= 90 and mean e < 5 mm.
    pub is_success: bool,
    /// Episode length.
    pub step: u32,
}

impl From<&StepInfo> for Outcome {
    fn from(i: &StepInfo) -> Self {
        Outcome { score: i.score, coverage: i.coverage, penalty: i.penalty, is_success: i.is_success, step: i.step }
    }
}

impl EpisodesSummary {
    /// Aggregates the outcomes of episodes run with `config`, in the order given.
    pub fn new(config: &EnvConfig, finals: &[Outcome]) -> Self {
        let n = finals.len().max(1) as f64;
        let mean = |f: fn(&Outcome) -> f64| finals.iter().map(f).sum::<f64>() / n;
        EpisodesSummary {
            task: config.task.name(),
            tissue: config.tissue.name(),
            dynamic: config.dynamic,
            episodes: finals.len(),
            mean_score: mean(|i| i.score),
            mean_coverage: mean(|i| i.coverage),
            mean_penalty: mean(|i| i.penalty),
            min_score: finals.iter().map(|i| i.score).fold(f64::INFINITY, f64::min),
            success_rate: mean(|i| i.is_success as u8 as f64),
            mean_steps: mean(|i| i.step as f64),
        }
    }
}

/// One expert episode to its end; returns the final info.
pub fn run_episode(env: &mut TissueScanEnv, seed: u64) -> Result<StepInfo, EnvError> {
    env.reset(Some(seed), &ResetOptions::default())?;
    loop {
        let action = env.expert_action()?;
        let result = env.step(&action)?;
        if result.terminated || result.truncated {
            return Ok(result.info);
        }
    }
}
