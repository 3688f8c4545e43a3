//! Steps: the session cursor checks of the batch commit (the commit itself is the group
//! committer's, in [`super::commit`]), and the fits' reads of labeled steps.

use sqlx::{Row, SqliteConnection};

use super::commit::{NewBatch, QueuedBatch};
use super::{codec, IterationStats, Store, StoreError};
use crate::domain::step::BatchDigest;
use crate::domain::{ActionSpace, FieldError, Step};
use crate::learn::linear::Sample;

/// Which labeled steps a fit reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// All of the aggregated dataset D.
    All,
    /// The steps collected under one iteration's policy (SMILe, Forward Training, DART's
    /// noise estimate).
    Iteration(u32),
}

/// What committing a batch did.
#[derive(Debug, Clone, PartialEq)]
pub enum AppendOutcome {
    /// Stored: the batch's `steps` as stored (labels beyond a budget taken off), which
    /// added `by_iteration` to the per-iteration counters.
    Committed {
        steps: Vec<Step>,
        by_iteration: Vec<IterationStats>,
        /// The id of the batch's last row; its rows have the ids up to it, in order (0 when
        /// the batch had none).
        last_step_id: i64,
    },
    /// The session had committed this sequence before, with the same steps as far as its
    /// digest tells; nothing was written.
    Duplicate,
}

/// A labeled step as the trainer reads it.
#[derive(Debug, Clone)]
pub struct LabeledRow {
    pub id: i64,
    pub observation: Vec<u8>,
    pub expert_label: Vec<u8>,
}

impl LabeledRow {
    /// The step as a learner's sample, read as the run's observation dimension and action
    /// space say.
    pub fn decode(&self, input_dim: usize, space: &ActionSpace) -> anyhow::Result<Sample> {
        codec::decode_sample(
            self.id,
            &self.observation,
            &self.expert_label,
            input_dim,
            space,
        )
    }
}

impl Store {
    /// Commits one batch of a session, or nothing of it: queued for the group committer
    /// ([`super::commit`]), which commits it in one transaction with the batches of other
    /// sessions that wait with it, and answers once that transaction committed.
    ///
    /// A `sequence` at or below the session's last committed one is a resend: nothing is
    /// written and [`AppendOutcome::Duplicate`] says so, or an order error when the batch
    /// committed under that sequence had another digest. Otherwise the steps must move forward
    /// from the session's last step ([`crate::domain::step::check_order`]); the rows, the session's cursor and the
    /// per-iteration counters (iteration = the policy version a step acted under) are written
    /// together.
    ///
    /// Steps of the dataset without an expert label also get a labeling request, with the
    /// learner's uncertainty about the step when known.
    ///
    /// With a label budget, an iteration aggregates at most that many labeled steps: a
    /// labeled step beyond it is stored without its label and outside the dataset.
    pub async fn append_batch(&self, batch: NewBatch) -> Result<AppendOutcome, StoreError> {
        self.queue_batch(batch).await?.outcome().await
    }

    /// [`Store::append_batch`] in two halves: queues the batch and returns at once; its
    /// answer comes from [`QueuedBatch::outcome`]. A caller that queues its batches one after
    /// the other has them decided in that order, so a session can have its next batch queued
    /// while the one before commits.
    pub async fn queue_batch(&self, batch: NewBatch) -> Result<QueuedBatch, StoreError> {
        self.committer.queue(batch).await
    }

    /// Whether `sequence` is a resend of a batch the session committed, with the same steps
    /// as far as its digest tells (an order error when they differ).
    pub async fn is_resend_of_committed(
        &self,
        session_key: i64,
        sequence: u64,
        digest: BatchDigest,
    ) -> Result<bool, StoreError> {
        let mut conn = self.reader.acquire().await?;
        let last: Option<i64> =
            sqlx::query_scalar("SELECT last_sequence FROM sessions WHERE key = ?")
                .bind(session_key)
                .fetch_optional(&mut *conn)
                .await?;
        if sequence > last.unwrap_or(0) as u64 {
            return Ok(false);
        }
        check_resend(&mut conn, session_key, sequence, digest).await?;
        Ok(true)
    }

