//! TissueScan over gRPC: the `tissuescan.v1` service on top of the simulation core
//! ([`tissue_scan_core`]), its server ([`server::serve`]) and a Rust client ([`client::EnvClient`]).
//!
//! The generated protobuf types stop at [`convert`]; [`service`] holds the sessions (one
//! `TissueScanEnv` each) and maps every domain error to one status code.
#![warn(missing_docs)]

pub mod bench;
pub mod client;
pub mod convert;
pub mod server;
pub mod service;
