//! Batch evaluation: the episodes of one job (or of one shard of it) spread over many servers,
//! one session per worker, pulled from a shared queue. A server that dies or hangs loses only
//! the episode its workers were running: that episode goes back on the queue for the other
//! workers, and its record says where it failed. Episode `i` always has seed `seed + i` and a
//! freshly reset policy, so the per-episode results do not depend on the sharding, the servers
//! or the retries.

use crate::eval::{Agent, EvalRolloutError, rollout};
use crate::pictures;
use crate::policy::{Execution, PolicyError};
use std::collections::VecDeque;
use std::net::ToSocketAddrs;
use std::path::PathBuf;
use std::sync::{Condvar, Mutex};
use std::time::Instant;
use tissue_scan_client::{ClientOptions, EnvClient, LocalServer, LocalServerOptions};
use tissue_scan_core::{EnvConfig, TissueChoice};

/// What identifies an evaluation: parts of one job agree on all of it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Job {
    /// "expert", "still", or the training run folder.
    pub policy: String,
    /// Fingerprint of the checkpoint (its model file), for a trained policy.
    pub checkpoint: Option<String>,
    /// How a trained policy executes its chunks.
    pub execution: Option<Execution>,
    /// contour or raster.
    pub task: String,
    /// Tissue name or "all".
    pub tissue: String,
    /// Shifted tissue.
    pub dynamic: bool,
    /// Wrist image side the environment renders.
    pub image_size: u32,
    /// Seed of episode 0 (episode i: seed + i).
    pub seed: u64,
    /// Episodes of the whole job.
    pub episodes: usize,
    /// Episode length (`None`: the task's, 100 contour / 150 raster).
    #[serde(default)]
    pub max_episode_steps: Option<u32>,
}

impl Job {
    /// The environment every session of the job creates.
    pub fn env_config(&self) -> Result<EnvConfig, String> {
        let task = self.task.parse().map_err(|e| format!("invalid `task`: {e}"))?;
        let tissue: TissueChoice = self.tissue.parse().map_err(|e| format!("invalid `tissue`: {e}"))?;
        Ok(EnvConfig {
            task,
            tissue,
            dynamic: self.dynamic,
            image_size: self.image_size,
            max_episode_steps: self.max_episode_steps,
            ..EnvConfig::default()
        })
    }
}

/// Who acts in a job: a trained run (with its execution), the expert, or the still policy.
#[derive(Clone, Debug)]
pub enum PolicySpec {
    /// A training run folder.
    Run {
        /// The folder.
        dir: PathBuf,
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
    pub fn parse(name: &str, execution: Execution) -> PolicySpec {
        match name {
            "expert" => PolicySpec::Expert,
            "still" => PolicySpec::StayStill,
            dir => PolicySpec::Run { dir: PathBuf::from(dir), execution },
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
            PolicySpec::Run { dir, execution } => {
                let run = crate::training::RunDir(dir.clone());
                let trained = run.load_config()?.source_image_size as u32;
                if let Some(asked) = image_size.filter(|s| *s != trained) {
                    return Err(PolicyError::Observation(format!(
                        "invalid `--image-size` {asked}: the checkpoint was trained on {trained} px recordings"
                    )));
                }
                job.policy = dir.display().to_string();
                job.checkpoint = Some(run.fingerprint()?);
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
            PolicySpec::Run { dir, execution } => {
                Agent::Policy(Box::new(crate::policy::Policy::load(dir, *execution, device)?))
            }
        })
    }
}

/// Starts `n` local servers (each dies with this process); their addresses.
pub fn start_local_servers(n: usize) -> Result<(Vec<LocalServer>, Vec<String>), tissue_scan_client::ClientError> {
    let servers = (0..n.max(1))
        .map(|_| LocalServer::start_with(LocalServerOptions { die_with_parent: true, ..LocalServerOptions::default() }))
        .collect::<Result<Vec<_>, _>>()?;
    let addresses = servers.iter().map(|s| s.address().to_string()).collect();
    Ok((servers, addresses))
}

/// Shard `index` of `count`: the episodes `i` with `i % count == index`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    /// 0-based.
    pub index: usize,
    /// Shards of the job.
    pub count: usize,
}

