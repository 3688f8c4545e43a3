//! Inverse reinforcement learning with resets (GUITAR, FILTER, MM): a reward player that
//! separates the expert's states from the learner's ([`reward`]) and an RL player that
//! answers it from a reset distribution ([`psdp`]).

pub mod psdp;
pub mod reward;
pub mod service;

use serde::{Deserialize, Serialize};

use crate::domain::IrlOptions;
use reward::{LinearReward, StepReport};

/// A version of a run's learned reward.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Discriminator {
    pub version: u32,
    /// The outer iteration whose learner rollouts it was fit against (0 for version 0).
    pub iteration: u32,
    pub reward: LinearReward,
    /// What the step that made it measured (none for version 0).
    pub report: Option<StepReport>,
    pub created_at_ms: i64,
}

impl Discriminator {
    /// Version 0: the zero reward over `dim` features.
    pub fn initial(dim: usize, options: &IrlOptions, created_at_ms: i64) -> Self {
        Discriminator {
            version: 0,
            iteration: 0,
            reward: LinearReward::new(
                dim,
                options.reward_update,
                options.bound,
                options.learning_rate,
            ),
            report: None,
            created_at_ms,
        }
    }

    /// r(s) = w · φ(s), φ(s) the observation.
    pub fn reward_of(&self, observation: &[f32]) -> f64 {
        self.reward
            .weights
            .iter()
            .zip(observation)
            .map(|(w, &x)| w * f64::from(x))
            .sum()
    }
}

/// The mean feature vector μ̂ = mean φ(s) of a set of observations of dimension `dim`.
pub fn mean_features<'a>(observations: impl Iterator<Item = &'a [f32]>, dim: usize) -> Vec<f64> {
    let mut sum = vec![0.0; dim];
    let mut n = 0usize;
    for o in observations {
        for (s, &x) in sum.iter_mut().zip(o) {
            *s += f64::from(x);
        }
        n += 1;
    }
    if n > 0 {
        sum.iter_mut().for_each(|s| *s /= n as f64);
    }
    sum
}
