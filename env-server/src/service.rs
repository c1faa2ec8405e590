//! The `tissuescan.v1.TissueScan` service: sessions of `TissueScanEnv`, each request run on the
//! blocking pool (stepping renders), a crash in one session closing only that session.

use crate::convert;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tissue_scan_core::{EnvError, GpuContext, ResetOptions, TISSUE_NAMES, TissueLibrary, TissueScanEnv};
use tissuescan_proto::v1 as pb;
use tissuescan_proto::v1::session_request::Request;
use tissuescan_proto::v1::session_response::Response;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Status};

/// Limits and switches of the service.
#[derive(Clone, Debug)]
pub struct ServiceOptions {
    /// Most environments alive at once.
    pub max_sessions: usize,
    /// Sessions unused this long are closed.
    pub idle_timeout: Duration,
    /// Test hook: a reset with this seed panics inside the session (proves isolation).
    pub panic_on_seed: Option<u64>,
}

struct Slot {
    env: Mutex<TissueScanEnv>,
    spec: pb::EnvSpec,
    /// Milliseconds since the service started, at the last request.
    last_used: AtomicU64,
}

/// One GPU device per core, sessions spread over them round-robin: a device has one queue, and
/// on lavapipe (Vulkan on the CPU) a second device lets two sessions render at once (measured:
/// 2 sessions 1.0x one session's throughput with one device, 1.24x with two).
pub fn gpu_pool(library: &TissueLibrary, backend: Option<&str>) -> Result<Vec<Arc<GpuContext>>, EnvError> {
    let n = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 4);
    (0..n).map(|_| GpuContext::new(library, backend)).collect()
}

/// Shared state behind the gRPC service.
pub struct Sessions {
    library: Arc<TissueLibrary>,
    gpus: Vec<Arc<GpuContext>>,
    options: ServiceOptions,
    sessions: Mutex<HashMap<String, Arc<Slot>>>,
    next_id: AtomicU64,
    started: Instant,
}

impl Sessions {
    /// Empty session table over the loaded tissues and a pool of GPU devices (at least one).
    pub fn new(library: Arc<TissueLibrary>, gpus: Vec<Arc<GpuContext>>, options: ServiceOptions) -> Arc<Self> {
        assert!(!gpus.is_empty(), "at least one GPU context");
        Arc::new(Sessions { library, gpus, options, sessions: Mutex::new(HashMap::new()), next_id: AtomicU64::new(1), started: Instant::now() })
    }

    fn now_ms(&self) -> u64 {
        self.started.elapsed().as_millis() as u64
    }

