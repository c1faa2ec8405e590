//! [`EnvClient`]: a blocking client returning domain types, over unary calls or one streaming
//! session (the lowest per-step overhead). It owns a small runtime, so plain threads can drive one
//! environment each.

use crate::error::{ClientError, Code, from_status};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tissue_scan_core::{EnvConfig, EnvSpec, Observation, RgbImage, StepInfo, StepResult, TissueChoice, VectorStep};
use tissuescan_proto::convert;
use tissuescan_proto::limits::{HTTP2_MAX_FRAME, HTTP2_WINDOW, MAX_REQUEST_BYTES, MAX_RESPONSE_BYTES};
use tissuescan_proto::v1 as pb;
use tissuescan_proto::v1::session_request::Request;
use tissuescan_proto::v1::session_response::Response;
use tissuescan_proto::v1::tissue_scan_client::TissueScanClient;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

/// How to reach a server.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// Per-request deadline.
    pub timeout: Duration,
    /// How long to keep retrying the first connection (a server that is still starting).
    pub connect_timeout: Duration,
    /// Bearer token, if the server wants one.
    pub token: Option<String>,
    /// PEM CA certificate: connect with TLS, trusting it.
    pub tls_ca: Option<PathBuf>,
    /// Server name to verify (TLS), default "localhost".
    pub tls_domain: Option<String>,
    /// Use one bidirectional stream for all calls instead of unary RPCs.
    pub streaming: bool,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            timeout: Duration::from_secs(30),
            connect_timeout: Duration::from_secs(10),
            token: None,
            tls_ca: None,
            tls_domain: None,
            streaming: false,
        }
    }
}

/// An environment created on the server.
#[derive(Clone, Debug, PartialEq)]
pub struct RemoteEnv {
    /// The server's id of the environment, for every later call.
    pub env_id: String,
    /// Its observation and action fields.
    pub spec: EnvSpec,
}

/// A vector environment created on the server: `num_envs` environments stepped together.
#[derive(Clone, Debug, PartialEq)]
pub struct RemoteVectorEnv {
    /// The server's id of the vector environment.
    pub env_id: String,
    /// The spec of one of its environments.
    pub spec: EnvSpec,
    /// How many environments it holds.
    pub num_envs: usize,
}

/// One of the server's tissue models.
#[derive(Clone, Debug, PartialEq)]
pub struct TissueInfo {
    /// Model name.
    pub name: String,
    /// Triangles of its collider mesh.
    pub triangles: u32,
    /// Extent of its bounding box (metres, x y z).
    pub size: Vec<f32>,
}

type Inner = TissueScanClient<tonic::service::interceptor::InterceptedService<Channel, TokenInterceptor>>;

#[derive(Clone)]
struct TokenInterceptor(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for TokenInterceptor {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(token) = &self.0 {
            request.metadata_mut().insert("authorization", token.clone());
        }
        Ok(request)
    }
}

struct Stream {
    requests: tokio::sync::mpsc::Sender<pb::SessionRequest>,
    responses: tonic::Streaming<pb::SessionResponse>,
}

/// One request of the contract: its unary RPC, and its place in the session stream's enums.
trait Rpc: Sized + Send {
    type Reply: Send;
    fn wrap(self) -> Request;
    fn unwrap(response: Response) -> Option<Self::Reply>;
    fn unary(self, client: &mut Inner) -> impl Future<Output = Result<Self::Reply, tonic::Status>> + Send;
}

macro_rules! rpc {
    ($($request:ident => $reply:ident, $variant:ident, $method:ident;)*) => {$(
        impl Rpc for pb::$request {
            type Reply = pb::$reply;
            fn wrap(self) -> Request {
                Request::$variant(self)
            }
            fn unwrap(response: Response) -> Option<pb::$reply> {
                match response {
                    Response::$variant(r) => Some(r),
                    _ => None,
                }
            }
            async fn unary(self, client: &mut Inner) -> Result<pb::$reply, tonic::Status> {
                Ok(client.$method(self).await?.into_inner())
            }
        }
    )*};
}

