//! The MACT agent. Today: demonstration datasets recorded through the TissueScan server
//! ([`collect`]) in a LeRobot-v3-style layout of Parquet files ([`dataset`]). The burn model,
//! training and evaluation come next.
#![warn(missing_docs)]

pub mod collect;
pub mod dataset;
