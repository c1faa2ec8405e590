//! `tissue-scan bench`: step throughput with RGB-D rendering, in-process or over gRPC (unary or
//! streaming) against a server it starts on loopback, for one or several concurrent sessions.

use crate::client::{ClientOptions, EnvClient};
use crate::server::{LogLevel, ServerConfig, serve};
use crate::service::ServiceOptions;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tissue_scan_core::{EnvConfig, ResetOptions, TissueLibrary, TissueScanEnv};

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
pub struct BenchResult {
    /// Wrist image side (pixels).
    pub size: u32,
    /// Steps taken in all sessions together.
    pub steps: usize,
    /// Steps per second, all sessions together (wall clock, resets included).
    pub steps_per_s: f64,
    /// How the environment was reached.
    pub wire: Wire,
    /// Concurrent sessions.
    pub sessions: usize,
}

/// A cheap scripted motion (no expert round trip): circles descending onto the surface.
fn motion(start: [f32; 3], t: usize) -> [f32; 3] {
    let a = t as f32 / 8.0;
    [start[0] + 0.02 * a.cos(), start[1] + 0.02 * a.sin(), start[2] - 0.002 * t as f32]
}

fn config(size: u32) -> EnvConfig {
    EnvConfig { task: tissue_scan_core::Task::Raster, tissue: tissue_scan_core::TissueChoice::All, image_size: size, ..EnvConfig::default() }
}

/// Runs `steps` steps in each of `sessions` concurrent sessions.
pub fn run(wire: Wire, sessions: usize, size: u32, steps: usize, backend: Option<String>) -> Result<BenchResult, Box<dyn std::error::Error + Send + Sync>> {
    let sessions = sessions.max(1);
    let elapsed = match wire {
        Wire::Inproc => {
            let library = Arc::new(TissueLibrary::load_default()?);
            let gpus = crate::service::gpu_pool(&library, backend.as_deref())?;
            timed(sessions, |session| {
                let mut env = TissueScanEnv::new(config(size), library.clone())?.with_renderer(gpus[session % gpus.len()].clone());
                let start_all = Instant::now();
                let (mut start, mut t, mut seed) = (env.reset(Some(session as u64), &ResetOptions::default())?.0.position, 0, session as u64);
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
            let (addr_tx, addr_rx) = std::sync::mpsc::channel();
            let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
            let server_config = ServerConfig {
                address: "127.0.0.1:0".parse()?,
                service: ServiceOptions { max_sessions: sessions + 4, idle_timeout: Duration::from_secs(600), panic_on_seed: None },
                backend,
                tls: None,
                token: None,
                log_level: LogLevel::Warn,
            };
            let server = std::thread::spawn(move || {
                let runtime = tokio::runtime::Runtime::new().expect("runtime");
                runtime.block_on(serve(server_config, async { stop_rx.await.ok(); }, |a| addr_tx.send(a).unwrap()))
            });
            let address = addr_rx.recv_timeout(Duration::from_secs(60)).map_err(|_| "the benchmark server did not start")?.to_string();
            let result = timed(sessions, |session| {
                let options = ClientOptions { streaming: wire == Wire::Stream, ..ClientOptions::default() };
                let mut client = EnvClient::connect(&address, options)?;
                let env_id = client.create_env(crate::convert::pb_config(&config(size)))?.env_id;
                let start_all = Instant::now();
                let (mut start, mut t, mut seed) = (client.reset(&env_id, Some(session as u64), None)?.0.position, 0, session as u64);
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
            });
            let _ = stop_tx.send(());
            server.join().map_err(|_| "server thread panicked")??;
            result?
        }
    };
    Ok(BenchResult { size, steps: steps * sessions, steps_per_s: (steps * sessions) as f64 / elapsed.as_secs_f64(), wire, sessions })
}

type SessionResult = Result<Duration, Box<dyn std::error::Error + Send + Sync>>;

/// Runs `body` for each session on its own thread; returns the longest session's time.
fn timed(sessions: usize, body: impl Fn(usize) -> SessionResult + Sync) -> SessionResult {
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..sessions).map(|i| { let body = &body; s.spawn(move || body(i)) }).collect();
        let mut longest = Duration::ZERO;
        for h in handles {
            longest = longest.max(h.join().map_err(|_| "benchmark session panicked")??);
        }
        Ok(longest)
    })
}
