//! The GPU path is built and runs: with `--features wgpu`, the trainer takes 3 steps and the
//! policy acts 10 steps on burn's wgpu backend (Mesa's lavapipe where there is no GPU: slow but
//! real), so a user with a GPU is not the first to compile it. `bash scripts/check-wgpu.sh`
//! (the test command's last step) builds and runs it; without the feature this file holds no
//! test.
#![cfg(feature = "wgpu")]

mod common;

use burn::prelude::*;
use burn::tensor::DeviceKind;
use mact::demos::dataset::Dataset;
use mact::eval::policy::{Execution, Policy, PolicyInput};
use mact::learn::kernels::flex::on_flex;
use mact::learn::training::{TrainOptions, train};
use mact::run::Weights;
use tissue_scan_core::image_io::decode_png;

use common::{SIZE, temp_dir, tiny_config};

#[test]
fn three_training_steps_and_ten_policy_steps_on_wgpu() {
    let device = Device::wgpu(DeviceKind::DefaultDevice);
    assert!(!on_flex(&device), "a wgpu device, not the CPU backend");
    let out = temp_dir("wgpu");
    let mut config = tiny_config(1);
    config.max_steps = 3;
    config.workers = 1;
    config.source_image_size = SIZE as usize;
    let data = config.data[0].clone();
    let summary =
        train(&out, config, &TrainOptions { resume: false, progress: false, device: device.clone() }).unwrap();
    assert_eq!(summary.steps, 3);
    assert!(summary.last_l1.is_finite() && summary.last_l1 > 0.0, "training L1 {}", summary.last_l1);

    let mut policy = Policy::load(&out, Weights::Last, Execution::FirstAction, &device).unwrap();
    let episode = Dataset::open(&data).unwrap().read_episode(0).unwrap();
    for frame in episode.frames.iter().take(10) {
        let rgb = decode_png(&frame.rgb_png).unwrap().data;
        let input = PolicyInput { position: frame.state, rgb: &rgb, depth: None, side: SIZE as usize };
        let target = policy.act(&input).unwrap();
        assert!(target.iter().all(|v| v.is_finite()), "a target off the chart: {target:?}");
    }
    std::fs::remove_dir_all(out).unwrap();
}
