//! Who may talk to the server: TLS with a bearer token, tenants (isolation, quotas, the token
//! file's reload on SIGHUP, the tenant in the log), and the rule for binding beyond loopback.

use crate::common::{certs, client, code, config, log_lines_with, start, start_logging, wait_until};
use std::time::Duration;
use tissue_scan_client::{ClientOptions, Code, EnvClient, LocalServer, LocalServerOptions};

#[test]
fn tls_with_a_bearer_token() {
    let (cert, key) = (certs().join("server.crt"), certs().join("server.key"));
    let server =
        start(&["--tls-cert", cert.to_str().unwrap(), "--tls-key", key.to_str().unwrap(), "--token", "s3cret"]);
    let tls = |token: Option<&str>| ClientOptions {
        tls_ca: Some(certs().join("ca.crt")),
        token: token.map(String::from),
        ..ClientOptions::default()
    };
    let mut good = EnvClient::connect(server.address(), tls(Some("s3cret"))).unwrap();
    let env = good.create_env(&config("contour", "liver", 96)).unwrap().env_id;
    good.reset(&env, Some(1), None).unwrap();
    for token in [None, Some("wrong")] {
        let mut c = EnvClient::connect(server.address(), tls(token)).unwrap();
        assert_eq!(code(c.list_tissues()).0, Code::Unauthenticated, "token {token:?}");
    }
    // Plain text cannot talk to the TLS port.
    let plain = EnvClient::connect(
        server.address(),
        ClientOptions { connect_timeout: Duration::from_secs(2), ..ClientOptions::default() },
    );
    assert!(plain.and_then(|mut c| c.list_tissues()).is_err());
}

#[test]
fn tenants_see_only_their_own_sessions_and_keep_to_their_quota() {
    let dir = std::env::temp_dir().join(format!("tissue-scan-tenants-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("tokens");
    std::fs::write(&file, "# name token\nalice alice-token-1\nbob bob-token-22\n").unwrap();
    let log = dir.join("server.log");
    let args = ["--token-file", file.to_str().unwrap(), "--max-sessions-per-tenant", "2"];
    let mut server = start_logging(&args, "warn", &log);
    let as_tenant = |token: &str| {
        EnvClient::connect(server.address(), ClientOptions { token: Some(token.into()), ..ClientOptions::default() })
            .unwrap()
    };
    let (mut alice, mut bob) = (as_tenant("alice-token-1"), as_tenant("bob-token-22"));
    let env = alice.create_env(&config("contour", "liver", 32)).unwrap().env_id;
    alice.reset(&env, Some(1), None).unwrap();
    // To bob, alice's session does not exist: the same answer as for an id nobody has.
    let theirs = code(bob.step(&env, [0.0, 0.0, 0.1]));
    let nobodys = code(bob.step("env-9-00", [0.0, 0.0, 0.1]));
    assert_eq!((theirs.0, nobodys.0), (Code::NotFound, Code::NotFound));
    assert_eq!(theirs.1.replace(&env, "ID"), nobodys.1.replace("env-9-00", "ID"));
    assert_eq!(code(bob.spec(&env)).0, Code::NotFound);
    assert_eq!(code(bob.close_env(&env)).0, Code::NotFound);
    alice.step(&env, [0.0, 0.0, 0.1]).unwrap();
    // Ids: the counter, then 128 random bits.
    let hex = env.rsplit('-').next().unwrap();
    assert!(hex.len() == 32 && hex.chars().all(|c| c.is_ascii_hexdigit()), "{env}");
    // Quota: two sessions per tenant; bob's quota is his own.
    alice.create_env(&config("contour", "liver", 32)).unwrap();
    let (c, message) = code(alice.create_env(&config("contour", "liver", 32)));
    assert!(c == Code::ResourceExhausted && message.contains("alice"), "{c:?} {message}");
    bob.create_env(&config("contour", "liver", 32)).unwrap();
    // SIGHUP re-reads the file: bob is gone, carol is in; alice's sessions stay hers.
    std::fs::write(&file, "alice alice-token-1\ncarol carol-token-333\n").unwrap();
    unsafe { libc::kill(server.pid() as i32, libc::SIGHUP) };
    // The reload is asynchronous: bob may still be let in for a moment after the signal.
    wait_until(Duration::from_secs(10), "the token file was not reloaded", || {
        as_tenant("bob-token-22").list_tissues().err().map(|e| e.code()) == Some(Code::Unauthenticated)
    });
    as_tenant("carol-token-333").list_tissues().unwrap();
    alice.step(&env, [0.0, 0.0, 0.1]).unwrap();
    // A broken file keeps the tenants loaded before: once the server has said it did not
    // reload (server.rs warns so), alice and carol are still in and bob still out.
    let not_reloaded = "token file not reloaded";
    let warned_before = log_lines_with(&log, not_reloaded);
    std::fs::write(&file, "just-a-name\n").unwrap();
    unsafe { libc::kill(server.pid() as i32, libc::SIGHUP) };
    wait_until(Duration::from_secs(10), "the broken token file's reload failure was not logged", || {
        log_lines_with(&log, not_reloaded) > warned_before
    });
    alice.step(&env, [0.0, 0.0, 0.1]).unwrap();
    as_tenant("carol-token-333").list_tissues().unwrap();
    assert_eq!(code(as_tenant("bob-token-22").list_tissues()).0, Code::Unauthenticated);
    drop(server.wait_exit(Duration::ZERO));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn the_tenant_is_in_the_session_log_lines() {
    let dir = std::env::temp_dir().join(format!("tissue-scan-tenant-logs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("tokens");
    std::fs::write(&file, "alice alice-token-1\n").unwrap();
    let log_file = dir.join("server.log");
    let mut server = start_logging(&["--token-file", file.to_str().unwrap()], "debug", &log_file);
    let mut alice = EnvClient::connect(
        server.address(),
        ClientOptions { token: Some("alice-token-1".into()), ..ClientOptions::default() },
    )
    .unwrap();
    let env = alice.create_env(&config("contour", "liver", 32)).unwrap().env_id;
    alice.close_env(&env).unwrap();
    drop(alice);
    unsafe { libc::kill(server.pid() as i32, libc::SIGTERM) };
    server.wait_exit(Duration::from_secs(10)).unwrap();
    let log = std::fs::read_to_string(&log_file).unwrap();
    let lines: Vec<&str> = log.lines().filter(|l| l.contains(&env)).collect();
    assert!(lines.len() >= 2, "created and closed: {log}");
    assert!(lines.iter().all(|l| l.contains("tenant") && l.contains("alice")), "{lines:?}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn binding_beyond_loopback_needs_tls_and_a_token_or_insecure() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tissue-scan"))
        .args(["serve", "--addr", "0.0.0.0:0", "--log-level", "warn"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--insecure") && err.contains("TLS"), "{err}");
    // A token alone is not enough either (it would cross the network in clear text).
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tissue-scan"))
        .args(["serve", "--addr", "0.0.0.0:0", "--token", "s3cret-token"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let insecure = LocalServer::start_with(LocalServerOptions {
        binary: Some(env!("CARGO_BIN_EXE_tissue-scan").into()),
        address: Some("0.0.0.0:0".into()),
        args: vec!["--insecure".into()],
        die_with_parent: true,
        ..LocalServerOptions::default()
    })
    .unwrap();
    let port = insecure.address().strip_prefix("0.0.0.0:").expect("bound on every interface");
    client(&format!("127.0.0.1:{port}")).list_tissues().unwrap();
}
