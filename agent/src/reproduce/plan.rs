//! What a reproduction runs: the selected rows and columns, episodes, and each network's
//! training budget, a step count fixed from the training rates measured on this machine
//! ([`Rates`]), so that a rerun anywhere trains the same rows the same way.

use super::table::{Actor, COLUMNS, Column, RECIPE_EMA_DECAY, ROWS, Row};
use crate::eval::part::Shard;
use crate::learn::config::{Preset, TrainConfig};
use std::path::PathBuf;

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
    /// [`Rates`]).
    pub budget_minutes: f64,
    /// Temporal-ensemble alpha of the TE rows (and of the validation rollouts).
    pub te_alpha: f64,
    /// Validation rollout checks per network over its training (the last at its end); the
    /// best-scoring weights are the ones evaluated.
    pub rollout_checks: u64,
    /// Validation episodes per check.
    pub rollout_episodes: usize,
    /// Wrist image side of the recordings.
    pub image_size: u32,
    /// Where each finished cell's small files are kept (see [`super::archive`]); None: nowhere.
    pub archive: Option<PathBuf>,
    /// DAgger rows: rounds.
    pub dagger_rounds: usize,
    /// DAgger rows: labelled episodes per round.
    pub dagger_episodes: usize,
    /// DAgger rows: validation episodes after each round (which choose the row's round).
    pub dagger_val_episodes: usize,
    /// The equal-steps table (`--equal-steps`): every network trains ACT's step count rather
    /// than its own share of the compute, so memory's effect shows apart from its cost.
    pub equal_steps: bool,
    /// The training rates the equal-compute budgets come from.
    pub rates: Rates,
    /// The part of the plan's cells this process runs (`--shard I/N`; the whole plan by
    /// default): see [`Plan::in_shard`].
    pub shard: Shard,
    /// No frame of an episode's idle tail is trained on (the default; `--keep-idle`: every
    /// frame, the recipe of the superseded tables in `docs/results/untrimmed/`).
    pub trim_idle: bool,
    /// Which networks keep a moving average of their weights (`--ema-decay`).
    pub averaging: Averaging,
}

/// Which networks of a plan keep a moving average of their weights.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub enum Averaging {
    /// The rows that ask for one (the kept recipe's, [`RECIPE_EMA_DECAY`]); the paper's rows
    /// train without.
    ByRow,
    /// Every network, with this decay (`--ema-decay D`; 0: none).
    Every(f64),
}

/// The training switches of one network beyond its model and data: the plan's, as its row
/// takes them ([`Plan::recipe`]). Listed once ([`Recipe::switches`]), so the refusal of a kept
/// run of another recipe cannot miss one.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Recipe {
    /// The moving average's decay (0: none).
    pub ema_decay: f64,
    /// No frame of an episode's idle tail is trained on (the default; `--keep-idle`: every
    /// frame, the recipe of the superseded tables in `docs/results/untrimmed/`).
    pub trim_idle: bool,
}

impl Recipe {
    /// The recipe a training config runs with.
    pub fn of(config: &TrainConfig) -> Recipe {
        Recipe { ema_decay: config.ema_decay, trim_idle: config.trim_idle }
    }

    /// Whether the networks keep a moving average of their weights.
    pub fn averaged(&self) -> bool {
        self.ema_decay > 0.0
    }

    /// The weights of a network that its rows evaluate: the best by validation rollouts, or,
    /// under a moving average, the last. The average's validation scores rise to the end of the
    /// budget, so a choice among them on 10 seeds adds only noise.
    pub fn weights(&self) -> crate::run::Weights {
        if self.averaged() { crate::run::Weights::Last } else { crate::run::Weights::Best }
    }

    /// `config` with this recipe's switches.
    pub fn apply(&self, config: TrainConfig) -> TrainConfig {
        config.with_ema_decay(self.ema_decay).with_trim_idle(self.trim_idle)
    }

