//! Failures of a run's background work — a fit, an evaluation, a reward or RL player — as
//! clients read them: the newest one with its message, and how many came in a row. A failed
//! fit is retried with backoff; a run whose fits panic K times in a row is failed (see
//! [`RunStatus::Failed`](super::RunStatus::Failed)).

use serde::{Deserialize, Serialize};

/// The longest failure message kept, in characters; a longer one (a panic that printed a whole
/// matrix) is cut, and says so.
pub const FAILURE_MESSAGE_CHARS: usize = 1000;

/// Why an attempt failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureCause {
    /// The code panicked: a bug, which retrying rarely cures. K of them in a row fail the run.
    Panic,
    /// An error came back (the database locked, no expert dataset uploaded yet): retried with
    /// backoff for as long as it lasts.
    Error,
}

impl FailureCause {
    pub fn as_str(self) -> &'static str {
        match self {
            FailureCause::Panic => "panic",
            FailureCause::Error => "error",
        }
    }
}

/// One failed attempt at an iteration's fit.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Failure {
    /// The iteration whose fit failed.
    pub iteration: u32,
    pub cause: FailureCause,
    /// What the panic or the error said, at most [`FAILURE_MESSAGE_CHARS`] characters.
    pub message: String,
    pub at_ms: i64,
    /// When the next attempt starts; `None` when none will (the run failed, or the server is
    /// stopping).
    pub retry_at_ms: Option<i64>,
}

/// A run's failures since the server started.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Failures {
    /// Failed attempts, of either cause.
    pub total: u64,
    /// Failed attempts since the last published version (the retries so far).
    pub in_a_row: u32,
    /// Of those, the panics; the run fails when they reach the server's limit.
    pub panics_in_a_row: u32,
    /// The newest failure, kept after the run recovers.
    pub last: Option<Failure>,
}

impl Failures {
    /// Counts `failure` in.
    pub fn record(&mut self, failure: Failure) {
        self.total += 1;
        self.in_a_row = self.in_a_row.saturating_add(1);
        if failure.cause == FailureCause::Panic {
            self.panics_in_a_row = self.panics_in_a_row.saturating_add(1);
        }
        self.last = Some(failure);
    }

    /// A version was published: the failures in a row are over (the newest one stays on
    /// record, with no retry pending).
    pub fn recovered(&mut self) {
        self.in_a_row = 0;
        self.panics_in_a_row = 0;
        if let Some(last) = &mut self.last {
            last.retry_at_ms = None;
        }
    }
}

/// `message` cut to [`FAILURE_MESSAGE_CHARS`] characters, with its full length when cut.
pub fn clip_message(message: &str) -> String {
    let chars = message.chars().count();
    if chars <= FAILURE_MESSAGE_CHARS {
        return message.to_string();
    }
    let prefix: String = message.chars().take(FAILURE_MESSAGE_CHARS).collect();
    format!("{prefix}… (cut from {chars} characters)")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn failure(cause: FailureCause) -> Failure {
        Failure {
            iteration: 2,
            cause,
            message: "boom".into(),
            at_ms: 1,
            retry_at_ms: Some(1001),
        }
    }

    #[test]
    fn panics_count_towards_the_limit_and_errors_do_not() {
        let mut f = Failures::default();
        f.record(failure(FailureCause::Panic));
        f.record(failure(FailureCause::Error));
        f.record(failure(FailureCause::Panic));
        assert_eq!((f.total, f.in_a_row, f.panics_in_a_row), (3, 3, 2));
        f.recovered();
        assert_eq!((f.total, f.in_a_row, f.panics_in_a_row), (3, 0, 0));
        let last = f.last.expect("the newest failure stays on record");
        assert_eq!(last.retry_at_ms, None);
    }

    #[test]
    fn long_messages_are_cut_and_say_so() {
        assert_eq!(clip_message("short"), "short");
        let long = "é".repeat(FAILURE_MESSAGE_CHARS + 5);
        let clipped = clip_message(&long);
        assert!(clipped.starts_with(&"é".repeat(FAILURE_MESSAGE_CHARS)));
        assert!(clipped.ends_with(&format!(
            "(cut from {} characters)",
            FAILURE_MESSAGE_CHARS + 5
        )));
    }
}
