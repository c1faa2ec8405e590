//! `mact`: record demonstrations, train MACT / ACT on them, evaluate policies, benchmark.

use burn::prelude::Device;
use clap::{Parser, Subcommand};
use mact::batch::{BatchOptions, PolicySpec, Shard};
use mact::collect::{CollectOptions, LocalServer, collect};
use mact::dataset::{Dataset, Recording};
use mact::model::resnet::NormKind;
use mact::policy::Execution;
use mact::report::Report;
use mact::training::{Preset, TrainConfig, TrainOptions};
use std::path::PathBuf;
use std::process::ExitCode;
use tissue_scan_client::ClientOptions;

#[derive(Parser)]
#[command(name = "mact", version, about = "MACT agent: record demonstrations, train, evaluate, benchmark")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record scripted-expert episodes through a TissueScan server (resumes an interrupted run).
    Collect {
        #[command(flatten)]
        scene: TaskArgs,
        /// Episodes the dataset should hold.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Dataset directory.
        #[arg(long)]
        out: PathBuf,
        /// Server address host:port; default: start a local one.
        #[arg(long)]
        server: Option<String>,
        /// Parallel sessions.
        #[arg(long, default_value_t = 2)]
        workers: usize,
        /// Seed of episode 0 (episode i uses seed + i).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Wrist image side.
        #[arg(long, default_value_t = 240)]
        size: u32,
        /// Steps per episode (0: the task's default, 100 contour / 150 raster).
        #[arg(long, default_value_t = 0)]
        max_steps: u32,
    },
    /// Train MACT (ACT with --history 1) on recorded demonstrations (resumable).
    Train(Box<TrainArgs>),
    /// Roll a policy out on held-out seeds through a TissueScan server.
    Eval(Box<EvalCommand>),
    /// Training samples/s (naive vs shared-frame batches) and policy latency, cpu preset.
    Bench {
        /// Optimizer steps measured per training configuration.
        #[arg(long, default_value_t = 8)]
        steps: usize,
        /// Policy steps measured per T.
        #[arg(long, default_value_t = 50)]
        policy_steps: usize,
        /// The T values to measure.
        #[arg(long = "T", value_delimiter = ',', default_values_t = [1, 5, 15])]
        history: Vec<usize>,
        /// One JSON object per measurement.
        #[arg(long)]
        json: bool,
    },
    /// The paper's Table I in our simulator: collect, train every row, evaluate, write the table
    /// (resumes where it stopped).
    Reproduce {
        /// Network preset.
        #[arg(long, value_enum, default_value = "cpu")]
        preset: Preset,
        /// Raster on one tissue only, Script / ACT / MACT T=5 (first action and TE) / still,
        /// 4.5-minute budgets, 20 held-out episodes: 8-15 minutes on 2 cores.
        #[arg(long)]
        quick: bool,
        /// Working folder (datasets, runs, reports, pictures); default out/reproduce-PRESET[-quick].
        #[arg(long)]
        out: Option<PathBuf>,
        /// The table's Markdown file; default docs/RESULTS.md (the whole table) or OUT/RESULTS.md
        /// (--quick, --rows, --columns).
        #[arg(long)]
        results: Option<PathBuf>,
        /// Training budget per network in minutes of 2 cores (default: 10 full, 4.5 quick).
        #[arg(long)]
        budget_minutes: Option<f64>,
        /// Held-out episodes per evaluation (default: 50 full, 20 quick).
        #[arg(long)]
        eval_episodes: Option<usize>,
        /// Local servers to evaluate on (default: one per core).
        #[arg(long)]
        local_servers: Option<usize>,
        /// Only these rows (keys, comma-separated: script, act_t1_k5, mact_t5_k5, ... still).
        #[arg(long, value_delimiter = ',')]
        rows: Vec<String>,
        /// Only these settings (raster_1, contour_1, raster_5), run in the order given.
        #[arg(long, value_delimiter = ',')]
        columns: Vec<String>,
    },
    /// Inspect datasets.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Episodes, frames, mean expert score and feature shapes.
    Info {
        /// Dataset directory.
        path: PathBuf,
    },
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Dataset folder(s), comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    data: Vec<PathBuf>,
    /// Run folder (config.json, checkpoint/, metrics.csv, loss.png).
    #[arg(long)]
    out: PathBuf,
    /// Starting point for every size.
    #[arg(long, value_enum, default_value = "cpu")]
    preset: Preset,
    /// T: frames of image history (1 = ACT).
    #[arg(long = "T", alias = "history", default_value_t = 5)]
    history: usize,
    /// K: predicted future positions.
    #[arg(long = "K", alias = "chunk", default_value_t = 5)]
    chunk: usize,
    /// Add a depth backbone.
    #[arg(long)]
    depth: bool,
    /// Leave out the temporal positional embedding (the PosEmb ablation).
    #[arg(long)]
    no_temporal_embedding: bool,
    /// Image side the network sees (default: the preset's).
    #[arg(long)]
    image_size: Option<usize>,
    /// Token width d (default: the preset's).
    #[arg(long)]
    d_model: Option<usize>,
    /// Backbone width (default: the preset's).
    #[arg(long)]
    backbone_width: Option<usize>,
    /// Windows per batch (default: the preset's).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Epochs (one epoch = as many windows as training frames).
    #[arg(long, default_value_t = 100)]
    epochs: usize,
    /// Stop after this many minutes (0: no limit); --resume continues.
    #[arg(long, default_value_t = 0.0)]
    max_minutes: f64,
    /// Stop after this many optimizer steps in total (0: no limit); --resume continues.
    #[arg(long, default_value_t = 0)]
    max_steps: u64,
    /// AdamW learning rate.
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// KL weight.
    #[arg(long, default_value_t = 10.0)]
    kl_weight: f64,
    /// Augmentation strength 0-1.
    #[arg(long, default_value_t = 0.5)]
    augment: f32,
    /// Consecutive windows per batch group (1: independent random windows).
    #[arg(long, default_value_t = 1)]
    window_group: usize,
    /// Run every window's frames through the backbone, even when windows share them.
    #[arg(long)]
    no_shared_frames: bool,
    /// GroupNorm instead of BatchNorm in the backbone.
    #[arg(long)]
    group_norm: bool,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue the run in --out from its newest checkpoint.
    #[arg(long)]
    resume: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// Which task, on which tissue (`mact collect` and `mact eval`).
