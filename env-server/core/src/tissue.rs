//! The five tissue models: a seeded, documented generator, their files in `assets/tissues/`
//! (binary PLY mesh + PNG texture each), and the [`TissueLibrary`] that loads them.
//!
//! Every tissue is an organ-like surface over a lobed outline, lying on the table (z = 0, the
//! rim) with its top up to a few centimetres above it: `z = H (1 - rho^2)^p (1 + tilt u) +
//! details`, where `rho` is the normalised radius inside the outline
//! `r(theta) = 1 + sum a_k cos(k theta + phi_k) - indent * max(0, sin theta)^4` (optionally bent
//! like a banana), and the details (folds, nodules) fade out towards the rim. The outline is
//! meshed on a regular grid sized for about 20k triangles; the texture is fractal value noise
//! around the organ's base colour with darker vessels.

use crate::error::EnvError;
use crate::image_io::{RgbImage, encode_rgb_png};
use crate::rng::Rng;
use rapier3d::math::Vec3;
use rapier3d::prelude::SharedShape;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Names of the five tissue models, in their canonical order.
pub const TISSUE_NAMES: [&str; 5] = ["liver", "kidney", "stomach", "colon", "lung"];

/// Texture side length in pixels.
const TEXTURE_SIZE: usize = 256;
/// Triangle count the grid spacing aims at.
const TARGET_TRIANGLES: f64 = 20_000.0;

/// One tissue model: mesh (metres, tissue frame, z up, rim on z = 0) and texture.
#[derive(Clone, Debug)]
pub struct TissueMesh {
    /// Model name (one of [`TISSUE_NAMES`]).
    pub name: String,
    /// Vertex positions.
    pub positions: Vec<[f32; 3]>,
    /// Texture coordinates in [0, 1].
    pub uvs: Vec<[f32; 2]>,
    /// Counter-clockwise (seen from above) triangles.
    pub triangles: Vec<[u32; 3]>,
    /// The same surface at a coarser sampling, drawn by the renderer (software rasterisers pay
    /// per triangle; a test bounds its distance to the collider mesh).
    pub render_lod: RenderLod,
    /// RGB8 texture, row-major, `texture_size` x `texture_size`.
    pub texture: Vec<u8>,
    /// Texture side length in pixels.
    pub texture_size: usize,
}

/// A coarser triangulation of a tissue's surface, for drawing.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderLod {
    /// Vertex positions.
    pub positions: Vec<[f32; 3]>,
    /// Texture coordinates (same mapping as the full mesh).
    pub uvs: Vec<[f32; 2]>,
    /// Counter-clockwise (seen from above) triangles.
    pub triangles: Vec<[u32; 3]>,
}

impl TissueMesh {
    /// Axis-aligned bounds `(min, max)` of the vertices.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        self.positions.iter().fold(([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]), |(lo, hi), p| {
            (std::array::from_fn(|i| lo[i].min(p[i])), std::array::from_fn(|i| hi[i].max(p[i])))
        })
    }

    /// Texture colour at texture coordinates `uv` (nearest texel).
    pub fn texel(&self, uv: [f32; 2]) -> [u8; 3] {
        let n = self.texture_size;
        let x = ((uv[0].clamp(0.0, 1.0) * (n - 1) as f32).round() as usize).min(n - 1);
        let y = ((uv[1].clamp(0.0, 1.0) * (n - 1) as f32).round() as usize).min(n - 1);
        let i = 3 * (y * n + x);
        [self.texture[i], self.texture[i + 1], self.texture[i + 2]]
    }
}

/// A loaded tissue: its mesh and its rapier collider shape (shared, cheap to clone).
#[derive(Clone)]
pub struct Tissue {
    /// Mesh and texture.
    pub mesh: Arc<TissueMesh>,
    /// Triangle-mesh collider shape built from `mesh`.
    pub shape: SharedShape,
}

/// The five tissues, loaded once and shared by every environment.
#[derive(Clone)]
pub struct TissueLibrary {
    tissues: Vec<Tissue>,
}

