//! The service core that both transports call. gRPC and HTTP handlers decode, call one method
//! here and encode; the trainer and the webhook expert run against it in the background.
//!
//! | file | what lives there |
//! | --- | --- |
//! | `mod.rs` | [`Service`]: the registry of runs and what every part shares (store, clock, metrics, shutdown) |
//! | [`run`] | [`RunHandle`], a run's live state, counters, newest policy and reward versions |
//! | [`runs`] | creating a run with π̂₁, loading runs at start-up, reading stored versions |
//! | [`sessions`] | workers' sessions, opened and resumed |
//! | [`ingest`] | a batch of steps validated, group-committed, acked |
//! | [`committer`] | the group committer: the batches waiting while a group commits form the next |
//! | [`evaluations`] | evaluation episodes workers report, stored once each, ranked into the best version |
//! | [`queue`] | the labeling queue: leases, label submissions, releases, skips |
//! | [`rewards`] | datasets, the learned reward, its versions and reset states (inverse RL) |
//! | [`follow`] | what replicas sharing a PostgreSQL database learn of each other's runs, versions and counters |
//! | [`leases`] | one trainer per run across replicas: the trainer lease, claimed, renewed, lost |
//! | [`supervisor`] | which background tasks each unfinished run has, tracked for shutdown |
//! | [`compute`] | the compute pool every CPU-heavy job runs on, bounded, with a lane kept for requests; a panic there comes back as an error |
//! | [`faults`] | the hook tests inject panics with (no-op unless a test installs one) |
//! | [`auth`] | bearer tokens and roles |
//! | [`metrics`] | the Prometheus registry |
//!
//! The core imports nothing above it: the background tasks it supervises (the trainer, the
//! webhook expert) are handed to it by whoever starts the server, as [`RunTasks`].

pub mod auth;
mod committer;
pub mod compute;
pub mod evaluations;
pub mod faults;
pub mod follow;
pub mod frames;
pub mod ingest;
pub mod leases;
pub mod metrics;
pub mod queue;
pub mod rewards;
pub mod run;
pub mod runs;
pub mod sessions;
pub mod supervisor;

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use tokio_util::sync::CancellationToken;

use crate::clock::Clock;
use crate::domain::error::clip;
use crate::domain::{ApiError, RunStatus};
use crate::store::Store;
use auth::Tokens;
use faults::Faults;
use metrics::Metrics;
use supervisor::Supervisor;

pub use compute::{default_compute_threads, ComputePool, Panicked};
pub use evaluations::EvaluationReceipt;
pub use ingest::{BatchReceipt, QueuedBatch, DEFAULT_MAX_BATCH_STEPS};
pub use run::{OnlineSample, PublishedPolicy, RunHandle, RunState};
pub use sessions::Session;
pub use supervisor::{RunTask, RunTasks};

/// What the core is made of, as the server assembles it.
pub struct ServiceParts {
    pub store: Store,
    pub metrics: Arc<Metrics>,
    pub max_batch_steps: u32,
    pub shutdown: CancellationToken,
    pub clock: Arc<dyn Clock>,
    pub tokens: Tokens,
    /// The background tasks of each unfinished run.
    pub tasks: RunTasks,
    /// Panics of a run's fits in a row after which the run is failed.
    pub max_fit_panics: u32,
    /// The hook tests inject faults with; none outside tests.
    pub faults: Faults,
    /// Jobs the compute pool runs at once.
    pub compute_threads: usize,
    /// How much of D and of the uploaded datasets a fit holds at once.
    pub bounds: MemoryBounds,
}

/// The largest feature matrix (N × d values, 64 MiB of f64) a logistic fit holds by default;
/// larger data streams.
pub const IN_MEMORY_FEATURE_VALUES: u64 = 1 << 23;

/// How much data the fits hold in memory, whatever the size of D and of the uploaded
/// datasets. The defaults are the server's; only code that embeds the server sets others (a
/// test that reaches the large-data paths with small data), as no flag or setting does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryBounds {
    /// The largest feature matrix (N × d values) a logistic fit builds and solves exactly
    /// (L-BFGS); on more data it streams pages through minibatch Adam. DAgger and its
    /// relatives on D, and the BC baselines on the uploaded datasets.
    pub in_memory_feature_values: u64,
    /// The most transitions of uploaded data (or of an iteration's rollouts) held for random
    /// access, as a seeded uniform sample read page by page: each `SampleResets` pool, and
    /// the reward and RL players' samples of the inverse-RL fits (the MLP discriminator's
    /// states, the Monte-Carlo PSDP and PPO resets). Data no larger is held whole, in order.
    pub dataset_sample: usize,
}

impl Default for MemoryBounds {
    fn default() -> Self {
        MemoryBounds {
            in_memory_feature_values: IN_MEMORY_FEATURE_VALUES,
            dataset_sample: rewards::MAX_POOL_TRANSITIONS,
        }
    }
}

/// A replica's name: the host, the process id and a random part, so that a restarted process
/// on the same host is another replica.
fn replica_name() -> String {
    let host = std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "host".into());
    let random = uuid::Uuid::new_v4().simple().to_string();
    format!("{host}/{}/{}", std::process::id(), &random[..8])
}

