//! `docs/RESULTS.md`: Table I as the reports on disk make it, with the paper's findings checked,
//! the training budgets, the commands and the machine.

use super::archive::cell_part;
use super::layout::rollout_every;
use super::layout::{Layout, Times, archived_run, cpu_model, dagger_state, row_config};
use super::plan::{Averaging, Plan, equal_steps_folder};
use super::table::{Actor, COLUMNS, Column, RECIPE_EMA_DECAY, Row};
use crate::eval::report::Report;
use crate::run::{RunDir, Weights, metrics};
use std::path::Path;

/// The hand-written reading of the table, a file of the archive folder.
pub const NOTES: &str = "notes.md";

/// Table I in the paper's layout from the reports present (missing cells: "pending"), with
/// the aims checked, the training budgets, the commands, the machine and the wall time; its
/// links relative to `folder`, where the table is written.
pub fn results_markdown(plan: &Plan, layout: &Layout, times: &Times, folder: &Path) -> String {
    let columns: Vec<&Column> = plan.columns().collect();
    let archive = plan.archive.clone().map(Layout);
    let budget = if plan.equal_steps {
        format!(
            "Every network trained for the same number of optimizer steps, {} (ACT's share of {} minutes \
             of 2 CPU cores), whatever that costs it",
            plan.act_steps(),
            plan.budget_minutes
        )
    } else {
        let rates: Vec<String> = plan.rates.by_history.iter().map(|(t, r)| format!("T = {t} {r:.1}")).collect();
        format!(
            "Every network trained for the same compute, {} minutes of 2 CPU cores, fixed as a step count \
             from the training rates measured {} ({} windows/s; steps per network below)",
            plan.budget_minutes,
            plan.rates.measured,
            rates.join(", ")
        )
    };
    let mut out = format!(
        "# Table I in our simulator ({} preset{}{})\n\n\
         Scores (coverage minus penalty, 0-100) on {} held-out seeds ({}..{}), mean ± half the 95% \
         confidence interval over the episodes; for a row trained with several seeds, the mean over \
         their networks (each on the same held-out seeds), the interval over all their episodes and, \
         beside it, the range of the seeds' own means (the spread a difference between rows must \
         exceed). In square brackets the held-out episodes that end with under half the region \
         covered (a mean over the seeds), then in parentheses the paper's figure. Demonstrations: {} \
         scripted-expert episodes per setting (seeds 0..{}{}), {} px wrist images. {budget}; \
         every network trains on independent random windows, one augmentation per window{}, and is \
         rolled out on {} validation seeds (700 on) {} times over its training, {}. TE ✗: ACT's chunk execution (a chunk every K steps, executed whole); TE ✓: the \
         temporal ensemble, alpha {}.\n\n",
        plan.preset.name(),
        if plan.quick { ", quick subset" } else { "" },
        if plan.equal_steps { ", equal optimizer steps" } else { "" },
        plan.eval_episodes,
        plan.eval_seed,
        plan.eval_seed + plan.eval_episodes as u64 - 1,
        plan.demonstrations,
        plan.demonstrations - 1,
        if plan.rows().any(|r| r.demos().is_some()) {
            let n = super::table::RECIPE_DEMOS;
            format!("; the recipe's rows: {n} of their own, seeds 0..{}", n - 1)
        } else {
            String::new()
        },
        plan.image_size,
        if plan.trim_idle {
            " and on no frame of an episode's idle tail (the expert staying put after its plan)"
        } else {
            " and on every frame, idle tails included (`--keep-idle`)"
        },
        plan.rollout_episodes,
        plan.rollout_checks,
        match plan.averaging {
            Averaging::Every(decay) if decay > 0.0 => format!(
                "keeping a moving average of its weights (decay {decay}), validated; the average's last weights \
                 evaluated (its validation scores rise to the end of the budget)"
            ),
            Averaging::ByRow if plan.rows().any(|r| plan.recipe(&r.actor).averaged()) => format!(
                "the best-scoring weights evaluated; the recipe's rows keep a moving average of their weights \
                 (decay {RECIPE_EMA_DECAY}), validated, and the average's last weights are evaluated (its \
                 validation scores rise to the end of the budget)"
            ),
            _ => "the best-scoring weights evaluated".to_string(),
        },
        plan.te_alpha,
    );
    let (table, scores) = score_table(plan, layout, &columns);
    out += &table;
    if !plan.equal_steps {
        out += &aims(&columns, &scores); // the equal-steps table's own checks are in its section
    }
    if !plan.equal_steps && !plan.quick {
        out += &memory_aims(&columns, &scores, plan.eval_episodes); // the 10-minute table's aims
    }
    out += &dagger_section(plan, layout, &columns, folder);
    if !plan.quick && !plan.equal_steps {
        out += &equal_steps_section(plan, layout, &columns, &scores);
    }
    out += "\n## Training budgets\n\n";
    out += &budgets_table(plan, layout, &columns);
    // The reading of the tables, after them all, is written by hand beside the archive it reads.
    if let Some(path) = archive.as_ref().map(|a| a.0.join(NOTES))
        && let Ok(text) = std::fs::read_to_string(&path)
    {
        out += &format!("\n## What the tables say (by hand, in `{}`)\n\n{}\n", path.display(), text.trim_end());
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
            layout.data(c, None).display()
        );
        if let Some(r) = plan.rows().find(|r| matches!(r.actor, Actor::Net { t, .. } if t > 1)) {
            let Actor::Net { t, k, depth, stride, untracked, .. } = r.actor else { unreachable!() };
            let steps = plan.steps(&r.actor);
            let config = row_config(plan, layout, r, c, steps);
            let also: String = config.rollout_also.iter().map(|m| format!(" --val-also {m}")).collect();
            let memory = format!(
                "{}{}{}",
                if stride > 1 { format!(" --frame-stride {stride}") } else { String::new() },
                if untracked { " --no-memory-grad" } else { "" },
                if r.seed > 0 { format!(" --train-seed {}", r.seed) } else { String::new() }
            );
            let averaged = plan.recipe(&r.actor).averaged();
            let memory = if averaged { format!("{memory} --ema-decay {}", config.ema_decay) } else { memory };
            let weights = if averaged { " --weights last" } else { "" };
            out += &format!(
                "mact train --preset {} --T {t} --K {k}{}{memory} --max-steps {steps} --val-every {} --val-episodes {} --execution {}{} --ensemble-decay {} --data {} --out {}\n",
                plan.preset.name(),
                if depth { " --depth" } else { "" },
                rollout_every(steps, plan.rollout_checks),
                plan.rollout_episodes,
                config.rollout_execution,
                also,
                plan.te_alpha,
                layout.data(c, r.demos()).display(),
                layout.run(&r.run_key().expect("network row"), c).display()
            );
            out += &format!(
                "mact eval --policy {}{weights} --task {} --tissue {} --episodes {} --seed {} --execution chunk --out {}   # TE rows: --execution ensemble --ensemble-decay {}\n",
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
         DAgger {:.1}, evaluation {:.1}; training and DAgger by each run's own clock, resumed parts included; \
         collection and evaluation by every time they ran, a stage redone on a fresh machine counted again). \
         Per-episode results, CSVs and pictures: `{}/eval/`.\n",
        if times.machines.is_empty() {
            cpu_model()
        } else {
            times.machines.iter().cloned().collect::<Vec<_>>().join(" and ")
        },
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        times.total() / 60.0,
        times.minutes("collect"),
        times.minutes("train"),
        times.minutes("dagger"),
        times.minutes("eval"),
        layout.0.display()
    );
    out
}

/// A row's cells by column (None: pending).
type Scores<'p> = (&'p Row, Vec<Option<Cell>>);

