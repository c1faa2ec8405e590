//! Learning: what a run is ([`config`]: `TrainConfig`, the presets), the network ([`model`], one
//! file per part as Config + Module pairs) and its files in a run folder ([`checkpoint`]), its
//! training data ([`data`]: frames, normalisation, windows and batches), the objective
//! ([`loss`]), one data-parallel optimizer step ([`step`]), the loop ([`training`]), the weights'
//! moving average ([`ema`]) and the loss curves ([`plot`]). The policy uses `config`, `model`,
//! `checkpoint` and `data` but never the loop.

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod ema;
pub mod kernels;
pub mod loss;
pub mod model;
pub mod plot;
pub mod step;
pub mod training;
