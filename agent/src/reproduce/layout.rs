//! Where a reproduction keeps its parts (datasets, runs, evaluations, wall times) and what
//! each cell is: its evaluation job and its network's training config.

use super::plan::{Plan, Recipe};
use super::table::{Actor, Column, Row};
use crate::eval::jobs::PolicySpec;
use crate::eval::part::Job;
use crate::eval::policy::{Execution, ExecutionMode};
use crate::learn::config::TrainConfig;
use crate::run::{RunDir, Weights};
use std::path::{Path, PathBuf};

/// Where a reproduction keeps its parts.
pub struct Layout(pub PathBuf);

impl Layout {
    /// A column's demonstrations: the plan's (`demos` None), or a row's own number of them.
    pub fn data(&self, c: &Column, demos: Option<usize>) -> PathBuf {
        let name = demos.map_or(c.key.to_string(), |n| format!("{}-{n}", c.key));
        self.0.join("data").join(name)
    }
    /// The training run of a network (`run_key`) on a column.
    pub fn run(&self, run_key: &str, c: &Column) -> PathBuf {
        self.0.join("runs").join(format!("{run_key}-{}", c.key))
    }
    /// The DAgger run (`dagger_key`) of a DAgger row on a column.
    pub fn dagger(&self, dagger_key: &str, c: &Column) -> PathBuf {
        self.0.join("dagger").join(format!("{dagger_key}-{}", c.key))
    }
    /// The saved state of a DAgger run on a column, if there is one.
    pub fn dagger_run(&self, dagger_key: &str, c: &Column) -> Option<crate::dagger::DaggerState> {
        crate::dagger::DaggerDir(self.dagger(dagger_key, c)).load().ok().flatten()
    }
    /// The evaluation of a row on a column.
    pub fn eval(&self, r: &Row, c: &Column) -> PathBuf {
        self.0.join("eval").join(format!("{}-{}", r.key, c.key))
    }
    /// The wall times of the stages.
    pub fn times(&self) -> PathBuf {
        self.0.join("wall_times.json")
    }
}

/// Wall seconds spent per stage, kept across resumed sessions, and the CPUs they ran on.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Times {
    /// The CPU models that ran a stage (`model name` of `/proc/cpuinfo`).
    #[serde(default, skip_serializing_if = "std::collections::BTreeSet::is_empty")]
    pub machines: std::collections::BTreeSet<String>,
    /// Seconds by stage name.
    #[serde(flatten)]
    pub stages: std::collections::BTreeMap<String, f64>,
}

impl Times {
    /// The file's wall times (none yet: empty); an unreadable file is an error naming it.
    pub fn load(path: &Path) -> Result<Times, String> {
        match std::fs::read_to_string(path) {
            Ok(text) => Times::parse(path, &text),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Times::default()),
            Err(e) => Err(format!("{}: {e}", path.display())),
        }
    }

    fn parse(path: &Path, text: &str) -> Result<Times, String> {
        serde_json::from_str(text).map_err(|e| format!("{}: not a wall-time table: {e}", path.display()))
    }

    /// Adds `seconds` to `stage` in the file, run on `machine`, under its lock: parts of the table
    /// may run at once over one working folder (`--rows`, `--columns`), and neither loses the
    /// other's stages. For a stage that keeps no clock of its own (collection, evaluation): a
    /// stage run again after a machine was lost counts twice, as wall time spent.
    pub fn add(path: &Path, stage: &str, seconds: f64, machine: &str) -> Result<(), String> {
        Times::update(path, stage, machine, |entry| *entry += seconds)
    }

    /// Sets `stage` to `seconds`, a resumable stage's own clock (a network's training, a DAgger
    /// run), which already counts every part that a session's end cut off and a later one resumed.
    pub fn set(path: &Path, stage: &str, seconds: f64, machine: &str) -> Result<(), String> {
        Times::update(path, stage, machine, |entry| *entry = seconds)
    }

    fn update(path: &Path, stage: &str, machine: &str, change: impl FnOnce(&mut f64)) -> Result<(), String> {
        let mut failed = None;
        crate::files::update_locked(path, |current| {
            let mut times = match current.as_deref().map(|t| Times::parse(path, t)).transpose() {
                Ok(t) => t.unwrap_or_default(),
                Err(e) => {
                    failed = Some(e);
                    return current.unwrap_or_default();
                }
            };
            change(times.stages.entry(stage.to_string()).or_default());
            times.machines.insert(machine.to_string());
            serde_json::to_string_pretty(&times).expect("wall times serialise")
        })
        .map_err(|e| format!("{}: {e}", path.display()))?;
        failed.map_or(Ok(()), Err)
    }

    /// Seconds of every stage.
    pub fn total(&self) -> f64 {
        self.stages.values().sum()
    }

    /// Minutes of the stages whose names start with `prefix` (`collect`, `train`, `dagger`, `eval`).
    pub fn minutes(&self, prefix: &str) -> f64 {
        // A fold from +0: an empty float sum is -0, printed "-0.0".
        self.stages.iter().filter(|(k, _)| k.starts_with(prefix)).fold(0.0, |sum, (_, v)| sum + v) / 60.0
    }
}

