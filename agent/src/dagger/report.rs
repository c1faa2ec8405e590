//! DAgger's record of its rounds: `rounds.csv` (one row per round) and `rounds.png` (validation
//! score over labelled frames, a dot per round), both rewritten from `dagger.json`'s rounds.

use super::{DaggerDir, RoundRecord};

/// The columns of `rounds.csv`, in order.
pub const COLUMNS: [&str; 16] = [
    "round",
    "beta",
    "episodes",
    "labelled_frames",
    "expert_share",
    "rollout_score",
    "new_states_l1_before",
    "new_states_l1_after",
    "train_steps",
    "val_score",
    "val_success",
    "val_score_ensemble",
    "rollout_seconds",
    "train_seconds",
    "validation_seconds",
    "validation_seconds_ensemble",
];

/// Rewrites `rounds.csv` and `rounds.png` for `rounds`.
pub fn write(dir: &DaggerDir, rounds: &[RoundRecord]) -> Result<(), String> {
    let mut csv = COLUMNS.join(",") + "\n";
    for r in rounds {
        let row = [
            r.round.to_string(),
            format!("{:.4}", r.beta),
            r.episodes.to_string(),
            r.labelled_frames.to_string(),
            format!("{:.4}", r.expert_share),
            format!("{:.2}", r.rollout_score),
            format!("{:.5}", r.new_states_l1_before),
            format!("{:.5}", r.new_states_l1_after),
            r.train_steps.to_string(),
            format!("{:.2}", r.val_score),
            format!("{:.3}", r.val_success),
            r.val_score_ensemble.map_or(String::new(), |s| format!("{s:.2}")),
            format!("{:.1}", r.rollout_seconds),
            format!("{:.1}", r.train_seconds),
            format!("{:.1}", r.validation_seconds),
            r.validation_seconds_ensemble.map_or(String::new(), |s| format!("{s:.1}")),
        ];
        csv += &(row.join(",") + "\n");
    }
    crate::files::atomic_write(&dir.csv(), csv.as_bytes()).map_err(|e| format!("{}: {e}", dir.csv().display()))?;
    let points: Vec<(f64, f64, String)> =
        rounds.iter().map(|r| (r.labelled_frames as f64, r.val_score, format!("round {}", r.round))).collect();
    crate::learn::plot::score_curve(&points, "DAgger: validation score per round", "labelled frames", &dir.plot())
}
