//! Evaluation jobs: the episodes of one job (or of one shard of it) spread over many servers,
//! one session per worker, pulled from a shared queue. A server that dies or hangs loses only
//! the episode its workers were running: that episode goes back on the queue for the other
//! workers, and its record says where it failed. Episode `i` always has seed `seed + i` and a
//! freshly reset policy, so the per-episode results do not depend on the sharding, the servers
//! or the retries.

use super::part::{EpisodeRecord, FailedTry, Job, Part, ServerFailure, Shard};
use super::pictures;
use super::policy::{Execution, Policy, PolicyError};
use super::queue::WorkQueue;
use super::rollout::{Agent, RolloutError, rollout};
use crate::run::{RunDir, Weights, fingerprint_of};
use std::path::PathBuf;
use std::time::Instant;
use tissue_scan_client::{ClientOptions, EnvClient};

/// Who acts in a job: a trained run (with its execution), the expert, or the still policy.
#[derive(Clone, Debug)]
pub enum PolicySpec {
    /// A training run folder.
    Run {
        /// The folder.
        dir: PathBuf,
        /// Which of its weights.
        weights: Weights,
        /// How its chunks are executed.
        execution: Execution,
    },
    /// The server's scripted expert.
    Expert,
    /// Commands the current tip position every step.
    StayStill,
}

impl PolicySpec {
    /// `expert`, `still`, or a run folder.
    pub fn parse(name: &str, weights: Weights, execution: Execution) -> PolicySpec {
        match name {
            "expert" => PolicySpec::Expert,
            "still" => PolicySpec::StayStill,
            dir => PolicySpec::Run { dir: PathBuf::from(dir), weights, execution },
        }
    }

    /// The job of evaluating this policy on `episodes` episodes from `seed`; the image size is
    /// the run's recording size unless given (and must match it).
    pub fn job(
        &self,
        scene: (&str, &str, bool),
        image_size: Option<u32>,
        episodes: usize,
        seed: u64,
    ) -> Result<Job, PolicyError> {
        let (task, tissue, dynamic) = scene;
        let mut job = Job {
            policy: String::new(),
            checkpoint: None,
            weights: None,
            execution: None,
            task: task.to_string(),
            tissue: tissue.to_string(),
            dynamic,
            image_size: image_size.unwrap_or(240),
            seed,
            episodes,
            max_episode_steps: None,
        };
        match self {
            PolicySpec::Expert => job.policy = "expert".into(),
            PolicySpec::StayStill => job.policy = "still".into(),
            PolicySpec::Run { dir, weights, execution } => {
                let run = RunDir(dir.clone());
                let trained = run.load_config()?.source_image_size as u32;
                if let Some(asked) = image_size.filter(|s| *s != trained) {
                    return Err(PolicyError::Observation(format!(
                        "invalid `--image-size` {asked}: the checkpoint was trained on {trained} px recordings"
                    )));
                }
                job.policy = dir.display().to_string();
                let (file, about) = run.weights_file(*weights, execution.mode())?;
                job.checkpoint = Some(fingerprint_of(&file)?);
                job.weights = Some(about);
                job.execution = Some(*execution);
                job.image_size = trained;
            }
        }
        job.env_config().map_err(PolicyError::Observation)?;
        Ok(job)
    }

    /// A fresh agent (each worker makes its own).
    pub fn agent(&self, device: &burn::prelude::Device) -> Result<Agent, PolicyError> {
        Ok(match self {
            PolicySpec::Expert => Agent::Expert,
            PolicySpec::StayStill => Agent::StayStill,
            PolicySpec::Run { dir, weights, execution } => {
                Agent::Policy(Box::new(Policy::load(dir, *weights, *execution, device)?))
            }
        })
    }
}

/// How [`run`] spreads the work.
#[derive(Clone, Debug)]
pub struct JobOptions {
    /// Sessions (and worker threads) per server.
    pub sessions_per_server: usize,
    /// Client settings (its `timeout` decides when a hung server counts as failed).
    pub client: ClientOptions,
    /// Show a progress bar.
    pub progress: bool,
    /// Episodes with index below this get pictures (overview with the tip path, wrist GIF).
    pub pictures: usize,
    /// Where the pictures go.
    pub pictures_dir: Option<PathBuf>,
}

/// Errors that stop a job before or while it runs.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// Bad arguments.
    #[error("{0}")]
    Invalid(String),
    /// The policy cannot act (every worker would fail the same way).
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// Makes one worker's agent (each worker has its own policy state).
pub type AgentFactory<'a> = &'a (dyn Fn() -> Result<Agent, PolicyError> + Sync);

