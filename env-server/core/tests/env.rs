//! Behaviour of `TissueScanEnv` a caller relies on, on the real tissue meshes.

use std::sync::{Arc, OnceLock};
use tissue_scan_core::{
    EnvConfig, EnvError, ResetOptions, StepResult, TissueChoice, TissueLibrary, TissueScanEnv, VectorEnv,
};

fn library() -> Arc<TissueLibrary> {
    static LIBRARY: OnceLock<Arc<TissueLibrary>> = OnceLock::new();
    LIBRARY.get_or_init(|| Arc::new(TissueLibrary::load_default().expect("assets"))).clone()
}

fn env(task: &str, tissue: &str, dynamic: bool) -> TissueScanEnv {
    let config =
        EnvConfig { task: task.parse().unwrap(), tissue: tissue.parse().unwrap(), dynamic, ..EnvConfig::default() };
    TissueScanEnv::new(config, library()).unwrap()
}

/// Runs the expert for a whole episode and returns every step.
fn expert_episode(env: &mut TissueScanEnv, seed: u64) -> Vec<StepResult> {
    env.reset(Some(seed), &ResetOptions::default()).unwrap();
    let mut steps = Vec::new();
    loop {
        let action = env.expert_action().unwrap();
        let r = env.step(&action).unwrap();
        let done = r.terminated || r.truncated;
        steps.push(r);
        if done {
            return steps;
        }
    }
}

fn field_of(e: EnvError) -> &'static str {
    match e {
        EnvError::InvalidOption { field, .. } => field,
        other => panic!("expected an invalid option, got {other}"),
    }
}

#[test]
fn step_is_limited_to_max_step_and_to_the_workspace_box() {
    let mut env = env("contour", "liver", false);
    let (obs, _) = env.reset(Some(4), &ResetOptions::default()).unwrap();
    let start = obs.position;
    // 5 cm sideways: moves exactly the 10 mm limit along the requested direction.
    let r = env.step(&[start[0] + 0.05, start[1], start[2]]).unwrap();
    assert!(r.info.clamped);
    let moved: Vec<f32> = (0..3).map(|i| r.observation.position[i] - start[i]).collect();
    assert!((moved[0] - 0.010).abs() < 1e-6 && moved[1].abs() < 1e-7 && moved[2].abs() < 1e-7, "{moved:?}");
    // A small move is taken as asked.
    let p = r.observation.position;
    let target = [p[0], p[1] + 0.004, p[2] - 0.003];
    let r = env.step(&target).unwrap();
    assert!(!r.info.clamped);
    assert_eq!(r.observation.position, target);
    // Below the table: z stops at the box floor (z = 0).
    let ws = env.workspace();
    for _ in 0..20 {
        let p = env.path().unwrap().last().unwrap().to_array();
        env.step(&[p[0], p[1], -1.0]).unwrap();
    }
    let p = env.path().unwrap().last().unwrap();
    assert_eq!(p.z, ws.min.z);
    let r = env.step(&[p.x, p.y, p.z - 0.001]).unwrap();
    assert!(r.info.clamped, "a move out of the box is reported");
}

#[test]
fn bad_input_gives_typed_errors_naming_the_field_and_the_env_survives() {
    assert_eq!(field_of("spiral".parse::<tissue_scan_core::Task>().unwrap_err()), "task");
    assert_eq!(field_of("heart".parse::<TissueChoice>().unwrap_err()), "tissue");
    let bad = |c: EnvConfig| field_of(TissueScanEnv::new(c, library()).err().unwrap());
    assert_eq!(bad(EnvConfig { image_size: 0, ..EnvConfig::default() }), "image_size");
    assert_eq!(bad(EnvConfig { max_step: f32::NAN, ..EnvConfig::default() }), "max_step");
    assert_eq!(bad(EnvConfig { max_episode_steps: Some(0), ..EnvConfig::default() }), "max_episode_steps");

    let mut env = env("raster", "kidney", false);
    assert!(matches!(env.step(&[0.0, 0.0, 0.1]), Err(EnvError::NotReset)));
    assert!(matches!(env.expert_action(), Err(EnvError::NotReset)));
    env.reset(Some(1), &ResetOptions::default()).unwrap();
    for action in [&[0.0, 0.0][..], &[0.0, 0.0, 0.1, 0.0], &[f32::NAN, 0.0, 0.1], &[0.0, f32::INFINITY, 0.1]] {
        let err = env.step(action).unwrap_err();
        assert!(matches!(err, EnvError::InvalidAction(_)), "{err}");
        assert!(err.to_string().contains("action"), "{err}");
    }
    // Rejected actions did not count as steps; the episode goes on and ends normally.
    let mut last = None;
    while last.as_ref().is_none_or(|r: &StepResult| !(r.terminated || r.truncated)) {
        let a = env.expert_action().unwrap();
        last = Some(env.step(&a).unwrap());
    }
    assert!(matches!(env.step(&[0.0, 0.0, 0.1]), Err(EnvError::EpisodeEnded)));
    env.reset(Some(2), &ResetOptions::default()).unwrap();
}

