//! A run held in memory: its spec, its live state and counters, its newest policy and the
//! versions of its learned reward. Ingest, the labeling queue and the trainer move it on;
//! transports read it.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Mutex, RwLock};

use tokio::sync::{watch, Notify};

use crate::clock::now_ms;
use crate::domain::{
    Action, Evaluation, Failure, Failures, IterationSummary, Run, RunSpec, RunStatus, Transition,
};
use crate::domain::{EvaluationRequest, IterationStats, PolicyMeta, Step};
use crate::irl::reward::StepReport;
use crate::irl::Discriminator;
use crate::learn::model::Policy;

mod follow;
mod rewards;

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

/// What the iteration being collected still takes into D, as a session hears it (in
/// `OpenSession` and every ack): a worker rolls out no more than that.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Wants {
    /// Steps that count toward the step quota; `None`: the quota has no step bound.
    pub steps: Option<u64>,
    /// Whole episodes beyond those done and under way; `None`: no episode bound.
    pub episodes: Option<u64>,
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
    /// Online mode under an episode quota: the labeled steps held back from the learner
    /// (an episode left unfinished, or under way when its iteration closes, is set aside by
    /// the commit and never reaches it).
    online_held: Mutex<OnlineHeld>,
    /// Online mode: held across a batch's commit and its hand-over to the inbox, so samples
    /// reach the learner in step-id order.
    pub(crate) append_lock: tokio::sync::Mutex<()>,
    /// Held while the best version is decided and written: by a fit publishing a version and
    /// by a reported evaluation, so neither decides on the other's stale history.
    pub(crate) evaluation_lock: tokio::sync::Mutex<()>,
    /// Workers' evaluations: the episodes the race for the best version asks for next, as
    /// the last stored report left it (empty once it is settled).
    evaluation_requests: Mutex<Vec<EvaluationRequest>>,
    /// Inverse RL: the versions of the learned reward, the newest one (and version 0) with
    /// their weights.
    pub(crate) discriminators: RwLock<RewardVersions>,
    /// The newest discriminator version, for watchers.
    pub(crate) discriminator_watch: watch::Sender<u32>,
    /// (time ms, steps committed so far) after each batch of the last minute, for the
    /// ingest rate.
    ingest_log: Mutex<VecDeque<(i64, u64)>>,
    /// The expert and offline datasets as `SampleResets` draws from them, until one changes;
    /// held while they are read, so concurrent calls read them once.
    pub(crate) reset_pools: tokio::sync::Mutex<Option<Arc<ResetPools>>>,
    /// The trainer's failed attempts since the server started.
    failures: Mutex<Failures>,
    /// Why the run failed, once it has.
    failed_reason: Mutex<Option<String>>,
    /// Whether this replica trains the run now (it holds the run's trainer lease): its
    /// webhook expert runs only then.
    trainer_here: watch::Sender<bool>,
    /// Commits of this replica whose counts are not yet in `counts`, and a number that moves
    /// with each such commit: the counters read back from the store replace those in memory
    /// only when no local commit came between (`service::follow`).
    local_counts: Mutex<(u32, u64)>,
    /// Hidden from the lists of runs unless they are asked for; with a number that moves with
    /// each change made here, so that a head read before such a change cannot undo it
    /// (`service::follow`).
    archived: Mutex<(bool, u64)>,
    /// When a worker last opened a session or had a batch committed (the core's clock; 0:
    /// never). Kept in memory as it moves; the store has it with each session's cursor.
    last_worker_seen_ms: AtomicI64,
    /// The run was deleted: the handles still held (a session in the cache, a stream) find
    /// it gone.
    deleted: AtomicBool,
}

/// Held by a commit of this replica (a batch, a submission of labels) from before it commits
/// until its counts are in memory.
pub(crate) struct LocalCount(Arc<RunHandle>);

impl Drop for LocalCount {
    fn drop(&mut self) {
        let mut counts = self
            .0
            .local_counts
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        counts.0 -= 1;
        counts.1 += 1;
    }
}