/// Runs the episodes of `shard` of `job` on `servers`; calls `on_episode` after each finished
/// one. Returns the part even when servers failed: what no server could finish is `missing`.
pub fn run(
    job: &Job,
    shard: Shard,
    servers: &[String],
    make_agent: AgentFactory,
    options: &JobOptions,
    on_episode: &(dyn Fn(&EpisodeRecord) + Sync),
) -> Result<Part, JobError> {
    let config = job.env_config().map_err(JobError::Invalid)?;
    if servers.is_empty() {
        return Err(JobError::Invalid("no server to evaluate on (`--servers`)".into()));
    }
    if options.sessions_per_server == 0 {
        return Err(JobError::Invalid("invalid `--sessions-per-server` 0: at least 1".into()));
    }
    let start = Instant::now();
    let todo = shard.episodes(job.episodes);
    let queue = WorkQueue::<Gathered>::new(todo.iter().copied().collect());
    let bar = crate::progress::bar(todo.len() as u64, "episodes", options.progress);
    let worker = |server: &str| {
        let fail =
            |error: String| queue.note(|g| g.server_failures.push(ServerFailure { server: server.to_string(), error }));
        let mut client = match EnvClient::connect(server, options.client.clone()) {
            Ok(c) => c,
            Err(e) => return fail(format!("unreachable: {e}")),
        };
        let env = match client.create_env(&config) {
            Ok(env) => env,
            Err(e) => return fail(format!("cannot create the environment: {e}")),
        };
        let mut agent = match make_agent() {
            Ok(a) => a,
            Err(e) => {
                return queue.stop(|g| {
                    g.aborted.get_or_insert(e);
                });
            }
        };
        while let Some(index) = queue.take() {
            let seed = job.seed + index as u64;
            let mut frames = (index < options.pictures).then(Vec::new);
            let result = rollout(&mut client, &env.env_id, index, seed, &mut agent, frames.as_mut());
            match result {
                Ok(r) => {
                    if let (Some(frames), Some(dir)) = (frames, &options.pictures_dir) {
                        // A picture that cannot be made is reported, not worth the episode.
                        let overview = client.render(&env.env_id);
                        if let Err(e) = pictures::save_episode(dir, index, overview.ok().as_ref(), &frames) {
                            eprintln!("mact: pictures of episode {index}: {e}");
                        }
                    }
                    let record = EpisodeRecord {
                        index,
                        seed,
                        tissue: r.info.tissue.to_string(),
                        coverage: r.info.coverage,
                        penalty: r.info.penalty,
                        score: r.info.score,
                        steps: r.info.step,
                        success: r.info.is_success,
                        mean_e_mm: r.info.mean_e_mm,
                        server: server.to_string(),
                        retried: Vec::new(),
                    };
                    on_episode(&record);
                    let (done, mean) = queue.done(|g| g.finish(record));
                    bar.inc(1);
                    bar.set_message(format!("mean score {mean:.1} over {done}"));
                }
                Err(RolloutError::Client(e)) => {
                    let failed = FailedTry { server: server.to_string(), error: e.to_string() };
                    queue.give_back(index, |g| g.tries.entry(index).or_default().push(failed));
                    return fail(format!("failed mid-job: {e}"));
                }
                Err(RolloutError::Policy(e)) => {
                    return queue.stop(|g| {
                        g.aborted.get_or_insert(e);
                    });
                }
            }
        }
        let _ = client.close_env(&env.env_id);
    };
    std::thread::scope(|s| {
        for server in servers {
            for _ in 0..options.sessions_per_server {
                s.spawn(|| worker(server));
            }
        }
    });
    bar.finish_and_clear();
    let (pending, state) = queue.into_parts();
    if let Some(e) = state.aborted {
        return Err(e.into());
    }
    let mut episodes = state.finished;
    episodes.sort_by_key(|r| r.index);
    let mut missing: Vec<usize> = pending.into_iter().collect();
    missing.sort();
    Ok(Part {
        job: job.clone(),
        shards: vec![shard],
        episodes,
        missing,
        server_failures: state.server_failures,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

/// What the workers of a job gather under the queue's lock.
#[derive(Default)]
struct Gathered {
    /// Failed tries by episode index, until the episode finishes.
    tries: std::collections::HashMap<usize, Vec<FailedTry>>,
    finished: Vec<EpisodeRecord>,
    score_sum: f64,
    server_failures: Vec<ServerFailure>,
    aborted: Option<PolicyError>,
}

impl Gathered {
    /// Records a finished episode; returns episodes done and their mean score.
    fn finish(&mut self, mut record: EpisodeRecord) -> (usize, f64) {
        record.retried = self.tries.remove(&record.index).unwrap_or_default();
        self.score_sum += record.score;
        self.finished.push(record);
        (self.finished.len(), self.score_sum / self.finished.len() as f64)
    }
}
