//! Batch evaluation against real servers: a server killed or hung mid-job, sharding and merging,
//! the expert through `mact eval` against the in-process expert, and the errors a user meets.

use burn::prelude::Device;
use mact::eval::jobs::{JobOptions, PolicySpec};
use mact::eval::part::{EpisodeRecord, Job, Part, Shard};
use mact::eval::policy::Execution;
use mact::eval::report::{Report, merge};
use mact::learn::training::{TrainOptions, train};
use mact::run::Weights;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;
use tissue_scan_client::{ClientOptions, LocalServer};
mod common;

use common::{STEPS, server, temp_dir, tiny_config};

/// A briefly trained tiny policy (its run folder), made once per test binary.
fn policy_run() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = temp_dir("batch-run");
        let options = TrainOptions { resume: false, progress: false, device: Device::flex() };
        train(&dir, tiny_config(1).with_max_steps(3), &options).unwrap();
        dir
    })
}

fn options(timeout: Duration) -> JobOptions {
    JobOptions {
        sessions_per_server: 1,
        client: ClientOptions { timeout, connect_timeout: Duration::from_secs(1), ..ClientOptions::default() },
        progress: false,
        pictures: 0,
        pictures_dir: None,
    }
}

fn policy_job(episodes: usize) -> (PolicySpec, Job) {
    let spec =
        PolicySpec::Run { dir: policy_run().to_path_buf(), weights: Weights::Last, execution: Execution::FirstAction };
    let mut job = spec.job(("raster", "liver", false), None, episodes, 2000).unwrap();
    job.max_episode_steps = Some(STEPS / 3);
    (spec, job)
}

fn placeless(part: &Part) -> Vec<EpisodeRecord> {
    part.episodes.iter().map(EpisodeRecord::placeless).collect()
}

fn assert_each_once(part: &Part, episodes: usize) {
    let indices: Vec<usize> = part.episodes.iter().map(|r| r.index).collect();
    assert_eq!(indices, (0..episodes).collect::<Vec<_>>(), "every episode exactly once");
    assert!(part.missing.is_empty());
}

/// Runs the policy job on two fresh local servers; `disturb(pid of the second)` is called once,
/// from the worker of the second server, after it finished its first episode.
fn run_with_disturbance(episodes: usize, timeout: Duration, disturb: &(dyn Fn(u32) + Sync)) -> Part {
    let (spec, job) = policy_job(episodes);
    let (a, b) = (LocalServer::start().unwrap(), LocalServer::start().unwrap());
    let servers = vec![a.address().to_string(), b.address().to_string()];
    let (victim, pid, done) = (b.address().to_string(), b.pid(), AtomicBool::new(false));
    let on_episode = |r: &EpisodeRecord| {
        if r.server == victim && !done.swap(true, Ordering::SeqCst) {
            disturb(pid);
        }
    };
    let agent = || spec.agent(&Device::flex());
    let part = mact::eval::jobs::run(&job, Shard::WHOLE, &servers, &agent, &options(timeout), &on_episode).unwrap();
    assert!(done.load(Ordering::SeqCst), "the second server finished an episode before it was disturbed");
    let retried: Vec<&EpisodeRecord> = part.episodes.iter().filter(|r| !r.retried.is_empty()).collect();
    assert_eq!(retried.len(), 1, "the episode the failed server was on is retried once: {:?}", part.episodes);
    assert_eq!(retried[0].retried[0].server, victim);
    assert_eq!(retried[0].server, servers[0], "and finished on the other server");
    assert!(part.server_failures.iter().any(|f| f.server == victim), "{:?}", part.server_failures);
    drop((a, b));
    part
}

fn undisturbed(episodes: usize) -> &'static Part {
    static PART: OnceLock<Part> = OnceLock::new();
    PART.get_or_init(|| {
        let (spec, job) = policy_job(episodes);
        let agent = || spec.agent(&Device::flex());
        let servers = [server().to_string()];
        mact::eval::jobs::run(&job, Shard::WHOLE, &servers, &agent, &options(Duration::from_secs(30)), &|_| ()).unwrap()
    })
}

const EPISODES: usize = 6;

