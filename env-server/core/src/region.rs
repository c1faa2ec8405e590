//! The target region, drawn as the paper does: a random irregular 2-D outline in the wrist
//! camera's image at the start pose, whose pixels are ray-cast onto the tissue to get 3-D points
//! and normals; the patch is a constrained Delaunay triangulation (spade) of the outline and an
//! interior grid of image points, lifted onto the surface. Everything is stored in the tissue's
//! local frame so it follows the tissue when it moves.

use crate::camera::PinholeCamera;
use crate::error::EnvError;
use crate::geom2d::{self, P2};
use crate::rng::Rng;
use crate::scene::Scene;
use rapier3d::math::Vec3;
use spade::{ConstrainedDelaunayTriangulation, Point2, Triangulation};

/// Vertices of the image outline.
const OUTLINE_VERTICES: usize = 96;
/// Surface spacing of the interior image grid that is triangulated (metres).
const PATCH_GRID: f64 = 0.003;
/// Plan-view spacing of the coverage points (metres); on slopes up to 60 degrees their spacing
/// on the surface stays <= 2 mm.
pub const POINT_SPACING: f64 = 0.001;
/// Farthest a region ray may travel (metres).
const MAX_RAY: f32 = 1.0;
/// Attempts before giving up on a seed.
const MAX_ATTEMPTS: usize = 200;

/// How large a region may be, in plan view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RegionSize {
    /// Outline length range (metres): contour scanning follows it.
    Perimeter(f64, f64),
    /// Area range (square metres): raster scanning sweeps it.
    Area(f64, f64),
}

impl RegionSize {
    fn range(self) -> (f64, f64) {
        match self {
            RegionSize::Perimeter(lo, hi) | RegionSize::Area(lo, hi) => (lo, hi),
        }
    }

    fn measure(self, outline_xy: &[P2]) -> f64 {
        match self {
            RegionSize::Perimeter(..) => geom2d::perimeter(outline_xy),
            RegionSize::Area(..) => geom2d::signed_area(outline_xy).abs(),
        }
    }

    /// Linear factor that takes `measured` to `target`.
    fn scale_for(self, measured: f64, target: f64) -> f64 {
        match self {
            RegionSize::Perimeter(..) => target / measured,
            RegionSize::Area(..) => (target / measured).sqrt(),
        }
    }
}

/// A target region on the tissue (local frame).
#[derive(Clone, Debug)]
pub struct TargetRegion {
    /// Outline in normalised image coordinates of the start pose (counter-clockwise on screen).
    pub image_outline: Vec<P2>,
    /// Ray-cast outline points on the surface, counter-clockwise seen from above.
    pub boundary: Vec<Vec3>,
    /// Plan view (x, y) of `boundary`.
    pub outline_xy: Vec<P2>,
    /// Patch vertices on the surface.
    pub patch_vertices: Vec<Vec3>,
    /// Surface normals at the patch vertices.
    pub patch_normals: Vec<Vec3>,
    /// Patch triangles, counter-clockwise seen from above.
    pub patch_triangles: Vec<[u32; 3]>,
}

impl TargetRegion {
    /// Draws a region in the image of `camera` with the tip at `tip` (world), sized within `size`.
    pub fn draw(
        scene: &Scene,
        camera: &PinholeCamera,
        tip: Vec3,
        size: RegionSize,
        rng: &mut Rng,
    ) -> Result<Self, EnvError> {
        let pose = camera.pose(tip);
        let image_metres = |distance: f32| 2.0 * distance as f64 * camera.tan_half_fov() as f64;
        // One surface hit per normalised image point, in local coordinates.
        let cast = |p: P2| {
            let dir = camera.ray(&pose, p[0] as f32, p[1] as f32);
            scene.cast_ray(pose.eye, dir, MAX_RAY).map(|(t, n)| {
                let local = scene.to_local(pose.eye + dir * t);
                (local, scene.pose().inverse_transform_vector(n))
            })
        };
        for _ in 0..MAX_ATTEMPTS {
            let harmonics: Vec<(f64, f64, f64)> = (2..=5)
                .map(|k| (k as f64, rng.uniform(0.0, 0.3 / k as f64), rng.uniform(0.0, std::f64::consts::TAU)))
                .collect();
            let centre = [rng.uniform(0.42, 0.58), rng.uniform(0.38, 0.52)];
            let (lo, hi) = size.range();
            let target = rng.uniform(lo, hi);
            let Some((axis_hit, _)) = cast(centre) else { continue };
            let axis_distance = (axis_hit - scene.to_local(pose.eye)).length();
            let equivalent_radius = match size {
                RegionSize::Perimeter(..) => target / (std::f64::consts::TAU * 1.1),
                RegionSize::Area(..) => (target / std::f64::consts::PI).sqrt(),
            };
            let mut radius = equivalent_radius / image_metres(axis_distance);
            // Two passes: draw, measure on the surface, rescale to the drawn target once.
            for pass in 0..2 {
                let image_outline: Vec<P2> = (0..OUTLINE_VERTICES)
                    .map(|i| {
                        let theta = std::f64::consts::TAU * i as f64 / OUTLINE_VERTICES as f64;
                        let r = radius
                            * (1.0 + harmonics.iter().map(|&(k, a, ph)| a * (k * theta + ph).cos()).sum::<f64>());
                        [centre[0] + r * theta.cos(), centre[1] - r * theta.sin()]
                    })
                    .collect();
                if image_outline.iter().any(|p| p.iter().any(|c| !(0.02..=0.98).contains(c))) {
                    break;
                }
                let Some(hits) = image_outline.iter().map(|&p| cast(p)).collect::<Option<Vec<_>>>() else { break };
                let outline_xy: Vec<P2> = hits.iter().map(|(p, _)| [p.x as f64, p.y as f64]).collect();
                if !geom2d::is_simple(&outline_xy) {
                    break;
                }
                let measured = size.measure(&outline_xy);
                if !(lo..=hi).contains(&measured) {
                    radius *= size.scale_for(measured, target);
                    if pass == 0 {
                        continue;
                    }
                    break;
                }
                let grid = PATCH_GRID / image_metres(axis_distance);
                let Some(patch) = triangulate(&image_outline, grid, &cast) else { break };
                let mut region = TargetRegion {
                    image_outline,
                    boundary: hits.into_iter().map(|(p, _)| p).collect(),
                    outline_xy,
                    patch_vertices: patch.0,
                    patch_normals: patch.1,
                    patch_triangles: patch.2,
                };
                region.orient_counter_clockwise();
                return Ok(region);
            }
        }
        Err(EnvError::RegionGeneration(MAX_ATTEMPTS))
    }

