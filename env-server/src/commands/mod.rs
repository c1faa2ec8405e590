//! One module per `tissue-scan` command: its arguments (`Args`) and what it does (`run`).

pub mod assets;
pub mod bench;
pub mod expert;
pub mod figures;
pub mod serve;
pub mod snapshot;

/// What every command returns.
pub type Result = std::result::Result<(), Box<dyn std::error::Error + Send + Sync>>;

/// Mesa's Vulkan loader probes Wayland and complains when `XDG_RUNTIME_DIR` is unset, as on a
/// headless server; give it a private directory so the logs stay clean. Call before any other
/// thread exists.
pub fn quiet_headless_vulkan() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        // SAFETY: getuid has no preconditions.
        let dir = std::env::temp_dir().join(format!("tissuescan-runtime-{}", unsafe { libc::getuid() }));
        if std::fs::create_dir_all(&dir).is_ok() {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
            // SAFETY: called first thing in main, before any other thread exists.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
        }
    }
}