/// A run's uploaded transitions as reset states are drawn from them: each pool a seeded
/// uniform sample of at most [`MAX_POOL_TRANSITIONS`](super::rewards::MAX_POOL_TRANSITIONS)
/// transitions, the whole of its datasets in upload order when they hold no more.
pub struct ResetPools {
    pub expert: Vec<Transition>,
    pub offline: Vec<Transition>,
    /// The start states (t = 0) of both kinds, expert first.
    pub starts: Vec<Transition>,
    /// How many transitions the expert and the offline datasets hold.
    pub expert_total: u64,
    pub offline_total: u64,
}

impl ResetPools {
    /// Transitions held in memory, at most 3 × `MAX_POOL_TRANSITIONS`.
    pub fn held(&self) -> usize {
        self.expert.len() + self.offline.len() + self.starts.len()
    }
}

/// Older reward versions read back from the store that a run keeps, the most recently asked
/// for: a client that asks for the same old version again and again reads it once.
const RECENT_DISCRIMINATORS: usize = 4;

/// What one version of the learned reward measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardReport {
    pub version: u32,
    pub iteration: u32,
    pub report: Option<StepReport>,
}

/// The versions of a run's learned reward as the run holds them: version 0 and the newest
/// with their weights, a few others read back lately, and what every version measured. The
/// weights of older versions (an MLP discriminator's can be megabytes) stay in the store, so
/// that what a run holds does not grow with its versions beyond a few numbers each.
#[derive(Debug, Clone)]
pub struct RewardVersions {
    initial: Arc<Discriminator>,
    newest: Arc<Discriminator>,
    /// Every version after 0, oldest first.
    reports: Vec<RewardReport>,
    recent: VecDeque<Arc<Discriminator>>,
}

impl RewardVersions {
    /// Version 0 (the zero reward), the newest stored version if any, and what each stored
    /// version measured.
    pub fn new(
        initial: Discriminator,
        newest: Option<Discriminator>,
        reports: Vec<RewardReport>,
    ) -> Self {
        let initial = Arc::new(initial);
        RewardVersions {
            newest: newest.map_or_else(|| initial.clone(), Arc::new),
            initial,
            reports,
            recent: VecDeque::new(),
        }
    }

    /// The version held in memory, if it is.
    fn held(&self, version: u32) -> Option<Arc<Discriminator>> {
        [&self.newest, &self.initial]
            .into_iter()
            .chain(&self.recent)
            .find(|d| d.version == version)
            .cloned()
    }
}

/// What a [`RunHandle`] starts from: a run just created, or one loaded from the store.
pub struct RunParts {
    pub key: i64,
    pub id: String,
    pub spec: RunSpec,
    pub created_at_ms: i64,
    pub state: RunState,
    /// Counters per iteration.
    pub counts: Vec<IterationStats>,
    /// Every published version, oldest first.
    pub history: Vec<PolicyMeta>,
    /// The newest version with its weights.
    pub newest: PublishedPolicy,
    /// The versions of the learned reward.
    pub discriminators: RewardVersions,
    /// Why the run failed, if it did (its status is then failed).
    pub failed_reason: Option<String>,
    pub archived: bool,
    /// When a worker was last seen (0: never).
    pub last_worker_seen_ms: i64,
}

/// Online mode under an episode quota: each session's episode under way, and the labeled
/// steps of ended episodes that wait for an earlier episode still under way, by step id.
#[derive(Debug, Default)]
struct OnlineHeld {
    open: HashMap<i64, OnlineEpisode>,
    ended: std::collections::BTreeMap<i64, OnlineSample>,
}

/// Online mode: a session's episode under way, (episode, iteration), from its first row on.
#[derive(Debug)]
struct OnlineEpisode {
    key: (u64, u32),
    first_id: i64,
    samples: Vec<OnlineSample>,
}

/// A committed labeled step handed to an online learner without a trip through the store.
#[derive(Debug, Clone)]
pub struct OnlineSample {
    pub step_id: i64,
    pub observation: Vec<f32>,
    pub label: Action,
}

