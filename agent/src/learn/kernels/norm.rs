//! BatchNorm in training mode (batch statistics), forward and backward each one pass per channel.
//!
//! flex 0.22 leaves both to burn's generic decompositions: the forward is a swap of the batch and
//! channel axes, two means and the normalisation (five tensors the size of the input), the backward
//! about fifteen element-wise and reduction ops. Here, per channel over its `N x H x W` values:
//! the mean and the biased variance (burn's), then `y = (x - mean) / sqrt(var + eps) * gamma + beta`;
//! backward `dbeta = sum dy`, `dgamma = sum dy * xhat`, `dx = gamma / std * (dy - dbeta / M - xhat *
//! dgamma / M)`. f32 tensors `[N, C, ...]`; the sums go through 16 lanes (vectorised) and f64
//! across planes.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn_flex::FlexTensor;

use super::flex::{contiguous, generic_ops, on_flex, tensor};
use burn::nn::norm::BatchNorm;
use burn::prelude::Tensor;

const LANES: usize = 16;

/// `sum f(x_i)` over a slice, in 16 independent lanes so the compiler vectorises it.
fn lane_sum(xs: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    let mut acc = [0.0f32; LANES];
    let chunks = xs.chunks_exact(LANES);
    let rest: f32 = chunks.remainder().iter().map(|&x| f(x)).sum();
    for chunk in chunks {
        for (a, &x) in acc.iter_mut().zip(chunk) {
            *a += f(x);
        }
    }
    acc.iter().map(|&a| a as f64).sum::<f64>() + rest as f64
}

/// `sum f(x_i, y_i)` over two slices of one length, in 16 lanes.
fn lane_sum2(xs: &[f32], ys: &[f32], f: impl Fn(f32, f32) -> f32) -> f64 {
    let mut acc = [0.0f32; LANES];
    let (cx, cy) = (xs.chunks_exact(LANES), ys.chunks_exact(LANES));
    let rest: f32 = cx.remainder().iter().zip(cy.remainder()).map(|(&x, &y)| f(x, y)).sum();
    for (a16, b16) in cx.zip(cy) {
        for ((a, &x), &y) in acc.iter_mut().zip(a16).zip(b16) {
            *a += f(x, y);
        }
    }
    acc.iter().map(|&a| a as f64).sum::<f64>() + rest as f64
}

/// `[N, C, plane]` of a shape.
fn layout(shape: &[usize]) -> (usize, usize, usize) {
    assert!(shape.len() >= 2, "batch norm: [N, C, ...]");
    (shape[0], shape[1], shape[2..].iter().product())
}

/// The planes of channel `c`: `n` slices of `plane` values.
fn planes(x: &[f32], n: usize, channels: usize, plane: usize, c: usize) -> impl Iterator<Item = &[f32]> {
    (0..n).map(move |i| &x[(i * channels + c) * plane..][..plane])
}

/// Per-channel mean and biased variance.
fn statistics(x: &[f32], n: usize, channels: usize, plane: usize) -> (Vec<f32>, Vec<f32>) {
    let m = (n * plane) as f64;
    let mut mean = Vec::with_capacity(channels);
    let mut var = Vec::with_capacity(channels);
    for c in 0..channels {
        let mu = planes(x, n, channels, plane, c).map(|p| lane_sum(p, |v| v)).sum::<f64>() / m;
        let mu32 = mu as f32;
        let v = planes(x, n, channels, plane, c).map(|p| lane_sum(p, |v| (v - mu32) * (v - mu32))).sum::<f64>() / m;
        mean.push(mu32);
        var.push(v as f32);
    }
    (mean, var)
}

fn inverse_std(var: &[f32], epsilon: f64) -> Vec<f32> {
    var.iter().map(|&v| (1.0 / (v as f64 + epsilon).sqrt()) as f32).collect()
}

/// The forward pass: output, mean, variance.
fn forward(x: &[f32], shape: &[usize], gamma: &[f32], beta: &[f32], epsilon: f64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (n, channels, plane) = layout(shape);
    let (mean, var) = statistics(x, n, channels, plane);
    let inv_std = inverse_std(&var, epsilon);
    let mut y = vec![0.0f32; x.len()];
    for i in 0..n {
        for c in 0..channels {
            let (scale, mu) = (gamma[c] * inv_std[c], mean[c]);
            let shift = beta[c] - mu * scale;
            let at = (i * channels + c) * plane;
            for (o, &v) in y[at..at + plane].iter_mut().zip(&x[at..at + plane]) {
                *o = v * scale + shift;
            }
        }
    }
    (y, mean, var)
}

