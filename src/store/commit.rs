//! Group commit: several sessions' step batches committed in one transaction, each acked
//! only after it. Which batches form a group is the caller's choice (the service's committer
//! takes every batch that queued while the previous group was committing);
//! [`Store::commit_batches`] commits one group:
//!
//! 1. **Checks, before anything is written.** In order, each batch is checked against its
//!    session's cursor as the group's earlier batches left it: a resend (acked as a
//!    duplicate, or refused when its digest differs), a gap in the sequence, steps that go
//!    back. Its labels are capped to the iteration's budget, counting the labels the earlier
//!    batches bring. A batch refused here leaves the group as if it had not come.
//! 2. **Rows.** The accepted batches' rows go in, with a labeling request for each unlabeled
//!    step of the dataset, through a fixed set of statement shapes (`commit/rows.rs`), so the
//!    prepared statements are reused whatever the batch lengths.
//! 3. **Bookkeeping**, a statement each over a JSON array: the sessions' cursors, the
//!    batches' digests, the counters of each (run, iteration).
//! 4. **COMMIT** (`BEGIN IMMEDIATE` opened it), then every batch gets its answer.
//!
//! If anything in 2 to 4 fails, nothing of the group is stored, and the accepted batches are
//! committed again one transaction each, so a batch that cannot be stored fails alone. Each
//! batch thus stays atomic on its own: all of its rows, its cursor and its counters, or none.
//!
//! All of it runs on the store's writer thread (`writer_thread.rs`), on its rusqlite
//! connection, during the write turn that keeps every other write out (`turn.rs`); the
//! statements are prepared once and their values bound from the batches where they are.

mod postgres;
mod rows;

use std::borrow::Cow;
use std::collections::HashMap;

use rusqlite::{Connection, OptionalExtension, TransactionBehavior};

use super::backend::Db;
use super::{codec, Store, StoreError};
use crate::domain::step::{check_order, BatchDigest};
use crate::domain::IterationStats;
use crate::domain::{FieldError, Step};

/// A session's batch, as the service hands it to the store.
#[derive(Debug)]
pub struct NewBatch {
    pub run_key: i64,
    pub session_key: i64,
    pub sequence: u64,
    pub digest: BatchDigest,
    pub steps: Vec<Step>,
    /// The learner's uncertainty about step i of the batch, where known (may be shorter).
    pub uncertainty: Vec<Option<f64>>,
    /// At most this many labeled steps per iteration: labels past it are taken off.
    pub label_budget: Option<u32>,
    pub now_ms: i64,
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

/// A batch ready for its group: the rows of its pixel observations (`observation_bytes`)
/// encoded on the caller's task (e.g. a session's stream) before the batch waits. Every other
/// byte column (f32 observations, actions, simulator states) is bound straight from the
/// step's own values ([`codec::f32_bytes`]), so a batch of f32 steps needs no encoding at all.
pub struct EncodedBatch {
    batch: NewBatch,
    /// Step i's u8 observation row, where it has one; empty when no step has.
    pixel_rows: Vec<Option<Vec<u8>>>,
}

impl EncodedBatch {
    pub fn new(batch: NewBatch) -> Self {
        let pixel_rows = if batch.steps.iter().any(|s| s.observation_bytes) {
            let row = |s: &Step| {
                s.observation_bytes
                    .then(|| codec::encode_observation(&s.observation, true))
            };
            batch.steps.iter().map(row).collect()
        } else {
            Vec::new()
        };
        EncodedBatch { batch, pixel_rows }
    }

    /// The steps it holds.
    pub fn len(&self) -> usize {
        self.batch.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.batch.steps.is_empty()
    }

    /// Step `k`'s observation column: its u8 row, or its f32 values as bytes.
    fn observation(&self, k: usize) -> Cow<'_, [u8]> {
        match self.pixel_rows.get(k).and_then(Option::as_deref) {
            Some(row) => Cow::Borrowed(row),
            None => codec::f32_bytes(&self.batch.steps[k].observation),
        }
    }
}