#[derive(clap::Args)]
struct TaskArgs {
    /// contour or raster.
    #[arg(long, default_value = "raster")]
    task: String,
    /// Tissue name or "all".
    #[arg(long, default_value = "liver")]
    tissue: String,
    /// Shift the tissue once per episode.
    #[arg(long)]
    dynamic: bool,
}

#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct EvalCommand {
    #[command(subcommand)]
    merge: Option<EvalSubcommand>,
    #[command(flatten)]
    args: EvalArgs,
}

#[derive(Subcommand)]
enum EvalSubcommand {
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
struct EvalArgs {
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
    /// Server addresses host:port, comma-separated; a name may resolve to many servers (a
    /// headless Service). Default: start local servers, one per core.
    #[arg(long, alias = "server", value_delimiter = ',')]
    servers: Vec<String>,
    /// Local servers to start when no --servers are given (default: one per core).
    #[arg(long)]
    local_servers: Option<usize>,
    /// Sessions (worker threads) per server.
    #[arg(long, default_value_t = 1)]
    workers_per_server: usize,
    /// Run shard I of N (episodes i with i % N == I); also read from JOB_COMPLETION_INDEX /
    /// JOB_COMPLETION_COUNT (Kubernetes Indexed Job) or SLURM_ARRAY_TASK_ID / _COUNT.
    #[arg(long)]
    shard: Option<String>,
    /// Seconds a server may take to answer one request before it counts as hung.
    #[arg(long, default_value_t = 30.0)]
    timeout: f64,
    /// Temporal ensemble with this alpha (default: the newest chunk's first action).
    #[arg(long)]
    temporal_ensemble: Option<f64>,
    /// Image side to ask the environment for (default: what the checkpoint was trained on).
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

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mact: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), Box<dyn std::error::Error>> {
    match cli.command {
        Command::Collect {
            scene: TaskArgs { task, tissue, dynamic },
            episodes,
            out,
            server,
            workers,
            seed,
            size,
            max_steps,
        } => {
            let task_kind: tissue_scan_core::Task = task.parse()?;
            tissue.parse::<tissue_scan_core::TissueChoice>()?;
            let episode_steps = if max_steps > 0 { max_steps } else { task_kind.default_max_episode_steps() };
            let recording = Recording { task, tissue, dynamic, image_size: size, episode_steps, seed };
            let local = if server.is_none() { Some(LocalServer::start()?) } else { None };
            let address = server.unwrap_or_else(|| local.as_ref().unwrap().address().to_string());
            let start = std::time::Instant::now();
            let before = Dataset::create_or_resume(&out, recording.clone())?.episodes().len();
            let dataset = collect(&address, &out, &CollectOptions { recording, episodes, workers, progress: true })?;
            let recorded = dataset.episodes().len() - before;
            let secs = start.elapsed().as_secs_f64();
            println!(
                "{} episodes in {} ({recorded} new in {secs:.1} s: {:.2} episodes/s, {:.0} steps/s)",
                dataset.episodes().len(),
                out.display(),
                recorded as f64 / secs,
                (recorded * episode_steps as usize) as f64 / secs
            );
        }
        Command::Train(args) => train(*args)?,
        Command::Eval(command) => match command.merge {
            Some(EvalSubcommand::Merge { parts, out }) => {
                let report = Report::new(mact::report::merge(&parts)?)?;
                report.write(&out)?;
                for part in &parts {
                    let dir = if part.is_dir() { part.clone() } else { part.parent().unwrap_or(part).to_path_buf() };
                    copy_pictures(&dir.join("pictures"), &out.join("pictures"))?;
                }
                println!("{}", report.headline());
                println!("merged {} parts into {}", parts.len(), out.display());
            }
            None => eval(command.args)?,
        },
        Command::Bench { steps, policy_steps, history: ts, json } => {
            let device = Device::default();
            let mut results = Vec::new();
            for &history in &ts {
                for batching in ["naive", "shared", "adjacent-pairs"] {
                    results.push(mact::bench::train_rate(history, batching, steps, &device));
                    report_bench(results.last().unwrap(), json);
                }
            }
            for &history in &ts {
                results.push(mact::bench::policy_latency(history, policy_steps, &device));
                report_bench(results.last().unwrap(), json);
            }
        }
        Command::Reproduce {
            preset,
            quick,
            out,
            results,
            budget_minutes,
            eval_episodes,
            local_servers,
            rows,
            columns,
        } => {
            let mut plan = mact::reproduce::Plan::new(preset, quick);
            plan.select(&rows, &columns)?;
            if let Some(m) = budget_minutes {
                if !(m > 0.0 && m.is_finite()) {
                    return Err(format!("invalid `--budget-minutes` {m}: a positive number").into());
                }
                plan.budget_minutes = m;
            }
            if let Some(n) = eval_episodes {
                if n == 0 {
                    return Err("invalid `--eval-episodes` 0: at least 1".into());
                }
                plan.eval_episodes = n;
            }
            let name = format!("reproduce-{}{}", preset.name(), if quick { "-quick" } else { "" });
            let out = out.unwrap_or_else(|| PathBuf::from("out").join(name));
            // Only the whole table goes to docs/ by default; a part is not the table.
            let results = results
                .unwrap_or_else(|| if plan.is_whole() { "docs/RESULTS.md".into() } else { out.join("RESULTS.md") });
            let n = local_servers.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let (_servers, addresses) = mact::batch::start_local_servers(n)?;
            let start = std::time::Instant::now();
            let layout = mact::reproduce::Layout(out.clone());
            let table = mact::reproduce::reproduce(&plan, &layout, &addresses, &results, &Device::default())?;
            println!("\n{table}");
            println!(
                "table in {}; datasets, runs, reports and pictures in {} ({:.1} min this session)",
                results.display(),
                out.display(),
                start.elapsed().as_secs_f64() / 60.0
            );
        }
        Command::Dataset { command: DatasetCommand::Info { path } } => {
            let dataset = Dataset::open(&path)?;
            let episodes = dataset.episodes();
            let frames: usize = episodes.iter().map(|e| e.length).sum();
            let mean = episodes.iter().map(|e| e.score).sum::<f64>() / episodes.len().max(1) as f64;
            let r = dataset.recording();
            println!("{}: task {}, tissue {}, dynamic {}", path.display(), r.task, r.tissue, r.dynamic);
            println!("episodes {}  frames {frames}  mean expert score {mean:.2}", episodes.len());
            let n = r.image_size;
            println!("observation.images.wrist_rgb    [{n}, {n}, 3] uint8 (PNG)");
            println!("observation.images.wrist_depth  [{n}, {n}, 1] uint16 mm (16-bit PNG)");
            println!("observation.state               [3] float32 (m)");
            println!("action                          [3] float32 (m)");
        }
    }
    Ok(())
}

fn report_bench(r: &mact::bench::BenchResult, json: bool) {
    if json {
        println!("{}", serde_json::to_string(r).unwrap());
    } else if let Some(rate) = r.samples_per_s {
        println!(
            "train  T={:<2} {:<15} {rate:7.1} samples/s  ({:.0} frames/batch through the backbone)",
            r.history,
            r.batching,
            r.frames_per_batch.unwrap_or(0.0)
        );
    } else {
        println!("policy T={:<2} {:>7.1} ms/step", r.history, r.ms_per_step.unwrap_or(0.0));
    }
}

fn train(a: TrainArgs) -> Result<(), Box<dyn std::error::Error>> {
    let mut model = a.preset.model(a.history, a.chunk, a.depth).with_temporal_embedding(!a.no_temporal_embedding);
    if let Some(s) = a.image_size {
        model.image_size = s;
    }
    if let Some(d) = a.d_model {
        model.d_model = d;
        model.d_ff = 4 * d;
    }
    if let Some(w) = a.backbone_width {
        model.backbone.width = w;
    }
    if a.group_norm {
        model.backbone.norm = NormKind::Group;
    }
    let config = TrainConfig::new(model, a.batch_size.unwrap_or(a.preset.batch_size()), a.data, 0)
        .with_epochs(a.epochs)
        .with_max_minutes(a.max_minutes)
        .with_max_steps(a.max_steps)
        .with_lr(a.lr)
        .with_kl_weight(a.kl_weight)
        .with_augment(a.augment)
        .with_window_group(a.window_group)
        .with_share_frames(!a.no_shared_frames)
        .with_seed(a.seed);
    let options = TrainOptions { resume: a.resume, progress: !a.json, device: Device::default() };
    let summary = mact::training::train(&a.out, config, &options)?;
    if a.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "{}: {} steps, {} epochs, train L1 {:.4} -> {:.4}, validation L1 {}, {:.1} samples/s",
            a.out.display(),
            summary.steps,
            summary.epochs,
            summary.first_l1,
            summary.last_l1,
            summary.val_l1.map_or("-".into(), |v| format!("{v:.4}")),
            summary.samples_per_s
        );
    }
    Ok(())
}

