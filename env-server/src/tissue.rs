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
use crate::rng::Rng;
use rapier3d::prelude::SharedShape;
use rapier3d::math::Vec3;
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
    /// RGB8 texture, row-major, `texture_size` x `texture_size`.
    pub texture: Vec<u8>,
    /// Texture side length in pixels.
    pub texture_size: usize,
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
    /// Directory the assets are read from: `$TISSUE_SCAN_ASSETS` if set, else the workspace's
    /// `assets/tissues`.
    pub fn default_dir() -> PathBuf {
        std::env::var_os("TISSUE_SCAN_ASSETS")
            .map(PathBuf::from)
            .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/tissues"))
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
        half_extent: [0.065, 0.042],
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
        folds: (0.0015, 0.012, 0.5),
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

/// Generates the named tissue (deterministic).
pub fn generate(name: &str) -> Option<TissueMesh> {
    let organ = ORGANS.iter().find(|o| o.name == name)?;
    let nodules = organ.nodules();
    let [hx, hy] = organ.half_extent;
    // Outline bounds with margin for lobes and bend.
    let (x0, x1, y0, y1) = (-1.4 * hx, 1.4 * hx, -1.4 * hy, 1.4 * hy + organ.bend * 2.0 * hx);
    // Area inside the outline, on a coarse grid, sets the spacing for the triangle budget.
    let coarse = 200;
    let (cw, ch) = ((x1 - x0) / coarse as f64, (y1 - y0) / coarse as f64);
    let inside = (0..coarse * coarse)
        .filter(|i| organ.rho(x0 + (i % coarse) as f64 * cw, y0 + (i / coarse) as f64 * ch) <= 1.0)
        .count();
    let area = inside as f64 * cw * ch;
    let spacing = (2.0 * area / TARGET_TRIANGLES).sqrt();
    let (nx, ny) = (((x1 - x0) / spacing) as usize + 1, ((y1 - y0) / spacing) as usize + 1);

    let mut index = vec![u32::MAX; nx * ny];
    let mut positions = Vec::new();
    let mut uvs = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            let (x, y) = (x0 + i as f64 * spacing, y0 + j as f64 * spacing);
            if let Some(z) = organ.height(&nodules, x, y) {
                index[j * nx + i] = positions.len() as u32;
                positions.push([x as f32, y as f32, z as f32]);
                uvs.push([((x - x0) / (x1 - x0)) as f32, ((y1 - y) / (y1 - y0)) as f32]);
            }
        }
    }
    let mut triangles = Vec::new();
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let [a, b, c, d] = [index[j * nx + i], index[j * nx + i + 1], index[(j + 1) * nx + i + 1], index[(j + 1) * nx + i]];
            // Split each cell along a-c; keep the halves whose corners are all inside.
            for tri in [[a, b, c], [a, c, d]] {
                if tri.iter().all(|&v| v != u32::MAX) {
                    triangles.push(tri);
                }
            }
        }
    }
    Some(TissueMesh {
        name: name.to_string(),
        positions,
        uvs,
        triangles,
        texture: texture(organ),
        texture_size: TEXTURE_SIZE,
    })
}

/// Smooth value noise in [0, 1] on a lattice hashed from `seed`.
fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let lattice = |i: i64, j: i64| {
        let h = Rng::new(seed ^ (i as u64).wrapping_mul(0x9E37_79B9) ^ (j as u64).wrapping_mul(0x85EB_CA6B_0000_0001)).next_u64();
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

fn png_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.png"))
}

const PLY_PROPERTIES: &str = "property float x\nproperty float y\nproperty float z\nproperty float s\nproperty float t\n";
const PLY_FACE: &str = "property list uchar uint vertex_indices\n";