    /// Each switch: its name (with the flag that changes it) and its value.
    fn switches(&self) -> [(&'static str, String); 2] {
        [
            ("trim_idle (`--keep-idle` trains on idle tails)", self.trim_idle.to_string()),
            ("ema_decay (`--ema-decay`)", self.ema_decay.to_string()),
        ]
    }

    /// How this recipe (a run's) differs from `wanted` (a plan's), one phrase per switch.
    pub fn differences(&self, wanted: &Recipe) -> Vec<String> {
        self.switches()
            .into_iter()
            .zip(wanted.switches())
            .filter(|(has, asks)| has.1 != asks.1)
            .map(|(has, asks)| format!("{}: the run has {}, this plan asks for {}", has.0, has.1, asks.1))
            .collect()
    }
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
                te_alpha: 0.01,
                rollout_checks: 3,
                rollout_episodes: 10,
                image_size: 240,
                archive: None,
                dagger_rounds: 4,
                dagger_episodes: 20,
                dagger_val_episodes: crate::dagger::DEFAULT_VAL_EPISODES,
                equal_steps: false,
                rates: Rates::archived(),
                shard: Shard::WHOLE,
                trim_idle: true,
                averaging: Averaging::ByRow,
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
                te_alpha: 0.01,
                rollout_checks: 5,
                rollout_episodes: 10,
                image_size: 240,
                archive: Some(PathBuf::from("docs/results").join(preset.name())),
                dagger_rounds: 4,
                dagger_episodes: 20,
                dagger_val_episodes: crate::dagger::DEFAULT_VAL_EPISODES,
                equal_steps: false,
                rates: Rates::archived(),
                shard: Shard::WHOLE,
                trim_idle: true,
                averaging: Averaging::ByRow,
            }
        }
    }

    /// Keeps only the named rows and columns (`--rows`, `--columns`), so a part of the table can
    /// run on its own, e.g. one setting per machine over a shared working folder. Empty: all.
    /// Both run in the order given (see [`Plan::run_rows`]); the table keeps its own order.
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
        let mut rows = keys("--rows", rows, ROWS.iter().map(|r| r.key).collect())?;
        let columns = keys("--columns", columns, COLUMNS.iter().map(|c| c.key).collect())?;
        // A row trained with several seeds brings its other seeds, after every row named (all
        // seed 1s first), so each named row has a first network before any has a second.
        let named = rows.clone();
        for r in ROWS.iter().filter(|r| r.seed > 0 && named.contains(&r.family())) {
            if !rows.contains(&r.key) {
                rows.push(r.key);
            }
        }
        if !rows.is_empty() {
            self.rows = rows;
        }
        if !columns.is_empty() {
            self.columns = columns;
        }
        Ok(())
    }

    /// Makes this the equal-steps table (`--equal-steps`): its network rows only, one training
    /// seed each, in a working folder and an archive of their own. The expert and the still policy do not train, and
    /// ACT (T = 1, K = 5) trains as many steps in both tables: their cells are the equal-compute
    /// table's.
    pub fn set_equal_steps(&mut self) -> Result<(), String> {
        let act = self.act_steps();
        let budgets: Vec<(&str, u64)> = ROWS
            .iter()
            .filter(|r| r.seed == 0 && matches!(r.actor, Actor::Net { .. }))
            .map(|r| (r.key, self.compute_steps(&r.actor)))
            .collect();
        let retrains = |r: &Row| budgets.iter().any(|&(key, steps)| key == r.key && steps != act);
        self.rows.retain(|key| ROWS.iter().any(|r| r.key == *key && retrains(r)));
        if self.rows.is_empty() {
            return Err("invalid `--equal-steps` with `--rows`: no selected row trains differently at equal steps \
                 (the expert, the still policy and ACT with K = 5 are the equal-compute table's)"
                .into());
        }
        self.equal_steps = true;
        self.name_archive();
        Ok(())
    }

    /// The equal-steps table beside this one (same preset, columns and episodes).
    pub fn equal_steps_twin(&self) -> Plan {
        let mut twin = self.clone();
        twin.rows = Plan::new(self.preset, self.quick).rows;
        twin.set_equal_steps().expect("the table has network rows");
        twin
    }

    /// The training budget in optimizer steps of a network row's network (a DAgger row: the
    /// network it starts from): `budget_minutes` at its own measured rate, or ACT's (T = 1, K =
    /// 5) step count in the equal-steps table.
    pub fn steps(&self, actor: &Actor) -> u64 {
        if self.equal_steps { self.act_steps() } else { self.compute_steps(actor) }
    }

    /// ACT's (T = 1, K = 5) budget in steps, the one every network trains in the equal-steps table.
    pub fn act_steps(&self) -> u64 {
        self.compute_steps(&super::table::net(1, 5, false, false))
    }

    /// The network's share of the budget's compute, in steps at its rate (a DAgger row's: of
    /// the network it starts from).
    fn compute_steps(&self, actor: &Actor) -> u64 {
        if let Some(base) = actor.base() {
            return self.compute_steps(&base.actor);
        }
        let rate = match *actor {
            Actor::Net { t, k, depth, untracked, .. } => self.rates.rate(t, k, depth, untracked),
            _ => panic!("{actor:?} trains no network"),
        };
        budget_steps(self.preset, self.budget_minutes, rate)
    }

    /// Sets the training budget (`--budget-minutes`), refusing what is not a positive number.
    pub fn set_budget_minutes(&mut self, minutes: f64) -> Result<(), String> {
        if !(minutes > 0.0 && minutes.is_finite()) {
            return Err(format!("invalid `--budget-minutes` {minutes}: a positive number"));
        }
        self.budget_minutes = minutes;
        Ok(())
    }

    /// Gives every network a moving average of this decay (`--ema-decay`), in [0, 1) (0: none).
    pub fn set_ema_decay(&mut self, decay: f64) -> Result<(), String> {
        if !(0.0..1.0).contains(&decay) {
            return Err(format!("invalid `--ema-decay` {decay}: in [0, 1)"));
        }
        self.averaging = Averaging::Every(decay);
        self.name_archive();
        Ok(())
    }

    /// The training switches of the network of a row with `actor` (a DAgger row: of the network
    /// it starts from).
    pub fn recipe(&self, actor: &Actor) -> Recipe {
        match actor.base() {
            Some(base) => self.recipe(&base.actor),
            None => self.switches(matches!(actor, Actor::Net { averaged: true, .. })),
        }
    }

    /// The training switches of the paper's rows' networks (no moving average of their own).
    pub fn paper_recipe(&self) -> Recipe {
        self.switches(false)
    }

    /// The switches of a network that keeps a moving average by its row (`averaged`) or not.
    fn switches(&self, averaged: bool) -> Recipe {
        let ema_decay = match self.averaging {
            Averaging::Every(decay) => decay,
            Averaging::ByRow if averaged => RECIPE_EMA_DECAY,
            Averaging::ByRow => 0.0,
        };
        Recipe { ema_decay, trim_idle: self.trim_idle }
    }

    /// The `mact reproduce` flags of the plan's switches that are not the defaults, each after a space.
    fn switch_flags(&self) -> String {
        let idle = if self.trim_idle { "" } else { " --keep-idle" };
        match self.averaging {
            Averaging::ByRow => idle.to_string(),
            Averaging::Every(decay) => format!("{idle} --ema-decay {decay}"),
        }
    }

    /// The variant's part of its folders' names: `-ema` when every network keeps a moving
    /// average, `-constant` when none does (their cells are another recipe's, kept apart from
    /// the table's), `-equal-steps` after it.
    fn variant_suffix(&self) -> String {
        let averaged = match self.averaging {
            Averaging::ByRow => "",
            Averaging::Every(decay) if decay > 0.0 => "-ema",
            Averaging::Every(_) => "-constant",
        };
        let steps = if self.equal_steps { "-equal-steps" } else { "" };
        format!("{averaged}{steps}")
    }

    /// Points the archive, when there is one, at the variant's: `docs/results/PRESET-SUFFIX`.
    fn name_archive(&mut self) {
        let name = format!("{}{}", self.preset.name(), self.variant_suffix());
        self.archive = self.archive.take().map(|a| a.with_file_name(name));
    }

    /// Sets the held-out episodes per evaluation (`--eval-episodes`), at least one.
    pub fn set_eval_episodes(&mut self, episodes: usize) -> Result<(), String> {
        if episodes == 0 {
            return Err("invalid `--eval-episodes` 0: at least 1".into());
        }
        self.eval_episodes = episodes;
        Ok(())
    }

    /// The working folder when none is given: `out/reproduce-PRESET[-quick][-ema|-constant][-equal-steps]`
    /// (the equal-steps one is the equal-compute one's [`equal_steps_folder`]).
    pub fn default_out(&self) -> PathBuf {
        let quick = if self.quick { "-quick" } else { "" };
        PathBuf::from("out").join(format!("reproduce-{}{quick}{}", self.preset.name(), self.variant_suffix()))
    }

    /// Where the table goes when `--results` is not given: only the whole table goes to
    /// `docs/RESULTS.md`; a part (or the quick subset) is not the table, so `OUT/RESULTS.md`.
    pub fn default_results(&self, out: &std::path::Path) -> PathBuf {
        if self.is_whole() { "docs/RESULTS.md".into() } else { out.join("RESULTS.md") }
    }

    /// Whether this is the whole table (not `--quick` nor `--equal-steps`, every row and column).
    pub fn is_whole(&self) -> bool {
        let whole = Plan::new(self.preset, false);
        !self.quick
            && !self.equal_steps
            && (self.trim_idle, self.averaging) == (whole.trim_idle, whole.averaging)
            && self.selected_rows() == whole.selected_rows()
            && self.columns == whole.columns
    }

    /// The row keys in the table's order (the order `--rows` was given in does not matter).
    pub fn selected_rows(&self) -> Vec<&'static str> {
        self.rows().map(|r| r.key).collect()
    }

    /// The `mact reproduce` command line that runs this plan.
    pub fn command(&self) -> String {
        let unselected = Plan::new(self.preset, self.quick);
        let mut command = format!("mact reproduce --preset {}", self.preset.name());
        if self.quick {
            command += " --quick";
        }
        let unselected = if self.equal_steps { unselected.equal_steps_twin() } else { unselected };
        if self.equal_steps {
            command += " --equal-steps";
        }
        if self.selected_rows() != unselected.selected_rows() {
            // A named row brings its other seeds: they are named only without it.
            let named: Vec<&str> =
                self.rows().filter(|r| r.seed == 0 || !self.rows.contains(&r.family())).map(|r| r.key).collect();
            command += &format!(" --rows {}", named.join(","));
        }
        if self.columns != unselected.columns {
            command += &format!(" --columns {}", self.columns.join(","));
        }
        command + &self.switch_flags()
    }

    /// The plan's units of work in the order they run: each column's networks (a network's
    /// training, its rows' evaluations and the DAgger runs that start from it; the expert and the
    /// still policy are units of their own), as `(column key, network)`.
    pub fn units(&self) -> Vec<(&'static str, String)> {
        let mut units: Vec<(&'static str, String)> = Vec::new();
        for c in self.run_order() {
            for r in self.run_rows() {
                let unit = (c.key, network_of(r));
                if !units.contains(&unit) {
                    units.push(unit);
                }
            }
        }
        units
    }

    /// Whether this process's shard runs row `r` on column `c`: unit `i` of [`Plan::units`]
    /// belongs to shard `i % N`, so N processes over one working folder (a Kubernetes Indexed
    /// Job on a shared volume, a SLURM array on a shared file system) run every unit once.
    pub fn in_shard(&self, c: &Column, r: &Row) -> bool {
        if self.shard == Shard::WHOLE {
            return true;
        }
        let unit = (c.key, network_of(r));
        self.units().iter().position(|u| *u == unit).is_some_and(|i| i % self.shard.count == self.shard.index)
    }

    /// The selected rows, in the table's order.
    pub fn rows(&self) -> impl Iterator<Item = &'static Row> + '_ {
        ROWS.iter().filter(|r| self.rows.contains(&r.key))
    }

    /// The selected rows in the order they are run: a network's rows together (its first-action
    /// row, its TE row, the DAgger runs that start from it, in the table's order), the networks
    /// in the order `--rows` first names one of their rows. So a planner can run the shortest
    /// first, and a row is never evaluated before the network it uses has trained.
    pub fn run_rows(&self) -> Vec<&'static Row> {
        let first_named = |r: &Row| {
            self.rows.iter().position(|key| ROWS.iter().any(|x| x.key == *key && network_of(x) == network_of(r)))
        };
        let mut rows: Vec<&'static Row> = self.rows().collect();
        // Stable: the table's order within a network.
        rows.sort_by_key(|r| first_named(r));
        rows
    }

    /// The rows that train a network: the first row of each network. A TE row trains its own
    /// when no first-action row of the same network comes before it (T = 15, K = 30 has only
    /// the TE row in the paper).
    pub fn training_rows(&self) -> Vec<&'static Row> {
        let mut seen = std::collections::HashSet::new();
        self.rows().filter(|r| r.run_key().is_some_and(|key| seen.insert(key))).collect()
    }

    /// The rows that run DAgger: the first row of each DAgger run.
    pub fn dagger_rows(&self) -> Vec<&'static Row> {
        let mut seen = std::collections::HashSet::new();
        self.rows().filter(|r| r.dagger_key().is_some_and(|key| seen.insert(key))).collect()
    }

    /// The columns in the table's order.
    pub fn columns(&self) -> impl Iterator<Item = &'static Column> + '_ {
        COLUMNS.iter().filter(|c| self.columns.contains(&c.key))
    }

    /// The columns in the order they are run (`columns`' order).
    pub fn run_order(&self) -> Vec<&'static Column> {
        self.columns.iter().filter_map(|k| COLUMNS.iter().find(|c| c.key == *k)).collect()
    }
}

