//! Worker sessions: opening one, and finding it by key or id with its batch cursor.
//!
//! The cursor itself (last sequence, last episode and step) moves only inside the batch
//! commit, in `steps.rs`.

use super::backend::Columns;

use super::{Store, StoreError};

/// A session's row: its run and the last batch sequence it committed.
#[derive(Debug, Clone)]
pub struct SessionRow {
    pub key: i64,
    pub id: String,
    pub run_key: i64,
    pub last_sequence: u64,
}

impl Store {
    pub async fn open_session(
        &self,
        run_key: i64,
        id: &str,
        worker: &str,
        opened_at_ms: i64,
        seen_ms: i64,
    ) -> Result<SessionRow, StoreError> {
        let key: i64 = writing!(self, |conn| {
            sqlx::query_scalar(
                "INSERT INTO sessions (id, run_key, worker, opened_at_ms, last_seen_ms) VALUES ($1, $2, $3, $4, $5) RETURNING key",
            )
            .bind(id)
            .bind(run_key)
            .bind(worker)
            .bind(opened_at_ms)
            .bind(seen_ms)
            .fetch_one(&mut *conn)
            .await?
        });
        Ok(SessionRow {
            key,
            id: id.to_string(),
            run_key,
            last_sequence: 0,
        })
    }

    /// A session by its key (read from the writer, so it sees the latest commit).
    pub async fn session_by_key(&self, key: i64) -> Result<Option<SessionRow>, StoreError> {
        writing!(self, |conn| {
            let row = sqlx::query(SESSION_BY_KEY)
                .bind(key)
                .fetch_optional(&mut *conn)
                .await?;
            row.as_ref().map(session_row).transpose()
        })
    }

    pub async fn session(&self, id: &str) -> Result<Option<SessionRow>, StoreError> {
        read!(self, |db| {
            let row = sqlx::query(SESSION_BY_ID)
                .bind(id)
                .fetch_optional(db)
                .await?;
            row.as_ref().map(session_row).transpose()
        })
    }
}

const SESSION_BY_KEY: &str = "SELECT key, id, run_key, last_sequence FROM sessions WHERE key = $1";
const SESSION_BY_ID: &str = "SELECT key, id, run_key, last_sequence FROM sessions WHERE id = $1";

fn session_row(row: &impl Columns) -> Result<SessionRow, StoreError> {
    Ok(SessionRow {
        key: row.column("key")?,
        id: row.column("id")?,
        run_key: row.column("run_key")?,
        last_sequence: row.count("last_sequence")?,
    })
}
