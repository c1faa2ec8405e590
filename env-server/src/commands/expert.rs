//! `tissue-scan expert`: the scripted expert in-process, its mean score, coverage and penalty.

use std::sync::Arc;
use tissue_scan_core::rollout::run_expert;
use tissue_scan_core::{EnvConfig, TissueLibrary};

#[derive(clap::Args)]
pub struct Args {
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
}

pub fn run(Args { task, tissue, dynamic, episodes, seed, json }: Args) -> super::Result {
    let config = EnvConfig { task: task.parse()?, tissue: tissue.parse()?, dynamic, ..EnvConfig::default() };
    let library = Arc::new(TissueLibrary::load_default()?);
    let s = run_expert(&config, &library, episodes, seed)?;
    if json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        println!("task     tissue   dynamic  episodes  score   coverage  penalty  min score  success  steps");
        println!(
            "{:8} {:8} {:7}  {:8}  {:6.2}  {:8.2}  {:7.2}  {:9.2}  {:6.0}%  {:5.1}",
            s.task,
            s.tissue,
            s.dynamic,
            s.episodes,
            s.mean_score,
            s.mean_coverage,
            s.mean_penalty,
            s.min_score,
            100.0 * s.success_rate,
            s.mean_steps
        );
    }
    Ok(())
}
