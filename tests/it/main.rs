//! The integration tests, as one crate (`cargo test --test it`, or `cargo test --test it
//! labeling` for one module): `common` and the dependencies link once rather than once per file.
//! Each test starts its own server on 127.0.0.1:0 with a fresh SQLite file, so the tests run in
//! parallel on the threads of this one process. `architecture` reads `src/` and holds the
//! layers to the table in `docs/ARCHITECTURE.md`.

mod common;

mod algorithms;
mod architecture;
mod auth;
mod bad_input;
mod bounded_irl;
mod budgets;
mod compute;
mod cut_off;
mod database_faults;
mod demo;
mod deploy;
mod evaluations;
mod failover;
mod frames;
mod fuzz;
mod fuzz_server;
mod group_commit;
mod hostile;
mod http_limits;
mod labeling;
mod lerobot;
mod lifecycle;
mod live;
mod metrics_api;
mod multi_discrete;
mod onnx;
mod panics;
mod people;
mod pixels;
#[cfg(unix)]
mod process;
mod replicas;
mod rewards;
mod rollouts;
mod run_lifecycle;
mod scale;
mod standardize;
mod stored_policies;
mod tls;
mod web;
mod web_live;
mod web_people;
mod webhook;
mod webhook_https;
