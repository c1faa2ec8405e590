//! `mact reproduce`: the paper's Table I in our simulator. Collects the three demonstration sets,
//! trains every row, evaluates each on held-out seeds and writes the table (ours beside the
//! paper's) to a Markdown file. Every stage resumes: a dataset that is complete, a run that has
//! its steps and a report of the same job are kept, so an interrupted reproduction continues
//! where it stopped.
//!
//! Training budgets are step counts, not minutes, so that a rerun anywhere trains the same
//! rows the same way. Every row gets the same compute: a budget in minutes of this machine
//! (2 cores) converted into steps with the training rates measured here ([`measured_rate`]).

use crate::batch::{BatchOptions, Job, PolicySpec, Shard};
use crate::collect::{CollectOptions, collect};
use crate::dataset::{Dataset, Recording};
use crate::policy::Execution;
use crate::report::Report;
use crate::training::{Preset, RunDir, TrainConfig, TrainOptions, train};
use std::path::{Path, PathBuf};
use std::time::Instant;
use tissue_scan_client::ClientOptions;

/// A column of Table I: a task and its demonstrations.
#[derive(Clone, Copy, Debug)]
pub struct Column {
    /// Folder and report name.
    pub key: &'static str,
    /// Header.
    pub label: &'static str,
    /// contour or raster.
    pub task: &'static str,
    /// Tissue name or "all".
    pub tissue: &'static str,
}

/// The paper's three simulated settings.
pub const COLUMNS: [Column; 3] = [
    Column { key: "contour_1", label: "Contour, 1 tissue", task: "contour", tissue: "liver" },
    Column { key: "raster_1", label: "Raster, 1 tissue", task: "raster", tissue: "liver" },
    Column { key: "raster_5", label: "Raster, 5 tissues", task: "raster", tissue: "all" },
];

/// Who acts in a row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Actor {
    /// The scripted expert.
    Script,
    /// A policy that stays where it starts (our floor).
    Still,
    /// A trained network.
    Net {
        /// Frames of history.
        t: usize,
        /// Chunk length.
        k: usize,
        /// With the depth backbone.
        depth: bool,
        /// Executed with the temporal ensemble.
        te: bool,
        /// With the temporal positional embedding (the PosEmb ablation drops it).
        posemb: bool,
    },
}

/// A row of the table.
#[derive(Clone, Copy, Debug)]
pub struct Row {
    /// Report name.
    pub key: &'static str,
    /// Method as the paper names it.
    pub method: &'static str,
    /// Who acts.
    pub actor: Actor,
    /// The paper's Table I figures per column (None: not in Table I).
    pub paper: [Option<f64>; 3],
}

impl Row {
    /// The training run a network row evaluates (the TE row shares the depth row's network).
    pub fn run_key(&self) -> Option<String> {
        match self.actor {
            Actor::Net { t, k, depth, posemb, .. } => Some(format!(
                "{}_t{t}_k{k}{}{}",
                if t == 1 { "act" } else { "mact" },
                if depth { "_depth" } else { "" },
                if posemb { "" } else { "_noposemb" }
            )),
            _ => None,
        }
    }
}

const fn net(t: usize, k: usize, depth: bool, te: bool) -> Actor {
    Actor::Net { t, k, depth, te, posemb: true }
}

