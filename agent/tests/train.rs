//! Real training on a real recorded dataset (recorded through a server on loopback), then the
//! trained policy driving that server; and the errors a user meets on the way.

use burn::prelude::Device;
use mact::eval::jobs::{JobOptions, PolicySpec};
use mact::eval::part::Shard;
use mact::eval::policy::{Execution, ExecutionMode, Policy};
use mact::eval::validation::ValidationRollouts;
use mact::learn::config::TrainConfig;
use mact::learn::data::frames::cache_path;
use mact::learn::training::{TrainError, TrainOptions, prepare, train, train_judged};
use mact::run::{RunDir, Weights};
use tissue_scan_client::ClientOptions;
mod common;

use common::{SIZE, STEPS, dataset, server, temp_dir, tiny_config};

fn config(epochs: usize) -> TrainConfig {
    tiny_config(epochs)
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
    let with_val = || mact::run::metrics::read(&dir.metrics()).unwrap().iter().filter(|r| r.val_l1.is_some()).count();
    assert_eq!(with_val(), 60, "one row with the validation L1 per epoch");
    // ... and its error per chunk step in millimetres, K = 3 of them.
    let rows = mact::run::metrics::read(&dir.metrics()).unwrap();
    let last = rows.iter().rfind(|r| r.val_l1.is_some()).unwrap();
    assert!(last.val_mm.len() == 3 && last.val_mm.iter().all(|v| v.is_finite() && *v > 0.0), "{last:?}");
    assert!(run.join("loss.png").exists() && dir.model().exists() && cache_path(dataset(), 32).exists());
    let saved = dir.load_config().unwrap();
    assert_eq!(saved.model.history, 2);
    assert_eq!(saved.source_image_size, SIZE as usize);
    assert!(saved.normalisation.is_some());

    // Resuming continues the same run where it stopped.
    let resumed = train(&run, config(62), &TrainOptions { resume: true, ..options() }).unwrap();
    assert_eq!(resumed.epochs, 62);
    assert_eq!(with_val(), 62);
    // Without --resume an existing run is refused, not overwritten.
    let err = train(&run, config(1), &options()).unwrap_err().to_string();
    assert!(err.contains("--resume"), "{err}");

    // The policy drives the real server for whole episodes, with and without the ensemble.
    let options = JobOptions {
        sessions_per_server: 1,
        client: ClientOptions::default(),
        progress: false,
        pictures: 0,
        pictures_dir: None,
    };
    for execution in [Execution::FirstAction, Execution::TemporalEnsemble { alpha: 0.1 }] {
        let spec = PolicySpec::Run { dir: run.clone(), weights: Weights::Last, execution };
        let mut job = spec.job(("raster", "liver", false), None, 1, 1000).unwrap();
        job.max_episode_steps = Some(STEPS);
        assert_eq!(job.image_size, SIZE, "the environment renders what the policy was trained on");
        let agent = || spec.agent(&Device::flex());
        let part =
            mact::eval::jobs::run(&job, Shard::WHOLE, &[server().to_string()], &agent, &options, &|_| ()).unwrap();
        assert_eq!(part.episodes[0].steps, STEPS);
        assert!(part.episodes[0].score.is_finite() && part.missing.is_empty());
    }

    // An image size the checkpoint was not trained on: a clear error, no episode.
    let spec = PolicySpec::Run { dir: run.clone(), weights: Weights::Last, execution: Execution::FirstAction };
    let err = spec.job(("raster", "liver", false), Some(64), 1, 1000).unwrap_err().to_string();
    assert!(err.contains("--image-size") && err.contains("48 px"), "{err}");

    // A checkpoint from another config is refused, naming the file.
    let mut other = saved.clone();
    other.model.d_model = 64;
    std::fs::write(dir.config(), serde_json::to_string(&other).unwrap()).unwrap();
    let err = Policy::load(&run, Weights::Last, Execution::FirstAction, &Device::flex()).err().unwrap().to_string();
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
    let err =
        Policy::load(&not_a_run, Weights::Last, Execution::FirstAction, &Device::flex()).err().unwrap().to_string();
    assert!(err.contains("config.json"), "{err}");
}