impl RunHandle {
    pub fn new(parts: RunParts) -> Self {
        let newest_discriminator = parts.discriminators.newest.version;
        RunHandle {
            key: parts.key,
            id: parts.id,
            spec: parts.spec,
            created_at_ms: parts.created_at_ms,
            state: watch::Sender::new(parts.state),
            counts: Mutex::new(parts.counts.into_iter().map(|c| (c.iteration, c)).collect()),
            newest: RwLock::new(Arc::new(parts.newest)),
            history: Mutex::new(parts.history),
            wake: Notify::new(),
            queue_wake: Notify::new(),
            online_inbox: Mutex::new(Vec::new()),
            online_held: Mutex::new(OnlineHeld::default()),
            append_lock: tokio::sync::Mutex::new(()),
            evaluation_lock: tokio::sync::Mutex::new(()),
            evaluation_requests: Mutex::new(Vec::new()),
            ingest_log: Mutex::new(VecDeque::new()),
            reset_pools: tokio::sync::Mutex::new(None),
            failures: Mutex::new(Failures::default()),
            failed_reason: Mutex::new(parts.failed_reason),
            discriminators: RwLock::new(parts.discriminators),
            discriminator_watch: watch::Sender::new(newest_discriminator),
            trainer_here: watch::Sender::new(false),
            local_counts: Mutex::new((0, 0)),
            archived: Mutex::new((parts.archived, 0)),
            last_worker_seen_ms: AtomicI64::new(parts.last_worker_seen_ms),
            deleted: AtomicBool::new(false),
        }
    }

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

    /// Scores of evaluated versions, oldest first, for picking the best.
    pub fn evaluated_versions(&self) -> Vec<(u32, Evaluation)> {
        self.history()
            .iter()
            .filter_map(|m| m.evaluation.clone().map(|e| (m.version, e)))
            .collect()
    }

