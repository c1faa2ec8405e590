//! Rollouts through the gRPC client and their reports: a trained policy, the scripted expert or
//! a policy that stays still, on held-out seeds, with a progress bar. The loop is per episode
//! ([`rollout`]) so batch evaluation can shard episodes over many servers.

use crate::policy::{Policy, PolicyError, PolicyInput};
use tissue_scan_client::{ClientError, ClientOptions, EnvClient};
use tissue_scan_core::rollout::EpisodesSummary;
use tissue_scan_core::{EnvConfig, StepInfo};

/// Who acts.
pub enum Agent {
    /// A trained policy.
    Policy(Box<Policy>),
    /// The server's scripted expert.
    Expert,
    /// Commands the current tip position every step.
    StayStill,
}

/// Errors of an evaluation: the server (named by address) or the policy.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The server failed or went away.
    #[error("server {address}: {source}")]
    Server {
        /// Its address.
        address: String,
        /// What happened.
        source: ClientError,
    },
    /// The policy cannot act on what the server sends.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// One finished episode: its index and seed, and the environment's final info (tissue,
/// coverage, penalty, score, steps, success, ...).
#[derive(Clone, Debug, serde::Serialize)]
pub struct EpisodeResult {
    /// Episode index in the evaluation.
    pub index: usize,
    /// Reset seed.
    pub seed: u64,
    /// The final step's info.
    #[serde(flatten)]
    pub info: StepInfo,
}

/// Runs one episode with `seed` on environment `env_id`.
pub fn rollout(
    client: &mut EnvClient,
    env_id: &str,
    index: usize,
    seed: u64,
    agent: &mut Agent,
) -> Result<EpisodeResult, EvalRolloutError> {
    let (mut obs, _, _) = client.reset(env_id, Some(seed), None)?;
    if let Agent::Policy(p) = agent {
        p.reset();
    }
    loop {
        let action = match agent {
            Agent::Expert => client.expert_action(env_id)?,
            Agent::StayStill => obs.position,
            Agent::Policy(p) => {
                let images =
                    obs.images.as_ref().ok_or_else(|| PolicyError::Observation("the server sends no images".into()))?;
                let input = PolicyInput {
                    position: obs.position,
                    rgb: &images.rgb,
                    depth: images.depth.as_deref(),
                    side: images.size as usize,
                };
                p.act(&input)?
            }
        };
        let r = client.step(env_id, action)?;
        if r.terminated || r.truncated {
            return Ok(EpisodeResult { index, seed, info: r.info });
        }
        obs = r.observation;
    }
}

/// What can stop one rollout (the caller adds the server's address).
#[derive(Debug, thiserror::Error)]
pub enum EvalRolloutError {
    /// The client.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The policy.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// An evaluation's report: the fields of `tissue-scan expert --json`, who acted, every episode.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Summary {
    /// Aggregates.
    #[serde(flatten)]
    pub stats: EpisodesSummary,
    /// Who acted.
    pub policy: String,
    /// Per episode.
    pub results: Vec<EpisodeResult>,
}

impl Summary {
    /// Aggregates `results`.
    pub fn new(config: &EnvConfig, policy: &str, results: Vec<EpisodeResult>) -> Self {
        let finals: Vec<StepInfo> = results.iter().map(|r| r.info.clone()).collect();
        Summary { stats: EpisodesSummary::new(config, &finals), policy: policy.to_string(), results }
    }
}

/// Evaluates `agent` on `episodes` episodes with seeds `seed + i` at `address`, calling
/// `on_episode` after each. When the server fails mid-way, the error names it and the episodes
/// finished so far are returned with it.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    address: &str,
    options: ClientOptions,
    config: &EnvConfig,
    agent: &mut Agent,
    episodes: usize,
    seed: u64,
    progress: bool,
    on_episode: &mut dyn FnMut(&EpisodeResult),
) -> Result<Vec<EpisodeResult>, (Vec<EpisodeResult>, EvalError)> {
    let server = |source| EvalError::Server { address: address.to_string(), source };
    let mut client = EnvClient::connect(address, options).map_err(|e| (Vec::new(), server(e)))?;
    let env = client.create_env(config).map_err(|e| (Vec::new(), server(e)))?;
    let bar = crate::progress::bar(episodes as u64, "episodes", progress);
    let mut results: Vec<EpisodeResult> = Vec::new();
    for i in 0..episodes {
        match rollout(&mut client, &env.env_id, i, seed + i as u64, agent) {
            Ok(r) => {
                on_episode(&r);
                results.push(r)
            }
            Err(EvalRolloutError::Client(e)) => return Err((results, server(e))),
            Err(EvalRolloutError::Policy(e)) => return Err((results, e.into())),
        }
        let mean = results.iter().map(|r| r.info.score).sum::<f64>() / results.len() as f64;
        bar.set_message(format!("mean score {mean:.1}"));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let _ = client.close_env(&env.env_id);
    Ok(results)
}
