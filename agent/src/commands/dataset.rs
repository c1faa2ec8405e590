//! `mact dataset`.

use mact::demos::dataset::Dataset;
use mact::demos::dataset::meta::read_features;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum Command {
    /// Episodes, frames, mean expert score and the feature table of `meta/info.json`.
    Info {
        /// Dataset directory.
        path: PathBuf,
    },
}

pub fn run(command: Command) -> super::Result {
    let Command::Info { path } = command;
    let dataset = Dataset::open(&path)?;
    let episodes = dataset.episodes();
    let frames: usize = episodes.iter().map(|e| e.length).sum();
    let mean = episodes.iter().map(|e| e.score).sum::<f64>() / episodes.len().max(1) as f64;
    let r = dataset.recording();
    println!("{}: task {}, tissue {}, dynamic {}", path.display(), r.task, r.tissue, r.dynamic);
    println!("episodes {}  frames {frames}  mean expert score {mean:.2}", episodes.len());
    for f in read_features(&path)? {
        let shape: Vec<String> = f.shape.iter().map(|d| d.to_string()).collect();
        let detail = if f.detail.is_empty() { String::new() } else { format!(" ({})", f.detail) };
        println!("{:<31} [{}] {}{detail}", f.name, shape.join(", "), f.dtype);
    }
    Ok(())
}