/// Table I's rows (and MACT T=5 with the temporal ensemble, not in the paper: the same network
/// as the row above it), then ACT with K = 20 (the paper's real-world table), the PosEmb
/// ablation and our still floor.
pub const ROWS: [Row; 12] = [
    Row { key: "script", method: "Script", actor: Actor::Script, paper: [Some(95.9), Some(88.1), Some(85.2)] },
    Row {
        key: "act_t1_k5",
        method: "ACT",
        actor: net(1, 5, false, false),
        paper: [Some(53.1), Some(28.1), Some(15.6)],
    },
    Row {
        key: "mact_t5_k5",
        method: "MACT",
        actor: net(5, 5, false, false),
        paper: [Some(71.2), Some(33.1), Some(25.9)],
    },
    Row { key: "mact_t5_k5_te", method: "MACT (ours: + TE)", actor: net(5, 5, false, true), paper: [None; 3] },
    Row {
        key: "mact_t15_k5",
        method: "MACT*",
        actor: net(15, 5, false, false),
        paper: [Some(71.5), Some(46.8), Some(58.5)],
    },
    Row {
        key: "mact_t30_k5",
        method: "MACT",
        actor: net(30, 5, false, false),
        paper: [Some(69.7), Some(62.9), Some(52.3)],
    },
    Row {
        key: "mact_t15_k5_depth",
        method: "MACT",
        actor: net(15, 5, true, false),
        paper: [Some(85.9), Some(55.6), Some(60.5)],
    },
    Row {
        key: "mact_t15_k5_depth_te",
        method: "MACT",
        actor: net(15, 5, true, true),
        paper: [Some(72.6), Some(41.7), Some(66.3)],
    },
    Row {
        key: "mact_t15_k30_depth_te",
        method: "MACT",
        actor: net(15, 30, true, true),
        paper: [Some(80.6), Some(56.4), Some(57.6)],
    },
    Row {
        key: "act_t1_k20",
        method: "ACT (K = 20, real-world table)",
        actor: net(1, 20, false, false),
        paper: [None; 3],
    },
    Row {
        key: "mact_t15_k5_noposemb",
        method: "MACT* without temporal PosEmb",
        actor: Actor::Net { t: 15, k: 5, depth: false, te: false, posemb: false },
        paper: [None; 3],
    },
    Row { key: "still", method: "Stay still (floor)", actor: Actor::Still, paper: [None; 3] },
];

/// What to reproduce and how hard.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Plan {
    /// Network preset.
    pub preset: Preset,
    /// The quick subset's settings (fewer rows, shorter budgets, fewer episodes).
    pub quick: bool,
    /// Row keys.
    pub rows: Vec<&'static str>,
    /// Column keys.
    pub columns: Vec<&'static str>,
    /// Demonstrations per dataset.
    pub demonstrations: usize,
    /// Held-out episodes per evaluation.
    pub eval_episodes: usize,
    /// Seed of the first held-out episode.
    pub eval_seed: u64,
    /// Training budget per network, minutes of this machine's compute (turned into steps with
    /// [`measured_rate`]).
    pub budget_minutes: f64,
    /// Temporal-ensemble alpha of the TE rows.
    pub te_alpha: f64,
    /// Wrist image side of the recordings.
    pub image_size: u32,
}

impl Plan {
    /// The whole table, or the quick subset (raster on one tissue: Script, still, ACT, MACT T=5).
    pub fn new(preset: Preset, quick: bool) -> Plan {
        let all_rows = ROWS.iter().map(|r| r.key).collect();
        // Raster on one tissue first: the paper's central comparison is there.
        let all_columns = vec!["raster_1", "contour_1", "raster_5"];
        if quick {
            Plan {
                preset,
                quick,
                rows: vec!["script", "act_t1_k5", "mact_t5_k5", "mact_t5_k5_te", "still"],
                columns: vec!["raster_1"],
                demonstrations: 50,
                eval_episodes: 20,
                eval_seed: 1000,
                budget_minutes: 4.5,
                te_alpha: 0.1,
                image_size: 240,
            }
        } else {
            Plan {
                preset,
                quick,
                rows: all_rows,
                columns: all_columns,
                demonstrations: 50,
                eval_episodes: 50,
                eval_seed: 1000,
                budget_minutes: 10.0,
                te_alpha: 0.1,
                image_size: 240,
            }
        }
    }

    /// Keeps only the named rows and columns (`--rows`, `--columns`), so a part of the table can
    /// run on its own, e.g. one setting per machine over a shared working folder. Empty: all.
    pub fn select(&mut self, rows: &[String], columns: &[String]) -> Result<(), String> {
        fn keys(flag: &str, wanted: &[String], known: Vec<&'static str>) -> Result<Vec<&'static str>, String> {
            let key = |w: &String| {
                known
                    .iter()
                    .copied()
                    .find(|k| k == w)
                    .ok_or_else(|| format!("invalid `{flag}`: unknown key {w:?}; known keys: {}", known.join(", ")))
            };
            wanted.iter().map(key).collect()
        }
        // Both checked before either is kept: a refused selection changes nothing.
        let rows = keys("--rows", rows, ROWS.iter().map(|r| r.key).collect())?;
        let columns = keys("--columns", columns, COLUMNS.iter().map(|c| c.key).collect())?;
        if !rows.is_empty() {
            self.rows = rows;
        }
        if !columns.is_empty() {
            self.columns = columns;
        }
        Ok(())
    }

    /// Whether this is the whole table (not `--quick`, every row and column).
    pub fn is_whole(&self) -> bool {
        let whole = Plan::new(self.preset, false);
        !self.quick && self.selected_rows() == whole.selected_rows() && self.columns == whole.columns
    }

    /// The row keys in the table's order (the order `--rows` was given in does not matter).
    fn selected_rows(&self) -> Vec<&'static str> {
        self.rows().map(|r| r.key).collect()
    }

