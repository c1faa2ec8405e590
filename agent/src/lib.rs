//! The MACT agent: demonstration datasets recorded through the TissueScan server ([`collect`],
//! [`dataset`]), the network ([`model`]), its training data ([`data`]) and loop ([`training`]),
//! the policy that drives the environment ([`policy`]), rollouts ([`eval`]) spread over servers
//! ([`batch`]) with their reports ([`report`]) and pictures ([`pictures`]), the paper's Table I
//! ([`reproduce`]) and benchmarks ([`bench`]).
#![warn(missing_docs)]

pub mod batch;
pub mod bench;
pub mod collect;
pub mod data;
pub mod dataset;
pub mod eval;
pub mod model;
pub mod pictures;
pub mod plot;
pub mod policy;
pub mod progress;
pub mod report;
pub mod reproduce;
pub mod training;

/// Writes `bytes` to a temporary file beside `path`, then renames it into place.
pub fn atomic_write(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(tmp, path)
}

/// FNV-1a of `bytes`: a content fingerprint stable across runs and platforms.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x100000001b3))
}
