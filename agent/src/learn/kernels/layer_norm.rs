//! LayerNorm over the last axis under autodiff, forward and backward each one pass per row.
//!
//! burn 0.22 gives autodiff LayerNorm as its generic decomposition: two means, a subtraction, a
//! square root, a division, the scale and the shift, each a node of the graph with its own
//! backward. The graph's registrations take burn's global autodiff lock, which the two
//! data-parallel workers then wait on (context switches and an idle core at T = 1). Here a row's
//! mean and biased variance, `xhat = (x - mean) * rstd`, `y = xhat * gamma + beta`; backward
//! `dbeta = sum dy`, `dgamma = sum dy * xhat`, `dx = rstd * (g - mean g - xhat * mean(g * xhat))`
//! with `g = dy * gamma`. Without autodiff, flex's own fused LayerNorm runs.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn::nn::{LayerNorm, LayerNormConfig};
use burn::prelude::*;
use burn_flex::FlexTensor;

use super::flex::{contiguous, generic_ops, on_flex, tensor};

/// Per row: `(y, mean, rstd)`.
fn forward(x: &[f32], gamma: &[f32], beta: &[f32], epsilon: f64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let d = gamma.len();
    let rows = x.len() / d;
    let (mut y, mut mean, mut rstd) = (vec![0.0f32; x.len()], Vec::with_capacity(rows), Vec::with_capacity(rows));
    for (row, out) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let mu = row.iter().sum::<f32>() / d as f32;
        let var = row.iter().map(|&v| (v - mu) * (v - mu)).sum::<f32>() / d as f32;
        let r = (1.0 / (var as f64 + epsilon).sqrt()) as f32;
        for (((o, &v), &g), &b) in out.iter_mut().zip(row).zip(gamma).zip(beta) {
            *o = (v - mu) * r * g + b;
        }
        mean.push(mu);
        rstd.push(r);
    }
    (y, mean, rstd)
}

/// `(dx, dgamma, dbeta)`.
fn backward(x: &[f32], gamma: &[f32], mean: &[f32], rstd: &[f32], dy: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let d = gamma.len();
    let (mut dx, mut dgamma, mut dbeta) = (vec![0.0f32; x.len()], vec![0.0f32; d], vec![0.0f32; d]);
    let mut g = vec![0.0f32; d];
    for ((((row, grad), out), &mu), &r) in
        x.chunks_exact(d).zip(dy.chunks_exact(d)).zip(dx.chunks_exact_mut(d)).zip(mean).zip(rstd)
    {
        let (mut mean_g, mut mean_gx) = (0.0f32, 0.0f32);
        for (j, (&v, &dyj)) in row.iter().zip(grad).enumerate() {
            let xhat = (v - mu) * r;
            dbeta[j] += dyj;
            dgamma[j] += dyj * xhat;
            g[j] = dyj * gamma[j];
            mean_g += g[j];
            mean_gx += g[j] * xhat;
        }
        let (mean_g, mean_gx) = (mean_g / d as f32, mean_gx / d as f32);
        for ((o, &v), &gj) in out.iter_mut().zip(row).zip(&g) {
            *o = r * (gj - mean_g - (v - mu) * r * mean_gx);
        }
    }
    (dx, dgamma, dbeta)
}

/// LayerNorm with its own backward, as a backend extension.
#[backend_extension(Flex, Autodiff)]
pub trait LayerNormBackend: Backend {
    /// `x [..., d]`, `gamma`, `beta` `[d]`.
    fn layer_norm_fused(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self>;
}

impl LayerNormBackend for Flex {
    fn layer_norm_fused(x: FlexTensor, gamma: FlexTensor, beta: FlexTensor, epsilon: f64) -> FlexTensor {
        burn_flex::ops::activation::layer_norm(x, gamma, Some(beta), epsilon)
    }
}

/// What the backward pass keeps.
#[derive(Clone, Debug)]
struct Saved {
    x: FlexTensor,
    gamma: FlexTensor,
    mean: Vec<f32>,
    rstd: Vec<f32>,
}

#[derive(Debug)]
struct LayerNormBackward;

impl Backward<Flex, 3> for LayerNormBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let Saved { x, gamma, mean, rstd } = ops.state;
        let shape = x.layout().shape().to_vec();
        let (dx, dgamma, dbeta) = backward(&contiguous(&x), &contiguous(&gamma), &mean, &rstd, &contiguous(&grad));
        let d = [dgamma.len()];
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, tensor(dx, &shape));
        }
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, tensor(dgamma, &d));
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, tensor(dbeta, &d));
        }
    }
}

