//! What a run's policy versions and iterations are, without their weights: the facts the run
//! keeps in memory, the transports show and the trainer writes with each version.

use super::evaluation::Evaluation;

/// A version's facts without its weights.
#[derive(Debug, Clone)]
pub struct PolicyMeta {
    pub version: u32,
    pub created_at_ms: i64,
    pub trained_after_iteration: u32,
    pub beta: f32,
    pub dataset_size: u64,
    pub fit_seconds: f64,
    pub evaluation: Option<Evaluation>,
}

impl PolicyMeta {
    /// Version 1, π̂₁: fitted on nothing, created with its run.
    pub fn initial(beta: f32, created_at_ms: i64) -> Self {
        PolicyMeta {
            version: 1,
            created_at_ms,
            trained_after_iteration: 0,
            beta,
            dataset_size: 0,
            fit_seconds: 0.0,
            evaluation: None,
        }
    }
}

/// Steps, labels and episodes collected under one iteration's policy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IterationStats {
    pub iteration: u32,
    pub steps: u64,
    pub labeled_steps: u64,
    pub episodes: u64,
    /// Steps that belong in the aggregated dataset (labeled, or waiting for a label).
    pub aggregated: u64,
    /// Times control passed from the learner to the expert.
    pub takeovers: u64,
}
