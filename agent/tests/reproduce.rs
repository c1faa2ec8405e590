//! `mact reproduce` end to end on a miniature plan: collect, train, evaluate, write the table;
//! a second call resumes and keeps every finished stage; two shards in two processes over one
//! working folder make the table one process makes.

use burn::prelude::Device;
use mact::learn::config::Preset;
use mact::reproduce::layout::Layout;
use mact::reproduce::plan::Plan;
use mact::reproduce::run::reproduce;
use mact::run::RunDir;
mod common;

use common::{server, temp_dir};

#[test]
fn a_miniature_table_is_made_and_a_rerun_keeps_every_stage() {
    let root = temp_dir("reproduce");
    let mut plan = Plan::new(Preset::Cpu, true);
    plan.rows = vec!["script", "act_t1_k5", "still", "act_t1_k5_dagger", "act_t1_k5_seed1"];
    (plan.dagger_rounds, plan.dagger_episodes, plan.dagger_val_episodes) = (1, 1, 2);
    (plan.demonstrations, plan.eval_episodes, plan.image_size, plan.budget_minutes) = (2, 2, 64, 0.02);
    (plan.rollout_checks, plan.rollout_episodes) = (2, 2);
    let archive = root.join("archive");
    plan.archive = Some(archive.clone());
    let results = root.join("RESULTS.md");
    let servers = [server().to_string()];
    let table = reproduce(&plan, &Layout(root.clone()), &servers, &results, &Device::flex()).unwrap();
    assert_eq!(std::fs::read_to_string(&results).unwrap(), table);
    for row in ["| Script | - | - | - | - | 9", "| ACT | 1 | 5 | ✗ | ✗ | ", "| Stay still (floor) |"] {
        assert!(table.contains(row), "{row:?} missing from\n{table}");
    }
    assert!(table.contains("(88.1)") && table.contains("(28.1)"), "the paper's figures beside ours:\n{table}");
    // ACT's two seeds are two networks, shown as one row: their mean, the range of their means.
    assert!(RunDir(root.join("runs/act_t1_k5_seed1-raster_1")).state().is_some());
    let act = table.lines().find(|l| l.starts_with("| ACT | 1 | 5 |")).unwrap();
    assert!(act.contains(", 2 seeds) [") && table.matches("| ACT | 1 | 5 |").count() == 1, "{table}");
    assert!(!table.contains("pending"), "{table}");
    assert!(table.contains("- Raster, 1 tissue: needs ACT and MACT rows."), "{table}");
    // DAgger from the ACT row's network, in a table of its own with its rounds and compute.
    assert!(table.contains("## Interactive imitation (DAgger)"), "{table}");
    assert!(table.contains("| ACT + DAgger | ✗ | ") && !table.contains("| ACT + DAgger | - |"), "{table}");
    assert!(table.contains("| act_t1_k5_dagger | raster_1 | "), "{table}");
    assert!(table.contains("- Raster, 1 tissue: best DAgger row (act_t1_k5_dagger)"), "{table}");
    let dagger = mact::dagger::DaggerDir(root.join("dagger/act_t1_k5_dagger-raster_1")).load().unwrap().unwrap();
    assert_eq!(dagger.rounds.len(), 1);
    // A network's training and a DAgger run are timed by their own clocks, which count every
    // part that a session's end cut off and a later one resumed, not by the last invocation.
    let times = mact::reproduce::layout::Times::load(&archive.join("wall_times.json")).unwrap();
    let rounds: f64 = dagger.rounds.iter().map(|x| x.seconds()).sum();
    assert_eq!(times.stages["dagger act_t1_k5_dagger-raster_1"], rounds);
    let trained = RunDir(root.join("runs/act_t1_k5-raster_1")).state().unwrap().seconds;
    assert_eq!(times.stages["train act_t1_k5-raster_1"], trained);
    // Every network trains on independent windows with validation rollouts over its budget.
    let row = |key: &str| mact::reproduce::table::ROWS.iter().find(|r| r.key == key).unwrap();
    let column = &mact::reproduce::table::COLUMNS[1];
    let layout = Layout(root.clone());
    for key in ["mact_t5_k5", "act_t1_k5"] {
        let config = mact::reproduce::layout::row_config(&plan, &layout, row(key), column, 10);
        assert_eq!((config.window_group, config.rollout_every), (1, 5), "{key}");
    }
    let run = RunDir(root.join("runs/act_t1_k5-raster_1"));
    let steps = run.state().unwrap().step;
    assert_eq!(steps, plan.act_steps());
    // The rollout scores are in the log, the best weights kept and evaluated, and the table says so.
    let best = run.best_record().expect("best weights by validation rollouts");
    assert!(best.step >= 1 && best.step <= steps && best.episodes == 2, "{best:?}");
    let logged: Vec<f64> =
        mact::run::metrics::read(&run.metrics()).unwrap().iter().filter_map(|r| r.rollout_score).collect();
    assert!(logged.len() >= 2 && logged.iter().any(|s| (s - best.score).abs() < 1e-3), "{logged:?} vs {best:?}");
    let part = mact::eval::report::read_part(&root.join("eval/act_t1_k5-raster_1")).unwrap();
    assert!(part.job.weights.as_deref().is_some_and(|w| w.starts_with("best (step")), "{:?}", part.job.weights);
    let report = root.join("eval/act_t1_k5-raster_1/report.json");
    let modified = std::fs::metadata(&report).unwrap().modified().unwrap();
    assert!(root.join("eval/script-raster_1/pictures/episode_000_wrist.gif").exists());

    // A DAgger run finished before a default changed (here its retraining rate and the still
    // labels it skips, as a run from before `lr_scale` and `skip_still_labels` existed reads)
    // is kept as it ran, and the table says at which rate and that it trained on still labels.
    let state_file = root.join("dagger/act_t1_k5_dagger-raster_1/dagger.json");
    let mut saved: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state_file).unwrap()).unwrap();
    assert_eq!(saved["plan"]["lr_scale"], mact::dagger::DEFAULT_LR_SCALE);
    assert_eq!(saved["plan"]["skip_still_labels"], true);
    assert!(table.contains("| skipped |"), "{table}");
    for old in ["lr_scale", "skip_still_labels"] {
        saved["plan"].as_object_mut().unwrap().remove(old);
    }
    std::fs::write(&state_file, saved.to_string()).unwrap();
    let table = table
        .replace(&format!("| {} x ", mact::dagger::DEFAULT_LR_SCALE), "| 1 x ")
        .replace("| skipped |", "| trained |");

    // Rerun: nothing is redone, the table is the same but for the wall time it reports, and
    // the kept stages add no time (the archive's file stays as it was).
    let times = [Layout(root.clone()).times(), Layout(archive.clone()).times()];
    let times_before = times.clone().map(|t| std::fs::read_to_string(t).unwrap());
    let again = reproduce(&plan, &Layout(root.clone()), &servers, &results, &Device::flex()).unwrap();
    assert_eq!(times.map(|t| std::fs::read_to_string(t).unwrap()), times_before, "kept stages timed");
    assert!(again.contains("| 1 x 1e-4 |") && again.contains("| trained |"), "{again}");
    assert_eq!(run.state().unwrap().step, steps);
    assert_eq!(std::fs::metadata(&report).unwrap().modified().unwrap(), modified, "the report was kept");
    let strip = |t: &str| {
        t.lines().filter(|l| !l.starts_with("Machine:") && !l.contains(" min |")).collect::<Vec<_>>().join("\n")
    };
    assert_eq!(strip(&again), strip(&table));
    // A kept network trained on another recipe is not passed off as this plan's: the plan that
    // trains on idle tails stops at it, naming the run and the switch.
    assert!(plan.trim_idle, "the quick plan trims idle tails by default");
    let mut untrimmed = plan.clone();
    untrimmed.trim_idle = false;
    let error = reproduce(&untrimmed, &Layout(root.clone()), &servers, &results, &Device::flex()).unwrap_err();
    let message = error.to_string();
    assert!(message.contains("act_t1_k5-raster_1") && message.contains("trim_idle"), "{message}");
    assert_eq!(run.state().unwrap().step, steps, "the run is left as it was");

    // The archive holds every cell's report and each network's small files, no weights; with
    // the working folder's runs and reports lost, the table is the same.
    let reports =
        ["script", "still", "act_t1_k5", "act_t1_k5_dagger"].map(|r| format!("eval/{r}-raster_1/report.json"));
    let run_files = ["config.json", "metrics.csv", "checkpoint/state.json", "best/best.json"]
        .map(|f| format!("runs/act_t1_k5-raster_1/{f}"));
    for file in reports.iter().chain(&run_files) {
        assert!(archive.join(file).exists(), "{file} not archived");
    }
    assert!(!archive.join("runs/act_t1_k5-raster_1/checkpoint/model.bpk").exists());
    assert!(archive.join("dagger/act_t1_k5_dagger-raster_1/dagger.json").exists());
    std::fs::remove_dir_all(root.join("eval")).unwrap();
    std::fs::remove_dir_all(root.join("runs")).unwrap();
    std::fs::remove_dir_all(root.join("dagger")).unwrap();
    let restored = mact::reproduce::run::write_results(&plan, &Layout(root.clone()), &results).unwrap();
    assert_eq!(strip(&restored), strip(&table));
    // So a fresh machine redoes none of the archived cells: no network trains, no DAgger runs,
    // nothing is evaluated again.
    let fresh = reproduce(&plan, &Layout(root.clone()), &servers, &results, &Device::flex()).unwrap();
    assert_eq!(strip(&fresh), strip(&table));
    for stage in ["runs", "eval", "dagger"] {
        assert!(!root.join(stage).exists(), "{stage} redone for archived cells");
    }
    // A DAgger run in the working folder that is not the archive's (here: its rounds rerun to
    // other scores) makes the archive's report of its rows stale: they are pending.
    let rerun = root.join("dagger/act_t1_k5_dagger-raster_1");
    std::fs::create_dir_all(&rerun).unwrap();
    let mut other: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(archive.join("dagger/act_t1_k5_dagger-raster_1/dagger.json")).unwrap(),
    )
    .unwrap();
    other["rounds"][0]["val_score"] = serde_json::json!(-5.0);
    std::fs::write(rerun.join("dagger.json"), other.to_string()).unwrap();
    let stale = mact::reproduce::run::write_results(&plan, &Layout(root.clone()), &results).unwrap();
    let dagger_row = stale.lines().find(|l| l.starts_with("| ACT + DAgger |")).expect("ACT + DAgger's row");
    assert!(dagger_row.contains("pending"), "{stale}");
    std::fs::remove_dir_all(root.join("dagger")).unwrap();
    // An archived cell is a plan's only on the recipe it was trained on.
    let other_recipe = mact::reproduce::run::write_results(&untrimmed, &Layout(root.clone()), &results).unwrap();
    let act_row = other_recipe.lines().find(|l| l.starts_with("| ACT | 1 | 5 |")).expect("ACT's row");
    assert!(act_row.contains("pending"), "{other_recipe}");
    // and neither its budget nor its DAgger rounds are taken from that network.
    let budget = format!("| act_t1_k5 | raster_1 | 0 / {steps} | 0 | - | - | not trained yet | - |");
    assert!(other_recipe.contains(&budget), "{other_recipe}");
    assert!(!other_recipe.contains("| act_t1_k5_dagger | raster_1 | "), "{other_recipe}");
    // A working folder of another name reads the same archive: a part run elsewhere with its
    // own --out merges.
    let other = root.join("elsewhere");
    let elsewhere = mact::reproduce::run::write_results(&plan, &Layout(other.clone()), &results).unwrap();
    // The same table, but for the working folder its commands name.
    let elsewhere = elsewhere.replace(&other.display().to_string(), &root.display().to_string());
    assert_eq!(strip(&elsewhere), strip(&table));
    // Without the archive those cells are pending.
    plan.archive = None;
    let lost = mact::reproduce::run::write_results(&plan, &Layout(root.clone()), &results).unwrap();
    assert!(lost.contains("pending"), "{lost}");
    // and the budgets say its network is not trained yet, not that its last weights were used.
    assert!(lost.contains(&budget), "{lost}");

    // The equal-steps table: ACT with K = 20 retrained for ACT's (K = 5) steps, in the working
    // folder beside this one, and shown by the whole table beside the equal-compute cells.
    let mut full = plan.clone();
    (full.quick, full.rows, full.archive) = (false, vec!["act_t1_k5"], Some(archive.clone()));
    let mut twin = full.clone();
    twin.rows = vec!["act_t1_k20"];
    twin.set_equal_steps().unwrap();
    let beside = root.with_file_name(format!("{}-equal-steps", root.file_name().unwrap().to_string_lossy()));
    reproduce(&twin, &Layout(beside.clone()), &servers, &beside.join("RESULTS.md"), &Device::flex()).unwrap();
    let k20 = RunDir(beside.join("runs/act_t1_k20-raster_1")).state().unwrap().step;
    assert_eq!(k20, steps, "ACT's step count");
    assert_ne!(k20, full.steps(&mact::reproduce::table::net(1, 20, false, false)), "not its compute's");
    let table = mact::reproduce::run::write_results(&full, &Layout(root.clone()), &results).unwrap();
    let section = &table[table.find("## At equal optimizer steps").expect("the equal-steps section")..];
    assert!(section.contains("--equal-steps"), "{section}");
    let k20_row = section.lines().find(|l| l.starts_with("| ACT (K = 20")).expect("its row");
    assert!(!k20_row.contains("pending") && k20_row.contains(" ± "), "{k20_row}");
    assert!(section.contains(&format!("| act_t1_k20 | raster_1 | {k20} / {k20} |")), "{section}");
    assert!(section.contains("- Raster, 1 tissue: MACT T = 5 over ACT (chunk execution): pending."), "{section}");
    assert!(archive.with_file_name("cpu-equal-steps").join("eval/act_t1_k20-raster_1/report.json").exists());
    std::fs::remove_dir_all(beside).unwrap();
    std::fs::remove_dir_all(root).unwrap();
}

