//! What the agent's integration tests share: one in-process server per test binary and
//! per-process temporary folders.

use std::path::PathBuf;
use std::sync::OnceLock;
use tissue_scan_server::server::{ServerConfig, serve};

/// One server for the whole test binary, on a thread of its own; its address.
pub fn server() -> &'static str {
    static ADDRESS: OnceLock<String> = OnceLock::new();
    ADDRESS.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let config = ServerConfig::loopback(16);
            tokio::runtime::Runtime::new()
                .unwrap()
                .block_on(serve(config, std::future::pending(), |a| tx.send(a.to_string()).unwrap()))
                .unwrap();
        });
        rx.recv().unwrap()
    })
}

/// A fresh, empty (not yet created) folder under the system's temporary directory.
pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mact-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}
