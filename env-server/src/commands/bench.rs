//! `tissue-scan bench`: step throughput with RGB-D rendering, in-process or over gRPC (unary,
//! streaming, the vector RPC) against a `tissue-scan serve` it starts on loopback, through the
//! Python gymnasium package (`python -m tissue_scan_gym.bench`: one env, SyncVectorEnv, the vector
//! env, each in the Python process or over gRPC, and the vector env beside a learner), and of the
//! PyBullet peer; `--wire all` measures every path and prints the table
//! of docs/performance.md.

use std::sync::Arc;
use std::time::{Duration, Instant};
use tissue_scan_client::{ClientOptions, EnvClient, LocalServer, LocalServerOptions};
use tissue_scan_core::{
    EnvConfig, GpuContext, ResetOptions, Task, TissueChoice, TissueLibrary, TissueScanEnv, VectorEnv, VectorStep,
};

type BoxError = Box<dyn std::error::Error + Send + Sync>;

#[derive(clap::Args)]
pub struct Args {
    /// Wrist image side; default: both 96 and 240.
    #[arg(long = "image-size", alias = "size")]
    image_size: Option<u32>,
    /// Steps to time per session.
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// How the environments are reached (see the values); `all`: every path, as a table.
    #[arg(long, value_enum, default_value = "inproc")]
    wire: Wire,
    /// Concurrent sessions (environments of the vector paths).
    #[arg(long, default_value_t = 1)]
    sessions: usize,
    /// Python with the tissue_scan_gym package, for the python paths; default:
    /// $TISSUE_SCAN_PYTHON, else .venv/bin/python if it exists, else python3.
    #[arg(long)]
    python: Option<std::path::PathBuf>,
    /// `--wire all`: repeated measurements of every path (each figure is the median of its
    /// repeats; they interleave the paths, so a slow spell of the machine spreads over all).
    #[arg(long, alias = "rounds", default_value_t = 3)]
    repeats: usize,
    /// One JSON object per line instead of a table.
    #[arg(long)]
    json: bool,
    /// wgpu backend list (vulkan, gl, ...); default: $WGPU_BACKEND, else any.
    #[arg(long)]
    backend: Option<String>,
}

/// How the benchmark reaches the environment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Wire {
    /// `TissueScanEnv` in this process (one thread per session).
    Inproc,
    /// Rust client, one unary RPC per step (one thread per session).
    Unary,
    /// Rust client, the bidirectional `Session` stream (one thread per session).
    Stream,
    /// `VectorEnv` of `--sessions` environments in this process (the server's vector step,
    /// without the wire).
    InprocVector,
    /// Rust client, one vector environment of `--sessions` environments (`VectorStep`).
    Vector,
    /// Python, `gym.make("TissueScan-v0")`: one environment in the Python process.
    Python,
    /// Python, one environment through the package's embedded server (gRPC).
    PythonGrpc,
    /// Python, `gym.make_vec` with SyncVectorEnv over `--sessions` in-process environments.
    PythonSync,
    /// Python, SyncVectorEnv over `--sessions` environments of the embedded server (gRPC).
    PythonSyncGrpc,
    /// Python, the vector environment of `--sessions` environments in the Python process.
    PythonVector,
    /// Python, the vector environment on the embedded server (one `VectorStep` RPC a step).
    PythonVectorGrpc,
    /// Python, the in-process vector environment, then a 2 ms learner step, one after the other.
    PythonLearner,
    /// Python, the same with the learner overlapping the step (`send`, learn, `recv`).
    PythonOverlap,
    /// Python, the in-process vector environment, then a learner that waits 2 ms for its
    /// accelerator (a sleep: the GIL and the cores free), one after the other.
    PythonWaitLearner,
    /// Python, the same with the waiting learner overlapping the step.
    PythonWaitOverlap,
    /// Python, `TissueScanEnvPool`: receive the first half of the environments to finish,
    /// send them their next actions (EnvPool's asynchronous loop).
    PythonPool,
    /// Python, the pool's loop with the learner's share of a vector step's 2 ms per batch.
    PythonPoolLearner,
    /// The PyBullet peer (python -m tissue_scan_gym.bench pybullet; needs pybullet).
    Pybullet,
    /// Every path above, and the table of their ratios.
    All,
}

