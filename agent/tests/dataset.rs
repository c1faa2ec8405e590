//! Datasets recorded through a real server on loopback: exact round trip, resume after a real
//! SIGINT, noise-injected demonstrations, and clear errors for foreign or corrupt files.

use mact::demos::collect::{CollectOptions, collect};
use mact::demos::dataset::{Dataset, Recording, check_seeds_unused, data_path};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tissue_scan_core::image_io::{decode_png, depth_to_mm};
use tissue_scan_core::{EnvConfig, GpuContext, ResetOptions, TissueLibrary, TissueScanEnv};
mod common;

use common::{server, temp_dir};

fn recording(steps: u32) -> Recording {
    Recording {
        task: "raster".into(),
        tissue: "all".into(),
        dynamic: false,
        image_size: 48,
        episode_steps: steps,
        seed: 100,
        chunk: 0,
        action_noise: 0.0,
    }
}

#[test]
fn recorded_episodes_round_trip_exactly() {
    let out = temp_dir("roundtrip");
    let options = CollectOptions { recording: recording(12), episodes: 3, sessions: 2, progress: false };
    collect(&[server().to_string()], &out, &options).unwrap();
    let dataset = Dataset::open(&out).unwrap();
    assert_eq!(dataset.episodes().iter().map(|e| e.index).collect::<Vec<_>>(), vec![0, 1, 2]);

    // An independent in-process rollout of the same seeds must match every field.
    let library = Arc::new(TissueLibrary::load_default().unwrap());
    let gpu = GpuContext::new(&library, None).unwrap();
    let config = EnvConfig {
        task: "raster".parse().unwrap(),
        tissue: "all".parse().unwrap(),
        image_size: 48,
        max_episode_steps: Some(12),
        ..EnvConfig::default()
    };
    let mut env = TissueScanEnv::new(config, library).unwrap().with_renderer(gpu);
    for summary in dataset.episodes() {
        let episode = dataset.read_episode(summary.index).unwrap();
        assert_eq!(episode.seed, 100 + summary.index as u64);
        assert_eq!(episode.frames.len(), 12);
        let (mut obs, _) = env.reset(Some(episode.seed), &ResetOptions::default()).unwrap();
        for (t, frame) in episode.frames.iter().enumerate() {
            let images = obs.images.clone().unwrap();
            let rgb = decode_png(&frame.rgb_png).unwrap();
            assert_eq!((rgb.width, rgb.height), (48, 48));
            assert_eq!(rgb.data, images.rgb, "episode {} frame {t}: RGB differs", summary.index);
            let depth = decode_png(&frame.depth_png).unwrap().data;
            let mm: Vec<u16> = depth.chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])).collect();
            let expected = depth_to_mm(&images.depth.unwrap());
            assert_eq!(mm, expected, "depth differs");
            assert_eq!(frame.state, obs.position);
            let action = env.expert_action().unwrap();
            assert_eq!(frame.action, action);
            let r = env.step(&action).unwrap();
            assert_eq!(frame.reward, r.reward);
            assert_eq!((frame.terminated, frame.truncated), (r.terminated, r.truncated));
            obs = r.observation;
        }
        assert!((summary.score - episode.frames.iter().map(|f| f.reward).sum::<f64>()).abs() < 1e-9);
    }
    // stats.json covers every frame.
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json")).unwrap()).unwrap();
    let rewards: Vec<f64> = dataset
        .episodes()
        .iter()
        .flat_map(|e| dataset.read_episode(e.index).unwrap().frames.into_iter().map(|f| f.reward))
        .collect();
    assert_eq!(stats["next.reward"]["count"], 36);
    let mean = rewards.iter().sum::<f64>() / rewards.len() as f64;
    assert!((stats["next.reward"]["mean"][0].as_f64().unwrap() - mean).abs() < 1e-9);
    // Decoded frames come from the cache the second time.
    let first = dataset.decoded_frame(1, 5).unwrap();
    assert!(Arc::ptr_eq(&first, &dataset.decoded_frame(1, 5).unwrap()));
    assert_eq!((first.0.len(), first.1.len()), (48 * 48 * 3, 48 * 48));
    // A later run's seed range (DAgger's, validation's) is refused where it overlaps the
    // recording's seeds, naming the flag, the seed and the episode.
    let dirs = [out.clone()];
    let err = check_seeds_unused("--seed", 95, "DAgger", &(95..101), &dirs).unwrap_err();
    let expected =
        format!("invalid `--seed` 95: DAgger seeds 95..101 include seed 100 of {}'s episode 0", out.display());
    assert_eq!(err, expected);
    assert!(check_seeds_unused("--val-seed", 103, "validation", &(103..110), &dirs).is_ok());
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn noisy_demonstrations_execute_perturbed_actions_and_record_the_experts() {
    let record = |noise: f32, name: &str| {
        let out = temp_dir(name);
        let recording = Recording { action_noise: noise, ..recording(20) };
        let options = CollectOptions { recording, episodes: 1, sessions: 1, progress: false };
        collect(&[server().to_string()], &out, &options).unwrap();
        let dataset = Dataset::open(&out).unwrap();
        assert_eq!(dataset.recording().action_noise, noise, "info.json says how it was recorded");
        let episode = dataset.read_episode(0).unwrap();
        std::fs::remove_dir_all(out).unwrap();
        episode
    };
    let (clean, noisy) = (record(0.0, "noise-0"), record(0.004, "noise-4mm"));
    // Where the tip went after each step against the action recorded for it: the expert's own
    // moves land on target; the perturbed ones land millimetres off the expert's target.
    let miss = |e: &mact::demos::dataset::Episode| {
        let steps = e.frames.windows(2);
        let n = steps.len() as f32;
        steps.map(|w| (0..3).map(|i| (w[1].state[i] - w[0].action[i]).powi(2)).sum::<f32>().sqrt()).sum::<f32>() / n
    };
    assert_eq!(clean.frames[0].state, noisy.frames[0].state, "one seed, one start");
    assert_ne!(clean.frames[5].state, noisy.frames[5].state, "the noise moved the probe");
    let (m_clean, m_noisy) = (miss(&clean), miss(&noisy));
    assert!(m_noisy > m_clean + 0.002, "mean miss {m_clean} m clean against {m_noisy} m with 4 mm noise");
}