rpc! {
    CreateEnvRequest => CreateEnvResponse, CreateEnv, create_env;
    ResetRequest => ResetResponse, Reset, reset;
    StepRequest => StepResponse, Step, step;
    ExpertActionRequest => ExpertActionResponse, ExpertAction, expert_action;
    RenderRequest => RenderResponse, Render, render;
    GetSpecRequest => EnvSpec, GetSpec, get_spec;
    CloseEnvRequest => CloseEnvResponse, CloseEnv, close_env;
    ListTissuesRequest => ListTissuesResponse, ListTissues, list_tissues;
    CreateVectorEnvRequest => CreateVectorEnvResponse, CreateVectorEnv, create_vector_env;
    VectorResetRequest => VectorResetResponse, VectorReset, vector_reset;
    VectorStepRequest => VectorStepResponse, VectorStep, vector_step;
}

/// A connection to a TissueScan server.
pub struct EnvClient {
    runtime: tokio::runtime::Runtime,
    client: Inner,
    stream: Option<Stream>,
    timeout: Duration,
    address: String,
}

impl EnvClient {
    /// Connects to `address` (`host:port`, or `unix:PATH` for a server's Unix socket), retrying
    /// until `connect_timeout`.
    pub fn connect(address: &str, options: ClientOptions) -> Result<Self, ClientError> {
        let runtime =
            tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(ClientError::Runtime)?;
        let scheme = if options.tls_ca.is_some() { "https" } else { "http" };
        // A socket path has no authority: any placeholder does for the URI.
        let socket = address.strip_prefix("unix:").map(PathBuf::from);
        let authority = if socket.is_some() { "localhost" } else { address };
        let mut endpoint = Endpoint::from_shared(format!("{scheme}://{authority}"))
            .map_err(|e| ClientError::InvalidOption { field: "address", reason: format!("{address:?}: {e}") })?
            .timeout(options.timeout)
            .connect_timeout(options.connect_timeout)
            .tcp_nodelay(true)
            .initial_stream_window_size(HTTP2_WINDOW)
            .initial_connection_window_size(HTTP2_WINDOW)
            .max_frame_size(HTTP2_MAX_FRAME);
        if let Some(ca) = &options.tls_ca {
            let pem = std::fs::read(ca).map_err(|e| ClientError::InvalidOption {
                field: "tls_ca",
                reason: format!("{}: {e}", ca.display()),
            })?;
            let tls = ClientTlsConfig::new()
                .ca_certificate(Certificate::from_pem(pem))
                .domain_name(options.tls_domain.clone().unwrap_or("localhost".into()));
            endpoint = endpoint
                .tls_config(tls)
                .map_err(|e| ClientError::InvalidOption { field: "tls_ca", reason: format!("TLS settings: {e}") })?;
        }
        let token = options
            .token
            .as_ref()
            .map(|t| {
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| ClientError::InvalidOption { field: "token", reason: "not ASCII".into() })
            })
            .transpose()?;
        let deadline = Instant::now() + options.connect_timeout;
        let channel = loop {
            let connected = match &socket {
                None => runtime.block_on(endpoint.connect()),
                Some(path) => {
                    let path = path.clone();
                    let connector = tower::service_fn(move |_: tonic::transport::Uri| {
                        let path = path.clone();
                        async move { tokio::net::UnixStream::connect(path).await.map(hyper_util::rt::TokioIo::new) }
                    });
                    runtime.block_on(endpoint.connect_with_connector(connector))
                }
            };
            match connected {
                Ok(channel) => break channel,
                Err(e) if Instant::now() >= deadline => {
                    return Err(ClientError::Unreachable { address: address.into(), reason: e.to_string() });
                }
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        };
        let client = TissueScanClient::with_interceptor(channel, TokenInterceptor(token))
            .max_decoding_message_size(MAX_RESPONSE_BYTES)
            .max_encoding_message_size(MAX_REQUEST_BYTES);
        let mut this = EnvClient { runtime, client, stream: None, timeout: options.timeout, address: address.into() };
        if options.streaming {
            let (tx, rx) = tokio::sync::mpsc::channel(4);
            let mut client = this.client.clone();
            let opened = this.runtime.block_on(client.session(tokio_stream::wrappers::ReceiverStream::new(rx)));
            this.stream = Some(Stream { requests: tx, responses: opened.map_err(from_status)?.into_inner() });
        }
        Ok(this)
    }

