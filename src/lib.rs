//! apprentice: interactive imitation learning as a service.
//!
//! Workers roll out the β-mixture of an expert and the current learner (DAgger, Ross, Gordon &
//! Bagnell 2011), stream every step over gRPC, and the server aggregates the dataset in SQLite,
//! refits in the background and publishes policy versions. See `DESIGN` notes in README.md.

pub mod algo;
pub mod domain;
pub mod envs;
pub mod learn;
pub mod store;

/// Code generated from `proto/apprentice/v1/*.proto`.
pub mod proto {
    tonic::include_proto!("apprentice.v1");

    /// The encoded file descriptor set, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("apprentice_descriptor");
}
