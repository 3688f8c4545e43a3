//! Inverse reinforcement learning with resets (GUITAR, FILTER, MM), the maths only: a reward
//! player that separates the expert's states from the learner's ([`reward`], [`discriminator`])
//! and an RL player that answers it from a reset distribution ([`resets`]): exact PSDP on
//! tabular simulators ([`psdp`]), Monte-Carlo PSDP ([`psdp_mc`]) or PPO ([`ppo`]) elsewhere.
//! The service keeps the versions and serves them (`service::rewards`); the trainer takes the
//! steps (`trainer::irl`).

pub mod discriminator;
pub mod ppo;
pub mod psdp;
pub mod psdp_mc;
pub mod resets;
pub mod reward;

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
    /// The MLP reward class's network (the linear `reward` is then unused).
    #[serde(default)]
    pub mlp: Option<discriminator::MlpDiscriminator>,
    /// What the step that made it measured (none for version 0).
    pub report: Option<StepReport>,
    /// The MLP's last mean gradient penalty.
    #[serde(default)]
    pub penalty: Option<f64>,
    pub created_at_ms: i64,
}

/// What a stored version's `state` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StoredState {
    pub reward: LinearReward,
    #[serde(default)]
    pub mlp: Option<discriminator::MlpDiscriminator>,
    #[serde(default)]
    pub penalty: Option<f64>,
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
            mlp: (options.reward_class == crate::domain::RewardClass::Mlp).then(|| {
                // (RunSpec::validate bounds dim × hidden for the inverse-RL algorithms.)
                discriminator::MlpDiscriminator::new(
                    dim,
                    discriminator::MlpDiscriminatorConfig {
                        hidden: options.mlp_hidden as usize,
                        ..Default::default()
                    },
                    0x5EED,
                )
            }),
            report: None,
            penalty: None,
            created_at_ms,
        }
    }

    /// r(s) = w · φ(s), φ(s) the observation; for the MLP class r(s) = −f(s), relative to
    /// version 0's zero (an untrained network pays nothing).
    pub fn reward_of(&self, observation: &[f32]) -> f64 {
        if self.version == 0 {
            return 0.0;
        }
        match &self.mlp {
            Some(net) => net.value(observation).map_or(0.0, |f| -f64::from(f)),
            None => self
                .reward
                .weights
                .iter()
                .zip(observation)
                .map(|(w, &x)| w * f64::from(x))
                .sum(),
        }
    }
}

/// The mean feature vector μ̂ = mean φ(s) of a set of observations of dimension `dim`.
pub fn mean_features<'a>(observations: impl Iterator<Item = &'a [f32]>, dim: usize) -> Vec<f64> {
    let mut sum = FeatureSum::new(dim);
    observations.for_each(|o| sum.add(o));
    sum.mean()
}

/// The running sum behind [`mean_features`], for observations read a page at a time: the
/// mean of a stream is exact (the same sums in the same order) whatever its length, in `dim`
/// numbers of memory.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureSum {
    sum: Vec<f64>,
    n: u64,
}

impl FeatureSum {
    pub fn new(dim: usize) -> Self {
        FeatureSum {
            sum: vec![0.0; dim],
            n: 0,
        }
    }

    pub fn add(&mut self, observation: &[f32]) {
        for (s, &x) in self.sum.iter_mut().zip(observation) {
            *s += f64::from(x);
        }
        self.n += 1;
    }

    /// How many observations were added.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// μ̂; zeros when nothing was added.
    pub fn mean(mut self) -> Vec<f64> {
        if self.n > 0 {
            let n = self.n as f64;
            self.sum.iter_mut().for_each(|s| *s /= n);
        }
        self.sum
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_running_mean_is_the_mean_of_the_whole_set_bit_for_bit() {
        let observations: Vec<Vec<f32>> = (0..1000)
            .map(|i| vec![(i as f32 * 0.37).sin(), 1e-3 * i as f32, -2.5])
            .collect();
        let whole = mean_features(observations.iter().map(Vec::as_slice), 3);
        let mut paged = FeatureSum::new(3);
        for page in observations.chunks(64) {
            page.iter().for_each(|o| paged.add(o));
        }
        assert_eq!(paged.count(), 1000);
        assert_eq!(paged.mean(), whole);
        assert_eq!(FeatureSum::new(2).mean(), vec![0.0, 0.0]);
    }
}