impl Store {
    /// Commits one batch of a session, or nothing of it: a group of one
    /// ([`Store::commit_batches`]).
    ///
    /// A `sequence` at or below the session's last committed one is a resend: nothing is
    /// written and [`AppendOutcome::Duplicate`] says so, or an order error when the batch
    /// committed under that sequence had another digest. Otherwise the steps must move forward
    /// from the session's last step ([`check_order`]); the rows, the session's cursor and the
    /// per-iteration counters (iteration = the policy version a step acted under) are written
    /// together. Steps of the dataset without an expert label also get a labeling request,
    /// with the learner's uncertainty about the step when known. With a label budget, an
    /// iteration aggregates at most that many labeled steps: a labeled step beyond it is
    /// stored without its label and outside the dataset.
    pub async fn append_batch(&self, batch: NewBatch) -> Result<AppendOutcome, StoreError> {
        let mut answers = self.commit_batches(vec![EncodedBatch::new(batch)]).await;
        answers.pop().unwrap_or(Err(StoreError::Closed))
    }

    /// Commits `group` in one transaction, or, when that fails, each batch in its own; an
    /// answer per batch, in order, each as [`Store::append_batch`] would give it alone.
    ///
    /// The group is committed on the writer thread, during the write turn that keeps every
    /// other write out meanwhile (`turn.rs`). When the thread is stopped (the store closed),
    /// every batch is answered [`StoreError::Closed`].
    pub async fn commit_batches(
        &self,
        group: Vec<EncodedBatch>,
    ) -> Vec<Result<AppendOutcome, StoreError>> {
        let sqlite = match &*self.db {
            Db::Sqlite(sqlite) => sqlite,
            Db::Postgres(pool) => {
                let mut group = group;
                return postgres::commit_group(pool, &mut group).await;
            }
        };
        let batches = group.len();
        let turn = sqlite.writer.turn();
        let committed = sqlite
            .writer_thread
            .run(move |conn| {
                let mut group = group;
                let turn = turn.blocking();
                let answers = commit_group(conn, &mut group);
                // The transactions have ended: other writes may go on.
                drop(turn);
                // What is left of the group (refused batches, pixel rows) is freed by the
                // caller, off the writer thread.
                (answers, group)
            })
            .await;
        match committed {
            Ok((answers, _freed_here)) => answers,
            Err(_) => (0..batches).map(|_| Err(StoreError::Closed)).collect(),
        }
    }

    /// Whether `sequence` is a resend of a batch the session committed, with the same steps
    /// as far as its digest tells (an order error when they differ).
    pub async fn is_resend_of_committed(
        &self,
        session_key: i64,
        sequence: u64,
        digest: BatchDigest,
    ) -> Result<bool, StoreError> {
        let stored: Option<Vec<u8>> = read!(self, |db| {
            let mut conn = db.acquire().await?;
            let last: Option<i64> =
                sqlx::query_scalar("SELECT last_sequence FROM sessions WHERE key = $1")
                    .bind(session_key)
                    .fetch_optional(&mut *conn)
                    .await?;
            if sequence > last.unwrap_or(0) as u64 {
                return Ok(false);
            }
            let stored = sqlx::query_scalar(
                "SELECT digest FROM batch_digests WHERE session_key = $1 AND sequence = $2",
            )
            .bind(session_key)
            .bind(sequence as i64)
            .fetch_optional(&mut *conn)
            .await?;
            stored
        });
        same_digest(stored, sequence, digest)?;
        Ok(true)
    }
}

/// A session's cursor as the group's batches move it.
struct Cursor {
    last_sequence: i64,
    last: Option<(u64, u32)>,
    /// Steps the group's accepted batches add; `moved` once one was accepted.
    added_steps: u64,
    moved: bool,
}

/// What the checks decided for a batch.
enum Decision {
    Accept {
        /// Steps whose label the budget takes off (empty: none).
        capped: Vec<bool>,
        by_iteration: Vec<IterationStats>,
    },
    Duplicate,
    Refuse(StoreError),
}

/// An answer to a batch.
type Answer = Result<AppendOutcome, StoreError>;

