//! The labeling queue as people and dashboards see it: one entry per expert-labeling request,
//! and the counts of a run's queue. The HTTP API serves these as its JSON.

use serde::Serialize;

/// A labeling request as listings show it.
#[derive(Debug, Clone, Serialize)]
pub struct QueueEntry {
    pub request_id: i64,
    pub iteration: u32,
    pub created_at_ms: i64,
    pub uncertainty: Option<f64>,
    /// pending, leased, labeled or skipped (an expired lease shows as pending).
    pub state: String,
    pub leased_by: Option<String>,
    pub lease_expires_at_ms: Option<i64>,
}

/// Counts of a run's queue.
#[derive(Debug, Clone, Default, Serialize)]
pub struct QueueStats {
    pub pending: u64,
    pub leased: u64,
    pub labeled: u64,
    pub skipped: u64,
    /// Age of the oldest request still waiting (pending or leased), in milliseconds.
    pub oldest_waiting_age_ms: Option<i64>,
    /// Labels given over the API, by labeler.
    pub labels_by_labeler: Vec<(String, u64)>,
    /// Labels given in the last hour, by labeler: each person's labels per hour now.
    pub labels_last_hour_by_labeler: Vec<(String, u64)>,
}
