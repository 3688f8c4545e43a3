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

/// The longest prefix of a client's value that an error message repeats.
pub const ECHO_CHARS: usize = 64;

/// A value from a request as an error message repeats it: quoted and escaped (no control
/// character reaches a log or a terminal raw), and past [`ECHO_CHARS`] characters cut to a
/// prefix with the value's length, so an error never carries a client's megabytes back.
pub fn clip(value: &str) -> String {
    let chars = value.chars().count();
    if chars <= ECHO_CHARS {
        return format!("{value:?}");
    }
    let prefix: String = value.chars().take(ECHO_CHARS).collect();
    format!("{prefix:?}… ({} bytes)", value.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_echoed_value_is_escaped_and_cut_short() {
        assert_eq!(clip("run-1"), "\"run-1\"");
        assert_eq!(clip("a\u{1b}[31mred\r\n"), "\"a\\u{1b}[31mred\\r\\n\"");
        let long = "x".repeat(1_000_000);
        let echoed = clip(&long);
        assert!(echoed.len() < 100, "{echoed}");
        assert!(echoed.ends_with("… (1000000 bytes)"), "{echoed}");
    }
}
