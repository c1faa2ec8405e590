//! Softmax over the last axis (attention's weights), forward and backward each one pass per row.
//!
//! flex 0.22's softmax takes each exponential through libm one value at a time (the policy's
//! attention spent ~12% of a T = 15 step there), and under autodiff burn decomposes it into five
//! ops (max, subtract, exp, sum, divide) with a backward each. Here a row is its maximum, then
//! `e = exp(x - max)` by a branch-free polynomial the compiler vectorises, then `y = e / sum e`;
//! backward `dx = y * (dy - sum(dy * y))`. f32 tensors, any rank.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn::prelude::*;
use burn_flex::FlexTensor;

use super::flex::{contiguous, generic_ops, on_flex, tensor};

const LANES: usize = 16;

/// `e^x` for `x <= 0` (scores less their row's maximum), within 2e-7 relative of libm's: `x = n
/// ln 2 + r` with `|r| <= ln 2 / 2`, `e^r` by Cephes' `expf` polynomial, `2^n` written into the
/// exponent bits. Below -87 (where f32 leaves its normal range) it gives ~1e-38 instead of 0.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    // 1.5 * 2^23 + 127: adding it rounds x * log2(e) to an integer n and leaves n + 127 in the
    // low mantissa bits, which the shift below moves into the exponent field.
    const MAGIC: f32 = 12_582_912.0 + 127.0;
    let x = x.max(-87.0);
    let t = x * std::f32::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = (((((1.987_569_1e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65) * r
        + 0.5)
        * r
        * r
        + r
        + 1.0;
    p * f32::from_bits(t.to_bits() << 23)
}

/// One row: `out = softmax(row)`.
fn softmax_row(row: &[f32], out: &mut [f32]) {
    let mut max = [f32::NEG_INFINITY; LANES];
    let chunks = row.chunks_exact(LANES);
    let mut top = chunks.remainder().iter().fold(f32::NEG_INFINITY, |a, &v| if v > a { v } else { a });
    for chunk in chunks {
        for (m, &v) in max.iter_mut().zip(chunk) {
            *m = if v > *m { v } else { *m };
        }
    }
    top = max.iter().fold(top, |a, &v| if v > a { v } else { a });
    let mut sum = [0.0f32; LANES];
    let mut tail = 0.0f32;
    let (rows, outs) = (row.chunks_exact(LANES), out.chunks_exact_mut(LANES));
    for (&v, o) in rows.remainder().iter().zip(outs.into_remainder()) {
        *o = exp_nonpositive(v - top);
        tail += *o;
    }
    for (chunk, o16) in row.chunks_exact(LANES).zip(out.chunks_exact_mut(LANES)) {
        for ((s, &v), o) in sum.iter_mut().zip(chunk).zip(o16) {
            *o = exp_nonpositive(v - top);
            *s += *o;
        }
    }
    let inverse = 1.0 / (sum.iter().sum::<f32>() + tail);
    out.iter_mut().for_each(|o| *o *= inverse);
}

/// One row's input gradient from its output `y` and output gradient `dy`.
fn softmax_row_backward(y: &[f32], dy: &[f32], dx: &mut [f32]) {
    let mut acc = [0.0f32; LANES];
    let (cy, cd) = (y.chunks_exact(LANES), dy.chunks_exact(LANES));
    let tail: f32 = cy.remainder().iter().zip(cd.remainder()).map(|(&a, &b)| a * b).sum();
    for (y16, d16) in cy.zip(cd) {
        for ((a, &v), &d) in acc.iter_mut().zip(y16).zip(d16) {
            *a += v * d;
        }
    }
    let dot = acc.iter().sum::<f32>() + tail;
    for ((o, &v), &d) in dx.iter_mut().zip(y).zip(dy) {
        *o = v * (d - dot);
    }
}

fn forward(x: &[f32], width: usize) -> Vec<f32> {
    let mut y = vec![0.0f32; x.len()];
    for (row, out) in x.chunks_exact(width).zip(y.chunks_exact_mut(width)) {
        softmax_row(row, out);
    }
    y
}

fn backward(y: &[f32], dy: &[f32], width: usize) -> Vec<f32> {
    let mut dx = vec![0.0f32; y.len()];
    for ((y, dy), dx) in y.chunks_exact(width).zip(dy.chunks_exact(width)).zip(dx.chunks_exact_mut(width)) {
        softmax_row_backward(y, dy, dx);
    }
    dx
}

/// The softmax as a backend extension.
#[backend_extension(Flex, Autodiff)]
pub trait SoftmaxBackend: Backend {
    /// Softmax over the last axis.
    fn softmax_last(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

fn last_axis(x: &FlexTensor) -> usize {
    *x.layout().shape().last().expect("softmax: a tensor of rank >= 1")
}

impl SoftmaxBackend for Flex {
    fn softmax_last(x: FlexTensor) -> FlexTensor {
        let shape = x.layout().shape().to_vec();
        tensor(forward(&contiguous(&x), last_axis(&x)), &shape)
    }
}

#[derive(Debug)]
struct SoftmaxBackward;

impl Backward<Flex, 1> for SoftmaxBackward {
    /// The output.
    type State = FlexTensor;

    fn backward(self, ops: Ops<FlexTensor, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let y = ops.state;
        if let Some(node) = node_x {
            let shape = y.layout().shape().to_vec();
            grads.register::<Flex>(
                node.id,
                tensor(backward(&contiguous(&y), &contiguous(&grad), last_axis(&y)), &shape),
            );
        }
    }
}

impl<C: CheckpointStrategy> SoftmaxBackend for Autodiff<Flex, C> {
    fn softmax_last(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match SoftmaxBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let y = Flex::softmax_last(x.into_primitive());
                prep.finish(y.clone(), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(Flex::softmax_last(x.into_primitive())),
        }
    }
}

/// Softmax over the last axis: our kernel on flex, burn's op elsewhere.
pub fn softmax_last<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if generic_ops() || x.dtype() != burn::tensor::DType::F32 || !on_flex(&x.device()) {
        return burn::tensor::activation::softmax(x, D - 1);
    }
    Tensor::from_dispatch(<burn::backend::Dispatch as SoftmaxBackend>::softmax_last(x.into_dispatch()))
}

#[cfg(test)]
mod tests {
    use super::super::flex::relative_error;
    use super::*;
    use burn::tensor::Distribution;

    /// The exponential against libm's over the range scores take, and the underflow end.
    #[test]
    fn the_polynomial_exponential_matches_libm() {
        let mut worst = 0.0f32;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            worst = worst.max((exp_nonpositive(x) - x.exp()).abs() / x.exp());
        }
        assert!(worst < 5e-7, "largest relative error {worst}");
        assert!(exp_nonpositive(-1.0e4) < 1e-37, "a masked score's weight is ~0");
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    /// Values and input gradients against burn's softmax, on rows shorter than, equal to and
    /// longer than the 16 lanes, with a masked entry and a large offset.
    #[test]
    fn the_kernel_matches_burns_softmax_and_its_gradient() {
        let device = Device::default().autodiff();
        for width in [7, 16, 62] {
            let x = Tensor::<3>::random([3, 5, width], Distribution::Normal(40.0, 3.0), &device);
            let x = x.slice_assign([0..1, 0..1, 0..1], Tensor::full([1, 1, 1], -1.0e4, &device));
            let weights = Tensor::<3>::random([3, 5, width], Distribution::Normal(0.0, 1.0), &device);
            let run = |ours: bool| {
                let leaf = x.clone().detach().require_grad();
                let y =
                    if ours { softmax_last(leaf.clone()) } else { burn::tensor::activation::softmax(leaf.clone(), 2) };
                let grads = (y.clone() * weights.clone()).sum().backward();
                (y, leaf.grad(&grads).expect("input gradient"))
            };
            let ((y, dx), (y_ref, dx_ref)) = (run(true), run(false));
            assert!(relative_error(y, y_ref) < 1e-6, "values, width {width}");
            assert!(relative_error(dx, dx_ref) < 1e-5, "gradients, width {width}");
        }
    }
}
