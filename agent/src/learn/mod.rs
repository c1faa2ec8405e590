//! Learning: the network ([`model`], one file per part as Config + Module pairs), its training
//! data ([`data`]: frames, normalisation, windows and batches), the objective ([`loss`]), one
//! data-parallel optimizer step ([`step`]), the loop ([`training`]), the weights' moving average ([`ema`]) and the loss curves ([`plot`]). The policy uses `model` and `data` but
//! never the loop.

pub mod data;
pub mod ema;
pub mod kernels;
pub mod loss;
pub mod model;
pub mod plot;
pub mod step;
pub mod training;
