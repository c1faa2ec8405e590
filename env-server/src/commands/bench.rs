//! `tissue-scan bench`: step throughput with RGB-D rendering, in-process or over gRPC (unary or
//! streaming) against a `tissue-scan serve` it starts on loopback, for one or several concurrent
//! sessions.

use std::sync::Arc;
use std::time::{Duration, Instant};
use tissue_scan_client::{ClientOptions, EnvClient, LocalServer, LocalServerOptions};
use tissue_scan_core::{EnvConfig, GpuContext, ResetOptions, Task, TissueChoice, TissueLibrary, TissueScanEnv};

type BoxError = Box<dyn std::error::Error + Send + Sync>;

#[derive(clap::Args)]
pub struct Args {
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
}

/// How the benchmark reaches the environment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Wire {
    /// `TissueScanEnv` in this process.
    Inproc,
    /// One unary RPC per step.
    Unary,
    /// The bidirectional `Session` stream.
    Stream,
}

/// One benchmark figure.
#[derive(Clone, Debug, serde::Serialize)]
struct BenchResult {
    /// Wrist image side (pixels).
    size: u32,
    /// Steps taken in all sessions together.
    steps: usize,
    /// Steps per second, all sessions together (wall clock, resets included).
    steps_per_s: f64,
    /// How the environment was reached.
    wire: Wire,
    /// Concurrent sessions.
    sessions: usize,
}

pub fn run(Args { size, steps, wire, sessions, json, backend }: Args) -> super::Result {
    for size in size.map_or(vec![96, 240], |s| vec![s]) {
        let r = measure(wire, sessions, size, steps, backend.clone())?;
        if json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!(
                "{0}x{0} RGB-D, {1:?}, {2} session(s): {3:.0} steps/s over {4} steps",
                r.size, r.wire, r.sessions, r.steps_per_s, r.steps
            );
        }
    }
    Ok(())
}

/// A cheap scripted motion (no expert round trip): circles descending onto the surface.
fn motion(start: [f32; 3], t: usize) -> [f32; 3] {
    let a = t as f32 / 8.0;
    [start[0] + 0.02 * a.cos(), start[1] + 0.02 * a.sin(), start[2] - 0.002 * t as f32]
}

fn config(size: u32) -> EnvConfig {
    EnvConfig { task: Task::Raster, tissue: TissueChoice::All, image_size: size, ..EnvConfig::default() }
}

/// Runs `steps` steps in each of `sessions` concurrent sessions.
fn measure(
    wire: Wire,
    sessions: usize,
    size: u32,
    steps: usize,
    backend: Option<String>,
) -> Result<BenchResult, BoxError> {
    let sessions = sessions.max(1);
    let elapsed = match wire {
        Wire::Inproc => {
            let library = Arc::new(TissueLibrary::load_default()?);
            let gpus = GpuContext::per_core(&library, backend.as_deref())?;
            timed(sessions, |session| {
                let gpu = gpus[session % gpus.len()].clone();
                let mut env = TissueScanEnv::new(config(size), library.clone())?.with_renderer(gpu);
                let start_all = Instant::now();
                let mut seed = session as u64;
                let (mut start, mut t) = (env.reset(Some(seed), &ResetOptions::default())?.0.position, 0);
                for _ in 0..steps {
                    let r = env.step(&motion(start, t))?;
                    t += 1;
                    if r.truncated {
                        seed += 1000;
                        (start, t) = (env.reset(Some(seed), &ResetOptions::default())?.0.position, 0);
                    }
                }
                Ok(start_all.elapsed())
            })?
        }
        Wire::Unary | Wire::Stream => {
            let mut args = vec!["--max-sessions".to_string(), (sessions + 4).to_string()];
            args.extend(backend.map(|b| ["--backend".to_string(), b]).into_iter().flatten());
            let server = LocalServer::start_with(LocalServerOptions {
                binary: Some(std::env::current_exe()?),
                args,
                log_level: None,
                die_with_parent: true,
            })?;
            let address = server.address().to_string();
            timed(sessions, |session| {
                let options = ClientOptions { streaming: wire == Wire::Stream, ..ClientOptions::default() };
                let mut client = EnvClient::connect(&address, options)?;
                let env_id = client.create_env(&config(size))?.env_id;
                let start_all = Instant::now();
                let mut seed = session as u64;
                let (mut start, mut t) = (client.reset(&env_id, Some(seed), None)?.0.position, 0);
                for _ in 0..steps {
                    let r = client.step(&env_id, motion(start, t))?;
                    t += 1;
                    if r.truncated {
                        seed += 1000;
                        (start, t) = (client.reset(&env_id, Some(seed), None)?.0.position, 0);
                    }
                }
                let elapsed = start_all.elapsed();
                client.close_env(&env_id)?;
                Ok(elapsed)
            })?
        }
    };
    let total = steps * sessions;
    Ok(BenchResult { size, steps: total, steps_per_s: total as f64 / elapsed.as_secs_f64(), wire, sessions })
}

type SessionResult = Result<Duration, BoxError>;

/// Runs `body` for each session on its own thread; returns the longest session's time.
fn timed(sessions: usize, body: impl Fn(usize) -> SessionResult + Sync) -> SessionResult {
    std::thread::scope(|s| {
        let body = &body;
        let handles: Vec<_> = (0..sessions).map(|i| s.spawn(move || body(i))).collect();
        let mut longest = Duration::ZERO;
        for h in handles {
            longest = longest.max(h.join().map_err(|_| "benchmark session panicked")??);
        }
        Ok(longest)
    })
}