impl Shard {
    /// The whole job.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Parses `I/N` (0 <= I < N).
    pub fn parse(text: &str) -> Result<Shard, String> {
        let bad = || format!("invalid `--shard` {text:?}: expected I/N with 0 <= I < N, e.g. 0/4");
        let (i, n) = text.split_once('/').ok_or_else(bad)?;
        let (index, count) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    /// The shard an orchestrator assigned this process: a Kubernetes Indexed Job
    /// (`JOB_COMPLETION_INDEX`, with the count in `JOB_COMPLETION_COUNT`) or a SLURM job array
    /// (`SLURM_ARRAY_TASK_ID` and `SLURM_ARRAY_TASK_COUNT`, ids from `SLURM_ARRAY_TASK_MIN`).
    pub fn from_env(get: impl Fn(&str) -> Option<String>) -> Result<Option<Shard>, String> {
        let pair = |id: &str, count: &str, min: Option<&str>| -> Result<Option<Shard>, String> {
            let Some(raw) = get(id) else { return Ok(None) };
            let number =
                |name: &str, v: String| v.trim().parse::<usize>().map_err(|_| format!("invalid `{name}` {v:?}"));
            let mut index = number(id, raw)?;
            if let Some(min) = min.and_then(|m| get(m).map(|v| (m, v))) {
                index = index.checked_sub(number(min.0, min.1)?).ok_or_else(|| format!("`{id}` below `{}`", min.0))?;
            }
            let count = get(count).ok_or_else(|| format!("`{id}` is set but `{count}` is not"))?;
            let count = number(count.as_str(), count.clone())?;
            Shard::parse(&format!("{index}/{count}")).map(Some).map_err(|e| format!("{e} (from `{id}`)"))
        };
        match pair("JOB_COMPLETION_INDEX", "JOB_COMPLETION_COUNT", None)? {
            Some(s) => Ok(Some(s)),
            None => pair("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", Some("SLURM_ARRAY_TASK_MIN")),
        }
    }

    /// The episode indices of this shard, in order.
    pub fn episodes(self, total: usize) -> Vec<usize> {
        (self.index..total).step_by(self.count).collect()
    }
}

/// One finished episode as the report lists it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeRecord {
    /// Episode index in the job.
    pub index: usize,
    /// Reset seed.
    pub seed: u64,
    /// Tissue of the episode.
    pub tissue: String,
    /// Final coverage (percent).
    pub coverage: f64,
    /// Final penalty.
    pub penalty: f64,
    /// Final score.
    pub score: f64,
    /// Steps.
    pub steps: u32,
    /// Coverage >= 90 and mean e < 5 mm.
    pub success: bool,
    /// Mean tip-to-surface distance (mm).
    pub mean_e_mm: f64,
    /// The server that ran it to the end.
    pub server: String,
    /// Earlier tries that a server failure cut short, in order.
    #[serde(default)]
    pub retried: Vec<FailedTry>,
}

impl EpisodeRecord {
    /// What the episode scored, without where it ran.
    pub fn outcome(&self) -> tissue_scan_core::rollout::Outcome {
        tissue_scan_core::rollout::Outcome {
            score: self.score,
            coverage: self.coverage,
            penalty: self.penalty,
            is_success: self.success,
            step: self.steps,
        }
    }

    /// The record without the fields that depend on where it ran (server, retries).
    pub fn placeless(&self) -> EpisodeRecord {
        EpisodeRecord { server: String::new(), retried: Vec::new(), ..self.clone() }
    }
}

/// A try of an episode that a server failure cut short.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FailedTry {
    /// The server it ran on.
    pub server: String,
    /// What went wrong.
    pub error: String,
}

/// A server given (or found behind a DNS name) that never took part, or dropped out.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ServerFailure {
    /// Its address.
    pub server: String,
    /// What went wrong.
    pub error: String,
}