/// Panics of a run's fits in a row after which the run is failed, unless
/// `--max-fit-panics` says otherwise.
pub const DEFAULT_MAX_FIT_PANICS: u32 = 5;

pub struct Service {
    pub store: Store,
    /// The time leases are measured by.
    pub clock: Arc<dyn Clock>,
    /// Who may call what.
    pub tokens: Tokens,
    pub metrics: Arc<Metrics>,
    pub max_batch_steps: u32,
    pub shutdown: CancellationToken,
    /// Panics of a run's fits in a row after which the run is failed (K ≥ 1).
    pub max_fit_panics: u32,
    /// The hook tests inject faults with; none outside tests.
    pub faults: Faults,
    /// Starts each run's background tasks and tracks them, so shutdown can wait for them.
    pub supervisor: Supervisor,
    /// The bounded pool CPU-heavy work runs on ([`Service::compute`]).
    pub pool: ComputePool,
    /// How much data the fits hold in memory.
    pub bounds: MemoryBounds,
    /// This replica's name among the servers sharing a database (host, process, a random
    /// part): what its trainer leases say.
    pub replica: String,
    runs: RwLock<HashMap<String, Arc<RunHandle>>>,
    /// Held while a run is created, so that a look-up by name and the creation it decides on
    /// are one step ([`Service::create_run_if_absent`]).
    creating: tokio::sync::Mutex<()>,
    sessions: sessions::SessionCache,
    /// Where ingest's batches wait for the group commit.
    committer: committer::GroupCommitter,
    /// The service itself, for a look-up that registers a run another replica created.
    me: std::sync::Weak<Service>,
    /// Whether the shared database answered the last look at it (`follow.rs`); always true on
    /// SQLite. The server's gRPC health says NOT_SERVING while it is false.
    pub database_reachable: tokio::sync::watch::Sender<bool>,
}

impl Service {
    /// Loads every run from the store and starts the background tasks of each unfinished one.
    pub async fn start(parts: ServiceParts) -> anyhow::Result<Arc<Self>> {
        let service = Arc::new_cyclic(|me| Service {
            me: me.clone(),
            database_reachable: tokio::sync::watch::Sender::new(true),
            committer: committer::GroupCommitter::start(parts.store.clone()),
            store: parts.store,
            clock: parts.clock,
            tokens: parts.tokens,
            metrics: parts.metrics,
            max_batch_steps: parts.max_batch_steps,
            shutdown: parts.shutdown,
            max_fit_panics: parts.max_fit_panics.max(1),
            faults: parts.faults,
            supervisor: Supervisor::new(parts.tasks),
            pool: ComputePool::new(parts.compute_threads),
            bounds: MemoryBounds {
                dataset_sample: parts.bounds.dataset_sample.max(1),
                ..parts.bounds
            },
            replica: replica_name(),
            runs: RwLock::new(HashMap::new()),
            creating: tokio::sync::Mutex::new(()),
            sessions: sessions::SessionCache::new(sessions::SESSION_CACHE_CAPACITY),
        });
        for row in service.store.load_runs().await? {
            let handle = service.load_run(row).await?;
            service.register(Arc::new(handle));
        }
        service.supervisor.tracker().spawn(service.clone().follow());
        Ok(service)
    }

    /// Adds a run to the registry and starts its background tasks.
    fn register(self: &Arc<Self>, handle: Arc<RunHandle>) {
        let state = handle.state();
        self.metrics
            .run_progress(&handle.id, state.iteration, state.policy_version);
        if state.status == RunStatus::Failed {
            self.metrics.run_failed(&handle.id);
        }
        self.runs
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(handle.id.clone(), handle.clone());
        self.supervisor.start(self, &handle);
    }

    pub fn run(&self, id: &str) -> Result<Arc<RunHandle>, ApiError> {
        self.runs
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .get(id)
            .cloned()
            .ok_or_else(|| ApiError::NotFound(format!("run_id: no run {}", clip(id))))
    }

    /// The run `id`, also when another replica sharing the database created it a moment ago
    /// and this one has not followed it yet (`follow.rs`): it is read from the store then.
    /// Every transport's look-up by id goes through here.
    pub async fn find_run(&self, id: &str) -> Result<Arc<RunHandle>, ApiError> {
        let missing = match self.run(id) {
            Ok(run) => return Ok(run),
            Err(missing) => missing,
        };
        let Some(service) = self.me.upgrade().filter(|s| s.store.is_shared()) else {
            return Err(missing);
        };
        let _one_at_a_time = self.creating.lock().await;
        if let Ok(run) = self.run(id) {
            return Ok(run);
        }
        let Some(row) = self.store.load_run_by_id(id).await? else {
            return Err(missing);
        };
        let handle =
            Arc::new(self.load_run(row).await.map_err(|e| {
                ApiError::Internal(e.context("loading a run another replica created"))
            })?);
        service.register(handle.clone());
        Ok(handle)
    }

    pub fn runs(&self) -> Vec<Arc<RunHandle>> {
        let mut runs: Vec<_> = self
            .runs
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .cloned()
            .collect();
        runs.sort_by_key(|r| r.key);
        runs
    }
}
