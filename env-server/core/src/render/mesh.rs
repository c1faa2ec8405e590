//! CPU geometry and its upload: vertices with area-weighted normals, the tissue's rendering level
//! of detail cut into plan-view tiles for culling, the probe (shared with its collider) and the
//! table.

use crate::scene::{TABLE_HALF_SIDE, probe_mesh};
use crate::tissue::RenderLod;
use bytemuck::{Pod, Zeroable};
use rapier3d::math::Vec3;
use std::ops::Range;
use wgpu::util::DeviceExt;

/// The tissue mesh is cut into `TILE_GRID` x `TILE_GRID` plan-view tiles for culling.
const TILE_GRID: usize = 16;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(super) struct Vertex {
    position: [f32; 3],
    normal: [f32; 3],
    uv: [f32; 2],
}

pub(super) struct GpuMesh {
    pub(super) vertices: wgpu::Buffer,
    pub(super) indices: wgpu::Buffer,
    pub(super) index_count: u32,
}

pub(super) struct Tile {
    pub(super) lo: Vec3,
    pub(super) hi: Vec3,
    pub(super) indices: Range<u32>,
}

pub(super) fn upload_mesh(device: &wgpu::Device, label: &str, vertices: &[Vertex], indices: &[u32]) -> GpuMesh {
    let vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(&format!("{label} vertices")),
        contents: bytemuck::cast_slice(vertices),
        usage: wgpu::BufferUsages::VERTEX,
    });
    let index_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(&format!("{label} indices")),
        contents: bytemuck::cast_slice(indices),
        usage: wgpu::BufferUsages::INDEX,
    });
    GpuMesh { vertices, indices: index_buffer, index_count: indices.len() as u32 }
}

pub(super) fn upload_texture(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    label: &str,
    size: usize,
    rgb: &[u8],
) -> wgpu::TextureView {
    let rgba: Vec<u8> = rgb.chunks_exact(3).flat_map(|c| [c[0], c[1], c[2], 255]).collect();
    let texture = device.create_texture_with_data(
        queue,
        &wgpu::TextureDescriptor {
            label: Some(&format!("{label} texture")),
            size: wgpu::Extent3d { width: size as u32, height: size as u32, depth_or_array_layers: 1 },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba8Unorm,
            usage: wgpu::TextureUsages::TEXTURE_BINDING,
            view_formats: &[],
        },
        wgpu::util::TextureDataOrder::LayerMajor,
        &rgba,
    );
    texture.create_view(&Default::default())
}

/// Area-weighted vertex normals of a triangle mesh.
fn vertex_normals(positions: &[[f32; 3]], triangles: &[[u32; 3]]) -> Vec<Vec3> {
    let mut normals = vec![Vec3::ZERO; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| Vec3::from_array(positions[i as usize]));
        let n = (b - a).cross(c - a);
        for i in t {
            normals[*i as usize] += n;
        }
    }
    normals.into_iter().map(|n| n.normalize_or(Vec3::Z)).collect()
}

/// The tissue's vertices and its triangles sorted into plan-view tiles, with each tile's box.
pub(super) fn tiled_tissue(mesh: &RenderLod) -> (Vec<Vertex>, Vec<u32>, Vec<Tile>) {
    let normals = vertex_normals(&mesh.positions, &mesh.triangles);
    let vertices = mesh
        .positions
        .iter()
        .zip(&normals)
        .zip(&mesh.uvs)
        .map(|((p, n), uv)| Vertex { position: *p, normal: n.to_array(), uv: *uv })
        .collect();
    let (lo, hi) = mesh.positions.iter().fold(([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]), |(lo, hi), p| {
        ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
    });
    let cell = |v: f32, lo: f32, hi: f32| (((v - lo) / (hi - lo) * TILE_GRID as f32) as usize).min(TILE_GRID - 1);
    let mut buckets: Vec<Vec<[u32; 3]>> = vec![Vec::new(); TILE_GRID * TILE_GRID];
    for t in &mesh.triangles {
        let c = t.iter().fold(Vec3::ZERO, |acc, i| acc + Vec3::from_array(mesh.positions[*i as usize])) / 3.0;
        buckets[cell(c.y, lo[1], hi[1]) * TILE_GRID + cell(c.x, lo[0], hi[0])].push(*t);
    }
    let mut indices = Vec::with_capacity(mesh.triangles.len() * 3);
    let mut tiles = Vec::new();
    for bucket in buckets.into_iter().filter(|b| !b.is_empty()) {
        let start = indices.len() as u32;
        let (mut tlo, mut thi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for t in &bucket {
            for i in t {
                let p = Vec3::from_array(mesh.positions[*i as usize]);
                (tlo, thi) = (tlo.min(p), thi.max(p));
            }
            indices.extend_from_slice(t);
        }
        tiles.push(Tile { lo: tlo, hi: thi, indices: start..indices.len() as u32 });
    }
    (vertices, indices, tiles)
}

/// The probe's triangle mesh (shared with its collider) as vertices.
pub(super) fn probe_vertices() -> (Vec<Vertex>, Vec<u32>) {
    let (positions, normals, triangles) = probe_mesh();
    let vertices = positions
        .iter()
        .zip(&normals)
        .map(|(p, n)| Vertex { position: p.to_array(), normal: n.to_array(), uv: [0.0; 2] })
        .collect();
    (vertices, triangles.into_iter().flatten().collect())
}

/// The drape-covered table: a square at z = 0.
pub(super) fn table_mesh() -> (Vec<Vertex>, Vec<u32>) {
    let s = TABLE_HALF_SIDE;
    let v = [[-s, -s], [s, -s], [s, s], [-s, s]]
        .map(|[x, y]| Vertex { position: [x, y, 0.0], normal: [0.0, 0.0, 1.0], uv: [0.0; 2] })
        .to_vec();
    (v, vec![0, 1, 2, 0, 2, 3])
}
