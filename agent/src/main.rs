//! `mact`: demonstration datasets for the MACT agent (training and evaluation come next).

use clap::{Parser, Subcommand};
use mact::collect::{CollectOptions, LocalServer, collect};
use mact::dataset::{Dataset, Recording};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "mact", version, about = "MACT agent: record demonstrations (train and evaluate: to come)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record scripted-expert episodes through a TissueScan server (resumes an interrupted run).
    Collect {
        /// contour or raster.
        #[arg(long, default_value = "raster")]
        task: String,
        /// Tissue name or "all".
        #[arg(long, default_value = "liver")]
        tissue: String,
        /// Shift the tissue once per episode.
        #[arg(long)]
        dynamic: bool,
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
        Command::Collect { task, tissue, dynamic, episodes, out, server, workers, seed, size, max_steps } => {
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
