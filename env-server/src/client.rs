//! A Rust client of the service returning domain types: unary calls, or one streaming session
//! for the lowest per-step overhead. Blocking API (it owns a small runtime), so plain threads can
//! drive one environment each.

use crate::convert;
use std::path::PathBuf;
use std::time::Duration;
use tissue_scan_core::{Observation, StepInfo, StepResult};
use tissuescan_proto::v1 as pb;
use tissuescan_proto::v1::session_request::Request;
use tissuescan_proto::v1::session_response::Response;
use tissuescan_proto::v1::tissue_scan_client::TissueScanClient;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Status};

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
        ClientOptions { timeout: Duration::from_secs(30), connect_timeout: Duration::from_secs(10), token: None, tls_ca: None, tls_domain: None, streaming: false }
    }
}

type Inner = TissueScanClient<tonic::service::interceptor::InterceptedService<Channel, TokenInterceptor>>;

#[derive(Clone)]
struct TokenInterceptor(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for TokenInterceptor {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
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

/// A connection to a TissueScan server.
pub struct EnvClient {
    runtime: tokio::runtime::Runtime,
    client: Inner,
    stream: Option<Stream>,
    timeout: Duration,
}

impl EnvClient {
    /// Connects to `address` (`host:port`), retrying until `connect_timeout`.
    pub fn connect(address: &str, options: ClientOptions) -> Result<Self, Status> {
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| Status::internal(e.to_string()))?;
        let scheme = if options.tls_ca.is_some() { "https" } else { "http" };
        let mut endpoint = Endpoint::from_shared(format!("{scheme}://{address}"))
            .map_err(|e| Status::invalid_argument(format!("invalid `address` {address:?}: {e}")))?
            .timeout(options.timeout)
            .connect_timeout(options.connect_timeout)
            .tcp_nodelay(true)
            .initial_stream_window_size(crate::server::HTTP2_WINDOW)
            .initial_connection_window_size(crate::server::HTTP2_WINDOW)
            .max_frame_size(crate::server::HTTP2_MAX_FRAME);
        if let Some(ca) = &options.tls_ca {
            let pem = std::fs::read(ca).map_err(|e| Status::invalid_argument(format!("invalid `tls_ca` {}: {e}", ca.display())))?;
            let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)).domain_name(options.tls_domain.clone().unwrap_or("localhost".into()));
            endpoint = endpoint.tls_config(tls).map_err(|e| Status::invalid_argument(format!("invalid TLS settings: {e}")))?;
        }
        let deadline = std::time::Instant::now() + options.connect_timeout;
        let channel = loop {
            match runtime.block_on(endpoint.connect()) {
                Ok(channel) => break channel,
                Err(e) if std::time::Instant::now() >= deadline => {
                    return Err(Status::unavailable(format!("cannot reach the TissueScan server at {address}: {e}")));
                }
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        };
        let token = options
            .token
            .as_ref()
            .map(|t| format!("Bearer {t}").parse().map_err(|_| Status::invalid_argument("invalid `token`: not ASCII")))
            .transpose()?;
        let client = TissueScanClient::with_interceptor(channel, TokenInterceptor(token))
            .max_decoding_message_size(crate::server::MAX_RESPONSE_BYTES)
            .max_encoding_message_size(crate::server::MAX_REQUEST_BYTES);
        let mut this = EnvClient { runtime, client, stream: None, timeout: options.timeout };
        if options.streaming {
            let (tx, rx) = tokio::sync::mpsc::channel(4);
            let mut client = this.client.clone();
            let responses = this.runtime.block_on(client.session(tokio_stream::wrappers::ReceiverStream::new(rx)))?.into_inner();
            this.stream = Some(Stream { requests: tx, responses });
        }
        Ok(this)
    }

    /// One request, over the stream if there is one.
    fn call(&mut self, request: Request) -> Result<Response, Status> {
        let timeout = self.timeout;
        let EnvClient { runtime, client, stream, .. } = self;
        runtime.block_on(async {
            let call = async {
                match stream {
                    Some(s) => {
                        s.requests.send(pb::SessionRequest { request: Some(request) }).await.map_err(|_| Status::unavailable("session stream closed"))?;
                        let message = s.responses.message().await?.ok_or_else(|| Status::unavailable("session stream ended"))?;
                        match message.response {
                            Some(Response::Error(e)) => Err(Status::new(Code::from(e.code), e.message)),
                            Some(r) => Ok(r),
                            None => Err(Status::internal("empty session response")),
                        }
                    }
                    None => unary(client, request).await,
                }
            };
            tokio::time::timeout(timeout, call).await.map_err(|_| Status::deadline_exceeded("request timed out"))?
        })
    }

    /// Creates an environment.
    pub fn create_env(&mut self, config: pb::EnvConfig) -> Result<pb::EnvSpec, Status> {
        match self.call(Request::CreateEnv(pb::CreateEnvRequest { config: Some(config) }))? {
            Response::CreateEnv(r) => r.spec.ok_or_else(|| Status::internal("no spec")),
            _ => Err(mismatch()),
        }
    }

    /// Starts an episode: the observation, the info and the episode's seed.
    pub fn reset(&mut self, env_id: &str, seed: Option<u64>, tissue: Option<&str>) -> Result<(Observation, StepInfo, u64), Status> {
        let options = Some(pb::ResetOptions { tissue: tissue.unwrap_or_default().into() });
        match self.call(Request::Reset(pb::ResetRequest { env_id: env_id.into(), seed, options }))? {
            Response::Reset(r) => {
                let info = r.info.unwrap_or_default();
                Ok((convert::observation(r.observation)?, convert::step_info(&info), info.episode_seed))
            }
            _ => Err(mismatch()),
        }
    }

    /// One step towards `action` (metres).
    pub fn step(&mut self, env_id: &str, action: [f32; 3]) -> Result<StepResult, Status> {
        let action = Some(convert::f32_tensor(&[3], &action));
        match self.call(Request::Step(pb::StepRequest { env_id: env_id.into(), action }))? {
            Response::Step(r) => convert::step_result(r),
            _ => Err(mismatch()),
        }
    }

    /// The scripted expert's next action.
    pub fn expert_action(&mut self, env_id: &str) -> Result<[f32; 3], Status> {
        match self.call(Request::ExpertAction(pb::ExpertActionRequest { env_id: env_id.into() }))? {
            Response::ExpertAction(r) => {
                let values = convert::floats(&r.action.unwrap_or_default(), "action")?;
                values.try_into().map_err(|_| Status::internal("expert action is not 3 values"))
            }
            _ => Err(mismatch()),
        }
    }

    /// The overview image: RGB bytes, width, height.
    pub fn render(&mut self, env_id: &str) -> Result<(Vec<u8>, u32, u32), Status> {
        match self.call(Request::Render(pb::RenderRequest { env_id: env_id.into() }))? {
            Response::Render(r) => {
                let image = r.image.unwrap_or_default();
                let (h, w) = (*image.shape.first().unwrap_or(&0) as u32, *image.shape.get(1).unwrap_or(&0) as u32);
                Ok((image.data, w, h))
            }
            _ => Err(mismatch()),
        }
    }

    /// The environment's spec.
    pub fn spec(&mut self, env_id: &str) -> Result<pb::EnvSpec, Status> {
        match self.call(Request::GetSpec(pb::GetSpecRequest { env_id: env_id.into() }))? {
            Response::GetSpec(s) => Ok(s),
            _ => Err(mismatch()),
        }
    }

    /// Closes the environment.
    pub fn close_env(&mut self, env_id: &str) -> Result<(), Status> {
        match self.call(Request::CloseEnv(pb::CloseEnvRequest { env_id: env_id.into() }))? {
            Response::CloseEnv(_) => Ok(()),
            _ => Err(mismatch()),
        }
    }

    /// The server's tissue models.
    pub fn list_tissues(&mut self) -> Result<Vec<pb::Tissue>, Status> {
        match self.call(Request::ListTissues(pb::ListTissuesRequest {}))? {
            Response::ListTissues(r) => Ok(r.tissues),
            _ => Err(mismatch()),
        }
    }
}

fn mismatch() -> Status {
    Status::internal("the server answered a different request")
}

async fn unary(client: &mut Inner, request: Request) -> Result<Response, Status> {
    Ok(match request {
        Request::CreateEnv(r) => Response::CreateEnv(client.create_env(r).await?.into_inner()),
        Request::Reset(r) => Response::Reset(client.reset(r).await?.into_inner()),
        Request::Step(r) => Response::Step(client.step(r).await?.into_inner()),
        Request::ExpertAction(r) => Response::ExpertAction(client.expert_action(r).await?.into_inner()),
        Request::Render(r) => Response::Render(client.render(r).await?.into_inner()),
        Request::GetSpec(r) => Response::GetSpec(client.get_spec(r).await?.into_inner()),
        Request::CloseEnv(r) => Response::CloseEnv(client.close_env(r).await?.into_inner()),
        Request::ListTissues(r) => Response::ListTissues(client.list_tissues(r).await?.into_inner()),
    })
}
