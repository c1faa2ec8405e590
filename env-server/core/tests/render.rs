//! The renderer against the physics and against committed reference images (real wgpu: lavapipe
//! on a machine without a GPU).
//!
//! Regenerate the references with
//! `TISSUE_SCAN_UPDATE_REFERENCES=1 cargo test -p tissue-scan-core --test render reference`.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use tissue_scan_core::camera::DEPTH_RANGE;
use tissue_scan_core::{
    EnvConfig, GpuContext, ResetOptions, RgbImage, TISSUE_NAMES, TissueLibrary, TissueScanEnv, WristImages,
};

fn library() -> Arc<TissueLibrary> {
    static LIBRARY: OnceLock<Arc<TissueLibrary>> = OnceLock::new();
    LIBRARY.get_or_init(|| Arc::new(TissueLibrary::load_default().expect("assets"))).clone()
}

fn gpu() -> Arc<GpuContext> {
    static GPU: OnceLock<Arc<GpuContext>> = OnceLock::new();
    GPU.get_or_init(|| GpuContext::new(&library(), None).expect("a wgpu adapter (lavapipe: mesa-vulkan-drivers)"))
        .clone()
}

fn env(task: &str, tissue: &str, size: u32) -> TissueScanEnv {
    let config = EnvConfig {
        task: task.parse().unwrap(),
        tissue: tissue.parse().unwrap(),
        image_size: size,
        ..EnvConfig::default()
    };
    TissueScanEnv::new(config, library()).unwrap().with_renderer(gpu())
}

fn images(obs: tissue_scan_core::Observation) -> WristImages {
    obs.images.expect("rendered observation")
}

fn is_green(px: &[u8]) -> bool {
    px[1] > 120 && px[1] as i32 > px[0] as i32 + 60 && px[1] as i32 > px[2] as i32 + 40
}

#[test]
fn rendered_depth_agrees_with_ray_casts_on_the_colliders() {
    let mut compared = 0;
    let mut worst = 0f32;
    for tissue in TISSUE_NAMES {
        let mut env = env("raster", tissue, 96);
        for seed in 0..2 {
            let (mut obs, _) = env.reset(Some(seed), &ResetOptions::default()).unwrap();
            // The start pose, then a pose in contact with the surface.
            for phase in 0..2 {
                if phase == 1 {
                    for _ in 0..25 {
                        let a = env.expert_action().unwrap();
                        obs = env.step(&a).unwrap().observation;
                    }
                }
                let tip = rapier3d::math::Vec3::from_array(obs.position);
                let img = images(obs.clone());
                let depth = img.depth.unwrap();
                let n = img.size as usize;
                let cam = *env.camera();
                let pose = cam.pose(tip);
                let scene = env.scene().unwrap();
                let expected = |i: usize, j: usize| {
                    let dir = cam.ray(&pose, (i as f32 + 0.5) / n as f32, (j as f32 + 0.5) / n as f32);
                    scene.cast_ray_visible(pose.eye, dir, 5.0).map(|t| t * dir.dot(pose.forward))
                };
                for j in (2..n - 2).step_by(4) {
                    for i in (2..n - 2).step_by(4) {
                        let Some(e) = expected(i, j) else { continue };
                        // Skip silhouettes, where one pixel may see either side of an edge,
                        // and the sensor's range limits.
                        let edge = [(i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)]
                            .iter()
                            .any(|&(a, b)| expected(a, b).is_none_or(|d| (d - e).abs() > 0.003));
                        if edge || (e - DEPTH_RANGE.0).abs() < 0.002 || (e - DEPTH_RANGE.1).abs() < 0.002 {
                            continue;
                        }
                        let rendered = depth[j * n + i];
                        if (DEPTH_RANGE.0..=DEPTH_RANGE.1).contains(&e) {
                            let err = (rendered - e).abs();
                            worst = worst.max(err);
                            let px = &img.rgb[3 * (j * n + i)..3 * (j * n + i) + 3];
                            if err >= 0.001 {
                                let (tu, tv, td) = cam.project(&pose, tip).unwrap();
                                let nb: Vec<_> = [(i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)]
                                    .iter()
                                    .map(|&(a, b)| (expected(a, b), depth[b * n + a]))
                                    .collect();
                                for a in 43..54 {
                                    let dir = cam.ray(&pose, (a as f32 + 0.5) / n as f32, (j as f32 + 0.5) / n as f32);
                                    // closest approach of the ray to the probe axis (vertical line through tip)
                                    let w = pose.eye - tip;
                                    let (ax, bx) = (rapier3d::math::Vec3::Z, dir);
                                    let c = ax.cross(bx).normalize();
                                    eprintln!(
                                        "col {a}: axis distance {:.2} mm, expected {:?}, rendered {}",
                                        w.dot(c).abs() * 1e3,
                                        expected(a, j),
                                        depth[j * n + a]
                                    );
                                }
                                eprintln!(
                                    "tip at ({}, {}) depth {td}; neighbours {nb:?}",
                                    tu * n as f32,
                                    tv * n as f32
                                );
                            }
                            assert!(
                                err < 0.001,
                                "{tissue} seed {seed} phase {phase}: pixel ({i}, {j}) rendered {rendered} m, ray cast {e} m, colour {px:?}"
                            );
                            compared += 1;
                        } else {
                            assert_eq!(
                                rendered, 0.0,
                                "{tissue}: pixel ({i}, {j}) at {e} m is out of the sensor's range"
                            );
                        }
                    }
                }
            }
        }
    }
    println!("compared {compared} pixels, worst depth error {:.3} mm", worst * 1e3);
    assert!(compared > 5000, "only {compared} pixels compared");
}

