//! Compliance suite: the real `tissue-scan serve` binary on a free loopback port, driven over
//! real gRPC. Every server build must pass it: every RPC and error code, determinism over the
//! wire, the streaming session, health and reflection, TLS with a token, idle reclaim, session
//! limits, crash isolation, many concurrent clients with flat memory, graceful shutdown, and
//! vector environments that step like their single ones.

use std::path::PathBuf;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use tissue_scan_client::{ClientError, ClientOptions, Code, EnvClient, LocalServer, LocalServerOptions};
use tissue_scan_core::{DepthDtype, Dtype, EnvConfig};
use tissuescan_proto::v1 as pb;

/// Starts the binary under test with extra `serve` flags. The kernel stops it if the thread
/// that started it ends (the shared server below lives on a thread that never does).
fn start(extra: &[&str]) -> LocalServer {
    LocalServer::start_with(LocalServerOptions {
        binary: Some(env!("CARGO_BIN_EXE_tissue-scan").into()),
        args: extra.iter().map(|a| a.to_string()).collect(),
        log_level: None,
        die_with_parent: true,
        ..LocalServerOptions::default()
    })
    .expect("start tissue-scan serve")
}

fn client(address: &str) -> EnvClient {
    EnvClient::connect(address, ClientOptions::default()).unwrap()
}

fn streaming_client(address: &str) -> EnvClient {
    EnvClient::connect(address, ClientOptions { streaming: true, ..ClientOptions::default() }).unwrap()
}

/// Resident memory of a process, KiB.
fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status.lines().find_map(|l| l.strip_prefix("VmRSS:")).unwrap().trim().trim_end_matches(" kB").parse().unwrap()
}

/// The address of one server for the tests that need no special flags. It is started from a
/// thread that never ends, because the kernel's parent-death signal follows the thread that
/// spawned the child.
fn shared() -> &'static str {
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

fn config(task: &str, tissue: &str, size: u32) -> EnvConfig {
    EnvConfig { task: task.parse().unwrap(), tissue: tissue.parse().unwrap(), image_size: size, ..EnvConfig::default() }
}

fn code<T: std::fmt::Debug>(r: Result<T, ClientError>) -> (Code, String) {
    let e = r.expect_err("expected an error");
    (e.code(), e.message())
}

/// A raw tonic client, for requests the typed client cannot express (unknown names, malformed
/// tensors, oversized messages).
fn raw<T>(f: impl AsyncFnOnce(&mut pb::tissue_scan_client::TissueScanClient<tonic::transport::Channel>) -> T) -> T {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let mut raw = pb::tissue_scan_client::TissueScanClient::connect(format!("http://{}", shared())).await.unwrap();
        f(&mut raw).await
    })
}

#[test]
fn every_rpc_answers_with_a_spec_driven_shape() {
    let mut c = client(shared());
    let tissues = c.list_tissues().unwrap();
    assert_eq!(tissues.iter().map(|t| t.name.as_str()).collect::<Vec<_>>(), tissue_scan_core::TISSUE_NAMES);
    assert!(tissues.iter().all(|t| (10_000..=30_000).contains(&t.triangles) && t.size.len() == 3));

    let env = c.create_env(&config("raster", "all", 96)).unwrap();
    let spec = &env.spec;
    assert_eq!(spec.max_episode_steps, 150);
    assert_eq!(&c.spec(&env.env_id).unwrap(), spec);
    let field =
        |name: &str| spec.observations.iter().find(|f| f.name == name).unwrap_or_else(|| panic!("no {name}")).clone();
    assert_eq!((field("rgb").shape, field("rgb").dtype), (vec![96, 96, 3], Dtype::Uint8));
    assert_eq!((field("depth").shape, field("depth").dtype), (vec![96, 96, 1], Dtype::Float32));
    assert_eq!(field("position").shape, vec![3]);
    let action = spec.action.clone();
    assert_eq!((action.shape, action.low.len(), action.high.len()), (vec![3], 3, 3));
    assert!(action.low.iter().zip(&action.high).all(|(l, h)| l < h));

    let (obs, info, seed) = c.reset(&env.env_id, Some(3), None).unwrap();
    assert_eq!(seed, 3);
    let images = obs.images.unwrap();
    assert_eq!((images.rgb.len(), images.depth.unwrap().len()), (96 * 96 * 3, 96 * 96));
    assert!((0..3).all(|i| (action.low[i]..=action.high[i]).contains(&(obs.position[i] as f64))));
    assert_eq!((info.step, info.score), (0, 0.0));
    let a = c.expert_action(&env.env_id).unwrap();
    let r = c.step(&env.env_id, a).unwrap();
    assert_eq!(r.info.step, 1);
    assert!(!r.terminated && !r.truncated);
    let image = c.render(&env.env_id).unwrap();
    let (w, h) = (image.width, image.height);
    assert_eq!((w, h, image.data.len()), (spec.render_width, spec.render_height, (w * h * 3) as usize));
    c.close_env(&env.env_id).unwrap();
    assert_eq!(code(c.step(&env.env_id, a)).0, Code::NotFound);
}

