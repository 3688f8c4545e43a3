//! Observation and action spaces, and the actions that live in them.
//!
//! These are plain values shared by the learners, the simulators and the wire layer. A value
//! that passed [`ActionSpace::check`] is inside the run's bounds; everything downstream may rely
//! on that.

use serde::{Deserialize, Serialize};

/// The set of actions a run's policy may emit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum ActionSpace {
    /// A vector of `low.len()` reals, dimension `k` inside `[low[k], high[k]]`.
    Continuous { low: Vec<f32>, high: Vec<f32> },
    /// One of `n` discrete actions, `0..n`.
    Discrete { n: u32 },
    /// gymnasium's `MultiDiscrete`: one index per component, component k in `0..nvec[k]`.
    MultiDiscrete { nvec: Vec<u32> },
}

/// One action: a point of a continuous space, an index of a discrete one, or one index per
/// component of a multi-discrete one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    Continuous(Vec<f32>),
    Discrete(u32),
    MultiDiscrete(Vec<u32>),
}

impl ActionSpace {
    /// Number of outputs a policy needs: the dimension for continuous spaces, the number of
    /// classes for discrete ones, and for multi-discrete ones Σ nvec (one score per action of
    /// each component, component after component).
    pub fn outputs(&self) -> usize {
        match self {
            ActionSpace::Continuous { low, .. } => low.len(),
            ActionSpace::Discrete { n } => *n as usize,
            ActionSpace::MultiDiscrete { nvec } => nvec.iter().map(|&n| n as usize).sum(),
        }
    }

    /// The softmax blocks of a categorical space's scores: `[n]` for a discrete space, `nvec`
    /// for a multi-discrete one (one block per component, in order); `None` for a continuous
    /// space.
    pub fn blocks(&self) -> Option<Vec<usize>> {
        match self {
            ActionSpace::Continuous { .. } => None,
            ActionSpace::Discrete { n } => Some(vec![*n as usize]),
            ActionSpace::MultiDiscrete { nvec } => Some(nvec.iter().map(|&n| n as usize).collect()),
        }
    }

    /// Whether actions are chosen among classes (discrete or multi-discrete).
    pub fn is_categorical(&self) -> bool {
        !matches!(self, ActionSpace::Continuous { .. })
    }

