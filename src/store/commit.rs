//! Group commit: several sessions' step batches committed in one transaction, each acked
//! only after it. Which batches form a group is the caller's choice (the service's committer
//! takes every batch that queued while the previous group was committing);
//! [`Store::commit_batches`] commits one group:
//!
//! 1. **Checks, before anything is written.** In order, each batch is checked against its
//!    session's cursor as the group's earlier batches left it: a resend (acked as a
//!    duplicate, or refused when its digest differs), a gap in the sequence, steps that go
//!    back. A batch refused here leaves the group as if it had not come. Each step of an
//!    accepted one is cut at its iteration's quota and label budget, counting what the
//!    earlier batches bring: past them it is surplus (stored, outside D). Under an episode
//!    quota, an episode left unfinished, or under way elsewhere when the iteration closes, is
//!    set aside; its rows committed before leave D now, in this transaction.
//! 2. **Rows.** The accepted batches' rows go in, with a labeling request for each unlabeled
//!    step of the dataset, through a fixed set of statement shapes (`commit/rows.rs`), so the
//!    prepared statements are reused whatever the batch lengths.
//! 3. **Bookkeeping**, a statement each over a JSON array: the sessions' cursors, the
//!    batches' digests, the counters of each (run, iteration), the episodes under way.
//! 4. **COMMIT** (`BEGIN IMMEDIATE` opened it), then every batch gets its answer.
//!
//! If anything in 2 to 4 fails, nothing of the group is stored, and the accepted batches are
//! committed again one transaction each, so a batch that cannot be stored fails alone. Each
//! batch thus stays atomic on its own: all of its rows, its cursor and its counters, or none.
//!
//! All of it runs on the store's writer thread (`writer_thread.rs`), on its rusqlite
//! connection, during the write turn that keeps every other write out (`turn.rs`); the
//! statements are prepared once and their values bound from the batches where they are.
//!
//! What SQLite's commit and PostgreSQL's (`commit/postgres.rs`) share is in files of its own:
//! the batches and their answers (`commit/batch.rs`), the checks of step 1
//! (`commit/checks.rs`) and the rows of step 3 (`commit/bookkeeping.rs`). This file holds the
//! [`Store`]'s entry points and SQLite's transaction.

mod batch;
mod bookkeeping;
mod checks;
mod copy;
mod postgres;

mod rows;

use std::collections::HashMap;

use rusqlite::{Connection, OptionalExtension, TransactionBehavior};

use super::backend::Db;
use super::{Store, StoreError};
use crate::domain::step::BatchDigest;
use crate::domain::IterationStats;
use bookkeeping::Bookkeeping;
use checks::{answers, decide, same_digest, Answer, Cursor, Lookup, OpenEpisode, SetAside};

pub use batch::{AppendOutcome, Cut, EncodedBatch, NewBatch};

impl Store {
    /// Commits one batch of a session, or nothing of it: a group of one
    /// ([`Store::commit_batches`]).
    ///
    /// A `sequence` at or below the session's last committed one is a resend: nothing is
    /// written and [`AppendOutcome::Duplicate`] says so, or an order error when the batch
    /// committed under that sequence had another digest. Otherwise the steps must move forward
    /// from the session's last step ([`check_order`](crate::domain::step::check_order)); the rows, the session's cursor and the
    /// per-iteration counters (iteration = the policy version a step acted under) are written
    /// together. Steps of the dataset without an expert label also get a labeling request,
    /// with the learner's uncertainty about the step when known. With a cut (the run's quota)
    /// or a label budget, an iteration aggregates no more than they allow: a step beyond them
    /// is surplus, stored with its label kept aside and outside the dataset.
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
                return postgres::commit_group(self, pool, &mut group).await;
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
        read!(self, result, |db| {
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
            same_digest(stored, sequence, digest)?;
            Ok(true)
        })
    }
}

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
    let decided = decide(&mut SqliteLookup(&tx), cursors, entries)?;
    // Before the group's rows go in, so only rows committed before are set aside here.
    let removed = decided
        .set_aside
        .iter()
        .map(|aside| set_aside(&tx, aside))
        .collect::<Result<Vec<_>, _>>()?;
    let last_ids = rows::insert_rows(&tx, entries, &decided.decisions)?;
    if let Some(bookkeeping) = Bookkeeping::of(entries, &decided, &removed, &last_ids) {
        write_bookkeeping(&tx, &bookkeeping)?;
    }
    tx.commit()?;
    Ok(answers(entries, decided, &removed, last_ids))
}

