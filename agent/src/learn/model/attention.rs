//! Multi-head attention as burn's `MultiHeadAttention` computes it (same projections, same
//! initialisation, scaled dot product, pad mask, softmax, dropout on the weights), with the
//! dropout of [`super::dropout`] so that data-parallel workers draw their masks reproducibly.
//! The parameters keep burn's names (`query`, `key`, `value`, `output`).

use super::dropout::Dropout;
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::prelude::*;

/// burn's initialisation of linear layers (`LinearConfig` and `MultiHeadAttentionConfig`),
/// PyTorch's `nn.Linear` default.
pub fn burn_default() -> Initializer {
    Initializer::KaimingUniform { gain: 1.0 / 3f64.sqrt(), fan_out_only: false }
}

/// Scores of padded keys before the softmax (burn's `min_float`).
const MASKED: f32 = -1.0e4;

/// Multi-head attention.
#[derive(Module, Debug)]
pub struct Attention {
    query: Linear,
    key: Linear,
    value: Linear,
    output: Linear,
    dropout: Dropout,
    n_heads: usize,
}

impl Attention {
    /// `d_model` wide, `n_heads` heads, dropout `dropout` on the attention weights, the
    /// projections drawn by `initializer` (burn's MultiHeadAttentionConfig default:
    /// [`burn_default`]).
    pub fn new(d_model: usize, n_heads: usize, dropout: f64, initializer: &Initializer, device: &Device) -> Self {
        let linear = || LinearConfig::new(d_model, d_model).with_initializer(initializer.clone()).init(device);
        Attention {
            query: linear(),
            key: linear(),
            value: linear(),
            output: linear(),
            dropout: Dropout::new(dropout),
            n_heads,
        }
    }

    fn heads(&self, x: Tensor<3>, linear: &Linear) -> Tensor<4> {
        let [b, l, d] = x.dims();
        linear.forward(x).reshape([b, l, self.n_heads, d / self.n_heads]).swap_dims(1, 2)
    }

    /// `query`: `[B, Lq, d]`, `key` and `value`: `[B, Lk, d]`, `pad`: `[B, Lk]` true for keys to
    /// ignore. Returns the context, `[B, Lq, d]`.
    pub fn forward(
        &self,
        query: Tensor<3>,
        key: Tensor<3>,
        value: Tensor<3>,
        pad: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let [b, lq, d] = query.dims();
        let d_head = d / self.n_heads;
        let (q, k, v) = (self.heads(query, &self.query), self.heads(key, &self.key), self.heads(value, &self.value));
        let mut scores = q.matmul(k.transpose()).div_scalar((d_head as f32).sqrt());
        if let Some(pad) = pad {
            let [pb, lk] = pad.dims();
            scores = scores.mask_fill(pad.reshape([pb, 1, 1, lk]), MASKED);
        }
        let weights = self.dropout.forward(crate::learn::kernels::softmax_last(scores));
        let context = weights.matmul(v).swap_dims(1, 2).reshape([b, lq, d]);
        self.output.forward(context)
    }
}
