//! The simulators' interface: the [`Env`] trait the imitation-learning loop drives, what a
//! step returns, the per-episode report, the errors of a state restored from elsewhere, and
//! the checks and seed mixing the simulators share.

use crate::domain::{Action, ActionSpace};

/// What one step returns.
pub struct Transition {
    /// The learner's observation after the step (`observation_dim()` finite entries).
    pub observation: Vec<f32>,
    /// The reward earned by this step.
    pub reward: f32,
    /// True on the episode's last step (horizon reached or terminal state).
    pub done: bool,
}

/// Per-episode measures, reported so far in the current episode.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeReport {
    /// Steps taken since the last reset.
    pub steps: u32,
    /// Sum of the rewards since the last reset.
    pub total_return: f64,
    /// times the car left the track (0 for cartpole)
    pub falls: u32,
    /// laps driven as a fraction (progress along the centre line / track length; 0 for cartpole)
    pub laps: f64,
}

/// Smallest lap count [`EpisodeReport::falls_per_lap`] divides by: a hundredth of a lap.
pub const LAPS_FLOOR: f64 = 0.01;

impl EpisodeReport {
    /// Falls per lap driven: `falls / max(laps, LAPS_FLOOR)`.
    ///
    /// The floor keeps the ratio finite and makes a car that crashes without getting anywhere
    /// (falls over and over at the same bend, or drives backwards) score badly: one fall in less
    /// than a hundredth of a lap counts as 100 falls per lap. A car that neither moves nor falls
    /// scores 0, so read this together with [`EpisodeReport::laps`]. Cartpole always reports 0.
    pub fn falls_per_lap(&self) -> f64 {
        f64::from(self.falls) / self.laps.max(LAPS_FLOOR)
    }
}

/// A simulator with a built-in expert, as the imitation-learning loop sees it.
pub trait Env: Send {
    /// Short name, the one [`make`](super::make) accepts.
    fn name(&self) -> &'static str;
    /// Number of entries in every observation.
    fn observation_dim(&self) -> usize;
    /// The actions [`Env::step`] accepts.
    fn action_space(&self) -> ActionSpace;
    /// Steps per episode (episodes end at the horizon, or earlier on a terminal state).
    fn horizon(&self) -> u32;
    /// Starts an episode; `episode_seed` perturbs the start state. Returns the learner's observation.
    fn reset(&mut self, episode_seed: u64) -> Vec<f32>;
    /// Applies an action (already inside the action space) and advances one step. `done` is true on the last step.
    fn step(&mut self, action: &Action) -> Transition;
    /// The expert's action in the current state; may use privileged state the learner doesn't see.
    fn expert_action(&self) -> Action;
    /// Whether the expert would judge the current state unsafe and take over (rule on privileged state; used later by HG-DAgger).
    fn expert_would_intervene(&self) -> bool;
    /// The simulator's full, privileged state: what an expert outside the worker (a webhook
    /// service, a person looking at a drawing) needs to label a step.
    fn simulator_state(&self) -> Vec<f32>;
    /// Puts the simulator into a state read from [`simulator_state`](Env::simulator_state),
    /// so that [`expert_action`](Env::expert_action) labels it. Errors on a malformed state.
    fn restore(&mut self, state: &[f32]) -> Result<(), StateError>;
    /// What a drawing of the world needs besides the simulator state (for the track: its
    /// edges and the car's sensor rays); `None` when the simulator has nothing to draw.
    fn scene(&self) -> Option<serde_json::Value> {
        None
    }
    /// Measures of the current episode so far.
    fn report(&self) -> EpisodeReport;
    /// The actions' names as a person labeling reads them (see `RunSpec::action_names`);
    /// empty when there are none better than the indices.
    fn action_names(&self) -> Vec<String> {
        Vec::new()
    }
    /// A picture of the current state for the people who label it: `(width, height, RGB
    /// bytes row-major)`; `None` when the simulator draws nothing.
    fn render(&self) -> Option<(u32, u32, Vec<u8>)> {
        None
    }
}

/// A simulator state [`Env::restore`] cannot take. `env` is the simulator's name and `layout`
/// its state's values in order (`x, y, heading, speed`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    /// Not as many values as the simulator's state has.
    #[error("a {env} state has {expected} values ({layout}), not {found}")]
    Length {
        env: &'static str,
        layout: &'static str,
        expected: usize,
        found: usize,
    },
    /// A value is NaN or infinite.
    #[error("a {env} state's values ({layout}) must be finite")]
    NotFinite {
        env: &'static str,
        layout: &'static str,
    },
    /// A value outside the range the simulator's state lives in.
    #[error("a {env} state's values ({layout}) are each in [{low}, {high}]")]
    OutOfRange {
        env: &'static str,
        layout: &'static str,
        low: f32,
        high: f32,
    },
    /// A tabular simulator's state is not one whole index below its `n` states.
    #[error("a {env} state is one index below {n}")]
    NotAnIndex { env: &'static str, n: usize },
}

/// A continuous simulator state of `layout`'s `expected` finite values, checked.
pub(crate) fn finite_state(
    state: &[f32],
    env: &'static str,
    layout: &'static str,
    expected: usize,
) -> Result<(), StateError> {
    if state.len() != expected {
        return Err(StateError::Length {
            env,
            layout,
            expected,
            found: state.len(),
        });
    }
    if !state.iter().all(|v| v.is_finite()) {
        return Err(StateError::NotFinite { env, layout });
    }
    Ok(())
}

/// Mixes the simulator seed and an episode seed into one well-spread 64-bit seed.
///
/// SplitMix64 finaliser on `seed ⊕ (episode · 0x9E3779B97F4A7C15)`, so that neighbouring
/// episode seeds give unrelated start states.
pub(crate) fn mix_seed(seed: u64, episode_seed: u64) -> u64 {
    let mut z = seed ^ episode_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
