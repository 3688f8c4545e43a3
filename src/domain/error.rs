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
    /// The database cannot be reached for now; nothing was done, and the call may be retried.
    #[error("the database is unreachable for now ({0}); nothing was done: retry later")]
    DatabaseUnavailable(String),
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

/// A parser's message about a client's value (serde's repeat a wrong string or an unknown
/// variant whole, between `"` or `` ` ``), with each quoted value past [`ECHO_CHARS`]
/// characters cut to a prefix with its length, and every control character escaped.
pub fn clip_quoted(message: &str) -> String {
    fn push_escaped(out: &mut String, c: char) {
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    let mut out = String::new();
    let mut chars = message.chars();
    while let Some(c) = chars.next() {
        push_escaped(&mut out, c);
        if c != '"' && c != '`' {
            continue;
        }
        // The quoted value up to its closing quote; in a "…" value a backslash escapes the
        // character after it.
        let (mut value, mut closed) = (String::new(), false);
        while let Some(d) = chars.next() {
            if d == c {
                closed = true;
                break;
            }
            value.push(d);
            if d == '\\' && c == '"' {
                value.extend(chars.next());
            }
        }
        for d in value.chars().take(ECHO_CHARS) {
            push_escaped(&mut out, d);
        }
        if value.chars().count() > ECHO_CHARS {
            out.push_str(&format!("… ({} bytes)", value.len()));
        }
        if closed {
            out.push(c);
        }
    }
    out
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

    #[test]
    fn a_parser_message_repeats_a_short_prefix_of_each_quoted_value() {
        let short = "unknown variant `dagger2`, expected `bc` or `dagger` at line 1 column 9";
        assert_eq!(clip_quoted(short), short);
        let long = format!(
            "invalid type: string \"{}\", expected u32 at line 1 column 9",
            "x".repeat(100_000)
        );
        let clipped = clip_quoted(&long);
        assert!(clipped.len() < 200, "{clipped}");
        assert!(
            clipped.starts_with(&format!(
                "invalid type: string \"{}… (100000 bytes)\"",
                "x".repeat(64)
            )),
            "{clipped}"
        );
        assert!(
            clipped.ends_with(", expected u32 at line 1 column 9"),
            "{clipped}"
        );
        let escaped = clip_quoted("unknown variant `a\u{1b}[31m\r\nb`, expected `c`");
        assert_eq!(
            escaped,
            "unknown variant `a\\u{1b}[31m\\r\\nb`, expected `c`"
        );
        // An unclosed quote is cut all the same.
        assert!(clip_quoted(&format!("`{}", "y".repeat(1000))).len() < 100);
    }
}