    /// The `mact reproduce` command line that runs this plan.
    pub fn command(&self) -> String {
        let unselected = Plan::new(self.preset, self.quick);
        let mut command = format!("mact reproduce --preset {}", self.preset.name());
        if self.quick {
            command += " --quick";
        }
        if self.selected_rows() != unselected.selected_rows() {
            command += &format!(" --rows {}", self.selected_rows().join(","));
        }
        if self.columns != unselected.columns {
            command += &format!(" --columns {}", self.columns.join(","));
        }
        command
    }

    fn rows(&self) -> impl Iterator<Item = &'static Row> + '_ {
        ROWS.iter().filter(|r| self.rows.contains(&r.key))
    }

    /// The rows that train a network: the first row of each network. A TE row trains its own
    /// when no first-action row of the same network comes before it (T = 15, K = 30 has only
    /// the TE row in the paper).
    fn training_rows(&self) -> Vec<&'static Row> {
        let mut seen = std::collections::HashSet::new();
        self.rows().filter(|r| r.run_key().is_some_and(|key| seen.insert(key))).collect()
    }

    /// The columns in the table's order.
    fn columns(&self) -> impl Iterator<Item = &'static Column> + '_ {
        COLUMNS.iter().filter(|c| self.columns.contains(&c.key))
    }

    /// The columns in the order they are run (`columns`' order).
    fn run_order(&self) -> Vec<&'static Column> {
        self.columns.iter().filter_map(|k| COLUMNS.iter().find(|c| c.key == *k)).collect()
    }
}

/// Consecutive windows per batch group for networks with memory: overlapping windows share
/// their frames through the backbone (2.2x the windows per second at T = 15), while 4
/// independent places per batch of 16 keep the batches varied. ACT trains on independent
/// windows (it has nothing to share).
pub const MEMORY_WINDOW_GROUP: usize = 4;

/// Training windows per second of the `cpu` preset on this 2-core machine (`mact train --json`,
/// 64 px, batch 16, shared frames, groups of [`MEMORY_WINDOW_GROUP`] for T > 1), measured
/// 2026-12-15; in between and beyond the measured T, interpolated linearly in the cost per
/// window. Fixing budgets with these (rather than minutes) makes every rerun train the same.
pub fn measured_rate(t: usize, k: usize, depth: bool) -> f64 {
    // (T, windows/s) without depth, K = 5.
    const RATES: [(usize, f64); 4] = [(1, 62.0), (5, 27.0), (15, 13.0), (30, 7.1)];
    let cost = |t: usize| -> f64 {
        let i = RATES.iter().position(|&(rt, _)| rt >= t).unwrap_or(RATES.len() - 1).max(1);
        let ((t0, r0), (t1, r1)) = (RATES[i - 1], RATES[i]);
        let f = (t as f64 - t0 as f64) / (t1 - t0) as f64;
        (1.0 / r0) + f * (1.0 / r1 - 1.0 / r0)
    };
    // Depth: measured 6.6 windows/s at T = 15 (x1.97 the cost); K = 30: 5.9 at T = 15 with
    // depth (x1.12); ACT with K = 20: 49 (x1.27).
    let mut seconds = cost(t);
    if depth {
        seconds *= 13.0 / 6.6;
    }
    if k > 5 {
        seconds *= if t == 1 { 62.0 / 49.0 } else { 6.6 / 5.9 };
    }
    1.0 / seconds
}

/// Optimizer steps that take `minutes` of this machine for a `cpu`-preset network.
pub fn budget_steps(preset: Preset, minutes: f64, t: usize, k: usize, depth: bool) -> u64 {
    let windows = minutes * 60.0 * measured_rate(t, k, depth);
    ((windows / preset.batch_size() as f64).round() as u64).max(1)
}

