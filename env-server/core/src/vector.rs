//! [`VectorEnv`]: several environments of one configuration stepped together, one thread each,
//! with gymnasium's `NEXT_STEP` autoreset: the step after an environment's episode ended resets
//! it (ignoring its action) and reports the reset's observation with reward 0, as
//! `gymnasium.vector.SyncVectorEnv` does.

use crate::env::{EnvConfig, ResetOptions, TissueScanEnv, parse_action};
use crate::error::EnvError;
use crate::observation::{Observation, StepInfo, StepResult};

/// What one environment of a vector step returned.
#[derive(Clone, Debug)]
pub struct VectorStep {
    /// The step's result; after an automatic reset, the reset's observation and info with reward
    /// 0 and neither flag set.
    pub result: StepResult,
    /// Whether the environment was reset on this step instead of stepped.
    pub reset: bool,
    /// Its episode's seed.
    pub episode_seed: u64,
}

/// Environments of one configuration, stepped together.
pub struct VectorEnv {
    envs: Vec<TissueScanEnv>,
    /// Per environment: its episode ended on the last step (it resets on the next).
    ended: Vec<bool>,
    started: bool,
}

impl VectorEnv {
    /// Most environments in one vector environment.
    pub const MAX_ENVS: usize = 64;

    /// A vector environment of `envs` (1 to [`Self::MAX_ENVS`]).
    pub fn new(envs: Vec<TissueScanEnv>) -> Result<Self, EnvError> {
        check_count(envs.len())?;
        Ok(VectorEnv { ended: vec![false; envs.len()], envs, started: false })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// The configuration every environment shares.
    pub fn config(&self) -> &EnvConfig {
        self.envs[0].config()
    }

    /// Always false: there is at least one environment.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Resets every environment, environment `i` with `seeds[i]` (`None`: each its own unseeded
    /// stream); returns each observation, info and episode seed.
    pub fn reset(
        &mut self,
        seeds: Option<&[u64]>,
        options: &ResetOptions,
    ) -> Result<Vec<(Observation, StepInfo, u64)>, EnvError> {
        let seeds = self.per_env(seeds, "seeds")?;
        let results = in_parallel(&mut self.envs, |i, env| {
            let (observation, info) = env.reset(seeds[i], options)?;
            Ok((observation, info, env.episode_seed()?))
        })?;
        self.ended.fill(false);
        self.started = true;
        Ok(results)
    }

    /// Steps environment `i` towards `actions[i]`, or resets it (with `reset_seeds[i]` if given)
    /// where its episode ended on the previous step. Every action is checked before any
    /// environment moves.
    pub fn step(&mut self, actions: &[[f32; 3]], reset_seeds: Option<&[u64]>) -> Result<Vec<VectorStep>, EnvError> {
        if !self.started {
            return Err(EnvError::NotReset);
        }
        let invalid = |reason: String| EnvError::InvalidOption { field: "actions", reason };
        if actions.len() != self.len() {
            return Err(invalid(format!("{} actions for {} environments", actions.len(), self.len())));
        }
        for (i, a) in actions.iter().enumerate() {
            if let Err(EnvError::InvalidAction(why)) = parse_action(a) {
                return Err(invalid(format!("environment {i}: {why}")));
            }
        }
        let seeds = self.per_env(reset_seeds, "reset_seeds")?;
        let ended = &self.ended;
        let steps = in_parallel(&mut self.envs, |i, env| {
            if ended[i] {
                let (observation, info) = env.reset(seeds[i], &ResetOptions::default())?;
                let result = StepResult { observation, reward: 0.0, terminated: false, truncated: false, info };
                return Ok(VectorStep { result, reset: true, episode_seed: env.episode_seed()? });
            }
            let result = env.step(&actions[i])?;
            Ok(VectorStep { result, reset: false, episode_seed: env.episode_seed()? })
        })?;
        for (ended, s) in self.ended.iter_mut().zip(&steps) {
            *ended = s.result.terminated || s.result.truncated;
        }
        Ok(steps)
    }

    /// One optional seed per environment.
    fn per_env(&self, seeds: Option<&[u64]>, field: &'static str) -> Result<Vec<Option<u64>>, EnvError> {
        match seeds {
            None => Ok(vec![None; self.len()]),
            Some(s) if s.len() == self.len() => Ok(s.iter().copied().map(Some).collect()),
            Some(s) => Err(EnvError::InvalidOption {
                field,
                reason: format!("{} seeds for {} environments (give one each, or none)", s.len(), self.len()),
            }),
        }
    }
}

/// Checks a requested number of environments.
pub fn check_count(n: usize) -> Result<(), EnvError> {
    if (1..=VectorEnv::MAX_ENVS).contains(&n) {
        Ok(())
    } else {
        Err(EnvError::InvalidOption {
            field: "num_envs",
            reason: format!("{n}, expected 1 to {}", VectorEnv::MAX_ENVS),
        })
    }
}

/// `f` on every environment, each on its own thread (the first on this one), results in order.
fn in_parallel<T: Send>(
    envs: &mut [TissueScanEnv],
    f: impl Fn(usize, &mut TissueScanEnv) -> Result<T, EnvError> + Sync,
) -> Result<Vec<T>, EnvError> {
    std::thread::scope(|scope| {
        let f = &f;
        let mut envs = envs.iter_mut().enumerate();
        let first = envs.next();
        let others: Vec<_> = envs.map(|(i, env)| scope.spawn(move || f(i, env))).collect();
        let mut results = Vec::with_capacity(others.len() + 1);
        results.extend(first.map(|(i, env)| f(i, env)));
        for handle in others {
            results.push(handle.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)));
        }
        results.into_iter().collect()
    })
}
