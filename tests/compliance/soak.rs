//! Load: sessions churned for a while, and 32 concurrent clients, both with the server's memory
//! flat. Slow and sensitive to the machine's load, so ignored by default; the test command runs
//! them with `--ignored`.

use crate::common::{config, rss_kib, start};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use tissue_scan_client::{ClientError, ClientOptions, EnvClient};

/// Soak: clients create, step and close sessions for `TISSUE_SCAN_SOAK_SECONDS` (default 20;
/// the long form is e.g. 600) while the server's RSS is sampled; prints the figures and checks
/// that nothing failed and memory levels off (growth over the second half).
#[test]
#[ignore = "slow/load-sensitive: run by the test command's ignored-tests run"]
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
#[ignore = "slow/load-sensitive: run by the test command's ignored-tests run"]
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
