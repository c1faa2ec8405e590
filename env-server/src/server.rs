//! Running the service: TCP (optionally TLS) on an address or a Unix domain socket, bearer-token
//! check, message size limits, health and reflection, idle-session reaping and graceful shutdown.

use crate::auth::Tokens;
use crate::service::{ServiceOptions, Sessions, TissueScanService};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tissue_scan_core::{GpuContext, TissueLibrary};
use tissuescan_proto::limits::{HTTP2_MAX_FRAME, HTTP2_WINDOW, MAX_REQUEST_BYTES, MAX_RESPONSE_BYTES};
use tissuescan_proto::v1::tissue_scan_server::TissueScanServer;
use tokio_stream::wrappers::UnixListenerStream;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Status};
use tracing::{info, warn};

/// Where a server listens: `HOST:PORT`, or `unix:PATH` (a Unix domain socket: local clients
/// only, no TCP stack on the way; what the Python package's embedded server uses).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ListenAddress {
    /// A TCP address; port 0 picks a free one.
    Tcp(SocketAddr),
    /// A socket file (created; refused if something exists there).
    Unix(PathBuf),
}

impl std::str::FromStr for ListenAddress {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.strip_prefix("unix:") {
            Some("") => Err("unix: needs a socket path (unix:/path/to/socket)".into()),
            Some(path) => Ok(ListenAddress::Unix(path.into())),
            None => s.parse().map(ListenAddress::Tcp).map_err(|e| format!("{s:?} is not HOST:PORT or unix:PATH: {e}")),
        }
    }
}

impl std::fmt::Display for ListenAddress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ListenAddress::Tcp(a) => write!(f, "{a}"),
            ListenAddress::Unix(p) => write!(f, "unix:{}", p.display()),
        }
    }
}

impl ListenAddress {
    /// Only this machine can connect (loopback TCP or a socket file).
    pub fn is_local(&self) -> bool {
        match self {
            ListenAddress::Tcp(a) => a.ip().is_loopback(),
            ListenAddress::Unix(_) => true,
        }
    }
}

/// How long a shutdown waits for open connections to finish.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(3);

/// Everything `tissue-scan serve` configures.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// Address to listen on; TCP port 0 picks a free one (the bound address is reported).
    pub address: ListenAddress,
    /// Limits of the session table.
    pub service: ServiceOptions,
    /// wgpu backend list, or `None` for `$WGPU_BACKEND` / any.
    pub backend: Option<String>,
    /// PEM certificate chain and private key: serve TLS.
    pub tls: Option<(PathBuf, PathBuf)>,
    /// Bearer tokens and their tenants (`--token`, `--token-file`); none: no authentication.
    pub tokens: Arc<Tokens>,
    /// Allow a non-loopback address without TLS and tokens.
    pub insecure: bool,
}

impl ServerConfig {
    /// A plaintext server on a free loopback port with room for `max_sessions` sessions, never
    /// reaping them: what tests and tools run in-process.
    pub fn loopback(max_sessions: usize) -> Self {
        ServerConfig {
            address: ListenAddress::Tcp(SocketAddr::from(([127, 0, 0, 1], 0))),
            service: ServiceOptions {
                max_sessions,
                max_sessions_per_tenant: None,
                idle_timeout: Duration::from_secs(24 * 3600),
                panic_on_seed: None,
            },
            backend: None,
            tls: None,
            tokens: Arc::new(Tokens::none()),
            insecure: false,
        }
    }
}

