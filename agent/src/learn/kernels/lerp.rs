//! `average += weight * (target - average)` in one pass, in place: the moving average's update
//! ([`crate::learn::ema`]). burn's ops take three passes with a fresh buffer each, ~8 ms a step
//! for the `cpu` preset's 2.6M parameters (a T = 1 step is ~60 ms).

use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Flex, backend_extension};
use burn::prelude::*;
use burn_flex::FlexTensor;
use rayon::prelude::*;

use super::flex::{contiguous, generic_ops, on_flex, owned_contiguous};

/// Elements per task when the update is split over the cores.
const CHUNK: usize = 1 << 15;

/// The in-place update as a backend extension.
#[backend_extension(Flex)]
pub trait LerpBackend: Backend {
    /// `average` moved `weight` of the way towards `target`.
    fn lerp_in_place(average: FloatTensor<Self>, target: FloatTensor<Self>, weight: f32) -> FloatTensor<Self>;
}

impl LerpBackend for Flex {
    fn lerp_in_place(average: FlexTensor, target: FlexTensor, weight: f32) -> FlexTensor {
        let mut average = owned_contiguous(average);
        let target = contiguous(&target);
        average.storage_mut::<f32>().par_chunks_mut(CHUNK).zip(target.par_chunks(CHUNK)).for_each(|(a, t)| {
            for (a, &t) in a.iter_mut().zip(t) {
                *a += weight * (t - *a);
            }
        });
        average
    }
}

/// `average` moved `weight` of the way towards `target` (same shape): in place on flex, burn's
/// ops elsewhere.
pub fn lerp<const D: usize>(average: Tensor<D>, target: Tensor<D>, weight: f64) -> Tensor<D> {
    let fused = !generic_ops()
        && !average.device().is_autodiff()
        && average.dtype() == burn::tensor::DType::F32
        && target.dtype() == burn::tensor::DType::F32
        && on_flex(&average.device());
    if !fused {
        return average.clone() + (target - average).mul_scalar(weight);
    }
    Tensor::from_dispatch(<burn::backend::Dispatch as LerpBackend>::lerp_in_place(
        average.into_dispatch(),
        target.into_dispatch(),
        weight as f32,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// The in-place update against burn's ops, on a tensor split over tasks and a small one.
    #[test]
    fn the_fused_update_matches_burns_ops() {
        let device = Device::default();
        for shape in [[300, 333], [3, 5]] {
            let a = Tensor::<2>::random(shape, Distribution::Normal(0.0, 1.0), &device);
            let t = Tensor::<2>::random(shape, Distribution::Normal(0.0, 1.0), &device);
            let reference = a.clone() + (t.clone() - a.clone()).mul_scalar(0.25);
            let ours = lerp(a.clone(), t, 0.25);
            assert!(super::super::flex::relative_error(ours, reference) < 1e-6, "{shape:?}");
        }
    }
}