impl TissueLibrary {
    /// Directory the assets are read from: `$TISSUE_SCAN_ASSETS` if set, else the `assets/tissues`
    /// of the workspace the binary was built from, else (that checkout gone: a build directory
    /// shared by several clones keeps the last one's path) `assets/tissues` under the current
    /// directory when it has one.
    pub fn default_dir() -> PathBuf {
        if let Some(dir) = std::env::var_os("TISSUE_SCAN_ASSETS") {
            return PathBuf::from(dir);
        }
        let built_from = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tissues");
        let here = Path::new("assets/tissues");
        if !built_from.is_dir() && here.is_dir() { here.to_path_buf() } else { built_from }
    }

    /// Loads all five tissues from `dir` (`NAME.ply` and `NAME.png` each).
    pub fn load(dir: &Path) -> Result<Self, EnvError> {
        let tissues = TISSUE_NAMES
            .iter()
            .map(|name| {
                let mesh = read_tissue(dir, name)?;
                let shape = collider_shape(&mesh)
                    .map_err(|reason| EnvError::Asset { path: ply_path(dir, name).display().to_string(), reason })?;
                Ok(Tissue { mesh: Arc::new(mesh), shape })
            })
            .collect::<Result<_, EnvError>>()?;
        Ok(TissueLibrary { tissues })
    }

    /// Loads from [`TissueLibrary::default_dir`].
    pub fn load_default() -> Result<Self, EnvError> {
        Self::load(&Self::default_dir())
    }

    /// The tissue called `name`, if any.
    pub fn get(&self, name: &str) -> Option<&Tissue> {
        self.tissues.iter().find(|t| t.mesh.name == name)
    }

    /// The tissue at `index` in [`TISSUE_NAMES`] order.
    pub fn by_index(&self, index: usize) -> &Tissue {
        &self.tissues[index]
    }
}

fn collider_shape(mesh: &TissueMesh) -> Result<SharedShape, String> {
    let vertices = mesh.positions.iter().map(|p| Vec3::new(p[0], p[1], p[2])).collect();
    SharedShape::trimesh(vertices, mesh.triangles.clone()).map_err(|e| format!("not a valid triangle mesh: {e:?}"))
}

// ---------------------------------------------------------------------------------------------
// Generator

/// Parameters of one organ-like surface (lengths in metres).
struct OrganShape {
    name: &'static str,
    seed: u64,
    half_extent: [f64; 2],
    /// Outline harmonics `(k, amplitude, phase)`.
    lobes: &'static [(f64, f64, f64)],
    /// Depth of a kidney-like indentation on the +y side.
    indent: f64,
    /// Banana bend: the outline's centre line is `y = bend * x^2 / half_x`.
    bend: f64,
    height: f64,
    dome_power: f64,
    /// Thickening towards +x (fraction of `height` at the far end).
    tilt: f64,
    /// Parallel folds `(amplitude, wavelength, direction in radians)`.
    folds: (f64, f64, f64),
    /// Random Gaussian nodules `(count, amplitude, sigma)`; amplitudes may be negative.
    nodules: (usize, f64, f64),
    base_rgb: [f64; 3],
    vessel_rgb: [f64; 3],
}

