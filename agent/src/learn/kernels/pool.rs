//! Max pooling (square window, stride, padding that never wins), forward with the winners'
//! positions and backward as a scatter of the output gradient onto them.
//!
//! flex 0.22 runs the stem's pool through its general 3-D pooling with indices, ~6% of a T = 15
//! training step; here each output is a plain loop over its window.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn_flex::FlexTensor;
use std::sync::Arc;

use super::flex::{contiguous, generic_ops, on_flex, symmetric_padding, tensor};
use burn::nn::pool::MaxPool2d;
use burn::prelude::Tensor;

/// The shape of one pooling.
#[derive(Clone, Copy, Debug)]
struct Window {
    planes: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    padding: usize,
}

impl Window {
    fn out(&self, side: usize) -> usize {
        (side + 2 * self.padding - self.k) / self.stride + 1
    }

    /// The input rows (or columns) of output row `o`: `[lo, hi)`, clipped to the image.
    fn span(&self, o: usize, side: usize) -> (usize, usize) {
        let start = (o * self.stride) as isize - self.padding as isize;
        (start.max(0) as usize, ((start + self.k as isize) as usize).min(side))
    }
}

/// The maxima `[planes, Ho, Wo]` and, for each, the index of its winner within its plane.
fn forward(x: &[f32], g: &Window) -> (Vec<f32>, Vec<u32>) {
    let (ho, wo) = (g.out(g.h), g.out(g.w));
    let mut y = vec![0.0f32; g.planes * ho * wo];
    let mut at = vec![0u32; y.len()];
    for p in 0..g.planes {
        let plane = &x[p * g.h * g.w..][..g.h * g.w];
        for oh in 0..ho {
            let (r0, r1) = g.span(oh, g.h);
            for ow in 0..wo {
                let (c0, c1) = g.span(ow, g.w);
                let (mut best, mut best_at) = (f32::NEG_INFINITY, r0 * g.w + c0);
                for r in r0..r1 {
                    for (c, &v) in plane[r * g.w + c0..r * g.w + c1].iter().enumerate() {
                        if v > best {
                            (best, best_at) = (v, r * g.w + c0 + c);
                        }
                    }
                }
                let o = (p * ho + oh) * wo + ow;
                (y[o], at[o]) = (best, best_at as u32);
            }
        }
    }
    (y, at)
}

/// The input gradient: each output's gradient added at its winner.
fn backward(dy: &[f32], at: &[u32], g: &Window) -> Vec<f32> {
    let per_plane = g.out(g.h) * g.out(g.w);
    let mut dx = vec![0.0f32; g.planes * g.h * g.w];
    for p in 0..g.planes {
        let plane = &mut dx[p * g.h * g.w..][..g.h * g.w];
        for (&d, &i) in dy[p * per_plane..][..per_plane].iter().zip(&at[p * per_plane..][..per_plane]) {
            plane[i as usize] += d;
        }
    }
    dx
}

fn window(shape: &[usize], k: usize, stride: usize, padding: usize) -> (Window, [usize; 4]) {
    assert_eq!(shape.len(), 4, "max pool: [N, C, H, W]");
    assert!(padding < k, "max pool: padding below the window, so every window holds a pixel");
    let g = Window { planes: shape[0] * shape[1], h: shape[2], w: shape[3], k, stride, padding };
    (g, [shape[0], shape[1], g.out(g.h), g.out(g.w)])
}

/// Max pooling as a backend extension.
#[backend_extension(Flex, Autodiff)]
pub trait PoolBackend: Backend {
    /// `x [N, C, H, W]` -> `[N, C, Ho, Wo]`, windows `k x k`.
    fn max_pool2d_fast(x: FloatTensor<Self>, k: usize, stride: usize, padding: usize) -> FloatTensor<Self>;
}

impl PoolBackend for Flex {
    fn max_pool2d_fast(x: FlexTensor, k: usize, stride: usize, padding: usize) -> FlexTensor {
        let (g, out) = window(x.layout().shape(), k, stride, padding);
        tensor(forward(&contiguous(&x), &g).0, &out)
    }
}

#[derive(Debug)]
struct PoolBackward;

