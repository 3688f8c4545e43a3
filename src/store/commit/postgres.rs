//! The group commit on PostgreSQL: the same checks, rows and bookkeeping as SQLite's
//! (`commit.rs`), in one transaction per group through sqlx. The steps go into `steps` by one
//! binary `COPY` ([`copy`](super::copy)); the other statements take whole columns as arrays
//! (`UNNEST`), so a group of any size is a handful of round trips.
//!
//! **One group at a time per run, across replicas.** Each transaction first takes the
//! advisory lock of every run it writes ([`RunLock::Steps`], in key order, so two groups never
//! wait on each other crosswise), held until it commits. Groups of different runs commit side
//! by side, on one replica's committers or several replicas'. Within a run, what SQLite's
//! single writer gave holds here too:
//! - a step's id is assigned in commit order: a reader that sees a step of the run sees every
//!   step of the run with a lower id, which the trainer's read of D since its cursor relies on;
//! - the checks read the run's sessions' cursors, its counters and open episodes while no one
//!   else moves them.
//!
//! **A `COPY` cut off holds its lock only until another group needs it.** A backend waiting
//! for a `COPY`'s rows is neither idle in transaction nor cancelled by `statement_timeout`, so
//! a replica cut off from the database in the middle of one would hold its runs' locks until
//! TCP gives up (hours, where a partition is silent). A group that has waited
//! [`STALLED_COPY`] for a run's lock therefore ends the holder's backend if it is a `COPY` of
//! steps still waiting for its rows after that long ([`end_stalled_copies`]; a `COPY` of a
//! whole group takes milliseconds), and its transaction rolls back: nothing of it was acked.
//!
//! **Step ids come in blocks** ([`reserve_step_ids`]): one short statement of its own, outside
//! the group's transaction, moves the `step_ids` counter past the group's rows, so a group's
//! rows take consecutive ids (a batch's frames and the online learner's inbox count on it)
//! and the counter's row is locked for that statement only, not until the group commits.
//! The block is drawn after the runs' locks are taken, so within a run blocks are drawn in
//! commit order. A group that rolls back leaves its block unused: ids have gaps, as a
//! sequence's do.

use std::collections::HashMap;

use sqlx::{PgConnection, PgPool};

use super::batch::EncodedBatch;
use super::bookkeeping::Bookkeeping;
use super::checks::{answers, decide, Answer, Cursor, Decision, Lookup, OpenEpisode, SetAside};
use super::copy::BinaryRows;
use crate::domain::IterationStats;
use crate::store::backend::{CallKind, RunLock};
use crate::store::{codec, Store, StoreError};

/// `group` in one transaction, or, when that fails for one of its batches, each batch in one
/// of its own. A group that failed because the database is away, or did not answer within
/// the call's deadline, or gave up waiting for the lock, is answered at once, every batch
/// with the same error (UNAVAILABLE: the worker resends, and the digest keeps it
/// exactly-once): trying its batches one by one would only wait as long again for each.
pub(super) async fn commit_group(
    store: &Store,
    pool: &PgPool,
    group: &mut [EncodedBatch],
) -> Vec<Answer> {
    let failed = match store.bounded(CallKind::Call, write(pool, group)).await {
        Ok(answers) => return answers,
        Err(err) if err.is_retryable() => {
            tracing::warn!(error = %err, batches = group.len(), "a group commit failed: the database did not answer; every batch of it is answered UNAVAILABLE");
            let shared = std::sync::Arc::new(err);
            return group
                .iter()
                .map(|_| Err(StoreError::Shared(shared.clone())))
                .collect();
        }
        Err(err) if group.len() == 1 => return vec![Err(err)],
        Err(err) => err,
    };
    tracing::warn!(error = %failed, batches = group.len(), "a group commit failed; committing its batches one by one");
    let mut answers = Vec::with_capacity(group.len());
    for alone in group.chunks_mut(1) {
        answers.push(
            match store.bounded(CallKind::Call, write(pool, alone)).await {
                Ok(mut answer) => answer.pop().unwrap_or(Err(StoreError::Closed)),
                Err(err) => Err(err),
            },
        );
    }
    answers
}

