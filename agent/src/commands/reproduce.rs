//! `mact reproduce`.

use burn::prelude::Device;
use mact::eval::servers::Servers;
use mact::learn::config::Preset;
use mact::reproduce::layout::Layout;
use mact::reproduce::plan::{Plan, Rates};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Network preset.
    #[arg(long, value_enum, default_value = "cpu")]
    preset: Preset,
    /// Raster on one tissue only, Script / ACT / MACT T=5 (first action and TE) / still,
    /// 4.5-minute budgets (fixed step counts), 20 held-out episodes: 3-15 minutes on 2 cores.
    #[arg(long)]
    quick: bool,
    /// Working folder (datasets, runs, reports, pictures); default out/reproduce-PRESET[-quick][-ema][-equal-steps].
    #[arg(long)]
    out: Option<PathBuf>,
    /// The table's Markdown file; default docs/RESULTS.md (the whole table) or OUT/RESULTS.md
    /// (--quick, --rows, --columns).
    #[arg(long)]
    results: Option<PathBuf>,
    /// Training budget per network in minutes of 2 cores (default: 10 full, 4.5 quick).
    #[arg(long)]
    budget_minutes: Option<f64>,
    /// Held-out episodes per evaluation (default: 50 full, 20 quick).
    #[arg(long)]
    eval_episodes: Option<usize>,
    /// Local servers to evaluate on (default: one per core).
    #[arg(long)]
    local_servers: Option<usize>,
    /// Only these rows (keys, comma-separated: script, act_t1_k5, mact_t5_k5, ... still), their
    /// networks run in the order given. A row trained with several seeds brings its other seeds
    /// (`KEY_seed1`, ...; their networks trained where absent); a seed's own key brings only it.
    #[arg(long, value_delimiter = ',')]
    rows: Vec<String>,
    /// Only these settings (raster_1, contour_1, raster_5), run in the order given.
    #[arg(long, value_delimiter = ',')]
    columns: Vec<String>,
    /// Where each finished cell's small files (report.json; the run's config.json, metrics.csv,
    /// state and best.json) are copied, to be committed: the table survives a lost machine and
    /// parts run elsewhere merge. Default docs/results/PRESET[-ema][-equal-steps] (none for --quick).
    #[arg(long)]
    archive: Option<PathBuf>,
    /// Keep no archive.
    #[arg(long, conflicts_with = "archive")]
    no_archive: bool,
    /// The equal-steps table: every network row (not the expert nor the still policy) trained
    /// for ACT's step count instead of its share of the compute, in its own working folder
    /// (out/reproduce-PRESET-equal-steps) and archive (docs/results/PRESET-equal-steps). The
    /// whole table's docs/RESULTS.md shows it beside the equal-compute one.
    #[arg(long)]
    equal_steps: bool,
    /// Train every network with a moving average of its weights of this decay at most, the
    /// average validated, kept and its last weights evaluated (0: none, every network evaluating
    /// its best weights by validation). Default: the recipe's rows average with 0.999, the
    /// paper's rows do not. Given, in its own working folder and archive (`-ema` after
    /// PRESET above 0, `-constant` at 0: out/reproduce-cpu-ema, docs/results/cpu-ema).
    #[arg(long)]
    ema_decay: Option<f64>,
    #[command(flatten)]
    idle: super::IdleTailArgs,
    /// Run shard I of N of the plan's units (each setting's networks, in the order they run: unit
    /// i belongs to shard i % N), N processes sharing one working folder and archive; also read
    /// from JOB_COMPLETION_INDEX / JOB_COMPLETION_COUNT (Kubernetes Indexed Job) or
    /// SLURM_ARRAY_TASK_ID / _COUNT. Each shard rewrites the table from every report present, so
    /// the last to finish (or `--table-only` after all) writes the whole of it.
    #[arg(long)]
    shard: Option<String>,
    /// Measure the training rates the equal-compute budgets come from on this machine (nothing
    /// else may run meanwhile), keep them in the archive (`rates.json`, which later runs take
    /// the budgets from) and stop.
    #[arg(long, conflicts_with = "table_only")]
    measure_rates: bool,
    /// Optimizer steps per network measured by --measure-rates.
    #[arg(long, default_value_t = 150)]
    rate_steps: u64,
    /// Only write the table from the reports present (working folder, then archive); run nothing.
    #[arg(long)]
    table_only: bool,
}

pub fn run(a: Args) -> super::Result {
    let mut plan = Plan::new(a.preset, a.quick);
    plan.select(&a.rows, &a.columns)?;
    // The budgets' rates: the archive's when it keeps them (the equal-steps table and the quick
    // subset, which keeps no archive, read the table's), else those the archived tables
    // trained with.
    let table_archive = Plan::new(a.preset, false).archive;
    let rates_archive = if a.no_archive { None } else { a.archive.clone().or(plan.archive.clone()).or(table_archive) };
    if let Some(rates) = rates_archive.as_deref().map(Rates::load).transpose()?.flatten() {
        plan.rates = rates;
    }
    if let Some(m) = a.budget_minutes {
        plan.set_budget_minutes(m)?;
    }
    if let Some(n) = a.eval_episodes {
        plan.set_eval_episodes(n)?;
    }
    if a.equal_steps {
        plan.set_equal_steps()?;
    }
    if let Some(d) = a.ema_decay {
        plan.set_ema_decay(d)?;
    }
    plan.trim_idle = a.idle.trim();
    plan.shard = mact::eval::part::Shard::resolve(a.shard.as_deref())?;
    if let Some(dir) = a.archive {
        plan.archive = Some(dir);
    }
    if a.no_archive {
        plan.archive = None;
    }
    let out = a.out.unwrap_or_else(|| plan.default_out());
    let results = a.results.unwrap_or_else(|| plan.default_results(&out));
    if a.measure_rates {
        let archive = rates_archive.ok_or("invalid `--measure-rates` with `--no-archive`: the rates are kept in an archive (`--archive DIR`, by default the table's)")?;
        let servers = Servers::from_flags(&[], a.local_servers)?;
        let rates = mact::reproduce::run::measure_rates(
            &plan,
            &Layout(out),
            &servers.addresses,
            &Device::default(),
            a.rate_steps,
        )?;
        let file = Rates::file(&archive);
        std::fs::create_dir_all(&archive)?;
        mact::files::atomic_write(&file, serde_json::to_string_pretty(&rates)?.as_bytes())?;
        println!("rates in {}: {rates:?}", file.display());
        return Ok(());
    }
    if a.table_only {
        let table = mact::reproduce::run::write_results(&plan, &Layout(out), &results)?;
        println!("{table}\ntable in {}", results.display());
        return Ok(());
    }
    let servers = Servers::from_flags(&[], a.local_servers)?;
    let start = std::time::Instant::now();
    let table =
        mact::reproduce::run::reproduce(&plan, &Layout(out.clone()), &servers.addresses, &results, &Device::default())?;
    println!("\n{table}");
    println!(
        "table in {}; datasets, runs, reports and pictures in {} ({:.1} min this session)",
        results.display(),
        out.display(),
        start.elapsed().as_secs_f64() / 60.0
    );
    Ok(())
}
