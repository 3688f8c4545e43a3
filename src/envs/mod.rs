//! Built-in simulators that the service can run imitation learning against.
//!
//! Each simulator implements [`Env`]: it hands the learner an observation, takes an action,
//! advances one step, and can be asked what its built-in expert would do in the current state.
//! The expert may look at privileged state the learner never sees (the track's centre line,
//! cartpole's exact dynamics), which is exactly the DAgger setting: the expert labels whatever
//! states the learner visits. Everything is deterministic given the [`EnvSpec`] seed and the
//! episode seed, so runs can be replayed and compared.
//!
//! The interface and what the simulators share (their step, their report, the checks of a
//! restored state, the seed mixing) are in `env.rs`, the tabular ones' exact dynamics and
//! observations in [`tabular`]; this file builds a simulator from its spec and checks run
//! specs against it.

pub mod cartpole;
pub mod chain;
mod env;
pub mod maze;
pub mod reach;
pub mod tabular;
pub mod track;

pub(crate) use env::{finite_state, mix_seed};
pub use env::{Env, EpisodeReport, StateError, Transition, LAPS_FLOOR};
pub(crate) use tabular::{index_state, one_hot, one_hot_index};

use crate::domain::{Algorithm, EnvSpec, FieldError, RunSpec, SimulatorShape};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::Action;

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
