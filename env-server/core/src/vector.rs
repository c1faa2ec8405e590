//! [`VectorEnv`]: several environments of one configuration stepped together, one thread each
//! for their lifetime ([`EnvPool`]),
//! with gymnasium's `NEXT_STEP` autoreset: the step after an environment's episode ended resets
//! it (ignoring its action) and reports the reset's observation with reward 0, as
//! `gymnasium.vector.SyncVectorEnv` does.

use crate::env::{EnvConfig, ResetOptions, TissueScanEnv};
use crate::error::EnvError;
use crate::observation::{Observation, StepInfo};
use crate::pool::EnvPool;
pub use crate::pool::{VectorStep, check_count};

/// Environments of one configuration, stepped together: an [`EnvPool`] whose every step sends
/// every environment its action and waits for all of them.
pub struct VectorEnv {
    pool: EnvPool,
    ids: Vec<usize>,
}

impl VectorEnv {
    /// Most environments in one vector environment.
    pub const MAX_ENVS: usize = crate::pool::MAX_ENVS;

    /// A vector environment of `envs` (1 to [`Self::MAX_ENVS`]).
    pub fn new(envs: Vec<TissueScanEnv>) -> Result<Self, EnvError> {
        let ids = (0..envs.len()).collect();
        Ok(VectorEnv { pool: EnvPool::new(envs)?, ids })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.pool.len()
    }

    /// The configuration every environment shares.
    pub fn config(&self) -> &EnvConfig {
        self.pool.config()
    }

    /// Always false: there is at least one environment.
    pub fn is_empty(&self) -> bool {
        self.pool.is_empty()
    }

    /// Resets every environment, environment `i` with `seeds[i]` (`None`: each its own unseeded
    /// stream); returns each observation, info and episode seed.
    pub fn reset(
        &mut self,
        seeds: Option<&[u64]>,
        options: &ResetOptions,
    ) -> Result<Vec<(Observation, StepInfo, u64)>, EnvError> {
        self.pool.reset(seeds, options)?;
        let steps = self.recv()?;
        Ok(steps.into_iter().map(|s| (s.result.observation, s.result.info, s.episode_seed)).collect())
    }

    /// Steps environment `i` towards `actions[i]`, or resets it (with `reset_seeds[i]` if given)
    /// where its episode ended on the previous step. Every action is checked before any
    /// environment moves.
    pub fn step(&mut self, actions: &[[f32; 3]], reset_seeds: Option<&[u64]>) -> Result<Vec<VectorStep>, EnvError> {
        self.send(actions, reset_seeds)?;
        self.recv()
    }

    /// Starts [`Self::step`] and returns at once; [`Self::recv`] waits for it, so the caller can
    /// work while the environments step.
    pub fn send(&mut self, actions: &[[f32; 3]], reset_seeds: Option<&[u64]>) -> Result<(), EnvError> {
        // The pool refuses an environment never reset; this check only words the count for a
        // vector env's caller, who names no env_ids.
        if actions.len() != self.len() {
            let reason = format!("{} actions for {} environments", actions.len(), self.len());
            return Err(EnvError::InvalidOption { field: "actions", reason });
        }
        self.pool.send(&self.ids, actions, reset_seeds)
    }

    /// Waits for the step [`Self::send`] started: every environment's answer, in environment
    /// order.
    pub fn recv(&mut self) -> Result<Vec<VectorStep>, EnvError> {
        if self.pool.in_flight() == 0 {
            return Err(EnvError::option("actions", "no step in flight: send actions first"));
        }
        let mut steps = self.pool.recv(self.len())?;
        steps.sort_by_key(|(i, _)| *i);
        Ok(steps.into_iter().map(|(_, s)| s).collect())
    }
}
