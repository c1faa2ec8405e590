//! Training is reproducible: one seed, one run, also when the run is stopped and resumed, with
//! two data-parallel workers, dropout and augmentations all drawing; and a data-parallel step is
//! the single-worker step. Its own test binary, its tests one at a time ([`SERIAL`]), so no other
//! test draws from the backend's (process-wide) generator meanwhile.

use burn::optim::SgdConfig;
use burn::prelude::Device;
use mact::learn::config::TrainConfig;
use mact::learn::data::frames::FrameStore;
use mact::learn::data::normalise::Normalisation;
use mact::learn::data::windows::{AugmentScope, WindowSampler};
use mact::learn::kernels::TrainingOptimizer;
use mact::learn::model::MactConfig;
use mact::learn::model::resnet::{NormKind, ResNetConfig};
use mact::learn::step::{StepInput, Workers, train_step};
use mact::learn::training::{TrainOptions, train};
use mact::run::{RunDir, metrics};
use std::sync::Mutex;
mod common;

use common::{flatten, temp_dir};

/// `metrics.csv` without its wall-clock column: every loss, to the last digit written.
fn losses(run: &std::path::Path) -> Vec<String> {
    let rows = metrics::read(&RunDir(run.to_path_buf()).metrics()).unwrap();
    rows.iter().map(|r| format!("{} {} {} {} {:?}", r.epoch, r.step, r.train_l1, r.train_kl, r.val_l1)).collect()
}

/// The tiny run with everything random switched on: dropout, augmentations, two workers.
fn tiny_config(epochs: usize) -> TrainConfig {
    let mut config = common::tiny_config(epochs).with_augment(0.5).with_workers(2);
    config.model.dropout = 0.1;
    config
}

/// Every float parameter of `model` (BatchNorm's running statistics among them), in order.
fn floats(model: &mact::learn::model::Mact) -> Vec<f32> {
    use burn::module::{Module, ModuleVisitor, Param};
    struct All(Vec<f32>);
    impl ModuleVisitor for All {
        fn visit_float<const D: usize>(&mut self, param: &Param<burn::prelude::Tensor<D>>) {
            self.0.extend(param.val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
        }
    }
    let mut all = All(Vec::new());
    model.visit(&mut all);
    all.0
}

/// Held by each test: the backend's generator is the process's.
static SERIAL: Mutex<()> = Mutex::new(());

#[test]
fn a_resumed_run_repeats_an_uninterrupted_one_and_the_seed_decides() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let options = |resume| TrainOptions { resume, progress: false, device: Device::flex() };
    let fresh = options(false);
    let whole = temp_dir("determinism-whole");
    train(&whole, tiny_config(3), &fresh).unwrap();
    let split = temp_dir("determinism-split");
    train(&split, tiny_config(1), &fresh).unwrap();
    train(&split, tiny_config(3), &options(true)).unwrap();
    assert_eq!(losses(&split), losses(&whole), "stopped after epoch 1 and resumed vs uninterrupted");
    assert_eq!(losses(&whole).len(), 3, "one row per epoch: {:?}", losses(&whole));

    let other_seed = temp_dir("determinism-seed");
    train(&other_seed, tiny_config(3).with_seed(1), &fresh).unwrap();
    assert_ne!(losses(&other_seed), losses(&whole), "another seed, another run");
    for dir in [whole, split, other_seed] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn a_data_parallel_step_takes_the_single_worker_step() {
    // GroupNorm and no dropout: nothing depends on how the batch is split, so two workers must
    // give the one-worker gradients (the parts' losses add up to the batch's).
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex().autodiff();
    let config = MactConfig::new()
        .with_image_size(32)
        .with_history(3)
        .with_chunk(3)
        .with_d_model(32)
        .with_d_ff(64)
        .with_backbone(ResNetConfig::new(8).with_stages(2).with_norm(NormKind::Group))
        .with_n_heads(4)
        .with_encoder_layers(1)
        .with_cvae_layers(1)
        .with_dropout(0.0);
    let store = FrameStore::synthetic(32, 2, 12, 9);
    let norm = Normalisation {
        state_mean: [0.02, 0.0, 0.05],
        state_std: [0.02, 0.01, 0.01],
        offset_mean: [0.005, 0.0, 0.0],
        offset_std: [0.005; 3],
    };
    let sampler = WindowSampler {
        store: &store,
        norm: &norm,
        model: &config,
        memory_grad: true,
        share_frames: true,
        augment: 0.0,
        augment_scope: AugmentScope::Window,
        shift: 0,
    };
    // Uneven parts (4 + 3) and padded chunks at episode ends.
    let windows = [(0, 1), (0, 2), (0, 11), (1, 0), (1, 5), (1, 10), (1, 11)];
    let step = |workers: usize| {
        device.seed(7);
        let model = config.init(&device);
        // burn initialises parameters lazily, at first use: make both start from these weights.
        flatten(&model);
        let mut sgd = TrainingOptimizer::Burn(SgdConfig::new().init());
        let mut rng = tissue_scan_core::rng::Rng::new(1);
        let pool = Workers::new(workers);
        let input = StepInput::new(&sampler, &windows, &mut rng, pool.len(), model.latent_dim(), &device);
        let (model, stats) = train_step(model, &mut sgd, input, 1.0, 10.0, 3, &pool);
        (flatten(&model), stats)
    };
    let (one, one_stats) = step(1);
    let (two, two_stats) = step(2);
    assert!((one_stats.l1 - two_stats.l1).abs() < 1e-5, "l1 {} vs {}", one_stats.l1, two_stats.l1);
    assert!((one_stats.kl - two_stats.kl).abs() < 1e-4, "kl {} vs {}", one_stats.kl, two_stats.kl);
    let worst = one.iter().zip(&two).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "parameters after one SGD step differ by up to {worst}");
    device.seed(7);
    let untouched = flatten(&config.init(&device));
    assert_eq!(untouched.len(), one.len());
    assert!(one.iter().zip(&untouched).any(|(a, b)| (a - b).abs() > 1e-3), "the step moved the parameters");
}

