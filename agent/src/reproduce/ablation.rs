//! The recipe-ablation table of `scripts/ablate.sh` (`mact ablation-table DIR`), made from the
//! files on disk through their typed readers: each run's `config.json`, loop state and
//! `metrics.csv`, its `mact train --json` summary (`RUN.train.json`), and the evaluation reports
//! `eval/RUN-MODE/report.json`.

use crate::eval::policy::ExecutionMode;
use crate::eval::report::{Report, read_part};
use crate::learn::training::TrainSummary;
use crate::run::RunDir;
use std::fmt::Write;
use std::path::Path;

/// The execution modes each variant is evaluated with, in the table's column order.
const MODES: [ExecutionMode; 3] = [ExecutionMode::First, ExecutionMode::Chunk, ExecutionMode::Ensemble];

/// The Markdown table of the ablation in `root` (`runs/NAME/`, `runs/NAME.train.json`,
/// `eval/NAME-MODE/`); a variant still training or not yet evaluated says so in its cells.
pub fn table(root: &Path) -> Result<String, String> {
    let name = root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut out = format!("# Recipe ablations, {name}\n\n");
    out.push_str(
        "Made by `mact ablation-table` from the reports in `docs/results/ablation/` (kept there by \
         `scripts/ablate.sh`). Each variant is one training run (seed 0 unless named) of the `cpu` preset on \
         the same 50 expert demonstrations (liver, 240 px recordings, 64 px input), the same number of \
         optimiser steps, evaluated with its last weights on 20 held-out seeds from 1000 with each \
         execution: first (the newest chunk's first action, a chunk every step), chunk (ACT's open loop, \
         a chunk every K steps), ensemble (temporal ensemble, alpha 0.01). Mean score ± half the 95% \
         confidence interval over the episodes; the training seed's own spread is not in it (see the \
         `_seed1` rows).\n\n",
    );
    let modes: Vec<&str> = MODES.iter().map(|m| m.name()).collect();
    writeln!(
        out,
        "| variant | T | steps | window group | augment | {} | validation rollouts (10 seeds from 700, ensemble) by step | train windows/s |",
        modes.join(" | ")
    )
    .expect("writing to a String");
    writeln!(out, "|---|---|---|---|---|{}---|---|", "---|".repeat(MODES.len())).expect("writing to a String");
    let runs = root.join("runs");
    let mut names: Vec<String> = std::fs::read_dir(&runs)
        .map_err(|e| format!("{}: {e}", runs.display()))?
        .filter_map(|entry| entry.ok())
        .filter(|entry| entry.path().join("config.json").exists())
        .map(|entry| entry.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    for name in names {
        out.push_str(&row(root, &name)?);
    }
    Ok(out)
}

/// One variant's row.
fn row(root: &Path, name: &str) -> Result<String, String> {
    let run = RunDir(root.join("runs").join(name));
    let config = run.load_config().map_err(|e| e.to_string())?;
    let steps = run.state().map_or("training".to_string(), |s| s.step.to_string());
    let scope = format!("{:?}", config.augment_scope).to_lowercase();
    let augment = if config.augment == 0.0 { "none".to_string() } else { format!("{:?} per {scope}", config.augment) };
    let mut cells = Vec::new();
    for mode in MODES {
        let report = root.join("eval").join(format!("{name}-{mode}")).join("report.json");
        cells.push(if report.exists() {
            let r = Report::new(read_part(&report)?)?;
            format!("{:.1} ± {:.1}", r.ci95.score.mean, r.ci95.score.half_width())
        } else {
            "pending".to_string()
        });
    }
    let metrics = crate::run::metrics::read(&run.metrics()).map_err(|e| e.to_string())?;
    let checks: Vec<String> =
        metrics.iter().filter_map(|m| m.rollout_score.map(|s| format!("{}: {s:.1}", m.step))).collect();
    let summary = root.join("runs").join(format!("{name}.train.json"));
    let rate = match std::fs::read_to_string(&summary) {
        Ok(text) => match text.lines().last() {
            Some(line) => {
                let s: TrainSummary = serde_json::from_str(line).map_err(|e| format!("{}: {e}", summary.display()))?;
                format!("{:.0}", s.samples_per_s)
            }
            None => "-".to_string(),
        },
        Err(_) => "-".to_string(),
    };
    let checks = if checks.is_empty() { "-".to_string() } else { checks.join(", ") };
    Ok(format!(
        "| {name} | {} | {steps} | {} | {augment} | {} | {checks} | {rate} |\n",
        config.model.history,
        config.window_group,
        cells.join(" | ")
    ))
}
