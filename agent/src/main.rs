//! `mact`: record demonstrations, train MACT / ACT on them, evaluate policies, benchmark,
//! reproduce Table I. Thin: parses the command line and hands each command to its module in
//! `commands/`.

mod commands;

use clap::{Parser, Subcommand};
use commands::{bench, collect, dagger, dataset, eval, reproduce, train};
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "mact", version, about = "MACT agent: record demonstrations, train, evaluate, benchmark")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record scripted-expert episodes through TissueScan servers (resumes an interrupted run).
    Collect(collect::Args),
    /// Train MACT (ACT with --T 1) on recorded demonstrations (resumable).
    Train(Box<train::Args>),
    /// Roll a policy out on held-out seeds through TissueScan servers.
    Eval(Box<eval::Command>),
    /// Training samples/s (naive vs shared-frame batches) and policy latency, cpu preset.
    Bench(bench::Args),
    /// The paper's Table I in our simulator: collect, train every row, evaluate, write the table
    /// (resumes where it stopped).
    Reproduce(reproduce::Args),
    /// Interactive imitation: roll a trained run out, label the visited states with the
    /// server's expert, retrain; R rounds (resumable).
    Dagger(Box<dagger::Args>),
    /// The recipe-ablation table of `scripts/ablate.sh`, made from the runs and reports in DIR.
    AblationTable {
        /// The ablation's folder (runs/, eval/), e.g. docs/results/ablation/raster.
        dir: std::path::PathBuf,
    },
    /// Inspect datasets.
    Dataset {
        #[command(subcommand)]
        command: dataset::Command,
    },
}

fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Command::Collect(args) => collect::run(args),
        Command::Train(args) => train::run(*args),
        Command::Eval(command) => eval::run(*command),
        Command::Bench(args) => bench::run(args),
        Command::Reproduce(args) => reproduce::run(args),
        Command::Dagger(args) => dagger::run(*args),
        Command::AblationTable { dir } => {
            mact::reproduce::ablation::table(&dir).map(|t| print!("{t}")).map_err(Into::into)
        }
        Command::Dataset { command } => dataset::run(command),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mact: {e}");
            ExitCode::FAILURE
        }
    }
}