/// One transaction for all of `entries`: `Ok` with an answer per batch once committed; `Err`
/// when nothing of it was stored (the transaction rolls back as it is dropped).
async fn write(pool: &PgPool, entries: &mut [EncodedBatch]) -> Result<Vec<Answer>, StoreError> {
    let mut tx = pool.begin().await?;
    let mut runs: Vec<i64> = entries.iter().map(|e| e.batch.run_key).collect();
    runs.sort_unstable();
    runs.dedup();
    let keys: Vec<i64> = runs.iter().map(|&run| RunLock::Steps.key(run)).collect();
    lock_runs(pool, &mut tx, &keys).await?;
    let cursors = read_cursors(&mut tx, entries).await?;
    let mut lookup = Prefetched::read(&mut tx, entries, &cursors).await?;
    let decided = decide(&mut lookup, cursors, entries)?;
    // Before the group's rows go in, so only rows committed before are set aside here.
    let mut removed = Vec::with_capacity(decided.set_aside.len());
    for aside in &decided.set_aside {
        removed.push(set_aside(&mut tx, aside).await?);
    }
    let last_ids = insert_rows(pool, &mut tx, entries, &decided.decisions).await?;
    if let Some(bookkeeping) = Bookkeeping::of(entries, &decided, &removed, &last_ids) {
        write_bookkeeping(&mut tx, &bookkeeping).await?;
    }
    tx.commit().await?;
    Ok(answers(entries, decided, &removed, last_ids))
}

/// The rows of an episode committed before that leave D: marked surplus, their labels kept
/// aside, their label requests gone. Returns what they held.
async fn set_aside(
    conn: &mut PgConnection,
    aside: &SetAside,
) -> Result<IterationStats, StoreError> {
    macro_rules! bound {
        ($query:expr) => {
            $query
                .bind(aside.from_id)
                .bind(aside.run_key)
                .bind(aside.session_key)
                .bind(aside.episode as i64)
                .bind(i64::from(aside.iteration))
        };
    }
    let (rows, labeled, aggregated): (i64, i64, i64) = bound!(sqlx::query_as(&format!(
        "SELECT COUNT(*), COALESCE(SUM(CASE WHEN expert_label IS NOT NULL THEN 1 ELSE 0 END), 0),
                COALESCE(SUM(CASE WHEN aggregated THEN 1 ELSE 0 END), 0)
         FROM steps WHERE {EPISODE_ROWS}"
    )))
    .fetch_one(&mut *conn)
    .await?;
    bound!(sqlx::query(&format!(
        "DELETE FROM label_requests WHERE step_id IN (SELECT id FROM steps WHERE {EPISODE_ROWS})"
    )))
    .execute(&mut *conn)
    .await?;
    bound!(sqlx::query(&format!(
        "UPDATE steps SET surplus = true, surplus_label = expert_label, expert_label = NULL,
           aggregated = false WHERE {EPISODE_ROWS}"
    )))
    .execute(&mut *conn)
    .await?;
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
const EPISODE_ROWS: &str = "id >= $1 AND run_key = $2 AND session_key = $3 AND episode = $4
    AND iteration = $5 AND NOT surplus";

/// The cursors of the group's sessions; a session not found is absent.
async fn read_cursors(
    conn: &mut PgConnection,
    entries: &[EncodedBatch],
) -> Result<HashMap<i64, Cursor>, StoreError> {
    let mut keys: Vec<i64> = entries.iter().map(|e| e.batch.session_key).collect();
    keys.sort_unstable();
    keys.dedup();
    type Row = (
        i64,
        i64,
        Option<i64>,
        Option<i64>,
        Option<i64>,
        Option<i64>,
        Option<i64>,
        Option<i64>,
        Option<i64>,
    );
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT s.key, s.last_sequence, s.last_episode, s.last_t, o.run_key, o.iteration,
                o.episode, o.first_step_id, o.counted
         FROM sessions s LEFT JOIN open_episodes o ON o.session_key = s.key
         WHERE s.key = ANY($1)",
    )
    .bind(&keys)
    .fetch_all(&mut *conn)
    .await?;
    Ok(rows
        .into_iter()
        .map(
            |(key, last_sequence, episode, t, run_key, iteration, open_episode, first, counted)| {
                let open = match (run_key, iteration, open_episode, first, counted) {
                    (Some(run_key), Some(iteration), Some(episode), Some(first), Some(counted)) => {
                        Some(OpenEpisode {
                            run_key,
                            iteration: iteration as u32,
                            episode: episode as u64,
                            first_step_id: Some(first),
                            first_row: (0, 0),
                            counted: counted as u64,
                            rows: Vec::new(),
                        })
                    }
                    _ => None,
                };
                let cursor = Cursor {
                    last_sequence,
                    last: episode.zip(t).map(|(e, t)| (e as u64, t as u32)),
                    added_steps: 0,
                    moved: false,
                    open,
                    open_changed: false,
                };
                (key, cursor)
            },
        )
        .collect())
}