#[test]
fn every_error_has_its_code_and_names_the_field() {
    let mut c = client(shared());
    assert_eq!(code(c.reset("env-0-nope", None, None)).0, Code::NotFound);
    // Names the domain types cannot hold go as raw requests.
    for (task, tissue, depth_dtype, field) in [
        ("spiral", "liver", "", "task"),
        ("contour", "heart", "", "tissue"),
        ("contour", "liver", "float16", "depth_dtype"),
    ] {
        let bad = pb::EnvConfig {
            task: task.into(),
            tissue: tissue.into(),
            image_size: 96,
            depth_dtype: depth_dtype.into(),
            ..Default::default()
        };
        let e = raw(async |raw| raw.create_env(pb::CreateEnvRequest { config: Some(bad) }).await.unwrap_err());
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{}", e.message());
        assert!(e.message().contains(field), "{} should name {field}", e.message());
    }
    for (bad, field) in [
        (config("contour", "liver", 5000), "image_size"),
        (EnvConfig { max_step: -1.0, ..config("contour", "liver", 96) }, "max_step"),
        (EnvConfig { augmentation: 3.0, ..config("contour", "liver", 96) }, "augmentation"),
    ] {
        let (code, message) = code(c.create_env(&bad));
        assert_eq!(code, Code::InvalidArgument, "{message}");
        assert!(message.contains(field), "{message} should name {field}");
    }
    let env = c.create_env(&EnvConfig { max_episode_steps: Some(2), ..config("contour", "liver", 96) }).unwrap().env_id;
    assert_eq!(code(c.step(&env, [0.0, 0.0, 0.1])).0, Code::FailedPrecondition);
    let (obs, _, _) = c.reset(&env, Some(1), None).unwrap();
    let p = obs.position;
    let (nan_code, message) = code(c.step(&env, [f32::NAN, p[1], p[2]]));
    assert_eq!(nan_code, Code::InvalidArgument);
    assert!(message.contains("action"), "{message}");
    let heart = pb::ResetRequest {
        env_id: env.clone(),
        seed: None,
        options: Some(pb::ResetOptions { tissue: "heart".into() }),
    };
    assert_eq!(raw(async |raw| raw.reset(heart).await.unwrap_err().code()), tonic::Code::InvalidArgument);
    c.reset(&env, Some(1), None).unwrap();
    c.step(&env, p).unwrap();
    assert!(c.step(&env, p).unwrap().truncated);
    assert_eq!(code(c.step(&env, p)).0, Code::FailedPrecondition);

    // Raw requests: a wrong-length action, and a request over the size limit.
    c.reset(&env, Some(1), None).unwrap();
    raw(async |raw| {
        let short = pb::StepRequest {
            env_id: env.clone(),
            action: Some(tissuescan_proto::convert::f32_tensor(&[2], &[0.0, 0.1])),
        };
        let e = raw.step(short).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("action"), "{}", e.message());
        let huge = pb::StepRequest {
            env_id: env.clone(),
            action: Some(pb::Tensor { dtype: 2, shape: vec![3], data: vec![0; 4 << 20] }),
        };
        let e = raw.step(huge).await.unwrap_err();
        assert!(matches!(e.code(), tonic::Code::OutOfRange | tonic::Code::ResourceExhausted), "{e:?}");
    });
    // The session survived all of it.
    c.reset(&env, Some(1), None).unwrap();
    c.close_env(&env).unwrap();
}

