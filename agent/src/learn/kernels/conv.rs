//! 2-D convolution as im2col + one gemm, forward and backward, on flex's tensors.
//!
//! flex 0.22 runs a 3-channel input (our stem) through a direct small-channel loop and leaves
//! both gradients to burn's generic decompositions: the input gradient as a transposed
//! convolution, the weight gradient as a convolution over batch-swapped tensors (gemm calls with
//! n = 9). Here each pass is a few large gemms: with the patches `cols` of a chunk of images laid
//! out `[C * k * k, images * P]` (P = output pixels per image), the output is `W . cols`, the
//! weight gradient `dY . cols^T` (summed over chunks) and the patches' gradient `W^T . dY`,
//! scattered back by col2im. Chunks keep the patches in cache.
//! Square kernels, one group, no dilation, symmetric padding, f32; bias is added by the caller.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Flex, backend_extension};
use burn_flex::FlexTensor;
use std::borrow::Cow;

use super::flex::{contiguous, generic_ops, on_flex, symmetric_padding, tensor};
use burn::nn::conv::Conv2d;
use burn::prelude::Tensor;

/// The shape of one convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geometry {
    /// Images.
    pub n: usize,
    /// Input channels.
    pub c: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub o: usize,
    /// Kernel side.
    pub k: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
}

impl Geometry {
    fn of(x: &[usize], weight: &[usize], stride: usize, padding: usize) -> Geometry {
        assert!(x.len() == 4 && weight.len() == 4, "conv2d: 4-D input and weight");
        assert_eq!(weight[1], x[1], "conv2d: weight's input channels differ from the input's");
        assert_eq!(weight[2], weight[3], "conv2d: square kernels only");
        Geometry { n: x[0], c: x[1], h: x[2], w: x[3], o: weight[0], k: weight[2], stride, padding }
    }

    /// Output height.
    pub fn ho(&self) -> usize {
        (self.h + 2 * self.padding - self.k) / self.stride + 1
    }

    /// Output width.
    pub fn wo(&self) -> usize {
        (self.w + 2 * self.padding - self.k) / self.stride + 1
    }

    /// Output pixels per image.
    fn p(&self) -> usize {
        self.ho() * self.wo()
    }

    /// Rows of the patch matrix: C * k * k.
    fn patch(&self) -> usize {
        self.c * self.k * self.k
    }

    /// Output columns `[lo, hi)` whose input column `ow * stride + kj - padding` is inside the
    /// image, for kernel column `kj`.
    fn valid_columns(&self, kj: usize) -> (usize, usize) {
        let (s, pad, wo) = (self.stride, self.padding, self.wo());
        let lo = pad.saturating_sub(kj).div_ceil(s).min(wo);
        // ow * s + kj - pad <= w - 1  <=>  ow <= (w - 1 + pad - kj) / s
        let hi = if self.w + pad > kj { ((self.w - 1 + pad - kj) / s + 1).min(wo) } else { 0 };
        (lo, hi.max(lo))
    }
}

/// Images per gemm: enough output columns to keep gemm's kernels busy, few enough that one
/// chunk's patches stay in cache (the whole batch's stem patches are ~70 MB at T = 15).
fn chunk_images(g: &Geometry) -> usize {
    (512 / g.p()).clamp(1, g.n.max(1))
}

/// The input of a chunk of images split by stride phase, so that every patch row reads a
/// contiguous run: phase `(ra, rb)` of a plane holds `x[u * s + ra][v * s + rb]`. With stride 1
/// there is one phase, the input itself.
struct Phases<'a> {
    data: Cow<'a, [f32]>,
    /// Rows of phase row `ra`, columns of phase column `rb`.
    rows: Vec<usize>,
    cols: Vec<usize>,
    /// Offset of phase `(ra, rb)` in a plane: `ra * s + rb`.
    offsets: Vec<usize>,
}

