//! The MACT agent, in rooms by job:
//!
//! - [`demos`]: recording scripted-expert demonstrations ([`demos::collect`]) into the
//!   LeRobot-layout dataset ([`demos::dataset`]);
//! - [`learn`]: a run's config ([`learn::config`]), the network ([`learn::model`]) and its
//!   checkpoints ([`learn::checkpoint`]), its training data ([`learn::data`]), the loss
//!   ([`learn::loss`]), the training loop ([`learn::training`]) and loss curves ([`learn::plot`]);
//! - [`run`]: a training run's folder on disk: its layout, loop state, best record and the one
//!   reader and writer of `metrics.csv` ([`run::metrics`]);
//! - [`eval`]: the policy ([`eval::policy`]), rollouts ([`eval::rollout`]), jobs over many
//!   servers ([`eval::jobs`], [`eval::servers`], [`eval::part`]), reports ([`eval::report`]) and
//!   pictures ([`eval::pictures`]);
//! - [`reproduce`]: the paper's Table I;
//! - [`dagger`]: interactive imitation through the server's expert (DAgger);
//! - [`bench`]: training and policy throughput; [`files`], [`progress`]: shared helpers.
//!
//! Folders import one way: `files`, `progress` <- `demos`, `run` <- `learn` <- `eval` <- `dagger`
//! <- `reproduce` (checked by `scripts/check-module-cycles.py`). The crate root only declares these modules:
//! nothing is imported through it.
#![warn(missing_docs)]

pub mod bench;
pub mod dagger;
pub mod demos;
pub mod eval;
pub mod files;
pub mod learn;
pub mod progress;
pub mod reproduce;
pub mod run;