#[test]
fn a_server_killed_midway_loses_no_episode_and_changes_no_result() {
    let kill = |pid: u32| unsafe {
        libc::kill(pid as i32, libc::SIGKILL);
    };
    let part = run_with_disturbance(EPISODES, Duration::from_secs(30), &kill);
    assert_each_once(&part, EPISODES);
    let reference = undisturbed(EPISODES);
    assert_each_once(reference, EPISODES);
    assert_eq!(placeless(&part), placeless(reference), "per-episode results equal an undisturbed run's");
}

#[test]
fn a_server_that_hangs_is_timed_out_and_its_episode_retried() {
    // SIGSTOP: the process stays, its socket stays open, it never answers.
    let stopped = Arc::new(std::sync::Mutex::new(None));
    let stop = |pid: u32| {
        unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
        *stopped.lock().unwrap() = Some(pid);
    };
    let part = run_with_disturbance(EPISODES, Duration::from_secs(2), &stop);
    if let Some(pid) = *stopped.lock().unwrap() {
        unsafe { libc::kill(pid as i32, libc::SIGCONT) };
    }
    assert_each_once(&part, EPISODES);
    assert_eq!(placeless(&part), placeless(undisturbed(EPISODES)));
}

fn expert_job(episodes: usize, seed: u64) -> Job {
    PolicySpec::Expert.job(("contour", "liver", false), Some(32), episodes, seed).unwrap()
}

fn expert_part(job: &Job, shard: Shard, servers: &[String]) -> Part {
    let agent = || PolicySpec::Expert.agent(&Device::flex());
    mact::eval::jobs::run(job, shard, servers, &agent, &options(Duration::from_secs(30)), &|_| ()).unwrap()
}

#[test]
fn three_shards_merge_to_the_unsharded_report() {
    let job = expert_job(7, 1000);
    let servers = [server().to_string()];
    let whole = Report::new(expert_part(&job, Shard::WHOLE, &servers)).unwrap();
    let root = temp_dir("batch-shards");
    let mut dirs = Vec::new();
    for index in [2, 0, 1] {
        let part = expert_part(&job, Shard { index, count: 3 }, &servers);
        assert_eq!(part.episodes.iter().map(|r| r.index % 3).collect::<Vec<_>>(), vec![index; part.episodes.len()]);
        let dir = root.join(format!("shard-{index}-of-3"));
        Report::new(part).unwrap().write(&dir).unwrap();
        dirs.push(dir);
    }
    let merged = Report::new(merge(&dirs).unwrap()).unwrap();
    let summary = |r: &Report| serde_json::to_value(&r.summary).unwrap();
    assert_eq!(summary(&merged), summary(&whole));
    assert_eq!(serde_json::to_value(&merged.ci95).unwrap(), serde_json::to_value(&whole.ci95).unwrap());
    assert_eq!(placeless(&merged.part), placeless(&whole.part));
    assert_eq!(merged.part.job, whole.part.job);
    assert_eq!(merged.csv(), whole.csv(), "same CSV (one server in both)");

    // Parts of different jobs are refused, naming the field; so are duplicates and gaps.
    let other = root.join("other-seed");
    Report::new(expert_part(&expert_job(7, 5000), Shard { index: 1, count: 3 }, &servers))
        .unwrap()
        .write(&other)
        .unwrap();
    let err = merge(&[dirs[0].clone(), other]).unwrap_err();
    assert!(err.contains("`seed`") && err.contains("5000") && err.contains("1000"), "{err}");
    let err = merge(&[dirs[0].clone(), dirs[0].clone()]).unwrap_err();
    assert!(err.contains("given twice"), "{err}");
    let err = merge(&dirs[..2]).unwrap_err();
    assert!(err.contains("shard 1/3 is missing"), "{err}"); // dirs hold shards 2, 0, 1
    let err = merge(&[root.join("nowhere")]).unwrap_err();
    assert!(err.contains("nowhere"), "{err}");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn the_expert_through_mact_eval_matches_tissue_scan_expert() {
    let (a, b) = (LocalServer::start().unwrap(), LocalServer::start().unwrap());
    let job = PolicySpec::Expert.job(("raster", "liver", false), None, 4, 1000).unwrap();
    let part = expert_part(&job, Shard::WHOLE, &[a.address().to_string(), b.address().to_string()]);
    let report = Report::new(part).unwrap();
    let library = Arc::new(tissue_scan_core::TissueLibrary::load_default().unwrap());
    let config = job.env_config().unwrap();
    let expert = tissue_scan_core::rollout::run_expert(&config, &library, 4, 1000).unwrap();
    assert_eq!(serde_json::to_value(&report.summary).unwrap(), serde_json::to_value(&expert).unwrap());
    assert!(report.summary.mean_score > 95.0);
}

#[test]
fn unreachable_servers_are_named_and_the_job_goes_on() {
    let job = expert_job(3, 1000);
    let dead = "127.0.0.1:1".to_string();
    let part = expert_part(&job, Shard::WHOLE, &[dead.clone(), server().to_string()]);
    assert_each_once(&part, 3);
    assert!(part.server_failures.iter().any(|f| f.server == dead && f.error.contains("unreachable")));

    // No server left: every episode is missing, none is invented.
    let part = expert_part(&job, Shard::WHOLE, std::slice::from_ref(&dead));
    assert!(part.episodes.is_empty());
    assert_eq!(part.missing, vec![0, 1, 2]);

    // A name that resolves to nothing is reported, the others kept.
    let (servers, failed) =
        mact::eval::servers::resolve_servers(&["no-such-host.invalid:50051".into(), server().into()]);
    assert_eq!(servers, vec![server().to_string()]);
    assert!(failed[0].server.contains("no-such-host.invalid"), "{failed:?}");
    // One name with many addresses gives all of them (here: localhost, v4 and maybe v6).
    let port = server().rsplit(':').next().unwrap();
    let (servers, _) = mact::eval::servers::resolve_servers(&[format!("localhost:{port}")]);
    assert!(servers.iter().any(|s| s == &format!("127.0.0.1:{port}") || s == &format!("localhost:{port}")));
}

#[test]
fn the_cli_rejects_bad_shards_and_names_the_flag() {
    let mact = env!("CARGO_BIN_EXE_mact");
    for (shard, what) in [("3/3", "--shard"), ("1/0", "--shard"), ("x", "--shard")] {
        let out = std::process::Command::new(mact)
            .args(["eval", "--policy", "expert", "--servers", server(), "--shard", shard])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(what), "{shard}: {err}");
    }
    let out = std::process::Command::new(mact)
        .args(["eval", "--policy", "expert", "--servers", server()])
        .env("JOB_COMPLETION_INDEX", "5")
        .env("JOB_COMPLETION_COUNT", "2")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("JOB_COMPLETION_INDEX"), "{err}");
}

