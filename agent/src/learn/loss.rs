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
    loss_of_part(model, batch, kl_weight, noise, Whole::of(batch))
}

/// The batch a part belongs to, when a batch is split over data-parallel workers.
#[derive(Clone, Copy, Debug)]
pub struct Whole {
    /// Windows of the whole batch.
    pub windows: usize,
    /// Real chunk steps of the whole batch.
    pub real_actions: usize,
}

impl Whole {
    /// `batch` as a whole.
    pub fn of(batch: &Batch) -> Whole {
        Whole { windows: batch.windows, real_actions: batch.real_actions }
    }
}

/// The share of part `batch` in the loss of `whole`: the L1 summed over the part and divided by
/// the whole's real actions, the KL weighted by the part's share of windows. The parts' losses
/// (and so their gradients) add up to the whole batch's.
pub fn loss_of_part(
    model: &Mact,
    batch: &Batch,
    kl_weight: f64,
    noise: Tensor<2>,
    whole: Whole,
) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let features = model.encode_frames_tracking(batch.rgb.clone(), batch.depth.clone(), batch.tracked_frames);
    let windows = features.windows(batch.index.clone(), batch.windows);
    let (mu, logvar) = model.posterior(batch.state.clone(), batch.actions.clone(), batch.pad.clone());
    let z = mu.clone() + (logvar.clone() * 0.5).exp() * noise;
    let pred = model.decode(windows, batch.state.clone(), batch.past_positions.clone(), z);
    let err = (pred - batch.actions.clone()).abs() * batch.mask.clone();
    let l1 = err.sum() / (whole.real_actions.max(1) as f64 * 3.0);
    let kl = kl_divergence(mu, logvar) * (batch.windows as f64 / whole.windows as f64);
    (l1.clone() + kl.clone() * kl_weight, l1, kl)
}

/// Mean absolute error over the real (unpadded) actions.
pub fn masked_l1(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<3>) -> Tensor<1> {
    let err = (pred - target).abs() * mask.clone();
    err.sum() / (mask.sum() * 3.0)
}

/// The chunks the policy would predict for the batch's windows (z = 0), as normalised offsets
/// `[B, K, 3]`: the training path's inference, which `Policy::act` must agree with.
pub fn inference_chunks(model: &Mact, batch: &Batch) -> Tensor<3> {
    let features = model.encode_frames(batch.rgb.clone(), batch.depth.clone());
    let windows = features.windows(batch.index.clone(), batch.windows);
    let z = Tensor::zeros([batch.windows, model.latent_dim()], &batch.state.device());
    model.decode(windows, batch.state.clone(), batch.past_positions.clone(), z)
}

/// The L1 with z = 0 (what the policy sees), no gradients: validation.
pub fn inference_l1(model: &Mact, batch: &Batch) -> f64 {
    scalar(masked_l1(inference_chunks(model, batch), batch.actions.clone(), batch.mask.clone()))
}

/// A one-element tensor's value.
pub fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data")[0] as f64
}