/// A row's cell over the seeds reported so far.
#[derive(Clone, Copy, Debug)]
struct Cell {
    /// Mean score.
    mean: f64,
    /// Held-out episodes under half covered (a mean over the seeds).
    low: f64,
    /// Seeds reported, of how many the row trains.
    seeds: (usize, usize),
    /// The lowest and highest seed's mean score.
    range: (f64, f64),
}

/// A cell's report: the working folder's when it is this job's (the weights' fingerprint
/// checked), else the archive's (see `archive::archived_part`).
fn cell_report(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> Option<Report> {
    Report::new(cell_part(plan, layout, r, c)?).ok()
}

/// A network's run (`key`, of a row with `actor`): the working folder's, else the archive's
/// small files when they are of a network trained on the recipe the plan gives that row.
fn run_of(plan: &Plan, layout: &Layout, key: &str, actor: &Actor, c: &Column) -> RunDir {
    let here = RunDir(layout.run(key, c));
    if here.state().is_some() {
        return here;
    }
    archived_run(plan, key, actor, c).unwrap_or(here)
}

/// The rows the table shows, each with its selected seeds (itself first): one line per family.
fn families(plan: &Plan) -> Vec<(&'static Row, Vec<&'static Row>)> {
    let mut out: Vec<(&'static Row, Vec<&'static Row>)> = Vec::new();
    for r in plan.rows() {
        match out.iter_mut().find(|(shown, _)| shown.key == r.family()) {
            Some((_, seeds)) => seeds.push(r),
            None => {
                let shown = super::table::row(r.family());
                out.push((shown, vec![r]));
            }
        }
    }
    out
}

/// One cell of a family over its seeds' reports (None: no seed reported), and its text
/// "mean ± half-interval (seed range) [episodes under half covered]".
fn family_cell(reports: &[Report], seeds: usize) -> (Option<Cell>, String) {
    if reports.is_empty() {
        return (None, "pending".into());
    }
    let scores: Vec<f64> = reports.iter().flat_map(|r| r.part.episodes.iter().map(|e| e.score)).collect();
    let all = crate::eval::report::Estimate::mean_of(&scores);
    let low = |r: &Report| r.part.episodes.iter().filter(|e| e.coverage < 50.0).count() as f64;
    let n = reports.len();
    let low = reports.iter().map(low).sum::<f64>() / n as f64;
    let means: Vec<f64> = reports.iter().map(|r| r.ci95.score.mean).collect();
    let range = means.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &m| (a.min(m), b.max(m)));
    let spread = match (n, seeds) {
        (1, 1) => String::new(),
        (1, _) => format!(" (1 of {seeds} seeds)"),
        _ if n == seeds => format!(" ({:.1} to {:.1}, {n} seeds)", range.0, range.1),
        _ => format!(" ({:.1} to {:.1}, {n} of {seeds} seeds)", range.0, range.1),
    };
    let low_text = if n == 1 { format!("{low:.0}") } else { format!("{low:.1}") };
    let cell = Cell { mean: all.mean, low, seeds: (n, seeds), range };
    (Some(cell), format!("{:.1} ± {:.1}{spread} [{low_text}]", all.mean, all.half_width()))
}

