//! `mact bench`.

use burn::prelude::Device;
use mact::bench::{BenchResult, policy_latency, train_rate};

#[derive(clap::Args)]
pub struct Args {
    /// Optimizer steps measured per training configuration.
    #[arg(long, default_value_t = 8)]
    steps: usize,
    /// Policy steps measured per T.
    #[arg(long, default_value_t = 50)]
    policy_steps: usize,
    /// The T values to measure.
    #[arg(long = "T", value_delimiter = ',', default_values_t = [1, 5, 15])]
    history: Vec<usize>,
    /// One JSON object per measurement.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> super::Result {
    let device = Device::default();
    for &history in &a.history {
        for batching in ["naive", "shared", "adjacent-pairs"] {
            print(&train_rate(history, batching, a.steps, &device), a.json);
        }
    }
    for &history in &a.history {
        print(&policy_latency(history, a.policy_steps, &device), a.json);
    }
    Ok(())
}

fn print(r: &BenchResult, json: bool) {
    if json {
        println!("{}", serde_json::to_string(r).expect("bench results serialise"));
    } else if let Some(rate) = r.samples_per_s {
        println!(
            "train  T={:<2} {:<15} {rate:7.1} samples/s  ({:.0} frames/batch through the backbone)",
            r.history,
            r.batching,
            r.frames_per_batch.unwrap_or(0.0)
        );
    } else {
        println!("policy T={:<2} {:>7.1} ms/step", r.history, r.ms_per_step.unwrap_or(0.0));
    }
}
