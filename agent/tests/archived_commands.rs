//! The command lines archived in `docs/results/` keep working: every `mact` command there (with
//! no shell placeholder) still parses, old flag spellings included, and one of them is replayed
//! as written.

use std::path::{Path, PathBuf};
use std::process::Command;

fn results() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/results")
}

fn markdown_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap().map(Result::unwrap) {
        let path = entry.path();
        if path.is_dir() {
            markdown_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "md") {
            out.push(path);
        }
    }
}

/// Every `mact ...` command line of the archive: whole lines of code blocks and inline code
/// spans, without trailing comments.
fn archived_commands() -> Vec<(PathBuf, String)> {
    let mut files = Vec::new();
    markdown_files(&results(), &mut files);
    let mut out = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        for line in text.lines() {
            let spans: Vec<&str> = if line.trim_start().starts_with("mact ") {
                vec![line.trim()]
            } else {
                // Spans closed on this line only (one that runs on to the next line is cut here).
                let segments: Vec<&str> = line.split('`').collect();
                let closed = segments.len() - 1 - (segments.len() - 1) % 2;
                segments[..closed].iter().skip(1).step_by(2).copied().filter(|s| s.starts_with("mact ")).collect()
            };
            for span in spans {
                let command = span.split(" #").next().unwrap().trim().to_string();
                out.push((file.clone(), command));
            }
        }
    }
    out
}

/// A placeholder stands for a value the reader picks (`$T`, `BASE`, `S`, `chunk|ensemble`).
fn has_placeholder(args: &[&str]) -> bool {
    args.iter().any(|a| {
        a.contains('$') || a.contains('|') || (a.chars().all(|c| c.is_ascii_uppercase() || c == '_') && a.len() < 8)
    })
}

#[test]
fn every_archived_command_line_still_parses() {
    let commands = archived_commands();
    let mut checked = 0;
    for (file, command) in &commands {
        let args: Vec<&str> = command.split_whitespace().skip(1).collect();
        // `--T T` and the like are placeholders; flags themselves must all exist.
        if has_placeholder(&args) || args.iter().any(|a| a.ends_with(',')) {
            continue;
        }
        // clap reads every argument before it answers --help, so an unknown flag or a value it
        // cannot parse fails here as it would in the real run.
        let out = Command::new(env!("CARGO_BIN_EXE_mact")).args(&args).arg("--help").output().unwrap();
        assert!(
            out.status.success(),
            "{}: `{command}` no longer parses: {}",
            file.display(),
            String::from_utf8_lossy(&out.stderr)
        );
        checked += 1;
    }
    assert!(checked >= 15, "only {checked} of {} archived commands were checked", commands.len());
}

/// The Table I archive's collection command, run as written (in a scratch folder, where its
/// relative `--out` lands), makes the 50-episode dataset.
#[test]
fn an_archived_collection_command_replays() {
    let command = archived_commands()
        .into_iter()
        .map(|(_, c)| c)
        .find(|c| c.starts_with("mact collect --task contour --tissue liver --episodes 50 --out out/reproduce-cpu/"))
        .expect("the archived Table I collection command");
    let scratch = std::env::temp_dir().join(format!("mact-archived-replay-{}", std::process::id()));
    std::fs::create_dir_all(&scratch).unwrap();
    let args: Vec<&str> = command.split_whitespace().skip(1).collect();
    let out = Command::new(env!("CARGO_BIN_EXE_mact")).args(&args).current_dir(&scratch).output().unwrap();
    assert!(out.status.success(), "`{command}`: {}", String::from_utf8_lossy(&out.stderr));
    let dataset = mact::demos::dataset::Dataset::open(&scratch.join("out/reproduce-cpu/data/contour_1")).unwrap();
    assert_eq!(dataset.episodes().len(), 50);
    let mean = dataset.episodes().iter().map(|e| e.score).sum::<f64>() / 50.0;
    assert!(mean > 95.0, "the expert's episodes score {mean:.1}");
    std::fs::remove_dir_all(scratch).unwrap();
}