/// The score table of the plan's rows but the DAgger ones, one line per row over its seeds
/// (missing cells: "pending", and a line counting them), and the scores by row.
fn score_table<'p>(plan: &'p Plan, layout: &Layout, columns: &[&Column]) -> (String, Vec<Scores<'p>>) {
    let mut out = String::from("| Methods | T | K | Depth | TE |");
    for c in columns {
        out += &format!(" {} |", c.label);
    }
    out += "\n|---|---|---|---|---|";
    out += &"---|".repeat(columns.len());
    out += "\n";
    let mut scores: Vec<Scores> = Vec::new();
    let (mut cells, mut done) = (0, 0);
    for (r, seeds) in families(plan).into_iter().filter(|(r, _)| !matches!(r.actor, Actor::Dagger { .. })) {
        let mark = |b: bool| if b { "✓" } else { "✗" };
        let (t, k, d, te) = match r.actor {
            Actor::Net { t, k, depth, te, stride, .. } => {
                let t = if stride > 1 { format!("{t} (every {stride})") } else { t.to_string() };
                (t, k.to_string(), mark(depth), mark(te))
            }
            _ => ("-".into(), "-".into(), "-", "-"),
        };
        out += &format!("| {} | {t} | {k} | {d} | {te} |", r.method);
        let mut row_scores = Vec::new();
        for c in columns {
            let i = COLUMNS.iter().position(|x| x.key == c.key).expect("known column");
            let paper = r.paper[i].map_or("-".into(), |p| format!("{p:.1}"));
            let reports: Vec<Report> = seeds.iter().filter_map(|s| cell_report(plan, layout, s, c)).collect();
            (cells, done) = (cells + seeds.len(), done + reports.len());
            let (score, text) = family_cell(&reports, seeds.len());
            out += &format!(" {text} ({paper}) |");
            row_scores.push(score);
        }
        out += "\n";
        scores.push((r, row_scores));
    }
    if done < cells {
        out += &format!(
            "\n**In progress: {done} of {cells} cells (one per seed).** `{}` resumes where it stopped and \
             rewrites its table after every evaluation.\n",
            plan.command()
        );
    }
    (out, scores)
}