fn eval(a: EvalArgs) -> Result<(), Box<dyn std::error::Error>> {
    let device = Device::default();
    let execution = match a.temporal_ensemble {
        Some(alpha) => Execution::TemporalEnsemble { alpha },
        None => Execution::FirstAction,
    };
    let spec = PolicySpec::parse(a.policy.as_deref().expect("required by clap"), execution);
    let TaskArgs { task, tissue, dynamic } = &a.scene;
    let job = spec.job((task, tissue, *dynamic), a.image_size, a.episodes, a.seed)?;
    let shard = match &a.shard {
        Some(text) => Shard::parse(text)?,
        None => Shard::from_env(|k| std::env::var(k).ok())?.unwrap_or(Shard::WHOLE),
    };
    let out = a.out.clone().unwrap_or_else(|| {
        let policy = std::path::Path::new(&job.policy).file_name().map_or("policy".into(), |n| n.to_string_lossy());
        PathBuf::from("out/eval").join(format!("{policy}-{}-{}", job.task, job.tissue))
    });
    let out = if shard == Shard::WHOLE { out } else { out.join(format!("shard-{}-of-{}", shard.index, shard.count)) };
    if !(a.timeout > 0.0 && a.timeout.is_finite()) {
        return Err(format!("invalid `--timeout` {}: a positive number of seconds", a.timeout).into());
    }
    let (_local, servers, unresolved) = if a.servers.is_empty() {
        let n = a.local_servers.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        let (local, addresses) = mact::batch::start_local_servers(n)?;
        (local, addresses, Vec::new())
    } else {
        let (servers, unresolved) = mact::batch::resolve_servers(&a.servers);
        (Vec::new(), servers, unresolved)
    };
    if servers.is_empty() {
        let why: Vec<String> = unresolved.iter().map(|f| format!("{}: {}", f.server, f.error)).collect();
        return Err(format!("invalid `--servers`: no server to evaluate on ({})", why.join("; ")).into());
    }
    let options = BatchOptions {
        workers_per_server: a.workers_per_server,
        client: ClientOptions {
            streaming: true,
            timeout: std::time::Duration::from_secs_f64(a.timeout),
            ..ClientOptions::default()
        },
        progress: !a.json,
        pictures: a.pictures,
        pictures_dir: Some(out.join("pictures")),
    };
    let mut part = mact::batch::run(&job, shard, &servers, &|| spec.agent(&device), &options, &|_| ())?;
    part.server_failures.splice(0..0, unresolved);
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

/// Copies the files of `from` (if it exists) into `to`.
fn copy_pictures(from: &std::path::Path, to: &std::path::Path) -> std::io::Result<()> {
    if !from.is_dir() {
        return Ok(());
    }
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        std::fs::copy(entry.path(), to.join(entry.file_name()))?;
    }
    Ok(())
}
