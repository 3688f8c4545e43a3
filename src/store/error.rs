//! The store's one error type, and how the service core reports each kind to its callers.

use crate::artifact::ArtifactError;
use crate::domain::{ApiError, FieldError};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The batch's steps do not move forward from the session's last committed step.
    #[error(transparent)]
    Order(#[from] FieldError),
    #[error("no session {0}")]
    UnknownSession(i64),
    #[error("database: {0}")]
    Sql(#[from] SqlError),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    /// A stored policy version's bytes do not read (`artifact::stored`).
    #[error("stored data is corrupt: policy version {version}: {source}")]
    CorruptPolicy { version: u32, source: ArtifactError },
    /// Something with that name exists already.
    #[error("{0}")]
    Exists(String),
    /// The store closed (or its committer or writer thread stopped) before the batch was
    /// answered; the batch may or may not be committed, and a resend says which.
    #[error("the store is closed")]
    Closed,
}

/// A database error, from either of the store's two drivers: sqlx (the reads and every write
/// but the group commit) or rusqlite (the group commit's writer thread, `writer_thread.rs`).
#[derive(Debug, thiserror::Error)]
pub enum SqlError {
    #[error(transparent)]
    Sqlx(#[from] sqlx::Error),
    #[error(transparent)]
    Sqlite(#[from] rusqlite::Error),
}

impl SqlError {
    /// Whether the database could not be reached (down, restarting, the network cut, every
    /// connection waited for in vain) rather than refusing the statement: nothing was
    /// committed, and the same call may succeed once it is back.
    pub fn is_unavailable(&self) -> bool {
        let SqlError::Sqlx(err) = self else {
            return false;
        };
        match err {
            sqlx::Error::Io(_)
            | sqlx::Error::Tls(_)
            | sqlx::Error::PoolTimedOut
            | sqlx::Error::PoolClosed
            | sqlx::Error::WorkerCrashed => true,
            // PostgreSQL's connection exceptions (class 08), and the server shutting down or
            // starting (57P01-57P03).
            sqlx::Error::Database(db) => db
                .code()
                .is_some_and(|code| code.starts_with("08") || code.starts_with("57P0")),
            _ => false,
        }
    }
}

impl From<sqlx::Error> for StoreError {
    fn from(err: sqlx::Error) -> Self {
        StoreError::Sql(err.into())
    }
}

impl From<rusqlite::Error> for StoreError {
    fn from(err: rusqlite::Error) -> Self {
        StoreError::Sql(err.into())
    }
}

/// Store errors as the core reports them: order violations are the caller's fault, a name
/// taken is a conflict, and the rest is the server's own trouble. Every variant is matched
/// with no catch-all arm, so a new one cannot ship unmapped.
impl From<StoreError> for ApiError {
    fn from(err: StoreError) -> Self {
        match err {
            StoreError::Order(field) => ApiError::InvalidArgument(field),
            StoreError::UnknownSession(key) => {
                ApiError::NotFound(format!("session_id: no session {key}"))
            }
            StoreError::Sql(e) if e.is_unavailable() => {
                ApiError::DatabaseUnavailable(e.to_string())
            }
            StoreError::Sql(e) => ApiError::Internal(e.into()),
            StoreError::Corrupt(message) => ApiError::Internal(anyhow::anyhow!(message)),
            e @ StoreError::CorruptPolicy { .. } => ApiError::Internal(e.into()),
            StoreError::Exists(message) => ApiError::AlreadyExists(message),
            StoreError::Closed => ApiError::Unavailable,
        }
    }
}