/// The training budget table: per network and setting, steps done of the budget, windows, the
/// last losses, the weights evaluated and the wall time.
fn budgets_table(plan: &Plan, layout: &Layout, columns: &[&Column]) -> String {
    let mut out = String::from(
        "| network | setting | steps | windows seen | train L1 (last) | validation L1 | weights evaluated (validation rollouts) | training wall time |\n|---|---|---:|---:|---:|---:|---|---:|\n",
    );
    for c in columns {
        for r in plan.training_rows() {
            let key = r.run_key().expect("network row");
            let run = run_of(plan, layout, &key, &r.actor, c);
            let Actor::Net { .. } = r.actor else { continue };
            let steps = plan.steps(&r.actor);
            let Some(state) = run.state() else {
                out += &format!("| {key} | {} | 0 / {steps} | 0 | - | - | not trained yet | - |\n", c.key);
                continue;
            };
            let (l1, val) = last_losses(&run);
            // Each execution's best, as the rows scored in it take them.
            let weights = run
                .best_records()
                .iter()
                .map(|b| format!("best {}: step {}, score {:.1} on {} seeds", b.execution, b.step, b.score, b.episodes))
                .collect::<Vec<_>>()
                .join("; ");
            let weights = match (plan.recipe(&r.actor).weights(), weights.is_empty()) {
                (_, true) => "last".to_string(),
                (Weights::Last, false) => format!("last, the moving average (validation: {weights})"),
                (Weights::Best, false) => weights,
            };
            // The run's own clock: it counts every resumed session, also interrupted ones.
            out += &format!(
                "| {key} | {} | {} / {steps} | {} | {l1} | {val} | {weights} | {:.1} min |\n",
                c.key,
                state.step,
                state.step * plan.preset.batch_size() as u64,
                state.seconds / 60.0
            );
        }
    }
    out
}

