//! The physical scene: the active tissue as a rapier trimesh collider, moved rigidly in the
//! horizontal plane by dynamic episodes, and the geometric queries the task needs (parry3d).
//!
//! "Local" coordinates are the tissue's own frame (where the target region and the expert's plan
//! live); "world" coordinates are where the probe moves. They coincide until a dynamic shift.

use crate::tissue::Tissue;
use rapier3d::math::{Pose3, Vec3};
use rapier3d::prelude::{ColliderBuilder, ColliderHandle, ColliderSet, Ray};

/// Height from which vertical probing rays start (above any tissue).
const RAY_START_Z: f32 = 1.0;

/// The tissue collider in its set, addressed by its handle.
pub struct Scene {
    colliders: ColliderSet,
    tissue: ColliderHandle,
}

impl Scene {
    /// A scene holding `tissue` at the identity pose.
    pub fn new(tissue: &Tissue) -> Self {
        let mut colliders = ColliderSet::new();
        let handle = colliders.insert(ColliderBuilder::new(tissue.shape.clone()).build());
        Scene { colliders, tissue: handle }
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
