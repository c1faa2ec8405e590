//! The server's limits on sessions: idle sessions reclaimed, the session limit, and a crash
//! closing only its own session.

use crate::common::{client, code, config, log_lines_with, start, start_logging, wait_until};
use std::time::Duration;
use tissue_scan_client::Code;

#[test]
fn idle_sessions_are_reclaimed() {
    let dir = std::env::temp_dir().join(format!("tissue-scan-idle-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("server.log");
    let _ = std::fs::remove_file(&log);
    // Info logging: the reaper says when it closes sessions (any request to the session would
    // keep it alive, so the test watches the log instead of asking).
    let server = start_logging(&["--idle-timeout", "1"], "info", &log);
    let mut c = client(server.address());
    let env = c.create_env(&config("contour", "liver", 96)).unwrap().env_id;
    c.reset(&env, Some(1), None).unwrap();
    wait_until(Duration::from_secs(10), "the idle session was not reclaimed", || {
        log_lines_with(&log, "closed idle sessions") > 0
    });
    assert_eq!(code(c.reset(&env, Some(1), None)).0, Code::NotFound);
    drop(server);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn session_limit_and_crash_isolation() {
    let server = start(&["--max-sessions", "2", "--panic-on-seed", "13"]);
    let mut c = client(server.address());
    let a = c.create_env(&config("contour", "liver", 96)).unwrap().env_id;
    let b = c.create_env(&config("contour", "liver", 96)).unwrap().env_id;
    assert_eq!(code(c.create_env(&config("contour", "liver", 96))).0, Code::ResourceExhausted);
    // A panic inside session a's reset: a is closed, the server and b carry on.
    let (crash, message) = code(c.reset(&a, Some(13), None));
    assert_eq!(crash, Code::Internal, "{message}");
    assert_eq!(code(c.reset(&a, Some(1), None)).0, Code::NotFound);
    c.reset(&b, Some(1), None).unwrap();
    let x = c.expert_action(&b).unwrap();
    c.step(&b, x).unwrap();
    c.create_env(&config("contour", "liver", 96)).unwrap();
}