const ORGANS: [OrganShape; 5] = [
    OrganShape {
        name: "liver",
        seed: 11,
        half_extent: [0.095, 0.065],
        lobes: &[(1.0, 0.16, 0.3), (2.0, 0.18, 1.1), (3.0, 0.08, 2.0)],
        indent: 0.0,
        bend: 0.0,
        height: 0.045,
        dome_power: 1.2,
        tilt: 0.3,
        folds: (0.0, 1.0, 0.0),
        nodules: (6, 0.004, 0.025),
        base_rgb: [122.0, 46.0, 38.0],
        vessel_rgb: [70.0, 20.0, 30.0],
    },
    OrganShape {
        name: "kidney",
        seed: 22,
        half_extent: [0.075, 0.05],
        lobes: &[(2.0, 0.04, 0.0), (3.0, 0.02, 0.7)],
        indent: 0.5,
        bend: 0.0,
        height: 0.032,
        dome_power: 1.0,
        tilt: 0.0,
        folds: (0.0, 1.0, 0.0),
        nodules: (4, 0.002, 0.012),
        base_rgb: [140.0, 60.0, 55.0],
        vessel_rgb: [90.0, 30.0, 50.0],
    },
    OrganShape {
        name: "stomach",
        seed: 33,
        half_extent: [0.10, 0.055],
        lobes: &[(1.0, 0.08, 1.4), (2.0, 0.05, 0.2), (4.0, 0.03, 0.9)],
        indent: 0.0,
        bend: 0.5,
        height: 0.035,
        dome_power: 1.1,
        tilt: -0.15,
        folds: (0.001, 0.015, 0.5),
        nodules: (3, 0.003, 0.02),
        base_rgb: [196.0, 120.0, 110.0],
        vessel_rgb: [150.0, 60.0, 80.0],
    },
    OrganShape {
        name: "colon",
        seed: 44,
        half_extent: [0.09, 0.07],
        lobes: &[(3.0, 0.06, 0.4), (5.0, 0.03, 1.3)],
        indent: 0.0,
        bend: 0.0,
        height: 0.025,
        dome_power: 1.0,
        tilt: 0.1,
        folds: (0.003, 0.035, 1.2),
        nodules: (5, 0.003, 0.015),
        base_rgb: [205.0, 150.0, 120.0],
        vessel_rgb: [160.0, 70.0, 70.0],
    },
    OrganShape {
        name: "lung",
        seed: 55,
        half_extent: [0.08, 0.075],
        lobes: &[(1.0, 0.05, 2.2), (2.0, 0.07, 0.5), (3.0, 0.04, 1.8)],
        indent: 0.0,
        bend: 0.0,
        height: 0.04,
        dome_power: 1.3,
        tilt: -0.2,
        folds: (0.0, 1.0, 0.0),
        nodules: (25, 0.0025, 0.008),
        base_rgb: [210.0, 130.0, 140.0],
        vessel_rgb: [120.0, 70.0, 90.0],
    },
];

struct Nodule {
    centre: [f64; 2],
    amplitude: f64,
    sigma: f64,
}

impl OrganShape {
    /// Normalised radius inside the outline (<= 1 inside) and outline coordinates.
    fn rho(&self, x: f64, y: f64) -> f64 {
        let [hx, hy] = self.half_extent;
        let u = x / hx;
        let v = (y - self.bend * x * x / hx) / hy;
        let theta = v.atan2(u);
        let mut r = 1.0 - self.indent * theta.sin().max(0.0).powi(4);
        for &(k, a, phase) in self.lobes {
            r += a * (k * theta + phase).cos();
        }
        u.hypot(v) / r
    }

    fn nodules(&self) -> Vec<Nodule> {
        let mut rng = Rng::new(self.seed);
        let (count, amplitude, sigma) = self.nodules;
        let mut out = Vec::new();
        while out.len() < count {
            let c = [rng.uniform(-1.0, 1.0) * self.half_extent[0], rng.uniform(-1.0, 1.0) * self.half_extent[1]];
            let (a, s) = (amplitude * rng.uniform(-0.6, 1.0), sigma * rng.uniform(0.7, 1.3));
            if self.rho(c[0], c[1]) < 0.8 {
                out.push(Nodule { centre: c, amplitude: a, sigma: s });
            }
        }
        out
    }