/// What one run of [`run`] produced: the job, the shard, its episodes by index, and what failed.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Part {
    /// The job.
    pub job: Job,
    /// Shards covered (one for a run, all of them after a merge).
    pub shards: Vec<Shard>,
    /// Finished episodes, by index (`per_episode`: `episodes` is the count in a report).
    #[serde(rename = "per_episode")]
    pub episodes: Vec<EpisodeRecord>,
    /// Episodes of these shards that no server could finish.
    #[serde(default)]
    pub missing: Vec<usize>,
    /// Servers that could not be used or failed.
    #[serde(default)]
    pub server_failures: Vec<ServerFailure>,
    /// Wall time of the run(s), seconds.
    #[serde(default)]
    pub wall_seconds: f64,
}

/// How [`run`] spreads the work.
#[derive(Clone, Debug)]
pub struct BatchOptions {
    /// Sessions (and worker threads) per server.
    pub workers_per_server: usize,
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
pub enum BatchError {
    /// Bad arguments.
    #[error("{0}")]
    Invalid(String),
    /// The policy cannot act (every worker would fail the same way).
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

/// Makes one worker's agent (each worker has its own policy state).
pub type AgentFactory<'a> = &'a (dyn Fn() -> Result<Agent, PolicyError> + Sync);

/// Resolves each address; a name with many addresses (a headless Service) gives all of them.
/// Returns the servers and the addresses that did not resolve.
pub fn resolve_servers(addresses: &[String]) -> (Vec<String>, Vec<ServerFailure>) {
    let (mut servers, mut failures) = (Vec::new(), Vec::new());
    for address in addresses {
        let bare = address.trim_start_matches("http://").trim_start_matches("https://");
        // IP literals and Unix sockets stay as given; names are looked up.
        if bare.parse::<std::net::SocketAddr>().is_ok() || bare.starts_with("unix:") {
            servers.push(bare.to_string());
            continue;
        }
        match bare.to_socket_addrs() {
            Ok(found) => {
                let mut found: Vec<String> = found.map(|a| a.to_string()).collect();
                found.dedup();
                match found.len() {
                    0 => {
                        failures.push(ServerFailure { server: address.clone(), error: "resolves to no address".into() })
                    }
                    1 => servers.push(bare.to_string()),
                    _ => servers.extend(found),
                }
            }
            Err(e) => failures.push(ServerFailure { server: address.clone(), error: format!("cannot resolve: {e}") }),
        }
    }
    servers.sort();
    servers.dedup();
    (servers, failures)
}

/// Runs the episodes of `shard` of `job` on `servers`; calls `on_episode` after each finished
/// one. Returns the part even when servers failed: what no server could finish is `missing`.
pub fn run(
    job: &Job,
    shard: Shard,
    servers: &[String],
    make_agent: AgentFactory,
    options: &BatchOptions,
    on_episode: &(dyn Fn(&EpisodeRecord) + Sync),
) -> Result<Part, BatchError> {
    let config = job.env_config().map_err(BatchError::Invalid)?;
    if servers.is_empty() {
        return Err(BatchError::Invalid("no server to evaluate on (`--servers`)".into()));
    }
    if options.workers_per_server == 0 {
        return Err(BatchError::Invalid("invalid `--workers-per-server` 0: at least 1".into()));
    }
    let start = Instant::now();
    let todo = shard.episodes(job.episodes);
    let queue = Queue::new(todo.iter().copied().collect());
    let bar = crate::progress::bar(todo.len() as u64, "episodes", options.progress);
    let worker = |server: &str| {
        let fail = |error: String| queue.server_failed(ServerFailure { server: server.to_string(), error });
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
            Err(e) => return queue.abort(e),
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
                    let (done, mean) = queue.finish(record);
                    bar.inc(1);
                    bar.set_message(format!("mean score {mean:.1} over {done}"));
                }
                Err(EvalRolloutError::Client(e)) => {
                    queue.give_back(index, FailedTry { server: server.to_string(), error: e.to_string() });
                    return fail(format!("failed mid-job: {e}"));
                }
                Err(EvalRolloutError::Policy(e)) => return queue.abort(e),
            }
        }
        let _ = client.close_env(&env.env_id);
    };
    std::thread::scope(|s| {
        for server in servers {
            for _ in 0..options.workers_per_server {
                s.spawn(|| worker(server));
            }
        }
    });
    bar.finish_and_clear();
    let state = queue.state.into_inner().expect("queue lock");
    if let Some(e) = state.aborted {
        return Err(e.into());
    }
    let mut episodes = state.finished;
    episodes.sort_by_key(|r| r.index);
    let mut missing: Vec<usize> = state.pending.into_iter().collect();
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