#[test]
fn same_seed_gives_identical_episodes_over_the_wire() {
    let (mut a, mut b) = (client(shared()), streaming_client(shared()));
    let ea = a.create_env(&config("raster", "all", 96)).unwrap().env_id;
    let eb = b.create_env(&config("raster", "all", 96)).unwrap().env_id;
    let (oa, ia, _) = a.reset(&ea, Some(42), None).unwrap();
    let (ob, ib, _) = b.reset(&eb, Some(42), None).unwrap();
    assert_eq!((oa, ia), (ob, ib));
    for _ in 0..30 {
        let (xa, xb) = (a.expert_action(&ea).unwrap(), b.expert_action(&eb).unwrap());
        assert_eq!(xa, xb);
        let (ra, rb) = (a.step(&ea, xa).unwrap(), b.step(&eb, xb).unwrap());
        assert_eq!(ra, rb);
    }
    let (other, _, _) = a.reset(&ea, Some(43), None).unwrap();
    assert_ne!(other.position, b.reset(&eb, Some(42), None).unwrap().0.position);
}

#[test]
fn uint16_depth_is_the_float32_depth_in_millimetres_at_half_the_bytes() {
    let mut c = client(shared());
    let metres = c.create_env(&config("raster", "all", 48)).unwrap();
    let millimetres =
        c.create_env(&EnvConfig { depth_dtype: DepthDtype::Uint16, ..config("raster", "all", 48) }).unwrap();
    let depth_spec = |spec: &tissue_scan_core::EnvSpec| spec.observations.iter().find(|t| t.name == "depth").cloned();
    let spec = depth_spec(&millimetres.spec).unwrap();
    assert_eq!((spec.dtype, spec.high.clone()), (Dtype::Uint16, vec![300.0]));
    assert_eq!(depth_spec(&metres.spec).unwrap().dtype, Dtype::Float32);
    assert_eq!(millimetres.spec.config.depth_dtype, DepthDtype::Uint16);
    // On the wire: uint16, two bytes a pixel.
    let id = millimetres.env_id.clone();
    let tensor = raw(async |raw| {
        let r = pb::ResetRequest { env_id: id, seed: Some(11), options: None };
        raw.reset(r).await.unwrap().into_inner().observation.remove("depth").unwrap()
    });
    assert_eq!((tensor.dtype, tensor.data.len()), (pb::Dtype::Uint16 as i32, 48 * 48 * 2));
    // Through the client: the same depth as the float32 session's, to the rounding.
    let (a, _, _) = c.reset(&metres.env_id, Some(11), None).unwrap();
    let (b, _, _) = c.reset(&millimetres.env_id, Some(11), None).unwrap();
    let (steps_a, steps_b) =
        (c.step(&metres.env_id, a.position).unwrap(), c.step(&millimetres.env_id, b.position).unwrap());
    for (a, b) in [(a, b), (steps_a.observation, steps_b.observation)] {
        let (da, db) = (a.images.unwrap().depth.unwrap(), b.images.unwrap().depth.unwrap());
        assert!(da.iter().any(|&d| d > 0.0), "some depth in view");
        for (x, y) in da.iter().zip(&db) {
            assert!((x - y).abs() <= 0.0005 + 1e-6, "{x} m against {y} m");
        }
    }
    c.close_env(&metres.env_id).unwrap();
    c.close_env(&millimetres.env_id).unwrap();
}

