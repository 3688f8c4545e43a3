//! Ingest: a batch of steps validated against its run and group-committed (its transaction
//! may hold other sessions' batches too), or nothing of it stored; then the run's counters
//! move, the online learner's inbox fills, and the trainer and the webhook expert are woken.
//! An ack is sent only after the commit.
//!
//! The component owns the `sessions`, `steps`, `iteration_stats`, `batch_digests` and
//! `open_episodes` tables (the aggregated dataset D as it is written; fits read it through
//! [`Aggregate`](super::aggregate::Aggregate)). The commit cuts each iteration exactly at the
//! run's quota ([`Cut`]): what arrives past it is stored as surplus, outside D, and every
//! receipt says what the iteration still [`Wants`].
//!
//! | file | what lives there |
//! | --- | --- |
//! | `mod.rs` | [`Ingest`]: a batch validated, queued, committed, acked |
//! | [`sessions`] | workers' sessions, opened and resumed |
//! | `cache.rs` | the sessions held in memory ([`Session`]), the least recently used dropped past a bound |
//! | [`committer`] | the group committer: the batches waiting while a group commits form the next |

mod cache;
mod committer;
pub mod sessions;

use std::sync::Arc;

use super::core::Core;
use super::faults::Work;
use super::labeling::Labeling;
use super::run::{LocalCount, RunHandle, RunState, Wants};
use super::runs::Runs;
use crate::domain::step::BatchDigest;
use crate::domain::{ApiError, EvaluationRequest, FieldError, Step};
use crate::learn::model::{ActContext, Policy};
use crate::store::{AppendOutcome, Cut, NewBatch, Store};
use cache::{SessionCache, SESSION_CACHE_CAPACITY};
use committer::{Committing, GroupCommitter};

pub use cache::Session;

/// Batches with at most this many steps to score for the labeling queue are scored on the
/// calling task; bigger ones on the compute pool.
const INLINE_SCORED_STEPS: usize = 8;

/// The largest batch accepted by default.
pub const DEFAULT_MAX_BATCH_STEPS: u32 = 4096;

/// What a committed (or resent) batch tells the worker.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchReceipt {
    pub sequence: u64,
    pub committed_steps: u32,
    pub duplicate: bool,
    pub state: RunState,
    pub collecting: bool,
    /// What the iteration still takes into D, as of this receipt.
    pub wants: Wants,
    /// The evaluation episodes the race for the best version asks workers for.
    pub evaluation_requests: Vec<EvaluationRequest>,
}

/// A batch validated and queued for the group commit (or answered already, as a resend):
/// [`Ingest::batch_committed`] waits for its commit and gives the receipt.
pub struct QueuedBatch {
    run: Arc<RunHandle>,
    /// The session's key, for the frames its steps brought.
    session_key: i64,
    sequence: u64,
    /// The batch's place in the group commit; `None` for a resend of a committed batch that
    /// no longer passes validation, acked as a duplicate.
    commit: Option<Committing>,
    /// When it was queued (the core's clock): the time its commit says the worker was seen.
    seen_ms: i64,
    /// Held until the batch's counts are in memory.
    _counting: LocalCount,
}

/// Sessions, batches and the group commit: the write side of the aggregated dataset.
pub struct Ingest {
    core: Arc<Core>,
    store: Store,
    runs: Arc<Runs>,
    /// Where the frames that steps bring are kept, beside their label requests.
    labeling: Arc<Labeling>,
    /// The largest batch accepted.
    max_batch_steps: u32,
    sessions: SessionCache,
    /// Where batches wait for the group commit.
    committer: GroupCommitter,
}

impl Ingest {
    pub(super) fn new(
        core: Arc<Core>,
        store: Store,
        runs: Arc<Runs>,
        labeling: Arc<Labeling>,
        max_batch_steps: u32,
    ) -> Self {
        Ingest {
            committer: GroupCommitter::start(store.clone()),
            sessions: SessionCache::new(SESSION_CACHE_CAPACITY),
            core,
            store,
            runs,
            labeling,
            max_batch_steps,
        }
    }

    /// The largest batch this server accepts, which sessions tell their workers.
    pub fn max_batch_steps(&self) -> u32 {
        self.max_batch_steps
    }

    /// Validates a batch against its run and commits it whole, or stores nothing of it. A sequence at or below the session's last is a resend and stores nothing.
    pub async fn append_batch(
        &self,
        session: &Session,
        sequence: u64,
        steps: Vec<Step>,
    ) -> Result<BatchReceipt, ApiError> {
        let run = &session.run;
        // An online run's inbox takes its steps in commit order: one batch at a time.
        let _in_order = if run.spec.online {
            Some(run.append_lock.lock().await)
        } else {
            None
        };
        let queued = self.queue_batch(session, sequence, steps).await?;
        self.batch_committed(queued).await
    }

