//! The RPCs themselves: every answer's shape, every error's code, determinism over the wire,
//! depth as uint16, the streaming session, health and reflection, a Unix socket, graceful shutdown.

use crate::common::{client, code, config, raw, shared, start_logging, streaming_client, wait_until};
use std::time::Duration;
use tissue_scan_client::{Code, LocalServer, LocalServerOptions};
use tissue_scan_core::{DepthDtype, Dtype, EnvConfig};
use tissuescan_proto::v1 as pb;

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
        // A shape whose element count overflows 64 bits: refused, the stream and server intact.
        let overflowing = pb::StepRequest {
            env_id: env.clone(),
            action: Some(pb::Tensor { dtype: 2, shape: vec![3, 1 << 62], data: vec![0; 12] }),
        };
        let e = raw.step(overflowing).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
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
fn expert_chunk_labels_come_as_k_by_3_change_nothing_and_name_a_bad_steps() {
    for streaming in [false, true] {
        let mut c = if streaming { streaming_client(shared()) } else { client(shared()) };
        let env = c.create_env(&config("raster", "liver", 32)).unwrap().env_id;
        c.reset(&env, Some(2), None).unwrap();
        // A policy's moves (never exactly the expert's) are tracked; the labels follow the state.
        for _ in 0..6 {
            let a = c.expert_action(&env).unwrap();
            c.step(&env, [a[0] + 0.002, a[1], a[2]]).unwrap();
        }
        let chunk = c.expert_targets(&env, 5).unwrap();
        assert_eq!(chunk.len(), 5);
        assert_eq!(c.expert_targets(&env, 5).unwrap(), chunk, "a query changes nothing");
        assert_eq!(c.expert_action(&env).unwrap(), chunk[0]);
        for bad in [1001u32, 100_000] {
            let (status, message) = code(c.expert_targets(&env, bad as usize));
            assert_eq!(status, Code::InvalidArgument, "{message}");
            assert!(message.contains("`steps`"), "{message}");
        }
        c.step(&env, chunk[0]).unwrap();
        assert_eq!(c.expert_targets(&env, 4).unwrap(), chunk[1..], "the expert's own step moves it along");
        c.close_env(&env).unwrap();
    }
    // A raw request: steps 0 is the single action, shape [3]; [n, 3] otherwise.
    let shapes = raw(async |raw| {
        let config =
            pb::EnvConfig { task: "contour".into(), tissue: "kidney".into(), image_size: 32, ..Default::default() };
        let env = raw.create_env(pb::CreateEnvRequest { config: Some(config) }).await.unwrap().into_inner().env_id;
        raw.reset(pb::ResetRequest { env_id: env.clone(), seed: Some(1), options: None }).await.unwrap();
        let mut shapes = Vec::new();
        for steps in [0, 1, 7] {
            let r = raw.expert_action(pb::ExpertActionRequest { env_id: env.clone(), steps }).await.unwrap();
            shapes.push(r.into_inner().action.unwrap().shape);
        }
        shapes
    });
    assert_eq!(shapes, [vec![3], vec![1, 3], vec![7, 3]]);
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
    wait_until(Duration::from_secs(5), "stream's environment still open", || c.spec(&env).is_err());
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

#[test]
fn sigterm_shuts_down_gracefully() {
    let log_file = std::env::temp_dir().join(format!("tissue-scan-sigterm-{}.log", std::process::id()));
    let mut server = start_logging(&[], "debug", &log_file);
    // The client keeps its connection open and idle: the server must not wait for it forever.
    let mut c = client(server.address());
    c.create_env(&config("contour", "liver", 96)).unwrap();
    let sent = std::time::Instant::now();
    // SAFETY: sending a signal to our own child process.
    unsafe { libc::kill(server.pid() as i32, libc::SIGTERM) };
    let exited = server.wait_exit(Duration::from_secs(10)).unwrap();
    let log = std::fs::read_to_string(&log_file).unwrap_or_default();
    let _ = std::fs::remove_file(&log_file);
    match exited {
        Some(status) => assert!(status.success(), "the server ended with {status} after SIGTERM; its log:\n{log}"),
        None => panic!("server did not stop within {:.1?} of SIGTERM; its log:\n{log}", sent.elapsed()),
    }
}
