//! `mact bench`.

use burn::prelude::Device;
use mact::bench::{BenchResult, Network, policy_latency, pytorch, train_rate};
use mact::learn::model::resnet::ResNetConfig;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Optimizer steps measured per training configuration.
    #[arg(long, alias = "steps", default_value_t = 8)]
    train_steps: usize,
    /// Policy steps measured per T.
    #[arg(long, default_value_t = 50)]
    policy_steps: usize,
    /// The T values to measure.
    #[arg(long = "T", value_delimiter = ',', default_values_t = [1, 5, 15])]
    history: Vec<usize>,
    /// Steps between memory frames (T > 1): T frames span (T - 1) x stride + 1 steps.
    #[arg(long, default_value_t = 1)]
    frame_stride: usize,
    /// Train the backbone through each window's current frame only (T > 1): memory frames run
    /// forward without gradients.
    #[arg(long)]
    no_memory_grad: bool,
    /// Side of the images the network sees (default: the preset's 64).
    #[arg(long)]
    input_size: Option<usize>,
    /// ResNet stages kept, 1-4 (default: the preset's 4; 3 gives 64 px a 4 x 4 feature map).
    #[arg(long)]
    backbone_stages: Option<usize>,
    /// Add a depth backbone, as `mact train --depth` does.
    #[arg(long)]
    depth: bool,
    /// Also update a moving average of the weights of this decay after each training step, as
    /// `mact train --ema-decay` does (0: none), to measure what it adds to a step.
    #[arg(long, default_value_t = 0.0)]
    ema_decay: f64,
    /// Data-parallel training workers to measure (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = [2])]
    workers: Vec<usize>,
    /// Beside each of our figures, the PyTorch twin's (same network, batch, data sizes, 2
    /// threads; independent windows, no shared frames, no augmentation on either side),
    /// interleaved, and the ratio.
    #[arg(long)]
    vs_pytorch: bool,
    /// Python with torch for --vs-pytorch (scripts/setup-pytorch.sh makes it).
    #[arg(long, default_value = ".venv-torch/bin/python")]
    python: PathBuf,
    /// The twin.
    #[arg(long, default_value = "scripts/pytorch_twin.py")]
    twin: PathBuf,
    /// With --vs-pytorch: pairs of (ours, the twin's) measurements per figure, back to back, and
    /// the median of their ratios (this machine's speed drifts by up to 2x within a minute, so
    /// one pair can mislead).
    #[arg(long, alias = "rounds", default_value_t = 1)]
    repeats: usize,
    /// One JSON object per measurement.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> super::Result {
    let device = Device::default();
    let batchings: &[&str] = if a.vs_pytorch { &["naive"] } else { &["naive", "shared", "adjacent-pairs"] };
    // The twin builds its batches without augmentation; alone, ours is measured as training runs.
    let augmented = !a.vs_pytorch;
    let rounds = if a.vs_pytorch { a.repeats.max(1) } else { 1 };
    if a.frame_stride == 0 {
        return Err("invalid `--frame-stride` 0: at least 1".into());
    }
    if !(0.0..1.0).contains(&a.ema_decay) {
        return Err(format!("invalid `--ema-decay` {}: in [0, 1)", a.ema_decay).into());
    }
    if let Some(n) = a.backbone_stages {
        ResNetConfig::checked_stages(n)?;
    }
    if a.input_size == Some(0) {
        return Err("invalid `--input-size` 0: at least 1".into());
    }
    if a.vs_pytorch && (a.input_size.is_some() || a.backbone_stages.is_some() || a.depth) {
        return Err("`--vs-pytorch` measures the preset's network: leave out `--input-size`, `--backbone-stages` \
                    and `--depth`"
            .into());
    }
    let (input_size, backbone_stages, depth) = (a.input_size, a.backbone_stages, a.depth);
    let network = |history: usize| match history {
        1 => Network { history, frame_stride: 1, grad: true, input_size, backbone_stages, depth },
        _ => Network {
            history,
            frame_stride: a.frame_stride,
            grad: !a.no_memory_grad,
            input_size,
            backbone_stages,
            depth,
        },
    };
    for &history in &a.history {
        for &workers in &a.workers {
            for batching in batchings {
                let mut ratios = Vec::with_capacity(rounds);
                for _ in 0..rounds {
                    let ours =
                        train_rate(network(history), batching, a.train_steps, workers, augmented, a.ema_decay, &device);
                    print(&ours, a.json);
                    if a.vs_pytorch {
                        ratios.push(compare(
                            &ours,
                            &pytorch(&a.python, &a.twin, "train", history, a.train_steps)?,
                            a.json,
                        ));
                    }
                }
                summarise("train", history, &ratios, a.json);
            }
        }
    }
    for &history in &a.history {
        let mut ratios = Vec::with_capacity(rounds);
        for _ in 0..rounds {
            let ours = policy_latency(network(history), a.policy_steps, &device);
            print(&ours, a.json);
            if a.vs_pytorch {
                ratios.push(compare(&ours, &pytorch(&a.python, &a.twin, "policy", history, a.policy_steps)?, a.json));
            }
        }
        summarise("policy", history, &ratios, a.json);
    }
    Ok(())
}

