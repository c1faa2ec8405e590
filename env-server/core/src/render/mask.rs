//! The target region's mask: the Delaunay patch rasterised in plan view in software, uploaded once
//! per episode, and painted green by the tissue's own shader (so the overlay follows the surface
//! with no z-fighting and leaves depth untouched).

use crate::geom2d;
use crate::region::TargetRegion;
use rapier3d::math::Vec3;

/// Side of the target mask texture (texels); over a region of at most 10 cm, < 0.2 mm each.
pub(super) const MASK_SIZE: usize = 512;

pub(super) fn mask_texture(device: &wgpu::Device, label: &str, size: usize) -> wgpu::Texture {
    device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d { width: size as u32, height: size as u32, depth_or_array_layers: 1 },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::R8Unorm,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    })
}

/// The patch triangles rasterised in plan view into a `MASK_SIZE`^2 coverage mask (texel
/// centres inside a triangle are 255), and the mask's placement (origin, 1 / extent).
pub(super) fn rasterise_patch(region: &TargetRegion) -> (Vec<u8>, [f32; 4]) {
    let (lo, hi) = geom2d::bounds(&region.outline_xy);
    // Square extent with a two-texel margin so the outline never touches the mask's edge.
    let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]) * (1.0 + 4.0 / MASK_SIZE as f64);
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let origin = [centre[0] - extent / 2.0, centre[1] - extent / 2.0];
    let texel = extent / MASK_SIZE as f64;
    let mut mask = vec![0u8; MASK_SIZE * MASK_SIZE];
    let to_texel = |p: Vec3| [(p.x as f64 - origin[0]) / texel - 0.5, (p.y as f64 - origin[1]) / texel - 0.5];
    for t in &region.patch_triangles {
        let [a, b, c] = t.map(|i| to_texel(region.patch_vertices[i as usize]));
        let edge =
            |p: [f64; 2], q: [f64; 2], r: [f64; 2]| (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]);
        let area = edge(a, b, c);
        let clamp = |v: f64| (v.max(0.0) as usize).min(MASK_SIZE - 1);
        let (x0, x1) = (clamp(a[0].min(b[0]).min(c[0]).floor()), clamp(a[0].max(b[0]).max(c[0]).ceil()));
        let (y0, y1) = (clamp(a[1].min(b[1]).min(c[1]).floor()), clamp(a[1].max(b[1]).max(c[1]).ceil()));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = [x as f64, y as f64];
                let (w0, w1, w2) = (edge(b, c, p), edge(c, a, p), edge(a, b, p));
                if [w0, w1, w2].iter().all(|w| w * area >= 0.0) {
                    mask[y * MASK_SIZE + x] = 255;
                }
            }
        }
    }
    (mask, [origin[0] as f32, origin[1] as f32, (1.0 / extent) as f32, (1.0 / extent) as f32])
}