/// The committed `docs/RESULTS.md` is what the generator makes from the committed archives
/// (and their hand-written notes) as they stand, so a reader never sees a stale or hand-edited
/// table. Left out of the comparison: lines naming the working folder (its path is the
/// writer's) and the progress of a network the archive does not have yet.
/// The miniature plan the sharding test runs: the expert, ACT and the still policy on raster.
fn shard_plan(root: &std::path::Path) -> Plan {
    let mut plan = Plan::new(Preset::Cpu, true);
    plan.rows = vec!["script", "act_t1_k5", "still"];
    (plan.demonstrations, plan.eval_episodes, plan.image_size, plan.budget_minutes) = (2, 2, 64, 0.02);
    (plan.rollout_checks, plan.rollout_episodes) = (1, 2);
    plan.archive = Some(root.join("archive"));
    plan
}

#[test]
fn two_shards_in_two_processes_make_the_table_one_process_makes() {
    // A child process: run the shard it was given over the shared folder, then stop.
    if let (Ok(shard), Ok(root), Ok(server)) =
        (std::env::var("MACT_TEST_SHARD"), std::env::var("MACT_TEST_ROOT"), std::env::var("MACT_TEST_SERVER"))
    {
        let root = std::path::PathBuf::from(root);
        let mut plan = shard_plan(&root);
        plan.shard = mact::eval::part::Shard::parse(&shard).unwrap();
        reproduce(&plan, &Layout(root.join("work")), &[server], &root.join("RESULTS.md"), &Device::flex()).unwrap();
        return;
    }
    let base = temp_dir("reproduce-shards");
    let (whole_root, sharded_root) = (base.join("whole"), base.join("sharded"));
    let servers = [server().to_string()];
    let plan = shard_plan(&whole_root);
    let results = whole_root.join("RESULTS.md");
    let whole = reproduce(&plan, &Layout(whole_root.join("work")), &servers, &results, &Device::flex()).unwrap();
    // The units alternate between the shards: the expert and the still policy in one, ACT in
    // the other, both needing the same demonstrations.
    let units: Vec<String> = plan.units().into_iter().map(|(c, n)| format!("{c}/{n}")).collect();
    assert_eq!(units, ["raster_1/script", "raster_1/act_t1_k5", "raster_1/still"]);
    let children: Vec<_> = ["0/2", "1/2"]
        .iter()
        .map(|shard| {
            std::process::Command::new(std::env::current_exe().unwrap())
                .args(["two_shards_in_two_processes_make_the_table_one_process_makes", "--exact", "--nocapture"])
                .env("MACT_TEST_SHARD", shard)
                .env("MACT_TEST_ROOT", &sharded_root)
                .env("MACT_TEST_SERVER", server())
                .output()
                .unwrap()
        })
        .collect();
    for child in &children {
        assert!(child.status.success(), "a shard failed: {}", String::from_utf8_lossy(&child.stderr));
    }
    // Each shard ran only its own units.
    let shard_log = |i: usize| String::from_utf8_lossy(&children[i].stdout).into_owned();
    assert!(!shard_log(0).contains("train act_t1_k5"), "{}", shard_log(0));
    assert!(shard_log(1).contains("train act_t1_k5") && !shard_log(1).contains("evaluate script"), "{}", shard_log(1));
    let merged = mact::reproduce::run::write_results(
        &shard_plan(&sharded_root),
        &Layout(sharded_root.join("work")),
        &sharded_root.join("RESULTS.md"),
    )
    .unwrap();
    // The same table, but for the folders it names and the wall times it reports.
    let strip = |t: &str, root: &std::path::Path| {
        t.replace(&root.display().to_string(), "ROOT")
            .lines()
            .filter(|l| !l.starts_with("Machine:") && !l.contains(" min |"))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert!(!merged.contains("pending"), "{merged}");
    assert_eq!(strip(&merged, &sharded_root), strip(&whole, &whole_root));
    std::fs::remove_dir_all(base).unwrap();
}

#[test]
fn measured_rates_put_longer_memories_and_depth_at_a_higher_cost() {
    let root = temp_dir("reproduce-rates");
    let plan = shard_plan(&root);
    let servers = [server().to_string()];
    let rates =
        mact::reproduce::run::measure_rates(&plan, &Layout(root.join("work")), &servers, &Device::flex(), 4).unwrap();
    assert_eq!(rates.by_history.iter().map(|x| x.0).collect::<Vec<_>>(), [1, 5, 15, 30]);
    let r: Vec<f64> = rates.by_history.iter().map(|x| x.1).collect();
    assert!(r[0] > r[2] && r[2] > r[3], "longer memories train fewer windows per second: {r:?}");
    assert!(rates.depth_cost > 1.0, "a second backbone costs: {rates:?}");
    assert!(rates.untracked_cost < 1.0, "memory frames without gradients cost less: {rates:?}");
    assert!(rates.measured.starts_with("20") && rates.measured.contains(", "), "{}", rates.measured);
    // A plan on them budgets ACT at its measured rate.
    let measured = Plan { rates: rates.clone(), ..Plan::new(Preset::Cpu, false) };
    assert_eq!(measured.act_steps(), mact::reproduce::plan::budget_steps(Preset::Cpu, 10.0, r[0]));
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn the_committed_results_are_generated_from_the_committed_archive() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let docs = repo.join("docs");
    let mut plan = Plan::new(Preset::Cpu, false);
    plan.archive = Some(docs.join("results/cpu"));
    // The budgets come from the rates the archive keeps, as `mact reproduce` takes them.
    if let Some(rates) = mact::reproduce::plan::Rates::load(&docs.join("results/cpu")).unwrap() {
        plan.rates = rates;
    }
    let no_working_folder = temp_dir("results-doc");
    let layout = Layout(no_working_folder.clone());
    let times = mact::reproduce::layout::Times::load(&docs.join("results/cpu/wall_times.json")).unwrap();
    let generated = mact::reproduce::markdown::results_markdown(&plan, &layout, &times, &docs);
    let generated = generated.replace(&format!("{}/", repo.display()), "");
    let committed = std::fs::read_to_string(docs.join("RESULTS.md")).unwrap();
    let (generated, committed): (Vec<&str>, Vec<&str>) = (generated.lines().collect(), committed.lines().collect());
    assert_eq!(
        generated.len(),
        committed.len(),
        "docs/RESULTS.md is stale: rerun `mact reproduce --preset cpu --table-only`"
    );
    let working = no_working_folder.file_name().unwrap().to_string_lossy().into_owned();
    for (i, (g, c)) in generated.iter().zip(&committed).enumerate() {
        if g.contains(&working) || g.ends_with("| not trained yet | - |") {
            continue;
        }
        assert_eq!(g, c, "docs/RESULTS.md line {} is stale: rerun `mact reproduce --preset cpu --table-only`", i + 1);
    }
}

/// The committed recipe-ablation tables are what `mact ablation-table` makes from their reports.
#[test]
fn the_committed_ablation_tables_are_generated_from_their_reports() {
    let docs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs");
    let mut tables: Vec<String> = std::fs::read_dir(&docs)
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.strip_prefix("ablation-")?.strip_suffix(".md").map(String::from))
        .collect();
    tables.sort();
    assert!(tables.len() >= 2, "the raster and contour ablations at least: {tables:?}");
    for task in tables {
        let generated = mact::reproduce::ablation::table(&docs.join("results/ablation").join(&task)).unwrap();
        let committed = std::fs::read_to_string(docs.join(format!("ablation-{task}.md"))).unwrap();
        assert_eq!(
            generated, committed,
            "docs/ablation-{task}.md is stale: mact ablation-table docs/results/ablation/{task} > docs/ablation-{task}.md"
        );
    }
}
