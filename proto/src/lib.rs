//! objloc-proto: the gRPC wire types and services generated from
//! `proto/objloc/v1/objloc.proto` (the single source of wire truth).
#![allow(missing_docs, clippy::all)]

pub mod codec;

/// objloc.v1.
pub mod v1 {
    tonic::include_proto!("objloc.v1");
}

/// The encoded `FileDescriptorSet` of the protocol, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/objloc_descriptor.bin"));