impl Backward<Flex, 1> for PoolBackward {
    /// The winners, the window and the input shape.
    type State = (Arc<Vec<u32>>, Window, [usize; 4]);

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let (at, g, shape) = ops.state;
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, tensor(backward(&contiguous(&grad), &at, &g), &shape));
        }
    }
}

impl<C: CheckpointStrategy> PoolBackend for Autodiff<Flex, C> {
    fn max_pool2d_fast(x: FloatTensor<Self>, k: usize, stride: usize, padding: usize) -> FloatTensor<Self> {
        match PoolBackward.prepare::<C>([x.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let xp = x.into_primitive();
                let shape: [usize; 4] = xp.layout().shape().dims();
                let (g, out) = window(&shape, k, stride, padding);
                let (y, at) = forward(&contiguous(&xp), &g);
                prep.finish((Arc::new(at), g, shape), tensor(y, &out))
            }
            OpsKind::UnTracked(prep) => prep.finish(Flex::max_pool2d_fast(x.into_primitive(), k, stride, padding)),
        }
    }
}

/// The padding of `pool` when the kernel applies to it and `x`, else `None`.
fn fast_max_pool_padding(pool: &MaxPool2d, x: &Tensor<4>) -> Option<usize> {
    let [kh, kw] = pool.kernel_size;
    let supported = !generic_ops()
        && kh == kw
        && pool.stride[0] == pool.stride[1]
        && pool.dilation == [1, 1]
        && !pool.ceil_mode
        && x.dtype() == burn::tensor::DType::F32
        && on_flex(&x.device());
    symmetric_padding(&pool.padding).filter(|&p| supported && p < kh)
}

#[cfg(test)]
fn fast_max_pool_applies(pool: &MaxPool2d, x: &Tensor<4>) -> bool {
    fast_max_pool_padding(pool, x).is_some()
}

/// `pool.forward(x)`, through the kernel where it applies.
pub fn max_pool2d(pool: &MaxPool2d, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = fast_max_pool_padding(pool, &x) else {
        return pool.forward(x);
    };
    Tensor::from_dispatch(<burn::backend::Dispatch as PoolBackend>::max_pool2d_fast(
        x.into_dispatch(),
        pool.kernel_size[0],
        pool.stride[0],
        padding,
    ))
}

#[cfg(test)]
mod tests {
    use super::{fast_max_pool_applies, max_pool2d};
    use burn::nn::PaddingConfig2d;
    use burn::nn::pool::MaxPool2dConfig;
    use burn::prelude::*;
    use burn::tensor::Distribution;

    /// Our pool against burn's: values and input gradients, the stem's 3x3/2 padding 1 and
    /// others, on odd sides.
    #[test]
    fn fast_max_pool_matches_burns_values_and_gradients() {
        let device = Device::default().autodiff();
        for (side, k, stride, padding) in [(16, 3, 2, 1), (9, 3, 2, 1), (7, 2, 2, 0), (8, 3, 1, 1)] {
            let pool = MaxPool2dConfig::new([k, k])
                .with_strides([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(padding, padding, padding, padding))
                .init();
            let x = Tensor::<4>::random([2, 3, side, side], Distribution::Normal(0.0, 1.0), &device);
            assert!(fast_max_pool_applies(&pool, &x), "our kernel runs");
            let run = |ours: bool| {
                let x = x.clone().detach().require_grad();
                let y = if ours { max_pool2d(&pool, x.clone()) } else { pool.forward(x.clone()) };
                let grads = (y.clone() * (y.clone().cos().detach() + 0.2)).sum().backward();
                (y.inner(), x.grad(&grads).expect("input gradient"))
            };
            let ((y, dx), (y_ref, dx_ref)) = (run(true), run(false));
            let what = format!("side {side} k {k} stride {stride} padding {padding}");
            assert_eq!(y.dims(), y_ref.dims(), "{what}");
            assert!((y - y_ref).abs().max().into_scalar::<f32>() < 1e-6, "output, {what}");
            assert!((dx - dx_ref).abs().max().into_scalar::<f32>() < 1e-5, "input gradient, {what}");
        }
    }
}
