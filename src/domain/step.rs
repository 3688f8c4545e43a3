//! One step of a rollout, as a worker reports it, checked against its run.

use super::error::FieldError;
use super::frame::Frame;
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
    /// The observation came as uint8 pixels (`observation_bytes`): every value is b / 255
    /// ([`observation_from_bytes`]), and the step is stored as bytes.
    pub observation_bytes: bool,
    /// A picture of the state for the people who label it (checked by [`Frame::parse`]);
    /// stored beside the label requests, not in the step's row.
    pub frame: Option<Frame>,
}

/// What a uint8 observation value means: b / 255, so pixels read in [0, 1] as the CNN expects.
/// Learners, `Act` and the stored rows all read bytes through this one function (and the
/// Python client's local inference computes the same float32 division).
pub fn observation_from_bytes(bytes: &[u8]) -> Vec<f32> {
    bytes.iter().map(|&b| f32::from(b) / 255.0).collect()
}

/// The bytes of an observation read by [`observation_from_bytes`]: round(v · 255), which
/// gives back each byte exactly.
pub fn observation_to_bytes(values: &[f32]) -> Vec<u8> {
    values
        .iter()
        .map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
        .collect()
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
            let (field, unit) = if self.observation_bytes {
                ("observation_bytes", "bytes")
            } else {
                ("observation", "values")
            };
            return Err(FieldError::new(
                field,
                format!(
                    "has {} {unit}, the run's observation_dim is {}{}",
                    self.observation.len(),
                    spec.observation_dim,
                    spec.image_hint()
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
        if self.frame.is_some() && !spec.labeling.labels_arrive_later() {
            return Err(FieldError::new(
                "frame",
                "this run's workers label every step; frames are for runs labeled through the queue (labeling.expert human or webhook)",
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

/// A digest of a batch's steps: what a resend of an already committed sequence is compared
/// against, so a worker that reuses a sequence number for different steps is told so instead
/// of getting a duplicate's ack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchDigest(pub [u8; 16]);

impl BatchDigest {
    /// SHA-256 over every field of every step, in order, little-endian, truncated to 128 bits.
    /// Stable across versions and platforms: it is stored with the batch.
    pub fn of(steps: &[Step]) -> Self {
        use sha2::{Digest, Sha256};
        // The bytes of a step are gathered first and hashed in one update a step: the same
        // stream as one update a field, without the per-call cost.
        let mut bytes: Vec<u8> = Vec::with_capacity(256);
        let mut hash = Sha256::new();
        hash.update((steps.len() as u64).to_le_bytes());
        for step in steps {
            bytes.clear();
            bytes.extend_from_slice(&step.episode.to_le_bytes());
            bytes.extend_from_slice(&step.t.to_le_bytes());
            floats(&mut bytes, &step.observation);
            action(&mut bytes, Some(&step.executed_action));
            action(&mut bytes, step.learner_action.as_ref());
            action(&mut bytes, step.expert_label.as_ref());
            bytes.extend_from_slice(&step.reward.to_le_bytes());
            bytes.extend_from_slice(&step.policy_version.to_le_bytes());
            bytes.extend_from_slice(&step.beta.to_le_bytes());
            bytes.extend_from_slice(&[
                u8::from(step.done),
                u8::from(step.expert_executed),
                u8::from(step.aggregate),
                u8::from(step.takeover),
            ]);
            floats(&mut bytes, &step.simulator_state);
            hash.update(&bytes);
        }
        let full = hash.finalize();
        let mut digest = [0u8; 16];
        digest.copy_from_slice(&full[..16]);
        return Self(digest);

        fn floats(bytes: &mut Vec<u8>, values: &[f32]) {
            bytes.extend_from_slice(&(values.len() as u64).to_le_bytes());
            for v in values {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        fn action(bytes: &mut Vec<u8>, action: Option<&Action>) {
            match action {
                None => bytes.push(0),
                Some(Action::Discrete(a)) => {
                    bytes.push(1);
                    bytes.extend_from_slice(&a.to_le_bytes());
                }
                Some(Action::Continuous(values)) => {
                    bytes.push(2);
                    floats(bytes, values);
                }
                Some(Action::MultiDiscrete(indices)) => {
                    bytes.push(3);
                    bytes.extend_from_slice(&(indices.len() as u64).to_le_bytes());
                    for index in indices {
                        bytes.extend_from_slice(&index.to_le_bytes());
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(t: u32) -> Step {
        Step {
            episode: 1,
            t,
            observation: vec![0.5, -1.0],
            executed_action: Action::Discrete(1),
            learner_action: Some(Action::Discrete(0)),
            expert_label: Some(Action::Discrete(1)),
            reward: 0.0,
            done: false,
            policy_version: 1,
            beta: 1.0,
            expert_executed: true,
            simulator_state: Vec::new(),
            aggregate: true,
            takeover: false,
            observation_bytes: false,
            frame: None,
        }
    }

    /// Digests are stored with their batches, so the bytes they hash never change: a resend
    /// after an upgrade must still match the digest of its first send.
    #[test]
    fn a_batch_digest_is_the_same_in_every_version() {
        let mut batch = vec![step(0), step(1), step(2)];
        batch[1].executed_action = Action::Continuous(vec![0.25, -2.0]);
        batch[1].learner_action = None;
        batch[2].simulator_state = vec![3.0, 4.5];
        batch[2].done = true;
        assert_eq!(
            hex::encode(BatchDigest::of(&batch).0),
            "cba4e6d3c71d6321e4134e0e479315a9"
        );
    }

    #[test]
    fn a_batch_digest_changes_with_any_field_of_any_step() {
        let batch = vec![step(0), step(1)];
        let digest = BatchDigest::of(&batch);
        assert_eq!(digest, BatchDigest::of(&batch.clone()), "deterministic");
        type Change = fn(&mut Step);
        let changes: [Change; 10] = [
            |s| s.t += 1,
            |s| s.observation[1] = -0.0,
            |s| s.executed_action = Action::Continuous(vec![1.0]),
            |s| s.learner_action = None,
            |s| s.expert_label = Some(Action::Discrete(2)),
            |s| s.reward = 1.0,
            |s| s.done = true,
            |s| s.beta = 0.5,
            |s| s.aggregate = false,
            |s| s.simulator_state = vec![0.0],
        ];
        for change in changes {
            let mut changed = batch.clone();
            change(&mut changed[1]);
            assert_ne!(BatchDigest::of(&changed), digest);
        }
        assert_ne!(BatchDigest::of(&batch[..1]), digest);
    }
}