impl Wire {
    fn label(self) -> &'static str {
        match self {
            Wire::Inproc => "in-process `TissueScanEnv`",
            Wire::Unary => "Rust client, unary",
            Wire::Stream => "Rust client, stream",
            Wire::InprocVector => "in-process `VectorEnv`",
            Wire::Vector => "Rust client, vector env (`VectorStep`)",
            Wire::Python => "Python `gym.make`, in-process",
            Wire::PythonGrpc => "Python `gym.make`, gRPC",
            Wire::PythonSync => "Python `SyncVectorEnv`, in-process envs",
            Wire::PythonSyncGrpc => "Python `SyncVectorEnv`, gRPC envs (one server)",
            Wire::PythonVector => "Python vector env, in-process",
            Wire::PythonVectorGrpc => "Python vector env, gRPC",
            Wire::PythonLearner => "Python vector env + 2 ms learner, `step`",
            Wire::PythonOverlap => "Python vector env + 2 ms learner, `send`/`recv`",
            Wire::PythonWaitLearner => "Python vector env + 2 ms waiting learner, `step`",
            Wire::PythonWaitOverlap => "Python vector env + 2 ms waiting learner, `send`/`recv`",
            Wire::PythonPool => "Python env pool, batches of half the envs",
            Wire::PythonPoolLearner => "Python env pool + the learner's share of 2 ms a batch",
            Wire::Pybullet => "PyBullet peer (TinyRenderer + closest point)",
            Wire::All => "all",
        }
    }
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

