//! `tissue-scan snapshot`: the wrist RGB, wrist depth and overview images of an episode.

use std::path::PathBuf;
use std::sync::Arc;
use tissue_scan_core::camera::DEPTH_RANGE;
use tissue_scan_core::image_io::{depth_to_mm, write_gray16_png};
use tissue_scan_core::{EnvConfig, GpuContext, ResetOptions, RgbImage, TissueLibrary, TissueScanEnv};

#[derive(clap::Args)]
pub struct Args {
    /// Tissue name.
    #[arg(long, default_value = "liver")]
    tissue: String,
    /// contour or raster.
    #[arg(long, default_value = "contour")]
    task: String,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Expert steps to take before the images are saved.
    #[arg(long, default_value_t = 0)]
    steps: usize,
    /// Wrist image side (pixels).
    #[arg(long = "image-size", alias = "size", default_value_t = 240)]
    image_size: u32,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// wgpu backend list (vulkan, gl, ...); default: $WGPU_BACKEND, else any.
    #[arg(long)]
    backend: Option<String>,
}

pub fn run(Args { tissue, task, seed, steps, image_size, out, backend }: Args) -> super::Result {
    let library = Arc::new(TissueLibrary::load_default()?);
    let gpu = GpuContext::new(&library, backend.as_deref())?;
    let config = EnvConfig { task: task.parse()?, tissue: tissue.parse()?, image_size, ..EnvConfig::default() };
    let mut env = TissueScanEnv::new(config, library)?.with_renderer(gpu.clone());
    let (mut observation, _) = env.reset(Some(seed), &ResetOptions::default())?;
    for _ in 0..steps {
        let action = env.expert_action()?;
        let r = env.step(&action)?;
        observation = r.observation;
        if r.truncated {
            break;
        }
    }
    std::fs::create_dir_all(&out)?;
    let images = observation.images.expect("rendered");
    let n = images.size;
    RgbImage { width: n, height: n, data: images.rgb }.write_png(&out.join("wrist_rgb.png"))?;
    let depth = images.depth.unwrap_or_default();
    write_gray16_png(&out.join("wrist_depth.png"), n, n, &depth_to_mm(&depth))?;
    // For people: near is bright, far is dark, invalid (0) is black.
    let (near, far) = DEPTH_RANGE;
    let shade = |d: f32| if d > 0.0 { (255.0 * (far - d) / (far - near)).clamp(16.0, 255.0) as u8 } else { 0 };
    let view = RgbImage { width: n, height: n, data: depth.iter().flat_map(|&d| [shade(d); 3]).collect() };
    view.write_png(&out.join("wrist_depth_view.png"))?;
    env.render_overview()?.write_png(&out.join("overview.png"))?;
    let adapter = gpu.adapter();
    println!(
        "{} ({:?}): wrote wrist_rgb.png, wrist_depth.png, wrist_depth_view.png, overview.png to {}",
        adapter.name,
        adapter.backend,
        out.display()
    );
    Ok(())
}