/// The episodes still to run, shared by the workers.
struct Queue {
    state: Mutex<QueueState>,
    wake: Condvar,
}

#[derive(Default)]
struct QueueState {
    pending: VecDeque<usize>,
    in_flight: usize,
    /// Failed tries by episode index, until the episode finishes.
    tries: std::collections::HashMap<usize, Vec<FailedTry>>,
    finished: Vec<EpisodeRecord>,
    score_sum: f64,
    server_failures: Vec<ServerFailure>,
    aborted: Option<PolicyError>,
}

impl Queue {
    fn new(pending: VecDeque<usize>) -> Self {
        Queue { state: Mutex::new(QueueState { pending, ..QueueState::default() }), wake: Condvar::new() }
    }

    /// The next episode; waits while others are still running (one may come back); `None` when
    /// all are done or the job was aborted.
    fn take(&self) -> Option<usize> {
        let mut s = self.state.lock().expect("queue lock");
        loop {
            if s.aborted.is_some() {
                return None;
            }
            if let Some(i) = s.pending.pop_front() {
                s.in_flight += 1;
                return Some(i);
            }
            if s.in_flight == 0 {
                return None;
            }
            s = self.wake.wait(s).expect("queue lock");
        }
    }

    /// Records a finished episode; returns episodes done and their mean score.
    fn finish(&self, mut record: EpisodeRecord) -> (usize, f64) {
        let mut s = self.state.lock().expect("queue lock");
        record.retried = s.tries.remove(&record.index).unwrap_or_default();
        s.in_flight -= 1;
        s.score_sum += record.score;
        s.finished.push(record);
        self.wake.notify_all();
        (s.finished.len(), s.score_sum / s.finished.len() as f64)
    }

    /// Puts an episode whose server failed back at the front of the queue.
    fn give_back(&self, index: usize, failed: FailedTry) {
        let mut s = self.state.lock().expect("queue lock");
        s.in_flight -= 1;
        s.pending.push_front(index);
        s.tries.entry(index).or_default().push(failed);
        self.wake.notify_all();
    }

    fn server_failed(&self, failure: ServerFailure) {
        self.state.lock().expect("queue lock").server_failures.push(failure);
    }

    fn abort(&self, error: PolicyError) {
        let mut s = self.state.lock().expect("queue lock");
        s.aborted.get_or_insert(error);
        self.wake.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env<'a>(vars: &'a [(&str, &str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| vars.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string())
    }

    #[test]
    fn shards_come_from_flags_and_orchestrators() {
        assert_eq!(Shard::parse("2/5"), Ok(Shard { index: 2, count: 5 }));
        for bad in ["5/5", "1/0", "-1/3", "a/b", "3"] {
            assert!(Shard::parse(bad).unwrap_err().contains("--shard"), "{bad}");
        }
        assert_eq!(Shard { index: 1, count: 3 }.episodes(8), vec![1, 4, 7]);
        let k8s = [("JOB_COMPLETION_INDEX", "3"), ("JOB_COMPLETION_COUNT", "4")];
        assert_eq!(Shard::from_env(env(&k8s)), Ok(Some(Shard { index: 3, count: 4 })));
        let slurm = [("SLURM_ARRAY_TASK_ID", "7"), ("SLURM_ARRAY_TASK_MIN", "5"), ("SLURM_ARRAY_TASK_COUNT", "3")];
        assert_eq!(Shard::from_env(env(&slurm)), Ok(Some(Shard { index: 2, count: 3 })));
        assert_eq!(Shard::from_env(env(&[])), Ok(None));
        let half = [("JOB_COMPLETION_INDEX", "0")];
        assert!(Shard::from_env(env(&half)).unwrap_err().contains("JOB_COMPLETION_COUNT"));
        let out = [("JOB_COMPLETION_INDEX", "4"), ("JOB_COMPLETION_COUNT", "4")];
        assert!(Shard::from_env(env(&out)).unwrap_err().contains("JOB_COMPLETION_INDEX"));
    }
}
