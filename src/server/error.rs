//! The core's errors as the transports report them: a gRPC status and an HTTP code with a
//! JSON body naming the field. Both mappings match every variant with no catch-all arm, so a
//! new error cannot ship unmapped; internal errors are logged and reported without detail.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

use crate::domain::ApiError;

impl From<ApiError> for tonic::Status {
    fn from(err: ApiError) -> Self {
        let message = err.to_string();
        match err {
            ApiError::InvalidArgument(_) => tonic::Status::invalid_argument(message),
            ApiError::NotFound(_) => tonic::Status::not_found(message),
            ApiError::FailedPrecondition(_) => tonic::Status::failed_precondition(message),
            ApiError::Conflict(_) => tonic::Status::aborted(message),
            ApiError::AlreadyExists(_) => tonic::Status::already_exists(message),
            ApiError::Unavailable | ApiError::DatabaseUnavailable(_) => {
                tonic::Status::unavailable(message)
            }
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
            ApiError::Conflict(_) | ApiError::AlreadyExists(_) => (StatusCode::CONFLICT, None),
            ApiError::Unavailable | ApiError::DatabaseUnavailable(_) => {
                (StatusCode::SERVICE_UNAVAILABLE, None)
            }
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