/// The backward pass: gradients of the input, gamma and beta.
fn backward(
    x: &[f32],
    shape: &[usize],
    gamma: &[f32],
    mean: &[f32],
    var: &[f32],
    epsilon: f64,
    dy: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (n, channels, plane) = layout(shape);
    let m = (n * plane) as f64;
    let inv_std = inverse_std(var, epsilon);
    let (mut dgamma, mut dbeta) = (vec![0.0f32; channels], vec![0.0f32; channels]);
    let mut dx = vec![0.0f32; x.len()];
    for c in 0..channels {
        let mu = mean[c];
        let (mut sum_dy, mut sum_dy_xc) = (0.0f64, 0.0f64);
        for i in 0..n {
            let at = (i * channels + c) * plane;
            let (xs, ds) = (&x[at..at + plane], &dy[at..at + plane]);
            sum_dy += lane_sum(ds, |d| d);
            sum_dy_xc += lane_sum2(xs, ds, |v, d| (v - mu) * d);
        }
        let s = inv_std[c] as f64;
        dbeta[c] = sum_dy as f32;
        dgamma[c] = (sum_dy_xc * s) as f32;
        // dx = gamma * s * (dy - mean(dy) - (x - mu) * s^2 * mean(dy * (x - mu)))
        let scale = (gamma[c] as f64 * s) as f32;
        let mean_dy = (sum_dy / m) as f32;
        let k = (s * s * sum_dy_xc / m) as f32;
        for i in 0..n {
            let at = (i * channels + c) * plane;
            for ((o, &v), &d) in dx[at..at + plane].iter_mut().zip(&x[at..at + plane]).zip(&dy[at..at + plane]) {
                *o = scale * (d - mean_dy - (v - mu) * k);
            }
        }
    }
    (dx, dgamma, dbeta)
}

/// Training-mode batch norm as a backend extension: `(output, mean, variance)`, the statistics
/// as burn's `batch_norm_train` gives them (biased variance) for the running averages.
#[backend_extension(Flex, Autodiff)]
pub trait NormBackend: Backend {
    /// `x [N, C, ...]`, `gamma`, `beta` `[C]`.
    fn batch_norm_train_fused(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

impl NormBackend for Flex {
    fn batch_norm_train_fused(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let shape = x.layout().shape().to_vec();
        let (y, mean, var) = forward(&contiguous(&x), &shape, &contiguous(&gamma), &contiguous(&beta), epsilon);
        let c = [shape[1]];
        (tensor(y, &shape), tensor(mean, &c), tensor(var, &c))
    }
}

/// What the backward pass keeps.
#[derive(Clone, Debug)]
struct Saved {
    x: FlexTensor,
    gamma: FlexTensor,
    mean: Vec<f32>,
    var: Vec<f32>,
    epsilon: f64,
}

#[derive(Debug)]
struct NormBackward;

impl Backward<Flex, 3> for NormBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let Saved { x, gamma, mean, var, epsilon } = ops.state;
        let shape = x.layout().shape().to_vec();
        let (dx, dgamma, dbeta) =
            backward(&contiguous(&x), &shape, &contiguous(&gamma), &mean, &var, epsilon, &contiguous(&grad));
        let c = [shape[1]];
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, tensor(dx, &shape));
        }
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, tensor(dgamma, &c));
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, tensor(dbeta, &c));
        }
    }
}

/// A tensor outside the graph (the statistics: the running averages detach them anyway).
fn untracked<C: CheckpointStrategy>(t: FlexTensor) -> FloatTensor<Autodiff<Flex, C>> {
    <FloatTensor<Autodiff<Flex, C>>>::new(t)
}

impl<C: CheckpointStrategy> NormBackend for Autodiff<Flex, C> {
    fn batch_norm_train_fused(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        match NormBackward.prepare::<C>([x.node(), gamma.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (xp, gp, bp) = (x.into_primitive(), gamma.into_primitive(), beta.into_primitive());
                let shape = xp.layout().shape().to_vec();
                let (y, mean, var) = forward(&contiguous(&xp), &shape, &contiguous(&gp), &contiguous(&bp), epsilon);
                let c = [shape[1]];
                let (mean_t, var_t) = (tensor(mean.clone(), &c), tensor(var.clone(), &c));
                let output = prep.finish(Saved { x: xp, gamma: gp, mean, var, epsilon }, tensor(y, &shape));
                (output, untracked::<C>(mean_t), untracked::<C>(var_t))
            }
            OpsKind::UnTracked(prep) => {
                let (y, mean, var) = Flex::batch_norm_train_fused(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                );
                (prep.finish(y), untracked::<C>(mean), untracked::<C>(var))
            }
        }
    }
}

