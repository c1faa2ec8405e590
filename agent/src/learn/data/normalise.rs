//! Position normalisation: the tip by the datasets' statistics, predicted targets as offsets
//! from the current tip. Computed once per run and saved in its config.

use super::frames::{DataError, FrameStore};
use crate::demos::dataset::meta::read_stats;
use std::path::PathBuf;

/// How positions are normalised: the tip by the datasets' `stats.json`, predicted actions as
/// offsets from the current tip by statistics of the training windows.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalisation {
    /// Tip position mean (m), from stats.json.
    pub state_mean: [f32; 3],
    /// Tip position std (m), from stats.json.
    pub state_std: [f32; 3],
    /// Mean of `action[t + k] - state[t]` (m) over training windows, k < K.
    pub offset_mean: [f32; 3],
    /// Std of the same.
    pub offset_std: [f32; 3],
}

impl Normalisation {
    /// State statistics pooled from each dataset's `meta/stats.json` (weighted by frame count),
    /// offset statistics from `train` episodes of `store`.
    pub fn compute(roots: &[PathBuf], store: &FrameStore, train: &[usize], chunk: usize) -> Result<Self, DataError> {
        let (mut n, mut sum, mut sq) = (0.0f64, [0.0f64; 3], [0.0f64; 3]);
        for root in roots {
            let stats = read_stats(root)?.state;
            let (mean, std, count) = (&stats.mean, &stats.std, stats.count as f64);
            n += count;
            for i in 0..3 {
                sum[i] += mean[i] * count;
                sq[i] += (std[i].powi(2) + mean[i].powi(2)) * count;
            }
        }
        let state_mean = sum.map(|s| s / n);
        let state_std: [f64; 3] = std::array::from_fn(|i| (sq[i] / n - state_mean[i].powi(2)).max(1e-12).sqrt());
        let (mut m, mut s2, mut count) = ([0.0f64; 3], [0.0f64; 3], 0.0f64);
        for &e in train {
            let ep = &store.episodes[e];
            for &t in &ep.steps {
                for (target, _) in (0..chunk).map(|k| ep.target(t, k)).filter(|(_, real)| *real) {
                    for i in 0..3 {
                        let d = (target[i] - ep.state[t][i]) as f64;
                        m[i] += d;
                        s2[i] += d * d;
                    }
                    count += 1.0;
                }
            }
        }
        let offset_mean = m.map(|v| v / count.max(1.0));
        let offset_std: [f64; 3] =
            std::array::from_fn(|i| (s2[i] / count.max(1.0) - offset_mean[i].powi(2)).max(1e-12).sqrt());
        let f = |a: [f64; 3]| a.map(|v| v as f32);
        Ok(Normalisation {
            state_mean: f(state_mean),
            state_std: f(state_std),
            offset_mean: f(offset_mean),
            offset_std: f(offset_std),
        })
    }

    /// Normalised tip position.
    pub fn state(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| (p[i] - self.state_mean[i]) / self.state_std[i])
    }

    /// Normalised target offset of `target` from the tip `from`.
    pub fn offset(&self, target: [f32; 3], from: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| (target[i] - from[i] - self.offset_mean[i]) / self.offset_std[i])
    }

    /// The absolute target that normalised offset `o` from tip `from` means.
    pub fn target(&self, o: [f32; 3], from: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| from[i] + o[i] * self.offset_std[i] + self.offset_mean[i])
    }
}
