//! `tissue-scan`: the TissueScan command line (thin: parses, wires, prints).

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;
use tissue_scan_core::expert::run_expert;
use tissue_scan_server::bench::{self, Wire};
use tissue_scan_server::server::{LogLevel, ServerConfig, serve, termination_signal};
use tissue_scan_server::service::ServiceOptions;
use tissue_scan_core::plot::{write_gray16_png, write_rgb_png};
use tissue_scan_core::{EnvConfig, GpuContext, ResetOptions, TISSUE_NAMES, TissueLibrary, TissueScanEnv};

#[derive(Parser)]
#[command(name = "tissue-scan", version, about = "TissueScan: tissue-scanning simulator, renderer, scripted expert and gRPC server")]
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
    /// Serve the environment over gRPC (tissuescan.v1, with health checking and reflection).
    Serve {
        /// Address to listen on (port 0: any free port; the bound address is printed).
        #[arg(long, env = "TISSUE_SCAN_ADDR", default_value = "127.0.0.1:50051")]
        addr: std::net::SocketAddr,
        /// Most environments open at once.
        #[arg(long, env = "TISSUE_SCAN_MAX_SESSIONS", default_value_t = 64)]
        max_sessions: usize,
        /// Close sessions unused for this many seconds.
        #[arg(long, env = "TISSUE_SCAN_IDLE_TIMEOUT", default_value_t = 600.0)]
        idle_timeout: f64,
        /// Async worker threads (stepping runs on the blocking pool); default: one per core.
        #[arg(long, env = "TISSUE_SCAN_WORKERS")]
        workers: Option<usize>,
        /// wgpu backend list (vulkan, gl, ...); default: $WGPU_BACKEND, else any.
        #[arg(long, env = "TISSUE_SCAN_BACKEND")]
        backend: Option<String>,
        /// error, warn, info or debug.
        #[arg(long, env = "TISSUE_SCAN_LOG", value_enum, default_value = "info")]
        log_level: LogLevel,
        /// PEM certificate chain: serve TLS (with --tls-key).
        #[arg(long, env = "TISSUE_SCAN_TLS_CERT", requires = "tls_key")]
        tls_cert: Option<PathBuf>,
        /// PEM private key for --tls-cert.
        #[arg(long, env = "TISSUE_SCAN_TLS_KEY", requires = "tls_cert")]
        tls_key: Option<PathBuf>,
        /// Require `authorization: Bearer TOKEN` on every TissueScan call.
        #[arg(long, env = "TISSUE_SCAN_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// Testing aid: a reset with this seed panics inside its session.
        #[arg(long, hide = true)]
        panic_on_seed: Option<u64>,
    },
    /// Measure step() throughput with RGB-D rendering, in-process or over gRPC.
    Bench {
        /// Wrist image side; default: both 96 and 240.
        #[arg(long)]
        size: Option<u32>,
        /// Steps to time per session.
        #[arg(long, default_value_t = 1000)]
        steps: usize,
        /// inproc, or over gRPC to a server started on loopback: unary or stream.
        #[arg(long, value_enum, default_value = "inproc")]
        wire: Wire,
        /// Concurrent sessions.
        #[arg(long, default_value_t = 1)]
        sessions: usize,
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

fn run(cli: Cli) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    match cli.command {
        Command::Assets { out } => {
            for name in TISSUE_NAMES {
                let mesh = tissue_scan_core::tissue::generate(name).expect("known tissue");
                tissue_scan_core::tissue::write_tissue(&out, &mesh)?;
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
            let (near, far) = tissue_scan_core::camera::DEPTH_RANGE;
            let shade = |d: f32| if d > 0.0 { (255.0 * (far - d) / (far - near)).clamp(16.0, 255.0) as u8 } else { 0 };
            let view: Vec<u8> = depth.iter().flat_map(|&d| [shade(d); 3]).collect();
            write_rgb_png(&out.join("wrist_depth_view.png"), n, n, &view)?;
            let (rgb, w, h) = env.render_overview()?;
            write_rgb_png(&out.join("overview.png"), w as usize, h as usize, &rgb)?;
            println!("{} ({:?}): wrote wrist_rgb.png, wrist_depth.png, wrist_depth_view.png, overview.png to {}", gpu.adapter().name, gpu.adapter().backend, out.display());
        }
        Command::Serve { addr, max_sessions, idle_timeout, workers, backend, log_level, tls_cert, tls_key, token, panic_on_seed } => {
            let config = ServerConfig {
                address: addr,
                service: ServiceOptions { max_sessions, idle_timeout: Duration::from_secs_f64(idle_timeout.max(0.001)), panic_on_seed },
                backend,
                tls: tls_cert.zip(tls_key),
                token,
                log_level,
            };
            let mut runtime = tokio::runtime::Builder::new_multi_thread();
            if let Some(n) = workers {
                runtime.worker_threads(n.max(1));
            }
            let runtime = runtime.max_blocking_threads(max_sessions.max(1) + 4).enable_all().build()?;
            runtime.block_on(serve(config, termination_signal(), |a| {
                // One machine-readable line on stdout, for launchers that asked for port 0.
                println!("listening on {a}");
            }))?;
        }
        Command::Bench { size, steps, wire, sessions, json, backend } => {
            for size in size.map_or(vec![96, 240], |s| vec![s]) {
                let r = bench::run(wire, sessions, size, steps, backend.clone())?;
                if json {
                    println!("{}", serde_json::to_string(&r)?);
                } else {
                    println!("{0}x{0} RGB-D, {1:?}, {2} session(s): {3:.0} steps/s over {4} steps", r.size, r.wire, r.sessions, r.steps_per_s, r.steps);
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
                    let info = tissue_scan_core::expert::run_episode(&mut env, seed)?;
                    let (rgb, w, h) = tissue_scan_core::plot::episode_figure(&env, 480)?;
                    let path = out.join(format!("{tissue}_{task}.png"));
                    tissue_scan_core::plot::write_rgb_png(&path, w, h, &rgb)?;
                    println!("{} score {:.1} (coverage {:.1}, penalty {:.2})", path.display(), info.score, info.coverage, info.penalty);
                }
            }
        }
    }
    Ok(())
}
