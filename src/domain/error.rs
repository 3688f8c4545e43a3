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
    /// What the request would create exists already, in another form.
    #[error("{0}")]
    AlreadyExists(String),
    #[error("the server is shutting down")]
    Unavailable,
    #[error("a valid bearer token is required (authorization: Bearer <token>)")]
    Unauthenticated,
    #[error("{0}")]
    PermissionDenied(String),
    #[error("internal error: {0}")]
    Internal(#[from] anyhow::Error),
}

/// Checks a name that is stored and logged: not blank, at most `max_chars` characters, and no
/// control character (NUL, escape sequences, CR/LF), so a name cannot forge log lines or hide
/// itself from a terminal.
pub fn check_name(field: &str, value: &str, max_chars: usize) -> Result<(), FieldError> {
    if value.trim().is_empty() || value.chars().count() > max_chars {
        return Err(FieldError::new(
            field,
            format!(
                "must be 1 to {max_chars} printable characters, not blank (got {} bytes)",
                value.len()
            ),
        ));
    }
    if let Some(c) = value.chars().find(|c| c.is_control()) {
        return Err(FieldError::new(
            field,
            format!("holds the control character {c:?}; names must be printable"),
        ));
    }
    Ok(())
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
        assert!(check_name("name", "track-dagger 1", 200).is_ok());
        for bad in ["", "  ", "a\u{0}b", "\u{1b}[31mred", "two\r\nlines"] {
            let err = check_name("name", bad, 200).expect_err(bad);
            assert_eq!(err.field, "name");
        }
        assert!(
            check_name("name", &"é".repeat(200), 200).is_ok(),
            "characters, not bytes"
        );
        assert!(check_name("name", &"x".repeat(201), 200).is_err());
        let long = "x".repeat(1_000_000);
        let echoed = clip(&long);
        assert!(echoed.len() < 100, "{echoed}");
        assert!(echoed.ends_with("… (1000000 bytes)"), "{echoed}");
    }
}
