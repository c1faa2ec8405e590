//! The Rust client of the TissueScan gRPC service and a launcher for a local server.
//!
//! * [`EnvClient`]: blocking, unary or one bidirectional stream, with timeout, connect-retry,
//!   TLS and token options ([`ClientOptions`]). It takes and returns the simulation core's domain
//!   types ([`tissue_scan_core::EnvConfig`], [`tissue_scan_core::Observation`],
//!   [`tissue_scan_core::StepResult`], [`tissue_scan_core::EnvSpec`], ...); no gRPC type appears
//!   in its API.
//! * [`LocalServer`]: starts `tissue-scan serve` on a free loopback port, reads the address it
//!   announces, and stops it when dropped. The agent, the compliance suite and the benchmark all
//!   use this one launcher.
//! * [`ClientError`]: the crate's one error type; [`ClientError::code`] gives the gRPC status
//!   [`Code`] of a server's answer.
//!
//! Arrows: this crate depends on the core (types only, no renderer) and on the wire contract
//! (`tissuescan-proto`, whose `convert` module is the one wire/domain boundary); never on the
//! server.
#![warn(missing_docs)]

mod client;
mod error;
mod local;

pub use client::{ClientOptions, EnvClient, RemoteEnv, RemoteVectorEnv, TissueInfo};
pub use error::{ClientError, Code};
pub use local::{LocalServer, LocalServerOptions};
