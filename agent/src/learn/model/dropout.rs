//! Dropout whose masks come from a generator of the calling thread, seeded by the training
//! loop per step and per data-parallel worker. burn's own dropout draws from the backend's one
//! process-wide generator, so two workers running forward at once would interleave their draws
//! and no two runs with the same seed would be alike.

use burn::prelude::*;
use std::cell::RefCell;
use tissue_scan_core::rng::Rng;

thread_local! {
    static MASKS: RefCell<Rng> = RefCell::new(Rng::new(0));
}

/// Seeds this thread's dropout masks (each training step, each worker).
pub fn seed_thread(seed: u64) {
    MASKS.with(|rng| *rng.borrow_mut() = Rng::new(seed));
}

/// Inverted dropout: in training (an autodiff device) each value is zeroed with probability
/// `prob` and the rest scaled by `1 / (1 - prob)`; the identity in inference.
#[derive(Module, Debug)]
pub struct Dropout {
    prob: f64,
}

impl Dropout {
    /// Drops with probability `prob` (in `[0, 1)`).
    pub fn new(prob: f64) -> Self {
        assert!(prob.is_finite() && (0.0..1.0).contains(&prob), "dropout probability {prob} not in [0, 1)");
        Dropout { prob }
    }

    /// Applies the dropout (see [`Dropout`]).
    pub fn forward<const D: usize>(&self, input: Tensor<D>) -> Tensor<D> {
        if self.prob == 0.0 || !input.device().is_autodiff() {
            return input;
        }
        let shape = input.shape();
        let n = shape.num_elements();
        let keep = 1.0 - self.prob;
        let scale = (1.0 / keep) as f32;
        // A value is kept when a uniform 24-bit draw falls below keep * 2^24; one 64-bit draw
        // gives two (bits 40-63 and 16-39).
        let threshold = (keep * (1u64 << 24) as f64) as u64;
        let mut mask = vec![0.0f32; n];
        MASKS.with(|rng| {
            let mut rng = rng.borrow_mut();
            for pair in mask.chunks_mut(2) {
                let bits = rng.next_u64();
                for (m, draw) in pair.iter_mut().zip([bits >> 40, (bits >> 16) & 0xFF_FFFF]) {
                    if draw < threshold {
                        *m = scale;
                    }
                }
            }
        });
        let mask = Tensor::<D>::from_data(TensorData::new(mask, shape), &input.device());
        input * mask
    }
}

#[cfg(test)]
mod tests {
    use super::{Dropout, seed_thread};
    use burn::prelude::*;

    /// Training drops about `prob` of the values (both halves of every draw used alike) and
    /// scales the rest so the mean stays; the same seed gives the same mask; inference is the
    /// identity.
    #[test]
    fn drops_the_asked_fraction_and_keeps_the_mean() {
        let device = Device::default().autodiff();
        let n = 100_000;
        let ones = || Tensor::<1>::ones([n], &device);
        seed_thread(7);
        let out: Vec<f32> = Dropout::new(0.3).forward(ones()).into_data().try_to_vec::<f32>().unwrap();
        let dropped = |values: &[f32]| values.iter().filter(|&&v| v == 0.0).count() as f64 / values.len() as f64;
        let (even, odd): (Vec<f32>, Vec<f32>) = out.chunks(2).map(|p| (p[0], p[1])).unzip();
        for part in [&out[..], &even[..], &odd[..]] {
            assert!((dropped(part) - 0.3).abs() < 0.01, "dropped {}", dropped(part));
        }
        assert!(out.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.7).abs() < 1e-6));
        let mean = out.iter().sum::<f32>() / n as f32;
        assert!((mean - 1.0).abs() < 0.01, "mean {mean}");
        seed_thread(7);
        let again: Vec<f32> = Dropout::new(0.3).forward(ones()).into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(out, again);
        let inference = Dropout::new(0.3).forward(Tensor::<1>::ones([n], &Device::default()));
        assert_eq!(inference.into_data().try_to_vec::<f32>().unwrap(), vec![1.0; n]);
    }
}