/// This machine's CPU model.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// Who acts in a cell.
pub fn row_spec(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> PolicySpec {
    match r.actor {
        Actor::Script => PolicySpec::Expert,
        Actor::Still => PolicySpec::StayStill,
        Actor::Net { te, .. } => PolicySpec::Run {
            dir: layout.run(&r.run_key().expect("network row"), c),
            weights: plan.recipe(&r.actor).weights(),
            // ACT's two settings: the temporal ensemble, or (no TE) each chunk executed whole.
            execution: if te { Execution::TemporalEnsemble { alpha: plan.te_alpha } } else { Execution::Chunk },
        },
        // The round that scored best on validation in the row's execution, as the run (or its
        // archived copy) says; the last before it has run.
        Actor::Dagger { te, .. } => PolicySpec::Run {
            dir: {
                let key = r.dagger_key().expect("a DAgger row");
                let state = dagger_state(plan, layout, r, c);
                let best = state.and_then(|s| if te { s.best_round_ensemble() } else { s.best_round() });
                crate::dagger::DaggerDir(layout.dagger(&key, c)).round(best.unwrap_or(plan.dagger_rounds - 1)).0
            },
            weights: Weights::Last,
            execution: if te { Execution::TemporalEnsemble { alpha: plan.te_alpha } } else { Execution::Chunk },
        },
    }
}

/// The archive's files of network `key` (of a row with `actor`), when it was trained on the
/// recipe the plan gives that row (another recipe's run is not this plan's, whatever its steps).
pub fn archived_run(plan: &Plan, key: &str, actor: &Actor, c: &Column) -> Option<RunDir> {
    let run = RunDir(Layout(plan.archive.clone()?).run(key, c));
    run.load_config().is_ok_and(|config| Recipe::of(&config) == plan.recipe(actor)).then_some(run)
}

/// The DAgger row's run on `c` as the working folder has it, else as the archive does when
/// its base network there was trained on the plan's recipe.
pub fn dagger_state(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> Option<crate::dagger::DaggerState> {
    let key = r.dagger_key()?;
    layout.dagger_run(&key, c).or_else(|| {
        archived_run(plan, &r.base_key()?, &r.actor, c)?;
        Layout(plan.archive.clone()?).dagger_run(&key, c)
    })
}

/// What a DAgger row runs: `dagger_rounds` rounds of `dagger_episodes` episodes, each retrained
/// for a third of the base network's budget (in steps, down to a multiple of 50), so that the
/// base network's training, the rounds' and their rollouts stay within 3 cells' compute;
/// beta [`DEFAULT_BETA`](crate::dagger::DEFAULT_BETA) decaying by
/// [`DEFAULT_BETA_DECAY`](crate::dagger::DEFAULT_BETA_DECAY) a round (the control: 1, every
/// step the expert's), the base row's evaluated weights ([`Recipe::weights`]), chunk execution, validation on
/// `dagger_val_episodes` of the rollout validation seeds (700 on), retraining at
/// [`DEFAULT_LR_SCALE`](crate::dagger::DEFAULT_LR_SCALE) of the network's learning rate.
pub fn dagger_plan(plan: &Plan, r: &Row) -> crate::dagger::DaggerPlan {
    let Actor::Dagger { control, .. } = r.actor else { panic!("{} is not a DAgger row", r.key) };
    let (beta, beta_decay) =
        if control { (1.0, 1.0) } else { (crate::dagger::DEFAULT_BETA, crate::dagger::DEFAULT_BETA_DECAY) };
    let third = plan.steps(&r.actor) / 3;
    crate::dagger::DaggerPlan {
        rounds: plan.dagger_rounds,
        episodes: plan.dagger_episodes,
        steps: if third >= 50 { third / 50 * 50 } else { third.max(1) },
        beta,
        beta_decay,
        seed: 5000,
        execution: Execution::Chunk,
        weights: plan.recipe(&r.actor).weights(),
        val_episodes: plan.dagger_val_episodes,
        val_seed: 700,
        // The TE rows take the round the ensemble validates best.
        val_ensemble_decay: Some(plan.te_alpha),
        lr_scale: crate::dagger::DEFAULT_LR_SCALE,
        skip_still_labels: true,
    }
}

/// The evaluation job of a cell.
pub fn row_job(plan: &Plan, layout: &Layout, r: &Row, c: &Column) -> Result<Job, Box<dyn std::error::Error>> {
    let image_size = matches!(r.actor, Actor::Script | Actor::Still).then_some(plan.image_size);
    Ok(row_spec(plan, layout, r, c).job((c.task, c.tissue, false), image_size, plan.eval_episodes, plan.eval_seed)?)
}

/// The training config of a network row (what `mact train` with the row's flags builds): its
/// memory, demonstrations and training seed, independent windows, validation rollouts `rollout_checks` times over the budget in each
/// execution the plan scores the network in ([`scored_executions`]), each keeping its own best
/// weights, so every row is scored with the checkpoint its own execution chose.
pub fn row_config(plan: &Plan, layout: &Layout, r: &Row, c: &Column, steps: u64) -> TrainConfig {
    let Actor::Net { t, k, depth, posemb, stride, untracked, .. } = r.actor else {
        panic!("{} is not a network row", r.key)
    };
    let model = plan.preset.model(t, k, depth).with_temporal_embedding(posemb).with_frame_stride(stride);
    let modes = scored_executions(plan, r);
    let config = TrainConfig::new(model, plan.preset.batch_size(), vec![layout.data(c, r.demos())], 0)
        .with_seed(r.seed)
        .with_memory_grad(!untracked)
        .with_max_steps(steps)
        .with_rollout_every(rollout_every(steps, plan.rollout_checks))
        .with_rollout_episodes(plan.rollout_episodes)
        .with_rollout_execution(modes[0])
        .with_rollout_also(modes[1..].to_vec())
        .with_ensemble_decay(plan.te_alpha);
    plan.recipe(&r.actor).apply(config)
}

/// The executions network row `r` and the plan's other rows of its network score it in, chunk
/// before ensemble.
pub fn scored_executions(plan: &Plan, r: &Row) -> Vec<ExecutionMode> {
    let mut modes: Vec<ExecutionMode> = std::iter::once(r.actor)
        .chain(plan.rows().filter(|x| x.run_key().is_some() && x.run_key() == r.run_key()).map(|x| x.actor))
        .map(|actor| match actor {
            Actor::Net { te: true, .. } => ExecutionMode::Ensemble,
            _ => ExecutionMode::Chunk,
        })
        .collect();
    modes.sort();
    modes.dedup();
    modes
}

/// Steps between validation rollouts for `checks` of them over `steps` (0: none).
pub fn rollout_every(steps: u64, checks: u64) -> u64 {
    if checks == 0 { 0 } else { steps.div_ceil(checks).max(1) }
}

#[cfg(test)]
mod tests {
    use super::Times;

    #[test]
    fn each_network_validates_in_every_execution_its_rows_are_scored_in() {
        use super::*;
        use crate::learn::config::Preset;
        use crate::reproduce::table::{COLUMNS, row};
        let (plan, layout) = (Plan::new(Preset::Cpu, false), Layout("out".into()));
        let config = |key: &str| row_config(&plan, &layout, row(key), &COLUMNS[0], 100);
        // T = 5 has a chunk row and a TE row: chunk first, the ensemble beside it.
        let both = config("mact_t5_k5_te");
        assert_eq!((both.rollout_execution, both.rollout_also), (ExecutionMode::Chunk, vec![ExecutionMode::Ensemble]));
        assert_eq!(config("mact_t5_k5").rollout_also, [ExecutionMode::Ensemble], "the same network, the same plan");
        // T = 15, K = 30 with depth has only its TE row; ACT K = 5 only its chunk row.
        let te_only = config("mact_t15_k30_depth_te");
        assert_eq!((te_only.rollout_execution, te_only.rollout_also), (ExecutionMode::Ensemble, vec![]));
        assert_eq!(config("act_t1_k5").rollout_execution, ExecutionMode::Chunk);
        assert!(config("act_t1_k5").rollout_also.is_empty());
    }

    #[test]
    fn a_row_evaluates_the_best_weights_by_validation_or_the_moving_average_s_last() {
        use super::*;
        use crate::learn::config::Preset;
        use crate::reproduce::table::{COLUMNS, row};
        let layout = Layout("out".into());
        let weights = |plan: &Plan, key: &str| match row_spec(plan, &layout, row(key), &COLUMNS[1]) {
            PolicySpec::Run { weights, .. } => weights,
            _ => panic!("{key} is a network row"),
        };
        let mut plan = Plan::new(Preset::Cpu, false);
        assert_eq!(weights(&plan, "mact_t5_k5_te"), Weights::Best);
        assert_eq!(dagger_plan(&plan, row("mact_t5_k5_dagger")).weights, Weights::Best);
        plan.set_ema_decay(0.999).unwrap();
        for key in ["mact_t5_k5", "mact_t5_k5_te", "act_t1_k5"] {
            assert_eq!(weights(&plan, key), Weights::Last, "{key}");
        }
        assert_eq!(dagger_plan(&plan, row("mact_t5_k5_dagger")).weights, Weights::Last);
    }

    #[test]
    fn a_recipe_row_trains_its_memory_on_its_own_demonstrations_and_each_seed_apart() {
        use super::*;
        use crate::learn::config::Preset;
        use crate::reproduce::table::{COLUMNS, row};
        let (plan, layout) = (Plan::new(Preset::Cpu, false), Layout("out".into()));
        let raster = &COLUMNS[1];
        let recipe = row("mact_t5_k5_s4_u_d400_seed2");
        assert_eq!((recipe.family(), recipe.seed, recipe.seeds), ("mact_t5_k5_s4_u_d400", 2, 3));
        assert_eq!(recipe.run_key().unwrap(), "mact_t5_k5_s4_u_d400_seed2");
        assert_eq!(row("mact_t5_k5_s4_u_d400_te_seed2").run_key(), recipe.run_key(), "TE shares the network");
        let config = row_config(&plan, &layout, recipe, raster, 100);
        assert_eq!((config.model.history, config.model.frame_stride, config.memory_grad), (5, 4, false));
        assert_eq!(config.seed, 2);
        assert_eq!(config.data, [PathBuf::from("out/data/raster_1-400")]);
        // The paper's rows: consecutive frames trained end to end on the plan's demonstrations.
        let paper = row_config(&plan, &layout, row("mact_t15_k5"), raster, 100);
        assert_eq!((paper.model.frame_stride, paper.memory_grad, paper.seed), (1, true, 0));
        assert_eq!(paper.data, [PathBuf::from("out/data/raster_1")]);
        assert_eq!(layout.run("mact_t15_k5_seed1", raster), PathBuf::from("out/runs/mact_t15_k5_seed1-raster_1"));
        // Untracked memory trains more steps in the same minutes; a stride costs nothing.
        let steps = |key: &str| plan.steps(&row(key).actor);
        assert!(steps("mact_t5_k5_u_d400") > steps("mact_t5_k5"));
        assert_eq!(steps("mact_t5_k5_u_d400"), steps("mact_t5_k5_s4_u_d400"));
        assert_eq!(steps("act_t1_k5_d400"), steps("act_t1_k5"), "ACT has no memory frames to untrack");
    }

    #[test]
    fn wall_times_add_up_or_take_a_runs_clock_and_keep_their_machines() {
        let dir = std::env::temp_dir().join(format!("mact-wall-times-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("wall_times.json");
        // A table written before machines were kept: stages only.
        std::fs::write(&path, r#"{"train act-raster_1": 60.0}"#).unwrap();
        Times::add(&path, "train act-raster_1", 30.0, "CPU A").unwrap();
        Times::add(&path, "eval act-raster_1", 120.0, "CPU B").unwrap();
        let times = Times::load(&path).unwrap();
        assert_eq!(times.minutes("train"), 1.5);
        assert_eq!(times.minutes("eval"), 2.0);
        assert_eq!(times.total(), 210.0);
        // A resumed run's own clock replaces what the entry held.
        Times::set(&path, "train act-raster_1", 45.0, "CPU A").unwrap();
        assert_eq!(Times::load(&path).unwrap().minutes("train"), 0.75);
        assert_eq!(times.machines.iter().map(String::as_str).collect::<Vec<_>>(), ["CPU A", "CPU B"]);
        std::fs::write(&path, r#"{"train": "ten"}"#).unwrap();
        assert!(Times::load(&path).unwrap_err().contains("wall_times.json"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
