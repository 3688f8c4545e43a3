//! Behaviour cloning on uploaded transitions: the baselines BC(π_E) and BC(π_E + π_B) of the
//! GUITAR paper, and the clone that the BC roll-in substitute rolls in (`irl::resets`).
//!
//! The run's linear learner fits on the identity features; a run whose learner is a network
//! clones with the linear learner of its action space (ridge for continuous actions, logistic
//! regression for discrete ones), as the baselines are linear in the paper.

use crate::domain::{ActionSpace, FeatureMapSpec, LearnerSpec, RunSpec, Transition};
use crate::learn::linear::{fit_linear, Sample};
use crate::learn::model::Policy;
use crate::learn::FeatureMap;

/// The learner that clones for `spec`: its own when linear, else the linear learner of its
/// action space.
pub fn bc_learner(spec: &RunSpec) -> LearnerSpec {
    if spec.learner.is_neural() {
        match spec.action_space {
            ActionSpace::Continuous { .. } => LearnerSpec::default(),
            ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. } => {
                LearnerSpec::Logistic(Default::default())
            }
        }
    } else {
        spec.learner.clone()
    }
}

/// The features that clone: the observation itself.
pub fn bc_feature_map(spec: &RunSpec) -> anyhow::Result<FeatureMap> {
    Ok(FeatureMap::new(
        &FeatureMapSpec::Identity,
        spec.observation_dim as usize,
    )?)
}

/// Behaviour cloning with transition i counted `weights[i]` times, on transitions held in
/// memory (the roll-in's clone of a reset pool; the baselines read their datasets in pages
/// through the trainer's linear refit, with the same learner and features).
pub fn behaviour_cloning(
    spec: &RunSpec,
    transitions: &[Transition],
    weights: &[f64],
) -> anyhow::Result<Policy> {
    let learner = bc_learner(spec);
    let map = bc_feature_map(spec)?;
    let samples: Vec<Sample> = transitions
        .iter()
        .enumerate()
        .map(|(k, t)| Sample {
            id: k as i64 + 1,
            observation: t.observation.clone(),
            label: t.action.clone(),
        })
        .collect();
    let linear = fit_linear(&learner, &spec.action_space, &samples, weights, &map, None)?;
    Ok(Policy::linear(linear))
}