/// With `ema_decay`, the moving average is what the run validates and evaluates: it is
/// checkpointed and resumed exactly, it is not the weights, and it leaves the weights' own
/// trajectory (the training losses) as it was.
#[test]
fn the_moving_average_is_resumed_exactly_and_is_what_the_run_evaluates() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let options = |resume| TrainOptions { resume, progress: false, device: Device::flex() };
    let averaged = |epochs| tiny_config(epochs).with_ema_decay(0.99);
    let whole = temp_dir("ema-whole");
    train(&whole, averaged(3), &options(false)).unwrap();
    let split = temp_dir("ema-split");
    train(&split, averaged(1), &options(false)).unwrap();
    train(&split, averaged(3), &options(true)).unwrap();
    assert_eq!(losses(&split), losses(&whole), "stopped after epoch 1 and resumed vs uninterrupted");
    let (whole_dir, split_dir) = (RunDir(whole.clone()), RunDir(split.clone()));
    let model = averaged(3).model;
    let values =
        |dir: &RunDir, path: std::path::PathBuf| floats(&dir.load_model_file(&model, &path, &Device::flex()).unwrap());
    let average = values(&whole_dir, whole_dir.ema_model());
    assert_eq!(average, values(&split_dir, split_dir.ema_model()), "the resumed average is the uninterrupted one");
    assert_ne!(average, values(&whole_dir, whole_dir.model()), "the average is not the weights");
    let (file, about) = whole_dir.weights_file(mact::run::Weights::Last, mact::run::ExecutionMode::Chunk).unwrap();
    assert_eq!(file, whole_dir.ema_model());
    assert!(about.contains("moving average"), "{about}");

    // The same run without the average: the same training losses, another validation L1.
    let plain = temp_dir("ema-plain");
    train(&plain, tiny_config(3), &options(false)).unwrap();
    let rows = |run: &std::path::Path| metrics::read(&RunDir(run.to_path_buf()).metrics()).unwrap();
    let (with, without) = (rows(&whole), rows(&plain));
    assert_eq!(with.len(), without.len());
    for (a, b) in with.iter().zip(&without) {
        assert_eq!((a.step, a.train_l1, a.train_kl), (b.step, b.train_l1, b.train_kl), "the weights train as before");
        assert_ne!(a.val_l1, b.val_l1, "validation judges the average (step {})", a.step);
    }
    assert!(!RunDir(plain.clone()).ema_model().exists());
    for dir in [whole, split, plain] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}