    /// One request, over the stream if there is one, else as its unary RPC.
    fn call<R: Rpc>(&mut self, request: R) -> Result<R::Reply, ClientError> {
        let timeout = self.timeout;
        let EnvClient { runtime, client, stream, address, .. } = self;
        let gone = |what: &str| ClientError::Unreachable { address: address.clone(), reason: what.into() };
        // tonic reports a lost connection as a status (UNKNOWN "h2 protocol error", UNAVAILABLE);
        // the server itself never answers with those, so they become `Unreachable`, naming it.
        let failed = |s: tonic::Status| match s.code() {
            tonic::Code::Unknown | tonic::Code::Unavailable => gone(s.message()),
            _ => from_status(s),
        };
        runtime.block_on(async {
            let call = async {
                let Some(s) = stream else { return request.unary(client).await.map_err(failed) };
                let message = pb::SessionRequest { request: Some(request.wrap()) };
                s.requests.send(message).await.map_err(|_| gone("session stream closed"))?;
                let answer =
                    s.responses.message().await.map_err(failed)?.ok_or_else(|| gone("session stream ended"))?;
                match answer.response {
                    Some(Response::Error(e)) => {
                        Err(ClientError::Status { code: Code::from_i32(e.code), message: e.message })
                    }
                    Some(r) => {
                        R::unwrap(r).ok_or_else(|| ClientError::Protocol("the answer is to a different request".into()))
                    }
                    None => Err(ClientError::Protocol("empty session response".into())),
                }
            };
            tokio::time::timeout(timeout, call).await.map_err(|_| ClientError::Timeout(timeout))?
        })
    }

    /// Creates an environment with `config` (the server validates it).
    pub fn create_env(&mut self, config: &EnvConfig) -> Result<RemoteEnv, ClientError> {
        let r = self.call(pb::CreateEnvRequest { config: Some(convert::pb_config(config)) })?;
        let spec = r.spec.ok_or_else(|| ClientError::Protocol("no spec".into()))?;
        let (env_id, spec) = convert::spec(spec).map_err(protocol)?;
        Ok(RemoteEnv { env_id, spec })
    }

    /// Starts an episode (with this tissue instead of the configured one, if given): the
    /// observation, the info and the episode's seed.
    pub fn reset(
        &mut self,
        env_id: &str,
        seed: Option<u64>,
        tissue: Option<TissueChoice>,
    ) -> Result<(Observation, StepInfo, u64), ClientError> {
        let options = Some(convert::pb_reset_options(tissue));
        let r = self.call(pb::ResetRequest { env_id: env_id.into(), seed, options })?;
        let info = r.info.unwrap_or_default();
        Ok((convert::observation(r.observation).map_err(protocol)?, convert::step_info(&info), info.episode_seed))
    }

    /// One step towards `action` (metres).
    pub fn step(&mut self, env_id: &str, action: [f32; 3]) -> Result<StepResult, ClientError> {
        let action = Some(convert::f32_tensor(&[3], &action));
        let r = self.call(pb::StepRequest { env_id: env_id.into(), action })?;
        convert::step_result(r).map_err(protocol)
    }

    /// Creates a vector environment of `num_envs` environments with `config`.
    pub fn create_vector_env(&mut self, config: &EnvConfig, num_envs: usize) -> Result<RemoteVectorEnv, ClientError> {
        let request =
            pb::CreateVectorEnvRequest { config: Some(convert::pb_config(config)), num_envs: num_envs as u32 };
        let r = self.call(request)?;
        let spec = r.spec.ok_or_else(|| ClientError::Protocol("no spec".into()))?;
        let (env_id, spec) = convert::spec(spec).map_err(protocol)?;
        Ok(RemoteVectorEnv { env_id, spec, num_envs: r.num_envs as usize })
    }