    /// The first half of [`Ingest::append_batch`]: validates the batch and queues it for the
    /// group commit. A session's batches queued one after the other are committed in that
    /// order, so its stream validates the next batch while the one before commits. Not for
    /// online runs, whose batches go through `append_batch` one at a time.
    #[tracing::instrument(skip(self, session, steps), fields(run = %session.run.id, session = %session.id, steps = steps.len()))]
    pub async fn queue_batch(
        &self,
        session: &Session,
        sequence: u64,
        steps: Vec<Step>,
    ) -> Result<QueuedBatch, ApiError> {
        let run = session.run.clone();
        let counting = run.counting();
        let seen_ms = self.core.clock.now_ms();
        match self
            .validate_and_queue(session, sequence, steps, seen_ms)
            .await
        {
            Ok(commit) => Ok(QueuedBatch {
                run,
                session_key: session.key,
                sequence,
                commit,
                seen_ms,
                _counting: counting,
            }),
            Err(err) => Err(self.rejected(&run, err)),
        }
    }

    /// The second half of [`Ingest::append_batch`]: waits for the batch's commit, then moves
    /// the run's counters, fills the online learner's inbox and wakes the trainer and the
    /// labeling queue.
    pub async fn batch_committed(&self, queued: QueuedBatch) -> Result<BatchReceipt, ApiError> {
        let QueuedBatch {
            run,
            session_key,
            sequence,
            commit,
            seen_ms,
            _counting,
        } = queued;
        let outcome = match commit {
            Some(commit) => commit.outcome().await,
            None => Ok(AppendOutcome::Duplicate),
        };
        match outcome.map_err(ApiError::from) {
            Ok(AppendOutcome::Committed {
                mut steps,
                by_iteration,
                set_aside,
                last_step_id,
            }) => {
                let n = steps.len() as u32;
                // The frames go in after their batch, beside the label requests (store/frames.rs).
                let frames = take_frames(&mut steps, last_step_id);
                self.labeling.store_frames(&run, session_key, frames).await;
                if run.spec.online {
                    // Handed over before the counters move, so a trainer that sees the quota
                    // met finds every counted step in its inbox.
                    let first_id = last_step_id - steps.len() as i64 + 1;
                    let closed: Vec<u32> = by_iteration
                        .iter()
                        .filter(|c| c.closed)
                        .map(|c| c.iteration)
                        .collect();
                    run.hand_over_online(session_key, steps, first_id, &closed);
                }
                run.record_commit(&by_iteration, &set_aside);
                // The store wrote the same time down with the session's cursor.
                run.saw_worker(seen_ms);
                let labeled: u64 = by_iteration.iter().map(|c| c.labeled_steps).sum();
                self.core
                    .metrics
                    .batch_committed(&run.id, u64::from(n), labeled);
                let current = run.state().iteration;
                if by_iteration.iter().any(|c| c.iteration == current) {
                    run.wake.notify_one();
                }
                if labeled < u64::from(n) {
                    run.queue_wake.notify_one();
                }
                Ok(self.receipt(&run, sequence, n, false))
            }
            Ok(AppendOutcome::Duplicate) => {
                self.core.metrics.batch_duplicate(&run.id);
                Ok(self.receipt(&run, sequence, 0, true))
            }
            Err(err) => Err(self.rejected(&run, err)),
        }
    }