#[test]
fn streaming_session_answers_in_order_survives_errors_and_cleans_up() {
    let mut s = streaming_client(shared());
    let env = s.create_env(&config("contour", "kidney", 96)).unwrap().env_id;
    s.reset(&env, Some(5), None).unwrap();
    assert_eq!(code(s.step("env-0-missing", [0.0; 3])).0, Code::NotFound);
    for _ in 0..5 {
        let a = s.expert_action(&env).unwrap();
        s.step(&env, a).unwrap();
    }
    drop(s);
    // Environments created on a stream close with it.
    let mut c = client(shared());
    let deadline = Instant::now() + Duration::from_secs(5);
    while c.spec(&env).is_ok() {
        assert!(Instant::now() < deadline, "stream's environment still open");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(code(c.spec(&env)).0, Code::NotFound);
}

#[test]
fn health_and_reflection_answer_stock_clients() {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let channel =
            tonic::transport::Endpoint::from_shared(format!("http://{}", shared())).unwrap().connect().await.unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        for service in ["", "tissuescan.v1.TissueScan"] {
            let r = health
                .check(tonic_health::pb::HealthCheckRequest { service: service.into() })
                .await
                .unwrap()
                .into_inner();
            assert_eq!(r.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32, "{service:?}");
        }
        // Both reflection versions list the services (v1alpha: grpcio's client, older grpcurl).
        macro_rules! list_services {
            ($version:ident) => {{
                use tonic_reflection::pb::$version::{
                    ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
                    server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
                };
                let mut reflection = ServerReflectionClient::new(channel.clone());
                let request = ServerReflectionRequest {
                    host: String::new(),
                    message_request: Some(MessageRequest::ListServices(String::new())),
                };
                let mut responses =
                    reflection.server_reflection_info(tokio_stream::iter([request])).await.unwrap().into_inner();
                let Some(MessageResponse::ListServicesResponse(list)) =
                    responses.message().await.unwrap().unwrap().message_response
                else {
                    panic!("no service list ({})", stringify!($version))
                };
                list.service.into_iter().map(|s| s.name).collect::<Vec<String>>()
            }};
        }
        for names in [list_services!(v1), list_services!(v1alpha)] {
            assert!(
                names.contains(&"tissuescan.v1.TissueScan".to_string())
                    && names.contains(&"grpc.health.v1.Health".to_string()),
                "{names:?}"
            );
        }
    });
}

fn certs() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/compliance/certs")
}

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
fn idle_sessions_are_reclaimed() {
    let server = start(&["--idle-timeout", "1"]);
    let mut c = client(server.address());
    let env = c.create_env(&config("contour", "liver", 96)).unwrap().env_id;
    c.reset(&env, Some(1), None).unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    assert_eq!(code(c.reset(&env, Some(1), None)).0, Code::NotFound);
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

#[test]
fn many_concurrent_clients_succeed_with_flat_memory() {
    let server = start(&[]);
    let clients = 32;
    let run = |steps: usize| {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..clients)
                .map(|i| {
                    let address = server.address().to_string();
                    s.spawn(move || {
                        let mut c = EnvClient::connect(
                            &address,
                            ClientOptions { streaming: i % 2 == 0, ..ClientOptions::default() },
                        )
                        .unwrap();
                        let env = c.create_env(&config("raster", "all", 96)).unwrap().env_id;
                        c.reset(&env, Some(i as u64), None).unwrap();
                        for _ in 0..steps {
                            let a = c.expert_action(&env).unwrap();
                            if c.step(&env, a).unwrap().truncated {
                                c.reset(&env, None, None).unwrap();
                            }
                        }
                        c.close_env(&env).unwrap();
                    })
                })
                .collect();
            for h in handles {
                h.join().expect("a client failed");
            }
        })
    };
    run(10); // warm up allocators and the renderer
    let before = rss_kib(server.pid());
    let start = Instant::now();
    run(100);
    let after = rss_kib(server.pid());
    println!(
        "{} steps by {clients} clients in {:.1} s; server RSS {before} -> {after} KiB",
        clients * 100,
        start.elapsed().as_secs_f64()
    );
    assert!(after < before + 40 * 1024, "server memory grew from {before} to {after} KiB");
}

#[test]
fn sigterm_shuts_down_gracefully() {
    let mut server = start(&[]);
    let mut c = client(server.address());
    c.create_env(&config("contour", "liver", 96)).unwrap();
    // SAFETY: sending a signal to our own child process.
    unsafe { libc::kill(server.pid() as i32, libc::SIGTERM) };
    match server.wait_exit(Duration::from_secs(10)).unwrap() {
        Some(status) => assert!(status.success(), "the server ended with {status} after SIGTERM"),
        None => panic!("server did not stop on SIGTERM"),
    }
}