#[test]
fn a_vector_env_refuses_a_step_before_reset_and_a_wrong_action_count() {
    let mut vector = VectorEnv::new(vec![env("raster", "kidney", false), env("raster", "kidney", false)]).unwrap();
    let still = [[0.0, 0.0, 0.1]; 2];
    assert!(matches!(vector.step(&still, None), Err(EnvError::NotReset)));
    vector.reset(Some(&[1, 2]), &ResetOptions::default()).unwrap();
    let err = vector.step(&still[..1], None).unwrap_err();
    assert!(err.to_string().contains("1 actions for 2 environments"), "{err}");
    assert_eq!(field_of(err), "actions");
    assert_eq!(vector.step(&still, None).unwrap().len(), 2);
}

#[test]
fn same_seed_same_episode_bit_for_bit() {
    for (task, tissue, dynamic) in [("contour", "liver", false), ("raster", "all", true)] {
        let a = expert_episode(&mut env(task, tissue, dynamic), 17);
        let b = expert_episode(&mut env(task, tissue, dynamic), 17);
        assert_eq!(a, b, "{task} {tissue}");
        let c = expert_episode(&mut env(task, tissue, dynamic), 18);
        assert_ne!(a[0].observation, c[0].observation);
    }
    // Unseeded resets follow the config's seed stream.
    let cfg = EnvConfig { seed: Some(99), ..EnvConfig::default() };
    let mut x = TissueScanEnv::new(cfg.clone(), library()).unwrap();
    let mut y = TissueScanEnv::new(cfg, library()).unwrap();
    for _ in 0..3 {
        assert_eq!(x.reset(None, &ResetOptions::default()).unwrap(), y.reset(None, &ResetOptions::default()).unwrap());
    }
}

#[test]
fn rewards_sum_to_the_final_score_and_info_is_consistent() {
    for (task, max_steps) in [("contour", 100), ("raster", 150)] {
        let mut env = env(task, "lung", false);
        for seed in 0..5 {
            let steps = expert_episode(&mut env, seed);
            let last = &steps.last().unwrap().info;
            let total: f64 = steps.iter().map(|s| s.reward).sum();
            assert!((total - last.score).abs() < 1e-9, "return {total} vs score {}", last.score);
            assert!(steps.len() <= max_steps);
            assert!((last.score - (last.coverage - last.penalty)).abs() < 1e-12);
            assert!((last.penalty - 0.5 * last.mean_e_mm).abs() < 1e-12);
            let mean_e = steps.iter().map(|s| s.info.e_mm).sum::<f64>() / steps.len() as f64;
            assert!((mean_e - last.mean_e_mm).abs() < 1e-9);
            assert_eq!(last.coverage, 100.0 * last.covered_points as f64 / last.total_points as f64);
            for s in &steps {
                assert!((s.reward - (s.info.reward_coverage + s.info.reward_penalty)).abs() < 1e-12);
            }
            // Fixed-length episodes, as in the paper: truncated at the limit, never terminated.
            assert_eq!(steps.len(), max_steps);
            assert!(steps.iter().all(|s| !s.terminated));
            assert!(steps.iter().enumerate().all(|(i, s)| s.truncated == (i + 1 == max_steps)));
        }
    }
}

#[test]
fn dynamic_episodes_shift_the_tissue_once_and_the_expert_follows() {
    let mut env = env("raster", "liver", true);
    for seed in 0..5 {
        let steps = expert_episode(&mut env, seed);
        let shifts: Vec<usize> =
            steps.iter().enumerate().filter(|(_, s)| s.info.tissue_shifted).map(|(i, _)| i).collect();
        assert_eq!(shifts.len(), 1, "seed {seed}: shifts at {shifts:?}");
        let pose = env.scene().unwrap().pose();
        {
            let moved = pose.translation.truncate().length();
            let angle = pose.rotation.to_scaled_axis().z.abs().to_degrees();
            assert!(
                moved <= 0.03 + 1e-6 && angle <= 20.0 + 1e-3 && (moved > 0.0 || angle > 0.0),
                "{moved} m, {angle} deg"
            );
            assert!(steps.last().unwrap().info.coverage > 90.0);
        }
    }
}

#[test]
fn all_tissues_draws_every_model_and_options_override() {
    let mut env = env("contour", "all", false);
    let seen: std::collections::BTreeSet<&str> =
        (0..40).map(|s| env.reset(Some(s), &ResetOptions::default()).unwrap().1.tissue).collect();
    assert_eq!(seen.len(), 5, "{seen:?}");
    let options = ResetOptions { tissue: Some("colon".parse().unwrap()) };
    assert_eq!(env.reset(Some(1), &options).unwrap().1.tissue, "colon");
}

