//! MACT (and ACT as its `history = 1` case): the paper's network in burn.
//!
//! Each part is a `Config` + `Module` pair: [`resnet`] (the backbone, one per image modality),
//! [`posemb`] (the hybrid temporal-spatial tables of eq. 2), [`transformer`] (DETR/ACT layers)
//! and [`cvae`] (the style-latent encoder used in training). [`Mact`] wires them:
//!
//! ```text
//! frames (T x RGB [, T x depth]) -> backbone -> 1x1 proj -> tokens + spatial[cell] + temporal[t]
//! [latent z, tip position, P past tips, T*h*w image tokens (x2 with depth)] -> encoder -> memory
//! K learned queries -> decoder (cross-attends to memory) -> linear -> K x 3 tip offsets
//! ```

pub mod attention;
pub mod cvae;
pub mod dropout;
pub mod posemb;
pub mod resnet;
pub mod transformer;

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use cvae::{CvaeEncoder, CvaeEncoderConfig};
use resnet::{ResNet, ResNetConfig};
use transformer::{DecoderLayer, EncoderLayer, LayerConfig};

/// Every hyperparameter of the network (saved beside each checkpoint). Every field has a
/// default (the `cpu` preset's, at T = 1 and K = 5), so a config is built by name:
/// `MactConfig::new().with_history(5).with_d_model(256)`.
#[derive(Config, Debug)]
pub struct MactConfig {
    /// Side of the square input images (pixels).
    #[config(default = 64)]
    pub image_size: usize,
    /// T: frames of image history (ACT: 1).
    #[config(default = 1)]
    pub history: usize,
    /// Steps between consecutive memory frames: the T frames are those of steps t, t - s, ...,
    /// t - (T - 1) s, so they span (T - 1) s + 1 steps at the cost of T (1: the paper's
    /// consecutive frames).
    #[config(default = 1)]
    pub frame_stride: usize,
    /// P: past tip positions given as tokens of their own beside the current one (0: none), a
    /// proprioceptive memory far cheaper than frames: a linear layer per token, no backbone.
    #[config(default = 0)]
    pub position_history: usize,
    /// Steps between the past positions: they reach P x stride steps back.
    #[config(default = 1)]
    pub position_stride: usize,
    /// K: predicted future tip positions (the chunk size).
    #[config(default = 5)]
    pub chunk: usize,
    /// Token width d.
    #[config(default = 128)]
    pub d_model: usize,
    /// Attention heads.
    #[config(default = 8)]
    pub n_heads: usize,
    /// Feed-forward width.
    #[config(default = 512)]
    pub d_ff: usize,
    /// Encoder layers.
    #[config(default = 4)]
    pub encoder_layers: usize,
    /// Decoder layers.
    #[config(default = 1)]
    pub decoder_layers: usize,
    /// CVAE encoder layers.
    #[config(default = 4)]
    pub cvae_layers: usize,
    /// Style latent size.
    #[config(default = 32)]
    pub latent_dim: usize,
    /// Dropout in the transformer.
    #[config(default = 0.1)]
    pub dropout: f64,
    /// Image backbone (the depth backbone, when used, is a second one of the same shape).
    #[config(default = "ResNetConfig::new(16)")]
    pub backbone: ResNetConfig,
    /// A second backbone for depth (mm scaled, duplicated to 3 channels).
    #[config(default = false)]
    pub depth: bool,
    /// Add the temporal part of the positional embedding (false: the PosEmb ablation).
    #[config(default = true)]
    pub temporal_embedding: bool,
    /// Xavier-uniform initialisation of the transformer encoder's and decoder's linears, as
    /// DETR and ACT reset them (the CVAE encoder keeps burn's default, as ACT's keeps PyTorch's).
    #[config(default = false)]
    pub xavier: bool,
}

/// The network.
#[derive(Module, Debug)]
pub struct Mact {
    rgb_backbone: ResNet,
    rgb_proj: Conv2d,
    depth_backbone: Option<ResNet>,
    depth_proj: Option<Conv2d>,
    state_proj: Linear,
    latent_proj: Linear,
    /// Past tip positions to tokens (with past positions).
    position_proj: Option<Linear>,
    extra_pos: Embedding,
    encoder: Vec<EncoderLayer>,
    queries: Embedding,
    decoder: Vec<DecoderLayer>,
    decoder_norm: LayerNorm,
    head: Linear,
    cvae: CvaeEncoder,
    /// `[1, T * h * w (x2 with depth), d]`: the hybrid positional table of the image tokens.
    image_pos: Param<Tensor<3>>,
    /// `[1, P, d]`: the sinusoidal table of the past positions' tokens (eq. 2 over their age).
    position_pos: Option<Param<Tensor<3>>>,
}

