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

/// The execution modes a variant may be evaluated with, in the table's column order.
const MODES: [ExecutionMode; 3] = [ExecutionMode::First, ExecutionMode::Chunk, ExecutionMode::Ensemble];

/// The modes some variant of the ablation in `root` was evaluated with (all three before any is).
fn modes_in(root: &Path) -> Vec<ExecutionMode> {
    let evaluated = |m: &ExecutionMode| {
        std::fs::read_dir(root.join("eval")).into_iter().flatten().flatten().any(|e| {
            e.file_name().to_string_lossy().ends_with(&format!("-{m}")) && e.path().join("report.json").exists()
        })
    };
    let modes: Vec<ExecutionMode> = MODES.into_iter().filter(evaluated).collect();
    if modes.is_empty() { MODES.to_vec() } else { modes }
}

/// The Markdown table of the ablation in `root` (`runs/NAME/`, `runs/NAME.train.json`,
/// `eval/NAME-MODE/`); a variant still training or not yet evaluated says so in its cells.
pub fn table(root: &Path) -> Result<String, String> {
    let name = root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut out = format!("# Recipe ablations, {name}\n\n");
    out.push_str(
        "Made by `mact ablation-table` from the reports in `docs/results/ablation/` (kept there by `scripts/ablate.sh`, or \
         `scripts/ablate-weights.sh` for the weights alone). Each variant is one training run (seed 0 unless named) of the `cpu` preset on \
         the expert demonstrations of its row (TISSUE, 240 px recordings; `noise σ` where the expert's executed actions had Gaussian noise of σ m added, the labels staying the expert's), trained for the steps of \
         its row (one count for every variant, or each variant's share of equal compute where its flags \
         set it), evaluated with the weights its weights column names (the last, or the best by \
         validation rollouts) on the held-out seeds from 1000 with each execution: first (the newest chunk's first action, a chunk every step), chunk (ACT's open loop, \
         a chunk every K steps), ensemble (temporal ensemble, alpha 0.01). Mean score ± half the 95% \
         confidence interval over the episodes (their number in the episodes column), and in brackets the \
         episodes that end with under half the region covered; the training seed's own spread is not in it (see the `_seed1` rows and, below the table, each \
         variant's range over its seeds, and over its checkpoints for `_stepN` rows). Memory: T frames, `stride` steps apart (span \
         (T - 1) x stride + 1), `untracked` where the backbone trains through the current frame only, \
         `P past tips` where past tip positions are tokens of their own. Input: the side of the images \
         the network sees and of each frame's feature map (its tokens: the square), with `depth` and \
         `GroupNorm` where set.\n\n",
    );
    let evaluated = modes_in(root);
    let modes: Vec<&str> = evaluated.iter().map(|m| m.name()).collect();
    writeln!(
        out,
        "| variant | memory | input | demos | steps | window group | augment | weights | episodes | {} | validation rollouts (10 seeds from 700) by step | train windows/s |",
        modes.join(" | ")
    )
    .expect("writing to a String");
    writeln!(out, "|---|---|---|---|---|---|---|---|---|{}---|---|", "---|".repeat(evaluated.len()))
        .expect("writing to a String");
    let runs = root.join("runs");
    let mut names: Vec<String> = std::fs::read_dir(&runs)
        .map_err(|e| format!("{}: {e}", runs.display()))?
        .filter_map(|entry| entry.ok())
        .filter(|entry| entry.path().join("config.json").exists())
        .map(|entry| entry.file_name().to_string_lossy().into_owned())
        .collect();
    // A run's checkpoints (`NAME_stepN`) in step order.
    names.sort_by_key(|n| {
        let run = group_of(n, "_step");
        (run.to_string(), n[run.len()..].trim_start_matches("_step").parse::<u64>().unwrap_or(0))
    });
    let mut tissues = Vec::new();
    for name in &names {
        let (line, tissue) = row(root, name, &evaluated)?;
        out.push_str(&line);
        tissues.extend(tissue.filter(|t| !tissues.contains(t)));
    }
    out.push_str(&group_summary(root, &names, &evaluated)?);
    let tissues = match tissues.as_slice() {
        [] => "no evaluation yet".to_string(),
        [one] if one == "all" => "the five tissues".to_string(),
        named => named.join(", "),
    };
    Ok(out.replacen("TISSUE", &tissues, 1))
}