    /// Labeled steps of a run in `scope` with id above `after_id`, in id order, at most
    /// `limit`.
    pub async fn labeled_steps_after(
        &self,
        run_key: i64,
        scope: Scope,
        after_id: i64,
        limit: u32,
    ) -> Result<Vec<LabeledRow>, StoreError> {
        let rows = match scope {
            Scope::All => {
                sqlx::query(
                    "SELECT id, observation, expert_label FROM steps
                     WHERE run_key = ? AND id > ? AND expert_label IS NOT NULL ORDER BY id LIMIT ?",
                )
                .bind(run_key)
                .bind(after_id)
                .bind(limit)
                .fetch_all(&self.reader)
                .await?
            }
            Scope::Iteration(iteration) => {
                sqlx::query(
                    "SELECT id, observation, expert_label FROM steps
                     WHERE run_key = ? AND id > ? AND iteration = ? AND expert_label IS NOT NULL
                     ORDER BY id LIMIT ?",
                )
                .bind(run_key)
                .bind(after_id)
                .bind(iteration)
                .bind(limit)
                .fetch_all(&self.reader)
                .await?
            }
        };
        self.count_rows_read(rows.len());
        rows.into_iter()
            .map(|row| {
                Ok(LabeledRow {
                    id: row.try_get("id")?,
                    observation: row.try_get("observation")?,
                    expert_label: row.try_get("expert_label")?,
                })
            })
            .collect()
    }

    /// Counts the labeled steps of a run in `scope`: the N of a fit, known before it reads.
    pub async fn count_labeled(&self, run_key: i64, scope: Scope) -> Result<u64, StoreError> {
        let n: i64 = match scope {
            Scope::All => {
                sqlx::query_scalar(
                    "SELECT COUNT(*) FROM steps WHERE run_key = ? AND expert_label IS NOT NULL",
                )
                .bind(run_key)
                .fetch_one(&self.reader)
                .await?
            }
            Scope::Iteration(iteration) => {
                sqlx::query_scalar(
                    "SELECT COUNT(*) FROM steps
                 WHERE run_key = ? AND iteration = ? AND expert_label IS NOT NULL",
                )
                .bind(run_key)
                .bind(iteration)
                .fetch_one(&self.reader)
                .await?
            }
        };
        Ok(n as u64)
    }

    /// Counts a run's stored steps (for tests and reports; the hot path keeps counters).
    pub async fn count_steps(&self, run_key: i64) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE run_key = ?")
            .bind(run_key)
            .fetch_one(&self.reader)
            .await?;
        Ok(n as u64)
    }
}

/// Whether `sequence` was committed before (a resend); a gap after the session's
/// `last_sequence` is an order error.
pub(super) fn is_resend(sequence: u64, last_sequence: i64) -> Result<bool, StoreError> {
    if sequence <= last_sequence as u64 {
        return Ok(true);
    }
    let expected = last_sequence as u64 + 1;
    if sequence != expected {
        return Err(StoreError::Order(FieldError::new(
            "sequence",
            format!(
                "is {sequence}, expected {expected}: a session numbers its batches 1, 2, 3, ... without gaps"
            ),
        )));
    }
    Ok(false)
}

/// Refuses a resend whose steps differ from those committed under its sequence; a batch
/// without a stored digest (committed before digests were kept) passes.
pub(super) async fn check_resend(
    conn: &mut SqliteConnection,
    session_key: i64,
    sequence: u64,
    digest: BatchDigest,
) -> Result<(), StoreError> {
    let stored: Option<Vec<u8>> = sqlx::query_scalar(
        "SELECT digest FROM batch_digests WHERE session_key = ? AND sequence = ?",
    )
    .bind(session_key)
    .bind(sequence as i64)
    .fetch_optional(&mut *conn)
    .await?;
    match stored {
        Some(stored) if stored[..] != digest.0[..] => Err(resend_differs(sequence)),
        _ => Ok(()),
    }
}

/// The order error of a resend whose steps differ from those committed under `sequence`.
pub(super) fn resend_differs(sequence: u64) -> StoreError {
    StoreError::Order(FieldError::new(
        "sequence",
        format!(
            "batch {sequence} was committed before with other steps; a resend carries the same steps, new steps take the next sequence"
        ),
    ))
}
