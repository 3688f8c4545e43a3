//! The service core that both transports call: the registry of runs with their live state,
//! sessions, batch ingestion and policy lookup. gRPC and HTTP handlers decode, call one method
//! here and encode; the trainer (see `trainer.rs`) is woken from here when data arrives.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, RwLock};

use tokio::sync::{watch, Notify};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use crate::domain::{
    Action, ApiError, Evaluation, FieldError, IterationSummary, Run, RunSpec, RunStatus, Step,
};
use crate::learn::cnn::Cnn;
use crate::learn::mlp::Mlp;
use crate::learn::model::{ActContext, Part, Policy};
use crate::learn::{FeatureMap, LearnerSpec, LinearPolicy};
use crate::metrics::Metrics;
use crate::store::{AppendOutcome, IterationStats, PolicyMeta, Store, StoreError};

/// The largest batch accepted by default.
pub const DEFAULT_MAX_BATCH_STEPS: u32 = 4096;

/// What workers need to know about a run, changing once per iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunState {
    /// The iteration being collected (= `policy_version`).
    pub iteration: u32,
    pub policy_version: u32,
    /// βᵢ of that iteration.
    pub beta: f32,
    pub status: RunStatus,
    pub best_version: u32,
}

/// A published version with its weights.
#[derive(Debug, Clone)]
pub struct PublishedPolicy {
    pub meta: PolicyMeta,
    pub policy: Policy,
}

/// A run held in memory: its spec, its live state and counters, and the newest policy.
pub struct RunHandle {
    pub key: i64,
    pub id: String,
    pub spec: RunSpec,
    pub created_at_ms: i64,
    state: watch::Sender<RunState>,
    /// Counters per iteration, mirrored from the store after every commit.
    counts: Mutex<HashMap<u32, IterationStats>>,
    newest: RwLock<Arc<PublishedPolicy>>,
    /// Versions without weights, for reports.
    history: Mutex<Vec<PolicyMeta>>,
    /// Wakes the run's trainer when steps of the current iteration were committed.
    pub(crate) wake: Notify,
    /// Wakes the run's webhook expert when unlabeled steps entered the queue.
    pub(crate) queue_wake: Notify,
    /// Online mode: labeled steps committed but not yet folded into the learner.
    pub(crate) online_inbox: Mutex<Vec<OnlineSample>>,
    /// Online mode: held across a batch's commit and its hand-over to the inbox, so samples
    /// reach the learner in step-id order.
    pub(crate) append_lock: tokio::sync::Mutex<()>,
    /// Inverse RL: every version of the learned reward, oldest (version 0) first.
    pub(crate) discriminators: RwLock<Vec<Arc<crate::irl::Discriminator>>>,
    /// The newest discriminator version, for watchers.
    pub(crate) discriminator_watch: watch::Sender<u32>,
    /// (time ms, steps committed so far) after each batch of the last minute, for the
    /// ingest rate.
    ingest_log: Mutex<std::collections::VecDeque<(i64, u64)>>,
    /// The expert and offline datasets as `SampleResets` draws from them, until one changes.
    #[allow(clippy::type_complexity)]
    pub(crate) reset_pools: Mutex<
        Option<
            Arc<(
                Vec<crate::domain::Transition>,
                Vec<crate::domain::Transition>,
            )>,
        >,
    >,
}

/// A committed labeled step handed to an online learner without a trip through the store.
#[derive(Debug, Clone)]
pub struct OnlineSample {
    pub step_id: i64,
    pub observation: Vec<f32>,
    pub label: Action,
}

impl RunHandle {
    pub fn state(&self) -> RunState {
        *self.state.borrow()
    }

    pub fn subscribe(&self) -> watch::Receiver<RunState> {
        self.state.subscribe()
    }

    pub fn newest_policy(&self) -> Arc<PublishedPolicy> {
        self.newest
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    pub fn iteration_counts(&self, iteration: u32) -> IterationStats {
        self.counts
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&iteration)
            .copied()
            .unwrap_or(IterationStats {
                iteration,
                ..Default::default()
            })
    }

