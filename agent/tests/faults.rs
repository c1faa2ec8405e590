//! Faults a shared deployment meets, injected into real processes: clients killed mid-stream,
//! a server killed mid-collection, a disk that fills up under `mact collect`.

use mact::demos::dataset::Dataset;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tissue_scan_client::{ClientOptions, Code, EnvClient, LocalServer, LocalServerOptions};
use tissue_scan_core::EnvConfig;
mod common;

use common::temp_dir;

fn collect(address: &str, out: &Path, episodes: usize) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_mact"));
    command
        .args(["collect", "--task", "contour", "--image-size", "32", "--max-episode-steps", "20", "--sessions", "2"])
        .args(["--episodes", &episodes.to_string(), "--servers", address, "--out"])
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    command
}

fn wait_for(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn finished_episodes(dir: &Path) -> usize {
    Dataset::open(dir).map_or(0, |d| d.episodes().len())
}

fn small_env() -> EnvConfig {
    EnvConfig { task: "contour".parse().unwrap(), image_size: 32, ..EnvConfig::default() }
}

#[test]
fn clients_killed_mid_stream_leave_no_session_behind() {
    let server = LocalServer::start_with(LocalServerOptions {
        args: vec!["--max-sessions".into(), "4".into()],
        ..LocalServerOptions::default()
    })
    .unwrap();
    let root = temp_dir("faults-kill-clients");
    // Two collectors of two streaming sessions each fill the server.
    let mut clients: Vec<Child> =
        (0..2).map(|i| collect(server.address(), &root.join(format!("c{i}")), 1000).spawn().unwrap()).collect();
    wait_for("both collectors to record", Duration::from_secs(60), || {
        (0..2).all(|i| finished_episodes(&root.join(format!("c{i}"))) >= 1)
    });
    let mut probe = EnvClient::connect(server.address(), ClientOptions::default()).unwrap();
    let full = probe.create_env(&small_env());
    assert_eq!(full.err().map(|e| e.code()), Some(Code::ResourceExhausted), "the collectors hold all 4 sessions");
    for c in &mut clients {
        c.kill().unwrap();
        c.wait().unwrap();
    }
    // Every session of the killed streams is reclaimed: the server has room for 4 again.
    let mut ids = Vec::new();
    wait_for("the sessions to be reclaimed", Duration::from_secs(10), || {
        while ids.len() < 4 {
            match probe.create_env(&small_env()) {
                Ok(env) => ids.push(env.env_id),
                Err(_) => return false,
            }
        }
        true
    });
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn a_server_killed_mid_collection_keeps_every_finished_episode() {
    let mut server = LocalServer::start().unwrap();
    let address = server.address().to_string();
    let dir = temp_dir("faults-kill-server").join("demo");
    let mut collector = collect(&address, &dir, 40).spawn().unwrap();
    wait_for("two episodes", Duration::from_secs(60), || finished_episodes(&dir) >= 2);
    unsafe { libc::kill(server.pid() as i32, libc::SIGKILL) };
    let _ = server.wait_exit(Duration::from_secs(5));
    let status = collector.wait().unwrap();
    let mut stderr = String::new();
    std::io::Read::read_to_string(collector.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(!status.success() && stderr.contains(&address), "the error names the server: {stderr}");
    let kept = finished_episodes(&dir);
    assert!((2..40).contains(&kept), "{kept} finished episodes kept");
    // The client alone says the same: a clear error naming the address.
    let err = EnvClient::connect(
        &address,
        ClientOptions { connect_timeout: Duration::from_millis(300), ..ClientOptions::default() },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains(&address), "{err}");
    // Resuming against a new server completes the dataset, keeping what was there.
    let fresh = LocalServer::start().unwrap();
    let out = collect(fresh.address(), &dir, 40).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(finished_episodes(&dir), 40);
    std::fs::remove_dir_all(dir.parent().unwrap()).unwrap();
}

/// Needs root for a tmpfs of a fixed size. As root (CI runs as root) a failed mount fails the
/// test; as another user it prints that it was skipped and how to run it.
#[test]
fn a_disk_that_fills_up_under_collect_is_a_clear_error_and_resuming_completes() {
    let mount = temp_dir("faults-tmpfs");
    std::fs::create_dir_all(&mount).unwrap();
    let run = |args: &[&str]| Command::new(args[0]).args(&args[1..]).output().is_ok_and(|o| o.status.success());
    let m = mount.to_str().unwrap();
    if !run(&["mount", "-t", "tmpfs", "-o", "size=320k", "tmpfs", m]) {
        let root = Command::new("id").arg("-u").output().is_ok_and(|o| o.stdout.trim_ascii() == b"0");
        assert!(!root, "running as root, yet `mount -t tmpfs` failed: the disk-full test cannot run");
        eprintln!("SKIPPED a_disk_that_fills_up_under_collect: mounting a tmpfs needs root (run the tests as root)");
        return;
    }
    let server = LocalServer::start().unwrap();
    let dir = mount.join("demo");
    let out = collect(server.address(), &dir, 60).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let kept = finished_episodes(&dir);
    let remounted = run(&["mount", "-o", "remount,size=16m", m]);
    assert!(!out.status.success(), "collect reported success on a full disk");
    assert!(stderr.contains("No space left") || stderr.contains("space"), "a clear error: {stderr}");
    assert!(kept < 60, "{kept} episodes");
    let _ = Dataset::open(&dir).expect("the dataset stays valid after the disk filled up");
    assert!(remounted, "remount with more space");
    let out = collect(server.address(), &dir, 60).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(finished_episodes(&dir), 60);
    println!("disk full after {kept} of 60 episodes; resumed to 60");
    let _ = run(&["umount", m]);
}
