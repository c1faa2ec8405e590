//! The training objective: L1 on the (masked) chunk + `kl_weight` x KL of the CVAE posterior,
//! and the inference L1 (z = 0) that validation reports.

use super::data::windows::Batch;
use super::model::Mact;
use super::model::cvae::kl_divergence;
use burn::prelude::*;

/// The loss of one batch: `(total, l1, kl)`, the latent sampled from the CVAE's posterior.
pub fn loss(model: &Mact, batch: &Batch, kl_weight: f64) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let noise = Tensor::random(
        [batch.windows, model.latent_dim()],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &batch.state.device(),
    );
    loss_with_noise(model, batch, kl_weight, noise)
}

/// [`loss`] with the reparameterisation noise given (`[B, latent]`): `z = mu + exp(logvar / 2) * noise`.
pub fn loss_with_noise(
    model: &Mact,
    batch: &Batch,
    kl_weight: f64,
    noise: Tensor<2>,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let features = model.encode_frames(batch.rgb.clone(), batch.depth.clone());
    let windows = features.windows(batch.index.clone(), batch.windows);
    let (mu, logvar) = model.posterior(batch.state.clone(), batch.actions.clone(), batch.pad.clone());
    let z = mu.clone() + (logvar.clone() * 0.5).exp() * noise;
    let pred = model.decode(windows, batch.state.clone(), z);
    let l1 = masked_l1(pred, batch.actions.clone(), batch.mask.clone());
    let kl = kl_divergence(mu, logvar);
    (l1.clone() + kl.clone() * kl_weight, l1, kl)
}

/// Mean absolute error over the real (unpadded) actions.
pub fn masked_l1(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<3>) -> Tensor<1> {
    let err = (pred - target).abs() * mask.clone();
    err.sum() / (mask.sum() * 3.0)
}

/// The L1 with z = 0 (what the policy sees), no gradients: validation.
pub fn inference_l1(model: &Mact, batch: &Batch) -> f64 {
    let features = model.encode_frames(batch.rgb.clone(), batch.depth.clone());
    let windows = features.windows(batch.index.clone(), batch.windows);
    let z = Tensor::zeros([batch.windows, model.latent_dim()], &batch.state.device());
    let pred = model.decode(windows, batch.state.clone(), z);
    scalar(masked_l1(pred, batch.actions.clone(), batch.mask.clone()))
}

/// A one-element tensor's value.
pub fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data")[0] as f64
}
