//! `tissue-scan assets`: regenerate the five tissue models.

use std::path::PathBuf;
use tissue_scan_core::tissue::{generate, write_tissue};
use tissue_scan_core::{TISSUE_NAMES, TissueLibrary};

#[derive(clap::Args)]
pub struct Args {
    /// Output directory.
    #[arg(long, default_value_os_t = TissueLibrary::default_dir())]
    out: PathBuf,
}

pub fn run(Args { out }: Args) -> super::Result {
    for name in TISSUE_NAMES {
        let mesh = generate(name).expect("known tissue");
        write_tissue(&out, &mesh)?;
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
    Ok(())
}