/// The equal-steps table beside this one (its working folder `layout`'s sibling, as
/// `--equal-steps` names it by default, then its archive): the networks at ACT's step count,
/// with memory's effect checked apart from its cost. `scores` are this table's (ACT's cells are
/// the same in both).
fn equal_steps_section(plan: &Plan, layout: &Layout, columns: &[&Column], scores: &[Scores]) -> String {
    let twin = plan.equal_steps_twin();
    let layout = Layout(equal_steps_folder(&layout.0));
    let steps = twin.act_steps();
    let mut out = format!(
        "\n## At equal optimizer steps\n\nThe networks above trained again, each for ACT's {steps} steps \
         whatever that costs it (a T = 15 network {:.1} times ACT's compute per step), on the same \
         demonstrations, validation and held-out seeds. ACT (K = 5), the expert and the still policy are \
         the table's above. `{}` runs it.\n\n",
        plan.rates.rate(1, 5, false, false) / plan.rates.rate(15, 5, false, false),
        twin.command()
    );
    let (table, twin_scores) = score_table(&twin, &layout, columns);
    out += &table;
    let cell =
        |key: &str, col: usize| twin_scores.iter().chain(scores).find(|(r, _)| r.key == key).and_then(|(_, s)| s[col]);
    let cell = |key: &str, col: usize| cell(key, col).map(|c| c.mean);
    out += "\n";
    for (i, c) in columns.iter().enumerate() {
        let compare = |a: &str, b: &str, what: &str| match (cell(a, i), cell(b, i)) {
            (Some(x), Some(y)) => format!("- {}: {what} {:+.1} points ({x:.1} vs {y:.1}).\n", c.label, x - y),
            _ => format!("- {}: {what}: pending.\n", c.label),
        };
        out += &compare("mact_t5_k5", "act_t1_k5", "MACT T = 5 over ACT (chunk execution)");
        out += &compare("mact_t15_k5", "mact_t5_k5", "MACT T = 15 over T = 5");
    }
    out += "\nBudgets of the equal-steps networks:\n\n";
    out += &budgets_table(&twin, &layout, columns);
    out
}

