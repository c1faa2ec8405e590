//! ACT's CVAE encoder: a transformer over `[CLS, tip position, K ground-truth actions]` whose
//! CLS output gives the style latent's posterior. Only used in training; inference uses z = 0.

use super::posemb::sinusoid_table;
use super::transformer::{EncoderLayer, LayerConfig};
use burn::module::Param;
use burn::nn::{Embedding, EmbeddingConfig, Linear, LinearConfig};
use burn::prelude::*;

/// Configuration of the CVAE encoder.
#[derive(Config, Debug)]
pub struct CvaeEncoderConfig {
    /// Layer sizes (as the main encoder's).
    pub layer: LayerConfig,
    /// Layers.
    pub layers: usize,
    /// K: actions in a chunk.
    pub chunk: usize,
    /// Latent size.
    pub latent_dim: usize,
}

/// The CVAE encoder.
#[derive(Module, Debug)]
pub struct CvaeEncoder {
    cls: Embedding,
    state_proj: Linear,
    action_proj: Linear,
    layers: Vec<EncoderLayer>,
    latent_head: Linear,
    /// `[1, 2 + K, d]` fixed sinusoidal positions.
    pos: Param<Tensor<3>>,
}

impl CvaeEncoderConfig {
    /// Builds the encoder.
    pub fn init(&self, device: &Device) -> CvaeEncoder {
        let d = self.layer.d_model;
        let n = 2 + self.chunk;
        let pos = Tensor::<3>::from_data(TensorData::new(sinusoid_table(n, d), [1, n, d]), device);
        CvaeEncoder {
            cls: EmbeddingConfig::new(1, d).init(device),
            state_proj: LinearConfig::new(3, d).init(device),
            action_proj: LinearConfig::new(3, d).init(device),
            layers: (0..self.layers).map(|_| self.layer.init_encoder(device)).collect(),
            latent_head: LinearConfig::new(d, 2 * self.latent_dim).init(device),
            pos: Param::from_tensor(pos).set_require_grad(false),
        }
    }
}

impl CvaeEncoder {
    /// `(mu, logvar)` of the latent, `[B, latent]` each.
    pub fn forward(&self, state: Tensor<2>, actions: Tensor<3>, pad: Tensor<2, Bool>) -> (Tensor<2>, Tensor<2>) {
        let [b, _, _] = actions.dims();
        let device = actions.device();
        let d = self.cls.weight.dims()[1];
        let cls = self.cls.weight.val().unsqueeze_dim::<3>(0).repeat_dim(0, b);
        let state = self.state_proj.forward(state).unsqueeze_dim::<3>(1);
        let actions = self.action_proj.forward(actions);
        let mut x = Tensor::cat(vec![cls, state, actions], 1);
        // CLS and the tip are never padding.
        let keep = Tensor::<2, Bool>::from_data(TensorData::new(vec![false; 2 * b], [b, 2]), &device);
        let pad = Tensor::cat(vec![keep, pad], 1);
        for layer in &self.layers {
            x = layer.forward(x, self.pos.val(), Some(pad.clone()));
        }
        let cls_out = x.narrow(1, 0, 1).reshape([b, d]);
        let out = self.latent_head.forward(cls_out);
        let latent = out.dims()[1] / 2;
        (out.clone().narrow(1, 0, latent), out.narrow(1, latent, latent))
    }
}

/// KL divergence of `N(mu, exp(logvar))` from `N(0, 1)`: summed over the latent, mean over the
/// batch (ACT's `kl_divergence`).
pub fn kl_divergence(mu: Tensor<2>, logvar: Tensor<2>) -> Tensor<1> {
    let terms = (logvar.clone() + 1.0 - mu.powi_scalar(2) - logvar.exp()).mul_scalar(-0.5);
    terms.sum_dim(1).mean()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn value(t: Tensor<1>) -> f32 {
        t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()[0]
    }

    #[test]
    fn kl_is_zero_for_a_standard_normal_posterior_and_positive_otherwise() {
        let device = Device::flex();
        let zero = Tensor::<2>::zeros([4, 32], &device);
        assert!(value(kl_divergence(zero.clone(), zero.clone())).abs() < 1e-9);
        let mu = Tensor::<2>::ones([4, 32], &device);
        // Each dimension contributes mu^2 / 2 = 0.5: 16 per sample.
        let kl = value(kl_divergence(mu, zero));
        assert!((kl - 16.0).abs() < 1e-4, "{kl}");
    }
}
