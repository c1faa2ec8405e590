//! Train and inference cannot drift apart silently: a recorded episode fed through
//! `Policy::act` step by step (PNG frames at the recording's size, the history buffer, padding,
//! resizing, normalisation) predicts the same chunks as the training path's batched inference
//! on the same windows. The policy encodes each frame once and keeps its features for the
//! steps its memory spans, the batch recomputes every frame of every window: agreeing, they show
//! the cache exact, with consecutive memory frames, with a stride and with past tip positions.

mod common;

use burn::prelude::*;
use mact::demos::dataset::Dataset;
use mact::eval::policy::{Execution, Policy, PolicyInput};
use mact::learn::data::frames::FrameStore;
use mact::learn::data::normalise::Normalisation;
use mact::learn::data::windows::{AugmentScope, WindowSampler};
use mact::learn::loss::inference_chunks;
use mact::learn::model::MactConfig;
use mact::learn::training::split;
use tissue_scan_core::image_io::decode_png;

use common::{SIZE, tiny_config};

#[test]
fn a_recorded_episode_through_the_policy_predicts_the_training_paths_chunks() {
    // T = 3 over K = 3: the first two steps exercise the padding with the first frame.
    replay(|m| m.with_history(3));
}

#[test]
fn a_strided_memory_through_the_policy_predicts_the_training_paths_chunks() {
    // Frames t, t - 2, t - 4: the first four steps pad with the first frame.
    replay(|m| m.with_history(3).with_frame_stride(2));
}

#[test]
fn past_positions_through_the_policy_predict_the_training_paths_chunks() {
    // Tips t - 3, t - 6, t - 9, t - 12 as tokens beside two frames.
    replay(|m| m.with_history(2).with_position_history(4).with_position_stride(3));
}

fn replay(memory: impl FnOnce(MactConfig) -> MactConfig) {
    let device = Device::flex();
    device.seed(11);
    let mut config = tiny_config(1);
    config.model = memory(config.model);
    config.source_image_size = SIZE as usize;
    let data = config.data.clone();
    let store = FrameStore::load(&data, config.model.image_size, false).unwrap();
    let (train, _) = split(store.episodes.len(), config.val_fraction, config.seed);
    let norm = Normalisation::compute(&data, &store, &train, config.model.chunk).unwrap();
    let model = config.model.init(&device);

    let episode = 1;
    let sampler = WindowSampler {
        store: &store,
        norm: &norm,
        model: &config.model,
        memory_grad: config.memory_grad,
        share_frames: true,
        augment: 0.0,
        augment_scope: AugmentScope::Window,
        shift: 0,
    };
    let steps = store.episodes[episode].len();
    let windows: Vec<(usize, usize)> = (0..steps).map(|t| (episode, t)).collect();
    let batch = sampler.batch(&windows, None, &device);
    let predicted: Vec<f32> =
        inference_chunks(&model, &batch).into_data().convert::<f32>().try_to_vec::<f32>().unwrap();

    let recorded = Dataset::open(&data[0]).unwrap().read_episode(episode).unwrap();
    assert_eq!(recorded.frames.len(), steps);
    let images: Vec<Vec<u8>> = recorded.frames.iter().map(|f| decode_png(&f.rgb_png).unwrap().data).collect();
    let k = config.model.chunk;
    // The largest gap (m) between the policy's chunks and the batch's when the policy at step t
    // is shown the image of step t - lag.
    let worst_gap = |lag: usize| {
        let mut policy = Policy::new(model.clone(), config.clone(), norm.clone(), Execution::FirstAction, &device);
        let mut worst = 0.0f32;
        for (t, frame) in recorded.frames.iter().enumerate() {
            let input = PolicyInput {
                position: frame.state,
                rgb: &images[t.saturating_sub(lag)],
                depth: None,
                side: SIZE as usize,
            };
            policy.act(&input).unwrap();
            let acted = policy.last_chunk().unwrap();
            for (i, target) in acted.iter().enumerate().take(k) {
                let o = &predicted[(t * k + i) * 3..(t * k + i) * 3 + 3];
                let expected = norm.target([o[0], o[1], o[2]], frame.state);
                for axis in 0..3 {
                    worst = worst.max((target[axis] - expected[axis]).abs());
                }
            }
        }
        worst
    };
    // 1 µm is float rounding between a batch of windows and one window at a time; a wrong frame
    // order, padding, resize or normalisation moves the targets far more, as a history one step
    // behind shows.
    let aligned = worst_gap(0);
    assert!(aligned < 1e-6, "the policy and the training inference differ by up to {aligned} m");
    let behind = worst_gap(1);
    assert!(behind > 100.0 * aligned.max(1e-7), "a history one step behind went unnoticed: {behind} m");
}