/// Where a reproduction keeps its parts.
pub struct Layout(pub PathBuf);

impl Layout {
    fn data(&self, c: &Column) -> PathBuf {
        self.0.join("data").join(c.key)
    }
    fn run(&self, run_key: &str, c: &Column) -> PathBuf {
        self.0.join("runs").join(format!("{run_key}-{}", c.key))
    }
    fn eval(&self, r: &Row, c: &Column) -> PathBuf {
        self.0.join("eval").join(format!("{}-{}", r.key, c.key))
    }
    fn times(&self) -> PathBuf {
        self.0.join("wall_times.json")
    }
}

/// Wall seconds spent per stage, kept across resumed sessions.
#[derive(Default, serde::Serialize, serde::Deserialize)]
struct Times(std::collections::BTreeMap<String, f64>);

impl Times {
    fn load(path: &Path) -> Times {
        std::fs::read_to_string(path).ok().and_then(|t| serde_json::from_str(&t).ok()).unwrap_or_default()
    }
    /// Adds to what the file holds now, not to what it held at start: parts of the table may run
    /// at once over one working folder (`--rows`, `--columns`).
    fn add(&mut self, path: &Path, stage: &str, seconds: f64) {
        *self = Times::load(path);
        *self.0.entry(stage.to_string()).or_default() += seconds;
        let _ = crate::atomic_write(path, serde_json::to_string_pretty(self).unwrap_or_default().as_bytes());
    }
    fn total(&self) -> f64 {
        self.0.values().sum()
    }
}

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
    let mut times = Times::load(&layout.times());
    let columns = plan.run_order();
    let rows: Vec<&Row> = plan.rows().collect();
    let training_rows = plan.training_rows();
    let trains = |r: &Row| training_rows.iter().any(|t| t.key == r.key);
    // Column by column, each row trained and then evaluated: an interrupted reproduction
    // leaves whole rows of the first settings.
    let stages = columns.len() * (1 + rows.len() + rows.iter().filter(|r| trains(r)).count());
    let mut stage = 0;
    let mut announce = |what: String| {
        stage += 1;
        println!("[{stage}/{stages}] {what}");
    };
    for c in &columns {
        let name = format!("collect {}", c.key);
        announce(format!("{} expert demonstrations, {}", plan.demonstrations, c.label));
        let start = Instant::now();
        collect_column(plan, layout, c, &servers[0]).map_err(|e| stage_error(&name)(&e))?;
        times.add(&layout.times(), &name, start.elapsed().as_secs_f64());
        for r in &rows {
            if let Actor::Net { t, k, depth, .. } = r.actor
                && trains(r)
            {
                let run_key = r.run_key().expect("a network row");
                let name = format!("train {run_key}-{}", c.key);
                let steps = budget_steps(plan.preset, plan.budget_minutes, t, k, depth);
                announce(format!("train {run_key} on {} ({steps} steps)", c.label));
                let start = Instant::now();
                train_row(plan, layout, r, c, steps, device).map_err(|e| stage_error(&name)(&e))?;
                times.add(&layout.times(), &name, start.elapsed().as_secs_f64());
            }
            let name = format!("eval {}-{}", r.key, c.key);
            announce(format!("evaluate {} on {}, {} held-out episodes", r.key, c.label, plan.eval_episodes));
            let start = Instant::now();
            let report = eval_row(plan, layout, r, c, servers, device).map_err(|e| stage_error(&name)(&e))?;
            println!("  {}", report.headline());
            times.add(&layout.times(), &name, start.elapsed().as_secs_f64());
            // The table so far, after every evaluation.
            write_results(results, &results_markdown(plan, layout, &times))?;
        }
    }
    let table = results_markdown(plan, layout, &times);
    write_results(results, &table)?;
    Ok(table)
}

fn write_results(path: &Path, table: &str) -> Result<(), ReproduceError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| stage_error("write the results")(&e))?;
    }
    crate::atomic_write(path, table.as_bytes()).map_err(|e| stage_error("write the results")(&e))
}