/// Whether [`batch_norm`] runs our fused kernel: training mode (as burn decides it) on flex.
fn fused_batch_norm_applies(bn: &BatchNorm, x: &Tensor<4>) -> bool {
    let training = x.device().is_autodiff() && bn.training.is_enabled();
    training && !generic_ops() && x.dtype() == burn::tensor::DType::F32 && on_flex(&x.device())
}

/// `bn.forward(x)`, through the fused kernel in training mode (the running statistics
/// updated as burn's `BatchNorm` does).
pub fn batch_norm(bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    if !fused_batch_norm_applies(bn, &x) {
        return bn.forward(x);
    }
    let (output, mean, var) = <burn::backend::Dispatch as NormBackend>::batch_norm_train_fused(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.epsilon,
    );
    let (mean, var) = (Tensor::<1>::from_dispatch(mean), Tensor::<1>::from_dispatch(var));
    let device = mean.device();
    let update = |state: &burn::module::RunningState<Tensor<1>>, batch: Tensor<1>| {
        let running = state.value_sync().to_device(&device);
        state.update(running.mul_scalar(1.0 - bn.momentum).add(batch.detach().mul_scalar(bn.momentum)).detach());
    };
    update(&bn.running_mean, mean);
    update(&bn.running_var, var);
    Tensor::from_dispatch(output)
}

#[cfg(test)]
mod tests {
    use super::super::flex::relative_error;
    use super::{batch_norm, fused_batch_norm_applies};
    use burn::module::Param;
    use burn::nn::norm::BatchNormConfig;
    use burn::prelude::*;
    use burn::tensor::Distribution;

    /// The fused kernel against burn's BatchNorm in training mode: output, the gradients of
    /// input, gamma and beta, and the running statistics after the step; on planes of sizes
    /// that are and are not multiples of the 16 lanes, with an offset mean.
    #[test]
    fn fused_batch_norm_matches_burns_values_gradients_and_running_statistics() {
        let device = Device::default().autodiff();
        for (n, c, side) in [(4, 3, 5), (2, 8, 4), (3, 16, 9)] {
            let gamma = Tensor::<1>::random([c], Distribution::Uniform(0.5, 1.5), &device);
            let beta = Tensor::<1>::random([c], Distribution::Uniform(-0.5, 0.5), &device);
            let x = Tensor::<4>::random([n, c, side, side], Distribution::Normal(3.0, 2.0), &device);
            let run = |ours: bool| {
                // A layer of its own each time: clones share their running statistics.
                let mut bn = BatchNormConfig::new(c).init(&device);
                bn.gamma = Param::from_tensor(gamma.clone());
                bn.beta = Param::from_tensor(beta.clone());
                assert!(fused_batch_norm_applies(&bn, &x), "our kernel runs");
                let x = x.clone().detach().require_grad();
                let y = if ours { batch_norm(&bn, x.clone()) } else { bn.forward(x.clone()) };
                let probe = y.clone().sin().detach() + 0.3;
                let grads = (y.clone() * probe).sum().backward();
                (
                    y.inner(),
                    x.grad(&grads).expect("input gradient"),
                    bn.gamma.val().grad(&grads).expect("gamma gradient"),
                    bn.beta.val().grad(&grads).expect("beta gradient"),
                    bn.running_mean.value(),
                    bn.running_var.value(),
                )
            };
            let ours = run(true);
            let theirs = run(false);
            let what = format!("n {n} c {c} side {side}");
            assert!(relative_error(ours.0, theirs.0) < 1e-5, "output, {what}");
            assert!(relative_error(ours.1, theirs.1) < 1e-4, "input gradient, {what}");
            assert!(relative_error(ours.2, theirs.2) < 1e-5, "gamma gradient, {what}");
            assert!(relative_error(ours.3, theirs.3) < 1e-5, "beta gradient, {what}");
            assert!(relative_error(ours.4, theirs.4) < 1e-5, "running mean, {what}");
            assert!(relative_error(ours.5, theirs.5) < 1e-5, "running variance, {what}");
        }
    }
}
