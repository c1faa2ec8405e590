//! The hybrid temporal-spatial positional embedding (the paper's eq. 2 and DETR's 2-D sine
//! embedding). Tables are plain numbers, built once per shape; the model adds them to tokens.

/// The paper's eq. 2: `T(t, 2i) = sin(t / 10000^(2i/d))`, `T(t, 2i+1) = cos(t / 10000^(2i/d))`,
/// for `t` in `0..len`; row-major `[len, d]`.
pub fn sinusoid_table(len: usize, d: usize) -> Vec<f32> {
    let mut table = vec![0.0f32; len * d];
    for t in 0..len {
        for j in 0..d {
            let i = (j / 2) as f64;
            let angle = t as f64 / 10000f64.powf(2.0 * i / d as f64);
            table[t * d + j] = if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32;
        }
    }
    table
}

/// DETR's 2-D sine embedding of an `h x w` feature map, `[h * w, d]` row-major by cell
/// (`cell = row * w + col`): the first `d / 2` channels encode the row (`row + 1`), the rest
/// the column (`col + 1`), each with eq. 2's frequencies over `d / 2` channels.
pub fn spatial_table(h: usize, w: usize, d: usize) -> Vec<f32> {
    let half = d / 2;
    let mut table = vec![0.0f32; h * w * d];
    for r in 0..h {
        for c in 0..w {
            let cell = r * w + c;
            for j in 0..half {
                let freq = 10000f64.powf(2.0 * (j / 2) as f64 / half as f64);
                let (y, x) = ((r + 1) as f64 / freq, (c + 1) as f64 / freq);
                let (fy, fx) = if j % 2 == 0 { (y.sin(), x.sin()) } else { (y.cos(), x.cos()) };
                table[cell * d + j] = fy as f32;
                table[cell * d + half + j] = fx as f32;
            }
        }
    }
    table
}

/// The hybrid table for `frames` frames of `h x w` cells: token `t * h * w + cell` gets
/// `spatial[cell] + temporal[t]` (without the temporal part when `temporal` is false, for the
/// PosEmb ablation). `[frames * h * w, d]`.
pub fn hybrid_table(frames: usize, h: usize, w: usize, d: usize, temporal: bool) -> Vec<f32> {
    let spatial = spatial_table(h, w, d);
    let time = sinusoid_table(frames, d);
    let cells = h * w;
    let mut table = Vec::with_capacity(frames * cells * d);
    for t in 0..frames {
        for cell in 0..cells {
            for j in 0..d {
                let s = spatial[cell * d + j];
                table.push(if temporal { s + time[t * d + j] } else { s });
            }
        }
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporal_table_is_the_papers_eq_2() {
        let d = 128;
        let table = sinusoid_table(30, d);
        for (t, i) in [(0usize, 0usize), (1, 0), (7, 3), (14, 31), (29, 63), (3, 10)] {
            let angle = t as f64 / 10000f64.powf(2.0 * i as f64 / d as f64);
            assert!((table[t * d + 2 * i] as f64 - angle.sin()).abs() < 1e-6, "sin at t={t} i={i}");
            assert!((table[t * d + 2 * i + 1] as f64 - angle.cos()).abs() < 1e-6, "cos at t={t} i={i}");
        }
    }

    #[test]
    fn spatial_table_encodes_row_then_column_and_hybrid_adds_time() {
        let (h, w, d) = (3, 4, 16);
        let s = spatial_table(h, w, d);
        let half = d / 2;
        for (r, c, j) in [(0usize, 0usize, 0usize), (2, 3, 1), (1, 2, 6), (2, 0, 7)] {
            let freq = 10000f64.powf(2.0 * (j / 2) as f64 / half as f64);
            let f = |v: f64| if j % 2 == 0 { v.sin() } else { v.cos() };
            let cell = r * w + c;
            assert!((s[cell * d + j] as f64 - f((r + 1) as f64 / freq)).abs() < 1e-6);
            assert!((s[cell * d + half + j] as f64 - f((c + 1) as f64 / freq)).abs() < 1e-6);
        }
        let time = sinusoid_table(5, d);
        let hybrid = hybrid_table(5, h, w, d, true);
        let plain = hybrid_table(5, h, w, d, false);
        for (t, cell, j) in [(0usize, 0usize, 0usize), (4, 11, 15), (2, 5, 3)] {
            let k = (t * h * w + cell) * d + j;
            assert!((hybrid[k] - (s[cell * d + j] + time[t * d + j])).abs() < 1e-6);
            assert_eq!(plain[k], s[cell * d + j]);
        }
    }
}
