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
    /// Steps stored beyond the iteration's quota: kept, outside D, never labeled.
    pub surplus: u64,
    /// Under an episode quota: episodes begun, and ended (done, or set aside unfinished); the
    /// difference is the episodes under way.
    pub episodes_started: u64,
    pub episodes_ended: u64,
    /// Under an episode quota: the iteration has its whole episodes (and its labeled steps).
    pub closed: bool,
}

impl IterationStats {
    /// Episodes under way in the iteration (episode quotas only).
    pub fn episodes_open(&self) -> u64 {
        self.episodes_started.saturating_sub(self.episodes_ended)
    }

    /// Adds the counts of `delta`, a batch's or a group's.
    pub fn add(&mut self, delta: &IterationStats) {
        self.steps += delta.steps;
        self.labeled_steps += delta.labeled_steps;
        self.episodes += delta.episodes;
        self.aggregated += delta.aggregated;
        self.takeovers += delta.takeovers;
        self.surplus += delta.surplus;
        self.episodes_started += delta.episodes_started;
        self.episodes_ended += delta.episodes_ended;
        self.closed |= delta.closed;
    }

    /// Takes off the labeled and aggregated steps of `set_aside`: rows committed before that
    /// left D when their episode was set aside.
    pub fn remove(&mut self, set_aside: &IterationStats) {
        self.labeled_steps = self.labeled_steps.saturating_sub(set_aside.labeled_steps);
        self.aggregated = self.aggregated.saturating_sub(set_aside.aggregated);
    }
}
