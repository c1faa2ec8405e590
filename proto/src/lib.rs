//! The `tissuescan.v1` gRPC contract: the generated code ([`v1`]), the transport limits both
//! sides agree on ([`limits`]), and the one boundary between wire and domain types
//! ([`convert`]), used by the server and the Rust client alike. Domain code (the simulation core,
//! the agent) never sees the generated types.
//!
//! Arrows: this crate depends on the simulation core's types (built without its renderer where
//! nothing else asks for it); the client and the server depend on this crate, never on each
//! other.
#![warn(missing_docs)]

/// Messages and the client/server of `tissuescan.v1`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("tissuescan.v1");
}

pub mod convert;
pub mod limits;

/// Encoded `FileDescriptorSet` of the contract, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/tissuescan_descriptor.bin"));