    fn height(&self, nodules: &[Nodule], x: f64, y: f64) -> Option<f64> {
        let rho = self.rho(x, y);
        if rho > 1.0 {
            return None;
        }
        let dome = (1.0 - rho * rho).powf(self.dome_power);
        let u = x / self.half_extent[0];
        let fade = smoothstep((1.0 - rho) / 0.35);
        let (fa, fl, fd) = self.folds;
        let along = x * fd.cos() + y * fd.sin();
        let across = -x * fd.sin() + y * fd.cos();
        let folds = fa * (std::f64::consts::TAU * along / fl + 0.6 * (across / 0.02).sin()).cos();
        let bumps: f64 = nodules
            .iter()
            .map(|n| {
                let d2 = (x - n.centre[0]).powi(2) + (y - n.centre[1]).powi(2);
                n.amplitude * (-d2 / (2.0 * n.sigma * n.sigma)).exp()
            })
            .sum();
        Some(self.height * dome * (1.0 + self.tilt * u) + fade * (folds + bumps))
    }
}

fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Generates the named tissue (deterministic), with its rendering level of detail.
pub fn generate(name: &str) -> Option<TissueMesh> {
    let organ = ORGANS.iter().find(|o| o.name == name)?;
    let nodules = organ.nodules();
    let [hx, hy] = organ.half_extent;
    // Outline bounds with margin for lobes and bend.
    let bounds = (-1.4 * hx, 1.4 * hx, -1.4 * hy, 1.4 * hy + organ.bend * 2.0 * hx);
    let (x0, x1, y0, y1) = bounds;
    // Area inside the outline, on a coarse grid, sets the spacing for the triangle budget.
    let coarse = 200;
    let (cw, ch) = ((x1 - x0) / coarse as f64, (y1 - y0) / coarse as f64);
    let inside = (0..coarse * coarse)
        .filter(|i| organ.rho(x0 + (i % coarse) as f64 * cw, y0 + (i / coarse) as f64 * ch) <= 1.0)
        .count();
    let area = inside as f64 * cw * ch;
    let spacing = (2.0 * area / TARGET_TRIANGLES).sqrt();
    let grid = Grid::sample(organ, &nodules, bounds, spacing);
    let (positions, uvs, triangles) = (grid.positions.clone(), grid.uvs.clone(), grid.fine_triangles());
    let (lod_positions, lod_uvs, lod_triangles) = grid.render_lod();
    Some(TissueMesh {
        name: name.to_string(),
        positions,
        uvs,
        triangles,
        render_lod: RenderLod { positions: lod_positions, uvs: lod_uvs, triangles: lod_triangles },
        texture: texture(organ),
        texture_size: TEXTURE_SIZE,
    })
}

type GridMesh = (Vec<[f32; 3]>, Vec<[f32; 2]>, Vec<[u32; 3]>);

/// The surface sampled on a regular grid; `index[j * nx + i]` is the vertex at grid point
/// (i, j), or `u32::MAX` outside the outline.
struct Grid {
    nx: usize,
    ny: usize,
    index: Vec<u32>,
    positions: Vec<[f32; 3]>,
    uvs: Vec<[f32; 2]>,
}

impl Grid {
    fn sample(organ: &OrganShape, nodules: &[Nodule], bounds: (f64, f64, f64, f64), spacing: f64) -> Self {
        let (x0, x1, y0, y1) = bounds;
        let (nx, ny) = (((x1 - x0) / spacing) as usize + 1, ((y1 - y0) / spacing) as usize + 1);
        let mut index = vec![u32::MAX; nx * ny];
        let (mut positions, mut uvs) = (Vec::new(), Vec::new());
        for j in 0..ny {
            for i in 0..nx {
                let (x, y) = (x0 + i as f64 * spacing, y0 + j as f64 * spacing);
                if let Some(z) = organ.height(nodules, x, y) {
                    index[j * nx + i] = positions.len() as u32;
                    positions.push([x as f32, y as f32, z as f32]);
                    uvs.push([((x - x0) / (x1 - x0)) as f32, ((y1 - y) / (y1 - y0)) as f32]);
                }
            }
        }
        Grid { nx, ny, index, positions, uvs }
    }

    /// Vertex at grid point (i, j), if inside.
    fn at(&self, i: usize, j: usize) -> Option<u32> {
        (i < self.nx && j < self.ny).then(|| self.index[j * self.nx + i]).filter(|&v| v != u32::MAX)
    }

