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
         the same 50 expert demonstrations (TISSUE, 240 px recordings, 64 px input), trained for the steps of \
         its row (one count for every variant, or each variant's share of equal compute where its flags \
         set it), evaluated with its last weights on the held-out seeds from 1000 with each \
         execution: first (the newest chunk's first action, a chunk every step), chunk (ACT's open loop, \
         a chunk every K steps), ensemble (temporal ensemble, alpha 0.01). Mean score ± half the 95% \
         confidence interval over the episodes (their number in the episodes column), and in brackets the \
         episodes that end with under half the region covered; the training seed's own spread is not in it (see the `_seed1` rows). Memory: T frames, `stride` steps apart (span \
         (T - 1) x stride + 1), `untracked` where the backbone trains through the current frame only, \
         `P past tips` where past tip positions are tokens of their own.\n\n",
    );
    let modes: Vec<&str> = MODES.iter().map(|m| m.name()).collect();
    writeln!(
        out,
        "| variant | memory | steps | window group | augment | episodes | {} | validation rollouts (10 seeds from 700) by step | train windows/s |",
        modes.join(" | ")
    )
    .expect("writing to a String");
    writeln!(out, "|---|---|---|---|---|---|{}---|---|", "---|".repeat(MODES.len())).expect("writing to a String");
    let runs = root.join("runs");
    let mut names: Vec<String> = std::fs::read_dir(&runs)
        .map_err(|e| format!("{}: {e}", runs.display()))?
        .filter_map(|entry| entry.ok())
        .filter(|entry| entry.path().join("config.json").exists())
        .map(|entry| entry.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    let mut tissues = Vec::new();
    for name in names {
        let (line, tissue) = row(root, &name)?;
        out.push_str(&line);
        tissues.extend(tissue.filter(|t| !tissues.contains(t)));
    }
    let tissues = match tissues.as_slice() {
        [] => "no evaluation yet".to_string(),
        [one] if one == "all" => "the five tissues".to_string(),
        named => named.join(", "),
    };
    Ok(out.replacen("TISSUE", &tissues, 1))
}

/// One variant's row, and the tissue its evaluations ran on.
fn row(root: &Path, name: &str) -> Result<(String, Option<String>), String> {
    let run = RunDir(root.join("runs").join(name));
    let config = run.load_config().map_err(|e| e.to_string())?;
    let steps = run.state().map_or("training".to_string(), |s| s.step.to_string());
    let scope = format!("{:?}", config.augment_scope).to_lowercase();
    let augment = if config.augment == 0.0 { "none".to_string() } else { format!("{:?} per {scope}", config.augment) };
    let (mut cells, mut episodes, mut tissue) = (Vec::new(), Vec::new(), None);
    for mode in MODES {
        let report = root.join("eval").join(format!("{name}-{mode}")).join("report.json");
        cells.push(if report.exists() {
            let r = Report::new(read_part(&report)?)?;
            episodes.push(r.part.episodes.len());
            tissue = Some(r.part.job.tissue.clone());
            let low = r.part.episodes.iter().filter(|e| e.coverage < 50.0).count();
            format!("{:.1} ± {:.1} ({low})", r.ci95.score.mean, r.ci95.score.half_width())
        } else {
            "pending".to_string()
        });
    }
    episodes.dedup();
    let episodes = episodes.iter().map(|n| n.to_string()).collect::<Vec<_>>().join(" / ");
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
    let line = format!(
        "| {name} | {} | {steps} | {} | {augment} | {episodes} | {} | {checks} | {rate} |\n",
        memory(&config),
        config.window_group,
        cells.join(" | ")
    );
    Ok((line, tissue))
}

/// A run's memory in a few words: "T 5", "T 5 stride 3 (span 13) untracked", "+ 30 past tips x2".
pub fn memory(config: &crate::learn::config::TrainConfig) -> String {
    let m = &config.model;
    let mut out = format!("T {}", m.history);
    if m.frame_stride > 1 {
        out += &format!(" stride {} (span {})", m.frame_stride, m.span());
    }
    if !config.memory_grad && m.history > 1 {
        out += " untracked";
    }
    if m.position_history > 0 {
        out += &format!(" + {} past tips", m.position_history);
        if m.position_stride > 1 {
            out += &format!(" x{}", m.position_stride);
        }
    }
    out
}
