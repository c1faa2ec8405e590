//! `tissue-scan figures`: a plan-view figure (tissue, target region, expert path) per tissue and
//! task.

use std::path::PathBuf;
use std::sync::Arc;
use tissue_scan_core::plot::episode_figure;
use tissue_scan_core::rollout::run_episode;
use tissue_scan_core::{EnvConfig, TISSUE_NAMES, TissueLibrary, TissueScanEnv};

#[derive(clap::Args)]
pub struct Args {
    /// Output directory.
    #[arg(long, default_value = "docs/img")]
    out: PathBuf,
    /// Episode seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

pub fn run(Args { out, seed }: Args) -> super::Result {
    std::fs::create_dir_all(&out)?;
    let library = Arc::new(TissueLibrary::load_default()?);
    for task in ["contour", "raster"] {
        for tissue in TISSUE_NAMES {
            let config = EnvConfig { task: task.parse()?, tissue: tissue.parse()?, ..EnvConfig::default() };
            let mut env = TissueScanEnv::new(config, library.clone())?;
            let info = run_episode(&mut env, seed)?;
            let path = out.join(format!("{tissue}_{task}.png"));
            episode_figure(&env, 480)?.write_png(&path)?;
            println!(
                "{} score {:.1} (coverage {:.1}, penalty {:.2})",
                path.display(),
                info.score,
                info.coverage,
                info.penalty
            );
        }
    }
    Ok(())
}