    /// The kind in words, for errors.
    pub fn kind(&self) -> &'static str {
        match self {
            ActionSpace::Continuous { .. } => "continuous",
            ActionSpace::Discrete { .. } => "discrete",
            ActionSpace::MultiDiscrete { .. } => "multi-discrete",
        }
    }

    /// Checks that `action` belongs to this space: same kind, right dimension, finite values
    /// inside the bounds, or an index below `n`. The error says what is wrong in words; its
    /// variant says which rule the action broke.
    pub fn check(&self, action: &Action) -> Result<(), ActionError> {
        match (self, action) {
            (ActionSpace::Continuous { low, high }, Action::Continuous(values)) => {
                if values.len() != low.len() {
                    return Err(ActionError::Dimensions {
                        found: values.len(),
                        expected: low.len(),
                    });
                }
                for (k, &v) in values.iter().enumerate() {
                    if !v.is_finite() {
                        return Err(ActionError::NotFinite { index: k, value: v });
                    }
                    if v < low[k] || v > high[k] {
                        return Err(ActionError::OutOfBounds {
                            index: k,
                            value: v,
                            low: low[k],
                            high: high[k],
                        });
                    }
                }
                Ok(())
            }
            (ActionSpace::Discrete { n }, Action::Discrete(index)) => {
                if *index >= *n {
                    Err(ActionError::IndexOutOfRange {
                        index: *index,
                        n: *n,
                    })
                } else {
                    Ok(())
                }
            }
            (ActionSpace::MultiDiscrete { nvec }, Action::MultiDiscrete(indices)) => {
                if indices.len() != nvec.len() {
                    return Err(ActionError::Components {
                        found: indices.len(),
                        expected: nvec.len(),
                    });
                }
                for (k, (&index, &n)) in indices.iter().zip(nvec).enumerate() {
                    if index >= n {
                        return Err(ActionError::ComponentOutOfRange {
                            component: k,
                            index,
                            n,
                        });
                    }
                }
                Ok(())
            }
            (space, action) => Err(ActionError::Kind {
                action: action.kind(),
                space: space.kind(),
            }),
        }
    }

    /// An action's indices as one index per categorical block: `[index]` for a discrete action,
    /// the indices of a multi-discrete one; `None` for a continuous action.
    pub fn block_indices(action: &Action) -> Option<Vec<u32>> {
        match action {
            Action::Continuous(_) => None,
            Action::Discrete(index) => Some(vec![*index]),
            Action::MultiDiscrete(indices) => Some(indices.clone()),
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

/// Why an action is not in a space ([`ActionSpace::check`]). Its text reads after the field
/// that holds the action (`executed_action: value 1 is 2.5, outside the bounds [-1, 1]`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ActionError {
    /// The action is of another kind than the space (a discrete index in a continuous space).
    #[error("is {action} but the action space is {space}")]
    Kind {
        action: &'static str,
        space: &'static str,
    },
    /// A continuous action with more or fewer values than the space's dimensions.
    #[error("has {found} values, the action space has {expected} dimensions")]
    Dimensions { found: usize, expected: usize },
    /// A continuous action's value `index` is NaN or infinite.
    #[error("value {index} is {value}, not a finite number")]
    NotFinite { index: usize, value: f32 },
    /// A continuous action's value `index` is outside `[low, high]`.
    #[error("value {index} is {value}, outside the bounds [{low}, {high}]")]
    OutOfBounds {
        index: usize,
        value: f32,
        low: f32,
        high: f32,
    },
    /// A discrete index not below the space's `n` actions.
    #[error("index {index} is not below the {n} discrete actions")]
    IndexOutOfRange { index: u32, n: u32 },
    /// A multi-discrete action with more or fewer indices than the space's components.
    #[error("has {found} indices, the action space has {expected} components")]
    Components { found: usize, expected: usize },
    /// A multi-discrete action's `component` is not below that component's `n` actions.
    #[error("component {component} is {index}, not below its {n} actions")]
    ComponentOutOfRange {
        component: usize,
        index: u32,
        n: u32,
    },
}

/// The message, for a caller that builds a [`FieldError`](super::FieldError) from it
/// (`FieldError::new("labels[3].action", err)`).
impl From<ActionError> for String {
    fn from(err: ActionError) -> String {
        err.to_string()
    }
}

impl Action {
    /// The kind in words, for errors.
    pub fn kind(&self) -> &'static str {
        match self {
            Action::Continuous(_) => "a continuous vector",
            Action::Discrete(_) => "a discrete index",
            Action::MultiDiscrete(_) => "a multi-discrete vector of indices",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multi_discrete_actions_are_checked_per_component() {
        let space = ActionSpace::MultiDiscrete {
            nvec: vec![3, 2, 4],
        };
        assert_eq!(space.outputs(), 9);
        assert_eq!(space.blocks(), Some(vec![3, 2, 4]));
        assert!(space.check(&Action::MultiDiscrete(vec![2, 1, 3])).is_ok());
        let err = space
            .check(&Action::MultiDiscrete(vec![2, 2, 0]))
            .expect_err("component 1 has 2 actions");
        assert_eq!(
            err,
            ActionError::ComponentOutOfRange {
                component: 1,
                index: 2,
                n: 2
            }
        );
        assert_eq!(err.to_string(), "component 1 is 2, not below its 2 actions");
        let err = space
            .check(&Action::MultiDiscrete(vec![0, 0]))
            .expect_err("one component short");
        assert_eq!(
            err.to_string(),
            "has 2 indices, the action space has 3 components"
        );
        let err = space
            .check(&Action::Discrete(1))
            .expect_err("a discrete index");
        assert!(matches!(err, ActionError::Kind { .. }), "{err}");
        assert!(err.to_string().contains("multi-discrete"), "{err}");
        assert!(ActionSpace::Discrete { n: 2 }
            .check(&Action::MultiDiscrete(vec![0]))
            .is_err());
        // serde: {"multi_discrete": {"nvec": [...]}} and {"multi_discrete": [...]}.
        let text = serde_json::to_string(&space).expect("serializable");
        assert_eq!(text, r#"{"multi_discrete":{"nvec":[3,2,4]}}"#);
        let action: Action = serde_json::from_str(r#"{"multi_discrete":[1,0,2]}"#).expect("json");
        assert_eq!(action, Action::MultiDiscrete(vec![1, 0, 2]));
    }
}
