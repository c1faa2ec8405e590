//! Compliance suite: the real `tissue-scan serve` binary on a free loopback port, driven over
//! real gRPC. Every server build must pass it: every RPC and error code, determinism over the
//! wire, the streaming session, health and reflection, TLS with a token, idle reclaim, session
//! limits, crash isolation, many concurrent clients with flat memory, graceful shutdown, and
//! vector environments that step like their single ones.
//!
//! One module per concern: [`rpc`] (shapes, errors, determinism, streaming, health, Unix socket,
//! shutdown), [`auth`] (TLS, tokens, tenants, binding), [`limits`] (idle sessions, the session
//! limit, crash isolation), [`vector`] (vector environments), [`soak`] (load and memory; ignored
//! by default, run with `--ignored`); [`common`] holds what they share.

mod auth;
mod common;
mod limits;
mod rpc;
mod soak;
mod vector;
