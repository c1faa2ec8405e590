//! Training-time image augmentations of the wrist RGB (the paper's six): brightness, shear, blur,
//! colour shift, random noise and regional dropout. Each is applied with probability
//! `strength / 2` and a magnitude that grows with `strength`, drawn from a seeded generator so
//! an episode's augmented frames are reproducible.

use crate::rng::Rng;

/// Augments a square RGB8 image of side `n` in place.
pub fn augment(rgb: &mut [u8], n: usize, strength: f32, rng: &mut Rng) {
    let s = strength.clamp(0.0, 1.0) as f64;
    let apply = |rng: &mut Rng| rng.uniform(0.0, 1.0) < s / 2.0;
    if apply(rng) {
        let gain = 1.0 + rng.uniform(-0.3, 0.3) * s;
        rgb.iter_mut().for_each(|v| *v = (*v as f64 * gain).clamp(0.0, 255.0) as u8);
    }
    if apply(rng) {
        let shift: Vec<f64> = (0..3).map(|_| rng.uniform(-20.0, 20.0) * s).collect();
        rgb.chunks_exact_mut(3)
            .for_each(|px| px.iter_mut().zip(&shift).for_each(|(v, d)| *v = (*v as f64 + d).clamp(0.0, 255.0) as u8));
    }
    if apply(rng) {
        // Horizontal shear about the image centre, nearest neighbour, edges clamped.
        let k = rng.uniform(-0.15, 0.15) * s;
        let src = rgb.to_vec();
        for y in 0..n {
            let dx = (k * (y as f64 - n as f64 / 2.0)).round() as isize;
            for x in 0..n {
                let sx = (x as isize + dx).clamp(0, n as isize - 1) as usize;
                rgb[3 * (y * n + x)..3 * (y * n + x) + 3].copy_from_slice(&src[3 * (y * n + sx)..3 * (y * n + sx) + 3]);
            }
        }
    }
    if apply(rng) {
        // 3 x 3 box blur.
        let src = rgb.to_vec();
        for y in 0..n {
            for x in 0..n {
                for c in 0..3 {
                    let (mut sum, mut count) = (0u32, 0u32);
                    for yy in y.saturating_sub(1)..(y + 2).min(n) {
                        for xx in x.saturating_sub(1)..(x + 2).min(n) {
                            sum += src[3 * (yy * n + xx) + c] as u32;
                            count += 1;
                        }
                    }
                    rgb[3 * (y * n + x) + c] = (sum / count) as u8;
                }
            }
        }
    }
    if apply(rng) {
        let sigma = 12.0 * s;
        rgb.iter_mut().for_each(|v| {
            // Sum of uniforms: a cheap, bounded bell curve.
            let noise = (rng.uniform(-1.0, 1.0) + rng.uniform(-1.0, 1.0) + rng.uniform(-1.0, 1.0)) * sigma / 1.73;
            *v = (*v as f64 + noise).clamp(0.0, 255.0) as u8;
        });
    }
    if apply(rng) {
        // Regional dropout: one grey rectangle up to a quarter of the side.
        let (w, h) = (rng.below(n / 4 + 1) + 1, rng.below(n / 4 + 1) + 1);
        let (x0, y0) = (rng.below(n - w + 1), rng.below(n - h + 1));
        for y in y0..y0 + h {
            rgb[3 * (y * n + x0)..3 * (y * n + x0 + w)].fill(128);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_strength_is_identity_and_full_strength_is_seeded() {
        let n = 32;
        let image: Vec<u8> = (0..n * n * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut same = image.clone();
        augment(&mut same, n, 0.0, &mut Rng::new(1));
        assert_eq!(same, image);
        let run = |seed| {
            let mut img = image.clone();
            augment(&mut img, n, 1.0, &mut Rng::new(seed));
            img
        };
        assert_eq!(run(5), run(5));
        assert!((0..20).any(|s| run(s) != image), "full strength never changed the image");
        assert_ne!(run(5), run(6));
    }
}
