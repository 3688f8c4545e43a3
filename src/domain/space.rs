//! Observation and action spaces, and the actions that live in them.
//!
//! These are plain values shared by the learners, the simulators and the wire layer. A value
//! that passed [`ActionSpace::check`] is inside the run's bounds; everything downstream may rely
//! on that.

use serde::{Deserialize, Serialize};

/// The set of actions a run's policy may emit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSpace {
    /// A vector of `low.len()` reals, dimension `k` inside `[low[k], high[k]]`.
    Continuous { low: Vec<f32>, high: Vec<f32> },
    /// One of `n` discrete actions, `0..n`.
    Discrete { n: u32 },
}

/// One action: a point of a continuous space or an index of a discrete one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    Continuous(Vec<f32>),
    Discrete(u32),
}

impl ActionSpace {
    /// Number of outputs a policy needs: the dimension for continuous spaces, the number of
    /// classes for discrete ones.
    pub fn outputs(&self) -> usize {
        match self {
            ActionSpace::Continuous { low, .. } => low.len(),
            ActionSpace::Discrete { n } => *n as usize,
        }
    }

    /// Checks that `action` belongs to this space: same kind, right dimension, finite values
    /// inside the bounds, or an index below `n`. The error says what is wrong in words.
    pub fn check(&self, action: &Action) -> Result<(), String> {
        match (self, action) {
            (ActionSpace::Continuous { low, high }, Action::Continuous(values)) => {
                if values.len() != low.len() {
                    return Err(format!(
                        "has {} values, the action space has {} dimensions",
                        values.len(),
                        low.len()
                    ));
                }
                for (k, &v) in values.iter().enumerate() {
                    if !v.is_finite() {
                        return Err(format!("value {k} is {v}, not a finite number"));
                    }
                    if v < low[k] || v > high[k] {
                        return Err(format!(
                            "value {k} is {v}, outside the bounds [{}, {}]",
                            low[k], high[k]
                        ));
                    }
                }
                Ok(())
            }
            (ActionSpace::Discrete { n }, Action::Discrete(index)) => {
                if *index >= *n {
                    Err(format!(
                        "index {index} is not below the {n} discrete actions"
                    ))
                } else {
                    Ok(())
                }
            }
            (ActionSpace::Continuous { .. }, Action::Discrete(_)) => {
                Err("is a discrete index but the action space is continuous".into())
            }
            (ActionSpace::Discrete { .. }, Action::Continuous(_)) => {
                Err("is a continuous vector but the action space is discrete".into())
            }
        }
    }

    /// Clips a continuous vector into the bounds (used on a learner's raw output).
    pub fn clip(&self, values: &mut [f32]) {
        if let ActionSpace::Continuous { low, high } = self {
            for (k, v) in values.iter_mut().enumerate() {
                *v = v.clamp(low[k], high[k]);
            }
        }
    }
}