impl<'a> Phases<'a> {
    fn new(x: &'a [f32], g: &Geometry, first: usize, count: usize) -> Phases<'a> {
        let (s, hw) = (g.stride, g.h * g.w);
        let images = &x[first * g.c * hw..(first + count) * g.c * hw];
        let rows: Vec<usize> = (0..s).map(|r| g.h.saturating_sub(r).div_ceil(s)).collect();
        let cols: Vec<usize> = (0..s).map(|r| g.w.saturating_sub(r).div_ceil(s)).collect();
        let mut offsets = Vec::with_capacity(s * s);
        let mut at = 0;
        for &r in &rows {
            for &c in &cols {
                offsets.push(at);
                at += r * c;
            }
        }
        if s == 1 {
            return Phases { data: Cow::Borrowed(images), rows, cols, offsets };
        }
        let mut data = vec![0.0f32; images.len()];
        for (src, dst) in images.chunks_exact(hw).zip(data.chunks_exact_mut(hw)) {
            for ra in 0..s {
                for rb in 0..s {
                    let (off, wp) = (offsets[ra * s + rb], cols[rb]);
                    for u in 0..rows[ra] {
                        let row = &src[(u * s + ra) * g.w..][..g.w];
                        for (d, v) in dst[off + u * wp..][..wp].iter_mut().zip(row[rb..].iter().step_by(s)) {
                            *d = *v;
                        }
                    }
                }
            }
        }
        Phases { data: Cow::Owned(data), rows, cols, offsets }
    }
}

/// The patches of images `first..first + count` of `x` (`[N, C, H, W]`, contiguous) into `cols`:
/// `[C * k * k, count * P]`, every element written (padding as zeros).
fn im2col(x: &[f32], g: &Geometry, first: usize, count: usize, cols: &mut [f32]) {
    let (p, wo, ho, s) = (g.p(), g.wo(), g.ho(), g.stride as isize);
    let width = count * p;
    let phases = Phases::new(x, g, first, count);
    let hw = g.h * g.w;
    for c in 0..g.c {
        for ki in 0..g.k {
            // Input row oh * s + ki - pad = s * (oh + qa) + ra: row oh + qa of phase row ra.
            let a = ki as isize - g.padding as isize;
            let (qa, ra) = (a.div_euclid(s), a.rem_euclid(s) as usize);
            for kj in 0..g.k {
                let b = kj as isize - g.padding as isize;
                let (qb, rb) = (b.div_euclid(s), b.rem_euclid(s) as usize);
                let (hp, wp) = (phases.rows[ra], phases.cols[rb]);
                let row = (c * g.k + ki) * g.k + kj;
                let dst_row = &mut cols[row * width..(row + 1) * width];
                let (lo, hi) = g.valid_columns(kj);
                for i in 0..count {
                    let plane = &phases.data[(i * g.c + c) * hw + phases.offsets[ra * g.stride + rb]..];
                    for oh in 0..ho {
                        let dst = &mut dst_row[i * p + oh * wo..][..wo];
                        let u = oh as isize + qa;
                        if u < 0 || u >= hp as isize {
                            dst.fill(0.0); // a padding row
                            continue;
                        }
                        let src = &plane[u as usize * wp..][..wp];
                        dst[..lo].fill(0.0);
                        dst[hi..].fill(0.0);
                        let start = (lo as isize + qb) as usize;
                        dst[lo..hi].copy_from_slice(&src[start..start + (hi - lo)]);
                    }
                }
            }
        }
    }
}

/// Adds the patch gradients `dcols` (`[C * k * k, count * P]`) of images `first..first + count`
/// onto the input gradient `dx` (`[N, C, H, W]`).
fn col2im(dcols: &[f32], g: &Geometry, first: usize, count: usize, dx: &mut [f32]) {
    let (p, wo, ho) = (g.p(), g.wo(), g.ho());
    let width = count * p;
    for c in 0..g.c {
        for ki in 0..g.k {
            for kj in 0..g.k {
                let row = (c * g.k + ki) * g.k + kj;
                let src_row = &dcols[row * width..(row + 1) * width];
                let (lo, hi) = g.valid_columns(kj);
                for i in 0..count {
                    let plane = &mut dx[((first + i) * g.c + c) * g.h * g.w..][..g.h * g.w];
                    for oh in 0..ho {
                        let Some(ih) = (oh * g.stride + ki).checked_sub(g.padding).filter(|&ih| ih < g.h) else {
                            continue;
                        };
                        let dst = &mut plane[ih * g.w..][..g.w];
                        let src = &src_row[i * p + oh * wo..][..wo];
                        let start = lo * g.stride + kj - g.padding;
                        if g.stride == 1 {
                            for (d, s) in dst[start..start + (hi - lo)].iter_mut().zip(&src[lo..hi]) {
                                *d += s;
                            }
                        } else {
                            for (d, s) in dst[start..].iter_mut().step_by(g.stride).zip(&src[lo..hi]) {
                                *d += s;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// A matrix in memory: pointer, row stride, column stride (elements).
#[derive(Clone, Copy)]
struct Mat {
    ptr: *const f32,
    rs: isize,
    cs: isize,
}

impl Mat {
    fn rows(data: &[f32], cols: usize) -> Mat {
        Mat { ptr: data.as_ptr(), rs: cols as isize, cs: 1 }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    fn transposed(data: &[f32], cols: usize) -> Mat {
        Mat { ptr: data.as_ptr(), rs: 1, cs: cols as isize }
    }
}

/// `dst [m, n] = lhs [m, k] . rhs [k, n]` (plus `dst` when `accumulate`), row-major `dst`.
/// Threads only when the calling pool has more than one (the training workers run on one-thread
/// pools).
fn matmul(dst: &mut [f32], m: usize, n: usize, k: usize, lhs: Mat, rhs: Mat, accumulate: bool) {
    assert_eq!(dst.len(), m * n);
    let parallelism = if rayon::current_num_threads() > 1 && m * n * k >= 1 << 21 {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: `dst` holds m x n elements; `lhs` and `rhs` point into slices the callers size as
    // m x k and k x n under the given strides.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.ptr,
            lhs.cs,
            lhs.rs,
            rhs.ptr,
            rhs.cs,
            rhs.rs,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// Images `first..first + count` of an `[N, O, P]` tensor as the gemm's `[O, count * P]`.
fn gather_images(y: &[f32], g: &Geometry, first: usize, count: usize, out: &mut [f32]) {
    let p = g.p();
    for i in 0..count {
        for o in 0..g.o {
            out[(o * count + i) * p..][..p].copy_from_slice(&y[((first + i) * g.o + o) * p..][..p]);
        }
    }
}

/// The inverse of [`gather_images`]: `[O, count * P]` into images `first..` of `[N, O, P]`.
fn scatter_images(chunk: &[f32], g: &Geometry, first: usize, count: usize, y: &mut [f32]) {
    let p = g.p();
    for i in 0..count {
        for o in 0..g.o {
            y[((first + i) * g.o + o) * p..][..p].copy_from_slice(&chunk[(o * count + i) * p..][..p]);
        }
    }
}

/// The chunks of images one gemm covers: `(first, count)`.
fn chunks(g: &Geometry) -> impl Iterator<Item = (usize, usize)> {
    let (n, step) = (g.n, chunk_images(g));
    (0..n).step_by(step).map(move |first| (first, step.min(n - first)))
}

/// The forward pass: `[N, O, Ho, Wo]`.
fn forward(x: &[f32], weight: &[f32], g: &Geometry) -> Vec<f32> {
    let (p, kk) = (g.p(), g.patch());
    let step = chunk_images(g);
    let mut y = vec![0.0f32; g.n * g.o * p];
    let mut cols = vec![0.0f32; kk * step * p];
    let mut out = vec![0.0f32; if step > 1 { g.o * step * p } else { 0 }];
    for (first, count) in chunks(g) {
        let width = count * p;
        im2col(x, g, first, count, &mut cols[..kk * width]);
        let (w, c) = (Mat::rows(weight, kk), Mat::rows(&cols, width));
        if count == 1 {
            matmul(&mut y[first * g.o * p..][..g.o * p], g.o, p, kk, w, c, false);
        } else {
            matmul(&mut out[..g.o * width], g.o, width, kk, w, c, false);
            scatter_images(&out[..g.o * width], g, first, count, &mut y);
        }
    }
    y
}

/// The backward pass from the output gradient `dy` (`[N, O, Ho, Wo]`): the weight gradient when
/// `x` is given (the input), the input gradient when `weight` is given.
fn backward(
    dy: &[f32],
    x: Option<&[f32]>,
    weight: Option<&[f32]>,
    g: &Geometry,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let (p, kk) = (g.p(), g.patch());
    let step = chunk_images(g);
    let mut dw = x.map(|_| vec![0.0f32; g.o * kk]);
    let mut dx = weight.map(|_| vec![0.0f32; g.n * g.c * g.h * g.w]);
    let mut cols = vec![0.0f32; if x.is_some() || weight.is_some() { kk * step * p } else { 0 }];
    let mut dy_chunk = vec![0.0f32; if step > 1 { g.o * step * p } else { 0 }];
    for (first, count) in chunks(g) {
        let width = count * p;
        let dyc = if count == 1 {
            &dy[first * g.o * p..][..g.o * p]
        } else {
            gather_images(dy, g, first, count, &mut dy_chunk[..g.o * width]);
            &dy_chunk[..g.o * width]
        };
        if let (Some(x), Some(dw)) = (x, dw.as_mut()) {
            im2col(x, g, first, count, &mut cols[..kk * width]);
            matmul(dw, g.o, kk, width, Mat::rows(dyc, width), Mat::transposed(&cols, width), true);
        }
        if let (Some(weight), Some(dx)) = (weight, dx.as_mut()) {
            let dcols = &mut cols[..kk * width];
            matmul(dcols, kk, width, g.o, Mat::transposed(weight, kk), Mat::rows(dyc, width), false);
            col2im(dcols, g, first, count, dx);
        }
    }
    (dw, dx)
}

/// The convolution as a backend extension: flex runs the gemm forward, autodiff over flex adds
/// the backward below.
#[backend_extension(Flex, Autodiff)]
pub trait ConvBackend: Backend {
    /// `x [N, C, H, W]`, `weight [O, C, k, k]` -> `[N, O, Ho, Wo]`.
    fn conv2d_gemm(x: FloatTensor<Self>, weight: FloatTensor<Self>, stride: usize, padding: usize)
    -> FloatTensor<Self>;
}

impl ConvBackend for Flex {
    fn conv2d_gemm(x: FlexTensor, weight: FlexTensor, stride: usize, padding: usize) -> FlexTensor {
        let g = Geometry::of(x.layout().shape(), weight.layout().shape(), stride, padding);
        tensor(forward(&contiguous(&x), &contiguous(&weight), &g), &[g.n, g.o, g.ho(), g.wo()])
    }
}

/// What the backward pass keeps: the input (when the weight needs its gradient: its patches are
/// recomputed chunk by chunk, cheaper than keeping them), the weight (when the input needs its
/// gradient) and the shape.
#[derive(Clone, Debug)]
struct Saved {
    x: Option<FlexTensor>,
    weight: Option<FlexTensor>,
    geometry: Geometry,
}

#[derive(Debug)]
struct ConvBackward;

impl Backward<Flex, 2> for ConvBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_x, node_weight] = ops.parents;
        let grad = grads.consume::<Flex>(&ops.node);
        let Saved { x, weight, geometry: g } = ops.state;
        let x = x.filter(|_| node_weight.is_some());
        let weight = weight.filter(|_| node_x.is_some());
        let (x, weight) = (x.as_ref().map(contiguous), weight.as_ref().map(contiguous));
        let (dw, dx) = backward(&contiguous(&grad), x.as_deref(), weight.as_deref(), &g);
        if let (Some(node), Some(dw)) = (node_weight, dw) {
            grads.register::<Flex>(node.id, tensor(dw, &[g.o, g.c, g.k, g.k]));
        }
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<Flex>(node.id, tensor(dx, &[g.n, g.c, g.h, g.w]));
        }
    }
}

impl<C: CheckpointStrategy> ConvBackend for Autodiff<Flex, C> {
    fn conv2d_gemm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
        padding: usize,
    ) -> FloatTensor<Self> {
        let (x_tracked, weight_tracked) = (x.is_tracked(), weight.is_tracked());
        match ConvBackward.prepare::<C>([x.node(), weight.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (xp, wp) = (x.into_primitive(), weight.into_primitive());
                let g = Geometry::of(xp.layout().shape(), wp.layout().shape(), stride, padding);
                let out = forward(&contiguous(&xp), &contiguous(&wp), &g);
                let saved = Saved { x: weight_tracked.then_some(xp), weight: x_tracked.then_some(wp), geometry: g };
                prep.finish(saved, tensor(out, &[g.n, g.o, g.ho(), g.wo()]))
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(Flex::conv2d_gemm(x.into_primitive(), weight.into_primitive(), stride, padding))
            }
        }
    }
}

/// The padding of `conv` when the gemm kernel applies to it and `x`, else `None`.
fn gemm_padding(conv: &Conv2d, x: &Tensor<4>) -> Option<usize> {
    let [kh, kw] = conv.kernel_size;
    let padding = symmetric_padding(&conv.padding);
    let supported = !generic_ops()
        && kh == kw
        && conv.stride[0] == conv.stride[1]
        && conv.dilation == [1, 1]
        && conv.groups == 1
        && x.dtype() == burn::tensor::DType::F32
        && on_flex(&x.device());
    padding.filter(|_| supported)
}

/// `conv.forward(x)`, through the gemm kernel where it applies.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = gemm_padding(conv, &x) else {
        return conv.forward(x);
    };
    let out = Tensor::<4>::from_dispatch(<burn::backend::Dispatch as ConvBackend>::conv2d_gemm(
        x.into_dispatch(),
        conv.weight.val().into_dispatch(),
        conv.stride[0],
        padding,
    ));
    match &conv.bias {
        Some(bias) => out + bias.val().reshape([1, -1, 1, 1]),
        None => out,
    }
}

#[cfg(test)]
mod tests {
    use super::super::flex::relative_error;
    use super::{conv2d, gemm_padding};
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    use burn::prelude::*;
    use burn::tensor::Distribution;

    /// Our kernel against burn's own conv2d: values and the gradients of input, weight and bias,
    /// on the geometries the backbone uses (stem 7x7/2, 3x3/1, 3x3/2, 1x1/2, 1x1 with bias), odd
    /// sizes that exercise the padding edges, and batches split into several gemm chunks.
    #[test]
    fn gemm_convolution_matches_burns_values_and_gradients() {
        let device = Device::default().autodiff();
        // (n, c_in, side, c_out, kernel, stride, padding, bias)
        let cases = [
            (3, 3, 20, 8, 7, 2, 3, false),
            (2, 6, 9, 5, 3, 1, 1, false),
            (2, 6, 9, 7, 3, 2, 1, false),
            (3, 4, 8, 6, 1, 2, 0, false),
            (2, 5, 4, 9, 1, 1, 0, true),
            (1, 2, 7, 3, 3, 3, 2, false),
            // 576 output pixels: one image per gemm; 100 pixels, 7 images: chunks of 5 and 2.
            (2, 3, 48, 4, 7, 2, 3, false),
            (7, 2, 20, 3, 7, 2, 3, false),
        ];
        for (n, c, side, o, k, stride, padding, bias) in cases {
            let conv = Conv2dConfig::new([c, o], [k, k])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(padding, padding, padding, padding))
                .with_bias(bias)
                .init(&device);
            let x = Tensor::<4>::random([n, c, side, side], Distribution::Normal(0.0, 1.0), &device);
            assert_eq!(gemm_padding(&conv, &x), Some(padding), "our kernel runs");
            let run = |ours: bool| {
                let x = x.clone().detach().require_grad();
                let y = if ours { conv2d(&conv, x.clone()) } else { conv.forward(x.clone()) };
                let probe = Tensor::<4>::ones(y.dims(), &device).mul_scalar(0.5) + y.clone().sin();
                let grads = (y.clone() * probe.detach()).sum().backward();
                let dx = x.grad(&grads).expect("input gradient");
                let dw = conv.weight.val().grad(&grads).expect("weight gradient");
                let db = conv.bias.as_ref().map(|b| b.val().grad(&grads).expect("bias gradient"));
                (y.inner(), dx, dw, db)
            };
            let (y, dx, dw, db) = run(true);
            let (y_ref, dx_ref, dw_ref, db_ref) = run(false);
            let what = format!("n {n} c {c} side {side} o {o} k {k} stride {stride} padding {padding}");
            assert_eq!(y.dims(), y_ref.dims(), "{what}");
            assert!(relative_error(y, y_ref) < 1e-5, "output, {what}");
            assert!(relative_error(dx, dx_ref) < 1e-5, "input gradient, {what}");
            assert!(relative_error(dw, dw_ref) < 1e-5, "weight gradient, {what}");
            if let (Some(db), Some(db_ref)) = (db, db_ref) {
                assert!(relative_error(db, db_ref) < 1e-5, "bias gradient, {what}");
            }
        }
    }

    /// Without autodiff (the policy), the same values as burn's conv2d.
    #[test]
    fn gemm_convolution_matches_burn_without_autodiff() {
        let device = Device::default();
        let conv = Conv2dConfig::new([3, 8], [7, 7])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(3, 3, 3, 3))
            .with_bias(false)
            .init(&device);
        let x = Tensor::<4>::random([2, 3, 16, 16], Distribution::Uniform(0.0, 1.0), &device);
        assert_eq!(gemm_padding(&conv, &x), Some(3), "our kernel runs");
        assert!(relative_error(conv2d(&conv, x.clone()), conv.forward(x)) < 1e-5);
    }
}
