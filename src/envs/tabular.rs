//! The small deterministic environments whose exact dynamics are known (the mazes, the
//! chain), so that PSDP can solve them by dynamic programming, and the two worlds they are
//! walked in: the expert's and the learner's.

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
