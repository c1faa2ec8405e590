//! The network and its batches on the real burn backend: shared-frame batching is exact,
//! history is padded with the earliest frame, memory frames left untracked keep the loss and
//! train the backbone through the current frames only, a saved model loads to the same outputs.

mod common;

use burn::optim::{GradientsParams, SgdConfig};
use burn::prelude::*;
use common::flatten;
use mact::learn::data::frames::FrameStore;
use mact::learn::data::normalise::Normalisation;
use mact::learn::data::windows::{AugmentScope, WindowSampler};
use mact::learn::loss::{inference_l1, loss_with_noise, scalar};
use mact::learn::model::MactConfig;
use mact::learn::model::resnet::{NormKind, ResNetConfig};

fn small(history: usize, depth: bool) -> MactConfig {
    MactConfig::new()
        .with_image_size(32)
        .with_history(history)
        .with_chunk(3)
        .with_d_model(32)
        .with_d_ff(64)
        .with_backbone(ResNetConfig::new(8).with_stages(2).with_norm(NormKind::Group))
        .with_n_heads(4)
        .with_encoder_layers(1)
        .with_cvae_layers(1)
        .with_dropout(0.0)
        .with_depth(depth)
}

fn store(size: usize) -> FrameStore {
    FrameStore::synthetic(size, 2, 12, 9)
}

fn norm() -> Normalisation {
    Normalisation {
        state_mean: [0.02, 0.0, 0.05],
        state_std: [0.02, 0.01, 0.01],
        offset_mean: [0.005, 0.0, 0.0],
        offset_std: [0.005; 3],
    }
}

