//! The `tissuescan.v1.TissueScan` service: sessions of `TissueScanEnv`, each request run in place
//! on its worker (stepping renders), a crash in one session closing only that session.
//!
//! [`Sessions`] has one typed method per RPC; the unary RPCs call them directly and the `Session`
//! stream maps each request onto them ([`Sessions::dispatch`]).

use crate::auth::Tenant;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tissue_scan_core::{
    EnvError, EnvSpec, GpuContext, ResetOptions, TISSUE_NAMES, TissueLibrary, TissueScanEnv, VectorEnv, vector,
};
use tissuescan_proto::convert;
use tissuescan_proto::v1 as pb;
use tissuescan_proto::v1::session_request::Request;
use tissuescan_proto::v1::session_response::Response;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;
use tracing::{debug, warn};

/// Limits and switches of the service.
#[derive(Clone, Debug)]
pub struct ServiceOptions {
    /// Most environments alive at once.
    pub max_sessions: usize,
    /// Most environments one tenant may have alive at once (`None`: only `max_sessions`).
    pub max_sessions_per_tenant: Option<usize>,
    /// Sessions unused this long are closed.
    pub idle_timeout: Duration,
    /// Test hook: a reset with this seed panics inside the session (proves isolation).
    pub panic_on_seed: Option<u64>,
}

/// What a session holds: one environment, or a vector of them.
enum Session {
    Single(Box<TissueScanEnv>),
    Vector(VectorEnv),
}

struct Slot {
    /// The tenant that created it: the only one that sees it.
    owner: Tenant,
    env: Mutex<Session>,
    /// Environments in it (what it counts against the limits).
    size: usize,
    spec: pb::EnvSpec,
    /// Milliseconds since the service started, at the last request.
    last_used: AtomicU64,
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
        Arc::new(Sessions {
            library,
            gpus,
            options,
            sessions: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(1),
            started: Instant::now(),
        })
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

    /// The session `env_id` of `tenant`; another tenant's session is as unknown as a missing one.
    fn slot(&self, env_id: &str, tenant: &Tenant) -> Result<Arc<Slot>, Status> {
        let slot = self.table().get(env_id).filter(|s| s.owner == *tenant).cloned().ok_or_else(|| unknown(env_id))?;
        slot.last_used.store(self.now_ms(), Ordering::Relaxed);
        Ok(slot)
    }

    fn remove(&self, env_id: &str, tenant: &Tenant) -> bool {
        let mut table = self.table();
        if table.get(env_id).is_some_and(|s| s.owner == *tenant) { table.remove(env_id).is_some() } else { false }
    }

    /// Closes sessions idle for longer than the timeout; returns how many per tenant.
    pub fn reap_idle(&self) -> Vec<(Tenant, usize)> {
        let limit = self.options.idle_timeout.as_millis() as u64;
        let now = self.now_ms();
        let mut closed: HashMap<Tenant, usize> = HashMap::new();
        self.table().retain(|_, s| {
            let keep = now.saturating_sub(s.last_used.load(Ordering::Relaxed)) <= limit;
            if !keep {
                *closed.entry(s.owner.clone()).or_default() += 1;
            }
            keep
        });
        closed.into_iter().collect()
    }