    /// The two triangles of the quad with corners (i, j) and (i + s, j + s), split along the
    /// same diagonal everywhere; halves with a corner outside are dropped.
    fn quad(&self, i: usize, j: usize, s: usize, out: &mut Vec<[u32; 3]>) {
        let corners = [self.at(i, j), self.at(i + s, j), self.at(i + s, j + s), self.at(i, j + s)];
        for [p, q, r] in [[0, 1, 2], [0, 2, 3]] {
            if let (Some(a), Some(b), Some(c)) = (corners[p], corners[q], corners[r]) {
                out.push([a, b, c]);
            }
        }
    }

    /// Full-resolution triangles: the collider mesh.
    fn fine_triangles(&self) -> Vec<[u32; 3]> {
        let mut out = Vec::new();
        for j in 0..self.ny - 1 {
            for i in 0..self.nx - 1 {
                self.quad(i, j, 1, &mut out);
            }
        }
        out
    }

    /// Whether all nine grid points of the 2 x 2 block at (2 ci, 2 cj) are inside.
    fn full_block(&self, ci: usize, cj: usize) -> bool {
        (0..3).all(|dj| (0..3).all(|di| self.at(2 * ci + di, 2 * cj + dj).is_some()))
    }

    /// Rendering level of detail: 2 x 2 blocks drawn as one quad where the whole block is inside,
    /// the full-resolution triangles along the rim (so the outline is exactly the collider's),
    /// and blocks next to the rim fanned from their centre through the midpoints they share with
    /// rim blocks, so no T-junction opens a crack. Unused vertices are dropped.
    fn render_lod(&self) -> GridMesh {
        let (bx, by) = (self.nx / 2, self.ny / 2);
        let full: Vec<bool> = (0..bx * by).map(|b| self.full_block(b % bx, b / bx)).collect();
        let is_full = |ci: isize, cj: isize| {
            ci >= 0 && cj >= 0 && (ci as usize) < bx && (cj as usize) < by && full[cj as usize * bx + ci as usize]
        };
        let mut triangles = Vec::new();
        for cj in 0..by {
            for ci in 0..bx {
                let (i, j) = (2 * ci, 2 * cj);
                if !full[cj * bx + ci] {
                    for (di, dj) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        self.quad(i + di, j + dj, 1, &mut triangles);
                    }
                    continue;
                }
                let (c, r) = (ci as isize, cj as isize);
                let neighbours = [is_full(c, r - 1), is_full(c + 1, r), is_full(c, r + 1), is_full(c - 1, r)];
                if neighbours.iter().all(|&n| n) {
                    self.quad(i, j, 2, &mut triangles);
                    continue;
                }
                // Counter-clockwise ring: bottom, right, top, left edges; a midpoint where the
                // neighbour across that edge is drawn at full resolution.
                let corner = [(i, j), (i + 2, j), (i + 2, j + 2), (i, j + 2)];
                let middle = [(i + 1, j), (i + 2, j + 1), (i + 1, j + 2), (i, j + 1)];
                let mut ring = Vec::new();
                for e in 0..4 {
                    ring.push(corner[e]);
                    if !neighbours[e] {
                        ring.push(middle[e]);
                    }
                }
                let centre = self.at(i + 1, j + 1).expect("full block");
                for k in 0..ring.len() {
                    let (a, b) = (ring[k], ring[(k + 1) % ring.len()]);
                    triangles.push([centre, self.at(a.0, a.1).unwrap(), self.at(b.0, b.1).unwrap()]);
                }
            }
        }
        // Keep only the vertices the LOD uses.
        let mut remap = vec![u32::MAX; self.positions.len()];
        let (mut positions, mut uvs) = (Vec::new(), Vec::new());
        for t in &mut triangles {
            for v in t.iter_mut() {
                if remap[*v as usize] == u32::MAX {
                    remap[*v as usize] = positions.len() as u32;
                    positions.push(self.positions[*v as usize]);
                    uvs.push(self.uvs[*v as usize]);
                }
                *v = remap[*v as usize];
            }
        }
        (positions, uvs, triangles)
    }
}

