//! The service core that both transports call: a composition of components, each owning
//! its part of the store behind a private field and exposing the operations the transports
//! and the background tasks call. gRPC and HTTP handlers decode, call one component and
//! encode; the trainer and the webhook expert run against the components in the background.
//!
//! | component | owns (tables) | what it does |
//! | --- | --- | --- |
//! | [`runs::Runs`] | `runs`, `trainer_leases`, `replicas` | the registry of runs: created with π̂₁, loaded at start-up, failed, cancelled, archived, deleted with every row keyed by them; followed across replicas ([`runs::follow`]); one trainer per run ([`runs::leases`]); their background tasks ([`runs::supervisor`]) |
//! | [`ingest::Ingest`] | `sessions`, `steps`, the counters | workers' sessions ([`ingest::sessions`]), a batch validated, group-committed ([`ingest::committer`]), acked; the aggregated dataset D read in pages |
//! | [`aggregate::Aggregate`] | (reads `steps`, `labels`) | D as the fits read it, page by page |
//! | [`labeling::Labeling`] | `label_requests`, `labels`, `frames` | the labeling queue: leases, submissions, releases, skips; frames and label history ([`labeling::frames`]) |
//! | [`policies::Policies`] | `policy_versions`, `feature_maps`, `fit_states` | stored versions read, a fitted version published (written, then its watchers woken) |
//! | [`evaluations::Evaluations`] | `evaluation_episodes` | episodes workers report, ranked into the best version |
//! | [`live::Live`] | `takeovers`, `live_totals` | live workers' control streams, the consoles of the people who take them over (one holder a worker), the help queue, takeover segments and the people's figures |
//! | [`rewards::Rewards`] | `datasets`, `transitions`, `discriminators` | datasets, the learned reward, its versions and reset states (inverse RL) |
//!
//! What they share is in [`core::Core`] (clock, tokens, metrics, shutdown, the compute pool);
//! what a run holds in memory is one [`RunHandle`] ([`run`]). [`auth`], [`metrics`],
//! [`compute`], [`faults`] and [`bounds`] are the shared parts' own files.
//!
//! The core imports nothing above it: the background tasks it supervises (the trainer, the
//! webhook expert) are handed to it by whoever starts the server, as [`RunTasks`].

pub mod aggregate;
pub mod auth;
pub mod bounds;
pub mod compute;
pub mod core;
pub mod evaluations;
pub mod export;
pub mod faults;
pub mod ingest;
pub mod labeling;
pub mod live;
pub mod metrics;
pub mod policies;
pub mod rewards;
pub mod run;
pub mod runs;

use std::sync::Arc;

use tokio_util::sync::CancellationToken;

use crate::clock::Clock;
use crate::store::Store;

pub use crate::store::{remove_database, DatabaseTimeouts, DatabaseUrl, Durability};
use auth::Tokens;
use faults::Faults;
use metrics::Metrics;

pub use self::core::Core;
pub use aggregate::Aggregate;
pub use bounds::{MemoryBounds, IN_MEMORY_FEATURE_VALUES};
pub use compute::{default_compute_threads, ComputePool, Panicked};
pub use evaluations::{EvaluationReceipt, Evaluations};
pub use ingest::{BatchReceipt, Ingest, QueuedBatch, Session, DEFAULT_MAX_BATCH_STEPS};
pub use labeling::Labeling;
pub use live::Live;
pub use policies::Policies;
pub use rewards::Rewards;
pub use run::{OnlineSample, PublishedPolicy, RunHandle, RunState, Wants};
pub use runs::supervisor::{RunTask, RunTasks};
pub use runs::Runs;

/// Where the core keeps its data.
#[derive(Debug, Clone)]
pub enum Database {
    /// The embedded default: the SQLite file in this folder.
    Folder(std::path::PathBuf),
    /// `sqlite://PATH` or a PostgreSQL server shared by replicas.
    Url(DatabaseUrl),
}

/// What the core is made of, as the server assembles it.
pub struct ServiceParts {
    pub database: Database,
    /// How hard commits reach the disk (SQLite).
    pub durability: Durability,
    /// The deadlines on every PostgreSQL call and connection.
    pub database_timeouts: DatabaseTimeouts,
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

/// The core: its components, and what they share.
pub struct Service {
    pub core: Arc<Core>,
    pub runs: Arc<Runs>,
    pub ingest: Arc<Ingest>,
    /// D as the fits read it.
    pub aggregate: Arc<Aggregate>,
    pub labeling: Arc<Labeling>,
    pub policies: Arc<Policies>,
    pub evaluations: Arc<Evaluations>,
    pub rewards: Arc<Rewards>,
    /// Live workers and the people who take them over.
    pub live: Arc<Live>,
}

impl Service {
    /// Builds the components over one store, loads every run and starts the background tasks
    /// of each unfinished one.
    pub async fn start(parts: ServiceParts) -> anyhow::Result<Arc<Self>> {
        let store = match &parts.database {
            Database::Url(url) => {
                Store::connect_with(url, parts.durability, parts.database_timeouts).await?
            }
            Database::Folder(dir) => Store::open(dir, parts.durability).await?,
        };
        tracing::info!(database = %store.location(), "opened the dataset");
        let core = Arc::new(Core {
            clock: parts.clock,
            tokens: parts.tokens,
            metrics: parts.metrics,
            shutdown: parts.shutdown,
            max_fit_panics: parts.max_fit_panics.max(1),
            faults: parts.faults,
            pool: ComputePool::new(parts.compute_threads),
            bounds: MemoryBounds {
                dataset_sample: parts.bounds.dataset_sample.max(1),
                ..parts.bounds
            },
            replica: replica_name(),
            database_reachable: store.database_reachable(),
        });
        let runs = Arc::new(Runs::new(core.clone(), store.clone(), parts.tasks));
        let labeling = Arc::new(Labeling::new(core.clone(), store.clone(), runs.clone()));
        let service = Arc::new(Service {
            ingest: Arc::new(Ingest::new(
                core.clone(),
                store.clone(),
                runs.clone(),
                labeling.clone(),
                parts.max_batch_steps,
            )),
            aggregate: Arc::new(Aggregate::new(store.clone())),
            labeling,
            policies: Arc::new(Policies::new(core.clone(), store.clone())),
            evaluations: Arc::new(Evaluations::new(core.clone(), store.clone())),
            rewards: Arc::new(Rewards::new(core.clone(), store.clone())),
            live: Arc::new(Live::new(core.clone(), store, runs.clone())),
            runs,
            core,
        });
        service.runs.start(&service).await?;
        let ended = service.live.end_left_open().await?;
        if ended > 0 {
            tracing::info!(ended, "takeovers a previous process left open ended");
        }
        Ok(service)
    }

    /// Closes the store's connections, after the background tasks have stopped.
    pub async fn close(&self) {
        self.runs.close_store().await;
    }
}