    pub fn history(&self) -> Vec<PolicyMeta> {
        self.history
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// True while the current iteration still needs rollouts. With the workers' expert that
    /// means labeled steps; when labels come later (people, a webhook) it means collected
    /// steps, and the quota of labels is awaited by the trainer alone.
    pub fn collecting(&self) -> bool {
        self.collecting_in(self.state())
    }

    /// [`collecting`](Self::collecting) for a state read before, so an ack's version and its
    /// `collecting` describe the same iteration.
    pub fn collecting_in(&self, state: RunState) -> bool {
        if state.status == RunStatus::Completed {
            return false;
        }
        let counts = self.iteration_counts(state.iteration);
        let collected = if self.spec.labeling.labels_arrive_later() {
            counts.aggregated
        } else {
            counts.labeled_steps
        };
        !self.spec.labeled_quota().is_met(collected, counts.episodes)
    }

    /// True when it is time to fit: the current iteration's quota of labeled steps is in (for
    /// runs whose labels come later: its rollouts are collected and all of their steps are
    /// labeled), or the run's fit deadline has passed with the rollouts collected and some of
    /// them labeled (skipped requests are never labeled: give such runs a deadline).
    pub fn ready_to_fit(&self, now_ms: i64) -> bool {
        let state = self.state();
        if state.status == RunStatus::Completed {
            return false;
        }
        let counts = self.iteration_counts(state.iteration);
        let labels_in = if self.spec.labeling.labels_arrive_later() {
            // The rollouts are collected and every step of them is labeled.
            let wanted = counts.aggregated.max(u64::from(self.spec.quota.steps));
            let wanted = match self.spec.labeling.budget_per_iteration {
                Some(budget) => wanted.min(u64::from(budget)),
                None => wanted,
            };
            !self.collecting_in(state) && counts.labeled_steps >= wanted
        } else {
            self.spec
                .labeled_quota()
                .is_met(counts.labeled_steps, counts.episodes)
        };
        if labels_in {
            return true;
        }
        self.fit_deadline_ms().is_some_and(|deadline| {
            now_ms >= deadline && counts.labeled_steps > 0 && !self.collecting_in(state)
        })
    }

    /// When the current iteration is fit on whatever is labeled, if the run has a deadline.
    pub fn fit_deadline_ms(&self) -> Option<i64> {
        self.spec
            .labeling
            .deadline_ms(self.newest_policy().meta.created_at_ms)
    }

    pub(crate) fn record_labels(&self, newly_labeled: &[(u32, u64)]) {
        let mut counts = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        for &(iteration, n) in newly_labeled {
            counts
                .entry(iteration)
                .or_insert(IterationStats {
                    iteration,
                    ..Default::default()
                })
                .labeled_steps += n;
        }
    }

    pub(crate) fn set_status(&self, status: RunStatus) {
        self.state.send_modify(|s| s.status = status);
    }

    /// Installs a newly published version and moves the live state on.
    pub(crate) fn publish(&self, published: PublishedPolicy, next: RunState) {
        self.history
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(published.meta.clone());
        *self.newest.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(published);
        self.state.send_replace(next);
    }

    /// Steps committed per second over the last `window_ms`.
    pub fn ingest_rate(&self, now: i64, window_ms: i64) -> f64 {
        let log = self.ingest_log.lock().unwrap_or_else(|p| p.into_inner());
        let Some(&(_, newest)) = log.back() else {
            return 0.0;
        };
        let since = now - window_ms;
        // The count just before the window opened (or the oldest one kept).
        let before = log
            .iter()
            .rev()
            .find(|(t, _)| *t <= since)
            .or(log.front())
            .map_or(0, |&(_, n)| n);
        (newest - before) as f64 / (window_ms as f64 / 1000.0)
    }

    /// Adds a committed batch's per-iteration counts (as the store counted them).
    fn record_batch(&self, by_iteration: &[IterationStats]) {
        {
            let total: u64 = self
                .counts
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .values()
                .map(|c| c.steps)
                .sum::<u64>()
                + by_iteration.iter().map(|c| c.steps).sum::<u64>();
            let now = now_ms();
            let mut log = self.ingest_log.lock().unwrap_or_else(|p| p.into_inner());
            if log.is_empty() {
                // The count before this batch, so the first batch shows as a rate too.
                log.push_back((
                    now,
                    total - by_iteration.iter().map(|c| c.steps).sum::<u64>(),
                ));
            }
            log.push_back((now, total));
            while log.front().is_some_and(|(t, _)| *t < now - 60_000) && log.len() > 2 {
                log.pop_front();
            }
        }
        let mut counts = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        for delta in by_iteration {
            let c = counts.entry(delta.iteration).or_insert(IterationStats {
                iteration: delta.iteration,
                ..Default::default()
            });
            c.steps += delta.steps;
            c.labeled_steps += delta.labeled_steps;
            c.episodes += delta.episodes;
            c.aggregated += delta.aggregated;
            c.takeovers += delta.takeovers;
        }
    }

    /// The run as clients see it.
    pub fn snapshot(&self) -> Run {
        let state = self.state();
        let counts = self
            .counts
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        let history = self.history();
        let iterations = history
            .iter()
            .filter(|meta| meta.trained_after_iteration > 0)
            .map(|meta| {
                let c = counts
                    .get(&meta.trained_after_iteration)
                    .copied()
                    .unwrap_or_default();
                IterationSummary {
                    iteration: meta.trained_after_iteration,
                    beta: meta.beta,
                    steps: c.steps,
                    labeled_steps: c.labeled_steps,
                    dataset_size: meta.dataset_size,
                    policy_version: meta.version,
                    fit_seconds: meta.fit_seconds,
                    evaluation: meta.evaluation,
                    takeovers: c.takeovers,
                }
            })
            .collect();
        Run {
            id: self.id.clone(),
            spec: self.spec.clone(),
            status: state.status,
            iteration: state.iteration,
            policy_version: state.policy_version,
            beta: state.beta,
            steps: counts.values().map(|c| c.steps).sum(),
            labeled_steps: counts.values().map(|c| c.labeled_steps).sum(),
            episodes: counts.values().map(|c| c.episodes).sum(),
            iterations,
            best_version: state.best_version,
            created_at_ms: self.created_at_ms,
        }
    }
}

/// A session as the ingest path needs it.
pub struct Session {
    pub key: i64,
    pub id: String,
    pub run: Arc<RunHandle>,
}

/// What a committed (or resent) batch tells the worker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchReceipt {
    pub sequence: u64,
    pub committed_steps: u32,
    pub duplicate: bool,
    pub state: RunState,
    pub collecting: bool,
}