#[test]
fn shared_frame_batches_give_the_naive_loss_and_gradients() {
    let device = Device::flex().autodiff();
    let config = small(4, true);
    let model = config.init(&device);
    let store = store(32);
    let norm = norm();
    // Overlapping windows, one at an episode's start (padded history), one near its end.
    let windows = [(0, 5), (0, 6), (0, 7), (1, 0), (1, 1), (1, 11)];
    let sampler = |share| WindowSampler {
        store: &store,
        norm: &norm,
        model: &config,
        memory_grad: true,
        share_frames: share,
        augment: 0.0,
        augment_scope: AugmentScope::Window,
        shift: 0,
    };
    let naive = sampler(false).batch(&windows, None, &device);
    let shared = sampler(true).batch(&windows, None, &device);
    assert_eq!(naive.frames, 24);
    assert_eq!(shared.frames, 6 + 2 + 4, "frames 2..=7 of episode 0, 0..=1 and 8..=11 of episode 1");
    assert!(shared.frames < naive.frames);
    let noise = Tensor::<2>::random([windows.len(), 32], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
    let (loss_naive, ..) = loss_with_noise(&model, &naive, 10.0, noise.clone());
    let (loss_shared, ..) = loss_with_noise(&model, &shared, 10.0, noise);
    let (a, b) = (scalar(loss_naive.clone()), scalar(loss_shared.clone()));
    assert!((a - b).abs() < 1e-5, "loss naive {a} shared {b}");
    // Gradients through one SGD step of rate 1: new = old - grad.
    let before = flatten(&model);
    let mut sgd = SgdConfig::new().init();
    let step = |loss: Tensor<1>, sgd: &mut burn::optim::ModuleOptimizer| {
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        flatten(&sgd.step(1.0, model.clone(), grads))
    };
    let after_naive = step(loss_naive, &mut sgd);
    let after_shared = step(loss_shared, &mut SgdConfig::new().init());
    let mut worst = 0.0f32;
    let mut nonzero = 0;
    for ((b, n), s) in before.iter().zip(&after_naive).zip(&after_shared) {
        let (gn, gs) = (b - n, b - s);
        worst = worst.max((gn - gs).abs() / gn.abs().max(1.0));
        nonzero += (gn != 0.0) as usize;
    }
    assert!(nonzero > before.len() / 2, "most parameters get a gradient ({nonzero} of {})", before.len());
    assert!(worst < 1e-5, "gradients differ by {worst}");
}

#[test]
fn untracked_memory_frames_keep_the_loss_and_train_the_backbones_through_current_frames_only() {
    let device = Device::flex().autodiff();
    // GroupNorm: a frame's features do not depend on the frames beside it, so the forward pass
    // is the same whichever frames are tracked.
    let config = small(4, true).with_frame_stride(2);
    let model = config.init(&device);
    let store = store(32);
    let norm = norm();
    let windows = [(0, 5), (0, 6), (1, 0), (1, 11)];
    let sampler = |memory_grad| WindowSampler {
        store: &store,
        norm: &norm,
        model: &config,
        memory_grad,
        share_frames: true,
        augment: 0.0,
        augment_scope: AugmentScope::Window,
        shift: 0,
    };
    let (tracked, untracked) =
        (sampler(true).batch(&windows, None, &device), sampler(false).batch(&windows, None, &device));
    assert_eq!(tracked.tracked_frames, tracked.frames);
    assert_eq!(untracked.frames, tracked.frames, "the same distinct frames");
    // Frames 0 1 3 5 and 0 2 4 6 of episode 0, 0 0 0 0 and 5 7 9 11 of episode 1: twelve
    // distinct, four of them current.
    assert_eq!(tracked.frames, 12);
    assert_eq!(untracked.tracked_frames, 4, "one current frame per window, listed first");
    let noise = Tensor::<2>::random([windows.len(), 32], burn::tensor::Distribution::Normal(0.0, 1.0), &device);
    let (loss_tracked, ..) = loss_with_noise(&model, &tracked, 10.0, noise.clone());
    let (loss_untracked, ..) = loss_with_noise(&model, &untracked, 10.0, noise);
    let (a, b) = (scalar(loss_tracked.clone()), scalar(loss_untracked.clone()));
    assert!((a - b).abs() < 1e-5, "loss tracked {a} untracked {b}");
    let before = flatten(&model);
    let step = |loss: Tensor<1>| {
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        flatten(&SgdConfig::new().init().step(1.0, model.clone(), grads))
    };
    let (after_tracked, after_untracked) = (step(loss_tracked), step(loss_untracked));
    // The backbones and their projections come first in the module (RGB, then depth).
    let backbone = flatten(&config.backbone.init(&device)).len();
    let projection = config.backbone.out_channels() * config.d_model + config.d_model;
    let image_encoders = 2 * (backbone + projection);
    let differs: Vec<usize> = (0..before.len())
        .filter(|&i| {
            let (gt, gu) = (before[i] - after_tracked[i], before[i] - after_untracked[i]);
            (gt - gu).abs() > 1e-5 * gt.abs().max(1.0)
        })
        .collect();
    assert!(!differs.is_empty(), "the memory frames' gradient into the backbones is gone");
    assert!(
        differs.iter().all(|&i| i < image_encoders),
        "only the image encoders' gradients change, not the transformer's: index {:?} of {image_encoders}",
        differs.iter().find(|&&i| i >= image_encoders)
    );
    let backbone_moves = (0..image_encoders).filter(|&i| before[i] != after_untracked[i]).count();
    assert!(backbone_moves > image_encoders / 2, "the current frames still train the backbones ({backbone_moves})");
}

#[test]
fn history_before_the_episode_start_repeats_its_first_frame() {
    let device = Device::flex();
    let store = store(32);
    let norm = norm();
    let model = small(4, false);
    let sampler = WindowSampler {
        store: &store,
        norm: &norm,
        model: &model,
        memory_grad: true,
        share_frames: false,
        augment: 0.0,
        augment_scope: AugmentScope::Window,
        shift: 0,
    };
    let batch = sampler.batch(&[(1, 1)], None, &device);
    let rows: Vec<Vec<f32>> =
        (0..4).map(|i| batch.rgb.clone().narrow(0, i, 1).into_data().try_to_vec::<f32>().unwrap()).collect();
    assert_eq!(rows[0], rows[1]);
    assert_eq!(rows[1], rows[2]);
    assert_ne!(rows[2], rows[3], "the newest frame is frame 1");
    let first = sampler.batch(&[(1, 0)], None, &device);
    assert_eq!(first.rgb.narrow(0, 3, 1).into_data().try_to_vec::<f32>().unwrap(), rows[0], "earliest = frame 0");
    // The chunk past the end is padded and masked.
    let end = sampler.batch(&[(0, 11)], None, &device);
    assert_eq!(end.mask.into_data().try_to_vec::<f32>().unwrap(), vec![1.0, 0.0, 0.0]);
}

#[test]
fn a_saved_model_loads_to_identical_outputs() {
    let device = Device::flex();
    let config = small(3, false);
    let model = config.init(&device);
    let dir = std::env::temp_dir().join(format!("mact-save-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.bpk");
    model.clone().save_file(&path).unwrap();
    let loaded = config.init(&device).try_load_file(&path).unwrap();
    let store = store(32);
    let norm = norm();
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
    let batch = sampler.batch(&[(0, 2), (1, 9)], None, &device);
    let fresh = config.init(&device);
    assert_ne!(inference_l1(&fresh, &batch), inference_l1(&model, &batch), "two inits differ");
    assert_eq!(inference_l1(&loaded, &batch), inference_l1(&model, &batch));
    // A checkpoint of another shape is refused, not silently loaded.
    assert!(small(5, true).init(&device).try_load_file(&path).is_err());
    std::fs::remove_dir_all(dir).unwrap();
}
