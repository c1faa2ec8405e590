//! TissueScan over gRPC: the `tissuescan.v1` service on top of the simulation core
//! ([`tissue_scan_core`]), and running it ([`server::serve`]).
//!
//! The generated protobuf types stop at `tissuescan_proto::convert`; [`service`] holds the
//! sessions (one `TissueScanEnv` each), one typed method per RPC, and maps every domain error to
//! one status code; [`auth`] maps bearer tokens to tenants; [`logging`] sets up `tracing` for
//! the binary. The Rust client is the
//! `tissue-scan-client` crate, which never depends on this one.
#![warn(missing_docs)]

pub mod auth;
pub mod logging;
pub mod server;
pub mod service;
