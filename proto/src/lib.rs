//! Protocol buffers of the WM-UniT gRPC API (`proto/wmunit/v1/world_model.proto`, package
//! `wmunit.v1`): prost messages, the tonic client and server, and the encoded file descriptor set
//! for server reflection. Generated code only; no hand logic.

/// Package `wmunit.v1`.
pub mod v1 {
    #![allow(missing_docs, clippy::all, clippy::pedantic, clippy::unwrap_used)]
    tonic::include_proto!("wmunit.v1");

    /// The encoded `FileDescriptorSet` of this package, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("wmunit_v1_descriptor");
}

pub use v1::FILE_DESCRIPTOR_SET;
