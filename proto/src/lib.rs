//! Generated code for the `tissuescan.v1` gRPC contract. Domain code converts at one boundary
//! (the server's `convert` module) and never sees these types.
#![allow(missing_docs, clippy::all)]

/// Messages and the client/server of `tissuescan.v1`.
pub mod v1 {
    tonic::include_proto!("tissuescan.v1");
}

/// Encoded `FileDescriptorSet` of the contract, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/tissuescan_descriptor.bin"));
