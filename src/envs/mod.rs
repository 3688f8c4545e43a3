//! Built-in simulators that the service can run imitation learning against.
//!
//! Each simulator implements [`Env`]: it hands the learner an observation, takes an action,
//! advances one step, and can be asked what its built-in expert would do in the current state.
//! The expert may look at privileged state the learner never sees (the track's centre line,
//! cartpole's exact dynamics), which is exactly the DAgger setting: the expert labels whatever
//! states the learner visits. Everything is deterministic given the [`EnvSpec`] seed and the
//! episode seed, so runs can be replayed and compared.

pub mod cartpole;
pub mod chain;
pub mod maze;
pub mod reach;
pub mod tabular;
pub mod track;

use crate::domain::{Action, ActionSpace, Algorithm, EnvSpec, FieldError, RunSpec, SimulatorShape};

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
    /// Short name, the one [`make`] accepts.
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

/// Names [`make`] knows.
pub const KNOWN_ENVS: [&str; 6] = ["track", "cartpole", "maze", "maze-open", "chain", "reach"];

/// Why [`make`] cannot build the simulator a spec names; [`field`](EnvError::field) is the
/// run spec's field at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvError {
    /// A horizon of 0 steps: an episode must have a last step.
    #[error("horizon must be at least 1 step")]
    ZeroHorizon,
    /// An image observation asked of a simulator other than the track.
    #[error("only the track has an image observation, not {0:?}")]
    ImageNotOnTrack(String),
    /// The track's image side outside 16..=128 pixels.
    #[error("image side {0} is not in 16..=128 pixels")]
    ImageSide(u32),
    /// No built-in simulator has the name.
    #[error("unknown environment {0:?}; known environments: {known}", known = KNOWN_ENVS.join(", "))]
    Unknown(String),
}