    /// Makes the plan-view outline and the triangles counter-clockwise seen from above (the image
    /// outline is counter-clockwise on screen, which is the same unless the camera looks up).
    fn orient_counter_clockwise(&mut self) {
        if geom2d::signed_area(&self.outline_xy) < 0.0 {
            self.image_outline.reverse();
            self.boundary.reverse();
            self.outline_xy.reverse();
        }
        for t in &mut self.patch_triangles {
            let [a, b, c] = t.map(|i| self.patch_vertices[i as usize]);
            if (b - a).cross(c - a).z < 0.0 {
                t.swap(1, 2);
            }
        }
    }

    /// Plan-view area (m^2).
    pub fn area(&self) -> f64 {
        geom2d::signed_area(&self.outline_xy).abs()
    }

    /// Plan-view outline length (m).
    pub fn perimeter(&self) -> f64 {
        geom2d::perimeter(&self.outline_xy)
    }

    /// Coverage points for contour scanning: along the outline, [`POINT_SPACING`] apart in plan
    /// view, on the surface (local frame).
    pub fn contour_points(&self, scene: &Scene) -> Vec<Vec3> {
        lift(scene, geom2d::resample_closed(&self.outline_xy, POINT_SPACING))
    }

    /// Coverage points for raster scanning: a [`POINT_SPACING`] plan-view grid over the region,
    /// on the surface (local frame).
    pub fn area_points(&self, scene: &Scene) -> Vec<Vec3> {
        let (lo, hi) = geom2d::bounds(&self.outline_xy);
        let (nx, ny) = (((hi[0] - lo[0]) / POINT_SPACING) as usize + 1, ((hi[1] - lo[1]) / POINT_SPACING) as usize + 1);
        let grid = (0..ny)
            .flat_map(|j| {
                (0..nx)
                    .map(move |i| [lo[0] + (i as f64 + 0.5) * POINT_SPACING, lo[1] + (j as f64 + 0.5) * POINT_SPACING])
            })
            .filter(|&p| geom2d::contains(&self.outline_xy, p));
        lift(scene, grid.collect())
    }
}

/// Lifts plan-view points onto the surface (local frame), dropping any off the tissue.
pub fn lift(scene: &Scene, xy: Vec<P2>) -> Vec<Vec3> {
    xy.into_iter().filter_map(|p| scene.surface_local(p[0] as f32, p[1] as f32)).collect()
}

type Patch = (Vec<Vec3>, Vec<Vec3>, Vec<[u32; 3]>);

/// Constrained Delaunay triangulation of the outline plus interior grid points (image space),
/// each vertex ray-cast onto the surface.
fn triangulate(outline: &[P2], grid: f64, cast: &impl Fn(P2) -> Option<(Vec3, Vec3)>) -> Option<Patch> {
    let (lo, hi) = geom2d::bounds(outline);
    let mut points: Vec<Point2<f64>> = outline.iter().map(|p| Point2::new(p[0], p[1])).collect();
    let (nx, ny) = (((hi[0] - lo[0]) / grid) as usize + 1, ((hi[1] - lo[1]) / grid) as usize + 1);
    for j in 0..ny {
        for i in 0..nx {
            let p = [lo[0] + (i as f64 + 0.5) * grid, lo[1] + (j as f64 + 0.5) * grid];
            // Interior points keep away from the outline so no sliver triangles form along it.
            if geom2d::contains(outline, p) && geom2d::distance_to_outline(outline, p) > 0.4 * grid {
                points.push(Point2::new(p[0], p[1]));
            }
        }
    }
    let n = outline.len();
    let edges = (0..n).map(|i| [i, (i + 1) % n]).collect();
    let cdt = ConstrainedDelaunayTriangulation::<Point2<f64>>::bulk_load_cdt(points, edges).ok()?;
    let mut vertices = Vec::with_capacity(cdt.num_vertices());
    let mut normals = Vec::with_capacity(cdt.num_vertices());
    for v in cdt.vertices() {
        let (p, normal) = cast([v.position().x, v.position().y])?;
        vertices.push(p);
        normals.push(normal);
    }
    let triangles = cdt
        .inner_faces()
        .filter(|f| {
            let c = f
                .vertices()
                .iter()
                .fold([0.0; 2], |acc, v| [acc[0] + v.position().x / 3.0, acc[1] + v.position().y / 3.0]);
            geom2d::contains(outline, c)
        })
        .map(|f| f.vertices().map(|v| v.fix().index() as u32))
        .collect();
    Some((vertices, normals, triangles))
}