#[test]
fn target_overlay_is_visible_in_the_first_frame_of_every_episode() {
    for task in ["contour", "raster"] {
        for tissue in TISSUE_NAMES {
            let mut env = env(task, tissue, 96);
            for seed in 0..6 {
                let img = images(env.reset(Some(seed), &ResetOptions::default()).unwrap().0);
                let green = img.rgb.chunks_exact(3).filter(|px| is_green(px)).count();
                assert!(green * 50 > 96 * 96, "{task} {tissue} seed {seed}: only {green} green pixels");
            }
        }
    }
}

#[test]
fn probe_tip_appears_in_the_wrist_image() {
    let mut env = env("contour", "lung", 240);
    for seed in 0..4 {
        let (obs, _) = env.reset(Some(seed), &ResetOptions::default()).unwrap();
        let tip = rapier3d::math::Vec3::from_array(obs.position);
        let cam = *env.camera();
        let (u, v, tip_depth) = cam.project(&cam.pose(tip), tip).unwrap();
        let img = images(obs);
        let n = img.size as usize;
        let (i, j) = ((u * n as f32) as usize, (v * n as f32) as usize);
        // Just above the tip: the dark probe, which the ray through that pixel hits first,
        // no farther than the tip itself.
        let (pi, pj) = (i, j - 3);
        let px = &img.rgb[3 * (pj * n + pi)..3 * (pj * n + pi) + 3];
        assert!(px.iter().all(|&c| c < 80), "seed {seed}: pixel above the tip is {px:?}, not the probe");
        let pose = cam.pose(tip);
        let dir = cam.ray(&pose, (pi as f32 + 0.5) / n as f32, (pj as f32 + 0.5) / n as f32);
        let hit = env.scene().unwrap().cast_ray_visible(pose.eye, dir, 1.0).unwrap() * dir.dot(pose.forward);
        let d = img.depth.as_ref().unwrap()[pj * n + pi];
        assert!(
            (d - hit).abs() < 0.001 && d <= tip_depth + 0.001,
            "seed {seed}: probe depth {d}, ray cast {hit}, tip {tip_depth}"
        );
    }
}

#[test]
fn every_supported_size_renders_and_depth_can_be_switched_off() {
    for size in [96, 240, 480] {
        let img = images(env("raster", "kidney", size).reset(Some(5), &ResetOptions::default()).unwrap().0);
        assert_eq!(img.size, size);
        assert_eq!(img.rgb.len(), (size * size * 3) as usize);
        let depth = img.depth.unwrap();
        assert_eq!(depth.len(), (size * size) as usize);
        assert!(depth.iter().all(|&d| d == 0.0 || (DEPTH_RANGE.0..=DEPTH_RANGE.1).contains(&d)));
        assert!(depth.iter().filter(|&&d| d > 0.0).count() * 2 > depth.len(), "{size}: mostly invalid depth");
    }
    let config = EnvConfig { depth: false, ..EnvConfig::default() };
    let mut env = TissueScanEnv::new(config, library()).unwrap().with_renderer(gpu());
    assert_eq!(images(env.reset(Some(0), &ResetOptions::default()).unwrap().0).depth, None);
}

#[test]
fn overview_shows_the_scene_and_the_path() {
    let mut env = env("raster", "liver", 96);
    env.reset(Some(2), &ResetOptions::default()).unwrap();
    let RgbImage { data: before, width: w, height: h } = env.render_overview().unwrap();
    assert_eq!(before.len(), (w * h * 3) as usize);
    for _ in 0..60 {
        let a = env.expert_action().unwrap();
        env.step(&a).unwrap();
    }
    let after = env.render_overview().unwrap().data;
    let yellow = |img: &[u8]| img.chunks_exact(3).filter(|p| p[0] > 200 && p[1] > 180 && p[2] < 60).count();
    assert!(yellow(&after) > yellow(&before) + 50, "path not drawn: {} -> {}", yellow(&before), yellow(&after));
    assert!(after.chunks_exact(3).any(is_green));
}

#[test]
fn renders_are_deterministic_and_match_the_reference_images() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference");
    let update = std::env::var_os("TISSUE_SCAN_UPDATE_REFERENCES").is_some();
    let cases = [("contour", "liver", 1u64), ("raster", "colon", 2), ("raster", "stomach", 3)];
    let mut renders = Vec::new();
    for (task, tissue, seed) in cases {
        let mut env = env(task, tissue, 96);
        let first = images(env.reset(Some(seed), &ResetOptions::default()).unwrap().0).rgb;
        let again = images(env.reset(Some(seed), &ResetOptions::default()).unwrap().0).rgb;
        assert_eq!(first, again, "{tissue}: same seed rendered differently");
        let path = dir.join(format!("{tissue}_{task}_{seed}.png"));
        if update {
            RgbImage { width: 96, height: 96, data: first.clone() }.write_png(&path).unwrap();
        }
        let RgbImage { data: reference, width: w, height: h } =
            RgbImage::read_png(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!((w, h), (96, 96));
        let mad = mean_abs_diff(&first, &reference);
        println!("{}: mean absolute difference {mad:.3}", path.display());
        assert!(mad < 2.0, "{}: differs from the reference by {mad:.2} (of 255)", path.display());
        renders.push(first);
    }
    // The tolerance is tight enough to tell different scenes apart.
    assert!(mean_abs_diff(&renders[0], &renders[1]) > 10.0);
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (*x as i32 - *y as i32).unsigned_abs() as f64).sum::<f64>() / a.len() as f64
}

#[test]
fn no_adapter_is_a_clear_error_not_a_panic() {
    // Direct3D 12 is not compiled in on this platform: no adapter can be found.
    let err = GpuContext::new(&library(), Some("dx12")).err().expect("no adapter");
    assert!(err.to_string().contains("mesa-vulkan-drivers"), "{err}");
}