#[test]
fn the_cli_writes_reports_and_pictures() {
    let out = temp_dir("batch-cli");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_mact"))
        .args(["eval", "--policy", "expert", "--task", "contour", "--episodes", "2", "--image-size", "64"])
        .args(["--servers", server(), "--pictures", "1", "--out"])
        .arg(&out)
        .env("SLURM_ARRAY_TASK_ID", "3")
        .env("SLURM_ARRAY_TASK_MIN", "3")
        .env("SLURM_ARRAY_TASK_COUNT", "2")
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    // SLURM task 3 of an array 3-4: shard 0 of 2, the even episodes, in shard-0-of-2.
    let shard = out.join("shard-0-of-2");
    let csv = std::fs::read_to_string(shard.join("report.csv")).unwrap();
    assert_eq!(csv.lines().count(), 2, "{csv}");
    assert!(csv.lines().nth(1).unwrap().starts_with("0,1000,liver,"), "{csv}");
    assert!(std::fs::read_to_string(shard.join("report.md")).unwrap().contains("| expert | contour | liver | 1 |"));
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(shard.join("report.json")).unwrap()).unwrap();
    assert_eq!(json["shards"][0]["index"], 0);
    assert!(json["ci95"]["score"]["low"].as_f64().unwrap() <= json["mean_score"].as_f64().unwrap());
    // The pictured episode: the overview (320 x 240) and an animated GIF of its 100 wrist frames.
    let (overview, gif) = mact::eval::pictures::paths(&shard.join("pictures"), 0);
    let png = tissue_scan_core::image_io::decode_png(&std::fs::read(overview).unwrap()).unwrap();
    assert_eq!((png.width, png.height), (320, 240));
    let gif = std::fs::read(gif).unwrap();
    assert!(gif.starts_with(b"GIF89a"));
    let frames = gif.windows(2).filter(|w| w == &[0x21, 0xF9]).count();
    assert!(frames >= 100, "{frames} frames");
    std::fs::remove_dir_all(out).unwrap();
}
