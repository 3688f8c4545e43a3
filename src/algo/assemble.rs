//! How iteration i's fitted learner becomes version i + 1, as each algorithm says:
//!
//! - SMILe (Algorithm 4.1 of the DAgger paper): πᵢ = (1 − α)πᵢ₋₁ + α π̂ᵢ, a stochastic mixture
//!   of every part learned so far ([`smile_weights`]);
//! - Forward Training: the new part is the policy of the next block of timesteps, appended to
//!   the previous ones;
//! - every other algorithm: the fitted learner itself, or the ensemble of its members.

use crate::domain::{Algorithm, RunSpec};
use crate::learn::model::{Part, Policy, Structure};

/// The version after iteration `previous_iteration + 1` from the `members` it fitted.
/// `previous` is the newest version, trained after iteration `previous_iteration` (0: the
/// initial policy, which holds no learned part).
pub fn assemble(
    spec: &RunSpec,
    previous: &Policy,
    previous_iteration: u32,
    members: Vec<Part>,
) -> anyhow::Result<Policy> {
    let space = spec.action_space.clone();
    let learned_before = previous_iteration > 0;
    let policy = match spec.algorithm {
        Algorithm::Smile => {
            let (mut parts, old_weights) = if learned_before {
                let weights = match &previous.structure {
                    Structure::Mixture { weights } => weights.clone(),
                    _ => vec![1.0; previous.parts.len()],
                };
                (previous.parts.clone(), weights)
            } else {
                (Vec::new(), Vec::new())
            };
            let iteration = if learned_before {
                previous_iteration + 1
            } else {
                1
            };
            let weights = smile_weights(&old_weights, spec.options.smile_alpha, iteration);
            parts.extend(members);
            Policy::new(Structure::Mixture { weights }, parts, space, None)?
        }
        Algorithm::Forward => {
            let mut parts = if learned_before {
                previous.parts.clone()
            } else {
                Vec::new()
            };
            parts.extend(members);
            Policy::new(
                Structure::PerTimestep {
                    steps_per_part: spec.options.forward_steps_per_part,
                },
                parts,
                space,
                None,
            )?
        }
        _ if members.len() == 1 => Policy::new(Structure::Single, members, space, None)?,
        _ => Policy::new(Structure::Ensemble, members, space, None)?,
    };
    Ok(policy)
}

/// SMILe's mixture weights over the learned parts after iteration i, given the weights of
/// the parts before it.
///
/// πᵢ = (1 − α)πᵢ₋₁ + α π̂ᵢ with π₀ = π*: the learned parts hold the share
/// Lᵢ = 1 − (1 − α)ⁱ; renormalised, old parts scale by (1 − α)Lᵢ₋₁/Lᵢ and the new part gets
/// α/Lᵢ. The expert's share (1 − α)ⁱ is what β of the next iteration executes, and is
/// removed here: the published policy is the learned mixture alone.
pub fn smile_weights(previous: &[f64], alpha: f64, iteration: u32) -> Vec<f64> {
    let share = |i: u32| 1.0 - (1.0 - alpha).powi(i as i32);
    let (before, now) = (share(iteration - 1), share(iteration));
    let mut weights: Vec<f64> = previous
        .iter()
        .map(|w| w * (1.0 - alpha) * before / now)
        .collect();
    weights.push(alpha / now);
    let total: f64 = weights.iter().sum();
    weights.iter_mut().for_each(|w| *w /= total);
    weights
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smile_weights_follow_the_geometric_mixture() {
        let alpha = 0.3;
        let first = smile_weights(&[], alpha, 1);
        assert_eq!(first, vec![1.0]);
        // After two iterations the parts hold α(1 − α) and α of the mixture with the expert;
        // without the expert, renormalised by L₂ = 1 − (1 − α)².
        let second = smile_weights(&first, alpha, 2);
        let l2 = 1.0 - (1.0 - alpha) * (1.0 - alpha);
        assert!((second[0] - alpha * (1.0 - alpha) / l2).abs() < 1e-12);
        assert!((second[1] - alpha / l2).abs() < 1e-12);
        let third = smile_weights(&second, alpha, 3);
        assert!((third.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(
            third[2] > third[1] && third[1] > third[0],
            "newer parts weigh more"
        );
    }
}