/// Per-frame image features: what the backbone gives one frame, `[N, h * w, d]` per modality.
#[derive(Clone, Debug)]
pub struct FrameFeatures {
    /// RGB tokens.
    pub rgb: Tensor<3>,
    /// Depth tokens (with a depth backbone).
    pub depth: Option<Tensor<3>>,
}

impl FrameFeatures {
    /// Gathers frames `index` (`[B * T]`) into windows: `[B, T * h * w (x2), d]`.
    pub fn windows(&self, index: Tensor<1, Int>, batch: usize) -> Tensor<3> {
        let gather = |f: &Tensor<3>| {
            let [_, cells, d] = f.dims();
            let g = f.clone().select(0, index.clone());
            let frames = g.dims()[0] / batch;
            g.reshape([batch, frames * cells, d])
        };
        match &self.depth {
            None => gather(&self.rgb),
            Some(depth) => Tensor::cat(vec![gather(&self.rgb), gather(depth)], 1),
        }
    }
}

impl MactConfig {
    /// Side of the backbone's feature map.
    pub fn feature_side(&self) -> usize {
        self.backbone.out_side(self.image_size)
    }

    /// Steps the memory spans, the current one included: (T - 1) x stride + 1.
    pub fn span(&self) -> usize {
        (self.history.max(1) - 1) * self.frame_stride.max(1) + 1
    }

    /// Image tokens per frame and modality.
    pub fn cells(&self) -> usize {
        self.feature_side().pow(2)
    }

    fn layer(&self) -> LayerConfig {
        LayerConfig::new(self.d_model, self.n_heads, self.d_ff).with_dropout(self.dropout)
    }

    /// Builds the network with fresh weights.
    pub fn init(&self, device: &Device) -> Mact {
        let c = self.backbone.out_channels();
        let proj = || Conv2dConfig::new([c, self.d_model], [1, 1]).init(device);
        let side = self.feature_side();
        let mut table = posemb::hybrid_table(self.history, side, side, self.d_model, self.temporal_embedding);
        if self.depth {
            // One table shared by both backbones (the paper: no distinction between cameras).
            table.extend_from_within(..);
        }
        let tokens = table.len() / self.d_model;
        let image_pos = Tensor::<3>::from_data(TensorData::new(table, [1, tokens, self.d_model]), device);
        let layer = self.layer();
        let transformer_layer = layer.clone().with_xavier(self.xavier);
        let p = self.position_history;
        let position_pos = (p > 0).then(|| {
            // Ages 1..=P (0 would be the current position's).
            let table = posemb::sinusoid_table(p + 1, self.d_model)[self.d_model..].to_vec();
            Param::from_tensor(Tensor::<3>::from_data(TensorData::new(table, [1, p, self.d_model]), device))
                .set_require_grad(false)
        });
        Mact {
            rgb_backbone: self.backbone.init(device),
            rgb_proj: proj(),
            depth_backbone: self.depth.then(|| self.backbone.init(device)),
            depth_proj: self.depth.then(proj),
            state_proj: LinearConfig::new(3, self.d_model).init(device),
            latent_proj: LinearConfig::new(self.latent_dim, self.d_model).init(device),
            position_proj: (p > 0).then(|| LinearConfig::new(3, self.d_model).init(device)),
            extra_pos: EmbeddingConfig::new(2, self.d_model).init(device),
            encoder: (0..self.encoder_layers).map(|_| transformer_layer.init_encoder(device)).collect(),
            queries: EmbeddingConfig::new(self.chunk, self.d_model).init(device),
            decoder: (0..self.decoder_layers).map(|_| transformer_layer.init_decoder(device)).collect(),
            decoder_norm: LayerNormConfig::new(self.d_model).init(device),
            head: LinearConfig::new(self.d_model, 3).init(device),
            cvae: CvaeEncoderConfig::new(layer, self.cvae_layers, self.chunk, self.latent_dim).init(device),
            // A constant: never trained.
            image_pos: Param::from_tensor(image_pos).set_require_grad(false),
            position_pos,
        }
    }
}

fn tokens(backbone: &ResNet, proj: &Conv2d, images: Tensor<4>) -> Tensor<3> {
    let f = crate::learn::kernels::conv2d(proj, backbone.forward(images));
    let [n, d, h, w] = f.dims();
    f.reshape([n, d, h * w]).swap_dims(1, 2)
}

impl Mact {
    /// Size of the style latent.
    pub fn latent_dim(&self) -> usize {
        self.latent_proj.weight.dims()[0]
    }

