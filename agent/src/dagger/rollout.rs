//! One DAgger episode: the current policy drives (the expert instead with probability beta at
//! each step), and every visited state is labelled with the expert's chunk from that state.

use crate::demos::collect::{finished_episode, frame};
use crate::demos::dataset::{ChunkLabel, Episode};
use crate::eval::policy::{Policy, PolicyError, PolicyInput};
use crate::eval::rollout::RolloutError;
use tissue_scan_client::EnvClient;
use tissue_scan_core::rng::Rng;

/// How one labelled episode is driven.
#[derive(Clone, Copy, Debug)]
pub struct Mixture {
    /// Probability that the expert acts at a step.
    pub beta: f64,
    /// Expert targets per label (the network's K or more).
    pub chunk: usize,
    /// The round (recorded with every frame).
    pub round: u32,
}

/// Runs episode `index` with `seed` on `env_id`: `policy` sees every frame (so its history and
/// chunks stay those of its own episode) and acts unless the beta draw gives the step to the
/// expert; each frame keeps the expert's chunk label. The draws follow from the seed.
pub fn labelled_episode(
    client: &mut EnvClient,
    env_id: &str,
    index: usize,
    seed: u64,
    policy: &mut Policy,
    mixture: Mixture,
) -> Result<Episode, RolloutError> {
    let (mut obs, _, _) = client.reset(env_id, Some(seed), None)?;
    policy.reset();
    let mut draws = Rng::new(seed ^ 0xDA66_E400_0000_0000 ^ mixture.round as u64);
    let mut frames = Vec::new();
    loop {
        let images =
            obs.images.as_ref().ok_or_else(|| PolicyError::Observation("the server sends no images".into()))?;
        let chunk = client.expert_targets(env_id, mixture.chunk)?;
        let input = PolicyInput {
            position: obs.position,
            rgb: &images.rgb,
            depth: images.depth.as_deref(),
            side: images.size as usize,
        };
        let own = policy.act(&input)?;
        let expert_acted = draws.uniform(0.0, 1.0) < mixture.beta;
        let executed = if expert_acted { chunk[0] } else { own };
        let r = client.step(env_id, executed)?;
        let first = chunk[0];
        let label = ChunkLabel { chunk, executed, expert_acted, round: mixture.round };
        frames.push(frame(&obs, first, &r, Some(label)).map_err(|e| PolicyError::Observation(e.to_string()))?);
        if r.terminated || r.truncated {
            return Ok(finished_episode(index, seed, &r.info, frames));
        }
        obs = r.observation;
    }
}
