//! Vector environments: they step like their single environments (NEXT_STEP autoreset), unary
//! and streamed, and count as their environments against the limits.

use crate::common::{client, code, config, shared, start, streaming_client};
use tissue_scan_client::Code;
use tissue_scan_core::EnvConfig;

#[test]
fn a_vector_env_steps_like_its_single_envs_with_next_step_autoreset() {
    // Unary and streamed: the vector RPCs are in the stream's enums too.
    for mut c in [client(shared()), streaming_client(shared())] {
        let config = EnvConfig { max_episode_steps: Some(3), ..config("raster", "all", 32) };
        let v = c.create_vector_env(&config, 3).unwrap();
        assert_eq!((v.num_envs, &v.spec.observations), (3, &c.create_env(&config).unwrap().spec.observations));
        let singles: Vec<String> = (0..3).map(|_| c.create_env(&config).unwrap().env_id).collect();
        let (c_, m) = code(c.vector_step(&v, &[[0.0, 0.0, 0.1]; 3], None));
        assert!(c_ == Code::FailedPrecondition && m.contains("reset"), "{c_:?} {m}");

        let reset = c.vector_reset(&v, Some(&[5, 6, 7]), None).unwrap();
        for (i, (id, got)) in singles.iter().zip(&reset).enumerate() {
            assert_eq!(&c.reset(id, Some(5 + i as u64), None).unwrap(), got, "environment {i} after reset");
        }
        let mut resets = 0;
        for t in 0..8 {
            let actions: Vec<[f32; 3]> =
                (0..3).map(|i| [0.01 * (t as f32 - i as f32), 0.005 * i as f32, 0.05 - 0.01 * t as f32]).collect();
            let seeds = [100 + t, 200 + t, 300 + t];
            let steps = c.vector_step(&v, &actions, Some(&seeds)).unwrap();
            for (i, (id, s)) in singles.iter().zip(&steps).enumerate() {
                if s.reset {
                    // NEXT_STEP: the step after truncation resets, with the given seed, reward 0.
                    resets += 1;
                    let (observation, info, seed) = c.reset(id, Some(seeds[i]), None).unwrap();
                    assert_eq!((&s.result.observation, &s.result.info, s.episode_seed), (&observation, &info, seed));
                    assert_eq!((s.result.reward, s.result.truncated), (0.0, false));
                } else {
                    assert_eq!(&c.step(id, actions[i]).unwrap(), &s.result, "environment {i}, step {t}");
                }
            }
            // Three steps, then a reset: steps 3 and 7 of 0..8 reset every environment.
            assert_eq!(steps.iter().all(|s| s.reset), t == 3 || t == 7, "step {t}");
        }
        assert_eq!(resets, 6);

        // Bad input names its field; a vector id is not a single env and the other way round.
        let (c_, m) = code(c.vector_step(&v, &[[0.0, 0.0, 0.1]; 2], None));
        assert!(c_ == Code::InvalidArgument && m.contains("`actions`") && m.contains("[3, 3]"), "{c_:?} {m}");
        let (c_, m) = code(c.vector_step(&v, &[[0.0, 0.0, 0.1], [f32::NAN, 0.0, 0.0], [0.0; 3]], None));
        assert!(c_ == Code::InvalidArgument && m.contains("`actions`") && m.contains("environment 1"), "{c_:?} {m}");
        let (c_, m) = code(c.vector_reset(&v, Some(&[1, 2]), None));
        assert!(c_ == Code::InvalidArgument && m.contains("`seeds`"), "{c_:?} {m}");
        let (c_, m) = code(c.step(&v.env_id, [0.0, 0.0, 0.1]));
        assert!(c_ == Code::FailedPrecondition && m.contains("VectorStep"), "{c_:?} {m}");
        let single = tissue_scan_client::RemoteVectorEnv { env_id: singles[0].clone(), ..v.clone() };
        assert_eq!(code(c.vector_step(&single, &[[0.0, 0.0, 0.1]; 3], None)).0, Code::FailedPrecondition);
        for n in [0, 65] {
            let (c_, m) = code(c.create_vector_env(&config, n));
            assert!(c_ == Code::InvalidArgument && m.contains("`num_envs`"), "{c_:?} {m}");
        }
        assert_eq!(c.spec(&v.env_id).unwrap(), v.spec);
        c.close_env(&v.env_id).unwrap();
        assert_eq!(code(c.vector_reset(&v, None, None)).0, Code::NotFound);
        for id in singles {
            c.close_env(&id).unwrap();
        }
    }
}

#[test]
fn a_vector_env_counts_as_its_environments_against_the_limits() {
    let server = start(&["--max-sessions", "4"]);
    let mut c = client(server.address());
    let config = config("contour", "liver", 16);
    let (c_, m) = code(c.create_vector_env(&config, 5));
    assert!(c_ == Code::ResourceExhausted && m.contains("maximum is 4"), "{c_:?} {m}");
    let v = c.create_vector_env(&config, 3).unwrap();
    c.create_env(&config).unwrap();
    assert_eq!(code(c.create_env(&config)).0, Code::ResourceExhausted);
    c.close_env(&v.env_id).unwrap();
    c.create_vector_env(&config, 3).unwrap();
}