/// What the checks may ask, read in a few statements before they run: the digests of the
/// batches that are resends, the counters of the runs whose batches are cut (or have a
/// budget), and the episodes under way of the runs with an episode quota.
struct Prefetched {
    counters: HashMap<(i64, u32), IterationStats>,
    open: HashMap<(i64, u32), Vec<(i64, OpenEpisode)>>,
    digests: HashMap<(i64, u64), Vec<u8>>,
}

impl Prefetched {
    async fn read(
        conn: &mut PgConnection,
        entries: &[EncodedBatch],
        cursors: &HashMap<i64, Cursor>,
    ) -> Result<Self, StoreError> {
        let (mut sessions, mut sequences) = (Vec::new(), Vec::new());
        let mut budgeted: Vec<i64> = Vec::new();
        let mut whole: Vec<i64> = Vec::new();
        for EncodedBatch { batch, .. } in entries.iter() {
            let resend = cursors
                .get(&batch.session_key)
                .is_some_and(|c| batch.sequence <= c.last_sequence as u64);
            if resend {
                sessions.push(batch.session_key);
                sequences.push(batch.sequence as i64);
            }
            if batch.label_budget.is_some() || batch.cut.is_some() {
                budgeted.push(batch.run_key);
            }
            if batch.cut.is_some_and(|c| c.episodes > 0) {
                whole.push(batch.run_key);
            }
        }
        budgeted.sort_unstable();
        budgeted.dedup();
        whole.sort_unstable();
        whole.dedup();
        let mut digests = HashMap::new();
        if !sessions.is_empty() {
            let rows: Vec<(i64, i64, Vec<u8>)> = sqlx::query_as(
                "SELECT d.session_key, d.sequence, d.digest FROM batch_digests d
                 JOIN UNNEST($1::bigint[], $2::bigint[]) AS r(session_key, sequence)
                   ON d.session_key = r.session_key AND d.sequence = r.sequence",
            )
            .bind(&sessions)
            .bind(&sequences)
            .fetch_all(&mut *conn)
            .await?;
            for (session, sequence, digest) in rows {
                digests.insert((session, sequence as u64), digest);
            }
        }
        let mut counters = HashMap::new();
        if !budgeted.is_empty() {
            let rows: Vec<(i64, i64, i64, i64, i64, bool)> = sqlx::query_as(
                "SELECT run_key, iteration, labeled_steps, aggregated, episodes, closed
                 FROM iteration_stats WHERE run_key = ANY($1)",
            )
            .bind(&budgeted)
            .fetch_all(&mut *conn)
            .await?;
            for (run_key, iteration, labeled, aggregated, episodes, closed) in rows {
                let iteration = iteration as u32;
                let stats = IterationStats {
                    iteration,
                    labeled_steps: labeled as u64,
                    aggregated: aggregated as u64,
                    episodes: episodes as u64,
                    closed,
                    ..Default::default()
                };
                counters.insert((run_key, iteration), stats);
            }
        }
        let mut open: HashMap<(i64, u32), Vec<(i64, OpenEpisode)>> = HashMap::new();
        if !whole.is_empty() {
            let rows: Vec<(i64, i64, i64, i64, i64, i64)> = sqlx::query_as(
                "SELECT session_key, run_key, iteration, episode, first_step_id, counted
                 FROM open_episodes WHERE run_key = ANY($1)",
            )
            .bind(&whole)
            .fetch_all(&mut *conn)
            .await?;
            for (session_key, run_key, iteration, episode, first, counted) in rows {
                let iteration = iteration as u32;
                open.entry((run_key, iteration)).or_default().push((
                    session_key,
                    OpenEpisode {
                        run_key,
                        iteration,
                        episode: episode as u64,
                        first_step_id: Some(first),
                        first_row: (0, 0),
                        counted: counted as u64,
                        rows: Vec::new(),
                    },
                ));
            }
        }
        Ok(Prefetched {
            counters,
            open,
            digests,
        })
    }
}

impl Lookup for Prefetched {
    fn counters(
        &mut self,
        run_key: i64,
        iteration: u32,
    ) -> Result<Option<IterationStats>, StoreError> {
        Ok(self.counters.get(&(run_key, iteration)).copied())
    }

    fn open_episodes(
        &mut self,
        run_key: i64,
        iteration: u32,
    ) -> Result<Vec<(i64, OpenEpisode)>, StoreError> {
        Ok(self
            .open
            .get(&(run_key, iteration))
            .cloned()
            .unwrap_or_default())
    }