fn collect_column(plan: &Plan, layout: &Layout, c: &Column, server: &str) -> Result<(), Box<dyn std::error::Error>> {
    let task: tissue_scan_core::Task = c.task.parse()?;
    let recording = Recording {
        task: c.task.into(),
        tissue: c.tissue.into(),
        dynamic: false,
        image_size: plan.image_size,
        episode_steps: task.default_max_episode_steps(),
        seed: 0,
    };
    let dir = layout.data(c);
    if Dataset::open(&dir).is_ok_and(|d| d.episodes().len() >= plan.demonstrations) {
        println!("  kept {} (complete)", dir.display());
        return Ok(());
    }
    let options = CollectOptions { recording, episodes: plan.demonstrations, workers: 2, progress: true };
    collect(server, &dir, &options)?;
    Ok(())
}

/// The training config of a network row (what `mact train` with the row's flags builds).
pub fn row_config(plan: &Plan, layout: &Layout, r: &Row, c: &Column, steps: u64) -> TrainConfig {
    let Actor::Net { t, k, depth, posemb, .. } = r.actor else { panic!("{} is not a network row", r.key) };
    let model = plan.preset.model(t, k, depth).with_temporal_embedding(posemb);
    TrainConfig::new(model, plan.preset.batch_size(), vec![layout.data(c)], 0)
        .with_max_steps(steps)
        .with_window_group(if t > 1 { MEMORY_WINDOW_GROUP } else { 1 })
}

fn train_row(
    plan: &Plan,
    layout: &Layout,
    r: &Row,
    c: &Column,
    steps: u64,
    device: &burn::prelude::Device,
) -> Result<(), Box<dyn std::error::Error>> {
    let dir = layout.run(&r.run_key().expect("network row"), c);
    let run = RunDir(dir.clone());
    if run.state().is_some_and(|s| s.step >= steps) {
        println!("  kept {} ({steps} steps done)", dir.display());
        return Ok(());
    }
    let options = TrainOptions { resume: true, progress: true, device: device.clone() };
    let summary = train(&dir, row_config(plan, layout, r, c, steps), &options)?;
    println!(
        "  {} steps, train L1 {:.4} -> {:.4}, validation L1 {}",
        summary.steps,
        summary.first_l1,
        summary.last_l1,
        summary.val_l1.map_or("-".into(), |v| format!("{v:.4}"))
    );
    Ok(())
}

