//! DETR/ACT-style transformer layers: post-norm, ReLU, and positional embeddings added to the
//! queries and keys of every attention (not only to the input), as ACT does. burn's own
//! transformer adds nothing per layer, so the layers are written here, over [`Attention`] and
//! [`Dropout`] (reproducible masks under data-parallel training).

use super::attention::{Attention, burn_default};
use super::dropout::Dropout;
use crate::learn::kernels::layer_norm;
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// Sizes shared by encoder and decoder layers.
#[derive(Config, Debug)]
pub struct LayerConfig {
    /// Token width.
    pub d_model: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward hidden width.
    pub d_ff: usize,
    /// Dropout.
    #[config(default = 0.1)]
    pub dropout: f64,
    /// Xavier-uniform weights and biases in the attention and feed-forward linears (DETR's and
    /// ACT's transformer), else burn's default.
    #[config(default = false)]
    pub xavier: bool,
}

impl LayerConfig {
    fn initializer(&self) -> Initializer {
        if self.xavier { Initializer::XavierUniform { gain: 1.0 } } else { burn_default() }
    }
}

fn attention(c: &LayerConfig, device: &Device) -> Attention {
    Attention::new(c.d_model, c.n_heads, c.dropout, &c.initializer(), device)
}

/// Position-wise feed-forward: linear, relu, dropout, linear.
#[derive(Module, Debug)]
pub struct FeedForward {
    linear1: Linear,
    linear2: Linear,
    dropout: Dropout,
}

impl FeedForward {
    fn new(c: &LayerConfig, device: &Device) -> Self {
        FeedForward {
            linear1: LinearConfig::new(c.d_model, c.d_ff).with_initializer(c.initializer()).init(device),
            linear2: LinearConfig::new(c.d_ff, c.d_model).with_initializer(c.initializer()).init(device),
            dropout: Dropout::new(c.dropout),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.linear2.forward(self.dropout.forward(relu(self.linear1.forward(x))))
    }
}

/// Self-attention and feed-forward, each followed by residual and LayerNorm.
#[derive(Module, Debug)]
pub struct EncoderLayer {
    attn: Attention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout: Dropout,
}

impl LayerConfig {
    /// An encoder layer.
    pub fn init_encoder(&self, device: &Device) -> EncoderLayer {
        EncoderLayer {
            attn: attention(self, device),
            ff: FeedForward::new(self, device),
            norm1: LayerNormConfig::new(self.d_model).init(device),
            norm2: LayerNormConfig::new(self.d_model).init(device),
            dropout: Dropout::new(self.dropout),
        }
    }

    /// A decoder layer.
    pub fn init_decoder(&self, device: &Device) -> DecoderLayer {
        DecoderLayer {
            self_attn: attention(self, device),
            cross_attn: attention(self, device),
            ff: FeedForward::new(self, device),
            norm1: LayerNormConfig::new(self.d_model).init(device),
            norm2: LayerNormConfig::new(self.d_model).init(device),
            norm3: LayerNormConfig::new(self.d_model).init(device),
            dropout: Dropout::new(self.dropout),
        }
    }
}

impl EncoderLayer {
    /// `x`, `pos`: `[B, L, d]` (pos broadcast over the batch when its first dim is 1);
    /// `pad`: `[B, L]`, true for tokens to ignore as keys.
    pub fn forward(&self, x: Tensor<3>, pos: Tensor<3>, pad: Option<Tensor<2, Bool>>) -> Tensor<3> {
        let qk = x.clone() + pos;
        let a = self.attn.forward(qk.clone(), qk, x.clone(), pad);
        let x = layer_norm(&self.norm1, x + self.dropout.forward(a));
        layer_norm(&self.norm2, x.clone() + self.dropout.forward(self.ff.forward(x)))
    }
}

/// Self-attention over the queries, cross-attention into the encoder's memory, feed-forward.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    self_attn: Attention,
    cross_attn: Attention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout: Dropout,
}

impl DecoderLayer {
    /// `tgt`: `[B, K, d]`, `query_pos`: `[1, K, d]`, `memory`/`memory_pos`: `[B, L, d]`.
    pub fn forward(&self, tgt: Tensor<3>, query_pos: Tensor<3>, memory: Tensor<3>, memory_pos: Tensor<3>) -> Tensor<3> {
        let qk = tgt.clone() + query_pos.clone();
        let a = self.self_attn.forward(qk.clone(), qk, tgt.clone(), None);
        let tgt = layer_norm(&self.norm1, tgt + self.dropout.forward(a));
        let a = self.cross_attn.forward(tgt.clone() + query_pos, memory.clone() + memory_pos, memory, None);
        let tgt = layer_norm(&self.norm2, tgt + self.dropout.forward(a));
        layer_norm(&self.norm3, tgt.clone() + self.dropout.forward(self.ff.forward(tgt)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn largest(linear: &Linear) -> f32 {
        linear.weight.val().abs().max().into_scalar()
    }

    /// `xavier` draws the feed-forward weights within Xavier's bound, sqrt(6 / (fan_in +
    /// fan_out)), which for the second linear (fan_in = d_ff) is twice burn's 1 / sqrt(fan_in).
    #[test]
    fn xavier_draws_within_xaviers_bound_and_the_default_within_burns() {
        let (d, d_ff) = (32, 128);
        let device = Device::default();
        let ff = |xavier| FeedForward::new(&LayerConfig::new(d, 4, d_ff).with_xavier(xavier), &device);
        let (default, xavier) = (ff(false), ff(true));
        let burn_bound = 1.0 / (d_ff as f32).sqrt();
        let xavier_bound = (6.0 / (d + d_ff) as f32).sqrt();
        assert!(largest(&default.linear2) <= burn_bound);
        assert!(largest(&xavier.linear2) <= xavier_bound);
        assert!(largest(&xavier.linear2) > 1.5 * burn_bound, "drawn with Xavier's wider bound");
    }
}
