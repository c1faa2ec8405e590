//! `mact collect`: records scripted-expert episodes through a TissueScan server, several in
//! parallel (one session each), into a [`Dataset`], resuming where an earlier run stopped.

use crate::dataset::{Dataset, DatasetError, Episode, Frame, Recording};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use tissue_scan_core::plot::{encode_gray16_png, encode_rgb_png};
use tissue_scan_server::client::{ClientOptions, EnvClient};
use tissuescan_proto::v1 as pb;

/// What to record.
#[derive(Clone, Debug)]
pub struct CollectOptions {
    /// Recording settings (task, tissue, size, steps, seed).
    pub recording: Recording,
    /// Episodes the dataset should hold.
    pub episodes: usize,
    /// Parallel sessions.
    pub workers: usize,
    /// Show a progress bar.
    pub progress: bool,
}

/// Failures of a collection.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// The dataset could not be written.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// The server refused or failed.
    #[error("server: {0}")]
    Server(#[from] tonic::Status),
    /// The local server could not be started.
    #[error("{0}")]
    Launch(String),
}

/// A `tissue-scan serve` on a free loopback port, killed when dropped.
pub struct LocalServer {
    child: Child,
    /// Its address.
    pub address: String,
}

impl LocalServer {
    /// Starts one: `$TISSUE_SCAN_BIN`, else `tissue-scan` next to this program, else on PATH.
    pub fn start() -> Result<Self, CollectError> {
        let binary = std::env::var_os("TISSUE_SCAN_BIN").map(PathBuf::from).unwrap_or_else(|| {
            let sibling = std::env::current_exe().ok().and_then(|p| p.parent().map(|d| d.join("tissue-scan")));
            sibling.filter(|p| p.exists()).unwrap_or_else(|| PathBuf::from("tissue-scan"))
        });
        let mut child = Command::new(&binary)
            .args(["serve", "--addr", "127.0.0.1:0", "--log-level", "warn"])
            .stdout(Stdio::piped())
            .stdin(Stdio::null())
            .spawn()
            .map_err(|e| CollectError::Launch(format!("cannot start {}: {e}", binary.display())))?;
        let mut line = String::new();
        std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line)
            .map_err(|e| CollectError::Launch(e.to_string()))?;
        let address = line.trim().strip_prefix("listening on ").ok_or_else(|| CollectError::Launch(format!("{} serve said {line:?}", binary.display())))?.to_string();
        Ok(LocalServer { child, address })
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Records one episode with the expert.
pub fn record_episode(client: &mut EnvClient, env_id: &str, index: usize, seed: u64) -> Result<Episode, CollectError> {
    let (mut obs, _, _) = client.reset(env_id, Some(seed), None)?;
    let mut frames = Vec::new();
    let info = loop {
        let action = client.expert_action(env_id)?;
        let result = client.step(env_id, action)?;
        let images = obs.images.as_ref().ok_or_else(|| CollectError::Launch("the server sends no images".into()))?;
        let n = images.size as usize;
        let depth_mm: Vec<u16> = images.depth.as_deref().unwrap_or_default().iter().map(|d| (d * 1000.0).round() as u16).collect();
        frames.push(Frame {
            rgb_png: encode_rgb_png(n, n, &images.rgb),
            depth_png: encode_gray16_png(n, n, &depth_mm),
            state: obs.position,
            action,
            reward: result.reward,
            terminated: result.terminated,
            truncated: result.truncated,
        });
        if result.terminated || result.truncated {
            break result.info;
        }
        obs = result.observation;
    };
    Ok(Episode { index, seed, tissue: info.tissue.to_string(), score: info.score, coverage: info.coverage, penalty: info.penalty, frames })
}

/// Records the episodes `out` is missing, against the server at `address`.
pub fn collect(address: &str, out: &Path, options: &CollectOptions) -> Result<Dataset, CollectError> {
    let dataset = Dataset::create_or_resume(out, options.recording.clone())?;
    let todo = dataset.missing(options.episodes);
    let bar = indicatif::ProgressBar::new(options.episodes as u64).with_position((options.episodes - todo.len()) as u64);
    if options.progress {
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} episodes  {per_sec}  {msg}  eta {eta}").expect("template"),
        );
    } else {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let next = AtomicUsize::new(0);
    let scores = Mutex::new(dataset.episodes().iter().map(|e| e.score).collect::<Vec<_>>());
    let r = &options.recording;
    let config = pb::EnvConfig {
        task: r.task.clone(),
        tissue: r.tissue.clone(),
        image_size: r.image_size,
        dynamic: r.dynamic,
        max_episode_steps: r.episode_steps,
        ..Default::default()
    };
    std::thread::scope(|s| -> Result<(), CollectError> {
        let workers: Vec<_> = (0..options.workers.max(1).min(todo.len().max(1)))
            .map(|_| {
                s.spawn(|| -> Result<(), CollectError> {
                    let mut client = EnvClient::connect(address, ClientOptions { streaming: true, ..ClientOptions::default() })?;
                    let env_id = client.create_env(config.clone())?.env_id;
                    while let Some(&index) = todo.get(next.fetch_add(1, Ordering::Relaxed)) {
                        let episode = record_episode(&mut client, &env_id, index, r.seed + index as u64)?;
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
