//! The store's one error type, and how the service core reports each kind to its callers.

use crate::domain::{ApiError, FieldError};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The batch's steps do not move forward from the session's last committed step.
    #[error(transparent)]
    Order(#[from] FieldError),
    #[error("no session {0}")]
    UnknownSession(i64),
    #[error("database: {0}")]
    Sql(#[from] sqlx::Error),
    #[error("stored data is corrupt: {0}")]
    Corrupt(String),
    /// Something with that name exists already.
    #[error("{0}")]
    Exists(String),
    /// The store closed (or its committer stopped) before the batch was answered.
    #[error("the store is closed")]
    Closed,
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
            StoreError::Sql(e) => ApiError::Internal(e.into()),
            StoreError::Corrupt(message) => ApiError::Internal(anyhow::anyhow!(message)),
            StoreError::Exists(message) => ApiError::AlreadyExists(message),
            StoreError::Closed => ApiError::Unavailable,
        }
    }
}