/// On the writer thread: `group` in one transaction, or, when that fails, each batch in one
/// of its own.
fn commit_group(conn: &mut Connection, group: &mut [EncodedBatch]) -> Vec<Answer> {
    let failed = match write(conn, group) {
        Ok(answers) => return answers,
        Err(err) if group.len() == 1 => return vec![Err(err)],
        Err(err) => err,
    };
    tracing::warn!(error = %failed, batches = group.len(), "a group commit failed; committing its batches one by one");
    group
        .chunks_mut(1)
        .map(|alone| match write(conn, alone) {
            Ok(mut answer) => answer.pop().unwrap_or(Err(StoreError::Closed)),
            Err(err) => Err(err),
        })
        .collect()
}

/// One transaction for all of `batches`: `Ok` with an answer per batch (refusals included)
/// once committed; `Err` when nothing of it was stored (the transaction rolls back as it is
/// dropped). The steps of an accepted batch come back in its answer, as stored.
fn write(conn: &mut Connection, entries: &mut [EncodedBatch]) -> Result<Vec<Answer>, StoreError> {
    let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
    let cursors = read_cursors(&tx, entries)?;
    let (decisions, cursors) = decide(&mut SqliteLookup(&tx), cursors, entries)?;
    let last_ids = rows::insert_rows(&tx, entries, &decisions)?;
    if let Some(bookkeeping) = Bookkeeping::of(entries, &decisions, &cursors) {
        bookkeeping.write(&tx)?;
    }
    tx.commit()?;
    Ok(answers(entries, decisions, last_ids))
}

/// The answer to each batch of a committed group: an accepted batch's steps as stored (the
/// labels its budget took off removed), with its counters and last row id.
fn answers(
    entries: &mut [EncodedBatch],
    decisions: Vec<Decision>,
    last_ids: Vec<i64>,
) -> Vec<Answer> {
    entries
        .iter_mut()
        .zip(decisions)
        .zip(last_ids)
        .map(|((entry, decision), last_step_id)| match decision {
            Decision::Accept {
                capped,
                by_iteration,
            } => {
                let mut steps = std::mem::take(&mut entry.batch.steps);
                for (step, _) in steps.iter_mut().zip(&capped).filter(|(_, &c)| c) {
                    step.expert_label = None;
                    step.aggregate = false;
                }
                Ok(AppendOutcome::Committed {
                    steps,
                    by_iteration,
                    last_step_id,
                })
            }
            Decision::Duplicate => Ok(AppendOutcome::Duplicate),
            Decision::Refuse(err) => Err(err),
        })
        .collect()
}

/// What the checks read of the database besides the cursors: the rusqlite connection asks
/// as it goes, PostgreSQL's commit reads it all beforehand (`commit/postgres.rs`).
trait Lookup {
    /// The labeled steps the counters of (run, iteration) hold, if they have a row.
    fn labeled_steps(&mut self, run_key: i64, iteration: u32) -> Result<Option<i64>, StoreError>;
    /// The digest kept of a session's batch, if one was.
    fn stored_digest(
        &mut self,
        session_key: i64,
        sequence: u64,
    ) -> Result<Option<Vec<u8>>, StoreError>;
}

/// The rusqlite connection of the group's transaction, asked as the checks go.
struct SqliteLookup<'a>(&'a Connection);

impl Lookup for SqliteLookup<'_> {
    fn labeled_steps(&mut self, run_key: i64, iteration: u32) -> Result<Option<i64>, StoreError> {
        Ok(self
            .0
            .prepare_cached(
                "SELECT labeled_steps FROM iteration_stats WHERE run_key = ? AND iteration = ?",
            )?
            .query_row((run_key, iteration), |row| row.get(0))
            .optional()?)
    }

    fn stored_digest(
        &mut self,
        session_key: i64,
        sequence: u64,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(self
            .0
            .prepare_cached(STORED_DIGEST)?
            .query_row((session_key, sequence as i64), |row| row.get(0))
            .optional()?)
    }
}

