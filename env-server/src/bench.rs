//! In-process throughput benchmark of `step()` with rendering (the `tissue-scan bench` command).

use crate::{EnvConfig, EnvError, GpuContext, ResetOptions, TissueLibrary, TissueScanEnv};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One benchmark figure.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchResult {
    /// Wrist image side (pixels).
    pub size: u32,
    /// Steps timed.
    pub steps: usize,
    /// Steps per second of `step()` (move, queries, metric, RGB-D render and readback).
    pub steps_per_s: f64,
}

/// Times `steps` calls of `step()` on one raster environment with RGB-D rendering at
/// `size` x `size`, driven by the expert (its planning and the resets are not timed).
pub fn bench_inproc(library: Arc<TissueLibrary>, gpu: Arc<GpuContext>, size: u32, steps: usize) -> Result<BenchResult, EnvError> {
    let config = EnvConfig { task: "raster".parse()?, tissue: "all".parse()?, image_size: size, ..EnvConfig::default() };
    let mut env = TissueScanEnv::new(config, library)?.with_renderer(gpu);
    let mut seed = 0;
    env.reset(Some(seed), &ResetOptions::default())?;
    let mut timed = Duration::ZERO;
    for _ in 0..steps {
        let action = env.expert_action()?;
        let start = Instant::now();
        let result = env.step(&action)?;
        timed += start.elapsed();
        if result.truncated || result.terminated {
            seed += 1;
            env.reset(Some(seed), &ResetOptions::default())?;
        }
    }
    Ok(BenchResult { size, steps, steps_per_s: steps as f64 / timed.as_secs_f64() })
}