/// The rows of an episode committed before that leave D: marked surplus, their labels kept
/// aside, their label requests gone. Returns what they held.
fn set_aside(conn: &Connection, aside: &SetAside) -> Result<IterationStats, StoreError> {
    let params = (
        aside.from_id,
        aside.run_key,
        aside.session_key,
        aside.episode as i64,
        aside.iteration,
    );
    let (rows, labeled, aggregated): (i64, i64, i64) = conn
        .prepare_cached(&format!(
            "SELECT COUNT(*), COALESCE(SUM(expert_label IS NOT NULL), 0), COALESCE(SUM(aggregated), 0)
             FROM steps WHERE {EPISODE_ROWS}"
        ))?
        .query_row(params, |row| Ok((row.get(0)?, row.get(1)?, row.get(2)?)))?;
    conn.prepare_cached(&format!(
        "DELETE FROM label_requests WHERE step_id IN (SELECT id FROM steps WHERE {EPISODE_ROWS})"
    ))?
    .execute(params)?;
    conn.prepare_cached(&format!(
        "UPDATE steps SET surplus = 1, surplus_label = expert_label, expert_label = NULL,
           aggregated = 0 WHERE {EPISODE_ROWS}"
    ))?
    .execute(params)?;
    Ok(IterationStats {
        iteration: aside.iteration,
        steps: rows as u64,
        labeled_steps: labeled as u64,
        aggregated: aggregated as u64,
        surplus: rows as u64,
        ..Default::default()
    })
}

/// The rows of an episode still in D, from its first: `(from_id, run, session, episode,
/// iteration)`.
const EPISODE_ROWS: &str = "id >= ?1 AND run_key = ?2 AND session_key = ?3 AND episode = ?4
    AND iteration = ?5 AND surplus = 0";

/// The rusqlite connection of the group's transaction, asked as the checks go.
struct SqliteLookup<'a>(&'a Connection);

