//! The plan-view figure of an episode (tissue, target region, probe path) used in the docs. The
//! figure is a plot, not a rendering: each pixel ray-casts straight down.

use crate::env::TissueScanEnv;
use crate::error::EnvError;
use crate::geom2d;
use crate::image_io::RgbImage;
use crate::tissue::Tissue;
use rapier3d::math::Vec3;
use rapier3d::prelude::{FeatureId, Ray};

/// A plan-view picture of the current episode: the textured, shaded tissue, the target region
/// in green, the probe path so far in yellow (start marked blue). `width` pixels wide.
pub fn episode_figure(env: &TissueScanEnv, width: usize) -> Result<RgbImage, EnvError> {
    let scene = env.scene()?;
    let tissue = env.tissue()?;
    let mesh = &tissue.mesh;
    let region = env.region()?;
    // Frame the tissue and the whole probe path (the start may lie beside the tissue).
    let path = env.path()?;
    let (mut lo, mut hi) = mesh.bounds();
    for p in path {
        (lo[0], lo[1], hi[0], hi[1]) = (lo[0].min(p.x), lo[1].min(p.y), hi[0].max(p.x), hi[1].max(p.y));
    }
    let margin = 0.01;
    let (x0, y1) = (lo[0] - margin, hi[1] + margin);
    let scale = width as f32 / (hi[0] - lo[0] + 2.0 * margin); // pixels per metre
    let height = ((hi[1] - lo[1] + 2.0 * margin) * scale).ceil() as usize;
    let to_world = |px: f32, py: f32| (x0 + px / scale, y1 - py / scale);
    let mut image = vec![0u8; width * height * 3];
    let light = Vec3::new(-0.3, 0.4, 0.87).normalize();
    for py in 0..height {
        for px in 0..width {
            let (x, y) = to_world(px as f32 + 0.5, py as f32 + 0.5);
            let local = scene.to_local(Vec3::new(x, y, 0.0));
            let colour = match surface_hit(tissue, local.x, local.y) {
                Some((rgb, normal)) => {
                    let shade = 0.35 + 0.65 * normal.dot(light).max(0.0);
                    let mut c = rgb.map(|v| v as f32 * shade);
                    if geom2d::contains(&region.outline_xy, [local.x as f64, local.y as f64]) {
                        c = [c[0] * 0.45, c[1] * 0.45 + 120.0, c[2] * 0.45];
                    }
                    c
                }
                None => [60.0, 90.0, 140.0], // drape
            };
            let i = 3 * (py * width + px);
            for k in 0..3 {
                image[i + k] = colour[k].clamp(0.0, 255.0) as u8;
            }
        }
    }
    let to_pixel = |p: Vec3| ((p.x - x0) * scale, (y1 - p.y) * scale);
    for pair in path.windows(2) {
        draw_line(&mut image, width, height, to_pixel(pair[0]), to_pixel(pair[1]), [255, 220, 0]);
    }
    for p in path {
        draw_disc(&mut image, width, height, to_pixel(*p), 1.5, [255, 220, 0]);
    }
    if let Some(first) = path.first() {
        draw_disc(&mut image, width, height, to_pixel(*first), 4.0, [40, 120, 255]);
    }
    Ok(RgbImage { width: width as u32, height: height as u32, data: image })
}

/// Texture colour and normal of the surface below local `(x, y)`.
fn surface_hit(tissue: &Tissue, x: f32, y: f32) -> Option<([u8; 3], Vec3)> {
    let mesh = &tissue.mesh;
    let ray = Ray::new(Vec3::new(x, y, 1.0), Vec3::NEG_Z);
    let hit = tissue.shape.cast_local_ray_and_get_normal(&ray, 2.0, true)?;
    let FeatureId::Face(face) = hit.feature else { return None };
    let tri = mesh.triangles[face as usize % mesh.triangles.len()];
    let [a, b, c] = tri.map(|i| Vec3::from_array(mesh.positions[i as usize]));
    let p = ray.point_at(hit.time_of_impact);
    // Barycentric coordinates in plan view.
    let det = (b.y - c.y) * (a.x - c.x) + (c.x - b.x) * (a.y - c.y);
    let wa = ((b.y - c.y) * (p.x - c.x) + (c.x - b.x) * (p.y - c.y)) / det;
    let wb = ((c.y - a.y) * (p.x - c.x) + (a.x - c.x) * (p.y - c.y)) / det;
    let wc = 1.0 - wa - wb;
    let [ua, ub, uc] = tri.map(|i| mesh.uvs[i as usize]);
    let uv = [wa * ua[0] + wb * ub[0] + wc * uc[0], wa * ua[1] + wb * ub[1] + wc * uc[1]];
    Some((mesh.texel(uv), hit.normal))
}

fn draw_disc(image: &mut [u8], w: usize, h: usize, (cx, cy): (f32, f32), r: f32, rgb: [u8; 3]) {
    let (x0, x1) = ((cx - r).floor().max(0.0) as usize, ((cx + r).ceil() as usize).min(w));
    let (y0, y1) = ((cy - r).floor().max(0.0) as usize, ((cy + r).ceil() as usize).min(h));
    for y in y0..y1 {
        for x in x0..x1 {
            if (x as f32 + 0.5 - cx).hypot(y as f32 + 0.5 - cy) <= r {
                image[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&rgb);
            }
        }
    }
}

fn draw_line(image: &mut [u8], w: usize, h: usize, a: (f32, f32), b: (f32, f32), rgb: [u8; 3]) {
    let steps = ((b.0 - a.0).hypot(b.1 - a.1) * 2.0).ceil().max(1.0) as usize;
    for k in 0..=steps {
        let t = k as f32 / steps as f32;
        draw_disc(image, w, h, (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)), 0.9, rgb);
    }
}