/// Writes `mesh` as `dir/NAME.ply` (binary little-endian PLY with x y z s t) and `dir/NAME.png`.
pub fn write_tissue(dir: &Path, mesh: &TissueMesh) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut ply = format!(
        "ply\nformat binary_little_endian 1.0\ncomment TissueScan tissue '{}' (metres, z up), made by `tissue-scan assets`\nelement vertex {}\n{PLY_PROPERTIES}element face {}\n{PLY_FACE}end_header\n",
        mesh.name,
        mesh.positions.len(),
        mesh.triangles.len()
    )
    .into_bytes();
    for (p, uv) in mesh.positions.iter().zip(&mesh.uvs) {
        for v in p.iter().chain(uv) {
            ply.extend_from_slice(&v.to_le_bytes());
        }
    }
    for t in &mesh.triangles {
        ply.push(3);
        for i in t {
            ply.extend_from_slice(&i.to_le_bytes());
        }
    }
    std::fs::write(ply_path(dir, &mesh.name), ply)?;
    crate::plot::write_rgb_png(&png_path(dir, &mesh.name), mesh.texture_size, mesh.texture_size, &mesh.texture)
}

/// Reads `dir/NAME.ply` and `dir/NAME.png`, as written by [`write_tissue`].
pub fn read_tissue(dir: &Path, name: &str) -> Result<TissueMesh, EnvError> {
    let path = ply_path(dir, name);
    let bad = |reason: String| EnvError::Asset { path: path.display().to_string(), reason };
    let bytes = std::fs::read(&path).map_err(|e| bad(format!("{e} (regenerate with `tissue-scan assets`)")))?;
    let end = b"end_header\n";
    let header_len = bytes.windows(end.len()).position(|w| w == end).ok_or_else(|| bad("no PLY header".into()))? + end.len();
    let header = std::str::from_utf8(&bytes[..header_len]).map_err(|_| bad("header is not text".into()))?;
    let count = |element: &str| -> Result<usize, EnvError> {
        header
            .lines()
            .find_map(|l| l.strip_prefix(&format!("element {element} ")))
            .and_then(|n| n.trim().parse().ok())
            .ok_or_else(|| bad(format!("no `element {element}` count")))
    };
    let (nv, nf) = (count("vertex")?, count("face")?);
    if !header.starts_with("ply\nformat binary_little_endian 1.0\n") || !header.contains(PLY_PROPERTIES) || !header.contains(PLY_FACE) {
        return Err(bad("expected binary little-endian PLY with float x y z s t and uint faces".into()));
    }
    let body = &bytes[header_len..];
    if body.len() != nv * 20 + nf * 13 {
        return Err(bad(format!("body is {} bytes, expected {} for {nv} vertices and {nf} faces", body.len(), nv * 20 + nf * 13)));
    }
    let f32_at = |o: usize| f32::from_le_bytes(body[o..o + 4].try_into().unwrap());
    let u32_at = |o: usize| u32::from_le_bytes(body[o..o + 4].try_into().unwrap());
    let positions = (0..nv).map(|i| [f32_at(20 * i), f32_at(20 * i + 4), f32_at(20 * i + 8)]).collect();
    let uvs = (0..nv).map(|i| [f32_at(20 * i + 12), f32_at(20 * i + 16)]).collect();
    let faces = &body[nv * 20..];
    let mut triangles = Vec::with_capacity(nf);
    for f in 0..nf {
        let o = f * 13;
        let tri = [u32_at(nv * 20 + o + 1), u32_at(nv * 20 + o + 5), u32_at(nv * 20 + o + 9)];
        if faces[o] != 3 || tri.iter().any(|&i| i as usize >= nv) {
            return Err(bad(format!("face {f} is not a triangle of valid vertex indices")));
        }
        triangles.push(tri);
    }
    let png = png_path(dir, name);
    let (texture, w, h) = crate::plot::read_rgb_png(&png)
        .map_err(|reason| EnvError::Asset { path: png.display().to_string(), reason })?;
    if w != h {
        return Err(EnvError::Asset { path: png.display().to_string(), reason: "texture must be square".into() });
    }
    Ok(TissueMesh { name: name.to_string(), positions, uvs, triangles, texture, texture_size: w })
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
    fn ply_and_png_round_trip_exactly() {
        let dir = std::env::temp_dir().join(format!("tissue-ply-{}", std::process::id()));
        let mesh = generate("kidney").unwrap();
        write_tissue(&dir, &mesh).unwrap();
        let back = read_tissue(&dir, "kidney").unwrap();
        assert_eq!(back.positions, mesh.positions);
        assert_eq!(back.uvs, mesh.uvs);
        assert_eq!(back.triangles, mesh.triangles);
        assert_eq!(back.texture, mesh.texture);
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
        }
    }
}