    /// The evaluation episodes the race for the best version asks workers for.
    pub fn evaluation_requests(&self) -> Vec<EvaluationRequest> {
        self.evaluation_requests
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The race moved: these are the episodes it asks for now.
    pub(crate) fn request_evaluations(&self, requests: Vec<EvaluationRequest>) {
        *self
            .evaluation_requests
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = requests;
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
        if state.status.is_finished() {
            return false;
        }
        let counts = self.iteration_counts(state.iteration);
        !self.quota_met(&counts)
    }

    /// Whether an iteration's counts meet the quota as the commit cuts it: the steps that
    /// count (labeled ones, or for runs whose labels come later the steps of D) and the
    /// episodes; under an episode quota, once its episodes are whole and the commit closed it.
    fn quota_met(&self, counts: &IterationStats) -> bool {
        let quota = self.spec.labeled_quota();
        let collected = if self.spec.labeling.labels_arrive_later() {
            counts.aggregated
        } else {
            counts.labeled_steps
        };
        let met = quota.is_met(collected, counts.episodes);
        if quota.episodes > 0 {
            // Counts from before exact quotas have no close: their quota alone says.
            met && (counts.closed || counts.episodes_started == 0)
        } else {
            met
        }
    }

    /// What iteration `state.iteration` still takes into D: the steps its quota counts and
    /// the episodes it needs beyond those done and those under way (zero once it has them or
    /// the run is finished); `None` for a bound the quota does not set.
    pub fn wants_in(&self, state: RunState) -> Wants {
        let quota = self.spec.labeled_quota();
        let counts = self.iteration_counts(state.iteration);
        let collecting = self.collecting_in(state);
        let collected = if self.spec.labeling.labels_arrive_later() {
            counts.aggregated
        } else {
            counts.labeled_steps
        };
        let steps = (quota.steps > 0).then(|| {
            if collecting {
                u64::from(quota.steps).saturating_sub(collected)
            } else {
                0
            }
        });
        let episodes = (quota.episodes > 0).then(|| {
            if collecting {
                u64::from(quota.episodes).saturating_sub(counts.episodes + counts.episodes_open())
            } else {
                0
            }
        });
        Wants { steps, episodes }
    }

    /// True when it is time to fit: the current iteration's quota of labeled steps is in (for
    /// runs whose labels come later: its rollouts are collected and all of their steps are
    /// labeled), or the run's fit deadline has passed with the rollouts collected and some of
    /// them labeled (skipped requests are never labeled: give such runs a deadline).
    pub fn ready_to_fit(&self, now_ms: i64) -> bool {
        let state = self.state();
        if state.status.is_finished() {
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
            self.quota_met(&counts)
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

    /// Adds a committed batch's per-iteration counts (as the store counted them) and takes
    /// off what it set aside of the rows committed before.
    pub(crate) fn record_commit(
        &self,
        by_iteration: &[IterationStats],
        set_aside: &[IterationStats],
    ) {
        self.record_batch(by_iteration);
        let mut counts = self.counts.lock().unwrap_or_else(|p| p.into_inner());
        for removed in set_aside {
            if let Some(c) = counts.get_mut(&removed.iteration) {
                c.remove(removed);
            }
        }
    }

    /// Online mode: a committed batch's labeled steps (of session `session_key`, its first
    /// row `first_id`) handed to the learner's inbox, in step order. Under an episode quota
    /// an episode's steps wait until it ends whole, and the learner is handed the steps of
    /// ended episodes up to the first step of the earliest one still under way, so that it
    /// still takes them in id order (its cursor). `closed`: the iterations the batch closed,
    /// whose episodes still under way were set aside. (After a restart the learner replays D
    /// from the store, with whatever episodes were under way then.)
    pub(crate) fn hand_over_online(
        &self,
        session_key: i64,
        steps: Vec<Step>,
        first_id: i64,
        closed: &[u32],
    ) {
        let mut inbox = self.online_inbox.lock().unwrap_or_else(|p| p.into_inner());
        let samples = steps.into_iter().enumerate().map(|(k, step)| {
            let id = first_id + k as i64;
            let key = (step.episode, step.policy_version);
            let done = step.done;
            let sample = step.expert_label.map(|label| OnlineSample {
                step_id: id,
                observation: step.observation,
                label,
            });
            (id, key, done, sample)
        });
        if self.spec.labeled_quota().episodes == 0 {
            inbox.extend(samples.filter_map(|(.., sample)| sample));
            return;
        }
        let mut held = self.online_held.lock().unwrap_or_else(|p| p.into_inner());
        for (id, key, done, sample) in samples {
            let episode = held
                .open
                .entry(session_key)
                .or_insert_with(|| OnlineEpisode {
                    key,
                    first_id: id,
                    samples: Vec::new(),
                });
            if episode.key != key {
                // The episode before was left unfinished: set aside.
                *episode = OnlineEpisode {
                    key,
                    first_id: id,
                    samples: Vec::new(),
                };
            }
            episode.samples.extend(sample);
            if done {
                if let Some(ended) = held.open.remove(&session_key) {
                    held.ended
                        .extend(ended.samples.into_iter().map(|s| (s.step_id, s)));
                }
            }
        }
        held.open
            .retain(|_, episode| !closed.contains(&episode.key.1));
        let watermark = held
            .open
            .values()
            .map(|e| e.first_id)
            .min()
            .unwrap_or(i64::MAX);
        let later = held.ended.split_off(&watermark);
        let ready = std::mem::replace(&mut held.ended, later);
        inbox.extend(ready.into_values());
    }

    /// Online mode: the committed labeled steps not yet folded into the learner, taken.
    pub fn take_online_inbox(&self) -> Vec<OnlineSample> {
        std::mem::take(&mut *self.online_inbox.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// Moves an unfinished run's status; a finished run (completed, failed, cancelled) keeps
    /// its own, so a fit that ends after the run was cancelled leaves it cancelled.
    pub(crate) fn set_status(&self, status: RunStatus) {
        self.state.send_if_modified(|s| {
            if s.status.is_finished() || s.status == status {
                return false;
            }
            s.status = status;
            true
        });
    }

    /// Marks the run cancelled (the store has recorded it): watchers see the status, and the
    /// trainer and the webhook expert are woken to stop.
    pub(crate) fn mark_cancelled(&self) {
        self.state.send_if_modified(|s| {
            let changed = s.status != RunStatus::Cancelled;
            s.status = RunStatus::Cancelled;
            changed
        });
        self.wake.notify_one();
        self.queue_wake.notify_one();
    }

    /// Waits until the run is finished (completed, failed or cancelled).
    pub async fn until_finished(&self) {
        let mut state = self.state.subscribe();
        // The sender lives as long as the run: this waits, or returns once it is finished.
        let _ = state.wait_for(|s| s.status.is_finished()).await;
    }

    pub fn archived(&self) -> bool {
        self.archived.lock().unwrap_or_else(|p| p.into_inner()).0
    }

    /// A worker was seen at `at_ms` (a session opened, a batch committed).
    pub(crate) fn saw_worker(&self, at_ms: i64) {
        self.last_worker_seen_ms.fetch_max(at_ms, Ordering::Relaxed);
    }

    /// When a worker was last seen, if one was.
    pub fn last_worker_seen_ms(&self) -> Option<i64> {
        Some(self.last_worker_seen_ms.load(Ordering::Relaxed)).filter(|&ms| ms > 0)
    }

    /// Whether the run was deleted (its handle may still be held a moment).
    pub fn deleted(&self) -> bool {
        self.deleted.load(Ordering::Relaxed)
    }

    /// Marks the run deleted (the store has removed it): a run deleted while it ran (on
    /// another replica, or forced) is cancelled here too, so its tasks and watchers stop.
    pub(crate) fn mark_deleted(&self) {
        self.deleted.store(true, Ordering::Relaxed);
        if !self.state().status.is_finished() {
            self.mark_cancelled();
        }
    }

    /// The trainer's failed attempts so far.
    pub fn failures(&self) -> Failures {
        self.failures
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Counts a failed attempt in; returns the failures with it.
    pub(crate) fn record_failure(&self, failure: Failure) -> Failures {
        let mut failures = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        failures.record(failure);
        failures.clone()
    }

    /// Why the run failed, if it did.
    pub fn failed_reason(&self) -> Option<String> {
        self.failed_reason
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Marks the run failed (the store has recorded it); watchers see the status. A run
    /// cancelled meanwhile stays cancelled.
    pub(crate) fn mark_failed(&self, reason: String) {
        if self.state().status == RunStatus::Cancelled {
            return;
        }
        *self.failed_reason.lock().unwrap_or_else(|p| p.into_inner()) = Some(reason);
        self.set_status(RunStatus::Failed);
    }

    /// Installs a newly published version and moves the live state on; the failures in a
    /// row, if any, are over.
    pub(crate) fn publish(&self, published: PublishedPolicy, next: RunState) {
        self.failures
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .recovered();
        self.history
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(published.meta.clone());
        *self.newest.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(published);
        // A run cancelled while its version was written stays cancelled.
        self.state.send_modify(|s| {
            let cancelled = s.status == RunStatus::Cancelled;
            *s = next;
            if cancelled {
                s.status = RunStatus::Cancelled;
            }
        });
    }

    /// A version's evaluation changed (workers reported episodes of it; the store has it):
    /// its history entry and, if it is the newest, the newest policy's facts take it, and the
    /// best version moves to `best_version`.
    pub(crate) fn record_evaluation(
        &self,
        version: u32,
        evaluation: crate::domain::Evaluation,
        best_version: u32,
    ) {
        {
            let mut history = self.history.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(meta) = history.iter_mut().find(|m| m.version == version) {
                meta.evaluation = Some(evaluation.clone());
            }
        }
        {
            let mut newest = self.newest.write().unwrap_or_else(|p| p.into_inner());
            if newest.meta.version == version {
                let mut published = PublishedPolicy::clone(&newest);
                published.meta.evaluation = Some(evaluation);
                *newest = Arc::new(published);
            }
        }
        self.state.send_if_modified(|s| {
            let changed = s.best_version != best_version;
            s.best_version = best_version;
            changed
        });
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
    pub(crate) fn record_batch(&self, by_iteration: &[IterationStats]) {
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
            c.add(delta);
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
                    evaluation: meta.evaluation.clone(),
                    takeovers: c.takeovers,
                    episodes: c.episodes,
                    surplus_steps: c.surplus,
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
            failures: self.failures(),
            failed_reason: self.failed_reason(),
            archived: self.archived(),
            last_worker_seen_ms: self.last_worker_seen_ms(),
        }
    }
}
