//! One rollout through the gRPC client: a trained policy, the scripted expert or a policy that
//! stays still, for one seeded episode. [`super::jobs`] spreads many of them over servers.

use super::policy::{Policy, PolicyError, PolicyInput};
use tissue_scan_client::{ClientError, EnvClient};
use tissue_scan_core::StepInfo;

/// Who acts.
pub enum Agent {
    /// A trained policy.
    Policy(Box<Policy>),
    /// The server's scripted expert.
    Expert,
    /// Commands the current tip position every step.
    StayStill,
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

/// Runs one episode with `seed` on environment `env_id`; pushes each wrist RGB frame onto
/// `frames` when given.
pub fn rollout(
    client: &mut EnvClient,
    env_id: &str,
    index: usize,
    seed: u64,
    agent: &mut Agent,
    mut frames: Option<&mut Vec<tissue_scan_core::image_io::RgbImage>>,
) -> Result<EpisodeResult, RolloutError> {
    let (mut obs, _, _) = client.reset(env_id, Some(seed), None)?;
    if let Agent::Policy(p) = agent {
        p.reset();
    }
    loop {
        if let (Some(frames), Some(images)) = (frames.as_deref_mut(), obs.images.as_ref()) {
            frames.push(tissue_scan_core::image_io::RgbImage {
                width: images.size,
                height: images.size,
                data: images.rgb.clone(),
            });
        }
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
pub enum RolloutError {
    /// The client.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The policy.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}
