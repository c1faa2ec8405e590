//! Acceptance: the scripted expert's mean score over 50 seeded episodes per task. Slow, so it is
//! ignored by default; the test command runs it explicitly with `-- --ignored`.

use std::sync::Arc;
use tissue_scan_core::rollout::run_expert;
use tissue_scan_core::{EnvConfig, TissueLibrary};

#[test]
#[ignore = "slow acceptance run: cargo test -p tissue-scan-core --test expert -- --ignored --nocapture"]
fn expert_scores_meet_the_acceptance_bounds() {
    let library = Arc::new(TissueLibrary::load_default().unwrap());
    let cases = [
        ("contour", "liver", false, 95.0),
        ("raster", "liver", false, 90.0),
        ("raster", "all", false, 88.0),
        ("contour", "liver", true, 85.0),
        ("raster", "liver", true, 85.0),
    ];
    println!("task     tissue   dynamic  score   coverage  penalty  min    bound");
    let mut failures = Vec::new();
    for (task, tissue, dynamic, bound) in cases {
        let config =
            EnvConfig { task: task.parse().unwrap(), tissue: tissue.parse().unwrap(), dynamic, ..EnvConfig::default() };
        let s = run_expert(&config, &library, 50, 0).unwrap();
        println!(
            "{task:8} {tissue:8} {dynamic:7}  {:6.2}  {:8.2}  {:7.2}  {:5.1}  >= {bound}",
            s.mean_score, s.mean_coverage, s.mean_penalty, s.min_score
        );
        if s.mean_score < bound {
            failures.push(format!("{task}/{tissue}/dynamic={dynamic}: {:.2} < {bound}", s.mean_score));
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}