impl Lookup for SqliteLookup<'_> {
    fn counters(
        &mut self,
        run_key: i64,
        iteration: u32,
    ) -> Result<Option<IterationStats>, StoreError> {
        Ok(self
            .0
            .prepare_cached(
                "SELECT labeled_steps, aggregated, episodes, closed FROM iteration_stats
                 WHERE run_key = ? AND iteration = ?",
            )?
            .query_row((run_key, iteration), |row| {
                Ok(IterationStats {
                    iteration,
                    labeled_steps: row.get::<_, i64>(0)? as u64,
                    aggregated: row.get::<_, i64>(1)? as u64,
                    episodes: row.get::<_, i64>(2)? as u64,
                    closed: row.get(3)?,
                    ..Default::default()
                })
            })
            .optional()?)
    }

    fn open_episodes(
        &mut self,
        run_key: i64,
        iteration: u32,
    ) -> Result<Vec<(i64, OpenEpisode)>, StoreError> {
        let mut select = self.0.prepare_cached(
            "SELECT session_key, episode, first_step_id, counted FROM open_episodes
             WHERE run_key = ? AND iteration = ?",
        )?;
        let rows = select.query_map((run_key, iteration), |row| {
            Ok((
                row.get::<_, i64>(0)?,
                OpenEpisode {
                    run_key,
                    iteration,
                    episode: row.get::<_, i64>(1)? as u64,
                    first_step_id: Some(row.get(2)?),
                    first_row: (0, 0),
                    counted: row.get::<_, i64>(3)? as u64,
                    rows: Vec::new(),
                },
            ))
        })?;
        Ok(rows.collect::<Result<Vec<_>, _>>()?)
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

/// The cursors of the group's sessions, in one statement; a session not found is absent.
fn read_cursors(
    conn: &Connection,
    entries: &[EncodedBatch],
) -> Result<HashMap<i64, Cursor>, StoreError> {
    let mut keys: Vec<i64> = entries.iter().map(|e| e.batch.session_key).collect();
    keys.sort_unstable();
    keys.dedup();
    let mut select = conn.prepare_cached(
        "SELECT s.key, s.last_sequence, s.last_episode, s.last_t, o.run_key AS open_run,
                o.iteration AS open_iteration, o.episode AS open_episode, o.first_step_id, o.counted
         FROM sessions s LEFT JOIN open_episodes o ON o.session_key = s.key
         WHERE s.key IN (SELECT value FROM json_each(?))",
    )?;
    let mut cursors = HashMap::with_capacity(keys.len());
    let mut rows = select.query([json(&keys)?])?;
    while let Some(row) = rows.next()? {
        let episode: Option<i64> = row.get("last_episode")?;
        let t: Option<i64> = row.get("last_t")?;
        let open_run: Option<i64> = row.get("open_run")?;
        let open = match open_run {
            Some(run_key) => Some(OpenEpisode {
                run_key,
                iteration: row.get("open_iteration")?,
                episode: row.get::<_, i64>("open_episode")? as u64,
                first_step_id: Some(row.get("first_step_id")?),
                first_row: (0, 0),
                counted: row.get::<_, i64>("counted")? as u64,
                rows: Vec::new(),
            }),
            None => None,
        };
        cursors.insert(
            row.get("key")?,
            Cursor {
                last_sequence: row.get("last_sequence")?,
                last: episode.zip(t).map(|(e, t)| (e as u64, t as u32)),
                added_steps: 0,
                moved: false,
                open,
                open_changed: false,
            },
        );
    }
    Ok(cursors)
}

/// `values` as a JSON array: how a statement of fixed shape takes a list.
fn json(values: &impl serde::Serialize) -> Result<String, StoreError> {
    serde_json::to_string(values).map_err(|e| StoreError::Corrupt(e.to_string()))
}

/// Step 3 on SQLite: a statement each, over a JSON array.
fn write_bookkeeping(conn: &Connection, rows: &Bookkeeping) -> Result<(), StoreError> {
    conn.prepare_cached(
        "UPDATE sessions SET last_sequence = c.sequence, last_episode = c.episode,
           last_t = c.t, steps = steps + c.added, last_seen_ms = ?2
         FROM (SELECT json_extract(value, '$[0]') AS key, json_extract(value, '$[1]') AS sequence,
                 json_extract(value, '$[2]') AS episode, json_extract(value, '$[3]') AS t,
                 json_extract(value, '$[4]') AS added
               FROM json_each(?1)) AS c
         WHERE sessions.key = c.key",
    )?
    .execute((json(&rows.moved)?, rows.seen_ms))?;
    let digests: Vec<(i64, i64, String)> = rows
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
    let counters: Vec<[i64; 11]> = rows
        .counters
        .iter()
        .map(|c| {
            [
                c.run_key,
                i64::from(c.iteration),
                c.steps,
                c.labeled_steps,
                c.episodes,
                c.aggregated,
                c.takeovers,
                c.surplus,
                c.episodes_started,
                c.episodes_ended,
                i64::from(c.closed),
            ]
        })
        .collect();
    conn.prepare_cached(
        "INSERT INTO iteration_stats (run_key, iteration, steps, labeled_steps, episodes, aggregated,
           takeovers, surplus, episodes_started, episodes_ended, closed)
         SELECT json_extract(value, '$[0]'), json_extract(value, '$[1]'), json_extract(value, '$[2]'),
                json_extract(value, '$[3]'), json_extract(value, '$[4]'), json_extract(value, '$[5]'),
                json_extract(value, '$[6]'), json_extract(value, '$[7]'), json_extract(value, '$[8]'),
                json_extract(value, '$[9]'), json_extract(value, '$[10]')
         FROM json_each(?) WHERE true
         ON CONFLICT (run_key, iteration) DO UPDATE SET
           steps = steps + excluded.steps,
           labeled_steps = labeled_steps + excluded.labeled_steps,
           episodes = episodes + excluded.episodes,
           aggregated = aggregated + excluded.aggregated,
           takeovers = takeovers + excluded.takeovers,
           surplus = surplus + excluded.surplus,
           episodes_started = episodes_started + excluded.episodes_started,
           episodes_ended = episodes_ended + excluded.episodes_ended,
           closed = MAX(closed, excluded.closed)",
    )?
    .execute([json(&counters)?])?;
    if !rows.open_ended.is_empty() {
        conn.prepare_cached(
            "DELETE FROM open_episodes WHERE session_key IN (SELECT value FROM json_each(?))",
        )?
        .execute([json(&rows.open_ended)?])?;
    }
    if !rows.open_written.is_empty() {
        let open: Vec<[i64; 6]> = rows
            .open_written
            .iter()
            .map(|o| {
                [
                    o.session_key,
                    o.run_key,
                    i64::from(o.iteration),
                    o.episode as i64,
                    o.first_step_id,
                    o.counted as i64,
                ]
            })
            .collect();
        conn.prepare_cached(
            "INSERT INTO open_episodes (session_key, run_key, iteration, episode, first_step_id, counted)
             SELECT json_extract(value, '$[0]'), json_extract(value, '$[1]'), json_extract(value, '$[2]'),
                    json_extract(value, '$[3]'), json_extract(value, '$[4]'), json_extract(value, '$[5]')
             FROM json_each(?) WHERE true
             ON CONFLICT (session_key) DO UPDATE SET run_key = excluded.run_key,
               iteration = excluded.iteration, episode = excluded.episode,
               first_step_id = excluded.first_step_id, counted = excluded.counted",
        )?
        .execute([json(&open)?])?;
    }
    Ok(())
}

/// Where a batch's digest is kept.
const STORED_DIGEST: &str =
    "SELECT digest FROM batch_digests WHERE session_key = ? AND sequence = ?";