pub fn run(Args { image_size, steps, wire, sessions, repeats, json, backend, python }: Args) -> super::Result {
    let python = python.unwrap_or_else(default_python);
    if wire == Wire::All {
        return table(steps, repeats.max(1), backend, &python, json);
    }
    for size in image_size.map_or(vec![96, 240], |s| vec![s]) {
        let r = measure(wire, sessions, size, steps, backend.clone(), &python)?;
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

/// `--wire all`: every path at 240 and 96 px with one environment, and at 96 px with eight, each
/// the median of `rounds` interleaved runs, with its ratio to in-process at the same size and
/// count.
fn table(steps: usize, rounds: usize, backend: Option<String>, python: &std::path::Path, json: bool) -> super::Result {
    let singles = [Wire::Inproc, Wire::Unary, Wire::Stream, Wire::Python, Wire::PythonGrpc, Wire::Pybullet];
    let eights = [
        Wire::Inproc,
        Wire::InprocVector,
        Wire::Unary,
        Wire::Vector,
        Wire::PythonSync,
        Wire::PythonSyncGrpc,
        Wire::PythonVector,
        Wire::PythonVectorGrpc,
        Wire::PythonLearner,
        Wire::PythonOverlap,
        Wire::PythonWaitLearner,
        Wire::PythonWaitOverlap,
        Wire::PythonPool,
        Wire::PythonPoolLearner,
    ];
    let plan = [(240, 1, &singles[..]), (96, 1, &singles[..]), (96, 8, &eights[..])];
    if !json {
        println!(
            "| path | px | envs | steps/s (median of {rounds}) | range | x in-process |\n|---|---|---|---|---|---|"
        );
    }
    for (size, sessions, wires) in plan {
        let mut figures: Vec<Vec<BenchResult>> = vec![Vec::new(); wires.len()];
        for _ in 0..rounds {
            for (i, &wire) in wires.iter().enumerate() {
                match measure(wire, sessions, size, steps, backend.clone(), python) {
                    Ok(r) => figures[i].push(r),
                    Err(e) => eprintln!("{} at {size} px: {e}", wire.label()),
                }
            }
        }
        let median = |rs: &mut Vec<BenchResult>| {
            rs.sort_by(|a, b| a.steps_per_s.total_cmp(&b.steps_per_s));
            rs.get(rs.len() / 2).cloned()
        };
        let mut baseline = None;
        for (rs, &wire) in figures.iter_mut().zip(wires) {
            let Some(r) = median(rs) else { continue };
            let base = *baseline.get_or_insert(r.steps_per_s);
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                let (low, high) = (rs[0].steps_per_s, rs[rs.len() - 1].steps_per_s);
                let ratio = r.steps_per_s / base;
                println!(
                    "| {} | {size} | {sessions} | {:.0} | {low:.0}-{high:.0} | {ratio:.2} |",
                    wire.label(),
                    r.steps_per_s
                );
            }
        }
    }
    Ok(())
}

/// `$TISSUE_SCAN_PYTHON`, else the workspace venv's python (from the working directory), else
/// `python3`.
fn default_python() -> std::path::PathBuf {
    std::env::var_os("TISSUE_SCAN_PYTHON").map(Into::into).unwrap_or_else(|| {
        let venv = std::path::PathBuf::from(".venv/bin/python");
        if venv.exists() { venv } else { "python3".into() }
    })
}

/// The tissues and one GPU device per core, as the server sets them up, for the in-process paths.
fn in_process_gpus(backend: Option<&str>) -> Result<(Arc<TissueLibrary>, Vec<Arc<GpuContext>>), BoxError> {
    let library = Arc::new(TissueLibrary::load_default()?);
    let gpus = GpuContext::per_core(&library, backend)?;
    Ok((library, gpus))
}

/// A server on loopback for the gRPC paths, with room for `sessions`.
fn local_server(sessions: usize, backend: Option<String>) -> Result<LocalServer, BoxError> {
    let mut args = vec!["--max-sessions".to_string(), (sessions + 4).to_string()];
    args.extend(backend.map(|b| ["--backend".to_string(), b]).into_iter().flatten());
    Ok(LocalServer::start_with(LocalServerOptions {
        binary: Some(std::env::current_exe()?),
        args,
        log_level: None,
        die_with_parent: true,
        ..LocalServerOptions::default()
    })?)
}

/// `python -m tissue_scan_gym.bench MODE ...`: the total steps and their steps/s. The package
/// starts its own embedded server (this binary), as a user's `gym.make` does.
fn python_bench(
    python: &std::path::Path,
    mode: &str,
    size: u32,
    steps: usize,
    envs: usize,
    backend: Option<String>,
) -> Result<(usize, f64), BoxError> {
    let mut command = std::process::Command::new(python);
    command.args(["-m", "tissue_scan_gym.bench", mode, "--image-size", &size.to_string()]);
    command.args(["--steps", &steps.to_string(), "--sessions", &envs.to_string()]);
    command.env("TISSUE_SCAN_BIN", std::env::current_exe()?);
    if let Some(backend) = backend {
        command.env("TISSUE_SCAN_BACKEND", backend);
    }
    let out = command.output().map_err(|e| format!("{}: {e}", python.display()))?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        let last = stderr.lines().last().unwrap_or_default();
        return Err(format!("python -m tissue_scan_gym.bench {mode}: {} ({last})", out.status).into());
    }
    #[derive(serde::Deserialize)]
    struct Answer {
        steps: usize,
        steps_per_s: f64,
    }
    let line = String::from_utf8_lossy(&out.stdout);
    let answer: Answer = serde_json::from_str(line.lines().last().unwrap_or_default())?;
    Ok((answer.steps, answer.steps_per_s))
}