impl EnvError {
    /// The run spec's field the error is about (`environment.name`, …).
    pub fn field(&self) -> &'static str {
        match self {
            EnvError::ZeroHorizon => "environment.horizon",
            EnvError::ImageNotOnTrack(_) | EnvError::ImageSide(_) => "environment.image",
            EnvError::Unknown(_) => "environment.name",
        }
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

/// Builds the simulator `spec` names; an unknown name is an error that lists the known ones,
/// and a horizon of 0 steps is an error too (an episode must have a last step).
pub fn make(spec: &EnvSpec) -> Result<Box<dyn Env>, EnvError> {
    if spec.horizon == Some(0) {
        return Err(EnvError::ZeroHorizon);
    }
    if let Some(side) = spec.image {
        if spec.name != "track" {
            return Err(EnvError::ImageNotOnTrack(spec.name.clone()));
        }
        if !(16..=128).contains(&side) {
            return Err(EnvError::ImageSide(side));
        }
        return Ok(Box::new(track::TrackEnv::with_image(
            spec.seed,
            spec.horizon,
            side as usize,
        )));
    }
    match spec.name.as_str() {
        "track" => Ok(Box::new(track::TrackEnv::new(spec.seed, spec.horizon))),
        "cartpole" => Ok(Box::new(cartpole::CartPole::new(spec.seed, spec.horizon))),
        "maze" => Ok(Box::new(maze::Maze::new(spec.seed, spec.horizon))),
        "maze-open" => Ok(Box::new(maze::Maze::open(spec.seed, spec.horizon))),
        "chain" => Ok(Box::new(chain::Chain::new(spec.horizon))),
        "reach" => Ok(Box::new(reach::Reach::new(spec.seed, spec.horizon))),
        other => Err(EnvError::Unknown(other.to_string())),
    }
}

/// The tabular built-in environment a spec names (the mazes, the chain) and its horizon.
pub fn tabular_model(spec: &EnvSpec) -> Option<(Box<dyn tabular::Tabular + Send>, u32)> {
    let model: Box<dyn tabular::Tabular + Send> = match spec.name.as_str() {
        "maze" => Box::new(maze::Maze::new(spec.seed, spec.horizon)),
        "maze-open" => Box::new(maze::Maze::open(spec.seed, spec.horizon)),
        "chain" => Box::new(chain::Chain::new(spec.horizon)),
        _ => return None,
    };
    let horizon = make(spec).ok()?.horizon();
    Some((model, horizon))
}

/// What the simulator `spec` names says about itself: its observations, actions and horizon.
pub fn shape(spec: &EnvSpec) -> Result<SimulatorShape, EnvError> {
    let env = make(spec)?;
    Ok(SimulatorShape {
        observation_dim: env.observation_dim(),
        action_space: env.action_space(),
        horizon: env.horizon(),
        action_names: env.action_names(),
    })
}

/// A spec with the defaults a first run wants for the built-in simulator `environment`
/// ([`RunSpec::for_simulator`]).
pub fn run_spec(environment: EnvSpec, algorithm: Algorithm) -> anyhow::Result<RunSpec> {
    let simulator = shape(&environment)?;
    Ok(RunSpec::for_simulator(environment, &simulator, algorithm))
}

/// Checks a run spec as a whole ([`RunSpec::validate`]) and, when it names a built-in
/// simulator, against that simulator ([`RunSpec::validate_simulator`]).
pub fn validate_spec(spec: &RunSpec) -> Result<(), FieldError> {
    spec.validate()?;
    if let Some(environment) = &spec.environment {
        let simulator =
            shape(environment).map_err(|e| FieldError::new(e.field(), e.to_string()))?;
        spec.validate_simulator(&simulator)?;
    }
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_rejects_unknown_names_and_lists_known_ones() {
        let spec = EnvSpec {
            name: "mountaincar".into(),
            seed: 0,
            horizon: None,
            image: None,
        };
        let err = make(&spec).err().expect("unknown name must fail");
        assert_eq!(err, EnvError::Unknown("mountaincar".into()));
        assert_eq!(err.field(), "environment.name");
        let text = err.to_string();
        assert!(text.contains("mountaincar"), "{text}");
        assert!(
            text.contains("track") && text.contains("cartpole"),
            "{text}"
        );
        let image = EnvSpec {
            name: "cartpole".into(),
            image: Some(32),
            ..spec
        };
        let err = make(&image).err().expect("no image but the track's");
        assert_eq!(err.field(), "environment.image");
    }

    #[test]
    fn make_builds_both_and_honours_horizon() {
        for name in KNOWN_ENVS {
            let spec = EnvSpec {
                name: name.into(),
                seed: 3,
                horizon: Some(17),
                image: None,
            };
            let env = make(&spec).expect("known name");
            assert_eq!(env.name(), name);
            assert_eq!(env.horizon(), 17);
        }
    }

    #[test]
    fn spec_defaults_seed_and_horizon() {
        let spec: EnvSpec = serde_json_like("track");
        assert_eq!(spec.seed, 0);
        assert_eq!(spec.horizon, None);
    }

    /// Builds a spec as serde would from `{"name": ...}` alone (no JSON crate in the deps).
    fn serde_json_like(name: &str) -> EnvSpec {
        use serde::de::value::{Error, MapDeserializer};
        use serde::Deserialize;
        let map = MapDeserializer::<_, Error>::new(std::iter::once(("name", name)));
        EnvSpec::deserialize(map).expect("name alone is a valid spec")
    }

    #[test]
    fn falls_per_lap_floors_laps() {
        let r = EpisodeReport {
            steps: 10,
            total_return: 0.0,
            falls: 1,
            laps: 0.0,
        };
        assert!((r.falls_per_lap() - 100.0).abs() < 1e-9);
        let r = EpisodeReport {
            falls: 2,
            laps: 1.0,
            ..r
        };
        assert!((r.falls_per_lap() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn an_expert_elsewhere_labels_a_restored_state_like_the_original() {
        for name in KNOWN_ENVS {
            let spec = EnvSpec {
                name: name.to_string(),
                seed: 3,
                horizon: None,
                image: None,
            };
            let mut original = make(&spec).expect("known");
            let mut elsewhere = make(&spec).expect("known");
            original.reset(5);
            for _ in 0..37 {
                let action = original.expert_action();
                original.step(&action);
            }
            elsewhere
                .restore(&original.simulator_state())
                .expect("a state of the right shape");
            match (original.expert_action(), elsewhere.expert_action()) {
                (Action::Continuous(a), Action::Continuous(b)) => {
                    for (x, y) in a.iter().zip(&b) {
                        assert!((x - y).abs() < 1e-3, "{name}: {a:?} vs {b:?}");
                    }
                }
                (a, b) => assert_eq!(a, b, "{name}"),
            }
            assert!(elsewhere.restore(&[1.0; 7]).is_err());
        }
    }
}
