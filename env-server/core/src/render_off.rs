//! Stand-in for the renderer when the `render` feature is off: an environment can never hold one,
//! so every method is unreachable by construction (the type has no values).

use crate::error::EnvError;
use crate::image_io::RgbImage;
use crate::observation::WristImages;
use crate::region::TargetRegion;
use rapier3d::math::{Pose3, Vec3};

/// No renderer: this enum has no variants.
pub(crate) enum EnvRenderer {}

#[allow(clippy::unused_self)]
impl EnvRenderer {
    pub(crate) fn begin_episode(&mut self, _tissue_index: usize, _pose: Pose3, _region: &TargetRegion) {
        match *self {}
    }

    pub(crate) fn set_tissue_pose(&mut self, _pose: Pose3) {
        match *self {}
    }

    pub(crate) fn wrist(&mut self, _tip: Vec3, _depth: bool) -> Result<WristImages, EnvError> {
        match *self {}
    }

    pub(crate) fn overview(&mut self, _tip: Vec3, _path: &[Vec3]) -> Result<RgbImage, EnvError> {
        match *self {}
    }
}
