//! Running a reproduction: per column, collect the demonstrations, then per row train its
//! network (if it has one) and evaluate it, rewriting the table after every evaluation. Every
//! stage resumes: a dataset that is complete, a run that has its steps and a report of the same
//! job are kept, so an interrupted reproduction continues where it stopped. A stage the working
//! folder lacks is skipped when the archive holds every cell that needs it (a fresh machine).

use super::archive::{archived_part, cell_part, current_part, keep_cell};
use super::layout::{Layout, Times, cpu_model, dagger_plan, row_config, row_job, row_spec};
use super::markdown::results_markdown;
use super::plan::{Plan, Rates, Recipe};
use super::table::{Actor, Column, Row};
use crate::demos::collect::{CollectOptions, collect};
use crate::demos::dataset::{Dataset, Recording};
use crate::eval::jobs::{JobOptions, run as run_job};
use crate::eval::part::Shard;
use crate::eval::report::Report;
use crate::eval::validation::ValidationRollouts;
use crate::learn::config::TrainConfig;
use crate::learn::training::{TrainOptions, prepare, train, train_judged};
use crate::run::RunDir;
use std::path::Path;
use std::time::Instant;
use tissue_scan_client::ClientOptions;

/// Errors of a reproduction: any stage's, with the stage named.
#[derive(Debug, thiserror::Error)]
#[error("{stage}: {message}")]
pub struct ReproduceError {
    /// What was running.
    pub stage: String,
    /// What went wrong.
    pub message: String,
}

fn stage_error(stage: &str) -> impl Fn(&dyn std::fmt::Display) -> ReproduceError + '_ {
    move |e| ReproduceError { stage: stage.to_string(), message: e.to_string() }
}