    fn stored_digest(
        &mut self,
        session_key: i64,
        sequence: u64,
    ) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(self.digests.get(&(session_key, sequence)).cloned())
    }
}

/// How long a group waits for a run's lock before it looks whether the holder is a `COPY`
/// of steps stalled on its client, and how long such a `COPY` must have waited for its rows
/// to be ended.
const STALLED_COPY: std::time::Duration = std::time::Duration::from_secs(1);

/// Takes the advisory locks `keys` (in their order) until `conn`'s transaction ends. While it
/// waits, every [`STALLED_COPY`] it ends the backends holding one of them that are stuck in a
/// `COPY` of steps whose client stopped sending ([`end_stalled_copies`]).
async fn lock_runs(pool: &PgPool, conn: &mut PgConnection, keys: &[i64]) -> Result<(), StoreError> {
    // UNNEST keeps the array's order: the locks are taken in key order.
    let locked = sqlx::query("SELECT pg_advisory_xact_lock(k) FROM UNNEST($1::bigint[]) AS k")
        .bind(keys)
        .execute(&mut *conn);
    tokio::pin!(locked);
    loop {
        tokio::select! {
            done = &mut locked => return done.map(|_| ()).map_err(StoreError::from),
            _ = tokio::time::sleep(STALLED_COPY) => {
                match end_stalled_copies(pool, keys).await {
                    Ok(0) => {}
                    Ok(ended) => tracing::warn!(ended, "ended the backends of group commits cut off in the middle of their COPY, which held the run's lock"),
                    Err(err) => tracing::warn!(error = %err, "looking for group commits stalled in their COPY failed"),
                }
            }
        }
    }
}

/// Ends (`pg_terminate_backend`) each backend that holds one of the advisory locks `keys` while
/// it waits, for longer than [`STALLED_COPY`], for the rows of its `COPY` into `steps`: a
/// replica cut off from the database in the middle of a group commit. Its transaction rolls
/// back and its locks are released; its batches were never acked, and their workers resend
/// them. Returns how many were ended. Seeing another role's backends takes
/// `pg_read_all_stats` and ending them `pg_signal_backend`; replicas share one role.
async fn end_stalled_copies(pool: &PgPool, keys: &[i64]) -> Result<u64, StoreError> {
    let ended: Vec<bool> = sqlx::query_scalar(
        "SELECT pg_terminate_backend(a.pid)
         FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid
         WHERE l.locktype = 'advisory' AND l.granted AND l.objsubid = 1
           AND ((l.classid::bigint << 32) | l.objid::bigint) = ANY($1)
           AND a.state = 'active' AND a.wait_event = 'ClientRead'
           AND a.query LIKE 'COPY steps %' AND a.query_start < now() - $2::interval",
    )
    .bind(keys)
    .bind(format!("{} milliseconds", STALLED_COPY.as_millis()))
    .fetch_all(pool)
    .await?;
    Ok(ended.into_iter().filter(|&e| e).count() as u64)
}

/// The `COPY` of a group's accepted steps into `steps`.
const COPY_STEPS: &str = "COPY steps (id, run_key, session_key, iteration, episode, t,
    observation, executed_action, learner_action, expert_label, reward, done, policy_version,
    beta, expert_executed, simulator_state, aggregated, takeover, surplus, surplus_label)
    FROM STDIN (FORMAT binary)";
const STEP_FIELDS: u16 = 20;

/// Step `k` of `entry` as the row of `id` (a surplus step's label kept aside, and outside D).
fn step_row(rows: &mut BinaryRows, entry: &EncodedBatch, k: usize, id: i64, surplus: bool) {
    let batch = &entry.batch;
    let step = &batch.steps[k];
    let label = step.expert_label.as_ref().map(codec::action_bytes);
    rows.row();
    rows.bigint(id);
    rows.bigint(batch.run_key);
    rows.bigint(batch.session_key);
    rows.bigint(i64::from(step.policy_version));
    rows.bigint(step.episode as i64);
    rows.bigint(i64::from(step.t));
    rows.bytea(&entry.observation(k));
    rows.bytea(&codec::action_bytes(&step.executed_action));
    rows.bytea_or_null(
        step.learner_action
            .as_ref()
            .map(codec::action_bytes)
            .as_deref(),
    );
    rows.bytea_or_null(if surplus { None } else { label.as_deref() });
    rows.double(f64::from(step.reward));
    rows.boolean(step.done);
    rows.bigint(i64::from(step.policy_version));
    rows.double(f64::from(step.beta));
    rows.boolean(step.expert_executed);
    rows.bytea_or_null(
        (!step.simulator_state.is_empty())
            .then(|| codec::f32_bytes(&step.simulator_state))
            .as_deref(),
    );
    rows.boolean(step.aggregate && !surplus);
    rows.boolean(step.takeover);
    rows.boolean(surplus);
    rows.bytea_or_null(if surplus { label.as_deref() } else { None });
}

