//! One step of a rollout, as a worker reports it, checked against its run.

use super::error::FieldError;
use super::run::RunSpec;
use super::space::Action;

/// A step of a rollout of the β-mixture. `expert_label` is π*(s), the expert's action in the
/// visited state, which DAgger aggregates; a step without one waits for a label.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub episode: u64,
    pub t: u32,
    pub observation: Vec<f32>,
    pub executed_action: Action,
    pub learner_action: Option<Action>,
    pub expert_label: Option<Action>,
    pub reward: f32,
    pub done: bool,
    pub policy_version: u32,
    pub beta: f32,
    pub expert_executed: bool,
    /// The simulator's privileged state, for experts outside the worker (may be empty).
    pub simulator_state: Vec<f32>,
    /// Whether the step belongs in the aggregated dataset D. A step outside it carries no
    /// label and never enters the labeling queue.
    pub aggregate: bool,
    /// Control passed from the learner to the expert at this step.
    pub takeover: bool,
}

/// The most values a step's simulator state may hold.
pub const MAX_SIMULATOR_STATE: usize = 1024;

impl Step {
    /// Checks the step against the run: the observation's dimension and finiteness, every
    /// action inside the action space, a finite reward, β a probability, and a policy version
    /// that exists (`1..=current_version`). Errors name the field without the `steps[i]`
    /// prefix, which the caller adds.
    pub fn validate(&self, spec: &RunSpec, current_version: u32) -> Result<(), FieldError> {
        if self.episode > i64::MAX as u64 {
            return Err(FieldError::new(
                "episode",
                format!(
                    "{} is above the largest episode number {}",
                    self.episode,
                    i64::MAX
                ),
            ));
        }
        if self.observation.len() != spec.observation_dim as usize {
            return Err(FieldError::new(
                "observation",
                format!(
                    "has {} values, the run's observation_dim is {}",
                    self.observation.len(),
                    spec.observation_dim
                ),
            ));
        }
        if let Some(k) = self.observation.iter().position(|v| !v.is_finite()) {
            return Err(FieldError::new(
                format!("observation[{k}]"),
                format!("is {}, not a finite number", self.observation[k]),
            ));
        }
        self.validate_actions(spec)?;
        if self.simulator_state.len() > MAX_SIMULATOR_STATE {
            return Err(FieldError::new(
                "simulator_state",
                format!(
                    "has {} values, more than {MAX_SIMULATOR_STATE}",
                    self.simulator_state.len()
                ),
            ));
        }
        if let Some(k) = self.simulator_state.iter().position(|v| !v.is_finite()) {
            return Err(FieldError::new(
                format!("simulator_state[{k}]"),
                "is not a finite number",
            ));
        }
        if !self.reward.is_finite() {
            return Err(FieldError::new(
                "reward",
                format!("is {}, not a finite number", self.reward),
            ));
        }
        if !(0.0..=1.0).contains(&self.beta) {
            return Err(FieldError::new(
                "beta",
                format!("{} is not a probability in [0, 1]", self.beta),
            ));
        }
        if self.policy_version == 0 || self.policy_version > current_version {
            return Err(FieldError::new(
                "policy_version",
                format!(
                    "{} is not a published version (1..={current_version})",
                    self.policy_version
                ),
            ));
        }
        Ok(())
    }

    /// The executed action, the learner's proposal and the expert label fit the action
    /// space; only a step in the dataset carries a label.
    fn validate_actions(&self, spec: &RunSpec) -> Result<(), FieldError> {
        spec.action_space
            .check(&self.executed_action)
            .map_err(|m| FieldError::new("executed_action", m))?;
        if let Some(action) = &self.learner_action {
            spec.action_space
                .check(action)
                .map_err(|m| FieldError::new("learner_action", m))?;
        }
        if let Some(action) = &self.expert_label {
            if !self.aggregate {
                return Err(FieldError::new(
                    "expert_label",
                    "is set on a step with aggregate = false; a step outside the dataset carries no label",
                ));
            }
            spec.action_space
                .check(action)
                .map_err(|m| FieldError::new("expert_label", m))?;
        }
        Ok(())
    }
}

/// Checks that (episode, t) moves forward through a batch, starting after `last`, the last
/// step the session committed: a later episode, or the same episode at a later t.
pub fn check_order(steps: &[Step], mut last: Option<(u64, u32)>) -> Result<(), FieldError> {
    for (i, step) in steps.iter().enumerate() {
        if let Some((episode, t)) = last {
            if step.episode < episode {
                return Err(FieldError::new(
                    format!("steps[{i}].episode"),
                    format!(
                        "goes backwards: episode {} after episode {episode}",
                        step.episode
                    ),
                ));
            }
            if step.episode == episode && step.t <= t {
                return Err(FieldError::new(
                    format!("steps[{i}].t"),
                    format!(
                        "goes backwards: t = {} after t = {t} in episode {episode}",
                        step.t
                    ),
                ));
            }
        }
        last = Some((step.episode, step.t));
    }
    Ok(())
}
