//! Training is reproducible: one seed, one run, also when the run is stopped and resumed. Its own
//! test binary, so no other test draws from the backend's (process-wide) generator meanwhile.

use burn::prelude::Device;
use mact::learn::training::{TrainOptions, train};
use mact::run::RunDir;
mod common;

use common::{temp_dir, tiny_config};

/// `metrics.csv` without its wall-clock column: every loss, to the last digit written.
fn losses(run: &std::path::Path) -> Vec<String> {
    let text = std::fs::read_to_string(RunDir(run.to_path_buf()).metrics()).unwrap();
    let drop_seconds =
        |l: &str| l.split(',').enumerate().filter(|(i, _)| *i != 2).map(|(_, f)| f).collect::<Vec<_>>().join(",");
    text.lines().skip(1).map(drop_seconds).collect()
}

#[test]
fn a_resumed_run_repeats_an_uninterrupted_one_and_the_seed_decides() {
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
