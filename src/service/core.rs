//! What every component of the core shares and none owns: the time source, who may call what,
//! the metrics, the shutdown signal, the compute pool, the memory bounds of fits, this
//! replica's name and whether the shared database answers. No table is reached from here.

use std::sync::Arc;

use tokio_util::sync::CancellationToken;

use super::auth::Tokens;
use super::bounds::MemoryBounds;
use super::compute::{panic_message, ComputePool, Lane, Panicked};
use super::faults::{FaultPoint, Faults, Work};
use super::metrics::Metrics;
use crate::clock::Clock;

pub struct Core {
    /// The time leases, deadlines and versions are stamped by.
    pub clock: Arc<dyn Clock>,
    /// Who may call what.
    pub tokens: Tokens,
    pub metrics: Arc<Metrics>,
    /// Cancelled when the server shuts down; every background task listens to it.
    pub shutdown: CancellationToken,
    /// Panics of a run's fits in a row after which the run is failed (K ≥ 1).
    pub max_fit_panics: u32,
    /// The hook tests inject faults with; none outside tests.
    pub faults: Faults,
    /// The bounded pool CPU-heavy work runs on ([`Core::compute`]).
    pub pool: ComputePool,
    /// How much data the fits hold in memory.
    pub bounds: MemoryBounds,
    /// This replica's name among the servers sharing a database (host, process, a random
    /// part): what its trainer leases say.
    pub replica: String,
    /// Whether the shared database answered the last call that needed it, or failed or
    /// stalled past its deadline (`store/deadline.rs`); always true on SQLite. The server's
    /// gRPC health says NOT_SERVING while it is false, and reads served from memory refuse.
    pub database_reachable: tokio::sync::watch::Receiver<bool>,
}

impl Core {
    /// Runs `job`, a piece of run `run`'s `work`, on the compute pool and returns its result;
    /// a panic in it is returned as a [`Panicked`] error.
    pub async fn compute<T: Send + 'static>(
        &self,
        run: &str,
        work: Work,
        job: impl FnOnce() -> anyhow::Result<T> + Send + 'static,
    ) -> anyhow::Result<T> {
        let (faults, run) = (self.faults.clone(), run.to_string());
        let joined = self
            .pool
            .run(Lane::of(work), move || {
                faults.at(FaultPoint::Work { run: &run, work });
                job()
            })
            .await;
        match joined {
            Ok(result) => result,
            Err(join) => match join.try_into_panic() {
                Ok(payload) => Err(Panicked {
                    work,
                    message: panic_message(payload.as_ref()),
                }
                .into()),
                // Cancelled: the runtime is shutting down under it.
                Err(join) => Err(join.into()),
            },
        }
    }
}
