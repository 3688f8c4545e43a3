//! The one error type of the service core, as data: what went wrong and which field it
//! names. The transports map it to gRPC statuses and HTTP codes (`server::error`).

/// A bad value in a request, with the path of the field that holds it
/// (`steps[3].observation`, `spec.quota`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        FieldError {
            field: field.into(),
            message: message.into(),
        }
    }

    /// Prefixes the field path, e.g. `observation` inside `steps[3]`.
    pub fn within(mut self, parent: &str) -> Self {
        self.field = if self.field.is_empty() {
            parent.to_string()
        } else {
            format!("{parent}.{}", self.field)
        };
        self
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error(transparent)]
    InvalidArgument(#[from] FieldError),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    FailedPrecondition(String),
    /// The request clashes with the state another client holds (a lease).
    #[error("{0}")]
    Conflict(String),
    #[error("the server is shutting down")]
    Unavailable,
    #[error("a valid bearer token is required (authorization: Bearer <token>)")]
    Unauthenticated,
    #[error("{0}")]
    PermissionDenied(String),
    #[error("internal error: {0}")]
    Internal(#[from] anyhow::Error),
}