pub struct Service {
    pub store: Store,
    /// The time leases are measured by.
    pub clock: Arc<dyn crate::queue::Clock>,
    /// Who may call what.
    pub tokens: crate::auth::Tokens,
    pub metrics: Arc<Metrics>,
    pub max_batch_steps: u32,
    pub shutdown: CancellationToken,
    /// Background tasks (trainers) that shutdown waits for.
    pub tasks: TaskTracker,
    runs: RwLock<HashMap<String, Arc<RunHandle>>>,
    sessions: RwLock<HashMap<String, Arc<Session>>>,
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

impl Service {
    /// Loads every run from the store and starts a trainer for each unfinished one.
    pub async fn start(
        store: Store,
        metrics: Arc<Metrics>,
        max_batch_steps: u32,
        shutdown: CancellationToken,
        clock: Arc<dyn crate::queue::Clock>,
        tokens: crate::auth::Tokens,
    ) -> anyhow::Result<Arc<Self>> {
        let service = Arc::new(Service {
            store,
            clock,
            tokens,
            metrics,
            max_batch_steps,
            shutdown,
            tasks: TaskTracker::new(),
            runs: RwLock::new(HashMap::new()),
            sessions: RwLock::new(HashMap::new()),
        });
        for row in service.store.load_runs().await? {
            let counts = service.store.iteration_stats(row.key).await?;
            let history = service.store.policy_metas(row.key).await?;
            let (meta, policy) = service
                .store
                .policy(row.key, row.policy_version)
                .await?
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "run {} lost its policy version {}",
                        row.id,
                        row.policy_version
                    )
                })?;
            // A fit that was interrupted left the status at collecting; the trainer redoes it.
            let status = match row.status {
                RunStatus::Completed => RunStatus::Completed,
                RunStatus::Collecting | RunStatus::Fitting => RunStatus::Collecting,
            };
            let state = RunState {
                iteration: row.iteration,
                policy_version: row.policy_version,
                beta: row.spec.beta(row.iteration),
                status,
                best_version: row.best_version,
            };
            let discriminators = crate::irl::service::load_discriminators(
                &service.store,
                row.key,
                &row.spec,
                row.created_at_ms,
            )
            .await?;
            let newest_discriminator = discriminators.last().map_or(0, |d| d.version);
            let handle = Arc::new(RunHandle {
                key: row.key,
                id: row.id.clone(),
                spec: row.spec,
                created_at_ms: row.created_at_ms,
                state: watch::Sender::new(state),
                counts: Mutex::new(counts.into_iter().map(|c| (c.iteration, c)).collect()),
                newest: RwLock::new(Arc::new(PublishedPolicy { meta, policy })),
                history: Mutex::new(history),
                wake: Notify::new(),
                queue_wake: Notify::new(),
                online_inbox: Mutex::new(Vec::new()),
                append_lock: tokio::sync::Mutex::new(()),
                ingest_log: Mutex::new(std::collections::VecDeque::new()),
                reset_pools: Mutex::new(None),
                discriminators: RwLock::new(discriminators),
                discriminator_watch: watch::Sender::new(newest_discriminator),
            });
            tracing::info!(run = %handle.id, iteration = state.iteration, status = status.as_str(), "loaded run");
            service.register(handle);
        }
        Ok(service)
    }

    fn register(self: &Arc<Self>, handle: Arc<RunHandle>) {
        let state = handle.state();
        self.metrics
            .run_progress(&handle.id, state.iteration, state.policy_version);
        self.runs
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(handle.id.clone(), handle.clone());
        if state.status != RunStatus::Completed {
            if handle.spec.labeling.expert == crate::domain::ExpertKind::Webhook {
                crate::webhook::spawn(self.clone(), handle.clone());
            }
            crate::trainer::spawn(self.clone(), handle);
        }
    }

    /// Validates and stores a new run with its initial policy π̂₁ (all-zero weights), and
    /// starts its trainer.
    pub async fn create_run(self: &Arc<Self>, spec: RunSpec) -> Result<Run, ApiError> {
        spec.validate()?;
        let initial = initial_policy(&spec)?;
        let id = format!("run-{}", &uuid::Uuid::new_v4().simple().to_string()[..12]);
        let created = now_ms();
        let row = self
            .store
            .create_run(&id, &spec, created, &initial)
            .await
            .map_err(store_error)?;
        let state = RunState {
            iteration: 1,
            policy_version: 1,
            beta: spec.beta(1),
            status: RunStatus::Collecting,
            best_version: 0,
        };
        let meta = PolicyMeta {
            version: 1,
            created_at_ms: created,
            trained_after_iteration: 0,
            beta: spec.beta(1),
            dataset_size: 0,
            fit_seconds: 0.0,
            evaluation: None,
        };
        let (spec_dim, irl_options) = (spec.observation_dim as usize, spec.irl_options_in_use());
        let handle = Arc::new(RunHandle {
            key: row.key,
            id: id.clone(),
            spec,
            created_at_ms: created,
            state: watch::Sender::new(state),
            counts: Mutex::new(HashMap::new()),
            newest: RwLock::new(Arc::new(PublishedPolicy {
                meta: meta.clone(),
                policy: initial,
            })),
            history: Mutex::new(vec![meta]),
            wake: Notify::new(),
            queue_wake: Notify::new(),
            online_inbox: Mutex::new(Vec::new()),
            append_lock: tokio::sync::Mutex::new(()),
            ingest_log: Mutex::new(std::collections::VecDeque::new()),
            reset_pools: Mutex::new(None),
            discriminators: RwLock::new(vec![Arc::new(crate::irl::Discriminator::initial(
                spec_dim,
                &irl_options,
                created,
            ))]),
            discriminator_watch: watch::Sender::new(0),
        });
        tracing::info!(run = %id, name = %handle.spec.name, algorithm = handle.spec.algorithm.as_str(), "created run");
        let run = handle.snapshot();
        self.register(handle);
        Ok(run)
    }

    pub fn run(&self, id: &str) -> Result<Arc<RunHandle>, ApiError> {
        self.runs
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .get(id)
            .cloned()
            .ok_or_else(|| ApiError::NotFound(format!("run_id: no run {id:?}")))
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

    /// Opens a session on a run, or resumes `resume` (its last committed sequence tells the
    /// worker which batches it may drop).
    pub async fn open_session(
        &self,
        run_id: &str,
        worker: &str,
        resume: Option<&str>,
    ) -> Result<(Arc<Session>, u64), ApiError> {
        let run = self.run(run_id)?;
        if let Some(id) = resume {
            // One read: the row gives both the session and its last committed sequence.
            let row = self.session_row(id).await?;
            let last_sequence = row.last_sequence;
            let session = match self.cached_session(id) {
                Some(session) => session,
                None => self.session_from_row(row)?,
            };
            if session.run.id != run.id {
                return Err(FieldError::new(
                    "session_id",
                    format!("session {id:?} belongs to another run"),
                )
                .into());
            }
            return Ok((session, last_sequence));
        }
        let id = format!("ses-{}", uuid::Uuid::new_v4().simple());
        let row = self
            .store
            .open_session(run.key, &id, worker, now_ms())
            .await
            .map_err(store_error)?;
        Ok((self.cache_session(row.key, id, run), 0))
    }

    /// Finds a session, also one opened before a restart.
    pub async fn session(&self, id: &str) -> Result<Arc<Session>, ApiError> {
        if let Some(session) = self.cached_session(id) {
            return Ok(session);
        }
        let row = self.session_row(id).await?;
        self.session_from_row(row)
    }

    fn cached_session(&self, id: &str) -> Option<Arc<Session>> {
        self.sessions
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .get(id)
            .cloned()
    }

    async fn session_row(&self, id: &str) -> Result<crate::store::SessionRow, ApiError> {
        self.store
            .session(id)
            .await
            .map_err(store_error)?
            .ok_or_else(|| ApiError::NotFound(format!("session_id: no session {id:?}")))
    }

    fn session_from_row(&self, row: crate::store::SessionRow) -> Result<Arc<Session>, ApiError> {
        let run = self
            .runs()
            .into_iter()
            .find(|r| r.key == row.run_key)
            .ok_or_else(|| {
                ApiError::NotFound(format!("session_id: session {:?} has no run", row.id))
            })?;
        Ok(self.cache_session(row.key, row.id, run))
    }

    fn cache_session(&self, key: i64, id: String, run: Arc<RunHandle>) -> Arc<Session> {
        let session = Arc::new(Session {
            key,
            id: id.clone(),
            run,
        });
        self.sessions
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id, session.clone());
        session
    }

    /// Validates a batch against its run and commits it in one transaction, or stores
    /// nothing of it. A sequence at or below the session's last is a resend and stores nothing.
    #[tracing::instrument(skip(self, session, steps), fields(run = %session.run.id, session = %session.id, steps = steps.len()))]
    pub async fn append_batch(
        &self,
        session: &Session,
        sequence: u64,
        steps: Vec<Step>,
    ) -> Result<BatchReceipt, ApiError> {
        let run = &session.run;
        let _in_order = if run.spec.online {
            Some(run.append_lock.lock().await)
        } else {
            None
        };
        let result = self.validate_and_append(session, sequence, &steps).await;
        match result {
            Ok(AppendOutcome::Committed {
                steps: n,
                by_iteration,
                last_step_id,
                capped,
            }) => {
                if run.spec.online {
                    // Handed over before the counters move, so a trainer that sees the quota
                    // met finds every counted step in its inbox.
                    let stored = capped.unwrap_or(steps);
                    let first_id = last_step_id - stored.len() as i64 + 1;
                    let samples = stored.into_iter().enumerate().filter_map(|(k, step)| {
                        step.expert_label.map(|label| OnlineSample {
                            step_id: first_id + k as i64,
                            observation: step.observation,
                            label,
                        })
                    });
                    run.online_inbox
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .extend(samples);
                }
                run.record_batch(&by_iteration);
                let labeled: u64 = by_iteration.iter().map(|c| c.labeled_steps).sum();
                self.metrics.batch_committed(&run.id, u64::from(n), labeled);
                let current = run.state().iteration;
                if by_iteration.iter().any(|c| c.iteration == current) {
                    run.wake.notify_one();
                }
                if labeled < u64::from(n) {
                    run.queue_wake.notify_one();
                }
                Ok(self.receipt(run, sequence, n, false))
            }
            Ok(AppendOutcome::Duplicate) => {
                self.metrics.batch_duplicate(&run.id);
                Ok(self.receipt(run, sequence, 0, true))
            }
            Err(err) => {
                self.metrics.batch_rejected(&run.id);
                tracing::warn!(error = %err, "rejected batch");
                Err(err)
            }
        }
    }

    fn validate_batch(&self, run: &RunHandle, steps: &[Step]) -> Result<(), FieldError> {
        if steps.len() > self.max_batch_steps as usize {
            return Err(FieldError::new(
                "steps",
                format!(
                    "the batch has {} steps, more than the limit of {}",
                    steps.len(),
                    self.max_batch_steps
                ),
            ));
        }
        let version = run.state().policy_version;
        for (i, step) in steps.iter().enumerate() {
            step.validate(&run.spec, version)
                .map_err(|e| e.within(&format!("steps[{i}]")))?;
        }
        Ok(())
    }

    async fn validate_and_append(
        &self,
        session: &Session,
        sequence: u64,
        steps: &[Step],
    ) -> Result<AppendOutcome, ApiError> {
        if sequence == 0 || sequence > i64::MAX as u64 {
            return Err(FieldError::new(
                "sequence",
                format!("{sequence} is not in 1..={}", i64::MAX),
            )
            .into());
        }
        let run = &session.run;
        if let Err(err) = self.validate_batch(run, steps) {
            // A resend of a batch committed before is acked as such even if it no longer
            // passes (a smaller max_batch_steps after a restart): it was valid when stored.
            // Checked only on failure, so the hot path pays nothing for it.
            let last = self
                .store
                .session_by_key(session.key)
                .await
                .map_err(store_error)?
                .map_or(0, |row| row.last_sequence);
            if sequence <= last {
                return Ok(AppendOutcome::Duplicate);
            }
            return Err(err.into());
        }
        let uncertainty = self.uncertainty(run, steps);
        // Labels the workers give count against the budget as they arrive; labels from the
        // queue are held to it when they are handed out.
        let label_budget = if run.spec.labeling.labels_arrive_later() {
            None
        } else {
            run.spec.labeling.budget_per_iteration
        };
        self.store
            .append_batch(
                run.key,
                session.key,
                sequence,
                steps,
                &uncertainty,
                label_budget,
                self.clock.now_ms(),
            )
            .await
            .map_err(store_error)
    }

    /// For unlabeled steps of a discrete run: 1 − (p₁ − p₂), the margin between the current
    /// learner's two likeliest actions, turned into "how unsure": the queue's
    /// most-uncertain-first order. Empty when nothing would use it.
    fn uncertainty(&self, run: &RunHandle, steps: &[Step]) -> Vec<Option<f64>> {
        if run.spec.labeling.order != crate::domain::QueueOrder::MostUncertainFirst
            || steps.iter().all(|s| s.expert_label.is_some())
        {
            return Vec::new();
        }
        let newest = run.newest_policy();
        steps
            .iter()
            .map(|step| {
                if step.expert_label.is_some() {
                    return None;
                }
                let context = ActContext {
                    t: step.t,
                    draw: 0.0,
                };
                let p = newest.policy.probabilities(&step.observation, context)?;
                let mut sorted: Vec<f64> = p.iter().copied().collect();
                sorted.sort_by(|a, b| b.total_cmp(a));
                Some(1.0 - (sorted[0] - sorted.get(1).copied().unwrap_or(0.0)))
            })
            .collect()
    }

    fn receipt(
        &self,
        run: &RunHandle,
        sequence: u64,
        committed: u32,
        duplicate: bool,
    ) -> BatchReceipt {
        let state = run.state();
        BatchReceipt {
            sequence,
            committed_steps: committed,
            duplicate,
            state,
            collecting: run.collecting_in(state),
        }
    }

    /// A stored version of a run with its weights; `version` 0 is the newest.
    pub async fn policy(
        &self,
        run: &RunHandle,
        version: u32,
    ) -> Result<Arc<PublishedPolicy>, ApiError> {
        let newest = run.newest_policy();
        if version == 0 || version == newest.meta.version {
            return Ok(newest);
        }
        let (meta, policy) = self
            .store
            .policy(run.key, version)
            .await
            .map_err(store_error)?
            .ok_or_else(|| {
                ApiError::NotFound(format!(
                    "version: run {} has no policy version {version} (newest is {})",
                    run.id, newest.meta.version
                ))
            })?;
        Ok(Arc::new(PublishedPolicy { meta, policy }))
    }

    /// Scores of evaluated versions, for picking the best.
    pub fn evaluated_versions(run: &RunHandle) -> Vec<(u32, Evaluation)> {
        run.history()
            .iter()
            .filter_map(|m| m.evaluation.map(|e| (m.version, e)))
            .collect()
    }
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
            let architecture = config
                .cnn(input)
                .map_err(|m| FieldError::new("learner.image_height", m))?;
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

/// Store errors as the core reports them: order violations are the caller's fault.
pub fn store_error(err: StoreError) -> ApiError {
    match err {
        StoreError::Order(field) => ApiError::InvalidArgument(field),
        StoreError::UnknownSession(key) => {
            ApiError::NotFound(format!("session_id: no session {key}"))
        }
        StoreError::Sql(e) => ApiError::Internal(e.into()),
        StoreError::Corrupt(message) => ApiError::Internal(anyhow::anyhow!(message)),
        StoreError::Exists(message) => ApiError::Conflict(message),
    }
}
