//! The small deterministic environments whose exact dynamics are known (the mazes, the
//! chain), so that PSDP can solve them by dynamic programming, and the two worlds they are
//! walked in: the expert's and the learner's; their one-hot observations and index states.

use super::env::StateError;

/// Exact dynamics of a small deterministic environment, for dynamic programming.
pub trait Tabular {
    fn states(&self) -> usize;
    fn actions(&self) -> usize;
    /// The state after action `a` in state `s`.
    fn next(&self, s: usize, a: usize) -> usize;
    /// The reward of arriving in state `s`.
    fn reward(&self, s: usize) -> f64;
    /// The state an observation encodes, if it is one.
    fn state_of(&self, observation: &[f32]) -> Option<usize>;
    fn observation_of(&self, s: usize) -> Vec<f32>;
    fn start(&self) -> usize;
}

/// Who is walking the maze: the expert's world has the door open.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum World {
    Expert,
    Learner,
    /// The realizable variant for the finite-expert-data setting (`maze-open`): the door is
    /// open for everyone and episodes start in a random free cell, so a few demonstrations
    /// cover only part of the states the expert would visit.
    Open,
}

/// The one-hot observation of state `s` among `n` (the tabular environments' observation).
pub(crate) fn one_hot(s: usize, n: usize) -> Vec<f32> {
    let mut o = vec![0.0; n];
    o[s.min(n - 1)] = 1.0;
    o
}

/// The state a one-hot observation of length `n` encodes; `None` for anything else.
pub(crate) fn one_hot_index(observation: &[f32], n: usize) -> Option<usize> {
    if observation.len() != n {
        return None;
    }
    let mut hot = (0..n).filter(|&k| observation[k] > 0.5);
    match (hot.next(), hot.next()) {
        (Some(s), None) => Some(s),
        _ => None,
    }
}

/// A tabular simulator state: one whole index below `n`.
pub(crate) fn index_state(state: &[f32], n: usize, env: &'static str) -> Result<usize, StateError> {
    match state {
        [s] if s.is_finite() && *s >= 0.0 && (*s as usize) < n && s.fract() == 0.0 => {
            Ok(*s as usize)
        }
        _ => Err(StateError::NotAnIndex { env, n }),
    }
}
