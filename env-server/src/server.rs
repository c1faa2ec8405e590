//! Running the service: TCP (optionally TLS) on an address, bearer-token check, message size
//! limits, health and reflection, idle-session reaping and graceful shutdown.

use crate::service::{ServiceOptions, Sessions, TissueScanService};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tissue_scan_core::{GpuContext, TissueLibrary};
use tissuescan_proto::limits::{HTTP2_MAX_FRAME, HTTP2_WINDOW, MAX_REQUEST_BYTES, MAX_RESPONSE_BYTES};
use tissuescan_proto::v1::tissue_scan_server::TissueScanServer;
use tonic::transport::server::TcpIncoming;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Status};
use tracing::{info, warn};

/// How long a shutdown waits for open connections to finish.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(3);

/// Everything `tissue-scan serve` configures.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// Address to listen on; port 0 picks a free one (the bound address is reported).
    pub address: SocketAddr,
    /// Limits of the session table.
    pub service: ServiceOptions,
    /// wgpu backend list, or `None` for `$WGPU_BACKEND` / any.
    pub backend: Option<String>,
    /// PEM certificate chain and private key: serve TLS.
    pub tls: Option<(PathBuf, PathBuf)>,
    /// Required bearer token (`authorization: Bearer TOKEN`) for the TissueScan service.
    pub token: Option<String>,
}

impl ServerConfig {
    /// A plaintext server on a free loopback port with room for `max_sessions` sessions, never
    /// reaping them: what tests and tools run in-process.
    pub fn loopback(max_sessions: usize) -> Self {
        ServerConfig {
            address: SocketAddr::from(([127, 0, 0, 1], 0)),
            service: ServiceOptions { max_sessions, idle_timeout: Duration::from_secs(24 * 3600), panic_on_seed: None },
            backend: None,
            tls: None,
            token: None,
        }
    }
}

/// Serves until `shutdown` resolves, then drains in-flight requests for at most
/// [`SHUTDOWN_GRACE`] (clients may keep idle connections open). Calls `on_bound` with the bound
/// address before accepting connections.
pub async fn serve(
    config: ServerConfig,
    shutdown: impl std::future::Future<Output = ()> + Send,
    on_bound: impl FnOnce(SocketAddr),
) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    let library = Arc::new(TissueLibrary::load_default()?);
    let gpus = GpuContext::per_core(&library, config.backend.as_deref())?;
    let adapter = gpus[0].adapter();
    info!(adapter = %adapter.name, backend = ?adapter.backend, devices = gpus.len(), "renderer ready");
    let sessions = Sessions::new(library, gpus, config.service.clone());

    let token = config.token.clone().map(|t| format!("Bearer {t}"));
    let check_token = move |request: Request<()>| -> Result<Request<()>, Status> {
        match &token {
            None => Ok(request),
            Some(expected) => match request.metadata().get("authorization") {
                Some(v) if constant_time_eq(v.as_bytes(), expected.as_bytes()) => Ok(request),
                Some(_) => Err(Status::unauthenticated("wrong bearer token")),
                None => Err(Status::unauthenticated("missing `authorization: Bearer <token>` metadata")),
            },
        }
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

    let reaper = {
        let sessions = sessions.clone();
        let period = (config.service.idle_timeout / 4).clamp(Duration::from_millis(100), Duration::from_secs(10));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(period);
            loop {
                tick.tick().await;
                let closed = sessions.reap_idle();
                if closed > 0 {
                    info!(closed, "closed idle sessions");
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
    let listener = tokio::net::TcpListener::bind(config.address).await?;
    let bound = listener.local_addr()?;
    info!(address = %bound, tls = config.tls.is_some(), "listening");
    on_bound(bound);
    let stopping = Arc::new(tokio::sync::Notify::new());
    let signal = {
        let stopping = stopping.clone();
        async move {
            shutdown.await;
            stopping.notify_waiters();
        }
    };
    let serving = builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(service)
        .serve_with_incoming_shutdown(TcpIncoming::from(listener).with_nodelay(Some(true)), signal);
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
    info!("shut down");
    Ok(result?)
}

/// Compares two byte strings in time that depends only on their lengths, not on where they
/// first differ (a token check must not tell an attacker how much of a guess was right).
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        diff |= usize::from(a.get(i).copied().unwrap_or(0) ^ b.get(i).copied().unwrap_or(0xff));
    }
    std::hint::black_box(diff) == 0
}

/// Resolves on SIGINT or SIGTERM.
pub async fn termination_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).expect("SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
}

#[cfg(test)]
mod tests {
    use super::constant_time_eq;

    #[test]
    fn token_comparison_is_exact() {
        assert!(constant_time_eq(b"Bearer s3cret", b"Bearer s3cret"));
        assert!(!constant_time_eq(b"Bearer s3cret", b"Bearer s3creT"));
        assert!(!constant_time_eq(b"Bearer s3cret", b"Bearer s3cret!"));
        assert!(!constant_time_eq(b"", b"x") && constant_time_eq(b"", b""));
        // A prefix padded with what the missing bytes are compared against still differs.
        assert!(!constant_time_eq(b"ab", &[b'a', b'b', 0xff]));
    }
}