#[test]
fn foreign_and_corrupt_files_are_named_in_the_error() {
    let out = temp_dir("foreign");
    collect(
        &[server().to_string()],
        &out,
        &CollectOptions { recording: recording(5), episodes: 2, sessions: 1, progress: false },
    )
    .unwrap();
    std::fs::write(out.join("data/notes.txt"), "hello").unwrap();
    let err = Dataset::open(&out).err().unwrap().to_string();
    assert!(err.contains("notes.txt"), "{err}");
    std::fs::remove_file(out.join("data/notes.txt")).unwrap();
    std::fs::write(out.join(data_path(1)), b"not parquet").unwrap();
    let err = Dataset::open(&out).unwrap().read_episode(1).unwrap_err().to_string();
    assert!(err.contains("file-001.parquet"), "{err}");
    // A different recording in the same folder is refused.
    let err = Dataset::create_or_resume(&out, recording(6)).err().unwrap().to_string();
    assert!(err.contains("info.json"), "{err}");
    std::fs::remove_dir_all(out).unwrap();
}

#[test]
fn sigint_mid_collection_leaves_a_valid_dataset_and_resuming_completes_it() {
    let out = temp_dir("resume");
    let args = |out: &PathBuf| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_mact"));
        c.args([
            "collect",
            "--task",
            "raster",
            "--tissue",
            "all",
            "--episodes",
            "20",
            "--image-size",
            "48",
            "--max-episode-steps",
            "40",
            "--sessions",
            "1",
            "--seed",
            "100",
        ])
        .arg("--out")
        .arg(out)
        .args(["--servers", server()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
        c
    };
    let mut interruptible = args(&out);
    // A Ctrl-C as a terminal delivers it: a test run in the background of a shell without job
    // control inherits SIGINT ignored, and the child would finish every episode.
    // SAFETY: only resets a signal disposition between fork and exec (async-signal-safe).
    unsafe {
        std::os::unix::process::CommandExt::pre_exec(&mut interruptible, || {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    let mut child = interruptible.spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let finished = |out: &PathBuf| Dataset::open(out).map(|d| d.episodes().len()).unwrap_or(0);
    while finished(&out) < 2 {
        assert!(Instant::now() < deadline, "collection made no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    child.wait().unwrap();
    let interrupted = Dataset::open(&out).unwrap();
    let done = interrupted.episodes();
    assert!((2..20).contains(&done.len()), "{} episodes after the interrupt", done.len());
    for e in &done {
        assert_eq!(interrupted.read_episode(e.index).unwrap().frames.len(), 40);
    }
    assert!(args(&out).status().unwrap().success());
    let resumed = Dataset::open(&out).unwrap();
    assert_eq!(resumed.episodes().iter().map(|e| e.index).collect::<Vec<_>>(), (0..20).collect::<Vec<_>>());
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(stats["action"]["count"], 20 * 40, "stats cover the episodes recorded before and after the interrupt");
    let data_files = std::fs::read_dir(out.join("data/chunk-000")).unwrap().count();
    assert_eq!(data_files, 20, "no stray or duplicate episode files");
    // Episodes recorded before the interrupt are unchanged (same seeds, same content).
    for e in &done {
        assert_eq!(resumed.episodes()[e.index], *e);
    }
    std::fs::remove_dir_all(out).unwrap();
}
