//! Takeover segments of live workers (`takeovers`) and each live run's fleet totals
//! (`live_totals`): who drove which worker from when to when, the first and last step they
//! drove, and the reward every live step brought, for return on human effort.

use super::backend::Columns;
use super::{Store, StoreError};

/// One takeover: a person held a worker's session from `started_at_ms` to `ended_at_ms`.
#[derive(Debug, Clone, PartialEq)]
pub struct TakeoverRow {
    pub id: u64,
    pub session_id: String,
    pub worker: String,
    pub labeler: String,
    pub started_at_ms: i64,
    pub ended_at_ms: Option<i64>,
    pub end_reason: Option<String>,
    /// The first and last driven step, (episode, t); `None` before one commits.
    pub first: Option<(u64, u32)>,
    pub last: Option<(u64, u32)>,
    pub steps: u64,
    pub reward: f64,
    pub help_wait_ms: Option<i64>,
}

/// What a commit of driven steps adds to its segment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Driven {
    pub first: (u64, u32),
    pub last: (u64, u32),
    pub steps: u64,
    pub reward: f64,
}

impl Store {
    /// Opens a segment; its id is what the driven steps carry.
    pub async fn start_takeover(
        &self,
        run_key: i64,
        session_id: &str,
        worker: &str,
        labeler: &str,
        started_at_ms: i64,
        help_wait_ms: Option<i64>,
    ) -> Result<u64, StoreError> {
        let id: i64 = writing!(self, |conn| {
            sqlx::query_scalar(
                "INSERT INTO takeovers (run_key, session_id, worker, labeler, started_at_ms, help_wait_ms)
                 VALUES ($1, $2, $3, $4, $5, $6) RETURNING id",
            )
            .bind(run_key)
            .bind(session_id)
            .bind(worker)
            .bind(labeler)
            .bind(started_at_ms)
            .bind(help_wait_ms)
            .fetch_one(&mut *conn)
            .await?
        });
        u64::try_from(id).map_err(|_| StoreError::Corrupt(format!("takeover id {id}")))
    }

    /// Ends a segment (once: a later end keeps the first).
    pub async fn end_takeover(
        &self,
        id: u64,
        ended_at_ms: i64,
        reason: &str,
    ) -> Result<(), StoreError> {
        writing!(self, |conn| {
            sqlx::query(
                "UPDATE takeovers SET ended_at_ms = $2, end_reason = $3
                 WHERE id = $1 AND ended_at_ms IS NULL",
            )
            .bind(id as i64)
            .bind(ended_at_ms)
            .bind(reason)
            .execute(&mut *conn)
            .await?;
        });
        Ok(())
    }

    /// Ends every open segment (a SQLite server starting: none of them can still be held).
    pub async fn end_open_takeovers(
        &self,
        ended_at_ms: i64,
        reason: &str,
    ) -> Result<u64, StoreError> {
        let ended = writing!(self, |conn| {
            sqlx::query(
                "UPDATE takeovers SET ended_at_ms = $1, end_reason = $2 WHERE ended_at_ms IS NULL",
            )
            .bind(ended_at_ms)
            .bind(reason)
            .execute(&mut *conn)
            .await?
            .rows_affected()
        });
        Ok(ended)
    }

    /// Adds committed driven steps to their segment, if it is `session_id`'s: its first step
    /// is the first ever added.
    pub async fn record_driven(
        &self,
        id: u64,
        session_id: &str,
        driven: Driven,
    ) -> Result<(), StoreError> {
        writing!(self, |conn| {
            sqlx::query(
                "UPDATE takeovers SET
                     first_episode = COALESCE(first_episode, $2), first_t = COALESCE(first_t, $3),
                     last_episode = $4, last_t = $5, steps = steps + $6, reward = reward + $7
                 WHERE id = $1 AND session_id = $8",
            )
            .bind(id as i64)
            .bind(driven.first.0 as i64)
            .bind(i64::from(driven.first.1))
            .bind(driven.last.0 as i64)
            .bind(i64::from(driven.last.1))
            .bind(driven.steps as i64)
            .bind(driven.reward)
            .bind(session_id)
            .execute(&mut *conn)
            .await?;
        });
        Ok(())
    }

    /// Adds a batch's live steps and their reward to the run's fleet totals.
    pub async fn add_live_totals(
        &self,
        run_key: i64,
        steps: u64,
        reward: f64,
    ) -> Result<(), StoreError> {
        writing!(self, |conn| {
            sqlx::query(
                "INSERT INTO live_totals (run_key, steps, reward) VALUES ($1, $2, $3)
                 ON CONFLICT (run_key) DO UPDATE SET
                     steps = live_totals.steps + excluded.steps,
                     reward = live_totals.reward + excluded.reward",
            )
            .bind(run_key)
            .bind(steps as i64)
            .bind(reward)
            .execute(&mut *conn)
            .await?;
        });
        Ok(())
    }

    /// The run's fleet totals: live steps committed and their summed reward.
    pub async fn live_totals(&self, run_key: i64) -> Result<(u64, f64), StoreError> {
        Ok(read!(self, |db| {
            let row = sqlx::query("SELECT steps, reward FROM live_totals WHERE run_key = $1")
                .bind(run_key)
                .fetch_optional(db)
                .await?;
            match row {
                Some(row) => (row.count("steps")?, row.column::<f64>("reward")?),
                None => (0, 0.0),
            }
        }))
    }

    /// The run's segments, oldest first.
    pub async fn takeovers(&self, run_key: i64) -> Result<Vec<TakeoverRow>, StoreError> {
        Ok(read!(self, |db| {
            let rows = sqlx::query(
                "SELECT id, session_id, worker, labeler, started_at_ms, ended_at_ms, end_reason,
                        first_episode, first_t, last_episode, last_t, steps, reward, help_wait_ms
                 FROM takeovers WHERE run_key = $1 ORDER BY id",
            )
            .bind(run_key)
            .fetch_all(db)
            .await?;
            rows.iter()
                .map(takeover_row)
                .collect::<Result<Vec<_>, sqlx::Error>>()?
        }))
    }
}

fn takeover_row(row: &impl Columns) -> Result<TakeoverRow, sqlx::Error> {
    let at = |episode: &str, t: &str| -> Result<Option<(u64, u32)>, sqlx::Error> {
        let episode: Option<i64> = row.column(episode)?;
        let t: Option<i64> = row.column(t)?;
        Ok(match (episode, t) {
            (Some(e), Some(t)) => Some((e.max(0) as u64, t.clamp(0, i64::from(u32::MAX)) as u32)),
            _ => None,
        })
    };
    Ok(TakeoverRow {
        id: row.count("id")?,
        session_id: row.column("session_id")?,
        worker: row.column("worker")?,
        labeler: row.column("labeler")?,
        started_at_ms: row.column("started_at_ms")?,
        ended_at_ms: row.column("ended_at_ms")?,
        end_reason: row.column("end_reason")?,
        first: at("first_episode", "first_t")?,
        last: at("last_episode", "last_t")?,
        steps: row.count("steps")?,
        reward: row.column("reward")?,
        help_wait_ms: row.column("help_wait_ms")?,
    })
}