/// Runs `steps` steps in each of `sessions` concurrent sessions.
fn measure(
    wire: Wire,
    sessions: usize,
    size: u32,
    steps: usize,
    backend: Option<String>,
    python: &std::path::Path,
) -> Result<BenchResult, BoxError> {
    let sessions = sessions.max(1);
    let result = |steps: usize, steps_per_s: f64| BenchResult { size, steps, steps_per_s, wire, sessions };
    let python_mode = match wire {
        Wire::Python => Some("single"),
        Wire::PythonGrpc => Some("single-grpc"),
        Wire::PythonSync => Some("sync"),
        Wire::PythonSyncGrpc => Some("sync-grpc"),
        Wire::PythonVector => Some("vector"),
        Wire::PythonVectorGrpc => Some("vector-grpc"),
        Wire::PythonLearner => Some("vector-learner"),
        Wire::PythonOverlap => Some("vector-overlap"),
        Wire::PythonWaitLearner => Some("vector-learner-wait"),
        Wire::PythonWaitOverlap => Some("vector-overlap-wait"),
        Wire::PythonPool => Some("pool"),
        Wire::PythonPoolLearner => Some("pool-learner"),
        Wire::Pybullet => Some("pybullet"),
        _ => None,
    };
    if let Some(mode) = python_mode {
        let envs = if matches!(wire, Wire::Python | Wire::PythonGrpc) { 1 } else { sessions };
        let (steps, steps_per_s) = python_bench(python, mode, size, steps, envs, backend)?;
        return Ok(result(steps, steps_per_s));
    }
    let elapsed = match wire {
        Wire::Inproc => {
            let (library, gpus) = in_process_gpus(backend.as_deref())?;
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
        Wire::InprocVector => {
            let (library, gpus) = in_process_gpus(backend.as_deref())?;
            let envs = (0..sessions)
                .map(|i| {
                    Ok(TissueScanEnv::new(config(size), library.clone())?.with_renderer(gpus[i % gpus.len()].clone()))
                })
                .collect::<Result<Vec<_>, tissue_scan_core::EnvError>>()?;
            let mut env = VectorEnv::new(envs)?;
            let start_all = Instant::now();
            let reset = env.reset(Some(&(0..sessions as u64).collect::<Vec<_>>()), &ResetOptions::default())?;
            vector_loop(steps, reset.iter().map(|(o, _, _)| o.position).collect(), |a| Ok(env.step(a, None)?))?;
            start_all.elapsed()
        }
        Wire::Vector => {
            let server = local_server(sessions, backend)?;
            let mut client = EnvClient::connect(server.address(), ClientOptions::default())?;
            let env = client.create_vector_env(&config(size), sessions)?;
            let start_all = Instant::now();
            let reset = client.vector_reset(&env, Some(&(0..sessions as u64).collect::<Vec<_>>()), None)?;
            let starts = reset.iter().map(|(o, _, _)| o.position).collect();
            vector_loop(steps, starts, |a| Ok(client.vector_step(&env, a, None)?))?;
            let elapsed = start_all.elapsed();
            client.close_env(&env.env_id)?;
            elapsed
        }
        Wire::Unary | Wire::Stream => {
            let server = local_server(sessions, backend)?;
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
        _ => unreachable!("python paths are measured above"),
    };
    let total = steps * sessions;
    Ok(result(total, total as f64 / elapsed.as_secs_f64()))
}

/// `steps` vector steps of the scripted motion from `starts`; NEXT_STEP autoreset: an
/// environment's reset step starts its motion again.
fn vector_loop(
    steps: usize,
    mut starts: Vec<[f32; 3]>,
    mut step: impl FnMut(&[[f32; 3]]) -> Result<Vec<VectorStep>, BoxError>,
) -> Result<(), BoxError> {
    let mut t = vec![0usize; starts.len()];
    for _ in 0..steps {
        let actions: Vec<[f32; 3]> = starts.iter().zip(&t).map(|(s, &t)| motion(*s, t)).collect();
        for (i, s) in step(&actions)?.into_iter().enumerate() {
            (starts[i], t[i]) = if s.reset { (s.result.observation.position, 0) } else { (starts[i], t[i] + 1) };
        }
    }
    Ok(())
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