/// The median of more than one round's ratios, with their range.
fn summarise(what: &str, history: usize, ratios: &[f64], json: bool) {
    if ratios.len() < 2 {
        return;
    }
    let mut sorted = ratios.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    let median = if n % 2 == 1 { sorted[n / 2] } else { (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0 };
    if json {
        let v = serde_json::json!({"what": "median_ratio", "of": what, "history": history, "rounds": n, "ours_over_pytorch": median, "min": sorted[0], "max": sorted[n - 1]});
        println!("{v}");
    } else {
        println!(
            "{what:<6} T={history:<2} median ours / PyTorch over {n} rounds {median:.2}x (range {:.2}-{:.2})",
            sorted[0],
            sorted[n - 1]
        );
    }
}

/// Prints the twin's figure and ours as a multiple of it (training: our rate / theirs; policy:
/// their latency / ours, so above 1 is faster for both), and returns that ratio.
fn compare(ours: &BenchResult, theirs: &BenchResult, json: bool) -> f64 {
    print(theirs, json);
    let ratio = match (ours.samples_per_s, theirs.samples_per_s, ours.ms_per_step, theirs.ms_per_step) {
        (Some(a), Some(b), ..) => a / b,
        (_, _, Some(a), Some(b)) => b / a,
        _ => f64::NAN,
    };
    if json {
        let v = serde_json::json!({"what": "ratio", "of": ours.what, "history": ours.history, "workers": ours.workers, "ours_over_pytorch": ratio});
        println!("{v}");
    } else {
        println!("       T={:<2} ours / PyTorch {ratio:.2}x", ours.history);
    }
    ratio
}

fn print(r: &BenchResult, json: bool) {
    let who = if r.what.starts_with("pytorch") { "pytorch" } else { "ours" };
    if json {
        println!("{}", serde_json::to_string(r).expect("bench results serialise"));
    } else if let Some(rate) = r.samples_per_s {
        let cores = r.cores.map(|c| format!(", {c:.2} cores busy")).unwrap_or_default();
        println!(
            "train  {who:<7} T={:<2} {:<26} {:<15} workers {} {rate:7.1} samples/s  ({:.0} frames/batch through the backbone{cores})",
            r.history,
            memory_label(r),
            r.batching,
            r.workers,
            r.frames_per_batch.unwrap_or(0.0)
        );
    } else {
        let span = format!("span {} {}px {s}x{s}", r.span, r.input_size, s = r.feature_side);
        println!("policy {who:<7} T={:<2} {span:<18} {:>7.1} ms/step", r.history, r.ms_per_step.unwrap_or(0.0));
    }
}

/// "span 13", with "untracked" when the backbone trains through the current frame only, and
/// the input and feature map ("64px 2x2").
fn memory_label(r: &BenchResult) -> String {
    let untracked = if r.memory_grad || r.history == 1 { "" } else { " untracked" };
    let averaged = if r.ema_decay > 0.0 { " ema" } else { "" };
    let depth = if r.depth { " + depth" } else { "" };
    format!("span {}{untracked}{averaged} {}px {s}x{s}{depth}", r.span, r.input_size, s = r.feature_side)
}