    fn rejected(&self, run: &RunHandle, err: ApiError) -> ApiError {
        self.core.metrics.batch_rejected(&run.id);
        tracing::warn!(run = %run.id, error = %err, "rejected batch");
        err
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

    async fn validate_and_queue(
        &self,
        session: &Session,
        sequence: u64,
        steps: Vec<Step>,
        now_ms: i64,
    ) -> Result<Option<Committing>, ApiError> {
        if sequence == 0 || sequence > i64::MAX as u64 {
            return Err(FieldError::new(
                "sequence",
                format!("{sequence} is not in 1..={}", i64::MAX),
            )
            .into());
        }
        let run = &session.run;
        // Steps of a version this replica has not seen yet: published by another replica (the
        // one a failed-over worker came from) and not yet followed here.
        let newest_acted = steps.iter().map(|s| s.policy_version).max().unwrap_or(0);
        if newest_acted > run.state().policy_version {
            self.runs.read_back_if_behind(run).await?;
        }
        if let Err(err) = self.validate_batch(run, &steps) {
            // A resend of a batch committed before is acked as such even if it no longer
            // passes (a smaller max_batch_steps after a restart): it was valid when stored.
            // Checked only on failure, so the hot path pays nothing for it.
            let digest = BatchDigest::of(&steps);
            if self
                .store
                .is_resend_of_committed(session.key, sequence, digest)
                .await?
            {
                return Ok(None);
            }
            return Err(err.into());
        }
        let (steps, uncertainty) = self.uncertainty(run, steps).await?;
        // Labels the workers give count against the budget as they arrive; labels from the
        // queue are held to it when they are handed out.
        let label_budget = if run.spec.labeling.labels_arrive_later() {
            None
        } else {
            run.spec.labeling.budget_per_iteration
        };
        let queued = self
            .committer
            .queue(NewBatch {
                run_key: run.key,
                session_key: session.key,
                sequence,
                digest: BatchDigest::of(&steps),
                steps,
                uncertainty,
                label_budget,
                cut: Some(cut_of(&run.spec)),
                now_ms,
            })
            .await?;
        Ok(Some(queued))
    }

    /// For unlabeled steps of a discrete run: 1 − (p₁ − p₂), the margin between the current
    /// learner's two likeliest actions, turned into "how unsure": the queue's
    /// most-uncertain-first order. Empty when nothing would use it. A batch of more than a
    /// few such steps is scored on the compute pool.
    async fn uncertainty(
        &self,
        run: &RunHandle,
        steps: Vec<Step>,
    ) -> Result<(Vec<Step>, Vec<Option<f64>>), ApiError> {
        if run.spec.labeling.order != crate::domain::QueueOrder::MostUncertainFirst {
            return Ok((steps, Vec::new()));
        }
        let unlabeled = steps.iter().filter(|s| s.expert_label.is_none()).count();
        if unlabeled == 0 {
            return Ok((steps, Vec::new()));
        }
        let newest = run.newest_policy();
        let score = move |steps: &[Step]| -> Vec<Option<f64>> {
            steps
                .iter()
                .map(|s| {
                    s.expert_label
                        .is_none()
                        .then(|| uncertainty_of(&newest.policy, s.t, &s.observation))
                        .flatten()
                })
                .collect()
        };
        if unlabeled <= INLINE_SCORED_STEPS {
            let scores = score(&steps);
            return Ok((steps, scores));
        }
        // The steps go to the job and come back with their scores: nothing is copied.
        self.core
            .compute(&run.id, Work::Uncertainty, move || {
                let scores = score(&steps);
                Ok((steps, scores))
            })
            .await
            .map_err(ApiError::Internal)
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
            wants: run.wants_in(state),
            evaluation_requests: run.evaluation_requests(),
        }
    }
}

/// Where the commit cuts a run's iterations: at its quota (the labeled steps held to its label
/// budget), counting labeled steps, or for runs whose labels come later the steps of D.
fn cut_of(spec: &crate::domain::RunSpec) -> Cut {
    let quota = spec.labeled_quota();
    Cut {
        steps: quota.steps,
        episodes: quota.episodes,
        counts_labels: !spec.labeling.labels_arrive_later(),
    }
}

/// The frames of a committed batch's steps of D (a surplus step waits for no label), with the
/// ids the steps were stored under.
fn take_frames(steps: &mut [Step], last_step_id: i64) -> Vec<crate::store::frames::NewFrame> {
    let first_id = last_step_id - steps.len() as i64 + 1;
    steps
        .iter_mut()
        .enumerate()
        .filter_map(|(k, step)| {
            step.frame.take().filter(|_| step.aggregate).map(|frame| {
                crate::store::frames::NewFrame {
                    step_id: first_id + k as i64,
                    episode: step.episode as i64,
                    t: step.t,
                    media_type: frame.media_type.as_str(),
                    data: frame.data,
                }
            })
        })
        .collect()
}

/// 1 − (p₁ − p₂) for the step at `t` with `observation`: how unsure the policy is between
/// its two likeliest actions, and for a multi-discrete space the most of that over its
/// components; `None` where it gives no probabilities (continuous actions).
fn uncertainty_of(policy: &Policy, t: u32, observation: &[f32]) -> Option<f64> {
    let p = policy.probabilities(observation, ActContext { t, draw: 0.0 })?;
    let blocks = policy.action_space.blocks()?;
    let mut most: Option<f64> = None;
    let mut start = 0;
    for n in blocks {
        let mut block: Vec<f64> = p.iter().skip(start).take(n).copied().collect();
        start += n;
        block.sort_by(|a, b| b.total_cmp(a));
        let Some(&first) = block.first() else {
            continue;
        };
        let unsure = 1.0 - (first - block.get(1).copied().unwrap_or(0.0));
        most = Some(most.map_or(unsure, |m: f64| m.max(unsure)));
    }
    most
}