    /// Runs the backbones on `N` frames: RGB `[N, 3, S, S]`, depth `[N, 3, S, S]` (with a
    /// depth backbone), both already normalised.
    pub fn encode_frames(&self, rgb: Tensor<4>, depth: Option<Tensor<4>>) -> FrameFeatures {
        let rgb = tokens(&self.rgb_backbone, &self.rgb_proj, rgb);
        let depth = match (&self.depth_backbone, &self.depth_proj, depth) {
            (Some(b), Some(p), Some(d)) => Some(tokens(b, p, d)),
            _ => None,
        };
        FrameFeatures { rgb, depth }
    }

    /// [`Mact::encode_frames`] with gradients through the first `tracked` frames only: the rest
    /// (memory frames) run forward on a copy of the backbones that records no graph, about a
    /// third of a trained frame's cost. Each group is normalised by its own batch statistics;
    /// both update the shared running statistics.
    pub fn encode_frames_tracking(&self, rgb: Tensor<4>, depth: Option<Tensor<4>>, tracked: usize) -> FrameFeatures {
        let n = rgb.dims()[0];
        if tracked >= n {
            return self.encode_frames(rgb, depth);
        }
        let split = |t: Tensor<4>| (t.clone().narrow(0, 0, tracked), t.narrow(0, tracked, n - tracked));
        let untracked = |backbone: &ResNet, proj: &Conv2d, images: Tensor<4>| {
            tokens(&backbone.clone().no_grad(), &proj.clone().no_grad(), images).detach()
        };
        let (rgb_current, rgb_memory) = split(rgb);
        let mut rgb = untracked(&self.rgb_backbone, &self.rgb_proj, rgb_memory);
        if tracked > 0 {
            rgb = Tensor::cat(vec![tokens(&self.rgb_backbone, &self.rgb_proj, rgb_current), rgb], 0);
        }
        let depth = match (&self.depth_backbone, &self.depth_proj, depth) {
            (Some(b), Some(p), Some(d)) => {
                let (current, memory) = split(d);
                let memory = untracked(b, p, memory);
                Some(if tracked > 0 { Tensor::cat(vec![tokens(b, p, current), memory], 0) } else { memory })
            }
            _ => None,
        };
        FrameFeatures { rgb, depth }
    }

    /// The style latent's posterior from the ground-truth chunk: `(mu, logvar)`, `[B, latent]`.
    /// `state`: `[B, 3]`, `actions`: `[B, K, 3]` (normalised), `pad`: `[B, K]` true past the
    /// episode's end.
    pub fn posterior(&self, state: Tensor<2>, actions: Tensor<3>, pad: Tensor<2, Bool>) -> (Tensor<2>, Tensor<2>) {
        self.cvae.forward(state, actions, pad)
    }

    /// Predicts the normalised chunk `[B, K, 3]` from windows of image tokens
    /// (`[B, T * h * w (x2), d]`, see [`FrameFeatures::windows`]), the tip `[B, 3]`, the past
    /// tips (`[B, P, 3]`, newest first, with past-position tokens) and the latent `[B, latent]`.
    pub fn decode(
        &self,
        image_tokens: Tensor<3>,
        state: Tensor<2>,
        past: Option<Tensor<3>>,
        z: Tensor<2>,
    ) -> Tensor<3> {
        let [b, _, d] = image_tokens.dims();
        let latent = self.latent_proj.forward(z).unsqueeze_dim::<3>(1);
        let proprio = self.state_proj.forward(state).unsqueeze_dim::<3>(1);
        let mut tokens = vec![latent, proprio];
        let mut pos = vec![self.extra_pos.weight.val().unsqueeze_dim::<3>(0)];
        if let (Some(proj), Some(table)) = (&self.position_proj, &self.position_pos) {
            let past = past.expect("past positions for a network with past-position tokens");
            tokens.push(proj.forward(past));
            pos.push(table.val());
        }
        tokens.push(image_tokens);
        pos.push(self.image_pos.val());
        let memory = Tensor::cat(tokens, 1);
        let pos = Tensor::cat(pos, 1);
        let mut memory = memory;
        for layer in &self.encoder {
            memory = layer.forward(memory, pos.clone(), None);
        }
        let query_pos = self.queries.weight.val().unsqueeze_dim::<3>(0);
        let k = query_pos.dims()[1];
        let mut tgt = Tensor::zeros([b, k, d], &memory.device());
        for layer in &self.decoder {
            tgt = layer.forward(tgt, query_pos.clone(), memory.clone(), pos.clone());
        }
        self.head.forward(crate::learn::kernels::layer_norm(&self.decoder_norm, tgt))
    }
}