/// Runs (or resumes) `plan` under `layout`, with local servers at `servers`; writes the table to
/// `results` and returns it.
pub fn reproduce(
    plan: &Plan,
    layout: &Layout,
    servers: &[String],
    results: &Path,
    device: &burn::prelude::Device,
) -> Result<String, ReproduceError> {
    let columns = plan.run_order();
    let rows = plan.run_rows();
    let training_rows = plan.training_rows();
    let dagger_rows = plan.dagger_rows();
    let trains = |r: &Row| training_rows.iter().chain(&dagger_rows).any(|t| t.key == r.key);
    // This shard's rows of a column (every row without `--shard`).
    let rows_of = |c: &Column| rows.iter().copied().filter(|r| plan.in_shard(c, r)).collect::<Vec<&Row>>();
    // Column by column, each row trained and then evaluated: an interrupted reproduction
    // leaves whole rows of the first settings.
    // The plan's demonstrations, and those of the rows that train on more of their own.
    let demos_of = |rows: &[&Row]| {
        let mut demos: Vec<Option<usize>> = std::iter::once(None).chain(rows.iter().map(|r| r.demos())).collect();
        demos.sort();
        demos.dedup();
        demos
    };
    let stages: usize = columns
        .iter()
        .map(|c| rows_of(c))
        .filter(|rows| !rows.is_empty())
        .map(|rows| demos_of(&rows).len() + rows.len() + rows.iter().filter(|r| trains(r)).count())
        .sum();
    let mut stage = 0;
    let mut announce = |what: String| {
        stage += 1;
        println!("[{stage}/{stages}] {what}");
    };
    for c in &columns {
        let rows = rows_of(c);
        if rows.is_empty() {
            continue;
        }
        // Whether a selected cell that `uses` a stage's output has no report yet, neither the
        // working folder's nor the archive's. A stage the working folder has is its to keep or
        // resume; one it lacks is not redone for cells the archive holds (a fresh machine).
        let unreported =
            |uses: &dyn Fn(&Row) -> bool| rows.iter().any(|x| uses(x) && cell_part(plan, layout, x, c).is_none());
        for d in demos_of(&rows) {
            let name = format!("collect {}", layout.data(c, d).file_name().expect("a folder").to_string_lossy());
            announce(format!("{} expert demonstrations, {}", d.unwrap_or(plan.demonstrations), c.label));
            let start = Instant::now();
            // Under the dataset's lock: shards sharing the working folder collect it once.
            let collected = crate::files::with_lock(&layout.data(c, d), || collect_column(plan, layout, c, d, servers))
                .map_err(|e| stage_error(&name)(&e))?;
            if collected.map_err(|e| stage_error(&name)(&e))? {
                record_time(plan, layout, &name, StageTime::Spent(start))?;
            }
        }
        for r in &rows {
            if let Actor::Net { .. } = r.actor
                && trains(r)
            {
                let run_key = r.run_key().expect("a network row");
                let name = format!("train {run_key}-{}", c.key);
                let steps = plan.steps(&r.actor);
                announce(format!("train {run_key} on {} ({steps} steps)", c.label));
                // Its cells and the DAgger runs that start from it.
                let needs = |x: &Row| [x.run_key(), x.base_key()].contains(&Some(run_key.clone()));
                let here = RunDir(layout.run(&run_key, c));
                if here.exists() {
                    same_recipe(&here, &plan.recipe(&r.actor)).map_err(|e| stage_error(&name)(&e))?;
                }
                if here.exists() || unreported(&needs) {
                    if train_row(plan, layout, r, c, steps, servers, device).map_err(|e| stage_error(&name)(&e))? {
                        let clock = here.load_state().map_err(|e| stage_error(&name)(&e))?.seconds;
                        record_time(plan, layout, &name, StageTime::Clock(clock))?;
                    }
                } else {
                    println!("  kept: every cell of this network is in the archive");
                }
            }
            if let Some(key) = r.dagger_key().filter(|_| trains(r)) {
                let name = format!("dagger {key}-{}", c.key);
                let p = dagger_plan(plan, r);
                announce(format!(
                    "{key} on {}: {} rounds of {} episodes, {} steps each",
                    c.label, p.rounds, p.episodes, p.steps
                ));
                let here = crate::dagger::DaggerDir(layout.dagger(&key, c));
                if here.state().exists() || unreported(&|x: &Row| x.dagger_key().as_ref() == Some(&key)) {
                    if dagger_row(plan, layout, r, c, servers, device).map_err(|e| stage_error(&name)(&e))? {
                        let state = here.load().map_err(|e| stage_error(&name)(&e))?;
                        let clock = state.map_or(0.0, |s| s.rounds.iter().map(|x| x.seconds()).sum());
                        record_time(plan, layout, &name, StageTime::Clock(clock))?;
                    }
                } else {
                    println!("  kept: every cell of this run is in the archive");
                }
            }
            let name = format!("eval {}-{}", r.key, c.key);
            announce(format!("evaluate {} on {}, {} held-out episodes", r.key, c.label, plan.eval_episodes));
            let current = current_part(plan, layout, r, c);
            if current.is_none()
                && let Some(part) = archived_part(plan, layout, r, c)
            {
                let report = Report::new(part).map_err(|e| stage_error(&name)(&e))?;
                println!("  kept the archive's report: {}", report.headline());
                continue;
            }
            let evaluated = current.is_none();
            let start = Instant::now();
            let report = match current {
                Some(part) => {
                    println!("  kept {} (same job, complete)", layout.eval(r, c).display());
                    Report::new(part).map_err(|e| stage_error(&name)(&e))?
                }
                None => eval_row(plan, layout, r, c, servers, device).map_err(|e| stage_error(&name)(&e))?,
            };
            println!("  {}", report.headline());
            if let Some(archive) = &plan.archive {
                keep_cell(layout, &Layout(archive.clone()), r, c).map_err(|e| stage_error(&name)(&e))?;
            }
            if evaluated {
                record_time(plan, layout, &name, StageTime::Spent(start))?;
            }
            // The table so far, after every evaluation.
            write_results(plan, layout, results)?;
        }
    }
    write_results(plan, layout, results)
}

/// A finished stage's wall time.
#[derive(Clone, Copy)]
enum StageTime {
    /// This invocation's, from its start: a stage without a clock of its own (collection,
    /// evaluation) adds it to what earlier invocations spent.
    Spent(Instant),
    /// A resumable stage's own clock (training, DAgger), which counts every part a session's
    /// end cut off and a later one resumed: it replaces the entry, so no part is lost or
    /// counted twice.
    Clock(f64),
}

/// Records a stage's wall time in the working folder's and the archive's tables: the archive's
/// keeps every machine's part, and outlives the working folder. Only stages that worked: a
/// kept one would add its milliseconds (and change the archive's file) on every rerun.
fn record_time(plan: &Plan, layout: &Layout, stage: &str, time: StageTime) -> Result<(), ReproduceError> {
    let machine = cpu_model();
    let seconds = match time {
        StageTime::Spent(start) => start.elapsed().as_secs_f64(),
        StageTime::Clock(seconds) => seconds,
    };
    let archive = plan.archive.clone().map(Layout);
    for l in std::iter::once(layout).chain(archive.as_ref()) {
        match time {
            StageTime::Spent(_) => Times::add(&l.times(), stage, seconds, &machine),
            StageTime::Clock(_) => Times::set(&l.times(), stage, seconds, &machine),
        }
        .map_err(|e| stage_error("record wall times")(&e))?;
    }
    Ok(())
}