/// Interactive imitation: the DAgger rows' cells, each run's rounds and compute, and the aims
/// (within 10 of the expert; MACT + DAgger above its control), when DAgger rows are selected.
fn dagger_section(plan: &Plan, layout: &Layout, columns: &[&Column], folder: &Path) -> String {
    let report = |r: &Row, c: &Column| cell_report(plan, layout, r, c);
    let archive = plan.archive.clone().map(Layout);
    let archive = archive.as_ref();
    let rows: Vec<&Row> = plan.rows().filter(|r| matches!(r.actor, Actor::Dagger { .. })).collect();
    if rows.is_empty() {
        return String::new();
    }
    let mut out = format!(
        "\n## Interactive imitation (DAgger)\n\n\
         `mact dagger` from the network of the row named (its best weights): {} rounds, each rolling the \
         current policy out on {} fresh training seeds (5000 on) with the expert acting instead at each step \
         with probability beta ({}, times {} every round), labelling every visited state with the expert's \
         K-step chunk, and retraining warm-started on the demonstrations plus every label that moves the tip (a \
         label keeping it still, where the expert has finished, is not trained on: each run's below) \
         for a third of the network's budget in steps, at a share of the network's learning rate ({} by default; each \
         run's below). The control does the same with beta = 1 (every step the expert's: \
         as many scripted labels, the same steps). Same {} held-out seeds as Table I; the network of the \
         round that scored best on {} validation seeds (700 on; DAgger's choice; marked * below).\n\n| Methods | TE |",
        plan.dagger_rounds,
        plan.dagger_episodes,
        crate::dagger::DEFAULT_BETA,
        crate::dagger::DEFAULT_BETA_DECAY,
        crate::dagger::DEFAULT_LR_SCALE,
        plan.eval_episodes,
        plan.dagger_val_episodes
    );
    for c in columns {
        out += &format!(" {} |", c.label);
    }
    out += &format!("\n|---|---|{}\n", "---|".repeat(columns.len()));
    let mut cells: Vec<(&Row, Vec<Option<f64>>)> = Vec::new();
    for r in &rows {
        let Actor::Dagger { te, .. } = r.actor else { continue };
        out += &format!("| {} | {} |", r.method, if te { "✓" } else { "✗" });
        let mut scores = Vec::new();
        for c in columns {
            match report(r, c) {
                Some(rep) => {
                    out += &format!(" {:.1} ± {:.1} |", rep.summary.mean_score, rep.ci95.score.half_width());
                    scores.push(Some(rep.summary.mean_score));
                }
                None => {
                    out += " pending |";
                    scores.push(None);
                }
            }
        }
        out += "\n";
        cells.push((r, scores));
    }
    out += "\n| DAgger run | setting | validation score by round, chunk execution; with the temporal ensemble after TE (plot) | labelled frames | still labels (skipped; trained: a run from before that rule) | optimizer steps (network + rounds) | retraining learning rate | compute, min of 2 cores (network + rollouts + retraining + validation; TE rows with their own validation) |\n|---|---|---|---:|---|---:|---:|---:|\n";
    for r in plan.dagger_rows() {
        let key = r.dagger_key().expect("a DAgger row");
        for c in columns {
            let here = crate::dagger::DaggerDir(layout.dagger(&key, c));
            let state = dagger_state(plan, layout, r, c);
            let Some(state) = state.filter(|s| !s.rounds.is_empty()) else { continue };
            let base_run = run_of(plan, layout, &r.base_key().expect("a DAgger row"), &r.actor, c);
            let base = base_run.state().unwrap_or_default();
            let base_lr = base_run.load_config().map_or("?".into(), |config| format!("{:e}", config.lr));
            let marked = |score: f64, round: usize, best: Option<usize>| {
                format!("{score:.1}{}", if Some(round) == best { "*" } else { "" })
            };
            let (best, best_te) = (state.best_round(), state.best_round_ensemble());
            let mut by_round =
                state.rounds.iter().map(|x| marked(x.val_score, x.round, best)).collect::<Vec<_>>().join(", ");
            let te: Option<Vec<String>> =
                state.rounds.iter().map(|x| Some(marked(x.val_score_ensemble?, x.round, best_te))).collect();
            if let Some(te) = te {
                by_round += &format!("; TE {}", te.join(", "));
            }
            let last = state.rounds.last().expect("a round");
            let seconds: f64 =
                state.rounds.iter().map(|x| x.rollout_seconds + x.train_seconds + x.validation_seconds).sum();
            // A TE row's compute: the same rounds, judged by the ensemble's validation instead.
            let te_seconds: Option<f64> = state
                .rounds
                .iter()
                .map(|x| Some(x.rollout_seconds + x.train_seconds + x.validation_seconds_ensemble?))
                .sum();
            let te_compute = te_seconds.map_or(String::new(), |s| format!(" (TE: {:.1})", (base.seconds + s) / 60.0));
            // The plot as the archive keeps it, linked from the table's folder.
            let plot = archive.map_or(here.plot(), |a| crate::dagger::DaggerDir(a.dagger(&key, c)).plot());
            let plot = plot.strip_prefix(folder).map_or(plot.clone(), |p| p.to_path_buf());
            out += &format!(
                "| {key} | {} | {} ([rounds.png]({})) | {} | {} | {} + {} | {} x {} | {:.1} + {:.1} = {:.1}{te_compute} |\n",
                c.key,
                by_round,
                plot.display(),
                last.labelled_frames,
                if state.plan.skip_still_labels { "skipped" } else { "trained" },
                base.step,
                last.train_steps,
                state.plan.lr_scale,
                base_lr,
                base.seconds / 60.0,
                seconds / 60.0,
                (base.seconds + seconds) / 60.0
            );
        }
    }
    let script = |col: &Column| plan.rows().find(|r| r.actor == Actor::Script).and_then(|r| report(r, col));
    out += "\n";
    for (i, c) in columns.iter().enumerate() {
        let best = cells
            .iter()
            .filter(|(r, _)| matches!(r.actor, Actor::Dagger { control: false, .. }))
            .filter_map(|(r, s)| Some((r.key, s[i]?)))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        if let (Some((key, score)), Some(expert)) = (best, script(c)) {
            let gap = expert.summary.mean_score - score;
            let met = if gap <= 10.0 { "met" } else { "not met" };
            out += &format!(
                "- {}: best DAgger row ({key}) {score:.1}, {gap:.1} points below the expert (aim: within 10) - {met}.\n",
                c.label
            );
        }
        // Like with like: each control row against the DAgger row of its network and execution.
        for (control_row, control_scores) in &cells {
            let Actor::Dagger { base, te, control: true } = control_row.actor else { continue };
            let dagger = cells.iter().find(|(r, _)| r.actor == Actor::Dagger { base, te, control: false });
            if let (Some(d), Some(control)) = (dagger.and_then(|(_, s)| s[i]), control_scores[i]) {
                let met = if d > control { "met" } else { "not met" };
                out += &format!(
                    "- {}: MACT + DAgger {d:.1} vs its control {control:.1} ({}): {:+.1} points (aim: > 0) - {met}.\n",
                    c.label,
                    if te { "TE" } else { "chunk" },
                    d - control
                );
            }
        }
    }
    out
}

