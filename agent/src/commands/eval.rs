//! `mact eval` and `mact eval merge`.

use super::TaskArgs;
use burn::prelude::Device;
use mact::eval::jobs::{JobOptions, PolicySpec};
use mact::eval::part::Shard;
use mact::eval::report::{Report, merge_into};
use mact::eval::servers::{Servers, client_options};
use mact::run::Weights;
use std::path::PathBuf;

#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct Command {
    #[command(subcommand)]
    merge: Option<Subcommand>,
    #[command(flatten)]
    args: Args,
}

#[derive(clap::Subcommand)]
enum Subcommand {
    /// Merge the reports of a sharded job's parts into the report of the whole job.
    Merge {
        /// Part folders (or their report.json files).
        #[arg(required = true)]
        parts: Vec<PathBuf>,
        /// Where the merged report goes.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(clap::Args)]
struct Args {
    /// A training run folder, or "expert", or "still" (a policy that stays where it is).
    #[arg(long, alias = "checkpoint", required = true)]
    policy: Option<String>,
    #[command(flatten)]
    scene: TaskArgs,
    /// Episodes of the whole job (seeds seed .. seed + N - 1).
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Seed of the first episode (the recorded datasets use 0 ..; 1000 keeps clear of them).
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Server addresses host:port (or unix:PATH), comma-separated; a name may resolve to many
    /// servers (a headless Service). Default: start local servers, one per core.
    #[arg(long, alias = "server", value_delimiter = ',')]
    servers: Vec<String>,
    /// Local servers to start when no --servers are given (default: one per core).
    #[arg(long)]
    local_servers: Option<usize>,
    /// Sessions per server (one thread each).
    #[arg(long, alias = "workers-per-server", default_value_t = 1)]
    sessions_per_server: usize,
    /// Run shard I of N (episodes i with i % N == I); also read from JOB_COMPLETION_INDEX /
    /// JOB_COMPLETION_COUNT (Kubernetes Indexed Job) or SLURM_ARRAY_TASK_ID / _COUNT.
    #[arg(long)]
    shard: Option<String>,
    /// Seconds a server may take to answer one request before it counts as hung.
    #[arg(long, default_value_t = 30.0)]
    timeout: f64,
    #[command(flatten)]
    execution: super::ExecutionArgs,
    /// Which weights of a run: best (by validation rollout score, when the run kept one) or last
    /// (the newest checkpoint's).
    #[arg(long, value_enum, default_value = "best")]
    weights: Weights,
    /// Side of the wrist images the environment renders (default: what the checkpoint's
    /// recordings were made at; a trained policy accepts only that).
    #[arg(long)]
    image_size: Option<u32>,
    /// Report folder (report.json, report.csv, report.md, pictures/); a shard writes
    /// OUT/shard-I-of-N. Default: out/eval/POLICY-TASK-TISSUE.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Episodes (the first ones) to save pictures of: overview with the tip path, wrist GIF.
    #[arg(long, default_value_t = 3)]
    pictures: usize,
    /// Print the report as JSON instead of a line.
    #[arg(long)]
    json: bool,
}

pub fn run(command: Command) -> super::Result {
    let a = match command.merge {
        Some(Subcommand::Merge { parts, out }) => {
            let report = merge_into(&parts, &out)?;
            println!("{}", report.headline());
            println!("merged {} parts into {}", parts.len(), out.display());
            return Ok(());
        }
        None => command.args,
    };
    let device = Device::default();
    let execution = a.execution.execution()?;
    let spec = PolicySpec::parse(a.policy.as_deref().expect("required by clap"), a.weights, execution);
    let TaskArgs { task, tissue, dynamic } = &a.scene;
    let job = spec.job((task, tissue, *dynamic), a.image_size, a.episodes, a.seed)?;
    let shard = Shard::resolve(a.shard.as_deref())?;
    let out = shard.out(&a.out.clone().unwrap_or_else(|| job.default_out()));
    let client = client_options(a.timeout)?;
    let servers = Servers::from_flags(&a.servers, a.local_servers)?;
    let options = JobOptions {
        sessions_per_server: a.sessions_per_server,
        client,
        progress: !a.json,
        pictures: a.pictures,
        pictures_dir: Some(out.join("pictures")),
    };
    let make_agent = || spec.agent(&device);
    let mut part = mact::eval::jobs::run(&job, shard, &servers.addresses, &make_agent, &options, &|_| ())?;
    part.server_failures.splice(0..0, servers.unresolved.iter().cloned());
    for f in &part.server_failures {
        eprintln!("mact: server {}: {}", f.server, f.error);
    }
    let missing = part.missing.clone();
    let report = Report::new(part)?;
    report.write(&out)?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{}", report.headline());
        println!("report in {}/report.{{json,csv,md}}", out.display());
    }
    if !missing.is_empty() {
        return Err(format!("no server left for episodes {missing:?} (the report holds the others)").into());
    }
    Ok(())
}