/// The network a row belongs to: its own run, the run a DAgger row starts from, or (the expert,
/// the still policy) the row itself.
fn network_of(r: &Row) -> String {
    r.run_key().or_else(|| r.base_key()).unwrap_or_else(|| r.key.to_string())
}

/// The equal-steps table's working folder beside the table's working folder `out`: `OUT-equal-steps`.
pub fn equal_steps_folder(out: &std::path::Path) -> PathBuf {
    let name = out.file_name().map_or("reproduce".into(), |n| n.to_string_lossy());
    out.with_file_name(format!("{name}-equal-steps"))
}

/// Training windows per second of the `cpu` preset's networks (`mact train`, 64 px, batch 16,
/// independent windows augmented per window, 2 data-parallel workers, no rollout validation) on
/// the machine that measured them, from which the equal-compute step budgets follow: fixing
/// budgets as steps (rather than minutes) makes every rerun, on any machine, train the same.
/// `mact reproduce --measure-rates` measures them and keeps them in the archive (`rates.json`);
/// without that file a plan takes [`Rates::archived`], those the archived tables trained with.
/// Validation rollouts are on top (about 15 s per check of 10 episodes).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Rates {
    /// When and on which CPU they were measured.
    pub measured: String,
    /// (T, windows/s) without depth, K = 5, ascending T; in between and beyond, interpolated
    /// linearly in the cost per window.
    pub by_history: Vec<(usize, f64)>,
    /// A depth backbone's cost relative to RGB alone.
    pub depth_cost: f64,
    /// ACT with a long chunk (K > 5) relative to K = 5.
    pub act_long_chunk_cost: f64,
    /// A memory with a long chunk (K > 5) relative to K = 5.
    pub long_chunk_cost: f64,
    /// Memory frames without gradients (`--no-memory-grad`) relative to trained ones, measured
    /// at T = 5.
    pub untracked_cost: f64,
}