/// Reserves `n` consecutive step ids and returns the first. A statement of its own on another
/// connection, committed at once: the counter's row lock lasts only as long as it does.
async fn reserve_step_ids(pool: &PgPool, n: usize) -> Result<i64, StoreError> {
    let first: Option<i64> =
        sqlx::query_scalar("UPDATE step_ids SET next_id = next_id + $1 RETURNING next_id - $1")
            .bind(n as i64)
            .fetch_optional(pool)
            .await?;
    first.ok_or_else(|| StoreError::Corrupt("the step_ids counter has no row".into()))
}

/// The accepted batches' rows, in order, by one `COPY`, with ids of a block reserved for them
/// (a surplus step without its label, kept aside, and outside D), and the labeling
/// requests of their unlabeled dataset steps. Returns each batch's last row id (0 for none).
async fn insert_rows(
    pool: &PgPool,
    conn: &mut PgConnection,
    entries: &[EncodedBatch],
    decisions: &[Decision],
) -> Result<Vec<i64>, StoreError> {
    let mut last_ids = vec![0i64; entries.len()];
    let n: usize = entries
        .iter()
        .zip(decisions)
        .filter(|(_, decision)| matches!(decision, Decision::Accept { .. }))
        .map(|(entry, _)| entry.len())
        .sum();
    if n == 0 {
        return Ok(last_ids);
    }
    let first_id = reserve_step_ids(pool, n).await?;
    // A guess at the stream's size, so it is seldom grown: each field's length word, the
    // numbers and flags, and the f32 columns at four bytes a value.
    let bytes: usize = entries
        .iter()
        .flat_map(|e| &e.batch.steps)
        .map(|s| 200 + 4 * (s.observation.len() + s.simulator_state.len()))
        .sum();
    let mut rows = BinaryRows::new(STEP_FIELDS, bytes);
    let mut requests = RequestColumns::default();
    let mut id = first_id;
    for (b, (entry, decision)) in entries.iter().zip(decisions).enumerate() {
        let batch = &entry.batch;
        let Decision::Accept { surplus, .. } = decision else {
            continue;
        };
        for (k, step) in batch.steps.iter().enumerate() {
            let surplus = surplus.get(k).copied().unwrap_or(false);
            step_row(&mut rows, entry, k, id, surplus);
            if step.expert_label.is_none() && step.aggregate && !surplus {
                requests.step_id.push(id);
                requests.run_key.push(batch.run_key);
                requests.iteration.push(i64::from(step.policy_version));
                requests.created_at_ms.push(batch.now_ms);
                requests
                    .uncertainty
                    .push(batch.uncertainty.get(k).copied().flatten());
            }
            id += 1;
        }
        last_ids[b] = id - 1;
    }
    let mut copy = conn.copy_in_raw(COPY_STEPS).await?;
    copy.send(rows.finish()).await?;
    let inserted = copy.finish().await?;
    if inserted != n as u64 {
        return Err(StoreError::Corrupt(format!(
            "inserted {inserted} of {n} steps"
        )));
    }
    if !requests.step_id.is_empty() {
        sqlx::query(
            "INSERT INTO label_requests (step_id, run_key, iteration, created_at_ms, uncertainty)
             SELECT * FROM UNNEST($1::bigint[], $2::bigint[], $3::bigint[], $4::bigint[], $5::float8[])",
        )
        .bind(&requests.step_id)
        .bind(&requests.run_key)
        .bind(&requests.iteration)
        .bind(&requests.created_at_ms)
        .bind(&requests.uncertainty)
        .execute(&mut *conn)
        .await?;
    }
    Ok(last_ids)
}

/// The labeling requests' rows as columns.
#[derive(Default)]
struct RequestColumns {
    step_id: Vec<i64>,
    run_key: Vec<i64>,
    iteration: Vec<i64>,
    created_at_ms: Vec<i64>,
    uncertainty: Vec<Option<f64>>,
}

