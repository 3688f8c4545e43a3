//! DART (Laskey et al. 2017): the expert drives with noise fitted to the learner's error, so
//! the data covers the states the learner's mistakes lead to without the learner driving.

use nalgebra::{DMatrix, DVector};

use crate::domain::{Action, ActionSpace};
use crate::learn::linear::Sample;
use crate::learn::model::{ActContext, ExpertNoise, Policy};

/// The noise of the next rollouts, fitted to the new learner's error on the iteration's
/// labeled samples: Σ = scale · mean (π̂(s) − π*(s))(π̂(s) − π*(s))ᵀ for continuous actions;
/// for discrete ones the probability of a random action is scale · the error rate (for
/// multi-discrete ones, of a random index per component: scale · the components' mean error
/// rate). `None` without samples.
pub fn fit_expert_noise(
    policy: &Policy,
    samples: &[Sample],
    scale: f64,
) -> anyhow::Result<Option<ExpertNoise>> {
    if samples.is_empty() {
        return Ok(None);
    }
    let context = ActContext::default();
    match &policy.action_space {
        ActionSpace::Continuous { low, .. } => {
            let k = low.len();
            let mut covariance = DMatrix::<f64>::zeros(k, k);
            for sample in samples {
                let (Action::Continuous(a), Action::Continuous(y)) =
                    (policy.act(&sample.observation, context), &sample.label)
                else {
                    anyhow::bail!(
                        "step {} has a discrete label in a continuous run",
                        sample.id
                    );
                };
                let e = DVector::from_iterator(k, a.iter().zip(y).map(|(&a, &y)| f64::from(a - y)));
                covariance += &e * e.transpose();
            }
            covariance *= scale / samples.len() as f64;
            // A little jitter keeps the Cholesky factor of an error that vanished defined.
            for j in 0..k {
                covariance[(j, j)] += 1e-9;
            }
            let mut flat = Vec::with_capacity(k * k);
            for r in 0..k {
                for c in 0..k {
                    flat.push(covariance[(r, c)]);
                }
            }
            Ok(Some(ExpertNoise::Gaussian { covariance: flat }))
        }
        ActionSpace::Discrete { .. } => {
            let wrong = samples
                .iter()
                .filter(|s| policy.act(&s.observation, context) != s.label)
                .count();
            let probability = (scale * wrong as f64 / samples.len() as f64).clamp(0.0, 1.0);
            Ok(Some(ExpertNoise::RandomAction { probability }))
        }
        ActionSpace::MultiDiscrete { nvec } => {
            let mut wrong = 0usize;
            for sample in samples {
                let (Action::MultiDiscrete(a), Action::MultiDiscrete(y)) =
                    (policy.act(&sample.observation, context), &sample.label)
                else {
                    anyhow::bail!(
                        "step {} has a label of another kind in a multi-discrete run",
                        sample.id
                    );
                };
                wrong += a.iter().zip(y).filter(|(a, y)| a != y).count();
            }
            let rate = wrong as f64 / (samples.len() * nvec.len()) as f64;
            let probability = (scale * rate).clamp(0.0, 1.0);
            Ok(Some(ExpertNoise::RandomAction { probability }))
        }
    }
}