/// Step 1: every batch checked in arrival order against the cursors and counters as the
/// earlier batches of the group leave them. Only database errors end the group.
fn decide(
    lookup: &mut impl Lookup,
    mut cursors: HashMap<i64, Cursor>,
    entries: &[EncodedBatch],
) -> Result<(Vec<Decision>, HashMap<i64, Cursor>), StoreError> {
    let mut digests: HashMap<(i64, u64), BatchDigest> = HashMap::new();
    let mut labels = LabelCount::default();
    let mut decisions = Vec::with_capacity(entries.len());
    for EncodedBatch { batch, .. } in entries {
        let Some(cursor) = cursors.get_mut(&batch.session_key) else {
            decisions.push(Decision::Refuse(StoreError::UnknownSession(
                batch.session_key,
            )));
            continue;
        };
        match is_resend(batch.sequence, cursor.last_sequence) {
            Err(err) => {
                decisions.push(Decision::Refuse(err));
                continue;
            }
            Ok(true) => {
                let checked = match digests.get(&(batch.session_key, batch.sequence)) {
                    Some(stored) if *stored != batch.digest => Err(resend_differs(batch.sequence)),
                    Some(_) => Ok(()),
                    None => same_digest(
                        lookup.stored_digest(batch.session_key, batch.sequence)?,
                        batch.sequence,
                        batch.digest,
                    ),
                };
                decisions.push(match checked {
                    Ok(()) => Decision::Duplicate,
                    Err(err @ StoreError::Order(_)) => Decision::Refuse(err),
                    Err(err) => return Err(err),
                });
                continue;
            }
            Ok(false) => {}
        }
        if let Err(err) = check_order(&batch.steps, cursor.last) {
            decisions.push(Decision::Refuse(err.into()));
            continue;
        }
        let capped = match batch.label_budget {
            Some(budget) if batch.steps.iter().any(|s| s.expert_label.is_some()) => {
                labels.cap(lookup, batch.run_key, &batch.steps, budget)?
            }
            _ => Vec::new(),
        };
        let by_iteration = count_by_iteration(&batch.steps, &capped);
        labels.add(batch.run_key, &by_iteration);
        cursor.last_sequence = batch.sequence as i64;
        if let Some(step) = batch.steps.last() {
            cursor.last = Some((step.episode, step.t));
        }
        cursor.added_steps += batch.steps.len() as u64;
        cursor.moved = true;
        digests.insert((batch.session_key, batch.sequence), batch.digest);
        decisions.push(Decision::Accept {
            capped,
            by_iteration,
        });
    }
    Ok((decisions, cursors))
}

/// The cursors of the group's sessions, in one statement; a session not found is absent.
fn read_cursors(
    conn: &Connection,
    entries: &[EncodedBatch],
) -> Result<HashMap<i64, Cursor>, StoreError> {
    let mut keys: Vec<i64> = entries.iter().map(|e| e.batch.session_key).collect();
    keys.sort_unstable();
    keys.dedup();
    let mut select = conn.prepare_cached(
        "SELECT key, last_sequence, last_episode, last_t FROM sessions
         WHERE key IN (SELECT value FROM json_each(?))",
    )?;
    let mut cursors = HashMap::with_capacity(keys.len());
    let mut rows = select.query([json(&keys)?])?;
    while let Some(row) = rows.next()? {
        let episode: Option<i64> = row.get("last_episode")?;
        let t: Option<i64> = row.get("last_t")?;
        cursors.insert(
            row.get("key")?,
            Cursor {
                last_sequence: row.get("last_sequence")?,
                last: episode.zip(t).map(|(e, t)| (e as u64, t as u32)),
                added_steps: 0,
                moved: false,
            },
        );
    }
    Ok(cursors)
}

/// `values` as a JSON array: how a statement of fixed shape takes a list.
fn json(values: &impl serde::Serialize) -> Result<String, StoreError> {
    serde_json::to_string(values).map_err(|e| StoreError::Corrupt(e.to_string()))
}

/// The labeled steps each (run, iteration) holds: read from the counters once per group,
/// plus what the group's accepted batches add.
#[derive(Default)]
struct LabelCount {
    /// As the counters stored before the group say.
    stored: HashMap<(i64, u32), u64>,
    /// Added by the group's accepted batches.
    added: HashMap<(i64, u32), u64>,
}

