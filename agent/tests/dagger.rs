//! `mact dagger` on real servers and a tiny network: one round labels the states the policy
//! visits with the expert's chunks and retraining learns them; a killed run resumes in its
//! round; a server that dies mid-round loses no labelled episode.

use burn::prelude::Device;
use mact::dagger::{DaggerDir, DaggerPlan, run};
use mact::demos::dataset::Dataset;
use mact::eval::policy::Execution;
use mact::learn::training::{TrainOptions, train};
use mact::run::Weights;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};
use tissue_scan_client::LocalServer;
use tissue_scan_core::{EnvConfig, ResetOptions, TissueLibrary, TissueScanEnv};
mod common;

use common::{SIZE, STEPS, dataset, server, temp_dir, tiny_config};

/// The tiny network trained on the common dataset, once per test binary.
fn trained() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = temp_dir("dagger-bc");
        let options = TrainOptions { resume: false, progress: false, device: Device::default() };
        train(&dir, tiny_config(100).with_max_steps(30), &options).unwrap();
        dir
    })
}

fn plan(rounds: usize, episodes: usize) -> DaggerPlan {
    DaggerPlan {
        rounds,
        episodes,
        steps: 40,
        beta: 0.5,
        beta_decay: 0.5,
        seed: 5000,
        execution: Execution::Chunk,
        weights: Weights::Last,
        val_episodes: 1,
        val_seed: 700,
        val_ensemble_decay: None,
        lr_scale: mact::dagger::DEFAULT_LR_SCALE,
        skip_still_labels: true,
    }
}

#[test]
fn a_round_labels_the_visited_states_with_the_experts_chunks_and_retraining_learns_them() {
    let out = temp_dir("dagger-round");
    let rounds = run(trained(), &out, &plan(1, 2), &[server().to_string()], false, false, &Device::default()).unwrap();
    assert_eq!(rounds.len(), 1);
    let r = &rounds[0];
    assert_eq!((r.round, r.episodes, r.labelled_frames), (0, 2, 2 * STEPS as usize));
    assert!(r.expert_share > 0.2 && r.expert_share < 0.8, "beta 0.5 mixes: {}", r.expert_share);
    assert!(
        r.new_states_l1_after < r.new_states_l1_before,
        "retraining lowers the loss on the new states: {} -> {}",
        r.new_states_l1_before,
        r.new_states_l1_after
    );

    // Replayed in-process, every label is what the expert says at that state, whoever acted.
    let data = Dataset::open(&DaggerDir(out.clone()).data()).unwrap();
    assert_eq!(data.recording().chunk, 3, "the network's K");
    let library = Arc::new(TissueLibrary::load_default().unwrap());
    let config = EnvConfig {
        task: "raster".parse().unwrap(),
        tissue: "liver".parse().unwrap(),
        image_size: SIZE,
        max_episode_steps: Some(STEPS),
        ..EnvConfig::default()
    };
    let mut env = TissueScanEnv::new(config, library).unwrap();
    let (mut policy_steps, mut expert_steps) = (0, 0);
    for summary in data.episodes() {
        let episode = data.read_episode(summary.index).unwrap();
        assert_eq!(episode.seed, 5000 + summary.index as u64);
        env.reset(Some(episode.seed), &ResetOptions::default()).unwrap();
        for (t, frame) in episode.frames.iter().enumerate() {
            let label = frame.label.as_ref().expect("every frame labelled");
            assert_eq!(label.chunk, env.expert_targets(3).unwrap(), "episode {} frame {t}", summary.index);
            assert_eq!((frame.action, label.round), (label.chunk[0], 0));
            if label.expert_acted {
                assert_eq!(label.executed, label.chunk[0]);
                expert_steps += 1;
            } else {
                policy_steps += 1;
            }
            env.step(&label.executed).unwrap();
        }
    }
    assert!(policy_steps > 0 && expert_steps > 0);
    // The round's run, its report and its plot.
    let dir = DaggerDir(out.clone());
    assert!(dir.round(0).has_checkpoint());
    let csv = std::fs::read_to_string(dir.csv()).unwrap();
    assert_eq!(csv.lines().count(), 2, "{csv}");
    assert!(dir.plot().exists());
    // A second start on the same folder asks for --resume.
    let again = run(trained(), &out, &plan(1, 2), &[server().to_string()], false, false, &Device::default());
    assert!(again.unwrap_err().contains("--resume"));

    // Resumed with another validation (other seeds, and the ensemble's too), the finished round
    // is judged again and nothing else changes; with another plan otherwise, it is refused.
    assert_eq!(r.val_score_ensemble, None, "no ensemble validation asked");
    let revalidated = DaggerPlan { val_episodes: 2, val_seed: 710, val_ensemble_decay: Some(0.01), ..plan(1, 2) };
    let servers = [server().to_string()];
    let judged = run(trained(), &out, &revalidated, &servers, true, false, &Device::default()).unwrap();
    let unjudged = |r: &mact::dagger::RoundRecord| mact::dagger::RoundRecord {
        val_score: 0.0,
        val_success: 0.0,
        val_score_ensemble: None,
        validation_seconds: 0.0,
        validation_seconds_ensemble: None,
        ..r.clone()
    };
    assert_eq!(unjudged(&judged[0]), unjudged(r), "the round itself is kept");
    assert_ne!(judged[0].val_score, r.val_score, "judged on other seeds");
    assert!(judged[0].val_score_ensemble.is_some_and(f64::is_finite), "and with the ensemble");
    assert_eq!(dir.load().unwrap().unwrap().plan, revalidated);
    let csv = std::fs::read_to_string(dir.csv()).unwrap();
    assert!(csv.contains(&format!("{:.2}", judged[0].val_score)), "rounds.csv has the new score: {csv}");
    let other = DaggerPlan { steps: 41, ..revalidated };
    let refused = run(trained(), &out, &other, &servers, true, false, &Device::default());
    assert!(refused.unwrap_err().contains("another plan"));
}

