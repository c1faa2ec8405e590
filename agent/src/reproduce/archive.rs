//! The table's small files kept in the repository (`docs/results/PRESET/` by default for the
//! whole table and its parts): each cell's `report.json` and its network's `config.json`,
//! `metrics.csv`, `checkpoint/state.json` and `best*/best.json`, laid out as the working folder
//! is (a [`Layout`] without datasets, weights or pictures). A machine lost between sessions
//! loses no finished cell, and parts of the table run on other machines are merged by
//! committing their archives: `docs/RESULTS.md` is made from the working folder and the archive.

use super::layout::{Layout, archived_run, row_job, row_spec};
use super::plan::Plan;
use super::table::{Actor, Column, Row};
use crate::dagger::DaggerDir;
use crate::eval::jobs::PolicySpec;
use crate::eval::part::{Job, Part};
use crate::eval::report::read_part;
use crate::run::Weights;
use std::path::Path;

/// A run's files worth keeping (relative to the run folder).
const RUN_FILES: [&str; 6] = [
    "config.json",
    "metrics.csv",
    "checkpoint/state.json",
    "best/best.json",
    "best-chunk/best.json",
    "best-ensemble/best.json",
];

/// Copies the cell's report (and its network's small files) from `layout` into `archive`.
pub fn keep_cell(layout: &Layout, archive: &Layout, r: &Row, c: &Column) -> std::io::Result<()> {
    copy(&layout.eval(r, c).join("report.json"), &archive.eval(r, c).join("report.json"))?;
    if let Some(key) = r.run_key() {
        let (from, to) = (layout.run(&key, c), archive.run(&key, c));
        for file in RUN_FILES {
            if from.join(file).exists() {
                copy(&from.join(file), &to.join(file))?;
            }
        }
    }
    if let Some(key) = r.dagger_key() {
        let (from, to) = (DaggerDir(layout.dagger(&key, c)), DaggerDir(archive.dagger(&key, c)));
        for (file, kept) in from.summary_files().iter().zip(to.summary_files()) {
            if file.exists() {
                copy(file, &kept)?;
            }
        }
    }
    Ok(())
}

fn copy(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to.parent().expect("a file in a folder"))?;
    crate::files::atomic_write(to, &std::fs::read(from)?)
}

/// Whether an archived part is this cell's evaluation: the same policy (its folder inside the
/// working folder, wherever that working folder was: a part run elsewhere with another `--out`
/// merges), scene, seeds, episodes and execution. The weights' fingerprint cannot be checked
/// (the archive holds no weights); it is in the report. Under a moving average the cell is
/// the average's last weights: a report of weights chosen at an earlier step is not the cell.
pub fn is_cell(plan: &Plan, layout: &Layout, r: &Row, c: &Column, job: &Job) -> bool {
    let (same_policy, execution, weights) = match row_spec(plan, layout, r, c) {
        PolicySpec::Expert => (job.policy == "expert", None, true),
        PolicySpec::StayStill => (job.policy == "still", None, true),
        PolicySpec::Run { dir, execution, weights } => {
            let inside = dir.strip_prefix(&layout.0).unwrap_or(&dir);
            let last = || evaluated_step(job.weights.as_deref()) == Some(plan.steps(&r.actor));
            // A DAgger row evaluates its round's last weights, whatever the recipe.
            let chosen = !matches!(r.actor, Actor::Net { .. }) || weights == Weights::Best || last();
            (Path::new(&job.policy).ends_with(inside), Some(execution), chosen)
        }
    };
    same_policy
        && weights
        && job.execution == execution
        && (job.task.as_str(), job.tissue.as_str(), job.dynamic) == (c.task, c.tissue, false)
        && (job.seed, job.episodes) == (plan.eval_seed, plan.eval_episodes)
        && job.image_size == plan.image_size
}

/// The training step of the weights a report evaluated, from its description ("best (step S,
/// ..." or "last (step S...").
fn evaluated_step(weights: Option<&str>) -> Option<u64> {
    let (_, after) = weights?.split_once("(step ")?;
    after.split(|c: char| !c.is_ascii_digit()).next()?.parse().ok()
}

