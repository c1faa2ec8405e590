//! `tissue-scan`: the TissueScan command line (thin: parses, wires, prints).

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use tissue_scan::bench::bench_inproc;
use tissue_scan::expert::run_expert;
use tissue_scan::plot::{write_gray16_png, write_rgb_png};
use tissue_scan::{EnvConfig, GpuContext, ResetOptions, TISSUE_NAMES, TissueLibrary, TissueScanEnv};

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
    /// Save the wrist RGB, wrist depth (16-bit PNG, millimetres, plus an 8-bit view of it) and
    /// overview images of an episode.
    Snapshot {
        /// Tissue name.
        #[arg(long, default_value = "liver")]
        tissue: String,
        /// contour or raster.
        #[arg(long, default_value = "raster")]
        task: String,
        /// Episode seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Expert steps to take before the images are saved.
        #[arg(long, default_value_t = 0)]
        steps: usize,
        /// Wrist image side (pixels).
        #[arg(long, default_value_t = 240)]
        size: u32,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// wgpu backend list (vulkan, gl, ...); default: $WGPU_BACKEND, else any.
        #[arg(long)]
        backend: Option<String>,
    },
    /// Measure in-process step() throughput with RGB-D rendering.
    Bench {
        /// Wrist image side; default: both 96 and 240.
        #[arg(long)]
        size: Option<u32>,
        /// Steps to time per size.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
        /// wgpu backend list (vulkan, gl, ...); default: $WGPU_BACKEND, else any.
        #[arg(long)]
        backend: Option<String>,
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
    quiet_headless_vulkan();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("tissue-scan: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Mesa's Vulkan loader probes Wayland and complains when `XDG_RUNTIME_DIR` is unset, as on a
/// headless server; give it a private directory so the logs stay clean.
fn quiet_headless_vulkan() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // SAFETY: getuid has no preconditions.
        let dir = std::env::temp_dir().join(format!("tissuescan-runtime-{}", unsafe { libc::getuid() }));
        if std::fs::create_dir_all(&dir).is_ok() {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
            // SAFETY: called first thing in main, before any other thread exists.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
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
        Command::Snapshot { tissue, task, seed, steps, size, out, backend } => {
            let library = Arc::new(TissueLibrary::load_default()?);
            let gpu = GpuContext::new(&library, backend.as_deref())?;
            let config = EnvConfig { task: task.parse()?, tissue: tissue.parse()?, image_size: size, ..EnvConfig::default() };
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
            let n = images.size as usize;
            write_rgb_png(&out.join("wrist_rgb.png"), n, n, &images.rgb)?;
            let depth = images.depth.unwrap_or_default();
            let depth_mm: Vec<u16> = depth.iter().map(|d| (d * 1000.0).round() as u16).collect();
            write_gray16_png(&out.join("wrist_depth.png"), n, n, &depth_mm)?;
            // For people: near is bright, far is dark, invalid (0) is black.
            let (near, far) = tissue_scan::camera::DEPTH_RANGE;
            let shade = |d: f32| if d > 0.0 { (255.0 * (far - d) / (far - near)).clamp(16.0, 255.0) as u8 } else { 0 };
            let view: Vec<u8> = depth.iter().flat_map(|&d| [shade(d); 3]).collect();
            write_rgb_png(&out.join("wrist_depth_view.png"), n, n, &view)?;
            let (rgb, w, h) = env.render_overview()?;
            write_rgb_png(&out.join("overview.png"), w as usize, h as usize, &rgb)?;
            println!("{} ({:?}): wrote wrist_rgb.png, wrist_depth.png, wrist_depth_view.png, overview.png to {}", gpu.adapter().name, gpu.adapter().backend, out.display());
        }
        Command::Bench { size, steps, json, backend } => {
            let library = Arc::new(TissueLibrary::load_default()?);
            let gpu = GpuContext::new(&library, backend.as_deref())?;
            if !json {
                println!("adapter: {} ({:?}, {:?})", gpu.adapter().name, gpu.adapter().backend, gpu.adapter().device_type);
            }
            for size in size.map_or(vec![96, 240], |s| vec![s]) {
                let r = bench_inproc(library.clone(), gpu.clone(), size, steps)?;
                if json {
                    println!("{}", serde_json::to_string(&r)?);
                } else {
                    println!("{0}x{0} RGB-D, in-process: {1:.0} steps/s over {2} steps", r.size, r.steps_per_s, r.steps);
                }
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
