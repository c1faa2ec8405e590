//! `mact collect`: records scripted-expert episodes through TissueScan servers, several in
//! parallel (one session each, spread over the servers), into a [`Dataset`], resuming where an
//! earlier run stopped.

use crate::demos::dataset::{ChunkLabel, Dataset, DatasetError, Episode, Frame, Recording};
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use tissue_scan_client::{ClientError, ClientOptions, EnvClient};
use tissue_scan_core::image_io::{depth_to_mm, encode_gray16_png, encode_rgb_png};
use tissue_scan_core::rng::Rng;
use tissue_scan_core::{EnvConfig, Observation, StepInfo, StepResult};

/// A standard normal draw (Box-Muller).
fn standard_normal(rng: &mut Rng) -> f32 {
    let u = rng.uniform(f64::EPSILON, 1.0);
    let v = rng.uniform(0.0, 1.0);
    ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
}

/// What to record.
#[derive(Clone, Debug)]
pub struct CollectOptions {
    /// Recording settings (task, tissue, size, steps, seed).
    pub recording: Recording,
    /// Episodes the dataset should hold.
    pub episodes: usize,
    /// Parallel sessions (session `i` uses server `i % servers`).
    pub sessions: usize,
    /// Show a progress bar.
    pub progress: bool,
}

/// Failures of a collection.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// The dataset could not be written.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// The server refused, failed or could not be started.
    #[error("server: {0}")]
    Server(#[from] ClientError),
    /// The recording settings do not make a valid environment configuration.
    #[error("{0}")]
    Config(#[from] tissue_scan_core::EnvError),
    /// The server sends observations without images.
    #[error("the server sends no images")]
    NoImages,
    /// No server was given.
    #[error("invalid `--servers`: no server to record on")]
    NoServer,
}

/// The frame of one step: the observation `obs` it started from (wrist images encoded as PNG),
/// the action to imitate, what the step returned, and the chunk label of an interactive-imitation
/// frame.
pub fn frame(
    obs: &Observation,
    action: [f32; 3],
    result: &StepResult,
    label: Option<ChunkLabel>,
) -> Result<Frame, CollectError> {
    let images = obs.images.as_ref().ok_or(CollectError::NoImages)?;
    let n = images.size;
    Ok(Frame {
        rgb_png: encode_rgb_png(n, n, &images.rgb),
        depth_png: encode_gray16_png(n, n, &depth_to_mm(images.depth.as_deref().unwrap_or_default())),
        state: obs.position,
        action,
        reward: result.reward,
        terminated: result.terminated,
        truncated: result.truncated,
        label,
    })
}

/// Episode `index` (reset with `seed`) of `frames`, with the final step's `info`.
pub fn finished_episode(index: usize, seed: u64, info: &StepInfo, frames: Vec<Frame>) -> Episode {
    Episode {
        index,
        seed,
        tissue: info.tissue.to_string(),
        score: info.score,
        coverage: info.coverage,
        penalty: info.penalty,
        frames,
    }
}

/// Records one episode with the expert; with `noise` (m, > 0) each executed action is the
/// expert's plus Gaussian noise of that deviation per axis (drawn from the episode's seed), the
/// recorded action the expert's.
pub fn record_episode(
    client: &mut EnvClient,
    env_id: &str,
    index: usize,
    seed: u64,
    noise: f32,
) -> Result<Episode, CollectError> {
    let (mut obs, _, _) = client.reset(env_id, Some(seed), None)?;
    let mut frames = Vec::new();
    let mut rng = Rng::new(seed ^ 0xDA27_5EED);
    loop {
        let action = client.expert_action(env_id)?;
        let executed = match noise > 0.0 {
            true => action.map(|a| a + noise * standard_normal(&mut rng)),
            false => action,
        };
        let result = client.step(env_id, executed)?;
        frames.push(frame(&obs, action, &result, None)?);
        if result.terminated || result.truncated {
            return Ok(finished_episode(index, seed, &result.info, frames));
        }
        obs = result.observation;
    }
}

/// Records the episodes `out` is missing, against the servers at `servers`.
pub fn collect(servers: &[String], out: &Path, options: &CollectOptions) -> Result<Dataset, CollectError> {
    if servers.is_empty() {
        return Err(CollectError::NoServer);
    }
    let dataset = Dataset::create_or_resume(out, options.recording.clone())?;
    let todo = dataset.missing(options.episodes);
    let bar = crate::progress::bar(options.episodes as u64, "episodes", options.progress);
    bar.set_position((options.episodes - todo.len()) as u64);
    let next = AtomicUsize::new(0);
    let scores = Mutex::new(dataset.episodes().iter().map(|e| e.score).collect::<Vec<_>>());
    let r = &options.recording;
    let config = EnvConfig {
        task: r.task.parse()?,
        tissue: r.tissue.parse()?,
        image_size: r.image_size,
        dynamic: r.dynamic,
        max_episode_steps: (r.episode_steps > 0).then_some(r.episode_steps),
        ..EnvConfig::default()
    };
    std::thread::scope(|s| -> Result<(), CollectError> {
        let workers: Vec<_> = (0..options.sessions.max(1).min(todo.len().max(1)))
            .map(|worker| {
                let address = &servers[worker % servers.len()];
                let (todo, next, scores, bar, dataset, config) = (&todo, &next, &scores, &bar, &dataset, &config);
                s.spawn(move || -> Result<(), CollectError> {
                    let mut client =
                        EnvClient::connect(address, ClientOptions { streaming: true, ..ClientOptions::default() })?;
                    let env_id = client.create_env(config)?.env_id;
                    while let Some(&index) = todo.get(next.fetch_add(1, Ordering::Relaxed)) {
                        let seed = r.seed + index as u64;
                        let episode = record_episode(&mut client, &env_id, index, seed, r.action_noise)?;
                        dataset.add(&episode)?;
                        let mut all = scores.lock().unwrap();
                        all.push(episode.score);
                        bar.set_message(format!("mean score {:.1}", all.iter().sum::<f64>() / all.len() as f64));
                        bar.inc(1);
                    }
                    client.close_env(&env_id)?;
                    Ok(())
                })
            })
            .collect();
        for w in workers {
            w.join().expect("collection worker panicked")?;
        }
        Ok(())
    })?;
    bar.finish();
    Ok(dataset)
}