    /// Runs `f` on the session's single environment.
    async fn with_env<T: Send + 'static>(
        self: &Arc<Self>,
        env_id: &str,
        tenant: &Tenant,
        f: impl FnOnce(&mut TissueScanEnv) -> Result<T, EnvError> + Send + 'static,
    ) -> Result<T, Status> {
        let id = env_id.to_string();
        self.with_session(env_id, tenant, move |session| match session {
            Session::Single(env) => f(env).map_err(convert::status),
            Session::Vector(v) => Err(Status::failed_precondition(format!(
                "env_id {id:?} is a vector environment of {}: use VectorReset and VectorStep",
                v.len()
            ))),
        })
        .await
    }

    /// Runs `f` on the session's vector environment.
    async fn with_vector<T: Send + 'static>(
        self: &Arc<Self>,
        env_id: &str,
        tenant: &Tenant,
        f: impl FnOnce(&mut VectorEnv) -> Result<T, Status> + Send + 'static,
    ) -> Result<T, Status> {
        let id = env_id.to_string();
        self.with_session(env_id, tenant, move |session| match session {
            Session::Vector(v) => f(v),
            Session::Single(_) => {
                Err(Status::failed_precondition(format!("env_id {id:?} is a single environment: use Reset and Step")))
            }
        })
        .await
    }

    /// Runs `f` on the session. A panic inside closes that session and answers INTERNAL; the
    /// server and other sessions carry on.
    async fn with_session<T: Send + 'static>(
        self: &Arc<Self>,
        env_id: &str,
        tenant: &Tenant,
        f: impl FnOnce(&mut Session) -> Result<T, Status> + Send + 'static,
    ) -> Result<T, Status> {
        let slot = self.slot(env_id, tenant)?;
        // Run in place on this worker (no hand-off to another thread: a step is a few ms and
        // hand-offs showed up in the wire overhead); tokio moves the worker's other tasks away.
        let run = || {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                f(&mut slot.env.lock().unwrap_or_else(|p| p.into_inner()))
            }))
        };
        match tokio::task::block_in_place(run) {
            Ok(result) => result,
            Err(panic) => {
                self.remove(env_id, tenant);
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                warn!(%tenant, env_id, panic = what, "session failed and was closed");
                Err(Status::internal(format!("session {env_id} failed and was closed: {what}")))
            }
        }
    }

    /// `CreateEnv`: a new session, if the table has room.
    pub async fn create_env(
        self: &Arc<Self>,
        req: pb::CreateEnvRequest,
        tenant: &Tenant,
    ) -> Result<pb::CreateEnvResponse, Status> {
        let config = req.config.unwrap_or_default();
        let (env_id, spec) = self.open(&config, 1, false, tenant).await?;
        Ok(pb::CreateEnvResponse { env_id, spec: Some(spec) })
    }

    /// `CreateVectorEnv`: a new session of `num_envs` environments, if the table has room.
    pub async fn create_vector_env(
        self: &Arc<Self>,
        req: pb::CreateVectorEnvRequest,
        tenant: &Tenant,
    ) -> Result<pb::CreateVectorEnvResponse, Status> {
        vector::check_count(req.num_envs as usize).map_err(convert::status)?;
        let config = req.config.unwrap_or_default();
        let (env_id, spec) = self.open(&config, req.num_envs as usize, true, tenant).await?;
        Ok(pb::CreateVectorEnvResponse { env_id, spec: Some(spec), num_envs: req.num_envs })
    }

    /// Opens a session of `count` environments (`vector`: as a vector environment, else a single
    /// one): its id and spec.
    async fn open(
        self: &Arc<Self>,
        config: &pb::EnvConfig,
        count: usize,
        vector: bool,
        tenant: &Tenant,
    ) -> Result<(String, pb::EnvSpec), Status> {
        let config = convert::env_config(config)?;
        self.check_room(tenant, count)?;
        let n = self.next_id.fetch_add(1, Ordering::Relaxed);
        let (library, gpus) = (self.library.clone(), self.gpus.clone());
        let mut envs = tokio::task::spawn_blocking(move || {
            (0..count)
                .map(|i| {
                    let gpu = gpus[(n as usize + i) % gpus.len()].clone();
                    TissueScanEnv::new(config.clone(), library.clone()).map(|e| e.with_renderer(gpu))
                })
                .collect::<Result<Vec<_>, _>>()
        })
        .await
        .map_err(|e| Status::internal(format!("creating the environment failed: {e}")))?
        .map_err(convert::status)?;
        // Unguessable ids: 128 bits from the OS random source; the counter keeps them readable.
        let env_id =
            format!("env-{n}-{}", random_hex128().map_err(|e| Status::internal(format!("no randomness: {e}")))?);
        let spec = convert::pb_spec(&env_id, &EnvSpec::new(envs[0].config(), &envs[0].workspace()));
        let session = match vector {
            false => Session::Single(Box::new(envs.remove(0))),
            true => Session::Vector(VectorEnv::new(envs).map_err(convert::status)?),
        };
        let slot = Slot {
            owner: tenant.clone(),
            env: Mutex::new(session),
            size: count,
            spec: spec.clone(),
            last_used: AtomicU64::new(self.now_ms()),
        };
        let mut table = self.table();
        room(&table, &self.options, tenant, count)?;
        table.insert(env_id.clone(), Arc::new(slot));
        debug!(%tenant, env_id, environments = count, "session created");
        Ok((env_id, spec))
    }

    /// `Reset`: starts an episode.
    pub async fn reset(self: &Arc<Self>, r: pb::ResetRequest, tenant: &Tenant) -> Result<pb::ResetResponse, Status> {
        let tissue = convert::reset_tissue(r.options.as_ref())?;
        let panic_seed = self.options.panic_on_seed;
        let (observation, info, seed, depth_dtype) = self
            .with_env(&r.env_id, tenant, move |env| {
                if r.seed.is_some() && r.seed == panic_seed {
                    panic!("injected failure (--panic-on-seed)");
                }
                let (o, i) = env.reset(r.seed, &ResetOptions { tissue })?;
                Ok((o, i, env.episode_seed()?, env.config().depth_dtype))
            })
            .await?;
        Ok(convert::pb_reset(observation, &info, seed, depth_dtype))
    }

    /// `Step`: one step towards the action.
    pub async fn step(self: &Arc<Self>, r: pb::StepRequest, tenant: &Tenant) -> Result<pb::StepResponse, Status> {
        let action = convert::action(r.action.as_ref())?;
        let (result, seed, depth_dtype) = self
            .with_env(&r.env_id, tenant, move |env| {
                Ok((env.step(&action)?, env.episode_seed()?, env.config().depth_dtype))
            })
            .await?;
        Ok(convert::pb_step(result, seed, depth_dtype))
    }

    /// `VectorReset`: starts an episode in every environment of a vector environment.
    pub async fn vector_reset(
        self: &Arc<Self>,
        r: pb::VectorResetRequest,
        tenant: &Tenant,
    ) -> Result<pb::VectorResetResponse, Status> {
        let tissue = convert::reset_tissue(r.options.as_ref())?;
        let seeds = r.seeds;
        let (results, depth_dtype) = self
            .with_vector(&r.env_id, tenant, move |v| {
                let results = v.reset((!seeds.is_empty()).then_some(&seeds[..]), &ResetOptions { tissue });
                Ok((results.map_err(convert::status)?, v.config().depth_dtype))
            })
            .await?;
        Ok(convert::pb_vector_reset(results, depth_dtype))
    }

    /// `VectorStep`: one step of every environment of a vector environment (autoreset where an
    /// episode ended).
    pub async fn vector_step(
        self: &Arc<Self>,
        r: pb::VectorStepRequest,
        tenant: &Tenant,
    ) -> Result<pb::VectorStepResponse, Status> {
        let (actions, seeds) = (r.actions, r.reset_seeds);
        let (steps, depth_dtype) = self
            .with_vector(&r.env_id, tenant, move |v| {
                let actions = convert::actions(actions.as_ref(), v.len())?;
                let steps = v.step(&actions, (!seeds.is_empty()).then_some(&seeds[..])).map_err(convert::status)?;
                Ok((steps, v.config().depth_dtype))
            })
            .await?;
        Ok(convert::pb_vector_step(steps, depth_dtype))
    }

    /// `ExpertAction`: the scripted expert's next action (`steps` 0), or its next `steps`
    /// targets as `[steps, 3]`.
    pub async fn expert_action(
        self: &Arc<Self>,
        r: pb::ExpertActionRequest,
        tenant: &Tenant,
    ) -> Result<pb::ExpertActionResponse, Status> {
        let steps = r.steps as usize;
        let targets = self.with_env(&r.env_id, tenant, move |env| env.expert_targets(steps.max(1))).await?;
        let values: Vec<f32> = targets.iter().flatten().copied().collect();
        let shape = if steps == 0 { vec![3] } else { vec![steps as i64, 3] };
        Ok(pb::ExpertActionResponse { action: Some(convert::f32_tensor(&shape, &values)) })
    }

    /// `Render`: the overview image.
    pub async fn render(self: &Arc<Self>, r: pb::RenderRequest, tenant: &Tenant) -> Result<pb::RenderResponse, Status> {
        let image = self.with_env(&r.env_id, tenant, |env| env.render_overview()).await?;
        Ok(pb::RenderResponse { image: Some(convert::pb_image(image)) })
    }

    /// `GetSpec`: the spec the environment was created with.
    pub fn get_spec(&self, r: pb::GetSpecRequest, tenant: &Tenant) -> Result<pb::EnvSpec, Status> {
        Ok(self.slot(&r.env_id, tenant)?.spec.clone())
    }

    /// `CloseEnv`: ends the session.
    pub fn close_env(&self, r: pb::CloseEnvRequest, tenant: &Tenant) -> Result<pb::CloseEnvResponse, Status> {
        if !self.remove(&r.env_id, tenant) {
            return Err(unknown(&r.env_id));
        }
        debug!(%tenant, env_id = r.env_id, "session closed");
        Ok(pb::CloseEnvResponse {})
    }

    /// `ListTissues`: the loaded tissue models.
    pub fn list_tissues(&self, _: pb::ListTissuesRequest) -> pb::ListTissuesResponse {
        let tissues = (0..TISSUE_NAMES.len()).map(|i| convert::pb_tissue(&self.library.by_index(i).mesh)).collect();
        pb::ListTissuesResponse { tissues }
    }

    /// The stream's dispatcher: each request of a `Session` onto its typed method above.
    pub async fn dispatch(self: &Arc<Self>, request: Request, tenant: &Tenant) -> Result<Response, Status> {
        Ok(match request {
            Request::CreateEnv(r) => Response::CreateEnv(self.create_env(r, tenant).await?),
            Request::Reset(r) => Response::Reset(self.reset(r, tenant).await?),
            Request::Step(r) => Response::Step(self.step(r, tenant).await?),
            Request::ExpertAction(r) => Response::ExpertAction(self.expert_action(r, tenant).await?),
            Request::Render(r) => Response::Render(self.render(r, tenant).await?),
            Request::GetSpec(r) => Response::GetSpec(self.get_spec(r, tenant)?),
            Request::CloseEnv(r) => Response::CloseEnv(self.close_env(r, tenant)?),
            Request::ListTissues(r) => Response::ListTissues(self.list_tissues(r)),
            Request::CreateVectorEnv(r) => Response::CreateVectorEnv(self.create_vector_env(r, tenant).await?),
            Request::VectorReset(r) => Response::VectorReset(self.vector_reset(r, tenant).await?),
            Request::VectorStep(r) => Response::VectorStep(self.vector_step(r, tenant).await?),
        })
    }
}

