//! Where a run's expert labels come from, and how its labeling queue hands out requests.

use serde::{Deserialize, Serialize};

use super::error::FieldError;

/// Who labels a run's steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ExpertKind {
    /// The workers' own expert labels every step as it is streamed.
    #[default]
    Worker,
    /// People label over HTTP: steps arrive unlabeled and wait in the queue.
    Human,
}

/// In which order the queue offers its requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum QueueOrder {
    /// The oldest request first.
    #[default]
    OldestFirst,
    /// The states where the learner is least sure first (1 − the margin between its two
    /// likeliest actions, for discrete learners); requests without a score come last, oldest
    /// first.
    MostUncertainFirst,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Labeling {
    #[serde(default)]
    pub expert: ExpertKind,
    #[serde(default)]
    pub order: QueueOrder,
    /// Fit on what is labeled once this many seconds have passed since the iteration began
    /// (and at least one of its steps is labeled), instead of waiting for the whole quota.
    #[serde(default)]
    pub fit_deadline_seconds: Option<u32>,
}

impl Labeling {
    /// The time (ms) after which iteration data is fit on whatever is labeled, given when the
    /// iteration began.
    pub fn deadline_ms(&self, iteration_started_ms: i64) -> Option<i64> {
        self.fit_deadline_seconds
            .map(|s| iteration_started_ms + i64::from(s) * 1000)
    }
}

/// The longest lease a labeler may take, and the default.
pub const MAX_LEASE_SECONDS: u32 = 24 * 3600;
pub const DEFAULT_LEASE_SECONDS: u32 = 300;
/// The most requests one lease may hold, and the default.
pub const MAX_LEASE_REQUESTS: u32 = 1000;
pub const DEFAULT_LEASE_REQUESTS: u32 = 10;

/// A labeler's name: 1 to 100 printable characters.
pub fn check_labeler(labeler: &str) -> Result<(), FieldError> {
    if labeler.trim().is_empty() || labeler.len() > 100 || labeler.chars().any(char::is_control) {
        return Err(FieldError::new(
            "labeler",
            "must be 1 to 100 printable characters",
        ));
    }
    Ok(())
}
