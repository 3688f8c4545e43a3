//! Runs and their lifecycle: the registry of the runs this server holds, each created from a
//! checked spec with its initial policy π̂₁, loaded back from the store at start-up (or when
//! another replica created it), failed, cancelled, archived and deleted. The component owns
//! the `runs` table and, through [`leases`], `trainer_leases` and `replicas`; a run's versions
//! and rewards are read back with the policies' and rewards' own readers ([`load_versions`],
//! [`load_discriminators`]). Deleting a run is the one operation that reaches past its own
//! tables: a run's rows in every table live and die with it, so its removal is one store
//! transaction over all of them (`Store::delete_run`).
//!
//! | file | what lives there |
//! | --- | --- |
//! | `mod.rs` | [`Runs`]: create, look up, load, fail, cancel, archive, delete |
//! | [`follow`] | what replicas sharing a PostgreSQL database learn of each other's runs, versions and counters |
//! | [`leases`] | one trainer per run across replicas: the trainer lease, claimed within a fair share of the live replicas', renewed, lost, given up to a replica that joined; the heartbeat |
//! | [`supervisor`] | which background tasks each unfinished run has, tracked for shutdown |

pub mod follow;
pub mod leases;
pub mod supervisor;

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use super::core::Core;
use super::faults::Work;
use super::policies::load_versions;
use super::rewards::load_discriminators;
use super::run::{PublishedPolicy, RewardVersions, RunHandle, RunParts, RunState};
use super::Service;
use crate::domain::error::clip;
use crate::domain::failure::clip_message;
use crate::domain::{ApiError, FieldError, LearnerSpec, PolicyMeta, Run, RunSpec, RunStatus};
use crate::irl::Discriminator;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::mlp::Mlp;
use crate::learn::model::{Part, Policy};
use crate::learn::{FeatureMap, LinearPolicy};
use crate::store::{Cancelled, Deleted, RunRow, Store};
use supervisor::{RunTasks, Supervisor};

/// The runs this server holds, and the door to their part of the store.
pub struct Runs {
    core: Arc<Core>,
    store: Store,
    runs: RwLock<HashMap<String, Arc<RunHandle>>>,
    /// Held while a run is created or registered, so that a look-up by name and the creation
    /// it decides on are one step ([`Runs::create_run_if_absent`]), and a run another replica
    /// created is registered once ([`Runs::find_run`]).
    creating: tokio::sync::Mutex<()>,
    /// Starts each run's background tasks and tracks them, so shutdown can wait for them.
    supervisor: Supervisor,
    /// The live replicas and the leases held here, for the fair share of trainers
    /// ([`leases`]).
    spread: Spread,
}

/// This replica's part of the spread of trainers ([`leases`]): the live replicas it last
/// counted, the leases it holds, and the turn its claims take one at a time.
#[derive(Default)]
struct Spread {
    /// R, as the last heartbeat counted it (0 before the first).
    replicas: std::sync::atomic::AtomicUsize,
    /// Trainer leases this replica holds now.
    held: std::sync::atomic::AtomicUsize,
    /// Held across a fair claim, so two runs' claims cannot both pass the share.
    claiming: tokio::sync::Mutex<()>,
}

impl Runs {
    pub(super) fn new(core: Arc<Core>, store: Store, tasks: RunTasks) -> Self {
        Runs {
            core,
            store,
            runs: RwLock::new(HashMap::new()),
            creating: tokio::sync::Mutex::new(()),
            supervisor: Supervisor::new(tasks),
            spread: Spread::default(),
        }
    }

    /// Loads every run from the store, starts the background tasks of each unfinished one
    /// (handed `service`) and, with a shared database, starts following the other replicas.
    pub(super) async fn start(&self, service: &Arc<Service>) -> anyhow::Result<()> {
        self.supervisor.serve(service);
        if self.store.is_shared() {
            // Counted among the live replicas before the first claim, so that the replicas
            // already there leave this one its share.
            self.beat().await;
            self.supervisor
                .tracker()
                .spawn(service.runs.clone().heartbeat());
        }
        for row in self.store.load_runs().await? {
            let handle = self.load_run(row).await?;
            self.register(Arc::new(handle));
        }
        // Following what the other replicas change, with a shared database (`follow.rs`).
        self.supervisor
            .tracker()
            .spawn(service.runs.clone().follow());
        Ok(())
    }

    /// Whether several servers share the database (PostgreSQL): then runs, versions and
    /// counters may move through other replicas too.
    pub fn shared_database(&self) -> bool {
        self.store.is_shared()
    }

