//! A ResNet-style image backbone (He et al.'s basic blocks, ResNet-18 layout), written here
//! because burn ships none. `width` scales every stage; `stages` (1-4) truncates the network to
//! keep a larger feature map for small images.

use crate::learn::kernels::{batch_norm, conv2d, max_pool2d};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::norm::{BatchNorm, BatchNormConfig, GroupNorm, GroupNormConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// Which normalisation the backbone uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum NormKind {
    /// BatchNorm (ResNet's own; statistics over the batch's frames).
    Batch,
    /// GroupNorm with 8 groups (per frame, independent of the batch).
    Group,
}

/// A normalisation layer of either kind.
#[derive(Module, Debug)]
pub struct Norm {
    batch: Option<BatchNorm>,
    group: Option<GroupNorm>,
}

impl Norm {
    fn new(kind: NormKind, channels: usize, device: &Device) -> Self {
        match kind {
            NormKind::Batch => Norm { batch: Some(BatchNormConfig::new(channels).init(device)), group: None },
            NormKind::Group => {
                Norm { batch: None, group: Some(GroupNormConfig::new(8.min(channels), channels).init(device)) }
            }
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match (&self.batch, &self.group) {
            (Some(b), _) => batch_norm(b, x),
            (_, Some(g)) => g.forward(x),
            _ => x,
        }
    }
}

fn conv(c_in: usize, c_out: usize, kernel: usize, stride: usize, device: &Device) -> Conv2d {
    let p = kernel / 2;
    Conv2dConfig::new([c_in, c_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(false)
        .init(device)
}

/// Configuration of one basic block: two 3x3 convolutions and a shortcut.
#[derive(Config, Debug)]
pub struct BasicBlockConfig {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Stride of the first convolution (2 halves the map).
    pub stride: usize,
    /// Normalisation.
    pub norm: NormKind,
}

/// conv-norm-relu-conv-norm plus a (projected) shortcut, then relu.
#[derive(Module, Debug)]
pub struct BasicBlock {
    conv1: Conv2d,
    norm1: Norm,
    conv2: Conv2d,
    norm2: Norm,
    down: Option<Conv2d>,
    down_norm: Option<Norm>,
}

impl BasicBlockConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> BasicBlock {
        let project = self.stride != 1 || self.c_in != self.c_out;
        BasicBlock {
            conv1: conv(self.c_in, self.c_out, 3, self.stride, device),
            norm1: Norm::new(self.norm, self.c_out, device),
            conv2: conv(self.c_out, self.c_out, 3, 1, device),
            norm2: Norm::new(self.norm, self.c_out, device),
            down: project.then(|| conv(self.c_in, self.c_out, 1, self.stride, device)),
            down_norm: project.then(|| Norm::new(self.norm, self.c_out, device)),
        }
    }
}

impl BasicBlock {
    /// `[N, c_in, H, W]` -> `[N, c_out, H / stride, W / stride]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(self.norm1.forward(conv2d(&self.conv1, x.clone())));
        let y = self.norm2.forward(conv2d(&self.conv2, y));
        let shortcut = match (&self.down, &self.down_norm) {
            (Some(d), Some(n)) => n.forward(conv2d(d, x)),
            _ => x,
        };
        relu(y + shortcut)
    }
}

/// Configuration of the backbone.
#[derive(Config, Debug)]
pub struct ResNetConfig {
    /// Channels of the stem and first stage (ResNet-18: 64); stage i has `width * 2^i`.
    pub width: usize,
    /// Stages kept (ResNet-18: 4; output stride 4 * 2^(stages - 1)).
    #[config(default = 4)]
    pub stages: usize,
    /// Basic blocks per stage (ResNet-18: 2).
    #[config(default = 2)]
    pub blocks: usize,
    /// Normalisation.
    #[config(default = "NormKind::Batch")]
    pub norm: NormKind,
}

/// Stem (7x7 stride-2 conv, norm, relu, 3x3 stride-2 max pool) and the stages.
#[derive(Module, Debug)]
pub struct ResNet {
    stem: Conv2d,
    stem_norm: Norm,
    pool: MaxPool2d,
    blocks: Vec<BasicBlock>,
}

impl ResNetConfig {
    /// `n` when a ResNet-18 layout can keep that many stages (1-4), else the error naming
    /// `--backbone-stages`.
    pub fn checked_stages(n: usize) -> Result<usize, String> {
        if (1..=4).contains(&n) { Ok(n) } else { Err(format!("invalid `--backbone-stages` {n}: 1 to 4")) }
    }

    /// Channels of the output feature map.
    pub fn out_channels(&self) -> usize {
        self.width << (self.stages - 1)
    }

    /// Side of the output feature map for a square input of side `image`.
    pub fn out_side(&self, image: usize) -> usize {
        let mut s = image.div_ceil(2).div_ceil(2); // stem conv and pool
        for _ in 1..self.stages {
            s = s.div_ceil(2);
        }
        s
    }

    /// Builds the backbone (3 input channels).
    pub fn init(&self, device: &Device) -> ResNet {
        let mut blocks = Vec::new();
        let mut c_in = self.width;
        for stage in 0..self.stages {
            let c_out = self.width << stage;
            for b in 0..self.blocks {
                let stride = if b == 0 && stage > 0 { 2 } else { 1 };
                blocks.push(BasicBlockConfig::new(c_in, c_out, stride, self.norm).init(device));
                c_in = c_out;
            }
        }
        ResNet {
            stem: conv(3, self.width, 7, 2, device),
            stem_norm: Norm::new(self.norm, self.width, device),
            pool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            blocks,
        }
    }
}

impl ResNet {
    /// `[N, 3, H, W]` -> `[N, C, h, w]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = max_pool2d(&self.pool, relu(self.stem_norm.forward(conv2d(&self.stem, x))));
        for block in &self.blocks {
            x = block.forward(x);
        }
        x
    }
}