impl<C: CheckpointStrategy> LayerNormBackend for Autodiff<Flex, C> {
    fn layer_norm_fused(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        match LayerNormBackward.prepare::<C>([x.node(), gamma.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (xp, gp, bp) = (x.into_primitive(), gamma.into_primitive(), beta.into_primitive());
                let shape = xp.layout().shape().to_vec();
                let (y, mean, rstd) = forward(&contiguous(&xp), &contiguous(&gp), &contiguous(&bp), epsilon);
                prep.finish(Saved { x: xp, gamma: gp, mean, rstd }, tensor(y, &shape))
            }
            OpsKind::UnTracked(prep) => prep.finish(Flex::layer_norm_fused(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                epsilon,
            )),
        }
    }
}

/// `ln.forward(x)` for this model's layer norms (built with `LayerNormConfig`'s default epsilon,
/// which burn keeps private): through the fused kernel under autodiff on flex, burn's
/// (flex's own fused op) elsewhere.
pub fn layer_norm<const D: usize>(ln: &LayerNorm, x: Tensor<D>) -> Tensor<D> {
    let fused =
        !generic_ops() && x.device().is_autodiff() && x.dtype() == burn::tensor::DType::F32 && on_flex(&x.device());
    let Some(beta) = ln.beta.as_ref().filter(|_| fused) else {
        return ln.forward(x);
    };
    let epsilon = LayerNormConfig::new(1).epsilon;
    Tensor::from_dispatch(<burn::backend::Dispatch as LayerNormBackend>::layer_norm_fused(
        x.into_dispatch(),
        ln.gamma.val().into_dispatch(),
        beta.val().into_dispatch(),
        epsilon,
    ))
}

#[cfg(test)]
mod tests {
    use super::super::flex::relative_error;
    use super::*;
    use burn::module::Param;
    use burn::tensor::Distribution;

    /// The kernel against burn's LayerNorm: output and the gradients of input, gamma and beta,
    /// on rows of 128 (the model's d) and 7, with an offset mean.
    #[test]
    fn the_kernel_matches_burns_layer_norm_values_and_gradients() {
        let device = Device::default().autodiff();
        for d in [128, 7] {
            let mut ln = LayerNormConfig::new(d).init(&device);
            ln.gamma = Param::from_tensor(Tensor::random([d], Distribution::Uniform(0.5, 1.5), &device));
            ln.beta = Some(Param::from_tensor(Tensor::random([d], Distribution::Uniform(-0.5, 0.5), &device)));
            let x = Tensor::<3>::random([3, 11, d], Distribution::Normal(3.0, 2.0), &device);
            let weights = Tensor::<3>::random([3, 11, d], Distribution::Normal(0.0, 1.0), &device);
            let run = |ours: bool| {
                let leaf = x.clone().detach().require_grad();
                let y = if ours { layer_norm(&ln, leaf.clone()) } else { ln.forward(leaf.clone()) };
                let grads = (y.clone() * weights.clone()).sum().backward();
                let gamma = ln.gamma.val().grad(&grads).expect("gamma's gradient");
                let beta = ln.beta.as_ref().expect("beta").val().grad(&grads).expect("beta's gradient");
                (y, leaf.grad(&grads).expect("input gradient"), gamma, beta)
            };
            let (ours, reference) = (run(true), run(false));
            assert!(relative_error(ours.0, reference.0) < 1e-5, "values, d {d}");
            assert!(relative_error(ours.1, reference.1) < 1e-4, "input gradient, d {d}");
            assert!(relative_error(ours.2, reference.2) < 1e-5, "gamma's gradient, d {d}");
            assert!(relative_error(ours.3, reference.3) < 1e-5, "beta's gradient, d {d}");
        }
    }
}