/// Serves until `shutdown` resolves, then drains in-flight requests for at most
/// [`SHUTDOWN_GRACE`] (clients may keep idle connections open). Calls `on_bound` with the bound
/// address before accepting connections.
pub async fn serve(
    config: ServerConfig,
    shutdown: impl std::future::Future<Output = ()> + Send,
    on_bound: impl FnOnce(&ListenAddress),
) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    if !config.address.is_local() && (config.tls.is_none() || config.tokens.is_empty()) && !config.insecure {
        return Err(format!(
            "refusing to serve {} without TLS and a token: anyone who can reach it could run and read every \
             session. Give --tls-cert/--tls-key and --token or --token-file, bind a loopback address, or pass \
             --insecure on a network you trust",
            config.address
        )
        .into());
    }
    let library = Arc::new(TissueLibrary::load_default()?);
    let gpus = GpuContext::per_core(&library, config.backend.as_deref())?;
    let adapter = gpus[0].adapter();
    info!(adapter = %adapter.name, backend = ?adapter.backend, devices = gpus.len(), "renderer ready");
    let sessions = Sessions::new(library, gpus, config.service.clone());

    let tokens = config.tokens.clone();
    let check_token = move |mut request: Request<()>| -> Result<Request<()>, Status> {
        let tenant = tokens.check(request.metadata().get("authorization").map(|v| v.as_bytes()))?;
        request.extensions_mut().insert(tenant);
        Ok(request)
    };
    let service = TissueScanServer::new(TissueScanService::new(sessions.clone()))
        .max_decoding_message_size(MAX_REQUEST_BYTES)
        .max_encoding_message_size(MAX_RESPONSE_BYTES);
    let service = tonic::service::interceptor::InterceptedService::new(service, check_token);

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<TissueScanServer<TissueScanService>>().await;
    // Reflection in both versions: grpcio's Python client, older grpcurl and GUI clients speak
    // only v1alpha.
    let reflection_builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(tissuescan_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection = reflection_builder().build_v1()?;
    let reflection_v1alpha = reflection_builder().build_v1alpha()?;

    if config.tokens.has_file() {
        let tokens = config.tokens.clone();
        let mut hangup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())?;
        tokio::spawn(async move {
            while hangup.recv().await.is_some() {
                match tokens.reload() {
                    Ok(tenants) => info!(tenants, "token file reloaded"),
                    Err(e) => warn!(error = %e, "token file not reloaded; the tenants loaded before stay"),
                }
            }
        });
    }
    let reaper = {
        let sessions = sessions.clone();
        let period = (config.service.idle_timeout / 4).clamp(Duration::from_millis(100), Duration::from_secs(10));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(period);
            loop {
                tick.tick().await;
                for (tenant, closed) in sessions.reap_idle() {
                    info!(%tenant, closed, "closed idle sessions");
                }
            }
        })
    };

    // Wide HTTP/2 windows and frames (see `limits`): an observation is ~0.4 MB at 240 px.
    let mut builder = Server::builder()
        .initial_stream_window_size(HTTP2_WINDOW)
        .initial_connection_window_size(HTTP2_WINDOW)
        .max_frame_size(HTTP2_MAX_FRAME)
        .tcp_nodelay(true);
    if let Some((cert, key)) = &config.tls {
        let identity = Identity::from_pem(std::fs::read(cert)?, std::fs::read(key)?);
        builder = builder.tls_config(ServerTlsConfig::new().identity(identity))?;
    }
    let listener = match &config.address {
        ListenAddress::Tcp(address) => Listener::Tcp(tokio::net::TcpListener::bind(address).await?),
        ListenAddress::Unix(path) => Listener::Unix(
            tokio::net::UnixListener::bind(path).map_err(|e| format!("cannot listen on {}: {e}", config.address))?,
        ),
    };
    let bound = match &listener {
        Listener::Tcp(l) => ListenAddress::Tcp(l.local_addr()?),
        Listener::Unix(_) => config.address.clone(),
    };
    info!(address = %bound, tls = config.tls.is_some(), "listening");
    on_bound(&bound);
    let stopping = Arc::new(tokio::sync::Notify::new());
    let signal = {
        let stopping = stopping.clone();
        async move {
            shutdown.await;
            info!(grace = ?SHUTDOWN_GRACE, "stopping: draining open connections");
            stopping.notify_waiters();
        }
    };
    let router = builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(service);
    let serving: std::pin::Pin<Box<dyn Future<Output = Result<(), tonic::transport::Error>> + Send>> = match listener {
        Listener::Tcp(l) => {
            Box::pin(router.serve_with_incoming_shutdown(TcpIncoming::from(l).with_nodelay(Some(true)), signal))
        }
        Listener::Unix(l) => Box::pin(router.serve_with_incoming_shutdown(UnixListenerStream::new(l), signal)),
    };
    let grace = async {
        stopping.notified().await;
        tokio::time::sleep(SHUTDOWN_GRACE).await;
    };
    let result = tokio::select! {
        r = serving => r,
        _ = grace => {
            warn!("connections still open after the grace period; stopping anyway");
            Ok(())
        }
    };
    reaper.abort();
    if let ListenAddress::Unix(path) = &bound {
        let _ = std::fs::remove_file(path);
    }
    info!("shut down");
    Ok(result?)
}

enum Listener {
    Tcp(tokio::net::TcpListener),
    Unix(tokio::net::UnixListener),
}

/// Resolves on SIGINT or SIGTERM. The handlers are installed at the call, not at the first poll:
/// a signal that arrives between binding and serving must not kill the process the default way.
/// Call it inside the runtime.
pub fn termination_signal() -> std::io::Result<impl Future<Output = ()>> {
    use tokio::signal::unix::{SignalKind, signal};
    let (mut interrupt, mut term) = (signal(SignalKind::interrupt())?, signal(SignalKind::terminate())?);
    Ok(async move {
        tokio::select! {
            _ = interrupt.recv() => {}
            _ = term.recv() => {}
        }
    })
}