/// 128 bits from the OS random source (`/dev/urandom`), as 32 hex digits.
fn random_hex128() -> std::io::Result<String> {
    use std::io::Read;
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

impl Sessions {
    fn check_room(&self, tenant: &Tenant, count: usize) -> Result<(), Status> {
        room(&self.table(), &self.options, tenant, count)
    }
}

/// Whether the table has room for `count` more environments of `tenant` (a vector environment
/// counts as its environments).
fn room(
    table: &HashMap<String, Arc<Slot>>,
    options: &ServiceOptions,
    tenant: &Tenant,
    count: usize,
) -> Result<(), Status> {
    let open: usize = table.values().map(|s| s.size).sum();
    if open + count > options.max_sessions {
        return Err(Status::resource_exhausted(format!(
            "{open} sessions are open and {count} more asked for; the server's maximum is {}",
            options.max_sessions
        )));
    }
    let theirs: usize = table.values().filter(|s| s.owner == *tenant).map(|s| s.size).sum();
    if let Some(quota) = options.max_sessions_per_tenant
        && theirs + count > quota
    {
        return Err(Status::resource_exhausted(format!(
            "tenant {tenant} has {theirs} sessions open and asks for {count} more; its maximum is {quota} \
             (--max-sessions-per-tenant)"
        )));
    }
    Ok(())
}

fn unknown(env_id: &str) -> Status {
    Status::not_found(format!("unknown env_id {env_id:?}"))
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
}

type Answer<T> = Result<tonic::Response<T>, Status>;

/// The tenant the token interceptor found (anonymous where the server has no tokens).
fn tenant_of<T>(request: &tonic::Request<T>) -> Tenant {
    request.extensions().get::<Tenant>().cloned().unwrap_or_default()
}

// Each unary RPC is its typed method of `Sessions`.
#[tonic::async_trait]
impl pb::tissue_scan_server::TissueScan for TissueScanService {
    async fn create_env(&self, request: tonic::Request<pb::CreateEnvRequest>) -> Answer<pb::CreateEnvResponse> {
        let tenant = tenant_of(&request);
        self.sessions.create_env(request.into_inner(), &tenant).await.map(tonic::Response::new)
    }

    async fn reset(&self, request: tonic::Request<pb::ResetRequest>) -> Answer<pb::ResetResponse> {
        let tenant = tenant_of(&request);
        self.sessions.reset(request.into_inner(), &tenant).await.map(tonic::Response::new)
    }

    async fn step(&self, request: tonic::Request<pb::StepRequest>) -> Answer<pb::StepResponse> {
        let tenant = tenant_of(&request);
        self.sessions.step(request.into_inner(), &tenant).await.map(tonic::Response::new)
    }

    async fn expert_action(
        &self,
        request: tonic::Request<pb::ExpertActionRequest>,
    ) -> Answer<pb::ExpertActionResponse> {
        let tenant = tenant_of(&request);
        self.sessions.expert_action(request.into_inner(), &tenant).await.map(tonic::Response::new)
    }

    async fn render(&self, request: tonic::Request<pb::RenderRequest>) -> Answer<pb::RenderResponse> {
        let tenant = tenant_of(&request);
        self.sessions.render(request.into_inner(), &tenant).await.map(tonic::Response::new)
    }

    async fn get_spec(&self, request: tonic::Request<pb::GetSpecRequest>) -> Answer<pb::EnvSpec> {
        let tenant = tenant_of(&request);
        self.sessions.get_spec(request.into_inner(), &tenant).map(tonic::Response::new)
    }

    async fn close_env(&self, request: tonic::Request<pb::CloseEnvRequest>) -> Answer<pb::CloseEnvResponse> {
        let tenant = tenant_of(&request);
        self.sessions.close_env(request.into_inner(), &tenant).map(tonic::Response::new)
    }

    async fn list_tissues(&self, request: tonic::Request<pb::ListTissuesRequest>) -> Answer<pb::ListTissuesResponse> {
        Ok(tonic::Response::new(self.sessions.list_tissues(request.into_inner())))
    }

    async fn create_vector_env(
        &self,
        request: tonic::Request<pb::CreateVectorEnvRequest>,
    ) -> Answer<pb::CreateVectorEnvResponse> {
        let tenant = tenant_of(&request);
        self.sessions.create_vector_env(request.into_inner(), &tenant).await.map(tonic::Response::new)
    }

    async fn vector_reset(&self, request: tonic::Request<pb::VectorResetRequest>) -> Answer<pb::VectorResetResponse> {
        let tenant = tenant_of(&request);
        self.sessions.vector_reset(request.into_inner(), &tenant).await.map(tonic::Response::new)
    }

    async fn vector_step(&self, request: tonic::Request<pb::VectorStepRequest>) -> Answer<pb::VectorStepResponse> {
        let tenant = tenant_of(&request);
        self.sessions.vector_step(request.into_inner(), &tenant).await.map(tonic::Response::new)
    }

    type SessionStream = ReceiverStream<Result<pb::SessionResponse, Status>>;

    /// Requests answered in order; environments created on the stream close with it.
    async fn session(
        &self,
        request: tonic::Request<tonic::Streaming<pb::SessionRequest>>,
    ) -> Answer<Self::SessionStream> {
        let tenant = tenant_of(&request);
        let mut inbound = request.into_inner();
        let sessions = self.sessions.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            let mut created = Vec::new();
            while let Ok(Some(message)) = inbound.message().await {
                let response = match message.request {
                    Some(request) => match sessions.dispatch(request, &tenant).await {
                        Ok(response) => response,
                        Err(s) => Response::Error(convert::pb_error(&s)),
                    },
                    None => Response::Error(convert::pb_error(&Status::invalid_argument("invalid `request`: empty"))),
                };
                match &response {
                    Response::CreateEnv(c) => created.push(c.env_id.clone()),
                    Response::CreateVectorEnv(c) => created.push(c.env_id.clone()),
                    _ => {}
                }
                if tx.send(Ok(pb::SessionResponse { response: Some(response) })).await.is_err() {
                    break;
                }
            }
            for id in created {
                sessions.remove(&id, &tenant);
            }
        });
        Ok(tonic::Response::new(ReceiverStream::new(rx)))
    }
}
