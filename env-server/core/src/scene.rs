//! The physical scene: the active tissue as a rapier trimesh collider, moved rigidly in the
//! horizontal plane by dynamic episodes, the probe cylinder and the table beside it, and the
//! geometric queries the task needs (parry3d).
//!
//! "Local" coordinates are the tissue's own frame (where the target region and the expert's plan
//! live); "world" coordinates are where the probe moves. They coincide until a dynamic shift.

use crate::tissue::Tissue;
use rapier3d::math::{Pose3, Vec3};
use rapier3d::prelude::{ColliderBuilder, ColliderHandle, ColliderSet, Ray, SharedShape};

/// Height from which vertical probing rays start (above any tissue).
const RAY_START_Z: f32 = 1.0;

/// Probe cylinder (5 mm diameter) radius, metres.
pub const PROBE_RADIUS: f32 = 0.0025;
/// Probe length (metres).
pub const PROBE_LENGTH: f32 = 0.10;
/// Half side of the drape-covered table (metres).
pub const TABLE_HALF_SIDE: f32 = 0.6;
/// Sides of the probe's polygonal cross-section (its faces are 0.02 mm inside the circle).
const PROBE_SEGMENTS: u32 = 24;

/// The probe as a closed triangle mesh with its tip (lower cap) at the origin, axis +z:
/// positions, smooth shading normals, triangles (counter-clockwise from outside).
pub fn probe_mesh() -> (Vec<Vec3>, Vec<Vec3>, Vec<[u32; 3]>) {
    let (mut positions, mut normals, mut triangles) = (Vec::new(), Vec::new(), Vec::new());
    let rim = |k: u32| {
        let a = std::f32::consts::TAU * k as f32 / PROBE_SEGMENTS as f32;
        Vec3::new(a.cos(), a.sin(), 0.0)
    };
    for k in 0..PROBE_SEGMENTS {
        let n = rim(k);
        positions.extend([n * PROBE_RADIUS, n * PROBE_RADIUS + Vec3::Z * PROBE_LENGTH]);
        normals.extend([n, n]);
    }
    for k in 0..PROBE_SEGMENTS {
        let (a, b) = (2 * k, 2 * ((k + 1) % PROBE_SEGMENTS));
        triangles.extend([[a, b, a + 1], [b, b + 1, a + 1]]);
    }
    // Caps with their own flat normals: the tip facing down, the top facing up.
    for (z, normal) in [(0.0, Vec3::NEG_Z), (PROBE_LENGTH, Vec3::Z)] {
        let centre = positions.len() as u32;
        positions.push(Vec3::Z * z);
        normals.push(normal);
        for k in 0..PROBE_SEGMENTS {
            positions.push(rim(k) * PROBE_RADIUS + Vec3::Z * z);
            normals.push(normal);
        }
        for k in 0..PROBE_SEGMENTS {
            let (a, b) = (centre + 1 + k, centre + 1 + (k + 1) % PROBE_SEGMENTS);
            triangles.push(if z == 0.0 { [centre, b, a] } else { [centre, a, b] });
        }
    }
    (positions, normals, triangles)
}

/// The probe's collider shape, built once per process (its BVH need not be rebuilt per reset).
fn probe_shape() -> SharedShape {
    static SHAPE: std::sync::OnceLock<SharedShape> = std::sync::OnceLock::new();
    SHAPE
        .get_or_init(|| {
            let (positions, _, triangles) = probe_mesh();
            SharedShape::trimesh(positions, triangles).expect("valid probe mesh")
        })
        .clone()
}

/// The scene's colliders in their set, addressed by handles.
pub struct Scene {
    colliders: ColliderSet,
    tissue: ColliderHandle,
    probe: ColliderHandle,
}

impl Scene {
    /// A scene holding `tissue` at the identity pose, the table under it, the probe above.
    pub fn new(tissue: &Tissue) -> Self {
        let mut colliders = ColliderSet::new();
        let handle = colliders.insert(ColliderBuilder::new(tissue.shape.clone()).build());
        let table =
            ColliderBuilder::cuboid(TABLE_HALF_SIDE, TABLE_HALF_SIDE, 0.01).translation(Vec3::new(0.0, 0.0, -0.01));
        colliders.insert(table.build());
        // The probe is the very triangle mesh the renderer draws (parry's analytic Cylinder
        // ray cast was measured millimetres off for the camera's steep rays).
        let probe = colliders.insert(ColliderBuilder::new(probe_shape()).build());
        let mut scene = Scene { colliders, tissue: handle, probe };
        scene.set_probe(Vec3::new(0.0, 0.0, 0.2));
        scene
    }

