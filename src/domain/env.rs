//! Which built-in simulator a run names, and what a simulator says about itself: the facts
//! a run spec is checked against. The simulators are in `envs`.

use serde::{Deserialize, Serialize};

use super::space::ActionSpace;

/// Which simulator to build, as a run's configuration names it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSpec {
    /// `"track"`, `"cartpole"` or `"maze"`.
    pub name: String,
    /// Seeds what the simulator generates once (the track's shape); episode seeds perturb starts.
    #[serde(default)]
    pub seed: u64,
    /// Overrides the simulator's default horizon when set.
    #[serde(default)]
    pub horizon: Option<u32>,
    /// `track` only: observe a `side` × `side` egocentric image of the road and the speed
    /// instead of the range rays (for the CNN learner).
    #[serde(default)]
    pub image: Option<u32>,
}

/// What a simulator tells about itself, all that checking a run spec against it needs.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatorShape {
    /// Entries in every observation.
    pub observation_dim: usize,
    pub action_space: ActionSpace,
    /// Steps per episode.
    pub horizon: u32,
    /// The actions' names for the labeling page (empty when the simulator gives none).
    pub action_names: Vec<String>,
}