/// One variant's row, and the tissue its evaluations ran on.
fn row(root: &Path, name: &str, modes: &[ExecutionMode]) -> Result<(String, Option<String>), String> {
    let run = RunDir(root.join("runs").join(name));
    let config = run.load_config().map_err(|e| e.to_string())?;
    let steps = run.state().map_or("training".to_string(), |s| s.step.to_string());
    let scope = format!("{:?}", config.augment_scope).to_lowercase();
    let augment = match (config.augment, config.shift) {
        (0.0, 0) => "none".to_string(),
        (strength, 0) => format!("{strength:?} per {scope}"),
        (strength, px) => format!("{strength:?} + shift {px} px per {scope}"),
    };
    let (mut cells, mut episodes, mut weights, mut tissue) = (Vec::new(), Vec::new(), Vec::new(), None);
    for &mode in modes {
        let report = root.join("eval").join(format!("{name}-{mode}")).join("report.json");
        cells.push(if report.exists() {
            let r = Report::new(read_part(&report)?)?;
            episodes.push(r.part.episodes.len());
            tissue = Some(r.part.job.tissue.clone());
            weights.push(weights_of(r.part.job.weights.as_deref()));
            let low = r.part.episodes.iter().filter(|e| e.coverage < 50.0).count();
            format!("{:.1} ± {:.1} ({low})", r.ci95.score.mean, r.ci95.score.half_width())
        } else {
            "pending".to_string()
        });
    }
    episodes.dedup();
    let episodes = episodes.iter().map(|n| n.to_string()).collect::<Vec<_>>().join(" / ");
    weights.dedup();
    let weights = if weights.is_empty() { "-".to_string() } else { weights.join(" / ") };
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
        "| {name} | {} | {} | {} | {steps} | {} | {augment} | {weights} | {episodes} | {} | {checks} | {rate} |\n",
        memory(&config),
        input(&config.model),
        demonstrations(&root.join("runs").join(format!("{name}.data.json")))?,
        config.window_group,
        cells.join(" | ")
    );
    Ok((line, tissue))
}

/// The weights a report evaluated, in a few words: "last (step 10081)", "best (step 8068)"
/// (without the validation score that chose them, which the report keeps); "last" for reports
/// older than the field, which `scripts/ablate.sh` always made with the last weights.
fn weights_of(job_weights: Option<&str>) -> String {
    match job_weights {
        Some(w) if w.starts_with("best") => match w.split_once(',') {
            Some((head, _)) => format!("{head})"),
            None => w.to_string(),
        },
        Some(w) => w.to_string(),
        None => "last".to_string(),
    }
}

/// A variant's demonstrations from its dataset's `info.json` (kept as `runs/NAME.data.json`):
/// "50", or "200 noise 0.005" for noisy execution; "-" where it was not kept.
fn demonstrations(path: &Path) -> Result<String, String> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok("-".to_string()) };
    let info: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let episodes = info["total_episodes"].as_u64().ok_or_else(|| format!("{}: no total_episodes", path.display()))?;
    Ok(match info["tissuescan"]["action_noise"].as_f64() {
        // Recorded as f32: printed as one, 0.002 rather than 0.0020000000949949026.
        Some(sigma) if sigma > 0.0 => format!("{episodes} noise {}", sigma as f32),
        _ => episodes.to_string(),
    })
}

/// The group a run belongs to under a numbered suffix: `mact5_seed1` is `mact5` under `_seed`,
/// `mact5_step9000` is `mact5` under `_step`.
fn group_of<'a>(name: &'a str, suffix: &str) -> &'a str {
    match name.rsplit_once(suffix) {
        Some((group, n)) if !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) => group,
        _ => name,
    }
}

/// The numbered groups a table summarises, with the heading of each summary.
const GROUPS: [(&str, &str, &str); 2] = [
    ("_seed", "seeds", "Across training seeds: the mean of the seeds' mean scores, and their range."),
    (
        "_step",
        "checkpoints",
        "Across the checkpoints of one run (`VARIANT_stepN`: its last weights at step N, one training \
         resumed from stage to stage): the mean of their mean scores, and their range, how far one \
         training's score moves between neighbouring checkpoints.",
    ),
];