/// Writes the table as the reports on disk make it (the working folder's, then the archive's),
/// and returns it.
pub fn write_results(plan: &Plan, layout: &Layout, path: &Path) -> Result<String, ReproduceError> {
    let archived = plan.archive.clone().map(|a| Layout(a).times()).filter(|t| t.exists());
    let times = Times::load(&archived.unwrap_or(layout.times())).map_err(|e| stage_error("read wall times")(&e))?;
    let table = results_markdown(plan, layout, &times, path.parent().unwrap_or(Path::new("")));
    crate::files::atomic_write(path, table.as_bytes()).map_err(|e| stage_error("write the results")(&e))?;
    Ok(table)
}

/// Collects the column's demonstrations (`demos` of them, None: the plan's), unless complete.
fn collect_column(
    plan: &Plan,
    layout: &Layout,
    c: &Column,
    demos: Option<usize>,
    servers: &[String],
) -> Result<bool, Box<dyn std::error::Error>> {
    let task: tissue_scan_core::Task = c.task.parse()?;
    let recording = Recording {
        task: c.task.into(),
        tissue: c.tissue.into(),
        dynamic: false,
        image_size: plan.image_size,
        episode_steps: task.default_max_episode_steps(),
        seed: 0,
        chunk: 0,
        action_noise: 0.0,
    };
    let (dir, episodes) = (layout.data(c, demos), demos.unwrap_or(plan.demonstrations));
    if Dataset::open(&dir).is_ok_and(|d| d.episodes().len() >= episodes) {
        println!("  kept {} (complete)", dir.display());
        return Ok(false);
    }
    let options = CollectOptions { recording, episodes, sessions: 2, progress: true };
    collect(servers, &dir, &options)?;
    Ok(true)
}

/// Measures the training rates the equal-compute budgets come from, on this machine with
/// nothing else running: the `T = 1, 5, 15, 30` networks (K = 5), depth at T = 15, K = 30 with
/// depth, ACT with K = 20 and T = 5 with untracked memory frames, each for `steps` steps as the
/// plan trains them (no rollout validation) on the first column's demonstrations (collected
/// when missing), in `OUT/rates/`.
pub fn measure_rates(
    plan: &Plan,
    layout: &Layout,
    servers: &[String],
    device: &burn::prelude::Device,
    steps: u64,
) -> Result<Rates, ReproduceError> {
    let c = *plan.run_order().first().ok_or_else(|| stage_error("measure rates")(&"no column selected"))?;
    let stage = stage_error("measure rates");
    crate::files::with_lock(&layout.data(c, None), || collect_column(plan, layout, c, None, servers))
        .map_err(|e| stage(&e))?
        .map_err(|e| stage(&e))?;
    let rate = |t: usize, k: usize, depth: bool, untracked: bool| -> Result<f64, ReproduceError> {
        let name = format!("t{t}_k{k}{}{}", if depth { "_depth" } else { "" }, if untracked { "_u" } else { "" });
        let dir = layout.0.join("rates").join(&name);
        let _ = std::fs::remove_dir_all(&dir);
        let model = plan.preset.model(t, k, depth);
        let config = TrainConfig::new(model, plan.preset.batch_size(), vec![layout.data(c, None)], 0)
            .with_max_steps(steps)
            .with_memory_grad(!untracked);
        let options = TrainOptions { resume: false, progress: false, device: device.clone() };
        // The paper's rows' switches: a moving average adds about 2 ms to a step, inside the spread.
        let switches = plan.paper_recipe();
        let summary = train(&dir, switches.apply(config), &options).map_err(|e| stage(&e))?;
        println!("  {name}: {:.1} windows/s", summary.samples_per_s);
        Ok(summary.samples_per_s)
    };
    let mut by_history = Vec::new();
    for t in [1, 5, 15, 30] {
        by_history.push((t, rate(t, 5, false, false)?));
    }
    let (t5, t15, t15_depth) = (by_history[1].1, by_history[2].1, rate(15, 5, true, false)?);
    let rates = Rates {
        measured: format!("{}, {}", today(), cpu_model()),
        depth_cost: t15 / t15_depth,
        long_chunk_cost: t15_depth / rate(15, 30, true, false)?,
        act_long_chunk_cost: by_history[0].1 / rate(1, 20, false, false)?,
        untracked_cost: t5 / rate(5, 5, false, true)?,
        by_history,
    };
    rates.check().map_err(|e| stage(&e))?;
    Ok(rates)
}

/// Today's date (UTC, `YYYY-MM-DD`), from the system clock.
fn today() -> String {
    let days = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs() / 86_400);
    date_of(days as i64)
}

