//! `tissue-scan serve`: the gRPC server.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;
use tissue_scan_server::auth::Tokens;
use tissue_scan_server::logging::{LogFormat, LogLevel};
use tissue_scan_server::server::{ServerConfig, serve, termination_signal};
use tissue_scan_server::service::ServiceOptions;

#[derive(clap::Args)]
pub struct Args {
    /// Address to listen on: HOST:PORT (port 0: any free port; the bound address is printed), or
    /// unix:PATH for a Unix domain socket.
    #[arg(long, env = "TISSUE_SCAN_ADDR", default_value = "127.0.0.1:50051")]
    addr: tissue_scan_server::server::ListenAddress,
    /// Most environments open at once.
    #[arg(long, env = "TISSUE_SCAN_MAX_SESSIONS", default_value_t = 64)]
    max_sessions: usize,
    /// Close sessions unused for this many seconds.
    #[arg(long, env = "TISSUE_SCAN_IDLE_TIMEOUT", default_value_t = 600.0)]
    idle_timeout: f64,
    /// Async runtime threads (stepping runs on the blocking pool); default: one per core.
    #[arg(long, env = "TISSUE_SCAN_THREADS")]
    threads: Option<usize>,
    /// wgpu backend list (vulkan, gl, ...); default: $WGPU_BACKEND, else any.
    #[arg(long, env = "TISSUE_SCAN_BACKEND")]
    backend: Option<String>,
    /// error, warn, info or debug; default: $RUST_LOG (filter syntax), else info.
    #[arg(long, env = "TISSUE_SCAN_LOG", value_enum)]
    pub log_level: Option<LogLevel>,
    /// text, or json (one object per line, for log collectors).
    #[arg(long, env = "TISSUE_SCAN_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
    /// PEM certificate chain: serve TLS (with --tls-key).
    #[arg(long, env = "TISSUE_SCAN_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key for --tls-cert.
    #[arg(long, env = "TISSUE_SCAN_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Require `authorization: Bearer TOKEN` on every TissueScan call (one tenant, `default`).
    #[arg(long, env = "TISSUE_SCAN_TOKEN", hide_env_values = true, conflicts_with = "token_file")]
    token: Option<String>,
    /// Tenants: one `NAME TOKEN` per line (re-read on SIGHUP); each tenant sees only its own
    /// sessions.
    #[arg(long, env = "TISSUE_SCAN_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// Most sessions one tenant may have open at once (default: only --max-sessions).
    #[arg(long, env = "TISSUE_SCAN_MAX_SESSIONS_PER_TENANT")]
    max_sessions_per_tenant: Option<usize>,
    /// Serve a non-loopback address without TLS and a token (a network you trust).
    #[arg(long, env = "TISSUE_SCAN_INSECURE")]
    insecure: bool,
    /// Testing aid: a reset with this seed panics inside its session.
    #[arg(long, hide = true)]
    panic_on_seed: Option<u64>,
}

pub fn run(args: Args) -> super::Result {
    let Args {
        addr,
        max_sessions,
        idle_timeout,
        threads,
        backend,
        tls_cert,
        tls_key,
        token,
        token_file,
        max_sessions_per_tenant,
        insecure,
        panic_on_seed,
        ..
    } = args;
    let tokens = match (token, token_file) {
        (Some(token), _) => Tokens::single(&token),
        (None, Some(path)) => Tokens::from_file(&path)?,
        (None, None) => Tokens::none(),
    };
    let config = ServerConfig {
        address: addr,
        service: ServiceOptions {
            max_sessions,
            max_sessions_per_tenant,
            idle_timeout: Duration::from_secs_f64(idle_timeout.max(0.001)),
            panic_on_seed,
        },
        backend,
        tls: tls_cert.zip(tls_key),
        tokens: Arc::new(tokens),
        insecure,
    };
    let mut runtime = tokio::runtime::Builder::new_multi_thread();
    if let Some(n) = threads {
        runtime.worker_threads(n.max(1));
    }
    let runtime = runtime.max_blocking_threads(max_sessions.max(1) + 4).enable_all().build()?;
    let signal = {
        let _inside = runtime.enter();
        termination_signal()?
    };
    let served = runtime.block_on(serve(config, signal, |a| {
        // One machine-readable line on stdout, for launchers that asked for port 0.
        println!("listening on {a}");
    }));
    // Dropping the runtime would wait without end for any blocking task still running.
    runtime.shutdown_timeout(Duration::from_secs(1));
    served?;
    Ok(())
}