/// The working folder's complete report of the cell's job (the weights' fingerprint checked).
pub fn current_part(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> Option<Part> {
    let part = read_part(&layout.eval(r, c)).ok()?;
    (row_job(plan, layout, r, c).is_ok_and(|job| part.job == job) && part.missing.is_empty()).then_some(part)
}

/// The archive's complete report of the cell (see [`is_cell`]), when the plan has an archive
/// and the cell's network (its own, or a DAgger row's first) was trained as the plan trains
/// it: on its recipe, for its steps.
pub fn archived_part(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> Option<Part> {
    let archive = Layout(plan.archive.clone()?);
    let part = read_part(&archive.eval(r, c)).ok()?;
    let network = match r.actor {
        Actor::Net { .. } => Some((r.run_key()?, plan.steps(&r.actor))),
        Actor::Dagger { .. } => Some((r.base_key()?, plan.steps(&r.actor))),
        _ => None,
    };
    let as_planned = network.is_none_or(|(key, steps)| {
        archived_run(plan, &key, &r.actor, c).is_some_and(|run| run.state().is_some_and(|s| s.step == steps))
    });
    (as_planned
        && archived_rounds(layout, &archive, r, c)
        && is_cell(plan, layout, r, c, &part.job)
        && part.missing.is_empty())
    .then_some(part)
}

/// Whether a DAgger row's rounds are the archive's: a DAgger run in the working folder that is
/// not (rerun, or run on another plan) makes the archive's report of the row stale. Other rows:
/// true.
fn archived_rounds(layout: &Layout, archive: &Layout, r: &Row, c: &Column) -> bool {
    let Some(key) = r.dagger_key() else { return true };
    let same = |a: &crate::dagger::DaggerState, b: &crate::dagger::DaggerState| {
        (&a.source_weights, &a.plan, &a.rounds) == (&b.source_weights, &b.plan, &b.rounds)
    };
    layout.dagger_run(&key, c).is_none_or(|here| archive.dagger_run(&key, c).is_some_and(|kept| same(&here, &kept)))
}

/// The cell's report: the working folder's, else the archive's.
pub fn cell_part(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> Option<Part> {
    current_part(plan, layout, r, c).or_else(|| archived_part(plan, layout, r, c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::policy::Execution;
    use crate::learn::config::Preset;
    use crate::reproduce::table::{COLUMNS, row};

    #[test]
    fn under_a_moving_average_only_a_report_of_the_last_weights_is_the_cell() {
        let row = row("mact_t5_k5_s4_u_d400_seed1");
        let column = COLUMNS.iter().find(|c| c.key == "raster_5").unwrap();
        let mut plan = Plan::new(Preset::Cpu, false);
        plan.set_ema_decay(0.999).unwrap();
        let (layout, steps) = (Layout("out/reproduce-cpu-ema".into()), plan.steps(&row.actor));
        let job = |weights: String| Job {
            policy: "elsewhere/runs/mact_t5_k5_s4_u_d400_seed1-raster_5".into(),
            checkpoint: Some("fnv1a:0".into()),
            weights: Some(weights),
            execution: Some(Execution::Chunk),
            task: column.task.into(),
            tissue: column.tissue.into(),
            dynamic: false,
            image_size: plan.image_size,
            seed: plan.eval_seed,
            episodes: plan.eval_episodes,
            max_episode_steps: None,
        };
        let last = job(format!("last (step {steps}, moving average)"));
        let chosen_early = job("best (step 11048, score 77.4 on 10 validation seeds from 700, chunk)".into());
        let chosen_last = job(format!("best (step {steps}, score 90.6 on 10 validation seeds from 700, chunk)"));
        assert!(is_cell(&plan, &layout, row, column, &last));
        assert!(is_cell(&plan, &layout, row, column, &chosen_last), "the same weights");
        assert!(!is_cell(&plan, &layout, row, column, &chosen_early));
        // The table averages the recipe's rows, as `--ema-decay 0.999` does every row.
        let table = Plan::new(Preset::Cpu, false);
        let table_layout = Layout("out/reproduce-cpu".into());
        assert!(is_cell(&table, &table_layout, row, column, &last));
        assert!(!is_cell(&table, &table_layout, row, column, &chosen_early));
        // Constant weights: the best by validation, whichever step it was.
        let mut constant = Plan::new(Preset::Cpu, false);
        constant.set_ema_decay(0.0).unwrap();
        assert!(is_cell(&constant, &Layout("out/reproduce-cpu-constant".into()), row, column, &chosen_early));
        assert_eq!(evaluated_step(Some("last (step 7; the run has no rollout-validated best)")), Some(7));
        assert_eq!(evaluated_step(None), None);
    }
}
