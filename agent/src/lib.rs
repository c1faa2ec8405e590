//! The MACT agent: demonstration datasets recorded through the TissueScan server ([`collect`],
//! [`dataset`]), the network ([`model`]), its training data ([`data`]) and loop ([`training`]),
//! the policy that drives the environment ([`policy`]), rollouts and reports ([`eval`]) and
//! benchmarks ([`bench`]).
#![warn(missing_docs)]

pub mod bench;
pub mod collect;
pub mod data;
pub mod dataset;
pub mod eval;
pub mod model;
pub mod plot;
pub mod policy;
pub mod progress;
pub mod training;

/// Writes `bytes` to a temporary file beside `path`, then renames it into place.
pub fn atomic_write(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(tmp, path)
}