#[test]
fn tenants_see_only_their_own_sessions_and_keep_to_their_quota() {
    let dir = std::env::temp_dir().join(format!("tissue-scan-tenants-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("tokens");
    std::fs::write(&file, "# name token\nalice alice-token-1\nbob bob-token-22\n").unwrap();
    let mut server = start(&["--token-file", file.to_str().unwrap(), "--max-sessions-per-tenant", "2"]);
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
    let deadline = Instant::now() + Duration::from_secs(10);
    // The reload is asynchronous: bob may still be let in for a moment after the signal.
    while as_tenant("bob-token-22").list_tissues().err().map(|e| e.code()) != Some(Code::Unauthenticated) {
        assert!(Instant::now() < deadline, "the token file was not reloaded");
        std::thread::sleep(Duration::from_millis(50));
    }
    as_tenant("carol-token-333").list_tissues().unwrap();
    alice.step(&env, [0.0, 0.0, 0.1]).unwrap();
    // A broken file keeps the tenants loaded before.
    std::fs::write(&file, "just-a-name\n").unwrap();
    unsafe { libc::kill(server.pid() as i32, libc::SIGHUP) };
    std::thread::sleep(Duration::from_millis(300));
    alice.step(&env, [0.0, 0.0, 0.1]).unwrap();
    drop(server.wait_exit(Duration::ZERO));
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

/// Soak: clients create, step and close sessions for `TISSUE_SCAN_SOAK_SECONDS` (default 20;
/// the long form is e.g. 600) while the server's RSS is sampled; prints the figures and checks
/// that nothing failed and memory levels off (growth over the second half).
#[test]
fn soak_sessions_churn_without_errors_or_memory_growth() {
    let seconds: f64 = std::env::var("TISSUE_SCAN_SOAK_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(20.0);
    let server = start(&["--max-sessions", "16"]);
    let (address, pid) = (server.address().to_string(), server.pid());
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let (sessions, steps, errors) = (AtomicUsize::new(0), AtomicUsize::new(0), AtomicUsize::new(0));
    let mut samples: Vec<(f64, f64)> = Vec::new();
    let begun = Instant::now();
    std::thread::scope(|s| {
        for i in 0..4 {
            let (address, sessions, steps, errors) = (&address, &sessions, &steps, &errors);
            s.spawn(move || {
                let mut c =
                    EnvClient::connect(address, ClientOptions { streaming: i % 2 == 0, ..ClientOptions::default() })
                        .unwrap();
                let mut episode = 0u64;
                while Instant::now() < deadline {
                    let mut one = || -> Result<(), ClientError> {
                        let env = c.create_env(&config(["contour", "raster"][i % 2], "all", 64))?.env_id;
                        sessions.fetch_add(1, Ordering::Relaxed);
                        c.reset(&env, Some(episode), None)?;
                        for _ in 0..20 {
                            let a = c.expert_action(&env)?;
                            c.step(&env, a)?;
                            steps.fetch_add(1, Ordering::Relaxed);
                        }
                        c.close_env(&env)
                    };
                    if let Err(e) = one() {
                        eprintln!("soak client {i}: {e}");
                        errors.fetch_add(1, Ordering::Relaxed);
                    }
                    episode += 1;
                }
            });
        }
        while Instant::now() < deadline {
            samples.push((begun.elapsed().as_secs_f64(), rss_kib(pid) as f64 / 1024.0));
            std::thread::sleep(Duration::from_millis(250));
        }
    });
    // Least-squares slope of RSS over the second half (the first warms allocators and caches).
    let half: Vec<(f64, f64)> = samples[samples.len() / 2..].to_vec();
    let n = half.len() as f64;
    let (mt, mr) = (half.iter().map(|p| p.0).sum::<f64>() / n, half.iter().map(|p| p.1).sum::<f64>() / n);
    let slope = half.iter().map(|p| (p.0 - mt) * (p.1 - mr)).sum::<f64>()
        / half.iter().map(|p| (p.0 - mt).powi(2)).sum::<f64>().max(1e-9);
    let (first, last) = (samples[0].1, samples[samples.len() - 1].1);
    let growth = half[half.len() - 1].1 - half[0].1;
    println!(
        "soak {seconds:.0} s: {} sessions, {} steps, {} errors; RSS {first:.0} -> {last:.0} MiB, second half {growth:+.1} MiB, slope {:.0} MiB/hour",
        sessions.load(Ordering::Relaxed),
        steps.load(Ordering::Relaxed),
        errors.load(Ordering::Relaxed),
        slope * 3600.0
    );
    assert_eq!(errors.load(Ordering::Relaxed), 0);
    assert!(sessions.load(Ordering::Relaxed) >= 8, "the soak ran");
    assert!(growth < 16.0, "RSS grew {growth:.1} MiB over the second half");
}

#[test]
fn the_tenant_is_in_the_session_log_lines() {
    let dir = std::env::temp_dir().join(format!("tissue-scan-tenant-logs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("tokens");
    std::fs::write(&file, "alice alice-token-1\n").unwrap();
    let log_file = dir.join("server.log");
    let mut server = LocalServer::start_with(LocalServerOptions {
        binary: Some(env!("CARGO_BIN_EXE_tissue-scan").into()),
        args: vec!["--token-file".into(), file.to_str().unwrap().into()],
        log_level: Some("debug".into()),
        log_file: Some(log_file.clone()),
        die_with_parent: true,
        ..LocalServerOptions::default()
    })
    .unwrap();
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
fn a_vector_env_steps_like_its_single_envs_with_next_step_autoreset() {
    // Unary and streamed: the vector RPCs are in the stream's enums too.
    for mut c in [client(shared()), streaming_client(shared())] {
        let config = EnvConfig { max_episode_steps: Some(3), ..config("raster", "all", 32) };
        let v = c.create_vector_env(&config, 3).unwrap();
        assert_eq!((v.num_envs, &v.spec.observations), (3, &c.create_env(&config).unwrap().spec.observations));
        let singles: Vec<String> = (0..3).map(|_| c.create_env(&config).unwrap().env_id).collect();
        let (c_, m) = code(c.vector_step(&v, &[[0.0, 0.0, 0.1]; 3], None));
        assert!(c_ == Code::FailedPrecondition && m.contains("reset"), "{c_:?} {m}");

        let reset = c.vector_reset(&v, Some(&[5, 6, 7]), None).unwrap();
        for (i, (id, got)) in singles.iter().zip(&reset).enumerate() {
            assert_eq!(&c.reset(id, Some(5 + i as u64), None).unwrap(), got, "environment {i} after reset");
        }
        let mut resets = 0;
        for t in 0..8 {
            let actions: Vec<[f32; 3]> =
                (0..3).map(|i| [0.01 * (t as f32 - i as f32), 0.005 * i as f32, 0.05 - 0.01 * t as f32]).collect();
            let seeds = [100 + t, 200 + t, 300 + t];
            let steps = c.vector_step(&v, &actions, Some(&seeds)).unwrap();
            for (i, (id, s)) in singles.iter().zip(&steps).enumerate() {
                if s.reset {
                    // NEXT_STEP: the step after truncation resets, with the given seed, reward 0.
                    resets += 1;
                    let (observation, info, seed) = c.reset(id, Some(seeds[i]), None).unwrap();
                    assert_eq!((&s.result.observation, &s.result.info, s.episode_seed), (&observation, &info, seed));
                    assert_eq!((s.result.reward, s.result.truncated), (0.0, false));
                } else {
                    assert_eq!(&c.step(id, actions[i]).unwrap(), &s.result, "environment {i}, step {t}");
                }
            }
            // Three steps, then a reset: steps 3 and 7 of 0..8 reset every environment.
            assert_eq!(steps.iter().all(|s| s.reset), t == 3 || t == 7, "step {t}");
        }
        assert_eq!(resets, 6);

        // Bad input names its field; a vector id is not a single env and the other way round.
        let (c_, m) = code(c.vector_step(&v, &[[0.0, 0.0, 0.1]; 2], None));
        assert!(c_ == Code::InvalidArgument && m.contains("`actions`") && m.contains("[3, 3]"), "{c_:?} {m}");
        let (c_, m) = code(c.vector_step(&v, &[[0.0, 0.0, 0.1], [f32::NAN, 0.0, 0.0], [0.0; 3]], None));
        assert!(c_ == Code::InvalidArgument && m.contains("`actions`") && m.contains("environment 1"), "{c_:?} {m}");
        let (c_, m) = code(c.vector_reset(&v, Some(&[1, 2]), None));
        assert!(c_ == Code::InvalidArgument && m.contains("`seeds`"), "{c_:?} {m}");
        let (c_, m) = code(c.step(&v.env_id, [0.0, 0.0, 0.1]));
        assert!(c_ == Code::FailedPrecondition && m.contains("VectorStep"), "{c_:?} {m}");
        let single = tissue_scan_client::RemoteVectorEnv { env_id: singles[0].clone(), ..v.clone() };
        assert_eq!(code(c.vector_step(&single, &[[0.0, 0.0, 0.1]; 3], None)).0, Code::FailedPrecondition);
        for n in [0, 65] {
            let (c_, m) = code(c.create_vector_env(&config, n));
            assert!(c_ == Code::InvalidArgument && m.contains("`num_envs`"), "{c_:?} {m}");
        }
        assert_eq!(c.spec(&v.env_id).unwrap(), v.spec);
        c.close_env(&v.env_id).unwrap();
        assert_eq!(code(c.vector_reset(&v, None, None)).0, Code::NotFound);
        for id in singles {
            c.close_env(&id).unwrap();
        }
    }
}

#[test]
fn a_vector_env_counts_as_its_environments_against_the_limits() {
    let server = start(&["--max-sessions", "4"]);
    let mut c = client(server.address());
    let config = config("contour", "liver", 16);
    let (c_, m) = code(c.create_vector_env(&config, 5));
    assert!(c_ == Code::ResourceExhausted && m.contains("maximum is 4"), "{c_:?} {m}");
    let v = c.create_vector_env(&config, 3).unwrap();
    c.create_env(&config).unwrap();
    assert_eq!(code(c.create_env(&config)).0, Code::ResourceExhausted);
    c.close_env(&v.env_id).unwrap();
    c.create_vector_env(&config, 3).unwrap();
}

#[test]
fn a_unix_socket_serves_local_clients_like_tcp() {
    let dir = std::env::temp_dir().join(format!("tissue-scan-unix-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let socket = format!("unix:{}", dir.join("grpc.sock").display());
    let mut server = LocalServer::start_with(LocalServerOptions {
        binary: Some(env!("CARGO_BIN_EXE_tissue-scan").into()),
        address: Some(socket.clone()),
        die_with_parent: true,
        ..LocalServerOptions::default()
    })
    .unwrap();
    assert_eq!(server.address(), socket);
    let (mut local, mut tcp) = (client(&socket), client(shared()));
    let (a, b) = (
        local.create_env(&config("raster", "all", 32)).unwrap(),
        tcp.create_env(&config("raster", "all", 32)).unwrap(),
    );
    assert_eq!(local.reset(&a.env_id, Some(8), None).unwrap(), tcp.reset(&b.env_id, Some(8), None).unwrap());
    assert_eq!(local.step(&a.env_id, [0.0, 0.0, 0.05]).unwrap(), tcp.step(&b.env_id, [0.0, 0.0, 0.05]).unwrap());
    tcp.close_env(&b.env_id).unwrap();
    // The path is taken: a second server refuses it, naming it.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tissue-scan"))
        .args(["serve", "--addr", &socket, "--log-level", "warn"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains(&socket), "{err}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tissue-scan"))
        .args(["serve", "--addr", "unix:"])
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("socket path"));
    // A clean shutdown removes the socket file.
    unsafe { libc::kill(server.pid() as i32, libc::SIGTERM) };
    drop(local);
    assert!(server.wait_exit(Duration::from_secs(10)).unwrap().is_some_and(|s| s.success()));
    assert!(!dir.join("grpc.sock").exists());
    std::fs::remove_dir_all(dir).unwrap();
}