#[test]
fn validation_rollouts_log_a_score_and_keep_the_best_weights() {
    let run = temp_dir("train-rollouts");
    let servers = [server().to_string()];
    let options = options();
    // Validation seeds over the demonstrations' (0..4) are refused, naming the flag and the data.
    let overlapping = config(1).with_rollout_every(10).with_rollout_seed(2).with_rollout_episodes(2);
    let prepared = prepare(&temp_dir("train-rollouts-overlap"), overlapping, &options).unwrap();
    let err = ValidationRollouts::new(&prepared.config, &servers, &options.device).err().unwrap();
    assert!(err.contains("--val-seed") && err.contains("seed 2"), "{err}");
    let into_evaluation = config(1).with_rollout_every(10).with_rollout_seed(995).with_rollout_episodes(10);
    let prepared = prepare(&temp_dir("train-rollouts-eval"), into_evaluation, &options).unwrap();
    let err = ValidationRollouts::new(&prepared.config, &servers, &options.device).err().unwrap();
    assert!(err.contains("--val-seed") && err.contains("1000"), "{err}");

    // Two epochs of 12 steps, a check every 10 steps and at the end: steps 10, 20 and 24.
    let config = config(2)
        .with_rollout_every(10)
        .with_rollout_episodes(2)
        .with_rollout_execution(ExecutionMode::Chunk)
        .with_rollout_also(vec![ExecutionMode::Ensemble]);
    let prepared = prepare(&run, config, &options).unwrap();
    let mut judge = ValidationRollouts::new(&prepared.config, &servers, &options.device).unwrap();
    let summary = train_judged(prepared, &options, Some(&mut judge)).unwrap();
    let dir = RunDir(run.clone());
    let rows = mact::run::metrics::read(&dir.metrics()).unwrap();
    let scored: Vec<(u64, f64)> = rows.iter().filter_map(|r| Some((r.step, r.rollout_score?))).collect();
    assert_eq!(scored.iter().map(|s| s.0).collect::<Vec<_>>(), [10, 20, 24], "{rows:?}");
    let best = dir.best_record().expect("best/ written");
    let top = scored.iter().map(|s| s.1).fold(f64::NEG_INFINITY, f64::max);
    assert!((best.score - top).abs() < 1e-3 && summary.best_rollout_score == Some(best.score), "{best:?} {scored:?}");
    assert_eq!((best.episodes, best.seed, best.execution), (2, 700, ExecutionMode::Chunk));
    // The ensemble validated too, its best kept apart and taken by a policy executed so.
    let (ensemble_dir, ensemble) = dir.best_for(ExecutionMode::Ensemble).expect("the ensemble's best");
    assert_eq!((ensemble_dir, ensemble.execution), (dir.best_also(ExecutionMode::Ensemble), ExecutionMode::Ensemble));
    assert_eq!(dir.state().unwrap().best_also.get(&ExecutionMode::Ensemble), Some(&ensemble.score));
    assert_eq!(dir.best_for(ExecutionMode::Chunk).unwrap().0, dir.best(), "chunk: the run's own best");
    assert_eq!(dir.best_for(ExecutionMode::First).unwrap().0, dir.best(), "no best of its own: best/");
    let te = PolicySpec::Run {
        dir: run.clone(),
        weights: Weights::Best,
        execution: Execution::TemporalEnsemble { alpha: 0.01 },
    };
    let te_job = te.job(("raster", "liver", false), None, 1, 1000).unwrap();
    assert!(te_job.weights.as_deref().unwrap().ends_with("ensemble)"), "{:?}", te_job.weights);
    // The rollouts' time is training time.
    assert!(rows.last().unwrap().seconds > 0.0);

    // Evaluation takes the best weights by default and says so; `last` the newest checkpoint.
    let spec = |weights| PolicySpec::Run { dir: run.clone(), weights, execution: Execution::Chunk };
    let job = spec(Weights::Best).job(("raster", "liver", false), None, 1, 1000).unwrap();
    assert!(job.weights.as_deref().unwrap().starts_with(&format!("best (step {}", best.step)), "{:?}", job.weights);
    let last = spec(Weights::Last).job(("raster", "liver", false), None, 1, 1000).unwrap();
    assert_eq!(last.weights.as_deref(), Some("last (step 24)"));
    assert_eq!(last.checkpoint.as_deref(), Some(dir.fingerprint().unwrap().as_str()));
    Policy::load(&run, Weights::Best, Execution::Chunk, &Device::flex()).unwrap();
    std::fs::remove_dir_all(run).unwrap();
}
