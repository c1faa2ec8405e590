//! Real training on a real recorded dataset (recorded through a server on loopback), then the
//! trained policy driving that server; and the errors a user meets on the way.

use burn::prelude::Device;
use mact::collect::{CollectOptions, collect};
use mact::data::cache_path;
use mact::dataset::Recording;
use mact::eval::{Agent, EvalError, evaluate};
use mact::model::MactConfig;
use mact::model::resnet::{NormKind, ResNetConfig};
use mact::policy::{Execution, Policy, PolicyError};
use mact::training::{RunDir, TrainConfig, TrainError, TrainOptions, train};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use tissue_scan_client::{ClientOptions, LocalServer};
use tissue_scan_core::EnvConfig;
mod common;

use common::{server, temp_dir};

const STEPS: u32 = 60;
const SIZE: u32 = 48;

/// Four raster episodes at 48 px, recorded once per test binary.
fn dataset() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = temp_dir("train-data").join("raster");
        let recording = Recording {
            task: "raster".into(),
            tissue: "liver".into(),
            dynamic: false,
            image_size: SIZE,
            episode_steps: STEPS,
            seed: 0,
        };
        collect(server(), &dir, &CollectOptions { recording, episodes: 4, workers: 2, progress: false }).unwrap();
        dir
    })
}

fn tiny() -> MactConfig {
    MactConfig::new(32, 2, 3, 32, 64, ResNetConfig::new(8).with_stages(3).with_norm(NormKind::Batch))
        .with_n_heads(4)
        .with_encoder_layers(2)
        .with_cvae_layers(1)
        .with_dropout(0.0)
}

fn config(epochs: usize) -> TrainConfig {
    TrainConfig::new(tiny(), 16, vec![dataset().to_path_buf()], 0)
        .with_epochs(epochs)
        .with_lr(1e-3)
        .with_augment(0.0)
        .with_val_fraction(0.25)
}

fn options() -> TrainOptions {
    TrainOptions { resume: false, progress: false, device: Device::flex() }
}

#[test]
fn training_drives_the_l1_down_and_the_policy_drives_the_server() {
    let run = temp_dir("train-run");
    let summary = train(&run, config(60), &options()).unwrap();
    assert_eq!(summary.epochs, 60);
    let ratio = summary.first_l1 / summary.last_l1;
    println!(
        "train L1 {:.4} -> {:.4} ({ratio:.1}x), validation {:?}",
        summary.first_l1, summary.last_l1, summary.val_l1
    );
    assert!(ratio >= 5.0, "L1 fell only {ratio:.2}x");
    let dir = RunDir(run.clone());
    let metrics = std::fs::read_to_string(dir.metrics()).unwrap();
    let with_val = |text: &str| text.lines().skip(1).filter(|l| !l.ends_with(',')).count();
    assert_eq!(with_val(&metrics), 60, "one row with the validation L1 per epoch");
    assert!(run.join("loss.png").exists() && dir.model().exists() && cache_path(dataset(), 32).exists());
    let saved = dir.load_config().unwrap();
    assert_eq!(saved.model.history, 2);
    assert_eq!(saved.source_image_size, SIZE as usize);
    assert!(saved.normalisation.is_some());

    // Resuming continues the same run where it stopped.
    let resumed = train(&run, config(62), &TrainOptions { resume: true, ..options() }).unwrap();
    assert_eq!(resumed.epochs, 62);
    assert_eq!(with_val(&std::fs::read_to_string(dir.metrics()).unwrap()), 62);
    // Without --resume an existing run is refused, not overwritten.
    let err = train(&run, config(1), &options()).unwrap_err().to_string();
    assert!(err.contains("--resume"), "{err}");

    // The policy drives the real server for a whole episode, with and without the ensemble.
    let env = EnvConfig {
        task: "raster".parse().unwrap(),
        image_size: SIZE,
        max_episode_steps: Some(STEPS),
        ..EnvConfig::default()
    };
    for execution in [Execution::FirstAction, Execution::TemporalEnsemble { alpha: 0.1 }] {
        let mut agent = Agent::Policy(Box::new(Policy::load(&run, execution, &Device::flex()).unwrap()));
        let results =
            evaluate(server(), ClientOptions::default(), &env, &mut agent, 1, 1000, false, &mut |_| ()).unwrap();
        assert_eq!(results[0].info.step, STEPS);
        assert!(results[0].info.score.is_finite());
    }

    // An image size the checkpoint was not trained on: a clear error, no episode.
    let wrong = EnvConfig { image_size: 64, ..env.clone() };
    let mut agent = Agent::Policy(Box::new(Policy::load(&run, Execution::FirstAction, &Device::flex()).unwrap()));
    let (done, err) =
        evaluate(server(), ClientOptions::default(), &wrong, &mut agent, 1, 1000, false, &mut |_| ()).unwrap_err();
    assert!(done.is_empty());
    assert!(
        matches!(err, EvalError::Policy(PolicyError::Observation(_))) && err.to_string().contains("48 px"),
        "{err}"
    );

    // A checkpoint from another config is refused, naming the file.
    let mut other = saved.clone();
    other.model.d_model = 64;
    std::fs::write(dir.config(), serde_json::to_string(&other).unwrap()).unwrap();
    let err = Policy::load(&run, Execution::FirstAction, &Device::flex()).err().unwrap().to_string();
    assert!(err.contains("model.bpk") && err.contains("config"), "{err}");
    std::fs::remove_dir_all(run).unwrap();
}

#[test]
fn missing_or_foreign_dataset_folders_are_named() {
    let missing = temp_dir("train-missing");
    let err =
        train(&temp_dir("train-run-missing"), TrainConfig { data: vec![missing.clone()], ..config(1) }, &options())
            .unwrap_err();
    assert!(matches!(err, TrainError::Data(_)) && err.to_string().contains(&missing.display().to_string()), "{err}");
    let foreign = temp_dir("train-foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "hello").unwrap();
    let err =
        train(&temp_dir("train-run-foreign"), TrainConfig { data: vec![foreign.clone()], ..config(1) }, &options())
            .unwrap_err()
            .to_string();
    assert!(err.contains("notes.txt") || err.contains(&foreign.display().to_string()), "{err}");
    let not_a_run = temp_dir("train-not-a-run");
    std::fs::create_dir_all(&not_a_run).unwrap();
    let err = Policy::load(&not_a_run, Execution::FirstAction, &Device::flex()).err().unwrap().to_string();
    assert!(err.contains("config.json"), "{err}");
}

#[test]
fn a_server_that_dies_mid_eval_is_named_and_finished_episodes_are_kept() {
    let local = LocalServer::start().unwrap();
    let address = local.address().to_string();
    let pid = local.pid();
    let env = EnvConfig {
        task: "raster".parse().unwrap(),
        image_size: 32,
        max_episode_steps: Some(20),
        ..EnvConfig::default()
    };
    let mut kill_after_two = |r: &mact::eval::EpisodeResult| {
        if r.index == 1 {
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        }
    };
    let (done, err) =
        evaluate(&address, ClientOptions::default(), &env, &mut Agent::StayStill, 5, 0, false, &mut kill_after_two)
            .unwrap_err();
    assert_eq!(done.len(), 2, "the two finished episodes are reported");
    assert!(err.to_string().contains(&address), "{err}");
    drop(local);
}