    /// The SQLite file the store is, if it is one (tests and tools read it directly).
    pub fn database_path(&self) -> Option<std::path::PathBuf> {
        self.store.path().map(std::path::Path::to_path_buf)
    }

    /// What a drawing of `run`'s built-in simulator needs (the track, the maze), from a
    /// simulator built on the compute pool.
    pub async fn scene(&self, run: &RunHandle) -> Result<serde_json::Value, ApiError> {
        let env_spec = run.spec.environment.clone().ok_or_else(|| {
            ApiError::NotFound(format!(
                "run {} has no built-in environment to draw",
                run.id
            ))
        })?;
        let name = env_spec.name.clone();
        let scene = self
            .core
            .compute(&run.id, Work::Scene, move || {
                let env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
                Ok(env.scene())
            })
            .await
            .map_err(ApiError::Internal)?;
        scene.ok_or_else(|| {
            ApiError::NotFound(format!("the {name} environment has nothing to draw"))
        })
    }

    /// Where the store is (a file, or a PostgreSQL server), as logs and reports say it.
    pub fn database_location(&self) -> String {
        self.store.location()
    }

    /// The tracker of every background task started, which shutdown closes and waits on.
    pub fn tasks(&self) -> &tokio_util::task::TaskTracker {
        self.supervisor.tracker()
    }

    pub(super) async fn close_store(&self) {
        self.store.close().await;
    }

    /// Adds a run to the registry and starts its background tasks.
    fn register(&self, handle: Arc<RunHandle>) {
        let state = handle.state();
        self.core
            .metrics
            .run_progress(&handle.id, state.iteration, state.policy_version);
        if state.status == RunStatus::Failed {
            self.core.metrics.run_failed(&handle.id);
        }
        self.runs
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(handle.id.clone(), handle.clone());
        self.supervisor.start(&handle);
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
        if !self.store.is_shared() {
            return Err(missing);
        }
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
        self.register(handle.clone());
        Ok(handle)
    }

    /// The run whose store key is `key`, if this server holds it.
    pub fn run_by_key(&self, key: i64) -> Option<Arc<RunHandle>> {
        self.runs
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .find(|r| r.key == key)
            .cloned()
    }

    /// Refuses to answer from memory what the shared database may have moved on from: while
    /// this replica cannot reach it (`store/deadline.rs`), `GetRun`, `ListRuns` and the
    /// metrics API fail UNAVAILABLE, so a client asks another replica rather than read a
    /// stale version or count. `GetPolicy`, `WatchPolicy` and `Act` keep serving the newest
    /// version this replica holds: a robot keeps acting.
    pub fn ensure_current(&self) -> Result<(), ApiError> {
        if self.store.is_shared() && !*self.core.database_reachable.borrow() {
            return Err(ApiError::DatabaseUnavailable(
                "this replica cannot reach the database now, so what it holds of the runs may be stale; retry, or ask another replica".into(),
            ));
        }
        Ok(())
    }

