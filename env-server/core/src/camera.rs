//! The wrist camera: a plain pinhole model rigidly mounted on the probe, like an Intel RealSense
//! D405 cropped to a square. The core uses it to draw the target region; the renderer draws
//! through the same model, so the two halves of the system agree pixel for pixel.
//!
//! Frame: the camera sits `mount_offset` from the probe tip (behind and above it) and looks at
//! `tip + look_offset`, so the tip and the surface ahead of it are in view. Image right is world
//! +x; image up is towards world +y (away from the camera). Normalised image coordinates
//! `(u, v)` run over `[0, 1]`, `u` to the right and `v` downwards; pixel `(i, j)` of an `n` x `n`
//! image has its centre at `((i + 0.5) / n, (j + 0.5) / n)`.

use rapier3d::math::Vec3;

/// Overview (third-person) image size (width, height).
pub const OVERVIEW_SIZE: (u32, u32) = (320, 240);

/// Depth the D405 reports, in metres; outside it the sensor returns 0.
pub const DEPTH_RANGE: (f32, f32) = (0.07, 0.30);

/// Pinhole wrist camera. All lengths in metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PinholeCamera {
    /// Full field of view of the square image, degrees (the D405's vertical FOV).
    pub fov_deg: f32,
    /// Camera centre relative to the probe tip.
    pub mount_offset: Vec3,
    /// Point the optical axis passes through, relative to the probe tip.
    pub look_offset: Vec3,
}

impl Default for PinholeCamera {
    fn default() -> Self {
        PinholeCamera {
            fov_deg: 58.0,
            mount_offset: Vec3::new(0.0, -0.025, 0.09),
            look_offset: Vec3::new(0.0, 0.02, 0.0),
        }
    }
}

/// Camera centre and orthonormal axes in the world frame.
#[derive(Clone, Copy, Debug)]
pub struct CameraPose {
    /// Camera centre.
    pub eye: Vec3,
    /// Optical axis (unit).
    pub forward: Vec3,
    /// Image right (unit).
    pub right: Vec3,
    /// Image up (unit).
    pub up: Vec3,
}

impl PinholeCamera {
    /// `tan(fov / 2)`.
    pub fn tan_half_fov(&self) -> f32 {
        (self.fov_deg.to_radians() / 2.0).tan()
    }

    /// Focal length and principal point `(f, c)` in pixels for an `n` x `n` image (fx = fy = f,
    /// cx = cy = c).
    pub fn intrinsics(&self, n: u32) -> (f32, f32) {
        (n as f32 / (2.0 * self.tan_half_fov()), n as f32 / 2.0)
    }

    /// Camera pose when the probe tip is at `tip`.
    pub fn pose(&self, tip: Vec3) -> CameraPose {
        let eye = tip + self.mount_offset;
        let forward = (tip + self.look_offset - eye).normalize();
        let right = forward.cross(Vec3::Z).normalize();
        let up = right.cross(forward);
        CameraPose { eye, forward, right, up }
    }

    /// Unit ray direction through normalised image point `(u, v)`.
    pub fn ray(&self, pose: &CameraPose, u: f32, v: f32) -> Vec3 {
        let t = self.tan_half_fov();
        (pose.forward + pose.right * ((2.0 * u - 1.0) * t) + pose.up * ((1.0 - 2.0 * v) * t)).normalize()
    }

    /// Normalised image point and depth (distance along the optical axis) of world point `p`;
    /// `None` when it is behind the camera.
    pub fn project(&self, pose: &CameraPose, p: Vec3) -> Option<(f32, f32, f32)> {
        let d = p - pose.eye;
        let depth = d.dot(pose.forward);
        (depth > 1e-6).then(|| {
            let t = self.tan_half_fov();
            let (x, y) = (d.dot(pose.right) / depth / t, d.dot(pose.up) / depth / t);
            ((x + 1.0) / 2.0, (1.0 - y) / 2.0, depth)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_and_projection_are_inverse_and_the_tip_is_in_view() {
        let cam = PinholeCamera::default();
        let tip = Vec3::new(0.01, -0.02, 0.05);
        let pose = cam.pose(tip);
        for &(u, v) in &[(0.5, 0.5), (0.1, 0.9), (0.8, 0.2)] {
            let p = pose.eye + cam.ray(&pose, u, v) * 0.2;
            let (pu, pv, _) = cam.project(&pose, p).unwrap();
            assert!((pu - u).abs() < 1e-5 && (pv - v).abs() < 1e-5);
        }
        let (u, v, depth) = cam.project(&pose, tip).unwrap();
        assert!((0.3..0.7).contains(&u) && (0.5..0.95).contains(&v), "tip at ({u}, {v})");
        assert!(depth > DEPTH_RANGE.0 && depth < DEPTH_RANGE.1);
        // Image up points away from the camera, towards +y.
        assert!(pose.up.y > 0.5 && pose.right.x > 0.99);
        let (f, c) = cam.intrinsics(240);
        assert!((c - 120.0).abs() < 1e-6 && (f - 120.0 / (29f32).to_radians().tan()).abs() < 1e-3);
    }
}
