//! What the tests share: starting the binary under test, clients, configurations, error codes,
//! raw requests, polling with a deadline, and reading the server's memory and log.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};
use tissue_scan_client::{ClientError, ClientOptions, Code, EnvClient, LocalServer, LocalServerOptions};
use tissue_scan_core::EnvConfig;
use tissuescan_proto::v1 as pb;

/// The options [`start`] starts the binary under test with, given extra `serve` flags.
fn options(extra: &[&str]) -> LocalServerOptions {
    LocalServerOptions {
        binary: Some(env!("CARGO_BIN_EXE_tissue-scan").into()),
        args: extra.iter().map(|a| a.to_string()).collect(),
        log_level: None,
        die_with_parent: true,
        ..LocalServerOptions::default()
    }
}

/// Starts the binary under test with extra `serve` flags. The kernel stops it if the thread
/// that started it ends (the shared server below lives on a thread that never does).
pub fn start(extra: &[&str]) -> LocalServer {
    LocalServer::start_with(options(extra)).expect("start tissue-scan serve")
}

/// Like [`start`], logging at `level` to `log_file` (appended) instead of this process's stderr.
pub fn start_logging(extra: &[&str], level: &str, log_file: &Path) -> LocalServer {
    LocalServer::start_with(LocalServerOptions {
        log_level: Some(level.into()),
        log_file: Some(log_file.into()),
        ..options(extra)
    })
    .expect("start tissue-scan serve")
}

pub fn client(address: &str) -> EnvClient {
    EnvClient::connect(address, ClientOptions::default()).unwrap()
}

pub fn streaming_client(address: &str) -> EnvClient {
    EnvClient::connect(address, ClientOptions { streaming: true, ..ClientOptions::default() }).unwrap()
}

/// Resident memory of a process, KiB.
pub fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status.lines().find_map(|l| l.strip_prefix("VmRSS:")).unwrap().trim().trim_end_matches(" kB").parse().unwrap()
}

/// The address of one server for the tests that need no special flags. It is started from a
/// thread that never ends, because the kernel's parent-death signal follows the thread that
/// spawned the child.
pub fn shared() -> &'static str {
    static ADDRESS: OnceLock<String> = OnceLock::new();
    ADDRESS.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let server = start(&[]);
            tx.send(server.address().to_string()).unwrap();
            loop {
                std::thread::park();
            }
        });
        rx.recv().unwrap()
    })
}

pub fn config(task: &str, tissue: &str, size: u32) -> EnvConfig {
    EnvConfig { task: task.parse().unwrap(), tissue: tissue.parse().unwrap(), image_size: size, ..EnvConfig::default() }
}

pub fn code<T: std::fmt::Debug>(r: Result<T, ClientError>) -> (Code, String) {
    let e = r.expect_err("expected an error");
    (e.code(), e.message())
}

/// A raw tonic client, for requests the typed client cannot express (unknown names, malformed
/// tensors, oversized messages).
pub fn raw<T>(f: impl AsyncFnOnce(&mut pb::tissue_scan_client::TissueScanClient<tonic::transport::Channel>) -> T) -> T {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let mut raw = pb::tissue_scan_client::TissueScanClient::connect(format!("http://{}", shared())).await.unwrap();
        f(&mut raw).await
    })
}

pub fn certs() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/compliance/certs")
}

/// Checks `done` every 50 ms until it holds; fails with `failure` once `timeout` has passed.
pub fn wait_until(timeout: Duration, failure: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !done() {
        assert!(Instant::now() < deadline, "{failure} (waited {timeout:?})");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// How many lines of the log file at `path` contain `needle` (none while it does not exist).
pub fn log_lines_with(path: &Path, needle: &str) -> usize {
    std::fs::read_to_string(path).unwrap_or_default().lines().filter(|l| l.contains(needle)).count()
}