impl Rates {
    /// The rates of the archived tables, measured 2026-12-16 (T = 1 / 5 / 15 / 30), with
    /// relative costs measured with the 2026-12-15 trainer: depth x1.97 at T = 15 (6.6 against
    /// 13 windows/s); K = 30 with depth x1.12 at T = 15 (5.9 against 6.6); ACT with K = 20 x1.27
    /// (49 against 62); untracked memory x0.75 at T = 5 (`mact bench`, 2026-12-22: 400 against
    /// 301 windows/s).
    pub fn archived() -> Rates {
        Rates {
            measured: "2026-12-16, AMD EPYC".into(),
            by_history: vec![(1, 156.0), (5, 59.0), (15, 21.7), (30, 10.9)],
            depth_cost: 13.0 / 6.6,
            act_long_chunk_cost: 62.0 / 49.0,
            long_chunk_cost: 6.6 / 5.9,
            untracked_cost: 301.0 / 400.0,
        }
    }

    /// The file in an archive that holds them.
    pub fn file(archive: &std::path::Path) -> PathBuf {
        archive.join("rates.json")
    }

    /// The rates kept in `archive`, if it holds them; an unreadable file is an error naming it.
    pub fn load(archive: &std::path::Path) -> Result<Option<Rates>, String> {
        let path = Rates::file(archive);
        match std::fs::read_to_string(&path) {
            Ok(text) => {
                let rates: Rates = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
                rates.check().map_err(|e| format!("{}: {e}", path.display()))?;
                Ok(Some(rates))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(format!("{}: {e}", path.display())),
        }
    }

    /// Refuses rates that no budget can come from.
    pub fn check(&self) -> Result<(), String> {
        let ascending = self.by_history.windows(2).all(|w| w[0].0 < w[1].0);
        let positive = |v: f64| v > 0.0 && v.is_finite();
        if self.by_history.len() < 2 || !ascending || !self.by_history.iter().all(|&(_, r)| positive(r)) {
            return Err("`by_history` needs two or more (T, windows/s) pairs, T ascending, rates > 0".into());
        }
        if ![self.depth_cost, self.act_long_chunk_cost, self.long_chunk_cost, self.untracked_cost]
            .into_iter()
            .all(positive)
        {
            return Err("the relative costs must be > 0".into());
        }
        Ok(())
    }

    /// Windows per second of the network with memory `t`, chunk `k`, `depth`, and memory frames
    /// without gradients where `untracked`.
    pub fn rate(&self, t: usize, k: usize, depth: bool, untracked: bool) -> f64 {
        let rates = &self.by_history;
        let i = rates.iter().position(|&(rt, _)| rt >= t).unwrap_or(rates.len() - 1).max(1);
        let ((t0, r0), (t1, r1)) = (rates[i - 1], rates[i]);
        let f = (t as f64 - t0 as f64) / (t1 - t0) as f64;
        let mut seconds = (1.0 / r0) + f * (1.0 / r1 - 1.0 / r0);
        if depth {
            seconds *= self.depth_cost;
        }
        if k > 5 {
            seconds *= if t == 1 { self.act_long_chunk_cost } else { self.long_chunk_cost };
        }
        if untracked && t > 1 {
            seconds *= self.untracked_cost;
        }
        1.0 / seconds
    }
}

/// Optimizer steps that take `minutes` at `rate` windows per second, in batches of the preset's.
pub fn budget_steps(preset: Preset, minutes: f64, rate: f64) -> u64 {
    let windows = minutes * 60.0 * rate;
    ((windows / preset.batch_size() as f64).round() as u64).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reproduce::table::{net, row};

    #[test]
    fn budgets_follow_the_measured_rates() {
        let r = Rates::archived();
        assert!((r.rate(15, 5, false, false) - 21.7).abs() < 1e-9);
        assert!((r.rate(15, 5, true, false) - 21.7 / r.depth_cost).abs() < 1e-9);
        assert!((r.rate(15, 30, true, false) - 21.7 / r.depth_cost / r.long_chunk_cost).abs() < 1e-9);
        let rates: Vec<f64> = (1..=40).map(|t| r.rate(t, 5, false, false)).collect();
        assert!(rates.windows(2).all(|w| w[1] < w[0]), "longer memories cost more: {rates:?}");
        // 10 minutes: ACT 156 windows/s -> 93600 windows -> 5850 steps of 16.
        let plan = Plan::new(Preset::Cpu, false);
        assert_eq!(plan.act_steps(), 5850);
        assert_eq!(budget_steps(Preset::Cpu, 1e-6, r.rate(30, 30, true, false)), 1, "at least one step");
        // Rates measured elsewhere, kept in an archive, give that machine's budgets.
        let dir = std::env::temp_dir().join(format!("mact-rates-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(Rates::load(&dir).unwrap(), None);
        let faster = Rates { by_history: vec![(1, 624.0), (5, 236.0)], ..Rates::archived() };
        std::fs::write(Rates::file(&dir), serde_json::to_string(&faster).unwrap()).unwrap();
        assert_eq!(Rates::load(&dir).unwrap(), Some(faster.clone()));
        let plan = Plan { rates: faster, ..Plan::new(Preset::Cpu, false) };
        assert_eq!(plan.act_steps(), 4 * 5850);
        let broken = Rates { by_history: vec![(5, 10.0), (1, 20.0)], ..Rates::archived() };
        std::fs::write(Rates::file(&dir), serde_json::to_string(&broken).unwrap()).unwrap();
        let error = Rates::load(&dir).unwrap_err();
        assert!(error.contains("rates.json") && error.contains("ascending"), "{error}");
        std::fs::remove_dir_all(dir).unwrap();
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
        let run_rows = |plan: &Plan| plan.run_rows().iter().map(|r| r.key).collect::<Vec<_>>();
        assert_eq!(run_rows(&plan), ["still", "mact_t15_k5_depth_te"], "run in the order given");
        assert_eq!(plan.run_order().iter().map(|c| c.key).collect::<Vec<_>>(), ["raster_5"]);
        assert_eq!(plan.command(), "mact reproduce --preset cpu --rows mact_t15_k5_depth_te,still --columns raster_5");
        assert!(!plan.is_whole());
        // A network's rows run together, trained before they are evaluated or DAgger starts from it.
        let mut shortest_first = Plan::new(Preset::Cpu, false);
        let given =
            ["mact_t15_k5_depth_te", "still", "mact_t5_k5_dagger", "mact_t15_k5_depth", "act_t1_k5", "mact_t5_k5"];
        shortest_first.select(&strings(&given), &[]).unwrap();
        // A row trained with several seeds brings the others, after every row named.
        assert_eq!(
            run_rows(&shortest_first),
            [
                "mact_t15_k5_depth",
                "mact_t15_k5_depth_te",
                "still",
                "mact_t5_k5",
                "mact_t5_k5_dagger",
                "act_t1_k5",
                "act_t1_k5_seed1",
                "mact_t5_k5_seed1",
                "act_t1_k5_seed2",
                "mact_t5_k5_seed2"
            ]
        );
        assert_eq!(
            shortest_first.command(),
            "mact reproduce --preset cpu --rows act_t1_k5,mact_t5_k5,mact_t15_k5_depth,mact_t15_k5_depth_te,still,mact_t5_k5_dagger"
        );
        let mut one_seed = Plan::new(Preset::Cpu, false);
        one_seed.select(&strings(&["act_t1_k5_seed2"]), &[]).unwrap();
        assert_eq!(one_seed.selected_rows(), ["act_t1_k5_seed2"]);
        assert_eq!(one_seed.command(), "mact reproduce --preset cpu --rows act_t1_k5_seed2");
        let error = plan.select(&strings(&["act"]), &[]).unwrap_err();
        assert!(error.contains("`--rows`") && error.contains("\"act\"") && error.contains("act_t1_k5"), "{error}");
        let error = plan.select(&[], &strings(&["raster_2"])).unwrap_err();
        assert!(error.contains("`--columns`") && error.contains("contour_1"), "{error}");
        assert_eq!(plan.columns, ["raster_5"], "a refused selection changes nothing");
        // A moving average is another recipe: not the table, and its command says so.
        let mut averaged = Plan::new(Preset::Cpu, false);
        averaged.set_ema_decay(0.999).unwrap();
        assert_eq!(averaged.command(), "mact reproduce --preset cpu --ema-decay 0.999");
        assert!(!averaged.is_whole());
        // Its cells live apart from the table's, so its command resumes them as printed.
        assert_eq!(averaged.archive, Some(PathBuf::from("docs/results/cpu-ema")));
        assert_eq!(averaged.default_out(), PathBuf::from("out/reproduce-cpu-ema"));
        assert_eq!(
            averaged.default_results(&averaged.default_out()),
            PathBuf::from("out/reproduce-cpu-ema/RESULTS.md")
        );
        let twin = averaged.equal_steps_twin();
        assert_eq!(twin.archive, Some(PathBuf::from("docs/results/cpu-ema-equal-steps")));
        assert_eq!(twin.default_out(), PathBuf::from("out/reproduce-cpu-ema-equal-steps"));
        assert_eq!(twin.command(), "mact reproduce --preset cpu --equal-steps --ema-decay 0.999");
        let error = averaged.set_ema_decay(1.0).unwrap_err();
        assert!(error.contains("`--ema-decay`"), "{error}");
        assert_eq!(averaged.averaging, Averaging::Every(0.999), "a refused decay changes nothing");
        // No average anywhere is another recipe too: the recipe's rows keep one in the table.
        let mut constant = Plan::new(Preset::Cpu, false);
        constant.set_ema_decay(0.0).unwrap();
        assert_eq!(constant.command(), "mact reproduce --preset cpu --ema-decay 0");
        assert_eq!(constant.archive, Some(PathBuf::from("docs/results/cpu-constant")));
        assert_eq!(constant.default_out(), PathBuf::from("out/reproduce-cpu-constant"));
        assert!(!constant.is_whole());
        // So is training on the idle tails, the recipe of the tables before trimming them.
        let mut untrimmed = Plan::new(Preset::Cpu, false);
        assert!(untrimmed.trim_idle && Plan::new(Preset::Cpu, true).trim_idle, "trimmed by default");
        untrimmed.trim_idle = false;
        assert_eq!(untrimmed.command(), "mact reproduce --preset cpu --keep-idle");
        assert!(!untrimmed.is_whole());
    }

    #[test]
    fn the_recipe_rows_average_their_weights_and_the_paper_rows_do_not() {
        let plan = Plan::new(Preset::Cpu, false);
        let paper = Recipe { ema_decay: 0.0, trim_idle: true };
        let kept = Recipe { ema_decay: RECIPE_EMA_DECAY, trim_idle: true };
        for (key, recipe) in [
            ("act_t1_k5", paper),
            ("mact_t15_k5_depth_te", paper),
            ("mact_t5_k5_dagger", paper),
            ("act_t1_k5_d400", kept),
            ("mact_t5_k5_s4_u_d400_te_seed2", kept),
            ("mact_t5_k5_s4_u_d400_dagger", kept),
        ] {
            assert_eq!(plan.recipe(&row(key).actor), recipe, "{key}");
        }
        assert_eq!(plan.paper_recipe(), paper, "the rates are measured with the paper's switches");
        // The paper's rows evaluate the best weights by validation, the recipe's the average's last.
        assert_eq!(plan.recipe(&row("mact_t5_k5").actor).weights(), crate::run::Weights::Best);
        assert_eq!(plan.recipe(&row("mact_t5_k5_s4_u_d400").actor).weights(), crate::run::Weights::Last);
        // `--ema-decay` sets every network's, the recipe's rows too.
        let mut every = Plan::new(Preset::Cpu, false);
        every.set_ema_decay(0.99).unwrap();
        assert_eq!(every.recipe(&row("act_t1_k5").actor).ema_decay, 0.99);
        every.set_ema_decay(0.0).unwrap();
        assert_eq!(every.recipe(&row("mact_t5_k5_s4_u_d400").actor), paper);
    }

    #[test]
    fn a_recipe_names_every_switch_it_changes_in_its_differences() {
        let default = Recipe { ema_decay: 0.0, trim_idle: true };
        assert!(default.differences(&default).is_empty());
        let other = Recipe { ema_decay: 0.99, trim_idle: false };
        let differ = other.differences(&default);
        assert_eq!(differ.len(), 2, "{differ:?}");
        assert!(
            differ[0].contains("trim_idle") && differ[0].contains("has false") && differ[0].contains("asks for true")
        );
        assert!(differ[1].contains("`--ema-decay`") && differ[1].contains("has 0.99"), "{differ:?}");
        // What a config is trained with reads back as the recipe applied to it.
        let config = TrainConfig::new(Preset::Cpu.model(5, 5, false), 16, vec![], 0);
        assert_eq!(Recipe::of(&other.apply(config)), other);
    }

    #[test]
    fn the_equal_steps_table_retrains_every_network_whose_budget_changes() {
        let mut plan = Plan::new(Preset::Cpu, false);
        let act = plan.act_steps();
        assert!(plan.steps(&net(15, 5, false, false)) < act, "equal compute: T = 15 gets fewer steps");
        plan.set_equal_steps().unwrap();
        assert_eq!((plan.steps(&net(15, 5, false, false)), plan.steps(&net(30, 30, true, false))), (act, act));
        // The expert, the still policy, ACT K = 5 (as many steps either way) and DAgger do not train here.
        for key in ["script", "still", "act_t1_k5", "mact_t5_k5_dagger"] {
            assert!(!plan.rows.contains(&key), "{key}");
        }
        assert!(plan.rows.contains(&"act_t1_k20") && plan.rows.contains(&"mact_t15_k5"));
        assert_eq!(plan.archive, Some(PathBuf::from("docs/results/cpu-equal-steps")));
        assert_eq!(plan.default_out(), PathBuf::from("out/reproduce-cpu-equal-steps"));
        assert!(!plan.is_whole(), "its table is a section of docs/RESULTS.md, not the file");
        assert_eq!(plan.command(), "mact reproduce --preset cpu --equal-steps");
        assert_eq!(Plan::new(Preset::Cpu, false).equal_steps_twin().rows, plan.rows);
        let mut part = Plan::new(Preset::Cpu, false);
        part.select(&["mact_t15_k5".to_string()], &["raster_1".to_string()]).unwrap();
        part.set_equal_steps().unwrap();
        assert_eq!(part.command(), "mact reproduce --preset cpu --equal-steps --rows mact_t15_k5 --columns raster_1");
        let mut none = Plan::new(Preset::Cpu, false);
        none.select(&["still".to_string(), "act_t1_k5".to_string()], &[]).unwrap();
        let error = none.set_equal_steps().unwrap_err();
        assert!(error.contains("`--equal-steps`") && error.contains("ACT with K = 5"), "{error}");
    }
}