/// Smooth value noise in [0, 1] on a lattice hashed from `seed`.
fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let lattice = |i: i64, j: i64| {
        let h = Rng::new(seed ^ (i as u64).wrapping_mul(0x9E37_79B9) ^ (j as u64).wrapping_mul(0x85EB_CA6B_0000_0001))
            .next_u64();
        (h >> 11) as f64 / (1u64 << 53) as f64
    };
    let (xi, yi) = (x.floor() as i64, y.floor() as i64);
    let (fx, fy) = (smoothstep(x - xi as f64), smoothstep(y - yi as f64));
    let top = lattice(xi, yi) * (1.0 - fx) + lattice(xi + 1, yi) * fx;
    let bottom = lattice(xi, yi + 1) * (1.0 - fx) + lattice(xi + 1, yi + 1) * fx;
    top * (1.0 - fy) + bottom * fy
}

fn fbm(seed: u64, x: f64, y: f64) -> f64 {
    (0..4).map(|o| value_noise(seed + o, x * (1 << o) as f64, y * (1 << o) as f64) / (2u32 << o) as f64).sum::<f64>()
        / (15.0 / 16.0)
}

fn texture(organ: &OrganShape) -> Vec<u8> {
    let n = TEXTURE_SIZE;
    let mut out = Vec::with_capacity(n * n * 3);
    for y in 0..n {
        for x in 0..n {
            let (u, v) = (x as f64 / n as f64 * 8.0, y as f64 / n as f64 * 8.0);
            let shade = 0.75 + 0.5 * fbm(organ.seed, u, v);
            // Vessels: thin bands along a level set of a second noise field.
            let vessel = (1.0 - ((fbm(organ.seed + 100, u * 0.5, v * 0.5) - 0.5).abs() / 0.02)).max(0.0);
            for c in 0..3 {
                let base = organ.base_rgb[c] * shade;
                out.push((base * (1.0 - vessel) + organ.vessel_rgb[c] * vessel).clamp(0.0, 255.0) as u8);
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Files

fn ply_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.ply"))
}

fn lod_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.render.ply"))
}

fn png_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.png"))
}

const PLY_PROPERTIES: &str =
    "property float x\nproperty float y\nproperty float z\nproperty float s\nproperty float t\n";
const PLY_FACE: &str = "property list uchar uint vertex_indices\n";

/// Writes `mesh` as `dir/NAME.ply` (binary little-endian PLY with x y z s t), its rendering
/// level of detail as `dir/NAME.render.ply`, and its texture as `dir/NAME.png`.
pub fn write_tissue(dir: &Path, mesh: &TissueMesh) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let lod = &mesh.render_lod;
    write_ply(&ply_path(dir, &mesh.name), &mesh.name, &mesh.positions, &mesh.uvs, &mesh.triangles)?;
    write_ply(
        &lod_path(dir, &mesh.name),
        &format!("{} (render LOD)", mesh.name),
        &lod.positions,
        &lod.uvs,
        &lod.triangles,
    )?;
    let side = mesh.texture_size as u32;
    std::fs::write(png_path(dir, &mesh.name), encode_rgb_png(side, side, &mesh.texture))
}

fn write_ply(
    path: &Path,
    what: &str,
    positions: &[[f32; 3]],
    uvs: &[[f32; 2]],
    triangles: &[[u32; 3]],
) -> std::io::Result<()> {
    let mut ply = format!(
        "ply\nformat binary_little_endian 1.0\ncomment TissueScan tissue '{what}' (metres, z up), made by `tissue-scan assets`\nelement vertex {}\n{PLY_PROPERTIES}element face {}\n{PLY_FACE}end_header\n",
        positions.len(),
        triangles.len()
    )
    .into_bytes();
    for (p, uv) in positions.iter().zip(uvs) {
        for v in p.iter().chain(uv) {
            ply.extend_from_slice(&v.to_le_bytes());
        }
    }
    for t in triangles {
        ply.push(3);
        for i in t {
            ply.extend_from_slice(&i.to_le_bytes());
        }
    }
    std::fs::write(path, ply)
}

