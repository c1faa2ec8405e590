//! `mact collect`.

use super::TaskArgs;
use mact::demos::collect::{CollectOptions, collect};
use mact::demos::dataset::{Dataset, Recording};
use mact::eval::servers::Servers;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    scene: TaskArgs,
    /// Episodes the dataset should hold.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Dataset directory.
    #[arg(long)]
    out: PathBuf,
    /// Server addresses host:port (or unix:PATH), comma-separated; sessions are spread over
    /// them. Default: start a local server.
    #[arg(long, alias = "server", value_delimiter = ',')]
    servers: Vec<String>,
    /// Parallel environment sessions.
    #[arg(long, default_value_t = 2)]
    sessions: usize,
    /// Seed of episode 0 (episode i uses seed + i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Side of the wrist images the environment renders and the dataset stores.
    #[arg(long = "image-size", alias = "size", default_value_t = 240)]
    image_size: u32,
    /// Standard deviation (m) of Gaussian noise added to each axis of every executed expert
    /// action, the recorded action staying the expert's (DART; 0: none).
    #[arg(long, default_value_t = 0.0)]
    action_noise: f32,
    /// Steps per episode (0: the task's default, 100 contour / 150 raster).
    #[arg(long, default_value_t = 0)]
    max_episode_steps: u32,
}

pub fn run(a: Args) -> super::Result {
    let TaskArgs { task, tissue, dynamic } = a.scene;
    let task_kind: tissue_scan_core::Task = task.parse()?;
    tissue.parse::<tissue_scan_core::TissueChoice>()?;
    let episode_steps =
        if a.max_episode_steps > 0 { a.max_episode_steps } else { task_kind.default_max_episode_steps() };
    if !(a.action_noise >= 0.0 && a.action_noise.is_finite()) {
        return Err(format!("invalid `--action-noise` {}: a standard deviation in metres, >= 0", a.action_noise).into());
    }
    let recording = Recording {
        task,
        tissue,
        dynamic,
        image_size: a.image_size,
        episode_steps,
        seed: a.seed,
        chunk: 0,
        action_noise: a.action_noise,
    };
    let servers = Servers::from_flags(&a.servers, Some(1))?;
    let start = std::time::Instant::now();
    let before = Dataset::create_or_resume(&a.out, recording.clone())?.episodes().len();
    let options = CollectOptions { recording, episodes: a.episodes, sessions: a.sessions, progress: true };
    let dataset = collect(&servers.addresses, &a.out, &options)?;
    let recorded = dataset.episodes().len() - before;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{} episodes in {} ({recorded} new in {secs:.1} s: {:.2} episodes/s, {:.0} steps/s)",
        dataset.episodes().len(),
        a.out.display(),
        recorded as f64 / secs,
        (recorded * episode_steps as usize) as f64 / secs
    );
    Ok(())
}
