//! Image preprocessing shared by training and inference: resizing recorded frames to the
//! network's input size and scaling them into the network's input range.

/// Square-image box filter: each output pixel averages the input pixels whose centres fall in
/// its footprint. `channels` interleaved values per pixel; `valid` skips zeros (depth: 0 is
/// "no reading", not a distance).
fn resize<T: Copy + Into<f32>>(src: &[T], from: usize, to: usize, channels: usize, skip_zero: bool) -> Vec<f32> {
    let mut out = vec![0.0f32; to * to * channels];
    let scale = from as f32 / to as f32;
    let span = |o: usize| {
        let lo = ((o as f32 * scale).ceil() as usize).min(from - 1);
        let hi = (((o + 1) as f32 * scale).ceil() as usize).clamp(lo + 1, from);
        lo..hi
    };
    for oy in 0..to {
        for ox in 0..to {
            for c in 0..channels {
                let (mut sum, mut n) = (0.0f32, 0u32);
                for y in span(oy) {
                    for x in span(ox) {
                        let v: f32 = src[(y * from + x) * channels + c].into();
                        if !(skip_zero && v == 0.0) {
                            sum += v;
                            n += 1;
                        }
                    }
                }
                out[(oy * to + ox) * channels + c] = if n > 0 { sum / n as f32 } else { 0.0 };
            }
        }
    }
    out
}

/// RGB bytes of side `from` -> side `to`.
pub fn resize_rgb(rgb: &[u8], from: usize, to: usize) -> Vec<u8> {
    if from == to {
        return rgb.to_vec();
    }
    resize(rgb, from, to, 3, false).into_iter().map(|v| v.round() as u8).collect()
}

/// Depth in millimetres (0 = invalid) of side `from` -> side `to`, averaging valid readings.
pub fn resize_depth_mm(depth: &[u16], from: usize, to: usize) -> Vec<u16> {
    if from == to {
        return depth.to_vec();
    }
    let wide: Vec<f32> = depth.iter().map(|&d| d as f32).collect();
    resize(&wide, from, to, 1, true).into_iter().map(|v| v.round() as u16).collect()
}

/// A random translation of up to `max` pixels on each axis (0: none, and no draw).
pub fn draw_shift(max: usize, rng: &mut tissue_scan_core::rng::Rng) -> (isize, isize) {
    if max == 0 {
        return (0, 0);
    }
    let mut axis = || rng.below(2 * max + 1) as isize - max as isize;
    (axis(), axis())
}

/// A square image of side `n` (`channels` interleaved values per pixel) moved by `(dx, dy)`
/// pixels, its edge pixels repeated into the uncovered border: `image` itself when the shift is
/// none, else written into `scratch` (the image's size), which is returned.
pub fn shifted<'a, T: Copy>(
    image: &'a [T],
    scratch: &'a mut [T],
    n: usize,
    channels: usize,
    (dx, dy): (isize, isize),
) -> &'a [T] {
    if (dx, dy) == (0, 0) {
        return image;
    }
    let from = |v: usize, d: isize| (v as isize - d).clamp(0, n as isize - 1) as usize;
    for y in 0..n {
        for x in 0..n {
            let (sx, sy) = (from(x, dx), from(y, dy));
            let (to, at) = (channels * (y * n + x), channels * (sy * n + sx));
            scratch[to..to + channels].copy_from_slice(&image[at..at + channels]);
        }
    }
    scratch
}

/// ImageNet mean and std (the backbone's usual input scaling), per RGB channel.
const RGB_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const RGB_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Appends one RGB frame (HWC bytes) as normalised CHW floats.
pub fn push_rgb(out: &mut Vec<f32>, rgb: &[u8], size: usize) {
    for c in 0..3 {
        out.extend((0..size * size).map(|p| (rgb[p * 3 + c] as f32 / 255.0 - RGB_MEAN[c]) / RGB_STD[c]));
    }
}

/// Appends one depth frame (mm) as 3 identical normalised channels: 0-300 mm -> about -2..2.
pub fn push_depth(out: &mut Vec<f32>, depth_mm: &[u16], size: usize) {
    let start = out.len();
    out.extend(depth_mm[..size * size].iter().map(|&d| (d as f32 / 300.0 - 0.5) / 0.25));
    out.extend_from_within(start..start + size * size);
    out.extend_from_within(start..start + size * size);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shift_moves_the_content_and_repeats_the_edge() {
        // 3 x 3, one channel: 0 1 2 / 3 4 5 / 6 7 8, moved one right and one down.
        let image: Vec<u8> = (0..9).collect();
        let mut scratch = vec![0u8; 9];
        assert_eq!(shifted(&image, &mut scratch, 3, 1, (1, 1)), &[0, 0, 1, 0, 0, 1, 3, 3, 4]);
        assert_eq!(shifted(&image, &mut scratch, 3, 1, (0, 0)), &image[..], "no shift: the image itself");
        let rgb: Vec<u8> = (0..27).collect();
        let mut scratch = vec![0u8; 27];
        let moved = shifted(&rgb, &mut scratch, 3, 3, (-1, 0));
        assert_eq!(&moved[0..3], &rgb[3..6], "pixel (0, 0) takes (1, 0)'s three channels");
        assert_eq!(&moved[6..9], &rgb[6..9], "the right edge repeats");
        let mut rng = tissue_scan_core::rng::Rng::new(3);
        assert_eq!(draw_shift(0, &mut rng), (0, 0));
        let draws: Vec<(isize, isize)> = (0..200).map(|_| draw_shift(2, &mut rng)).collect();
        assert!(draws.iter().all(|&(x, y)| x.abs() <= 2 && y.abs() <= 2));
        assert!(draws.contains(&(2, -2)) && draws.contains(&(-2, 2)), "both extremes are drawn");
    }
}