    fn table(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<Slot>>> {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Number of live sessions.
    pub fn len(&self) -> usize {
        self.table().len()
    }

    /// Whether no session is alive.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn slot(&self, env_id: &str) -> Result<Arc<Slot>, Status> {
        let slot = self.table().get(env_id).cloned().ok_or_else(|| Status::not_found(format!("unknown env_id {env_id:?}")))?;
        slot.last_used.store(self.now_ms(), Ordering::Relaxed);
        Ok(slot)
    }

    fn remove(&self, env_id: &str) -> bool {
        self.table().remove(env_id).is_some()
    }

    /// Closes sessions idle for longer than the timeout; returns how many.
    pub fn reap_idle(&self) -> usize {
        let limit = self.options.idle_timeout.as_millis() as u64;
        let now = self.now_ms();
        let mut table = self.table();
        let before = table.len();
        table.retain(|_, s| now.saturating_sub(s.last_used.load(Ordering::Relaxed)) <= limit);
        before - table.len()
    }

    /// Runs `f` on the session's environment. A panic inside closes that session and answers
    /// INTERNAL; the server and other sessions carry on.
    async fn with_env<T: Send + 'static>(
        self: &Arc<Self>,
        env_id: &str,
        f: impl FnOnce(&mut TissueScanEnv) -> Result<T, EnvError> + Send + 'static,
    ) -> Result<T, Status> {
        let slot = self.slot(env_id)?;
        // Run in place on this worker (no hand-off to another thread: a step is a few ms and
        // hand-offs showed up in the wire overhead); tokio moves the worker's other tasks away.
        let run = || std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&mut slot.env.lock().unwrap_or_else(|p| p.into_inner()))));
        match tokio::task::block_in_place(run) {
            Ok(result) => result.map_err(convert::status),
            Err(panic) => {
                self.remove(env_id);
                let what = panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_default();
                Err(Status::internal(format!("session {env_id} failed and was closed: {what}")))
            }
        }
    }

    async fn create(self: &Arc<Self>, req: pb::CreateEnvRequest) -> Result<pb::CreateEnvResponse, Status> {
        let config = convert::env_config(&req.config.unwrap_or_default())?;
        if self.len() >= self.options.max_sessions {
            return Err(Status::resource_exhausted(format!("{} sessions are open, the server's maximum", self.options.max_sessions)));
        }
        let n = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (library, gpu) = (self.library.clone(), self.gpus[n as usize % self.gpus.len()].clone());
        let env = tokio::task::spawn_blocking(move || TissueScanEnv::new(config, library).map(|e| e.with_renderer(gpu)))
            .await
            .map_err(|e| Status::internal(format!("creating the environment failed: {e}")))?
            .map_err(convert::status)?;
        // Unguessable ids: a counter mixed with the clock through SplitMix64.
        let salt = tissue_scan_core::rng::Rng::new(n ^ self.started.elapsed().as_nanos() as u64).next_u64();
        let env_id = format!("env-{n}-{salt:016x}");
        let spec = convert::spec(&env_id, env.config(), &env.workspace());
        let slot = Slot { env: Mutex::new(env), spec: spec.clone(), last_used: AtomicU64::new(self.now_ms()) };
        let mut table = self.table();
        if table.len() >= self.options.max_sessions {
            return Err(Status::resource_exhausted(format!("{} sessions are open, the server's maximum", self.options.max_sessions)));
        }
        table.insert(env_id.clone(), Arc::new(slot));
        Ok(pb::CreateEnvResponse { env_id, spec: Some(spec) })
    }

    /// Answers one request; the unary RPCs and the streaming session share this.
    pub async fn handle(self: &Arc<Self>, request: Request) -> Result<Response, Status> {
        Ok(match request {
            Request::CreateEnv(r) => Response::CreateEnv(self.create(r).await?),
            Request::Reset(r) => {
                let tissue = convert::reset_tissue(r.options.as_ref())?;
                let panic_seed = self.options.panic_on_seed;
                let (observation, info, seed) = self
                    .with_env(&r.env_id, move |env| {
                        if r.seed.is_some() && r.seed == panic_seed {
                            panic!("injected failure (--panic-on-seed)");
                        }
                        let (o, i) = env.reset(r.seed, &ResetOptions { tissue })?;
                        Ok((o, i, env.episode_seed()?))
                    })
                    .await?;
                Response::Reset(pb::ResetResponse { observation: convert::pb_observation(observation), info: Some(convert::pb_info(&info, seed)) })
            }
            Request::Step(r) => {
                let action = convert::action(r.action.as_ref())?;
                let (result, seed) = self.with_env(&r.env_id, move |env| Ok((env.step(&action)?, env.episode_seed()?))).await?;
                Response::Step(pb::StepResponse {
                    info: Some(convert::pb_info(&result.info, seed)),
                    observation: convert::pb_observation(result.observation),
                    reward: result.reward,
                    terminated: result.terminated,
                    truncated: result.truncated,
                })
            }
            Request::ExpertAction(r) => {
                let action = self.with_env(&r.env_id, |env| env.expert_action()).await?;
                Response::ExpertAction(pb::ExpertActionResponse { action: Some(convert::f32_tensor(&[3], &action)) })
            }
            Request::Render(r) => {
                let (rgb, w, h) = self.with_env(&r.env_id, |env| env.render_overview()).await?;
                Response::Render(pb::RenderResponse { image: Some(convert::u8_tensor(&[h as i64, w as i64, 3], rgb)) })
            }
            Request::GetSpec(r) => Response::GetSpec(self.slot(&r.env_id)?.spec.clone()),
            Request::CloseEnv(r) => {
                if !self.remove(&r.env_id) {
                    return Err(Status::not_found(format!("unknown env_id {:?}", r.env_id)));
                }
                Response::CloseEnv(pb::CloseEnvResponse {})
            }
            Request::ListTissues(_) => Response::ListTissues(pb::ListTissuesResponse {
                tissues: (0..TISSUE_NAMES.len())
                    .map(|i| {
                        let m = &self.library.by_index(i).mesh;
                        let (lo, hi) = m.bounds();
                        pb::Tissue { name: m.name.clone(), triangles: m.triangles.len() as u32, size: (0..3).map(|k| hi[k] - lo[k]).collect() }
                    })
                    .collect(),
            }),
        })
    }
}

