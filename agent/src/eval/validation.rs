//! Rollout validation for training ([`RolloutJudge`]): the network being trained rolled out on
//! held-out validation seeds through servers (given, or local ones started for it), as
//! `mact eval` rolls out a saved run, so training can keep the weights that score best rather
//! than the ones with the lowest loss.

use super::jobs::{JobOptions, run};
use super::part::{Job, Shard};
use super::policy::{Execution, ExecutionMode, Policy};
use super::rollout::Agent;
use super::servers::{Servers, client_options};
use crate::demos::dataset::{Dataset, check_seeds_unused};
use crate::learn::config::TrainConfig;
use crate::learn::model::Mact;
use crate::learn::training::{RolloutJudge, RolloutScore};
use burn::prelude::*;

/// Seeds from here on are evaluation's (`mact eval --seed` defaults to 1000).
pub const EVALUATION_SEEDS: u64 = 1000;

/// Validation rollouts of a run's network on servers.
pub struct ValidationRollouts {
    job: Job,
    config: TrainConfig,
    servers: Servers,
    device: Device,
}

impl ValidationRollouts {
    /// The judge of a run with `config` (its scene read from its first dataset's `info.json`), on
    /// `servers` (none: local ones, one per core, started once). Refuses validation seeds that
    /// overlap a dataset's seeds or evaluation's, naming the flag.
    pub fn new(config: &TrainConfig, servers: &[String], device: &Device) -> Result<ValidationRollouts, String> {
        // A bad decay is refused here, before training starts, in whichever mode uses it.
        for &mode in &config.rollout_also {
            Execution::new(mode, config.ensemble_decay)?;
        }
        let execution = Execution::new(config.rollout_execution, config.ensemble_decay)?;
        let first = config.data.first().ok_or("no dataset given (--data DIR[,DIR])")?;
        let recording = Dataset::open(first).map_err(|e| e.to_string())?.recording().clone();
        let seeds = config.rollout_seed..config.rollout_seed + config.rollout_episodes as u64;
        if seeds.end > EVALUATION_SEEDS {
            return Err(format!(
                "invalid `--val-seed` {}: validation seeds {}..{} reach evaluation's ({EVALUATION_SEEDS} on)",
                config.rollout_seed, seeds.start, seeds.end
            ));
        }
        check_seeds_unused("--val-seed", config.rollout_seed, "validation", &seeds, &config.data)?;
        let job = Job {
            policy: "validation rollouts".into(),
            checkpoint: None,
            weights: None,
            execution: Some(execution),
            task: recording.task.clone(),
            tissue: recording.tissue.clone(),
            dynamic: recording.dynamic,
            image_size: config.source_image_size as u32,
            seed: config.rollout_seed,
            episodes: config.rollout_episodes,
            max_episode_steps: None,
        };
        job.env_config()?;
        let servers = Servers::from_flags(servers, None)?;
        Ok(ValidationRollouts { job, config: config.clone(), servers, device: device.clone() })
    }
}

impl RolloutJudge for ValidationRollouts {
    fn judge(&mut self, model: &Mact, mode: ExecutionMode) -> Result<RolloutScore, String> {
        let execution = Execution::new(mode, self.config.ensemble_decay)?;
        self.job.execution = Some(execution);
        let norm = self.config.normalisation.clone().ok_or("the run has no normalisation yet")?;
        let options = JobOptions {
            sessions_per_server: 1,
            client: client_options(60.0)?,
            progress: false,
            pictures: 0,
            pictures_dir: None,
        };
        let make_agent = || {
            let policy = Policy::new(model.clone(), self.config.clone(), norm.clone(), execution, &self.device);
            Ok(Agent::Policy(Box::new(policy)))
        };
        let part = run(&self.job, Shard::WHOLE, &self.servers.addresses, &make_agent, &options, &|_| ())
            .map_err(|e| e.to_string())?;
        let n = part.episodes.len();
        if n == 0 {
            return Err(format!("no validation episode finished (servers: {:?})", part.server_failures));
        }
        Ok(RolloutScore {
            score: part.episodes.iter().map(|e| e.score).sum::<f64>() / n as f64,
            success: part.episodes.iter().filter(|e| e.success).count() as f64 / n as f64,
            episodes: n,
        })
    }

    fn first_seed(&self) -> u64 {
        self.job.seed
    }
}