/// The paper's findings, checked on the cells present.
fn aims(columns: &[&Column], scores: &[Scores]) -> String {
    let cell =
        |key: &str, col: usize| scores.iter().find(|(r, _)| r.key == key).and_then(|(_, s)| s[col]).map(|c| c.mean);
    let best_mact = |col: usize| {
        scores
            .iter()
            .filter(|(r, _)| matches!(r.actor, Actor::Net { t, .. } if t > 1))
            .filter_map(|(r, s)| s[col].map(|v| (v.mean, r.key)))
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

/// What memory must earn at equal compute (the 10-minute table), checked on the cells present:
/// per column the best learned row against its aim (96 / 90 / 80 on contour/1, raster/1,
/// raster/5) with its episodes left under half covered (raster/5: at most 5 in 50), and the
/// recipe's long memory (span 17) against its T = 5 (at least 5 points ahead on raster), in
/// chunk execution and with TE, each over its seeds.
fn memory_aims(columns: &[&Column], scores: &[Scores], episodes: usize) -> String {
    let mut out = String::from("\n## What memory must earn at equal compute, checked\n\n");
    let seeds = |c: &Cell| {
        if c.seeds.1 == 1 {
            "1 seed".to_string()
        } else {
            format!("{} of {} seeds, {:.1} to {:.1}", c.seeds.0, c.seeds.1, c.range.0, c.range.1)
        }
    };
    let verdict = |met: bool, c: &Cell| {
        let v = if met { "met" } else { "not met" };
        if c.seeds.0 == c.seeds.1 { v.to_string() } else { format!("{v} so far") }
    };
    for (i, c) in columns.iter().enumerate() {
        let learned = scores.iter().filter(|(r, _)| matches!(r.actor, Actor::Net { .. }));
        let best = learned.filter_map(|(r, s)| Some((r, s[i]?))).max_by(|a, b| a.1.mean.total_cmp(&b.1.mean));
        let aim = match c.key {
            "contour_1" => 96.0,
            "raster_1" => 90.0,
            _ => 80.0,
        };
        match best {
            Some((r, b)) => {
                let most_low = 5.0 * episodes as f64 / 50.0;
                let low_aim = if c.key == "raster_5" {
                    format!(" and at most {most_low} under half covered")
                } else {
                    String::new()
                };
                let met = b.mean >= aim && (c.key != "raster_5" || b.low <= most_low);
                out += &format!(
                    "- {}: best learned row ({}) {:.1} ({}), {:.1} of {episodes} episodes under half covered (aim: >= {aim:.0}{low_aim}) - {}.\n",
                    c.label,
                    r.key,
                    b.mean,
                    seeds(&b),
                    b.low,
                    verdict(met, &b)
                );
            }
            None => out += &format!("- {}: best learned row: pending.\n", c.label),
        }
        let cell = |key: &str| scores.iter().find(|(r, _)| r.key == key).and_then(|(_, s)| s[i]);
        // The recipe's span-17 memory against its span-5 twin, each execution against its own.
        let twins = [
            ("mact_t5_k5_s4_u_d400", "mact_t5_k5_u_d400", ""),
            ("mact_t5_k5_s4_u_d400_te", "mact_t5_k5_u_d400_te", " (+ TE)"),
        ];
        for (long, short, execution) in twins.into_iter().filter(|_| c.task == "raster") {
            let (Some(long), Some(short)) = (cell(long), cell(short)) else { continue };
            let margin = long.mean - short.mean;
            // Where T = 5 is within 5 points of the expert, the aim asks more than the expert does.
            let ceiling = match cell("script") {
                Some(expert) if short.mean + 5.0 > expert.mean => {
                    format!("; T = 5 + 5 is above the expert's {:.1}", expert.mean)
                }
                _ => String::new(),
            };
            out += &format!(
                "- {}: the recipe's span-17 memory{execution} {:.1} ({}) vs its T = 5 {:.1} ({}): {margin:+.1} points (aim: >= +5{ceiling}) - {}.\n",
                c.label,
                long.mean,
                seeds(&long),
                short.mean,
                seeds(&short),
                if long.seeds.0 == long.seeds.1 && short.seeds.0 == short.seeds.1 {
                    verdict(margin >= 5.0, &long)
                } else {
                    verdict(margin >= 5.0, &Cell { seeds: (0, 1), ..long })
                }
            );
        }
    }
    out
}

/// The last training L1 and validation L1 of a run's `metrics.csv` ("-" where none).
fn last_losses(run: &RunDir) -> (String, String) {
    let rows = metrics::read(&run.metrics()).unwrap_or_default();
    let show = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.4}"));
    (show(rows.last().map(|r| r.train_l1)), show(rows.iter().rev().find_map(|r| r.val_l1)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reproduce::table::{COLUMNS, row};

    /// Each execution of the span-17 recipe is checked against its span-5 twin's, and an aim
    /// above the expert is said to be.
    #[test]
    fn the_long_memory_is_checked_against_its_twin_in_each_execution() {
        let cell = |mean: f64, seeds: usize| Cell { mean, low: 0.0, seeds: (seeds, 3), range: (mean, mean) };
        let raster_1 = COLUMNS.iter().find(|c| c.key == "raster_1").expect("raster/1");
        let raster_5 = COLUMNS.iter().find(|c| c.key == "raster_5").expect("raster/5");
        let scores: Vec<Scores> = [
            ("script", [99.2, 99.1]),
            ("mact_t5_k5_s4_u_d400", [96.7, 88.0]),
            ("mact_t5_k5_u_d400", [97.0, 82.0]),
            ("mact_t5_k5_s4_u_d400_te", [97.3, 86.1]),
            ("mact_t5_k5_u_d400_te", [97.1, 85.0]),
        ]
        .into_iter()
        .map(|(key, means)| (row(key), means.iter().map(|&m| Some(cell(m, 3))).collect()))
        .collect();
        let text = memory_aims(&[raster_1, raster_5], &scores, 50);
        let lines: Vec<&str> = text.lines().filter(|l| l.contains("span-17 memory")).collect();
        assert_eq!(lines.len(), 4, "{text}");
        assert!(lines[0].contains("-0.3 points") && lines[0].contains("above the expert's 99.2"), "{}", lines[0]);
        assert!(lines[1].starts_with("- Raster, 1 tissue: the recipe's span-17 memory (+ TE) 97.3"), "{}", lines[1]);
        assert!(lines[2].contains("+6.0 points") && lines[2].ends_with("- met."), "{}", lines[2]);
        assert!(!lines[2].contains("expert"), "82 + 5 is under the expert's 99.1: {}", lines[2]);
        assert!(lines[3].contains("+1.1 points") && lines[3].ends_with("- not met."), "{}", lines[3]);
    }
}