/// For each group of runs (`NAME`, `NAME_seed1`, ... or `NAME_step9000`, ...) with more than one
/// member, the mean over them of each execution's mean score, with their range: the spread
/// between training seeds, or checkpoints, that a difference between variants must exceed.
fn group_summary(root: &Path, names: &[String], modes: &[ExecutionMode]) -> Result<String, String> {
    let mut out = String::new();
    for (suffix, unit, heading) in GROUPS {
        let mut groups: Vec<&str> = names.iter().map(|n| group_of(n, suffix)).collect();
        groups.sort();
        groups.dedup();
        let mut lines = String::new();
        for group in groups {
            let members: Vec<&String> = names.iter().filter(|n| group_of(n, suffix) == group).collect();
            if members.len() < 2 {
                continue;
            }
            let cells =
                modes.iter().map(|&mode| group_cell(root, &members, mode, unit)).collect::<Result<Vec<_>, _>>()?;
            writeln!(lines, "| {group} | {} | {} |", members.len(), cells.join(" | ")).expect("writing to a String");
        }
        if !lines.is_empty() {
            let names: Vec<&str> = modes.iter().map(|m| m.name()).collect();
            write!(
                out,
                "\n{heading}\n\n| variant | {unit} | {} |\n|---|---|{}\n{lines}",
                names.join(" | "),
                "---|".repeat(modes.len())
            )
            .expect("writing to a String");
        }
    }
    Ok(out)
}

/// One execution's cell of a group: the mean over its members' reports and their range, or
/// "pending" before the first.
fn group_cell(root: &Path, members: &[&String], mode: ExecutionMode, unit: &str) -> Result<String, String> {
    let mut means = Vec::new();
    for name in members {
        let report = root.join("eval").join(format!("{name}-{mode}")).join("report.json");
        if report.exists() {
            means.push(Report::new(read_part(&report)?)?.ci95.score.mean);
        }
    }
    if means.is_empty() {
        return Ok("pending".into());
    }
    let n = means.len();
    let mean = means.iter().sum::<f64>() / n as f64;
    let (lo, hi) = means.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &m| (a.min(m), b.max(m)));
    Ok(format!("{mean:.1} ({lo:.1} to {hi:.1}, {n} {unit})"))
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

/// What a run's network sees, in a few words: "64 px, 2 x 2 map", "+ depth", "GroupNorm".
pub fn input(model: &crate::learn::model::MactConfig) -> String {
    let side = model.backbone.out_side(model.image_size);
    let mut out = format!("{} px, {side} x {side} map", model.image_size);
    if model.depth {
        out += " + depth";
    }
    if model.backbone.norm == crate::learn::model::resnet::NormKind::Group {
        out += ", GroupNorm";
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_numbered_suffix_names_the_same_group() {
        use super::group_of;
        assert_eq!(group_of("mact5_seed1", "_seed"), "mact5");
        assert_eq!(group_of("mact5_seed12", "_seed"), "mact5");
        assert_eq!(group_of("mact5", "_seed"), "mact5");
        assert_eq!(group_of("mact5_seed", "_seed"), "mact5_seed", "no number: part of the name");
        assert_eq!(group_of("mact5_seedless", "_seed"), "mact5_seedless");
        assert_eq!(group_of("ema_seed1_step12000", "_step"), "ema_seed1");
        assert_eq!(group_of("ema_seed1_step12000", "_seed"), "ema_seed1_step12000");
    }

    #[test]
    fn the_weights_column_names_the_checkpoint_in_a_few_words() {
        let best = "best (step 8068, score 78.8 on 10 validation seeds from 700, chunk)";
        assert_eq!(super::weights_of(Some(best)), "best (step 8068)");
        assert_eq!(super::weights_of(Some("last (step 10081)")), "last (step 10081)");
        assert_eq!(super::weights_of(Some("last (step 1950, moving average)")), "last (step 1950, moving average)");
        assert_eq!(super::weights_of(None), "last");
    }
}