/// Step 3 on PostgreSQL: a statement each, over arrays.
async fn write_bookkeeping(conn: &mut PgConnection, rows: &Bookkeeping) -> Result<(), StoreError> {
    let mut cursor = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &(key, sequence, episode, t, added) in &rows.moved {
        cursor.0.push(key);
        cursor.1.push(sequence);
        cursor.2.push(episode.map(|e| e as i64));
        cursor.3.push(t.map(i64::from));
        cursor.4.push(added as i64);
    }
    sqlx::query(
        "UPDATE sessions SET last_sequence = c.sequence, last_episode = c.episode,
           last_t = c.t, steps = sessions.steps + c.added, last_seen_ms = $6
         FROM UNNEST($1::bigint[], $2::bigint[], $3::bigint[], $4::bigint[], $5::bigint[])
           AS c(key, sequence, episode, t, added)
         WHERE sessions.key = c.key",
    )
    .bind(&cursor.0)
    .bind(&cursor.1)
    .bind(&cursor.2)
    .bind(&cursor.3)
    .bind(&cursor.4)
    .bind(rows.seen_ms)
    .execute(&mut *conn)
    .await?;
    let (sessions, sequences, digests): (Vec<i64>, Vec<i64>, Vec<Vec<u8>>) = rows
        .digests
        .iter()
        .map(|(session, sequence, digest)| (*session, *sequence, digest.to_vec()))
        .collect();
    sqlx::query(
        "INSERT INTO batch_digests (session_key, sequence, digest)
         SELECT * FROM UNNEST($1::bigint[], $2::bigint[], $3::bytea[])",
    )
    .bind(&sessions)
    .bind(&sequences)
    .bind(&digests)
    .execute(&mut *conn)
    .await?;
    let mut counters: [Vec<i64>; 10] = Default::default();
    let mut closed: Vec<bool> = Vec::new();
    for c in &rows.counters {
        let values = [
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
        ];
        for (column, value) in counters.iter_mut().zip(values) {
            column.push(value);
        }
        closed.push(c.closed);
    }
    let mut insert = sqlx::query(
        "INSERT INTO iteration_stats AS s (run_key, iteration, steps, labeled_steps, episodes, aggregated,
           takeovers, surplus, episodes_started, episodes_ended, closed)
         SELECT * FROM UNNEST($1::bigint[], $2::bigint[], $3::bigint[], $4::bigint[], $5::bigint[],
           $6::bigint[], $7::bigint[], $8::bigint[], $9::bigint[], $10::bigint[], $11::bool[])
         ON CONFLICT (run_key, iteration) DO UPDATE SET
           steps = s.steps + excluded.steps,
           labeled_steps = s.labeled_steps + excluded.labeled_steps,
           episodes = s.episodes + excluded.episodes,
           aggregated = s.aggregated + excluded.aggregated,
           takeovers = s.takeovers + excluded.takeovers,
           surplus = s.surplus + excluded.surplus,
           episodes_started = s.episodes_started + excluded.episodes_started,
           episodes_ended = s.episodes_ended + excluded.episodes_ended,
           closed = s.closed OR excluded.closed",
    );
    for column in &counters {
        insert = insert.bind(column);
    }
    insert.bind(&closed).execute(&mut *conn).await?;
    if !rows.open_ended.is_empty() {
        sqlx::query("DELETE FROM open_episodes WHERE session_key = ANY($1)")
            .bind(&rows.open_ended)
            .execute(&mut *conn)
            .await?;
    }
    if !rows.open_written.is_empty() {
        let mut open: [Vec<i64>; 6] = Default::default();
        for o in &rows.open_written {
            let values = [
                o.session_key,
                o.run_key,
                i64::from(o.iteration),
                o.episode as i64,
                o.first_step_id,
                o.counted as i64,
            ];
            for (column, value) in open.iter_mut().zip(values) {
                column.push(value);
            }
        }
        let mut upsert = sqlx::query(
            "INSERT INTO open_episodes (session_key, run_key, iteration, episode, first_step_id, counted)
             SELECT * FROM UNNEST($1::bigint[], $2::bigint[], $3::bigint[], $4::bigint[], $5::bigint[],
               $6::bigint[])
             ON CONFLICT (session_key) DO UPDATE SET run_key = excluded.run_key,
               iteration = excluded.iteration, episode = excluded.episode,
               first_step_id = excluded.first_step_id, counted = excluded.counted",
        );
        for column in &open {
            upsert = upsert.bind(column);
        }
        upsert.execute(&mut *conn).await?;
    }
    Ok(())
}