    /// The runs as `ListRuns` lists them: every run with `include_archived`, else those not
    /// archived; oldest first.
    pub fn listed(&self, include_archived: bool) -> Vec<Arc<RunHandle>> {
        let mut runs = self.runs();
        runs.retain(|run| include_archived || !run.archived());
        runs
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

    /// Validates and stores a new run with its initial policy π̂₁ (all-zero weights), and
    /// starts its trainer.
    pub async fn create_run(&self, mut spec: RunSpec) -> Result<Run, ApiError> {
        spec.resolve_defaults();
        crate::envs::validate_spec(&spec)?;
        let _one_at_a_time = self.creating.lock().await;
        self.create_checked_run(spec).await
    }

    /// The run named `spec.name` if there is one, else a new run. Names need not be unique:
    /// of several runs with the name, the newest (last created) is the one found, as by every
    /// look-up by name (`apprentice worker --run-name`, the Python client). Its spec must be
    /// `spec`, or the answer is ALREADY_EXISTS, naming the run: a changed spec under an old
    /// name is a mistake to report, not a run to hand back. Returns the run and whether it was
    /// created; concurrent calls with one name create it once.
    pub async fn create_run_if_absent(&self, mut spec: RunSpec) -> Result<(Run, bool), ApiError> {
        spec.resolve_defaults();
        crate::envs::validate_spec(&spec)?;
        let _one_at_a_time = self.creating.lock().await;
        match self.run_named(&spec.name) {
            Some(existing) if existing.spec == spec => Ok((existing.snapshot(), false)),
            Some(existing) => Err(ApiError::AlreadyExists(format!(
                "run {} is named {} and has another spec; give the new spec another name, or create it without if_absent",
                existing.id,
                clip(&spec.name)
            ))),
            None => Ok((self.create_checked_run(spec).await?, true)),
        }
    }

    /// The newest run named `name`, the one every look-up by name finds.
    pub fn run_named(&self, name: &str) -> Option<Arc<RunHandle>> {
        self.runs()
            .into_iter()
            .filter(|run| run.spec.name == name)
            .max_by_key(|run| (run.created_at_ms, run.key))
    }

    async fn create_checked_run(&self, spec: RunSpec) -> Result<Run, ApiError> {
        let initial = initial_policy(&spec)?;
        let id = format!("run-{}", &uuid::Uuid::new_v4().simple().to_string()[..12]);
        // The wall clock, as every stored creation time (the core's clock measures leases).
        let created = crate::clock::now_ms();
        let row = self.store.create_run(&id, &spec, created, &initial).await?;
        let state = RunState {
            iteration: 1,
            policy_version: 1,
            beta: spec.beta(1),
            status: RunStatus::Collecting,
            best_version: 0,
        };
        let meta = PolicyMeta::initial(spec.beta(1), created);
        let discriminator = Discriminator::initial(
            spec.observation_dim as usize,
            &spec.irl_options_in_use(),
            created,
        );
        let handle = Arc::new(RunHandle::new(RunParts {
            key: row.key,
            id,
            spec,
            created_at_ms: created,
            state,
            counts: Vec::new(),
            history: vec![meta.clone()],
            newest: PublishedPolicy {
                meta,
                policy: initial,
            },
            discriminators: RewardVersions::new(discriminator, None, Vec::new()),
            failed_reason: None,
            archived: false,
            last_worker_seen_ms: 0,
        }));
        tracing::info!(run = %handle.id, name = %handle.spec.name, algorithm = handle.spec.algorithm.as_str(), "created run");
        let run = handle.snapshot();
        self.register(handle);
        Ok(run)
    }

    /// A stored run as it was at the last commit: its counters, versions and rewards.
    pub(crate) async fn load_run(&self, row: RunRow) -> anyhow::Result<RunHandle> {
        let counts = self.store.iteration_stats(row.key).await?;
        let (history, newest) = load_versions(&self.store, &row).await?;
        // A fit that was interrupted left the status at collecting; the trainer redoes it. A
        // failed run stays failed: its fits panicked before, and would again. A cancelled run
        // stays cancelled.
        let status = match row.status {
            RunStatus::Completed => RunStatus::Completed,
            RunStatus::Failed => RunStatus::Failed,
            RunStatus::Cancelled => RunStatus::Cancelled,
            RunStatus::Collecting | RunStatus::Fitting => RunStatus::Collecting,
        };
        let state = RunState {
            iteration: row.iteration,
            policy_version: row.policy_version,
            beta: row.spec.beta(row.iteration),
            status,
            best_version: row.best_version,
        };
        let discriminators =
            load_discriminators(&self.store, row.key, &row.spec, row.created_at_ms).await?;
        tracing::info!(run = %row.id, iteration = state.iteration, status = status.as_str(), "loaded run");
        Ok(RunHandle::new(RunParts {
            key: row.key,
            id: row.id,
            spec: row.spec,
            created_at_ms: row.created_at_ms,
            state,
            counts,
            history,
            newest,
            discriminators,
            failed_reason: row.failed_reason,
            archived: row.archived,
            last_worker_seen_ms: row.last_worker_seen_ms,
        }))
    }

    /// Marks `run` failed with `reason`, in the store and then in memory; its trainer stops,
    /// its data and versions stay readable, and a restart leaves it failed.
    pub async fn fail_run(&self, run: &RunHandle, reason: &str) -> anyhow::Result<()> {
        let reason = clip_message(reason);
        self.store.fail_run(run.key, &reason).await?;
        self.core.metrics.run_failed(&run.id);
        tracing::error!(run = %run.id, reason = %reason, "run failed");
        run.mark_failed(reason);
        Ok(())
    }

    /// Cancels the run `id` (an admin's `CancelRun`): the store records it, then the run's
    /// trainer and webhook expert stop, its workers' next acks say `run_cancelled` and its
    /// `WatchPolicy` streams end. Its data and versions stay. A run cancelled already is
    /// answered as it is; a completed or failed one is FAILED_PRECONDITION.
    pub async fn cancel_run(&self, id: &str) -> Result<Run, ApiError> {
        let run = self.find_run(id).await?;
        self.cancel(&run).await?;
        Ok(run.snapshot())
    }

    async fn cancel(&self, run: &RunHandle) -> Result<(), ApiError> {
        let status = run.state().status;
        if status == RunStatus::Cancelled {
            return Ok(());
        }
        if status.is_finished() {
            return Err(not_running(run, status));
        }
        match self.store.cancel_run(run.key).await? {
            Cancelled::Now | Cancelled::Finished(RunStatus::Cancelled) => {}
            Cancelled::Finished(status) => return Err(not_running(run, status)),
            Cancelled::Missing => return Err(gone(run)),
        }
        tracing::info!(run = %run.id, "run cancelled");
        run.mark_cancelled();
        Ok(())
    }

    /// Sets or clears the run's `archived` flag (an admin's `ArchiveRun`).
    pub async fn archive_run(&self, id: &str, archived: bool) -> Result<Run, ApiError> {
        let run = self.find_run(id).await?;
        if !self.store.set_archived(run.key, archived).await? {
            return Err(gone(&run));
        }
        run.set_archived(archived);
        tracing::info!(run = %run.id, archived, "run archived");
        Ok(run.snapshot())
    }

    /// Deletes the run `id` and every row keyed by it, in one transaction (an admin's
    /// `DeleteRun`). Only a finished run is deleted; `force` cancels a running one first.
    /// Returns the steps removed with it. The run is gone from this replica at once, and from
    /// the others when they next follow the database (`follow.rs`).
    pub async fn delete_run(&self, id: &str, force: bool) -> Result<u64, ApiError> {
        let run = self.find_run(id).await?;
        if force {
            self.cancel(&run).await?;
        }
        let status = run.state().status;
        if !status.is_finished() {
            return Err(ApiError::FailedPrecondition(format!(
                "run {} is {}: cancel it first, or delete it with force",
                run.id,
                status.as_str()
            )));
        }
        let steps = match self.store.delete_run(run.key).await? {
            Deleted::Removed { steps } => steps,
            Deleted::Missing => {
                self.forget(&run);
                return Err(gone(&run));
            }
            Deleted::Running(status) => {
                return Err(ApiError::FailedPrecondition(format!(
                    "run {} is {} in the database (another replica moved it): cancel it first, or delete it with force",
                    run.id,
                    status.as_str()
                )))
            }
        };
        self.forget(&run);
        tracing::info!(run = %run.id, steps, "run deleted");
        Ok(steps)
    }

    /// Takes a deleted run out of the registry; what still holds its handle finds it deleted.
    fn forget(&self, run: &RunHandle) {
        self.runs
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&run.id);
        run.mark_deleted();
    }
}

