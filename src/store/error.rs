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
    /// A call to the shared database found no answer within its deadline
    /// ([`DatabaseTimeouts`](super::DatabaseTimeouts)): nothing of it was committed, or a
    /// resend says so.
    #[error("database: no answer within {} s", .0.as_secs_f64())]
    Deadline(std::time::Duration),
    /// One error that answers several calls: every batch of a group commit that failed
    /// because the database did not answer.
    #[error("{0}")]
    Shared(std::sync::Arc<StoreError>),
}

/// An error a store call may answer with that can be, or hold, a [`StoreError`]: what the
/// deadlines (`deadline.rs`) need to know of it.
pub(crate) trait StoreFailure {
    fn store_error(&self) -> Option<&StoreError>;
}

impl StoreFailure for StoreError {
    fn store_error(&self) -> Option<&StoreError> {
        Some(self)
    }
}

impl StoreError {
    /// Whether the database could not be reached or did not answer in time: the call may
    /// succeed later, and the replica is not serving meanwhile.
    pub fn is_database_away(&self) -> bool {
        match self {
            StoreError::Deadline(_) => true,
            StoreError::Sql(sql) => sql.is_unavailable(),
            StoreError::Shared(err) => err.is_database_away(),
            _ => false,
        }
    }

    /// Whether the call may succeed if made again unchanged: the database away, or a lock
    /// or statement it gave up waiting for (another replica holding it).
    pub fn is_retryable(&self) -> bool {
        match self {
            StoreError::Sql(sql) => sql.is_unavailable() || sql.is_timed_out(),
            StoreError::Shared(err) => err.is_retryable(),
            other => other.is_database_away(),
        }
    }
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
            // A transaction this replica left idle past `idle_in_transaction_session_timeout`
            // (25P03): the database ended it, as it would one of a replica it lost.
            sqlx::Error::Database(db) => db.code().is_some_and(|code| {
                code.starts_with("08") || code.starts_with("57P0") || code == "25P03"
            }),
            _ => false,
        }
    }

    /// Whether PostgreSQL gave up a statement on its own bounds: a lock not had within
    /// `lock_timeout` (55P03) or a statement past `statement_timeout` (57014). Nothing was
    /// committed; the same call may succeed once the lock's holder is gone.
    pub fn is_timed_out(&self) -> bool {
        let SqlError::Sqlx(sqlx::Error::Database(db)) = self else {
            return false;
        };
        db.code()
            .is_some_and(|code| code == "55P03" || code == "57014")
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
            StoreError::Sql(e) if e.is_unavailable() || e.is_timed_out() => {
                ApiError::DatabaseUnavailable(e.to_string())
            }
            e @ StoreError::Deadline(_) => ApiError::DatabaseUnavailable(e.to_string()),
            StoreError::Shared(e) if e.is_retryable() => {
                ApiError::DatabaseUnavailable(e.to_string())
            }
            StoreError::Shared(e) => ApiError::Internal(anyhow::anyhow!(e.to_string())),
            StoreError::Sql(e) => ApiError::Internal(e.into()),
            StoreError::Corrupt(message) => ApiError::Internal(anyhow::anyhow!(message)),
            e @ StoreError::CorruptPolicy { .. } => ApiError::Internal(e.into()),
            StoreError::Exists(message) => ApiError::AlreadyExists(message),
            StoreError::Closed => ApiError::Unavailable,
        }
    }
}