impl LabelCount {
    fn held(
        &mut self,
        lookup: &mut impl Lookup,
        run_key: i64,
        iteration: u32,
    ) -> Result<u64, StoreError> {
        let added = self.added.get(&(run_key, iteration)).copied().unwrap_or(0);
        if let Some(&stored) = self.stored.get(&(run_key, iteration)) {
            return Ok(stored + added);
        }
        let stored = lookup.labeled_steps(run_key, iteration)?;
        let stored = stored.unwrap_or(0) as u64;
        self.stored.insert((run_key, iteration), stored);
        Ok(stored + added)
    }

    /// Which labels of `steps` the iteration's `budget` takes off, in order.
    fn cap(
        &mut self,
        lookup: &mut impl Lookup,
        run_key: i64,
        steps: &[Step],
        budget: u32,
    ) -> Result<Vec<bool>, StoreError> {
        // Counted here as the batch goes, then handed back so that `add` counts the batch
        // once, whichever way it is accepted.
        let mut taken: HashMap<u32, u64> = HashMap::new();
        let mut capped = Vec::with_capacity(steps.len());
        for step in steps {
            let over = match step.expert_label {
                Some(_) => {
                    let held = self.held(lookup, run_key, step.policy_version)?;
                    let taken = taken.entry(step.policy_version).or_default();
                    let over = held + *taken >= u64::from(budget);
                    *taken += u64::from(!over);
                    over
                }
                None => false,
            };
            capped.push(over);
        }
        Ok(capped)
    }

    /// Counts an accepted batch's labels toward the budgets of later batches in the group.
    fn add(&mut self, run_key: i64, by_iteration: &[IterationStats]) {
        for stats in by_iteration {
            *self.added.entry((run_key, stats.iteration)).or_default() += stats.labeled_steps;
        }
    }
}

/// Per-iteration counters of a batch, with the `capped` steps' labels taken off.
fn count_by_iteration(steps: &[Step], capped: &[bool]) -> Vec<IterationStats> {
    let mut counts: Vec<IterationStats> = Vec::new();
    for (k, step) in steps.iter().enumerate() {
        let capped = capped.get(k).copied().unwrap_or(false);
        let index = match counts
            .iter()
            .position(|c| c.iteration == step.policy_version)
        {
            Some(index) => index,
            None => {
                counts.push(IterationStats {
                    iteration: step.policy_version,
                    ..Default::default()
                });
                counts.len() - 1
            }
        };
        let entry = &mut counts[index];
        entry.steps += 1;
        entry.labeled_steps += u64::from(step.expert_label.is_some() && !capped);
        entry.episodes += u64::from(step.done);
        entry.aggregated += u64::from(step.aggregate && !capped);
        entry.takeovers += u64::from(step.takeover);
    }
    counts
}

/// Step 3's rows: each moved session's cursor, each accepted batch's digest, and the
/// counters of each (run, iteration) the group touched.
struct Bookkeeping {
    moved: Vec<CursorRow>,
    digests: Vec<(i64, i64, [u8; 16])>,
    counters: Vec<(i64, IterationStats)>,
}

impl Bookkeeping {
    /// The group's bookkeeping; `None` when no batch was accepted.
    fn of(
        entries: &[EncodedBatch],
        decisions: &[Decision],
        cursors: &HashMap<i64, Cursor>,
    ) -> Option<Bookkeeping> {
        let mut digests = Vec::new();
        let mut counters: Vec<(i64, IterationStats)> = Vec::new();
        for (entry, decision) in entries.iter().zip(decisions) {
            let Decision::Accept { by_iteration, .. } = decision else {
                continue;
            };
            let batch = &entry.batch;
            digests.push((batch.session_key, batch.sequence as i64, batch.digest.0));
            for stats in by_iteration {
                let same = |(run_key, total): &&mut (i64, IterationStats)| {
                    *run_key == batch.run_key && total.iteration == stats.iteration
                };
                match counters.iter_mut().find(same) {
                    Some((_, total)) => {
                        total.steps += stats.steps;
                        total.labeled_steps += stats.labeled_steps;
                        total.episodes += stats.episodes;
                        total.aggregated += stats.aggregated;
                        total.takeovers += stats.takeovers;
                    }
                    None => counters.push((batch.run_key, *stats)),
                }
            }
        }
        if digests.is_empty() {
            return None;
        }
        let moved = cursors
            .iter()
            .filter(|(_, c)| c.moved)
            .map(|(&key, c)| {
                let (episode, t) = c.last.unzip();
                (key, c.last_sequence, episode, t, c.added_steps)
            })
            .collect();
        Some(Bookkeeping {
            moved,
            digests,
            counters,
        })
    }

