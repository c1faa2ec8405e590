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
use std::ops::Range;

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

    /// Stride 1 and an output the input's size (`2 * padding == k - 1`).
    fn keeps_size(&self) -> bool {
        self.stride == 1 && 2 * self.padding + 1 == self.k
    }

    /// For [`Geometry::keeps_size`] convolutions: the offset from an output position to the
    /// input position that kernel tap `(ki, kj)` reads, in a `[H, W]` plane.
    fn shift(&self, ki: usize, kj: usize) -> isize {
        (ki as isize - self.padding as isize) * self.w as isize + kj as isize - self.padding as isize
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
        // Only the phases some kernel tap reads (a 1x1 stride-2 convolution reads one of four).
        let used: Vec<bool> = (0..s).map(|r| (0..g.k).any(|t| (t + s * g.padding - g.padding) % s == r)).collect();
        let mut data = vec![0.0f32; images.len()];
        for (src, dst) in images.chunks_exact(hw).zip(data.chunks_exact_mut(hw)) {
            for (r, row) in src.chunks_exact(g.w).enumerate() {
                let (ra, u) = (r % s, r / s);
                if !used[ra] {
                    continue;
                }
                for rb in (0..s).filter(|&rb| used[rb]) {
                    let (off, wp) = (offsets[ra * s + rb], cols[rb]);
                    let out = &mut dst[off + u * wp..][..wp];
                    if s == 2 {
                        // The common case, as a loop the compiler unrolls.
                        for (v, d) in out.iter_mut().enumerate() {
                            *d = row[2 * v + rb];
                        }
                    } else {
                        for (d, v) in out.iter_mut().zip(row[rb..].iter().step_by(s)) {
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
    if g.keeps_size() { im2col_shifted(x, g, first, count, cols) } else { im2col_phased(x, g, first, count, cols) }
}

/// The input gradient of images `first..first + count` in `dx` (`[N, C, H, W]`, those images
/// zero before) from their patch gradients `dcols` (`[C * k * k, count * P]`, scratch afterwards).
fn col2im(dcols: &mut [f32], g: &Geometry, first: usize, count: usize, dx: &mut [f32]) {
    if g.keeps_size() { col2im_shifted(dcols, g, first, count, dx) } else { col2im_phased(dcols, g, first, count, dx) }
}

/// [`im2col`] for a stride-1 convolution that keeps the image size. Laid out `[C, count * H * W]`,
/// patch row `(c, ki, kj)` is channel `c` shifted by `(ki - pad) * W + (kj - pad)`: one copy per
/// row, then the positions that fall in the padding (or in the neighbouring image row) zeroed.
fn im2col_shifted(x: &[f32], g: &Geometry, first: usize, count: usize, cols: &mut [f32]) {
    let width = count * g.h * g.w;
    let mut xc = vec![0.0f32; g.c * width];
    gather_images(x, g.c, g.h * g.w, first, count, &mut xc);
    for (c, channel) in xc.chunks_exact(width).enumerate() {
        for ki in 0..g.k {
            for kj in 0..g.k {
                let row = (c * g.k + ki) * g.k + kj;
                let dst = &mut cols[row * width..(row + 1) * width];
                match shifted_range(g, ki, kj, width) {
                    Some((columns, source)) => {
                        dst[..columns.start].fill(0.0);
                        dst[columns.end..].fill(0.0);
                        dst[columns].copy_from_slice(&channel[source]);
                    }
                    None => dst.fill(0.0),
                }
                zero_padding(dst, g, count, ki, kj);
            }
        }
    }
}

/// [`col2im`] for [`im2col_shifted`]'s convolutions: the padding positions of `dcols` zeroed,
/// each row added back shifted, in one pass.
fn col2im_shifted(dcols: &mut [f32], g: &Geometry, first: usize, count: usize, dx: &mut [f32]) {
    let width = count * g.h * g.w;
    let mut dxc = vec![0.0f32; g.c * width];
    for (c, channel) in dxc.chunks_exact_mut(width).enumerate() {
        for ki in 0..g.k {
            for kj in 0..g.k {
                let row = (c * g.k + ki) * g.k + kj;
                let src = &mut dcols[row * width..(row + 1) * width];
                zero_padding(src, g, count, ki, kj);
                if let Some((columns, source)) = shifted_range(g, ki, kj, width) {
                    for (d, s) in channel[source].iter_mut().zip(&src[columns]) {
                        *d += s;
                    }
                }
            }
        }
    }
    scatter_images(&dxc, g.c, g.h * g.w, first, count, dx);
}

/// The columns of a shifted patch row whose source lies inside the chunk, and those sources;
/// `None` when the tap reaches past the whole chunk (planes smaller than it reaches, as 1x1).
fn shifted_range(g: &Geometry, ki: usize, kj: usize, width: usize) -> Option<(Range<usize>, Range<usize>)> {
    let shift = g.shift(ki, kj);
    let lo = (-shift).clamp(0, width as isize) as usize;
    let hi = (width as isize - shift).clamp(lo as isize, width as isize) as usize;
    let source = |column: usize| (column as isize + shift) as usize;
    (lo < hi).then(|| (lo..hi, source(lo)..source(hi)))
}

/// Zeroes the entries of a shifted patch row (`[count * H * W]`) whose input position is padding.
fn zero_padding(row: &mut [f32], g: &Geometry, count: usize, ki: usize, kj: usize) {
    let (h, w, pad) = (g.h, g.w, g.padding);
    let (lo, hi) = g.valid_columns(kj);
    // Output rows oh with oh + ki - pad outside [0, h).
    let (top, bottom) = (pad.saturating_sub(ki).min(h), (ki.saturating_sub(pad)).min(h));
    for image in row.chunks_exact_mut(h * w) {
        image[..top * w].fill(0.0);
        image[(h - bottom) * w..].fill(0.0);
        // Column by column: a tap reaches past the edge by at most `pad` columns, and fill calls
        // per line cost more than these few stores.
        for column in (0..lo).chain(hi..w) {
            for v in image[column..].iter_mut().step_by(w) {
                *v = 0.0;
            }
        }
    }
    debug_assert_eq!(row.len(), count * h * w);
}

/// [`im2col`] for any geometry: per output row, from the input split by stride phase.
fn im2col_phased(x: &[f32], g: &Geometry, first: usize, count: usize, cols: &mut [f32]) {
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

/// [`col2im`] for any geometry.
fn col2im_phased(dcols: &[f32], g: &Geometry, first: usize, count: usize, dx: &mut [f32]) {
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

/// How `dst` is laid out in memory.
#[derive(Clone, Copy)]
enum Layout {
    RowMajor,
    /// Column-major: what gemm's microkernel writes natively, so gemm keeps `lhs` as the row side.
    ColumnMajor,
}

/// `dst [m, n] = lhs [m, k] . rhs [k, n]` (plus `dst` when `accumulate`).
/// Threads only when the calling pool has more than one (the training workers run on one-thread
/// pools).
#[allow(clippy::too_many_arguments)]
fn matmul(dst: &mut [f32], layout: Layout, m: usize, n: usize, k: usize, lhs: Mat, rhs: Mat, accumulate: bool) {
    assert_eq!(dst.len(), m * n);
    let parallelism = if rayon::current_num_threads() > 1 && m * n * k >= 1 << 21 {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    let (dst_cs, dst_rs) = match layout {
        Layout::RowMajor => (1, n as isize),
        Layout::ColumnMajor => (m as isize, 1),
    };
    // SAFETY: `dst` holds m x n elements; `lhs` and `rhs` point into slices the callers size as
    // m x k and k x n under the given strides.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_cs,
            dst_rs,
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

/// Images `first..first + count` of an `[N, C, P]` tensor as `[C, count * P]`: the gemm's
/// layout, where each channel's images lie side by side.
fn gather_images(y: &[f32], channels: usize, p: usize, first: usize, count: usize, out: &mut [f32]) {
    for i in 0..count {
        for c in 0..channels {
            out[(c * count + i) * p..][..p].copy_from_slice(&y[((first + i) * channels + c) * p..][..p]);
        }
    }
}

/// The inverse of [`gather_images`]: `[C, count * P]` into images `first..` of `[N, C, P]`.
fn scatter_images(chunk: &[f32], channels: usize, p: usize, first: usize, count: usize, y: &mut [f32]) {
    for i in 0..count {
        for c in 0..channels {
            y[((first + i) * channels + c) * p..][..p].copy_from_slice(&chunk[(c * count + i) * p..][..p]);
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
            matmul(&mut y[first * g.o * p..][..g.o * p], Layout::RowMajor, g.o, p, kk, w, c, false);
        } else {
            matmul(&mut out[..g.o * width], Layout::RowMajor, g.o, width, kk, w, c, false);
            scatter_images(&out[..g.o * width], g.o, p, first, count, &mut y);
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
    let mut dw = x.map(|_| vec![0.0f32; g.o * kk]); // column-major until the end
    let mut dx = weight.map(|_| vec![0.0f32; g.n * g.c * g.h * g.w]);
    let mut cols = vec![0.0f32; if x.is_some() || weight.is_some() { kk * step * p } else { 0 }];
    let mut dy_chunk = vec![0.0f32; if step > 1 { g.o * step * p } else { 0 }];
    for (first, count) in chunks(g) {
        let width = count * p;
        let dyc = if count == 1 {
            &dy[first * g.o * p..][..g.o * p]
        } else {
            gather_images(dy, g.o, p, first, count, &mut dy_chunk[..g.o * width]);
            &dy_chunk[..g.o * width]
        };
        if let (Some(x), Some(dw)) = (x, dw.as_mut()) {
            im2col(x, g, first, count, &mut cols[..kk * width]);
            // dW [O, kk] written column-major: gemm then packs the small dY (O x width) and reads
            // the patches in place; row-major, it packs (transposes) all the patches first.
            let (lhs, rhs) = (Mat::rows(dyc, width), Mat::transposed(&cols, width));
            matmul(dw, Layout::ColumnMajor, g.o, kk, width, lhs, rhs, true);
        }
        if let (Some(weight), Some(dx)) = (weight, dx.as_mut()) {
            let dcols = &mut cols[..kk * width];
            let (lhs, rhs) = (Mat::transposed(weight, kk), Mat::rows(dyc, width));
            matmul(dcols, Layout::RowMajor, kk, width, g.o, lhs, rhs, false);
            col2im(dcols, g, first, count, dx);
        }
    }
    (dw.map(|dw| row_major(&dw, g.o, kk)), dx)
}

/// A column-major `[m, n]` matrix, row-major.
fn row_major(column_major: &[f32], m: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; m * n];
    for (j, column) in column_major.chunks_exact(m).enumerate() {
        for (i, &v) in column.iter().enumerate() {
            out[i * n + j] = v;
        }
    }
    out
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
            // Stride 1 keeping the size (the shifted patch rows): 144 pixels, chunks of 3, 3, 1;
            // planes smaller than the taps reach (the last stage of a 32 px input: 1 x 1).
            (7, 3, 12, 4, 3, 1, 1, false),
            (1, 2, 1, 3, 3, 1, 1, false),
            (3, 2, 2, 3, 3, 1, 1, false),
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
