//! Frustum culling of the tissue's plan-view tiles: the wrist camera draws only the tiles whose
//! boxes meet its view, adjacent index ranges merged into one draw.

use super::mesh::Tile;
use super::pipelines::{FAR, NEAR};
use crate::camera::{CameraPose, PinholeCamera};
use rapier3d::math::{Pose3, Vec3};
use std::ops::Range;

/// Index ranges of the tissue tiles inside the wrist camera's frustum, adjacent ones merged.
pub(super) fn visible_tiles(
    camera: &PinholeCamera,
    pose: &CameraPose,
    tissue_pose: Pose3,
    tiles: &[Tile],
) -> Vec<Range<u32>> {
    let t = camera.tan_half_fov();
    // Inward plane normals through the eye (sides), then near and far.
    let sides = [
        pose.forward * t - pose.right,
        pose.forward * t + pose.right,
        pose.forward * t - pose.up,
        pose.forward * t + pose.up,
    ];
    let inverse = tissue_pose.inverse();
    let eye = inverse.transform_point(pose.eye);
    let planes: Vec<(Vec3, f32)> = sides
        .iter()
        .map(|n| (*n, 0.0))
        .chain([(pose.forward, NEAR), (-pose.forward, -FAR)])
        .map(|(n, offset)| {
            let n = inverse.transform_vector(n);
            (n, n.dot(eye) + offset)
        })
        .collect();
    let mut ranges: Vec<Range<u32>> = Vec::new();
    for tile in tiles {
        // Outside if the box corner farthest along a plane's normal is behind it.
        let inside = planes.iter().all(|(n, d)| {
            let corner = Vec3::select(n.cmpge(Vec3::ZERO), tile.hi, tile.lo);
            n.dot(corner) >= *d
        });
        if inside {
            match ranges.last_mut() {
                Some(last) if last.end == tile.indices.start => last.end = tile.indices.end,
                _ => ranges.push(tile.indices.clone()),
            }
        }
    }
    ranges
}