#[test]
fn expert_targets_are_a_query_that_changes_nothing() {
    let mut env = env("raster", "liver", false);
    assert!(matches!(env.expert_targets(5), Err(EnvError::NotReset)));
    env.reset(Some(3), &ResetOptions::default()).unwrap();
    for bad in [0, tissue_scan_core::MAX_EXPERT_STEPS + 1] {
        assert_eq!(field_of(env.expert_targets(bad).unwrap_err()), "steps");
    }
    for _ in 0..20 {
        let chunk = env.expert_targets(5).unwrap();
        assert_eq!(chunk.len(), 5);
        // Asking again, or asking for one action, gives the same answer: nothing moved.
        assert_eq!(env.expert_targets(5).unwrap(), chunk);
        assert_eq!(env.expert_action().unwrap(), chunk[0]);
        // Taking the first target, the rest is what the expert does next (a static episode).
        env.step(&chunk[0]).unwrap();
        assert_eq!(env.expert_targets(4).unwrap(), chunk[1..]);
    }
    // An episode driven by the chunks' first targets is the expert's own, step for step.
    let own = expert_episode(&mut env, 9);
    env.reset(Some(9), &ResetOptions::default()).unwrap();
    for (i, step) in own.iter().enumerate() {
        let a = env.expert_targets(3).unwrap()[0];
        assert_eq!(&env.step(&a).unwrap(), step, "step {i}");
    }
}

/// Runs an episode in which `drive(step, expert_action)` gives each action; the final coverage.
fn driven_episode(env: &mut TissueScanEnv, seed: u64, mut drive: impl FnMut(u32, [f32; 3]) -> [f32; 3]) -> f64 {
    env.reset(Some(seed), &ResetOptions::default()).unwrap();
    for step in 0.. {
        let expert = env.expert_action().unwrap();
        let r = env.step(&drive(step, expert)).unwrap();
        if r.truncated {
            return r.info.coverage;
        }
    }
    unreachable!()
}

#[test]
fn the_expert_takes_over_from_states_off_its_path() {
    let mut rng = tissue_scan_core::rng::Rng::new(5);
    for (task, tissue, dynamic) in [("contour", "liver", false), ("raster", "kidney", false), ("raster", "liver", true)]
    {
        let mut env = env(task, tissue, dynamic);
        for seed in 0..4 {
            // Someone else follows the expert's path 0.01 mm beside it: its progress is tracked,
            // so the expert would carry on where its own episode is, not go back to the start.
            let own: Vec<[f32; 3]> = expert_episode(&mut env, seed).iter().map(|s| s.observation.position).collect();
            driven_episode(&mut env, seed, |step, expert| {
                if step == 30 && !dynamic {
                    let gap: f32 = (0..3).map(|i| (expert[i] - own[30][i]).powi(2)).sum::<f32>().sqrt();
                    assert!(gap < 0.001, "{task} seed {seed}: the expert's step 30 is {gap} m from its own");
                }
                [expert[0] + 1e-5, expert[1], expert[2]]
            });
            // Someone else drives along the expert's path (never exactly its action), then
            // shoves the probe sideways twice; the expert takes over after each push.
            let coverage = driven_episode(&mut env, seed, |step, expert| {
                let nudge = |scale: f64, rng: &mut tissue_scan_core::rng::Rng| rng.uniform(-scale, scale) as f32;
                match step {
                    0..30 => [expert[0] + 1e-4, expert[1], expert[2]],
                    30..33 | 55..57 => {
                        [expert[0] + nudge(0.008, &mut rng), expert[1] + nudge(0.008, &mut rng), expert[2] + 0.003]
                    }
                    _ => expert,
                }
            });
            assert!(coverage >= 90.0, "{task} {tissue} dynamic {dynamic} seed {seed}: coverage {coverage:.1}");
        }
    }
}

#[test]
fn a_probe_that_rejoins_the_path_further_along_is_followed_from_there() {
    let mut env = env("contour", "liver", false);
    for seed in 0..3 {
        let own: Vec<[f32; 3]> = expert_episode(&mut env, seed).iter().map(|s| s.observation.position).collect();
        let mut checked = false;
        driven_episode(&mut env, seed, |step, expert| {
            let step = step as usize;
            match step {
                // Someone else leaves the path sideways by 9 mm, goes along beside it, then rejoins it.
                20..32 => {
                    let (p, q) = (own[step], own[step + 1]);
                    let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
                    let norm = (dx * dx + dy * dy).sqrt().max(1e-9);
                    [p[0] - dy / norm * 0.009, p[1] + dx / norm * 0.009, p[2] + 0.003]
                }
                32..40 => [own[step][0] + 1e-5, own[step][1], own[step][2]],
                40 => {
                    // The expert carries on ahead of where the probe rejoined, not back at step 20.
                    let gap = |o: [f32; 3]| (0..3).map(|i| (expert[i] - o[i]).powi(2)).sum::<f32>().sqrt();
                    assert!(gap(own[41]) < 0.006, "seed {seed}: {:.1} mm from the path ahead", gap(own[41]) * 1e3);
                    checked = true;
                    expert
                }
                _ => expert,
            }
        });
        assert!(checked);
    }
}
