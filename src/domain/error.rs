//! The one error type of the service core, and its mapping to gRPC statuses and HTTP codes.
//! Both mappings match every variant with no catch-all arm, so a new error cannot ship
//! unmapped.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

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

impl From<sqlx::Error> for ApiError {
    fn from(err: sqlx::Error) -> Self {
        ApiError::Internal(err.into())
    }
}

impl From<ApiError> for tonic::Status {
    fn from(err: ApiError) -> Self {
        let message = err.to_string();
        match err {
            ApiError::InvalidArgument(_) => tonic::Status::invalid_argument(message),
            ApiError::NotFound(_) => tonic::Status::not_found(message),
            ApiError::FailedPrecondition(_) => tonic::Status::failed_precondition(message),
            ApiError::Conflict(_) => tonic::Status::aborted(message),
            ApiError::Unavailable => tonic::Status::unavailable(message),
            ApiError::Unauthenticated => tonic::Status::unauthenticated(message),
            ApiError::PermissionDenied(_) => tonic::Status::permission_denied(message),
            ApiError::Internal(ref inner) => {
                tracing::error!(error = %inner, "internal error");
                tonic::Status::internal("internal error; see the server log")
            }
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, field) = match &self {
            ApiError::InvalidArgument(e) => (StatusCode::BAD_REQUEST, Some(e.field.clone())),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, None),
            ApiError::FailedPrecondition(_) => (StatusCode::PRECONDITION_FAILED, None),
            ApiError::Conflict(_) => (StatusCode::CONFLICT, None),
            ApiError::Unavailable => (StatusCode::SERVICE_UNAVAILABLE, None),
            ApiError::Unauthenticated => (StatusCode::UNAUTHORIZED, None),
            ApiError::PermissionDenied(_) => (StatusCode::FORBIDDEN, None),
            ApiError::Internal(inner) => {
                tracing::error!(error = %inner, "internal error");
                (StatusCode::INTERNAL_SERVER_ERROR, None)
            }
        };
        let message = match &self {
            ApiError::Internal(_) => "internal error; see the server log".to_string(),
            other => other.to_string(),
        };
        let body = serde_json::json!({ "error": message, "field": field });
        (status, axum::Json(body)).into_response()
    }
}