/// The date `days` after 1970-01-01 (Howard Hinnant's `civil_from_days`).
fn date_of(days: i64) -> String {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}")
}

fn train_row(
    plan: &Plan,
    layout: &Layout,
    r: &Row,
    c: &Column,
    steps: u64,
    servers: &[String],
    device: &burn::prelude::Device,
) -> Result<bool, Box<dyn std::error::Error>> {
    let dir = layout.run(&r.run_key().expect("network row"), c);
    let run = RunDir(dir.clone());
    let config = row_config(plan, layout, r, c, steps);
    if run.state().is_some_and(|s| s.step >= steps) {
        println!("  kept {} ({steps} steps done)", dir.display());
        return Ok(false);
    }
    let options = TrainOptions { resume: true, progress: true, device: device.clone() };
    let prepared = prepare(&dir, config, &options)?;
    let mut judge = ValidationRollouts::new(&prepared.config, servers, device)?;
    let summary = train_judged(prepared, &options, Some(&mut judge))?;
    println!(
        "  {} steps, train L1 {:.4} -> {:.4}, validation L1 {}, best validation rollout score {}",
        summary.steps,
        summary.first_l1,
        summary.last_l1,
        summary.val_l1.map_or("-".into(), |v| format!("{v:.4}")),
        summary.best_rollout_score.map_or("-".into(), |v| format!("{v:.1}"))
    );
    Ok(true)
}

/// Refuses a run of the working folder trained (or training) on another recipe than the plan's
/// switches ask for: kept or resumed, it would pass for this plan's cell.
fn same_recipe(run: &RunDir, wanted: &Recipe) -> Result<(), String> {
    let saved = run.load_config().map_err(|e| e.to_string())?;
    let differ = Recipe::of(&saved).differences(wanted);
    if differ.is_empty() {
        return Ok(());
    }
    Err(format!(
        "{} was trained on another recipe ({}): choose another --out, or the flags it was trained with",
        run.0.display(),
        differ.join("; ")
    ))
}

fn dagger_row(
    plan: &Plan,
    layout: &Layout,
    r: &Row,
    c: &Column,
    servers: &[String],
    device: &burn::prelude::Device,
) -> Result<bool, Box<dyn std::error::Error>> {
    let base = r.base_key().expect("a DAgger row");
    let source = layout.run(&base, c);
    if !RunDir(source.clone()).has_checkpoint() {
        return Err(format!("{} starts from row {base}'s network: train it first (--rows {base})", r.key).into());
    }
    let out = layout.dagger(&r.dagger_key().expect("a DAgger row"), c);
    let p = dagger_plan(plan, r);
    // A finished run with the rounds asked for is kept as it ran, like a trained cell, also when
    // a default has changed since (the table shows its plan), except its validation, which
    // `dagger::run` judges again; fewer rounds go to `dagger::run`, which continues only the same
    // plan.
    let finished = |s: &crate::dagger::DaggerState| {
        s.rounds.len() >= s.plan.rounds
            && s.plan.rounds >= p.rounds
            && (s.plan == p || !s.plan.differs_only_in_validation(&p))
    };
    let dir = crate::dagger::DaggerDir(out.clone());
    if let Some(done) = dir.load()?.filter(finished) {
        if done.plan != p {
            println!("  kept {} (finished with another plan: {:?})", out.display(), done.plan);
        }
        return Ok(false);
    }
    let resume = dir.state().exists();
    crate::dagger::run(&source, &out, &p, servers, resume, true, device)?;
    Ok(true)
}

fn eval_row(
    plan: &Plan,
    layout: &Layout,
    r: &Row,
    c: &Column,
    servers: &[String],
    device: &burn::prelude::Device,
) -> Result<Report, Box<dyn std::error::Error>> {
    let job = row_job(plan, layout, r, c)?;
    let dir = layout.eval(r, c);
    let spec = row_spec(plan, layout, r, c);
    let options = JobOptions {
        sessions_per_server: 1,
        client: ClientOptions { streaming: true, ..ClientOptions::default() },
        progress: true,
        pictures: 2,
        pictures_dir: Some(dir.join("pictures")),
    };
    let part = run_job(&job, Shard::WHOLE, servers, &|| spec.agent(device), &options, &|_| ())?;
    if !part.missing.is_empty() {
        return Err(format!("episodes {:?} found no server", part.missing).into());
    }
    let report = Report::new(part)?;
    report.write(&dir)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    #[test]
    fn days_since_the_epoch_are_dated_as_the_calendar_does() {
        assert_eq!(super::date_of(0), "1970-01-01");
        assert_eq!(super::date_of(11_016), "2000-02-29");
        assert_eq!(super::date_of(20_811), "2026-12-24");
    }
}