/// The tonic service over [`Sessions`].
#[derive(Clone)]
pub struct TissueScanService {
    sessions: Arc<Sessions>,
}

impl TissueScanService {
    /// A service answering from `sessions`.
    pub fn new(sessions: Arc<Sessions>) -> Self {
        TissueScanService { sessions }
    }

    async fn unary<T>(&self, request: Request, unwrap: impl FnOnce(Response) -> Option<T>) -> Result<tonic::Response<T>, Status> {
        let response = self.sessions.handle(request).await?;
        unwrap(response).map(tonic::Response::new).ok_or_else(|| Status::internal("mismatched response"))
    }
}

// Each unary RPC is the matching request of the shared `Sessions::handle`.
#[tonic::async_trait]
impl pb::tissue_scan_server::TissueScan for TissueScanService {
    async fn create_env(&self, request: tonic::Request<pb::CreateEnvRequest>) -> Result<tonic::Response<pb::CreateEnvResponse>, Status> {
        self.unary(Request::CreateEnv(request.into_inner()), |r| if let Response::CreateEnv(x) = r { Some(x) } else { None }).await
    }

    async fn reset(&self, request: tonic::Request<pb::ResetRequest>) -> Result<tonic::Response<pb::ResetResponse>, Status> {
        self.unary(Request::Reset(request.into_inner()), |r| if let Response::Reset(x) = r { Some(x) } else { None }).await
    }

    async fn step(&self, request: tonic::Request<pb::StepRequest>) -> Result<tonic::Response<pb::StepResponse>, Status> {
        self.unary(Request::Step(request.into_inner()), |r| if let Response::Step(x) = r { Some(x) } else { None }).await
    }

    async fn expert_action(&self, request: tonic::Request<pb::ExpertActionRequest>) -> Result<tonic::Response<pb::ExpertActionResponse>, Status> {
        self.unary(Request::ExpertAction(request.into_inner()), |r| if let Response::ExpertAction(x) = r { Some(x) } else { None }).await
    }

    async fn render(&self, request: tonic::Request<pb::RenderRequest>) -> Result<tonic::Response<pb::RenderResponse>, Status> {
        self.unary(Request::Render(request.into_inner()), |r| if let Response::Render(x) = r { Some(x) } else { None }).await
    }

    async fn get_spec(&self, request: tonic::Request<pb::GetSpecRequest>) -> Result<tonic::Response<pb::EnvSpec>, Status> {
        self.unary(Request::GetSpec(request.into_inner()), |r| if let Response::GetSpec(x) = r { Some(x) } else { None }).await
    }

    async fn close_env(&self, request: tonic::Request<pb::CloseEnvRequest>) -> Result<tonic::Response<pb::CloseEnvResponse>, Status> {
        self.unary(Request::CloseEnv(request.into_inner()), |r| if let Response::CloseEnv(x) = r { Some(x) } else { None }).await
    }

    async fn list_tissues(&self, request: tonic::Request<pb::ListTissuesRequest>) -> Result<tonic::Response<pb::ListTissuesResponse>, Status> {
        self.unary(Request::ListTissues(request.into_inner()), |r| if let Response::ListTissues(x) = r { Some(x) } else { None }).await
    }

    type SessionStream = ReceiverStream<Result<pb::SessionResponse, Status>>;

    /// Requests answered in order; environments created on the stream close with it.
    async fn session(&self, request: tonic::Request<tonic::Streaming<pb::SessionRequest>>) -> Result<tonic::Response<Self::SessionStream>, Status> {
        let mut inbound = request.into_inner();
        let sessions = self.sessions.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            let mut created = Vec::new();
            while let Ok(Some(message)) = inbound.message().await {
                let response = match message.request {
                    Some(request) => match sessions.handle(request).await {
                        Ok(response) => response,
                        Err(s) => Response::Error(pb::Error { code: s.code() as i32, message: s.message().into() }),
                    },
                    None => Response::Error(pb::Error { code: Code::InvalidArgument as i32, message: "invalid `request`: empty".into() }),
                };
                if let Response::CreateEnv(c) = &response {
                    created.push(c.env_id.clone());
                }
                if tx.send(Ok(pb::SessionResponse { response: Some(response) })).await.is_err() {
                    break;
                }
            }
            for id in created {
                sessions.remove(&id);
            }
        });
        Ok(tonic::Response::new(ReceiverStream::new(rx)))
    }
}
