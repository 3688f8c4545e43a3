//! Steps: the batch commit that ingests a session's steps, and the fits' reads of labeled
//! steps.
//!
//! [`Store::append_batch`] is one transaction on the single writer: the session's cursor,
//! the duplicate and order checks, the label budget, the rows in multi-row INSERTs kept under
//! SQLite's parameter limit (with a labeling request for each unlabeled dataset step), the
//! session cursor and the per-iteration counters. Its helpers take the transaction's
//! connection, so nothing of a batch commits apart from the rest; an ack means committed.

use sqlx::sqlite::SqliteRow;
use sqlx::{QueryBuilder, Row, Sqlite, SqliteConnection};

use super::{codec, IterationStats, Store, StoreError};
use crate::domain::step::{check_order, BatchDigest};
use crate::domain::{ActionSpace, FieldError, Step};
use crate::learn::linear::Sample;

/// Rows per INSERT statement: 15 parameters a row stays far below SQLite's 32766 limit.
const ROWS_PER_INSERT: usize = 1000;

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
    /// Stored: `steps` rows, which added `by_iteration` to the per-iteration counters.
    Committed {
        steps: u32,
        by_iteration: Vec<IterationStats>,
        /// The id of the batch's last row; its rows have the ids up to it, in order.
        last_step_id: i64,
        /// The steps as stored (labels beyond a budget taken off), when any were changed.
        capped: Option<Vec<Step>>,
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
    /// Commits one batch of a session in one transaction, or nothing of it.
    ///
    /// A `sequence` at or below the session's last committed one is a resend: nothing is
    /// written and [`AppendOutcome::Duplicate`] says so, or an order error when the batch
    /// committed under that sequence had another `digest`. Otherwise the steps must move forward
    /// from the session's last step ([`check_order`]); the rows, the session's cursor and the
    /// per-iteration counters (iteration = the policy version a step acted under) are written
    /// together.
    ///
    /// Steps of the dataset without an expert label also get a labeling request, with the
    /// learner's `uncertainty[i]` about step i when known (the slice may be shorter than the
    /// batch).
    ///
    /// With a `label_budget`, an iteration aggregates at most that many labeled steps: a
    /// labeled step beyond it is stored without its label and outside the dataset.
    ///
    /// Every statement runs inside this one transaction, in this order: the cursor read, the
    /// budget reads, the rows with their labeling requests chunk by chunk, the cursor update,
    /// the counters.
    #[allow(clippy::too_many_arguments)]
    pub async fn append_batch(
        &self,
        run_key: i64,
        session_key: i64,
        sequence: u64,
        digest: BatchDigest,
        steps: &[Step],
        uncertainty: &[Option<f64>],
        label_budget: Option<u32>,
        now_ms: i64,
    ) -> Result<AppendOutcome, StoreError> {
        let mut tx = self.writer.begin().await?;
        let cursor = session_cursor(&mut tx, session_key).await?;
        let last_sequence: i64 = cursor.try_get("last_sequence")?;
        if is_resend(sequence, last_sequence)? {
            check_resend(&mut tx, session_key, sequence, digest).await?;
            return Ok(AppendOutcome::Duplicate);
        }
        let last_episode: Option<i64> = cursor.try_get("last_episode")?;
        let last_t: Option<i64> = cursor.try_get("last_t")?;
        let last = last_episode.zip(last_t).map(|(e, t)| (e as u64, t as u32));
        check_order(steps, last)?;
        let capped = match label_budget {
            Some(budget) if steps.iter().any(|s| s.expert_label.is_some()) => {
                Some(cap_labels(&mut tx, run_key, steps, budget).await?)
            }
            _ => None,
        };
        let steps = capped.as_deref().unwrap_or(steps);

        let last_step_id =
            insert_steps(&mut tx, run_key, session_key, steps, uncertainty, now_ms).await?;
        let (episode, t) = steps
            .last()
            .map(|s| (Some(s.episode as i64), Some(s.t)))
            .unwrap_or((last_episode, last_t.map(|t| t as u32)));
        advance_cursor(&mut tx, session_key, sequence, (episode, t), steps.len()).await?;
        sqlx::query("INSERT INTO batch_digests (session_key, sequence, digest) VALUES (?, ?, ?)")
            .bind(session_key)
            .bind(sequence as i64)
            .bind(&digest.0[..])
            .execute(&mut *tx)
            .await?;
        let by_iteration = count_by_iteration(steps);
        add_to_counters(&mut tx, run_key, &by_iteration).await?;
        tx.commit().await?;
        Ok(AppendOutcome::Committed {
            steps: steps.len() as u32,
            by_iteration,
            last_step_id,
            capped,
        })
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

/// The session's batch cursor (last sequence, episode and step), read in the batch's
/// transaction.
async fn session_cursor(
    conn: &mut SqliteConnection,
    session_key: i64,
) -> Result<SqliteRow, StoreError> {
    sqlx::query("SELECT last_sequence, last_episode, last_t FROM sessions WHERE key = ?")
        .bind(session_key)
        .fetch_optional(&mut *conn)
        .await?
        .ok_or(StoreError::UnknownSession(session_key))
}

/// Whether `sequence` was committed before (a resend); a gap after the session's
/// `last_sequence` is an order error.
fn is_resend(sequence: u64, last_sequence: i64) -> Result<bool, StoreError> {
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
async fn check_resend(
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
        Some(stored) if stored[..] != digest.0[..] => Err(StoreError::Order(FieldError::new(
            "sequence",
            format!(
                "batch {sequence} was committed before with other steps; a resend carries the same steps, new steps take the next sequence"
            ),
        ))),
        _ => Ok(()),
    }
}

/// Inserts the batch's rows, [`ROWS_PER_INSERT`] to a statement, each chunk's unlabeled
/// dataset steps with their labeling requests; returns the id of the last row (0 for none).
async fn insert_steps(
    conn: &mut SqliteConnection,
    run_key: i64,
    session_key: i64,
    steps: &[Step],
    uncertainty: &[Option<f64>],
    now_ms: i64,
) -> Result<i64, StoreError> {
    let mut offset = 0;
    let mut last_step_id = 0;
    for chunk in steps.chunks(ROWS_PER_INSERT) {
        let unlabeled = chunk
            .iter()
            .any(|s| s.expert_label.is_none() && s.aggregate);
        let mut insert = insert_steps_query(run_key, session_key, chunk);
        if unlabeled {
            // Every step stored without a label enters the queue in this transaction.
            insert.push(" RETURNING id");
            let ids: Vec<i64> = insert
                .build_query_scalar()
                .persistent(true)
                .fetch_all(&mut *conn)
                .await?;
            // RETURNING promises no order; the chunk's ids are contiguous, its last the largest.
            last_step_id = ids.iter().copied().max().unwrap_or(last_step_id);
            let scores = uncertainty.get(offset..).unwrap_or_default();
            enqueue_requests(conn, run_key, &ids, chunk, scores, now_ms).await?;
        } else {
            let done = insert.build().persistent(true).execute(&mut *conn).await?;
            last_step_id = done.last_insert_rowid();
        }
        offset += chunk.len();
    }
    Ok(last_step_id)
}

/// The multi-row INSERT of one chunk of steps (15 parameters a row).
fn insert_steps_query(
    run_key: i64,
    session_key: i64,
    chunk: &[Step],
) -> QueryBuilder<'static, Sqlite> {
    let mut insert = QueryBuilder::new(
        "INSERT INTO steps (run_key, session_key, iteration, episode, t, observation, executed_action, \
         learner_action, expert_label, reward, done, policy_version, beta, expert_executed, simulator_state, aggregated, takeover) ",
    );
    insert.push_values(chunk, |mut row, step| {
        row.push_bind(run_key)
            .push_bind(session_key)
            .push_bind(step.policy_version)
            .push_bind(step.episode as i64)
            .push_bind(step.t)
            .push_bind(codec::encode_f32s(&step.observation))
            .push_bind(codec::encode_action(&step.executed_action))
            .push_bind(step.learner_action.as_ref().map(codec::encode_action))
            .push_bind(step.expert_label.as_ref().map(codec::encode_action))
            .push_bind(step.reward)
            .push_bind(step.done)
            .push_bind(step.policy_version)
            .push_bind(step.beta)
            .push_bind(step.expert_executed)
            .push_bind(
                (!step.simulator_state.is_empty())
                    .then(|| codec::encode_f32s(&step.simulator_state)),
            )
            .push_bind(step.aggregate)
            .push_bind(step.takeover);
    });
    insert
}

/// A labeling request for each step of `chunk` (stored as `ids`) that belongs in the dataset
/// without a label, with the learner's `uncertainty[k]` about the chunk's step k when known.
async fn enqueue_requests(
    conn: &mut SqliteConnection,
    run_key: i64,
    ids: &[i64],
    chunk: &[Step],
    uncertainty: &[Option<f64>],
    now_ms: i64,
) -> Result<(), StoreError> {
    let requests: Vec<(i64, &Step, Option<f64>)> = ids
        .iter()
        .zip(chunk)
        .enumerate()
        .filter(|(_, (_, step))| step.expert_label.is_none() && step.aggregate)
        .map(|(k, (&id, step))| (id, step, uncertainty.get(k).copied().flatten()))
        .collect();
    let mut enqueue = QueryBuilder::new(
        "INSERT INTO label_requests (step_id, run_key, iteration, created_at_ms, uncertainty) ",
    );
    enqueue.push_values(requests, |mut row, (id, step, score)| {
        row.push_bind(id)
            .push_bind(run_key)
            .push_bind(step.policy_version)
            .push_bind(now_ms)
            .push_bind(score);
    });
    enqueue.build().persistent(true).execute(&mut *conn).await?;
    Ok(())
}

/// Moves the session's cursor to `sequence` and its last step `(episode, t)`, counting
/// `stored` more steps.
async fn advance_cursor(
    conn: &mut SqliteConnection,
    session_key: i64,
    sequence: u64,
    (episode, t): (Option<i64>, Option<u32>),
    stored: usize,
) -> Result<(), StoreError> {
    sqlx::query(
        "UPDATE sessions SET last_sequence = ?, last_episode = ?, last_t = ?, steps = steps + ? WHERE key = ?",
    )
    .bind(sequence as i64)
    .bind(episode)
    .bind(t)
    .bind(stored as i64)
    .bind(session_key)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// Adds a batch's per-iteration counts to the run's counters.
async fn add_to_counters(
    conn: &mut SqliteConnection,
    run_key: i64,
    by_iteration: &[IterationStats],
) -> Result<(), StoreError> {
    for stats in by_iteration {
        sqlx::query(
            "INSERT INTO iteration_stats (run_key, iteration, steps, labeled_steps, episodes, aggregated, takeovers)
             VALUES (?, ?, ?, ?, ?, ?, ?)
             ON CONFLICT (run_key, iteration) DO UPDATE SET
               steps = steps + excluded.steps,
               labeled_steps = labeled_steps + excluded.labeled_steps,
               episodes = episodes + excluded.episodes,
               aggregated = aggregated + excluded.aggregated,
               takeovers = takeovers + excluded.takeovers",
        )
        .bind(run_key)
        .bind(stats.iteration)
        .bind(stats.steps as i64)
        .bind(stats.labeled_steps as i64)
        .bind(stats.episodes as i64)
        .bind(stats.aggregated as i64)
        .bind(stats.takeovers as i64)
        .execute(&mut *conn)
        .await?;
    }
    Ok(())
}

/// Per-iteration counters of a batch.
fn count_by_iteration(steps: &[Step]) -> Vec<IterationStats> {
    let mut counts: Vec<IterationStats> = Vec::new();
    for step in steps {
        let entry = match counts
            .iter_mut()
            .find(|c| c.iteration == step.policy_version)
        {
            Some(entry) => entry,
            None => {
                counts.push(IterationStats {
                    iteration: step.policy_version,
                    ..Default::default()
                });
                counts.last_mut().expect("just pushed")
            }
        };
        entry.steps += 1;
        entry.labeled_steps += u64::from(step.expert_label.is_some());
        entry.episodes += u64::from(step.done);
        entry.aggregated += u64::from(step.aggregate);
        entry.takeovers += u64::from(step.takeover);
    }
    counts
}

/// The batch with every label beyond its iteration's `budget` taken off (those steps leave
/// the dataset), counting the labels the iterations already hold.
async fn cap_labels(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    run_key: i64,
    steps: &[Step],
    budget: u32,
) -> Result<Vec<Step>, StoreError> {
    let mut used: Vec<(u32, u64)> = Vec::new();
    let mut capped = Vec::with_capacity(steps.len());
    for step in steps {
        let mut step = step.clone();
        if step.expert_label.is_some() {
            let index = match used.iter().position(|(i, _)| *i == step.policy_version) {
                Some(index) => index,
                None => {
                    let held: Option<i64> = sqlx::query_scalar(
                        "SELECT labeled_steps FROM iteration_stats WHERE run_key = ? AND iteration = ?",
                    )
                    .bind(run_key)
                    .bind(step.policy_version)
                    .fetch_optional(&mut **tx)
                    .await?;
                    used.push((step.policy_version, held.unwrap_or(0) as u64));
                    used.len() - 1
                }
            };
            if used[index].1 >= u64::from(budget) {
                step.expert_label = None;
                step.aggregate = false;
            } else {
                used[index].1 += 1;
            }
        }
        capped.push(step);
    }
    Ok(capped)
}
