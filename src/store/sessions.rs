//! Worker sessions: opening one, and finding it by key or id with its batch cursor.
//!
//! The cursor itself (last sequence, last episode and step) moves only inside the batch
//! commit, in `steps.rs`.

use sqlx::Row;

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
    ) -> Result<SessionRow, StoreError> {
        let key: i64 = sqlx::query_scalar(
            "INSERT INTO sessions (id, run_key, worker, opened_at_ms) VALUES (?, ?, ?, ?) RETURNING key",
        )
        .bind(id)
        .bind(run_key)
        .bind(worker)
        .bind(opened_at_ms)
        .fetch_one(&mut *self.writer.acquire().await?)
        .await?;
        Ok(SessionRow {
            key,
            id: id.to_string(),
            run_key,
            last_sequence: 0,
        })
    }

    /// A session by its key (read from the writer, so it sees the latest commit).
    pub async fn session_by_key(&self, key: i64) -> Result<Option<SessionRow>, StoreError> {
        let row = sqlx::query(SESSION_BY_KEY)
            .bind(key)
            .fetch_optional(&mut *self.writer.acquire().await?)
            .await?;
        row.as_ref().map(session_row).transpose()
    }

    pub async fn session(&self, id: &str) -> Result<Option<SessionRow>, StoreError> {
        let row = sqlx::query(SESSION_BY_ID)
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        row.as_ref().map(session_row).transpose()
    }
}

const SESSION_BY_KEY: &str = "SELECT key, id, run_key, last_sequence FROM sessions WHERE key = ?";
const SESSION_BY_ID: &str = "SELECT key, id, run_key, last_sequence FROM sessions WHERE id = ?";

fn session_row(row: &sqlx::sqlite::SqliteRow) -> Result<SessionRow, StoreError> {
    Ok(SessionRow {
        key: row.try_get("key")?,
        id: row.try_get("id")?,
        run_key: row.try_get("run_key")?,
        last_sequence: row.try_get::<i64, _>("last_sequence")? as u64,
    })
}