fn row_spec(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> PolicySpec {
    match r.actor {
        Actor::Script => PolicySpec::Expert,
        Actor::Still => PolicySpec::StayStill,
        Actor::Net { te, .. } => PolicySpec::Run {
            dir: layout.run(&r.run_key().expect("network row"), c),
            execution: if te { Execution::TemporalEnsemble { alpha: plan.te_alpha } } else { Execution::FirstAction },
        },
    }
}

fn row_job(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> Result<Job, Box<dyn std::error::Error>> {
    let image_size = matches!(r.actor, Actor::Script | Actor::Still).then_some(plan.image_size);
    Ok(row_spec(plan, layout, r, c).job((c.task, c.tissue, false), image_size, plan.eval_episodes, plan.eval_seed)?)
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
    if let Ok(part) = crate::report::read_part(&dir)
        && part.job == job
        && part.missing.is_empty()
    {
        println!("  kept {} (same job, complete)", dir.display());
        return Ok(Report::new(part)?);
    }
    let spec = row_spec(plan, layout, r, c);
    let options = BatchOptions {
        workers_per_server: 1,
        client: ClientOptions { streaming: true, ..ClientOptions::default() },
        progress: true,
        pictures: 2,
        pictures_dir: Some(dir.join("pictures")),
    };
    let part = crate::batch::run(&job, Shard::WHOLE, servers, &|| spec.agent(device), &options, &|_| ())?;
    if !part.missing.is_empty() {
        return Err(format!("episodes {:?} found no server", part.missing).into());
    }
    let report = Report::new(part)?;
    report.write(&dir)?;
    Ok(report)
}

/// Table I in the paper's layout from the reports present (missing cells: "pending"), with
/// the aims checked, the training budgets, the commands, the machine and the wall time.
fn results_markdown(plan: &Plan, layout: &Layout, times: &Times) -> String {
    let columns: Vec<&Column> = plan.columns().collect();
    let report = |r: &Row, c: &Column| -> Option<Report> {
        let part = crate::report::read_part(&layout.eval(r, c)).ok()?;
        let job = row_job(plan, layout, r, c).ok()?;
        (part.job == job && part.missing.is_empty()).then(|| Report::new(part).ok()).flatten()
    };
    let mut out = format!(
        "# Table I in our simulator ({} preset{})\n\n\
         Scores (coverage minus penalty, 0-100) on {} held-out seeds ({}..{}), mean ± half the 95% \
         confidence interval; the paper's figure in brackets. Demonstrations: {} scripted-expert \
         episodes per setting (seeds 0..{}), {} px wrist images. Every network trained for the same \
         compute, {} minutes of 2 CPU cores, fixed as a step count from measured rates (below); \
         networks with memory train on groups of {MEMORY_WINDOW_GROUP} consecutive windows that share their frames, \
         ACT on independent windows. FA: first action of the newest chunk; TE: temporal ensemble, \
         alpha {}.\n\n",
        plan.preset.name(),
        if plan.quick { ", quick subset" } else { "" },
        plan.eval_episodes,
        plan.eval_seed,
        plan.eval_seed + plan.eval_episodes as u64 - 1,
        plan.demonstrations,
        plan.demonstrations - 1,
        plan.image_size,
        plan.budget_minutes,
        plan.te_alpha,
    );
    out += "| Methods | T | K | Depth | TE |";
    for c in &columns {
        out += &format!(" {} |", c.label);
    }
    out += "\n|---|---|---|---|---|";
    out += &"---|".repeat(columns.len());
    out += "\n";
    let mut scores: Vec<(&Row, Vec<Option<f64>>)> = Vec::new();
    for r in plan.rows() {
        let mark = |b: bool| if b { "✓" } else { "✗" };
        let (t, k, d, te) = match r.actor {
            Actor::Net { t, k, depth, te, .. } => (t.to_string(), k.to_string(), mark(depth), mark(te)),
            _ => ("-".into(), "-".into(), "-", "-"),
        };
        out += &format!("| {} | {t} | {k} | {d} | {te} |", r.method);
        let mut row_scores = Vec::new();
        for c in &columns {
            let i = COLUMNS.iter().position(|x| x.key == c.key).expect("known column");
            let paper = r.paper[i].map_or("-".into(), |p| format!("{p:.1}"));
            match report(r, c) {
                Some(rep) => {
                    out += &format!(" {:.1} ± {:.1} ({paper}) |", rep.summary.mean_score, rep.ci95.score.half_width());
                    row_scores.push(Some(rep.summary.mean_score));
                }
                None => {
                    out += &format!(" pending ({paper}) |");
                    row_scores.push(None);
                }
            }
        }
        out += "\n";
        scores.push((r, row_scores));
    }
    let cells = scores.iter().map(|(_, s)| s.len()).sum::<usize>();
    let done = scores.iter().flat_map(|(_, s)| s.iter()).filter(|v| v.is_some()).count();
    if done < cells {
        out += &format!(
            "\n**In progress: {done} of {cells} cells.** `mact reproduce` resumes where it stopped and \
             rewrites this file after every evaluation.\n"
        );
    }
    out += &aims(&columns, &scores);
    out += "\n## Training budgets\n\n| network | setting | steps | windows seen | train L1 (last) | validation L1 | training wall time |\n|---|---|---:|---:|---:|---:|---:|\n";
    for c in &columns {
        for r in plan.training_rows() {
            let key = r.run_key().expect("network row");
            let run = RunDir(layout.run(&key, c));
            let Actor::Net { t, k, depth, .. } = r.actor else { continue };
            let steps = budget_steps(plan.preset, plan.budget_minutes, t, k, depth);
            let done = run.state().map_or(0, |s| s.step);
            let (l1, val) = last_losses(&run);
            // The run's own clock: it counts every resumed session, also interrupted ones.
            let wall = run.state().map_or(0.0, |s| s.seconds);
            out += &format!(
                "| {key} | {} | {done} / {steps} | {} | {l1} | {val} | {:.1} min |\n",
                c.key,
                done * plan.preset.batch_size() as u64,
                wall / 60.0
            );
        }
    }
    out += &format!(
        "\n## How this was made\n\n```bash\n{}   # resumes; the stages it runs are, per setting:\n",
        plan.command()
    );
    if let Some(c) = columns.first() {
        out += &format!(
            "mact collect --task {} --tissue {} --episodes {} --out {}\n",
            c.task,
            c.tissue,
            plan.demonstrations,
            layout.data(c).display()
        );
        if let Some(r) = plan.rows().find(|r| matches!(r.actor, Actor::Net { t, .. } if t > 1)) {
            let Actor::Net { t, k, depth, .. } = r.actor else { unreachable!() };
            out += &format!(
                "mact train --preset {} --T {t} --K {k}{} --window-group {MEMORY_WINDOW_GROUP} --max-steps {} --data {} --out {}\n",
                plan.preset.name(),
                if depth { " --depth" } else { "" },
                budget_steps(plan.preset, plan.budget_minutes, t, k, depth),
                layout.data(c).display(),
                layout.run(&r.run_key().expect("network row"), c).display()
            );
            out += &format!(
                "mact eval --policy {} --task {} --tissue {} --episodes {} --seed {} --out {}   # TE rows add --temporal-ensemble {}\n",
                layout.run(&r.run_key().expect("network row"), c).display(),
                c.task,
                c.tissue,
                plan.eval_episodes,
                plan.eval_seed,
                layout.eval(r, c).display(),
                plan.te_alpha
            );
        }
    }
    out += "```\n\n";
    out += &format!(
        "Machine: {}, {} cores. Wall time of the finished stages: {:.1} min (collection {:.1}, training {:.1}, \
         evaluation {:.1}). Per-episode results, CSVs and pictures: `{}/eval/`.\n",
        cpu_model(),
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        times.total() / 60.0,
        stage_minutes(times, "collect"),
        stage_minutes(times, "train"),
        stage_minutes(times, "eval"),
        layout.0.display()
    );
    out
}

fn stage_minutes(times: &Times, prefix: &str) -> f64 {
    times.0.iter().filter(|(k, _)| k.starts_with(prefix)).map(|(_, v)| v).sum::<f64>() / 60.0
}

/// The paper's findings, checked on the cells present.
fn aims(columns: &[&Column], scores: &[(&Row, Vec<Option<f64>>)]) -> String {
    let cell = |key: &str, col: usize| scores.iter().find(|(r, _)| r.key == key).and_then(|(_, s)| s[col]);
    let best_mact = |col: usize| {
        scores
            .iter()
            .filter(|(r, _)| matches!(r.actor, Actor::Net { t, .. } if t > 1))
            .filter_map(|(r, s)| s[col].map(|v| (v, r.key)))
            .max_by(|a, b| a.0.total_cmp(&b.0))
    };
    let mut out = String::from("\n## The paper's findings, checked\n\n");
    for (i, c) in columns.iter().enumerate() {
        let planned = |k: &str| scores.iter().any(|(r, _)| r.key == k);
        let has_mact = scores.iter().any(|(r, _)| matches!(r.actor, Actor::Net { t, .. } if t > 1));
        let (Some(act), Some((mact, key))) = (cell("act_t1_k5", i), best_mact(i)) else {
            let why = if planned("act_t1_k5") && has_mact { "pending" } else { "needs ACT and MACT rows" };
            out += &format!("- {}: {why}.\n", c.label);
            continue;
        };
        // While MACT rows of this column are pending, the best one may still change.
        let pending =
            scores.iter().filter(|(r, s)| matches!(r.actor, Actor::Net { t, .. } if t > 1) && s[i].is_none()).count();
        let verdict = |met: bool| {
            let v = if met { "met" } else { "not met" };
            if pending == 0 { v.to_string() } else { format!("{v} so far ({pending} MACT rows pending)") }
        };
        let margin = mact - act;
        let aim = if c.task == "raster" { 15.0 } else { 0.0 };
        out += &format!(
            "- {}: best MACT ({key}) {mact:.1} vs ACT {act:.1}: {margin:+.1} points (aim: > {aim:.0}) - {}.\n",
            c.label,
            verdict(margin > aim)
        );
        if c.task == "contour"
            && let Some(script) = cell("script", i)
        {
            out += &format!(
                "- {}: best MACT {:.1} points below the expert (aim: within 10) - {}.\n",
                c.label,
                script - mact,
                verdict(script - mact <= 10.0)
            );
        }
    }
    out
}

fn last_losses(run: &RunDir) -> (String, String) {
    let text = std::fs::read_to_string(run.metrics()).unwrap_or_default();
    let last = |col: usize| {
        text.lines()
            .skip(1)
            .filter_map(|l| l.split(',').nth(col).and_then(|v| v.parse::<f64>().ok()))
            .last()
            .map_or("-".into(), |v| format!("{v:.4}"))
    };
    (last(3), last(5))
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_follow_the_measured_rates() {
        assert!((measured_rate(15, 5, false) - 13.0).abs() < 1e-9);
        assert!((measured_rate(15, 5, true) - 6.6).abs() < 1e-9);
        assert!((measured_rate(15, 30, true) - 5.9).abs() < 1e-9);
        let rates: Vec<f64> = (1..=40).map(|t| measured_rate(t, 5, false)).collect();
        assert!(rates.windows(2).all(|w| w[1] < w[0]), "longer memories cost more: {rates:?}");
        // 10 minutes: ACT 62 windows/s -> 37200 windows -> 2325 steps of 16.
        assert_eq!(budget_steps(Preset::Cpu, 10.0, 1, 5, false), 2325);
        assert_eq!(budget_steps(Preset::Cpu, 1e-6, 30, 30, true), 1, "at least one step");
    }

    #[test]
    fn every_evaluated_network_is_trained_once() {
        for quick in [false, true] {
            let plan = Plan::new(Preset::Cpu, quick);
            let trained: Vec<String> = plan.training_rows().iter().filter_map(|r| r.run_key()).collect();
            let mut unique = trained.clone();
            unique.sort();
            unique.dedup();
            assert_eq!(trained.len(), unique.len(), "trained twice: {trained:?}");
            for r in plan.rows() {
                if let Some(key) = r.run_key() {
                    assert!(trained.contains(&key), "{} evaluates {key}, which nothing trains", r.key);
                }
            }
        }
        // T = 15, K = 30 has only its TE row: that row trains the network.
        let full = Plan::new(Preset::Cpu, false);
        assert!(full.training_rows().iter().any(|r| r.key == "mact_t15_k30_depth_te"));
        assert!(!full.training_rows().iter().any(|r| r.key == "mact_t15_k5_depth_te"));
    }

    #[test]
    fn a_selected_part_runs_its_rows_and_names_itself() {
        let mut plan = Plan::new(Preset::Cpu, false);
        assert_eq!(plan.command(), "mact reproduce --preset cpu");
        assert!(plan.is_whole() && !Plan::new(Preset::Cpu, true).is_whole());
        for preset in [Preset::Cpu, Preset::Paper] {
            assert_eq!(
                <Preset as clap::ValueEnum>::from_str(preset.name(), false),
                Ok(preset),
                "`--preset` spells it so"
            );
        }
        let strings = |keys: &[&str]| keys.iter().map(|k| k.to_string()).collect::<Vec<_>>();
        plan.select(&strings(&["still", "mact_t15_k5_depth_te"]), &strings(&["raster_5"])).unwrap();
        // Table order, whatever the order given; the TE row alone trains its network.
        assert_eq!(plan.rows().map(|r| r.key).collect::<Vec<_>>(), ["mact_t15_k5_depth_te", "still"]);
        assert_eq!(plan.training_rows().iter().map(|r| r.key).collect::<Vec<_>>(), ["mact_t15_k5_depth_te"]);
        assert_eq!(plan.run_order().iter().map(|c| c.key).collect::<Vec<_>>(), ["raster_5"]);
        assert_eq!(plan.command(), "mact reproduce --preset cpu --rows mact_t15_k5_depth_te,still --columns raster_5");
        assert!(!plan.is_whole());
        let error = plan.select(&strings(&["act"]), &[]).unwrap_err();
        assert!(error.contains("`--rows`") && error.contains("\"act\"") && error.contains("act_t1_k5"), "{error}");
        let error = plan.select(&[], &strings(&["raster_2"])).unwrap_err();
        assert!(error.contains("`--columns`") && error.contains("contour_1"), "{error}");
        assert_eq!(plan.columns, ["raster_5"], "a refused selection changes nothing");
    }
}
