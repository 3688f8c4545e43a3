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
        // A message that starts by naming a field (`lease_id: held by …`) names it in `field`
        // too, whatever the error's kind.
        let field = field.or_else(|| named_field(&message).map(str::to_string));
        let body = serde_json::json!({ "error": message, "field": field });
        (status, axum::Json(body)).into_response()
    }
}

/// The field a message starts by naming, as `labels[2].request_id: …` does: a path of
/// lower-case identifiers and indices, then `: `.
fn named_field(message: &str) -> Option<&str> {
    let (head, _) = message.split_once(": ")?;
    let mut parts = head.split('.').peekable();
    parts.peek()?;
    let is_path = parts.all(|part| {
        let name = part.split('[').next().unwrap_or("");
        let indices = &part[name.len()..];
        !name.is_empty()
            && name.starts_with(|c: char| c.is_ascii_lowercase())
            && name
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
            && indices.split_terminator(']').all(|index| {
                index
                    .strip_prefix('[')
                    .is_some_and(|i| i.parse::<usize>().is_ok())
            })
    });
    is_path.then_some(head)
}

#[cfg(test)]
mod tests {
    use super::named_field;

    #[test]
    fn a_message_names_a_field_only_when_it_starts_with_a_path() {
        assert_eq!(named_field("lease_id: held by ann"), Some("lease_id"));
        assert_eq!(
            named_field("labels[2].request_id: not in lease x"),
            Some("labels[2].request_id")
        );
        assert_eq!(named_field("run r-1 failed: diverged"), None);
        assert_eq!(named_field("no such path; see docs"), None);
        assert_eq!(named_field("Run: x"), None);
    }
}
