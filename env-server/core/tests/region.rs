//! The drawn target region on every tissue: points on the surface, the Delaunay patch covering
//! it, and coverage points dense enough for the metric.

use std::sync::Arc;
use tissue_scan_core::Vec3;
use tissue_scan_core::{EnvConfig, ResetOptions, TISSUE_NAMES, TissueLibrary, TissueScanEnv};

fn envs() -> Vec<TissueScanEnv> {
    let library = Arc::new(TissueLibrary::load_default().unwrap());
    TISSUE_NAMES
        .iter()
        .flat_map(|t| ["contour", "raster"].map(|task| (t, task)))
        .map(|(t, task)| {
            let config = EnvConfig { task: task.parse().unwrap(), tissue: t.parse().unwrap(), ..EnvConfig::default() };
            TissueScanEnv::new(config, library.clone()).unwrap()
        })
        .collect()
}

#[test]
fn ray_cast_points_lie_on_the_surface_with_upward_normals() {
    for mut env in envs() {
        for seed in 0..5 {
            env.reset(Some(seed), &ResetOptions::default()).unwrap();
            let (scene, region) = (env.scene().unwrap(), env.region().unwrap());
            for p in region.boundary.iter().chain(&region.patch_vertices) {
                let d = scene.signed_distance(scene.to_world(*p)).abs();
                assert!(d < 1e-4, "{}: point {p:?} is {} mm off the surface", env.tissue().unwrap().mesh.name, d * 1e3);
            }
            for n in &region.patch_normals {
                assert!((n.length() - 1.0).abs() < 1e-4 && n.z > 0.0, "normal {n:?}");
            }
        }
    }
}

#[test]
fn delaunay_patch_covers_the_region() {
    let plan_area = |a: Vec3, b: Vec3, c: Vec3| ((b - a).cross(c - a)).z as f64 / 2.0;
    for mut env in envs() {
        for seed in 0..3 {
            env.reset(Some(seed), &ResetOptions::default()).unwrap();
            let (scene, region) = (env.scene().unwrap(), env.region().unwrap());
            let tris: Vec<[Vec3; 3]> =
                region.patch_triangles.iter().map(|t| t.map(|i| region.patch_vertices[i as usize])).collect();
            assert!(tris.len() > 100);
            // Counter-clockwise, and together exactly as large as the outline.
            assert!(tris.iter().all(|t| plan_area(t[0], t[1], t[2]) > 0.0));
            let total: f64 = tris.iter().map(|t| plan_area(t[0], t[1], t[2])).sum();
            assert!((total / region.area() - 1.0).abs() < 0.01, "patch {total} vs region {}", region.area());
            // Every area point lies on some patch triangle (plan view).
            let inside = |p: Vec3, t: &[Vec3; 3]| (0..3).all(|k| plan_area(t[k], t[(k + 1) % 3], p) >= -1e-12);
            for q in region.area_points(scene) {
                assert!(tris.iter().any(|t| inside(q, t)), "point {q:?} not covered by the patch");
            }
        }
    }
}

#[test]
fn coverage_points_are_at_most_2_mm_apart() {
    for mut env in envs() {
        env.reset(Some(3), &ResetOptions::default()).unwrap();
        let (scene, region) = (env.scene().unwrap(), env.region().unwrap());
        let ring = region.contour_points(scene);
        for i in 0..ring.len() {
            let gap = (ring[i] - ring[(i + 1) % ring.len()]).length();
            assert!(gap <= 0.002, "contour gap {} mm", gap * 1e3);
        }
        // Area points on a plan grid: each has a neighbour within 2 mm on the surface.
        let area = region.area_points(scene);
        assert!(area.len() as f64 >= 0.9 * region.area() / 1e-6);
        for (i, p) in area.iter().enumerate().step_by(7) {
            let nearest = area
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, q)| (*q - *p).length())
                .fold(f32::INFINITY, f32::min);
            assert!(nearest <= 0.002, "area point spacing {} mm", nearest * 1e3);
        }
    }
}