/// Reads `dir/NAME.ply`, `dir/NAME.render.ply` and `dir/NAME.png`, as written by [`write_tissue`].
pub fn read_tissue(dir: &Path, name: &str) -> Result<TissueMesh, EnvError> {
    let (positions, uvs, triangles) = read_ply(&ply_path(dir, name))?;
    let (lod_positions, lod_uvs, lod_triangles) = read_ply(&lod_path(dir, name))?;
    let png = png_path(dir, name);
    let RgbImage { data: texture, width: w, height: h } =
        RgbImage::read_png(&png).map_err(|reason| EnvError::Asset { path: png.display().to_string(), reason })?;
    if w != h {
        return Err(EnvError::Asset { path: png.display().to_string(), reason: "texture must be square".into() });
    }
    Ok(TissueMesh {
        name: name.to_string(),
        positions,
        uvs,
        triangles,
        render_lod: RenderLod { positions: lod_positions, uvs: lod_uvs, triangles: lod_triangles },
        texture,
        texture_size: w as usize,
    })
}

fn read_ply(path: &Path) -> Result<GridMesh, EnvError> {
    let bad = |reason: String| EnvError::Asset { path: path.display().to_string(), reason };
    let bytes = std::fs::read(path).map_err(|e| bad(format!("{e} (regenerate with `tissue-scan assets`)")))?;
    let end = b"end_header\n";
    let header_len =
        bytes.windows(end.len()).position(|w| w == end).ok_or_else(|| bad("no PLY header".into()))? + end.len();
    let header = std::str::from_utf8(&bytes[..header_len]).map_err(|_| bad("header is not text".into()))?;
    let count = |element: &str| -> Result<usize, EnvError> {
        header
            .lines()
            .find_map(|l| l.strip_prefix(&format!("element {element} ")))
            .and_then(|n| n.trim().parse().ok())
            .ok_or_else(|| bad(format!("no `element {element}` count")))
    };
    let (nv, nf) = (count("vertex")?, count("face")?);
    if !header.starts_with("ply\nformat binary_little_endian 1.0\n")
        || !header.contains(PLY_PROPERTIES)
        || !header.contains(PLY_FACE)
    {
        return Err(bad("expected binary little-endian PLY with float x y z s t and uint faces".into()));
    }
    let body = &bytes[header_len..];
    if body.len() != nv * 20 + nf * 13 {
        return Err(bad(format!(
            "body is {} bytes, expected {} for {nv} vertices and {nf} faces",
            body.len(),
            nv * 20 + nf * 13
        )));
    }
    let f32_at = |o: usize| f32::from_le_bytes(body[o..o + 4].try_into().unwrap());
    let u32_at = |o: usize| u32::from_le_bytes(body[o..o + 4].try_into().unwrap());
    let positions = (0..nv).map(|i| [f32_at(20 * i), f32_at(20 * i + 4), f32_at(20 * i + 8)]).collect();
    let uvs = (0..nv).map(|i| [f32_at(20 * i + 12), f32_at(20 * i + 16)]).collect();
    let mut triangles = Vec::with_capacity(nf);
    for f in 0..nf {
        let o = nv * 20 + f * 13;
        let tri = [u32_at(o + 1), u32_at(o + 5), u32_at(o + 9)];
        if body[o] != 3 || tri.iter().any(|&i| i as usize >= nv) {
            return Err(bad(format!("face {f} is not a triangle of valid vertex indices")));
        }
        triangles.push(tri);
    }
    Ok((positions, uvs, triangles))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_tissues_are_distinct_organ_sized_meshes() {
        let meshes: Vec<_> = TISSUE_NAMES.iter().map(|n| generate(n).unwrap()).collect();
        for m in &meshes {
            let (lo, hi) = m.bounds();
            let across = (hi[0] - lo[0]).max(hi[1] - lo[1]);
            assert!((10_000..=30_000).contains(&m.triangles.len()), "{}: {} triangles", m.name, m.triangles.len());
            assert!((0.10..=0.25).contains(&across), "{}: {across} m across", m.name);
            assert!(lo[2] >= -1e-6 && hi[2] > 0.015, "{}: z range {}..{}", m.name, lo[2], hi[2]);
            collider_shape(m).unwrap();
        }
        for (i, a) in meshes.iter().enumerate() {
            for b in &meshes[i + 1..] {
                assert_ne!(a.bounds(), b.bounds(), "{} and {} have the same shape", a.name, b.name);
                assert_ne!(a.texture, b.texture);
            }
        }
    }

    #[test]
    fn render_lod_stays_within_half_a_millimetre_of_the_collider_surface() {
        use rapier3d::prelude::Ray;
        for name in TISSUE_NAMES {
            let m = generate(name).unwrap();
            let lod = &m.render_lod;
            assert!(lod.triangles.len() * 3 < m.triangles.len(), "{name}: LOD not coarser");
            let lod_mesh = SharedShape::trimesh(
                lod.positions.iter().map(|p| Vec3::from_array(*p)).collect(),
                lod.triangles.clone(),
            )
            .unwrap();
            let mut worst = 0f32;
            // Triangle centroids of the collider mesh (rays through its vertices may graze edges).
            let centroids = m.triangles.iter().map(|t| {
                let [a, b, c] = t.map(|i| Vec3::from_array(m.positions[i as usize]));
                ((a + b + c) / 3.0).to_array()
            });
            for p in centroids {
                let ray = Ray::new(Vec3::new(p[0], p[1], 1.0), Vec3::NEG_Z);
                // Every point of the collider surface is covered by the LOD (no hole, same rim).
                let t = lod_mesh.cast_local_ray(&ray, 2.0, true).unwrap_or_else(|| panic!("{name}: LOD hole at {p:?}"));
                worst = worst.max((ray.point_at(t).z - p[2]).abs());
            }
            println!("{name}: render LOD {} triangles, deviates at most {:.3} mm", lod.triangles.len(), worst * 1e3);
            assert!(worst < 0.0005, "{name}: LOD deviates {} mm", worst * 1e3);
        }
    }

    #[test]
    fn ply_and_png_round_trip_exactly() {
        let dir = std::env::temp_dir().join(format!("tissue-ply-{}", std::process::id()));
        let mesh = generate("kidney").unwrap();
        write_tissue(&dir, &mesh).unwrap();
        let back = read_tissue(&dir, "kidney").unwrap();
        assert_eq!(back.positions, mesh.positions);
        assert_eq!(back.uvs, mesh.uvs);
        assert_eq!(back.triangles, mesh.triangles);
        assert_eq!(back.texture, mesh.texture);
        assert_eq!(back.render_lod, mesh.render_lod);
        std::fs::write(ply_path(&dir, "kidney"), b"ply\nformat ascii 1.0\nend_header\n").unwrap();
        let err = read_tissue(&dir, "kidney").unwrap_err().to_string();
        assert!(err.contains("kidney.ply"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn committed_assets_match_the_generator() {
        let dir = TissueLibrary::default_dir();
        for name in TISSUE_NAMES {
            let stored = read_tissue(&dir, name).unwrap();
            let fresh = generate(name).unwrap();
            assert_eq!(stored.triangles, fresh.triangles, "{name}: run `tissue-scan assets`");
            for (a, b) in stored.positions.iter().zip(&fresh.positions) {
                assert!((0..3).all(|i| (a[i] - b[i]).abs() < 1e-6), "{name}: vertex moved");
            }
            assert_eq!(stored.texture, fresh.texture, "{name}: texture differs");
            assert_eq!(stored.render_lod.triangles, fresh.render_lod.triangles, "{name}: render LOD differs");
        }
    }
}