    /// Places the probe with its tip at `tip`.
    pub fn set_probe(&mut self, tip: Vec3) {
        self.colliders[self.probe].set_position(Pose3::from_translation(tip));
    }

    /// Distance along a world ray (unit `dir`) to the first thing a camera would see: tissue,
    /// probe or table.
    pub fn cast_ray_visible(&self, origin: Vec3, dir: Vec3, max_distance: f32) -> Option<f32> {
        let ray = Ray::new(origin, dir);
        self.colliders
            .iter()
            .filter_map(|(_, c)| c.shape().cast_ray(c.position(), &ray, max_distance, true))
            .min_by(f32::total_cmp)
    }

    /// Current tissue pose (local to world).
    pub fn pose(&self) -> Pose3 {
        *self.colliders[self.tissue].position()
    }

    /// Moves the tissue to `pose`.
    pub fn set_pose(&mut self, pose: Pose3) {
        self.colliders[self.tissue].set_position(pose);
    }

    /// World point of a local point.
    pub fn to_world(&self, local: Vec3) -> Vec3 {
        self.pose().transform_point(local)
    }

    /// Local point of a world point.
    pub fn to_local(&self, world: Vec3) -> Vec3 {
        self.pose().inverse_transform_point(world)
    }

    /// Surface point straight below (or above) local `(x, y)`, in local coordinates.
    pub fn surface_local(&self, x: f32, y: f32) -> Option<Vec3> {
        let ray = Ray::new(Vec3::new(x, y, RAY_START_Z), Vec3::NEG_Z);
        let shape = self.colliders[self.tissue].shape();
        shape.cast_local_ray(&ray, 2.0 * RAY_START_Z, true).map(|t| ray.point_at(t))
    }

    /// Surface point below world `(x, y)` in world coordinates (the tissue only moves in the
    /// plane, so vertical stays vertical).
    pub fn surface_world(&self, x: f32, y: f32) -> Option<Vec3> {
        let local = self.to_local(Vec3::new(x, y, 0.0));
        self.surface_local(local.x, local.y).map(|p| self.to_world(p))
    }

    /// First hit of a world ray on the tissue: distance along `dir` (unit) and surface normal.
    pub fn cast_ray(&self, origin: Vec3, dir: Vec3, max_distance: f32) -> Option<(f32, Vec3)> {
        let c = &self.colliders[self.tissue];
        c.shape()
            .cast_ray_and_get_normal(c.position(), &Ray::new(origin, dir), max_distance, true)
            .map(|hit| (hit.time_of_impact, hit.normal))
    }

    /// Signed distance from world point `p` to the tissue surface: negative when `p` is inside
    /// the tissue (under its surface), positive above it or beside it.
    pub fn signed_distance(&self, p: Vec3) -> f32 {
        let c = &self.colliders[self.tissue];
        let distance = c.shape().distance_to_point(c.position(), p, false);
        let local = self.to_local(p);
        let below_surface = self.surface_local(local.x, local.y).is_some_and(|s| local.z < s.z);
        if below_surface { -distance } else { distance }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tissue::TissueLibrary;

    #[test]
    fn probe_collider_is_an_upright_cylinder_above_the_tip() {
        let library = TissueLibrary::load_default().unwrap();
        let mut scene = Scene::new(library.by_index(0));
        let tip = Vec3::new(0.3, 0.3, 0.05); // beside the tissue, over the table
        scene.set_probe(tip);
        // From above, the top cap; from the side, the shaft surface at the radius.
        let down = scene.cast_ray_visible(tip + Vec3::new(0.0, 0.0, 0.5), Vec3::NEG_Z, 1.0).unwrap();
        assert!((down - (0.5 - PROBE_LENGTH)).abs() < 1e-4, "top cap at {down}");
        let side = scene.cast_ray_visible(tip + Vec3::new(-0.1, 0.0, 0.05), Vec3::X, 1.0).unwrap();
        assert!((side - (0.1 - PROBE_RADIUS)).abs() < 1e-4, "shaft at {side}");
        let below_tip = scene.cast_ray_visible(tip + Vec3::new(-0.1, 0.0, -0.001), Vec3::X, 1.0);
        assert!(below_tip.is_none(), "nothing just below the tip: {below_tip:?}");
    }
}
