//! `mact dagger`.

use burn::prelude::Device;
use mact::dagger::{DaggerDir, DaggerPlan};
use mact::run::Weights;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The trained run to start from (its datasets are the demonstrations kept in training).
    #[arg(long)]
    run: PathBuf,
    /// Which of its weights round 0 starts from.
    #[arg(long, value_enum, default_value = "best")]
    weights: Weights,
    /// Working folder (dagger.json, rounds.csv, rounds.png, data/, round-RR/).
    #[arg(long)]
    out: PathBuf,
    /// Rounds.
    #[arg(long, default_value_t = 4)]
    rounds: usize,
    /// Labelled episodes per round.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Optimizer steps of retraining per round (warm-started).
    #[arg(long, alias = "steps", default_value_t = 1000)]
    retrain_steps: u64,
    /// Probability that the expert acts at a step in round 0.
    #[arg(long, default_value_t = mact::dagger::DEFAULT_BETA)]
    beta: f64,
    /// beta of round i: beta * beta_decay^i.
    #[arg(long, default_value_t = mact::dagger::DEFAULT_BETA_DECAY)]
    beta_decay: f64,
    /// Seed of the first DAgger episode (episode i: seed + i; disjoint from the demonstrations',
    /// validation's and evaluation's).
    #[arg(long, default_value_t = 5000)]
    seed: u64,
    #[command(flatten)]
    execution: super::ExecutionArgs,
    /// Retraining's learning rate as a share of the network's (a fresh optimizer at the full rate
    /// shakes a converged policy).
    #[arg(long, default_value_t = mact::dagger::DEFAULT_LR_SCALE)]
    lr_scale: f64,
    /// Validation episodes after each round (a run resumed with another number judges its
    /// finished rounds again).
    #[arg(long, default_value_t = mact::dagger::DEFAULT_VAL_EPISODES)]
    val_episodes: usize,
    /// Seed of the first validation episode.
    #[arg(long, default_value_t = 700)]
    val_seed: u64,
    /// Also validate each round with the temporal ensemble (at --ensemble-decay), for running
    /// the policy with it: the round it scores best is named beside the plan's.
    #[arg(long)]
    val_ensemble: bool,
    /// Servers to roll out on (host:port, comma-separated); none: local ones, one per core.
    #[arg(long, value_delimiter = ',')]
    servers: Vec<String>,
    /// Continue the run in --out where it stopped.
    #[arg(long)]
    resume: bool,
    /// Print the rounds as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> super::Result {
    let plan = DaggerPlan {
        rounds: a.rounds,
        episodes: a.episodes,
        steps: a.retrain_steps,
        beta: a.beta,
        beta_decay: a.beta_decay,
        seed: a.seed,
        execution: a.execution.execution()?,
        weights: a.weights,
        val_episodes: a.val_episodes,
        val_seed: a.val_seed,
        val_ensemble_decay: a.val_ensemble.then_some(a.execution.ensemble_decay),
        lr_scale: a.lr_scale,
        skip_still_labels: true,
    };
    mact::dagger::run(&a.run, &a.out, &plan, &a.servers, a.resume, !a.json, &Device::default())?;
    let dir = DaggerDir(a.out.clone());
    let state = dir.load()?.ok_or("no dagger.json written")?;
    if a.json {
        println!("{}", serde_json::to_string(&state)?);
    } else {
        let best = state.best_round().expect("at least one round");
        println!(
            "{}: {} rounds (rounds.csv, rounds.png); the policy is round {best}'s (best validation score {:.1}): \
             mact eval --policy {} --weights last",
            a.out.display(),
            state.rounds.len(),
            state.rounds[best].val_score,
            dir.round(best).0.display()
        );
        if let Some(te) = state.best_round_ensemble().filter(|_| plan.val_ensemble_decay.is_some()) {
            println!(
                "  with the temporal ensemble: round {te}'s (validation score {:.1}): mact eval --policy {} --weights last --execution ensemble --ensemble-decay {}",
                state.rounds[te].val_score_ensemble.unwrap_or(f64::NAN),
                dir.round(te).0.display(),
                a.execution.ensemble_decay
            );
        }
    }
    Ok(())
}
