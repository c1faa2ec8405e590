//! [`LocalServer`]: a `tissue-scan serve` child process on a free loopback port. The one place that
//! starts a server and reads the `listening on HOST:PORT` line it prints first on stdout.

use crate::error::ClientError;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

/// How to start a local server.
#[derive(Clone, Debug, Default)]
pub struct LocalServerOptions {
    /// The `tissue-scan` binary; `None`: `$TISSUE_SCAN_BIN`, else `tissue-scan` next to this
    /// program (or one folder up, for test binaries in `deps/`), else on `PATH`.
    pub binary: Option<PathBuf>,
    /// Where it listens (`--addr`); `None`: a free loopback port.
    pub address: Option<String>,
    /// Extra `serve` arguments (e.g. `["--max-sessions", "2"]`).
    pub args: Vec<String>,
    /// Log level of the server (`--log-level`); `None`: warn.
    pub log_level: Option<String>,
    /// Append the server's log (stderr) to this file instead of inheriting this process's.
    pub log_file: Option<PathBuf>,
    /// Have the kernel kill the server when the thread that started it exits (Linux), so that a
    /// server started for a process never outlives it, even when the process is killed.
    pub die_with_parent: bool,
}

/// A running `tissue-scan serve`, killed when dropped.
pub struct LocalServer {
    child: Child,
    address: String,
}

impl LocalServer {
    /// Starts one with the default options (warn logging, binary found as documented).
    pub fn start() -> Result<Self, ClientError> {
        Self::start_with(LocalServerOptions::default())
    }

    /// Starts one with `options` and waits until it listens.
    pub fn start_with(options: LocalServerOptions) -> Result<Self, ClientError> {
        let binary = options.binary.clone().unwrap_or_else(default_binary);
        let launch = |reason: String| ClientError::Launch { binary: binary.display().to_string(), reason };
        let mut command = Command::new(&binary);
        command
            .args(["serve", "--addr", options.address.as_deref().unwrap_or("127.0.0.1:0")])
            .args(["--log-level", options.log_level.as_deref().unwrap_or("warn")])
            .args(&options.args)
            .stdout(Stdio::piped())
            .stdin(Stdio::null());
        if let Some(path) = &options.log_file {
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .map_err(|e| launch(format!("log file {}: {e}", path.display())))?;
            command.stderr(file);
        }
        if options.die_with_parent {
            die_with_parent(&mut command);
        }
        let mut child = command.spawn().map_err(|e| launch(e.to_string()))?;
        let mut line = String::new();
        let read = child.stdout.take().map(|out| BufReader::new(out).read_line(&mut line));
        let address = match (read, line.trim().strip_prefix("listening on ")) {
            (Some(Ok(_)), Some(address)) => address.to_string(),
            (read, _) => {
                let _ = child.kill();
                let _ = child.wait();
                let said = match read {
                    Some(Err(e)) => e.to_string(),
                    _ => format!("serve said {line:?}"),
                };
                return Err(launch(said));
            }
        };
        Ok(LocalServer { child, address })
    }

    /// Its address, `127.0.0.1:PORT` (or the `unix:PATH` it was given).
    pub fn address(&self) -> &str {
        &self.address
    }

    /// Its process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits for the process to exit (after a signal), up to `timeout`; `Some(status)` if it did.
    pub fn wait_exit(&mut self, timeout: std::time::Duration) -> Result<Option<std::process::ExitStatus>, ClientError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => return Ok(Some(status)),
                Ok(None) if std::time::Instant::now() >= deadline => return Ok(None),
                Ok(None) => std::thread::sleep(std::time::Duration::from_millis(50)),
                Err(e) => return Err(ClientError::Launch { binary: "server".into(), reason: e.to_string() }),
            }
        }
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `$TISSUE_SCAN_BIN`, else `tissue-scan` beside the current executable or one folder up, else
/// the name alone (looked up on `PATH`).
fn default_binary() -> PathBuf {
    if let Some(bin) = std::env::var_os("TISSUE_SCAN_BIN") {
        return PathBuf::from(bin);
    }
    let exe = std::env::current_exe().ok();
    let dirs = exe.iter().flat_map(|p| p.ancestors().skip(1).take(2));
    dirs.map(|d| d.join("tissue-scan")).find(|p| p.is_file()).unwrap_or_else(|| PathBuf::from("tissue-scan"))
}

#[cfg(target_os = "linux")]
fn die_with_parent(command: &mut Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: prctl is async-signal-safe and touches only the child.
    unsafe {
        command.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_parent(_command: &mut Command) {}