    /// On SQLite: a statement each, over a JSON array.
    fn write(&self, conn: &Connection) -> Result<(), StoreError> {
        conn.prepare_cached(
            "UPDATE sessions SET last_sequence = c.sequence, last_episode = c.episode,
               last_t = c.t, steps = steps + c.added
             FROM (SELECT json_extract(value, '$[0]') AS key, json_extract(value, '$[1]') AS sequence,
                     json_extract(value, '$[2]') AS episode, json_extract(value, '$[3]') AS t,
                     json_extract(value, '$[4]') AS added
                   FROM json_each(?)) AS c
             WHERE sessions.key = c.key",
        )?
        .execute([json(&self.moved)?])?;
        let digests: Vec<(i64, i64, String)> = self
            .digests
            .iter()
            // Lowercase hex, as SQLite's `unhex` reads it.
            .map(|(session, sequence, digest)| (*session, *sequence, hex::encode(digest)))
            .collect();
        conn.prepare_cached(
            "INSERT INTO batch_digests (session_key, sequence, digest)
             SELECT json_extract(value, '$[0]'), json_extract(value, '$[1]'),
                    unhex(json_extract(value, '$[2]'))
             FROM json_each(?)",
        )?
        .execute([json(&digests)?])?;
        let counters: Vec<(i64, u32, u64, u64, u64, u64, u64)> = self
            .counters
            .iter()
            .map(|&(run_key, s)| {
                (
                    run_key,
                    s.iteration,
                    s.steps,
                    s.labeled_steps,
                    s.episodes,
                    s.aggregated,
                    s.takeovers,
                )
            })
            .collect();
        conn.prepare_cached(
            "INSERT INTO iteration_stats (run_key, iteration, steps, labeled_steps, episodes, aggregated, takeovers)
             SELECT json_extract(value, '$[0]'), json_extract(value, '$[1]'), json_extract(value, '$[2]'),
                    json_extract(value, '$[3]'), json_extract(value, '$[4]'), json_extract(value, '$[5]'),
                    json_extract(value, '$[6]')
             FROM json_each(?) WHERE true
             ON CONFLICT (run_key, iteration) DO UPDATE SET
               steps = steps + excluded.steps,
               labeled_steps = labeled_steps + excluded.labeled_steps,
               episodes = episodes + excluded.episodes,
               aggregated = aggregated + excluded.aggregated,
               takeovers = takeovers + excluded.takeovers",
        )?
        .execute([json(&counters)?])?;
        Ok(())
    }
}

/// A session's cursor as the UPDATE reads it: key, sequence, episode, t, steps added.
type CursorRow = (i64, i64, Option<u64>, Option<u32>, u64);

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

/// Where a batch's digest is kept.
const STORED_DIGEST: &str =
    "SELECT digest FROM batch_digests WHERE session_key = ? AND sequence = ?";

/// A resend with the `stored` digest (if one was kept) of its sequence: the same steps, or an
/// order error.
fn same_digest(
    stored: Option<Vec<u8>>,
    sequence: u64,
    digest: BatchDigest,
) -> Result<(), StoreError> {
    match stored {
        Some(stored) if stored[..] != digest.0[..] => Err(resend_differs(sequence)),
        _ => Ok(()),
    }
}

/// The order error of a resend whose steps differ from those committed under `sequence`.
fn resend_differs(sequence: u64) -> StoreError {
    StoreError::Order(FieldError::new(
        "sequence",
        format!(
            "batch {sequence} was committed before with other steps; a resend carries the same steps, new steps take the next sequence"
        ),
    ))
}