fn dagger_command(out: &Path, servers: &str) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_mact"));
    c.args([
        "dagger",
        "--weights",
        "last",
        "--rounds",
        "2",
        "--episodes",
        "3",
        "--retrain-steps",
        "40",
        "--val-episodes",
        "1",
    ])
    .args(["--servers", servers, "--json", "--run"])
    .arg(trained())
    .arg("--out")
    .arg(out)
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    c
}

fn wait_for(what: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(240);
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_killed_run_resumes_in_the_round_it_stopped_in() {
    let _ = dataset();
    let out = temp_dir("dagger-resume");
    let mut child = dagger_command(&out, server()).spawn().unwrap();
    let data = DaggerDir(out.clone()).data();
    // Killed once round 1 has labelled an episode (round 0 finished, its record saved).
    wait_for("round 1's first episode", || Dataset::open(&data).is_ok_and(|d| d.episodes().len() > 3));
    child.kill().unwrap();
    child.wait().unwrap();
    let before = DaggerDir(out.clone()).load().unwrap().unwrap();
    assert_eq!(before.rounds.len(), 1);
    let resumed = dagger_command(&out, server()).arg("--resume").output().unwrap();
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    let after = DaggerDir(out.clone()).load().unwrap().unwrap();
    assert_eq!(after.rounds.len(), 2);
    assert_eq!(after.rounds[0], before.rounds[0], "round 0 is kept, not redone");
    let episodes: Vec<usize> = Dataset::open(&data).unwrap().episodes().iter().map(|e| e.index).collect();
    assert_eq!(episodes, (0..6).collect::<Vec<_>>());
}

#[test]
fn a_server_dying_mid_round_loses_no_labelled_episode() {
    let _ = dataset();
    let doomed = LocalServer::start().unwrap();
    let out = temp_dir("dagger-dead-server");
    let servers = format!("{},{}", doomed.address(), server());
    let child = dagger_command(&out, &servers).spawn().unwrap();
    let data = DaggerDir(out.clone()).data();
    wait_for("a first labelled episode", || Dataset::open(&data).is_ok_and(|d| !d.episodes().is_empty()));
    drop(doomed);
    let result = child.wait_with_output().unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let episodes: Vec<usize> = Dataset::open(&data).unwrap().episodes().iter().map(|e| e.index).collect();
    assert_eq!(episodes, (0..6).collect::<Vec<_>>(), "the dead server's episodes went to the other");
    let state = DaggerDir(out).load().unwrap().unwrap();
    assert_eq!(state.rounds.len(), 2);
}