/// FAILED_PRECONDITION: `run` finished with `status` and cannot be stopped.
fn not_running(run: &RunHandle, status: RunStatus) -> ApiError {
    ApiError::FailedPrecondition(format!(
        "run {} is {} already: only a run still running can be cancelled",
        run.id,
        status.as_str()
    ))
}

/// NOT_FOUND: `run` was deleted (by another replica) after it was looked up.
fn gone(run: &RunHandle) -> ApiError {
    ApiError::NotFound(format!("run_id: run {} was deleted", run.id))
}

/// π̂₁, "any policy in Π": all-zero weights for the linear learners, a seeded fresh network
/// for the neural ones.
fn initial_policy(spec: &RunSpec) -> Result<Policy, ApiError> {
    let input = spec.observation_dim as usize;
    let outputs = spec.action_space.outputs();
    let part = match &spec.learner {
        LearnerSpec::Mlp(config) => Part::Mlp(
            Mlp::new(input, &config.hidden, outputs, spec.seed)
                .map_err(|e| FieldError::new("learner", e.to_string()))?,
        ),
        LearnerSpec::Cnn(config) => {
            let architecture = CnnConfig::for_learner(config, input)?;
            Part::Cnn(Box::new(
                Cnn::new(architecture, outputs, spec.seed)
                    .map_err(|e| FieldError::new("learner", e.to_string()))?,
            ))
        }
        LearnerSpec::Ridge { .. } | LearnerSpec::Logistic(_) => {
            let feature_map = FeatureMap::new(&spec.feature_map, input)
                .map_err(|e| FieldError::new("feature_map", e.to_string()))?;
            Part::Linear(LinearPolicy::initial(
                feature_map,
                spec.action_space.clone(),
            ))
        }
    };
    Ok(Policy::single(part, spec.action_space.clone()))
}
