//! apprentice: interactive imitation learning as a service.
//!
//! Workers roll out the β-mixture of an expert and the current learner (DAgger, Ross, Gordon &
//! Bagnell 2011), stream every step over gRPC, and the server aggregates the dataset in SQLite,
//! refits in the background and publishes policy versions.
//!
//! Rooms: `domain` (checked plain types), `learn` and `algo` (pure computation), `envs`
//! (built-in simulators), `artifact` (a published policy as data: stored, wire and JSON forms),
//! `store` (the only SQL), `service` and `trainer` (the core joining
//! store and learners), `export` (a policy as ONNX), `server` (gRPC and HTTP transports),
//! `worker` (the rollout client),
//! `demo`, `experiment`, `bench` and `report` (what the command line runs for people).

// No module of the library needs `unsafe`: the only call that does (glibc's `mallopt`) is
// the binary's (src/main.rs).
#![forbid(unsafe_code)]

pub mod algo;
pub mod artifact;
pub mod bench;
pub mod clock;
pub mod config;
pub mod demo;
pub mod domain;
pub mod envs;
pub mod experiment;
pub mod export;
pub mod irl;
pub mod learn;
pub mod ops;
pub mod report;
pub mod server;
pub mod service;
pub mod store;
pub mod trainer;
pub mod webhook;
pub mod worker;

/// Code generated from `proto/apprentice/v1/*.proto`, and the codec its services and
/// clients use.
pub mod proto {
    tonic::include_proto!("apprentice.v1");

    pub mod codec;

    /// The encoded file descriptor set, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("apprentice_descriptor");
}