    /// Resets every environment of `env` (environment `i` with `seeds[i]`; `None`: each its own
    /// unseeded stream): each observation, info and episode seed.
    pub fn vector_reset(
        &mut self,
        env: &RemoteVectorEnv,
        seeds: Option<&[u64]>,
        tissue: Option<TissueChoice>,
    ) -> Result<Vec<(Observation, StepInfo, u64)>, ClientError> {
        let request = pb::VectorResetRequest {
            env_id: env.env_id.clone(),
            seeds: seeds.map(<[u64]>::to_vec).unwrap_or_default(),
            options: Some(convert::pb_reset_options(tissue)),
        };
        convert::vector_reset(self.call(request)?, env.num_envs).map_err(protocol)
    }

    /// One step of every environment of `env` (`actions[i]` for environment `i`); an environment
    /// whose episode ended on the previous step is reset instead (with `reset_seeds[i]` if given).
    pub fn vector_step(
        &mut self,
        env: &RemoteVectorEnv,
        actions: &[[f32; 3]],
        reset_seeds: Option<&[u64]>,
    ) -> Result<Vec<VectorStep>, ClientError> {
        let values: Vec<f32> = actions.iter().flatten().copied().collect();
        let request = pb::VectorStepRequest {
            env_id: env.env_id.clone(),
            actions: Some(convert::f32_tensor(&[actions.len() as i64, 3], &values)),
            reset_seeds: reset_seeds.map(<[u64]>::to_vec).unwrap_or_default(),
        };
        convert::vector_steps(self.call(request)?, env.num_envs).map_err(protocol)
    }

    /// The scripted expert's next action; changes nothing (stepping with exactly it moves the
    /// expert along its plan).
    pub fn expert_action(&mut self, env_id: &str) -> Result<[f32; 3], ClientError> {
        let r = self.call(pb::ExpertActionRequest { env_id: env_id.into(), steps: 0 })?;
        convert::action3(r.action).map_err(protocol)
    }

    /// The expert's next `steps` targets if it took over now (a chunk label at the current
    /// state, whoever drove there); changes nothing. The first is [`EnvClient::expert_action`].
    pub fn expert_targets(&mut self, env_id: &str, steps: usize) -> Result<Vec<[f32; 3]>, ClientError> {
        let r = self
            .call(pb::ExpertActionRequest { env_id: env_id.into(), steps: u32::try_from(steps).unwrap_or(u32::MAX) })?;
        convert::targets(r.action, steps).map_err(protocol)
    }

    /// The overview image.
    pub fn render(&mut self, env_id: &str) -> Result<RgbImage, ClientError> {
        Ok(convert::image(self.call(pb::RenderRequest { env_id: env_id.into() })?.image))
    }

    /// The environment's spec.
    pub fn spec(&mut self, env_id: &str) -> Result<EnvSpec, ClientError> {
        let spec = self.call(pb::GetSpecRequest { env_id: env_id.into() })?;
        Ok(convert::spec(spec).map_err(protocol)?.1)
    }

    /// Closes the environment.
    pub fn close_env(&mut self, env_id: &str) -> Result<(), ClientError> {
        self.call(pb::CloseEnvRequest { env_id: env_id.into() }).map(|_| ())
    }

    /// The server's tissue models.
    pub fn list_tissues(&mut self) -> Result<Vec<TissueInfo>, ClientError> {
        let r = self.call(pb::ListTissuesRequest {})?;
        Ok(r.tissues.into_iter().map(|t| TissueInfo { name: t.name, triangles: t.triangles, size: t.size }).collect())
    }
}

/// A wire value that does not convert: the server broke the contract.
fn protocol(s: tonic::Status) -> ClientError {
    ClientError::Protocol(s.message().to_string())
}
