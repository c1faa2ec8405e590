//! `tissue-scan`: the TissueScan command line (thin: parses, wires, prints).

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use tissue_scan::expert::run_expert;
use tissue_scan::{EnvConfig, TISSUE_NAMES, TissueLibrary, TissueScanEnv};

#[derive(Parser)]
#[command(name = "tissue-scan", version, about = "TissueScan simulator: tissues, expert, (later) server and renderer")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Regenerate the five tissue models (PLY meshes + PNG textures).
    Assets {
        /// Output directory.
        #[arg(long, default_value_os_t = TissueLibrary::default_dir())]
        out: PathBuf,
    },
    /// Run the scripted expert in-process and print its mean score, coverage and penalty.
    Expert {
        /// contour or raster.
        #[arg(long, default_value = "contour")]
        task: String,
        /// Tissue name or "all".
        #[arg(long, default_value = "liver")]
        tissue: String,
        /// Shift and rotate the tissue once per episode.
        #[arg(long)]
        dynamic: bool,
        /// Number of episodes.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Seed of the first episode (then seed + 1, ...).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Draw a plan-view figure (tissue, target region, expert path) per tissue and task.
    Figures {
        /// Output directory.
        #[arg(long, default_value = "docs/img")]
        out: PathBuf,
        /// Episode seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tissue-scan: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), Box<dyn std::error::Error>> {
    match cli.command {
        Command::Assets { out } => {
            for name in TISSUE_NAMES {
                let mesh = tissue_scan::tissue::generate(name).expect("known tissue");
                tissue_scan::tissue::write_tissue(&out, &mesh)?;
                let (lo, hi) = mesh.bounds();
                println!(
                    "{name:8} {:6} triangles  {:.0} x {:.0} x {:.0} mm  -> {}",
                    mesh.triangles.len(),
                    (hi[0] - lo[0]) * 1e3,
                    (hi[1] - lo[1]) * 1e3,
                    (hi[2] - lo[2]) * 1e3,
                    out.join(format!("{name}.ply")).display()
                );
            }
        }
        Command::Expert { task, tissue, dynamic, episodes, seed, json } => {
            let config = EnvConfig { task: task.parse()?, tissue: tissue.parse()?, dynamic, ..EnvConfig::default() };
            let library = Arc::new(TissueLibrary::load_default()?);
            let s = run_expert(&config, &library, episodes, seed)?;
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                println!("task     tissue   dynamic  episodes  score   coverage  penalty  min score  success  steps");
                println!(
                    "{:8} {:8} {:7}  {:8}  {:6.2}  {:8.2}  {:7.2}  {:9.2}  {:6.0}%  {:5.1}",
                    s.task, s.tissue, s.dynamic, s.episodes, s.mean_score, s.mean_coverage, s.mean_penalty, s.min_score,
                    100.0 * s.success_rate, s.mean_steps
                );
            }
        }
        Command::Figures { out, seed } => {
            std::fs::create_dir_all(&out)?;
            let library = Arc::new(TissueLibrary::load_default()?);
            for task in ["contour", "raster"] {
                for tissue in TISSUE_NAMES {
                    let config = EnvConfig { task: task.parse()?, tissue: tissue.parse()?, ..EnvConfig::default() };
                    let mut env = TissueScanEnv::new(config, library.clone())?;
                    let info = tissue_scan::expert::run_episode(&mut env, seed)?;
                    let (rgb, w, h) = tissue_scan::plot::episode_figure(&env, 480)?;
                    let path = out.join(format!("{tissue}_{task}.png"));
                    tissue_scan::plot::write_rgb_png(&path, w, h, &rgb)?;
                    println!("{} score {:.1} (coverage {:.1}, penalty {:.2})", path.display(), info.score, info.coverage, info.penalty);
                }
            }
        }
    }
    Ok(())
}
