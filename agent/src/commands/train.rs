//! `mact train`.

use burn::prelude::Device;
use mact::eval::validation::ValidationRollouts;
use mact::learn::config::{LrSchedule, Preset, TrainConfig};
use mact::learn::data::windows::AugmentScope;
use mact::learn::model::resnet::{NormKind, ResNetConfig};
use mact::learn::training::{RolloutJudge, TrainOptions, prepare, train_judged};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder(s), comma-separated.
    #[arg(long, value_delimiter = ',', required = true)]
    data: Vec<PathBuf>,
    /// Run folder (config.json, checkpoint/, metrics.csv, loss.png).
    #[arg(long)]
    out: PathBuf,
    /// Starting point for every size.
    #[arg(long, value_enum, default_value = "cpu")]
    preset: Preset,
    /// T: frames of image history (1 = ACT).
    #[arg(long = "T", alias = "history", default_value_t = 5)]
    history: usize,
    /// K: predicted future positions.
    #[arg(long = "K", alias = "chunk", default_value_t = 5)]
    chunk: usize,
    /// Steps between consecutive memory frames: T frames span (T - 1) x stride + 1 steps.
    #[arg(long, default_value_t = 1)]
    frame_stride: usize,
    /// P: past tip positions as tokens of their own (0: none); cheap, no backbone.
    #[arg(long, default_value_t = 0)]
    position_history: usize,
    /// Steps between the past positions: they reach P x stride steps back.
    #[arg(long, default_value_t = 1)]
    position_stride: usize,
    /// Train the backbone through each window's current frame only: memory frames run forward
    /// without gradients.
    #[arg(long)]
    no_memory_grad: bool,
    /// Add a depth backbone.
    #[arg(long)]
    depth: bool,
    /// Leave out the temporal positional embedding (the PosEmb ablation).
    #[arg(long)]
    no_temporal_embedding: bool,
    /// Side of the images the network sees, recorded frames resized to it (default: the
    /// preset's; the environment keeps rendering at the recording's --image-size).
    #[arg(long)]
    input_size: Option<usize>,
    /// Token width d (default: the preset's).
    #[arg(long)]
    d_model: Option<usize>,
    /// Backbone width (default: the preset's).
    #[arg(long)]
    backbone_width: Option<usize>,
    /// ResNet stages kept, 1-4 (default: the preset's 4): each one fewer doubles the feature
    /// map's side (64 px: 2 x 2 with 4, 4 x 4 with 3) and halves its channels.
    #[arg(long)]
    backbone_stages: Option<usize>,
    /// Windows per batch (default: the preset's).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Epochs (one epoch = as many windows as training frames).
    #[arg(long, default_value_t = 100)]
    epochs: usize,
    /// Stop after this many minutes (0: no limit); --resume continues.
    #[arg(long, default_value_t = 0.0)]
    max_minutes: f64,
    /// Stop after this many optimizer steps in total (0: no limit); --resume continues.
    #[arg(long, default_value_t = 0)]
    max_steps: u64,
    /// AdamW learning rate.
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// How the learning rate moves: constant, or a half cosine down to --lr-floor x --lr at the
    /// end of the budget (--max-steps, else --max-minutes, else --epochs).
    #[arg(long, value_enum, default_value = "constant")]
    lr_schedule: LrSchedule,
    /// The cosine schedule's last learning rate, as a share of --lr.
    #[arg(long, default_value_t = 0.1)]
    lr_floor: f64,
    /// KL weight.
    #[arg(long, default_value_t = 10.0)]
    kl_weight: f64,
    /// Augmentation strength 0-1.
    #[arg(long, default_value_t = 0.5)]
    augment: f32,
    /// One augmentation per window (the same transform on its T frames) or per frame.
    #[arg(long, value_enum, default_value = "window")]
    augment_scope: AugmentScope,
    /// Random translation of the network's input by up to this many pixels on each axis, edges
    /// repeated, drawn as the augmentation is (per window or per frame; 0: none).
    #[arg(long, default_value_t = 0)]
    shift: usize,
    /// Consecutive windows per batch group (1: independent random windows).
    #[arg(long, default_value_t = 1)]
    window_group: usize,
    /// Run every window's frames through the backbone, even when windows share them.
    #[arg(long)]
    no_shared_frames: bool,
    /// Data-parallel training workers per step (one core each).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// GroupNorm instead of BatchNorm in the backbone.
    #[arg(long)]
    group_norm: bool,
    /// Xavier-uniform initialisation of the transformer's linears (DETR's and ACT's).
    #[arg(long)]
    xavier: bool,
    /// Random seed of initialisation, the validation split, sampling and augmentation.
    #[arg(long, alias = "seed", default_value_t = 0)]
    train_seed: u64,
    /// Roll the network out on validation seeds every this many steps and at the end, logging
    /// the score and keeping the best weights in OUT/best (0: never). Starts local servers.
    #[arg(long, alias = "rollout-every", default_value_t = 500)]
    val_every: u64,
    /// Validation episodes per rollout check.
    #[arg(long, alias = "rollout-episodes", default_value_t = 10)]
    val_episodes: usize,
    /// Seed of the first validation episode (disjoint from the demonstrations' and from
    /// evaluation's, 1000 on).
    #[arg(long, alias = "rollout-seed", default_value_t = 700)]
    val_seed: u64,
    /// How the validation rollouts execute chunks: as the network will be evaluated.
    #[command(flatten)]
    execution: super::ExecutionArgs,
    /// Also validate in these executions (comma-separated), each keeping its own best weights
    /// in OUT/best-MODE, which `mact eval --execution MODE` then takes.
    #[arg(long, value_enum, value_delimiter = ',')]
    val_also: Vec<mact::eval::policy::ExecutionMode>,
    /// Validate, keep and evaluate a moving average of the weights with this decay at most
    /// (warming up as (1 + t) / (10 + t) over step t; 0: the weights themselves).
    #[arg(long, default_value_t = 0.0)]
    ema_decay: f64,
    #[command(flatten)]
    idle: super::IdleTailArgs,
    /// Start from these weights (a run's `model.bpk`, e.g. `RUN/best/model.bpk`) instead of a
    /// fresh init: a warm start, with a fresh optimizer.
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Continue the run in --out from its newest checkpoint.
    #[arg(long)]
    resume: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> super::Result {
    // A bad --ensemble-decay is refused before anything starts (the config keeps mode and decay).
    a.execution.execution()?;
    let mut model = a
        .preset
        .model(a.history, a.chunk, a.depth)
        .with_frame_stride(a.frame_stride)
        .with_position_history(a.position_history)
        .with_position_stride(a.position_stride)
        .with_temporal_embedding(!a.no_temporal_embedding)
        .with_xavier(a.xavier);
    if let Some(s) = a.input_size {
        model.image_size = s;
    }
    if let Some(d) = a.d_model {
        model.d_model = d;
        model.d_ff = 4 * d;
    }
    if let Some(w) = a.backbone_width {
        model.backbone.width = w;
    }
    if let Some(n) = a.backbone_stages {
        model.backbone.stages = ResNetConfig::checked_stages(n)?;
    }
    if a.shift >= model.image_size {
        return Err(format!("invalid `--shift` {}: under the input's side, {}", a.shift, model.image_size).into());
    }
    if a.group_norm {
        model.backbone.norm = NormKind::Group;
    }
    let config = TrainConfig::new(model, a.batch_size.unwrap_or(a.preset.batch_size()), a.data, 0)
        .with_epochs(a.epochs)
        .with_max_minutes(a.max_minutes)
        .with_max_steps(a.max_steps)
        .with_lr(a.lr)
        .with_lr_schedule(a.lr_schedule)
        .with_lr_floor(a.lr_floor)
        .with_kl_weight(a.kl_weight)
        .with_augment(a.augment)
        .with_augment_scope(a.augment_scope)
        .with_shift(a.shift)
        .with_window_group(a.window_group)
        .with_share_frames(!a.no_shared_frames)
        .with_memory_grad(!a.no_memory_grad)
        .with_workers(a.workers)
        .with_seed(a.train_seed)
        .with_rollout_every(a.val_every)
        .with_rollout_episodes(a.val_episodes)
        .with_rollout_seed(a.val_seed)
        .with_rollout_execution(a.execution.execution)
        .with_rollout_also(a.val_also)
        .with_ensemble_decay(a.execution.ensemble_decay)
        .with_ema_decay(a.ema_decay)
        .with_trim_idle(a.idle.trim())
        .with_init_from(a.init_from);
    let options = TrainOptions { resume: a.resume, progress: !a.json, device: Device::default() };
    let prepared = prepare(&a.out, config, &options)?;
    let mut judge = match prepared.config.rollout_every {
        0 => None,
        _ => Some(ValidationRollouts::new(&prepared.config, &[], &options.device)?),
    };
    let summary = train_judged(prepared, &options, judge.as_mut().map(|j| j as &mut dyn RolloutJudge))?;
    if a.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!(
            "{}: {} steps, {} epochs, train L1 {:.4} -> {:.4}, validation L1 {}, {:.1} samples/s",
            a.out.display(),
            summary.steps,
            summary.epochs,
            summary.first_l1,
            summary.last_l1,
            summary.val_l1.map_or("-".into(), |v| format!("{v:.4}")),
            summary.samples_per_s
        );
        if let Some(best) = summary.best_rollout_score {
            println!("best validation rollout score {best:.1}: weights in {}", a.out.join("best").display());
        }
    }
    Ok(())
}
