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
        // A value is kept when a uniform 24-bit draw falls below keep * 2^24.
        let threshold = (keep * (1u64 << 24) as f64) as u64;
        let mask: Vec<f32> = MASKS.with(|rng| {
            let mut rng = rng.borrow_mut();
            (0..n).map(|_| if rng.next_u64() >> 40 < threshold { scale } else { 0.0 }).collect()
        });
        let mask = Tensor::<D>::from_data(TensorData::new(mask, shape), &input.device());
        input * mask
    }
}
