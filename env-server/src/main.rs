//! `tissue-scan`: the TissueScan command line. Thin: parses the command line, sets up the process
//! (logging, allocator, headless Vulkan) and hands each command to its module in `commands/`.

mod commands;

use clap::{Parser, Subcommand};
use commands::{assets, bench, expert, figures, serve, snapshot};
use std::process::ExitCode;
use tissue_scan_server::logging::{self, LogFormat, LogLevel};

#[derive(Parser)]
#[command(
    name = "tissue-scan",
    version,
    about = "TissueScan: tissue-scanning simulator, renderer, scripted expert and gRPC server"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Regenerate the five tissue models (PLY meshes + PNG textures).
    Assets(assets::Args),
    /// Run the scripted expert in-process and print its mean score, coverage and penalty.
    Expert(expert::Args),
    /// Save the wrist RGB, wrist depth (16-bit PNG, millimetres, plus an 8-bit view of it) and
    /// overview images of an episode.
    Snapshot(snapshot::Args),
    /// Serve the environment over gRPC (tissuescan.v1, with health checking and reflection).
    Serve(serve::Args),
    /// Measure step() throughput with RGB-D rendering, in-process or over gRPC.
    Bench(bench::Args),
    /// Draw a plan-view figure (tissue, target region, expert path) per tissue and task.
    Figures(figures::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Before any thread exists (it may set an environment variable).
    commands::quiet_headless_vulkan();
    tissue_scan_core::render::keep_freed_memory();
    let (level, default, format) = match &cli.command {
        Command::Serve(args) => (args.log_level, LogLevel::Info, args.log_format),
        _ => (None, LogLevel::Warn, LogFormat::Text),
    };
    logging::init(level, default, format);
    let result = match cli.command {
        Command::Assets(args) => assets::run(args),
        Command::Expert(args) => expert::run(args),
        Command::Snapshot(args) => snapshot::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Figures(args) => figures::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("tissue-scan: {e}");
            ExitCode::FAILURE
        }
    }
}
