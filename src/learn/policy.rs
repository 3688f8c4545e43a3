//! The published, evaluatable policy.
//!
//! Each DAgger iteration publishes a policy π̂ᵢ that the environment side runs to collect the
//! next states for the expert to label. The policy is deliberately simple, a weight matrix on a
//! feature map, so that it can be shipped as data and evaluated identically by this service, by
//! a Rust client and by a Python client.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::features::FeatureMap;
use super::LearnError;
use crate::domain::space::{Action, ActionSpace};

/// A linear policy on features: scores = W φ(x). Continuous: action = clip(scores) to the bounds.
/// Discrete: action = argmax(scores) (lowest index wins ties).
///
/// Deserialization runs the same checks as [`LinearPolicy::new`], so a stored policy that comes
/// back is consistent. The fields are public for the wire layer; a policy whose fields were
/// changed to inconsistent shapes makes [`scores`](Self::scores) panic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "LinearPolicyRepr")]
pub struct LinearPolicy {
    /// φ, shared by every output.
    pub feature_map: FeatureMap,
    /// W, one row per output (action dimension or discrete action), one column per feature.
    pub weights: DMatrix<f64>,
    /// Where the actions live: bounds to clip to, or the number of discrete actions.
    pub action_space: ActionSpace,
}

/// The unchecked stored form of a [`LinearPolicy`].
#[derive(Deserialize)]
struct LinearPolicyRepr {
    feature_map: FeatureMap,
    weights: DMatrix<f64>,
    action_space: ActionSpace,
}

impl TryFrom<LinearPolicyRepr> for LinearPolicy {
    type Error = LearnError;

    fn try_from(repr: LinearPolicyRepr) -> Result<Self, LearnError> {
        LinearPolicy::new(repr.feature_map, repr.weights, repr.action_space)
    }
}

/// Checks that an action space can be acted in: matching, ordered, non-NaN bounds (infinite
/// bounds mean unbounded), or at least one discrete action.
fn check_action_space(space: &ActionSpace) -> Result<(), LearnError> {
    match space {
        ActionSpace::Continuous { low, high } => {
            if low.len() != high.len() {
                return Err(LearnError::ShapeMismatch {
                    what: "upper bounds of the action space (one per lower bound)",
                    expected: low.len(),
                    found: high.len(),
                });
            }
            for (k, (&lo, &hi)) in low.iter().zip(high).enumerate() {
                if lo.is_nan() || hi.is_nan() || lo > hi {
                    return Err(LearnError::InvalidConfig(format!(
                        "action dimension {k} has bounds [{lo}, {hi}]; they must be numbers with low ≤ high"
                    )));
                }
            }
            Ok(())
        }
        ActionSpace::Discrete { n } => {
            if *n == 0 {
                Err(LearnError::InvalidConfig(
                    "the discrete action space has 0 actions; a policy needs at least 1".into(),
                ))
            } else {
                Ok(())
            }
        }
        ActionSpace::MultiDiscrete { nvec } => {
            if nvec.is_empty() {
                return Err(LearnError::InvalidConfig(
                    "the multi-discrete action space has no components; a policy needs at least 1"
                        .into(),
                ));
            }
            match nvec.iter().position(|&n| n == 0) {
                Some(k) => Err(LearnError::InvalidConfig(format!(
                    "component {k} of the multi-discrete action space has 0 actions; each needs at least 1"
                ))),
                None => Ok(()),
            }
        }
    }
}

impl LinearPolicy {
    /// Assembles a policy from fitted weights, checking that it can be evaluated.
    ///
    /// Errors: `weights` rows ≠ `action_space.outputs()` or columns ≠ `feature_map.dim()`
    /// ([`LearnError::ShapeMismatch`]); non-finite weights; an action space with mismatched,
    /// NaN or reversed bounds, or with 0 discrete actions.
    pub fn new(
        feature_map: FeatureMap,
        weights: DMatrix<f64>,
        action_space: ActionSpace,
    ) -> Result<Self, LearnError> {
        check_action_space(&action_space)?;
        if weights.nrows() != action_space.outputs() {
            return Err(LearnError::ShapeMismatch {
                what: "policy weight rows (one per action output)",
                expected: action_space.outputs(),
                found: weights.nrows(),
            });
        }
        if weights.ncols() != feature_map.dim() {
            return Err(LearnError::ShapeMismatch {
                what: "policy weight columns (one per feature)",
                expected: feature_map.dim(),
                found: weights.ncols(),
            });
        }
        if !weights.iter().all(|v| v.is_finite()) {
            return Err(LearnError::NonFinite("the policy weights"));
        }
        Ok(LinearPolicy {
            feature_map,
            weights,
            action_space,
        })
    }

    /// The policy before any data: all weights zero (continuous: clip(0); discrete: action 0). This is π̂₁ of DAgger.
    ///
    /// The action space is not validated here (use [`new`](Self::new) for that); acting never
    /// panics either way.
    pub fn initial(feature_map: FeatureMap, action_space: ActionSpace) -> Self {
        let weights = DMatrix::zeros(action_space.outputs(), feature_map.dim());
        LinearPolicy {
            feature_map,
            weights,
            action_space,
        }
    }

    /// The raw scores W φ(obs), one per output, before clipping or argmax.
    ///
    /// # Panics
    /// If `obs` is shorter than the feature map's input dimension (debug builds: any other
    /// length), or if the public fields were made inconsistent.
    pub fn scores(&self, obs: &[f32]) -> DVector<f64> {
        let phi = self.feature_map.apply(obs);
        &self.weights * phi
    }

    /// The action the policy takes in state `obs`.
    ///
    /// Continuous: each score is rounded to f32 and clipped as min(max(score, low), high), so a
    /// NaN score (from a NaN observation) becomes `low`. Discrete: the index of the largest
    /// score, the lowest index on ties (a NaN score loses to any number).
    pub fn act(&self, obs: &[f32]) -> Action {
        super::scores::action_from_scores(&self.scores(obs), &self.action_space)
    }

    /// Probabilities for categorical policies (the softmax of the scores, of each component's
    /// block for a multi-discrete space); None for continuous.
    ///
    /// pₐ = exp(sₐ − max s) / Σ_b exp(s_b − max s), with s = W φ(obs). For a policy fit by
    /// [`fit_logistic`](super::fit_logistic) these are the model's p(a|x).
    pub fn probabilities(&self, obs: &[f32]) -> Option<DVector<f64>> {
        super::scores::block_softmax(&self.scores(obs), &self.action_space)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::FeatureMapSpec;

    fn identity(n: usize) -> FeatureMap {
        FeatureMap::new(&FeatureMapSpec::Identity, n).expect("valid spec")
    }

    fn box_space() -> ActionSpace {
        ActionSpace::Continuous {
            low: vec![-1.0, 0.5],
            high: vec![1.0, 2.0],
        }
    }

    #[test]
    fn continuous_output_is_clipped_to_bounds() {
        // φ = [x₁, x₂, 1]; output 0 = 3x₁, output 1 = x₂ + 1.
        let w = DMatrix::from_row_slice(2, 3, &[3.0, 0.0, 0.0, 0.0, 1.0, 1.0]);
        let policy = LinearPolicy::new(identity(2), w, box_space()).expect("valid policy");
        assert_eq!(
            policy.scores(&[0.2, 0.5]).as_slice(),
            &[3.0 * f64::from(0.2f32), 1.5]
        );
        match policy.act(&[0.2, 0.5]) {
            Action::Continuous(v) => {
                assert!((v[0] - 0.6).abs() < 1e-6);
                assert_eq!(v[1], 1.5);
            }
            other => panic!("expected a continuous action, got {other:?}"),
        }
        assert_eq!(policy.act(&[5.0, 9.0]), Action::Continuous(vec![1.0, 2.0]));
        assert_eq!(
            policy.act(&[-5.0, -9.0]),
            Action::Continuous(vec![-1.0, 0.5])
        );
        // A NaN observation poisons every score (0 · NaN = NaN); each becomes its lower bound.
        assert_eq!(
            policy.act(&[f32::NAN, 0.0]),
            Action::Continuous(vec![-1.0, 0.5])
        );
        assert!(policy.probabilities(&[0.0, 0.0]).is_none());
        let action = policy.act(&[0.3, 0.1]);
        assert!(policy.action_space.check(&action).is_ok());
    }

    #[test]
    fn discrete_takes_argmax_lowest_index_on_ties() {
        // Scores: [x₁, x₂, 0.5].
        let w = DMatrix::from_row_slice(3, 3, &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5]);
        let policy =
            LinearPolicy::new(identity(2), w, ActionSpace::Discrete { n: 3 }).expect("valid");
        assert_eq!(policy.act(&[2.0, 1.0]), Action::Discrete(0));
        assert_eq!(policy.act(&[1.0, 2.0]), Action::Discrete(1));
        assert_eq!(policy.act(&[0.0, 0.0]), Action::Discrete(2));
        assert_eq!(policy.act(&[1.0, 1.0]), Action::Discrete(0));
        assert_eq!(policy.act(&[0.5, 0.5]), Action::Discrete(0));
        assert_eq!(policy.act(&[0.0, 0.5]), Action::Discrete(1));
        let p = policy.probabilities(&[1.0, 0.0]).expect("discrete");
        assert!((p.sum() - 1.0).abs() < 1e-12);
        let e = [1f64.exp(), 1.0, 0.5f64.exp()];
        let total: f64 = e.iter().sum();
        for k in 0..3 {
            assert!((p[k] - e[k] / total).abs() < 1e-12);
        }
        // Huge scores do not overflow.
        let p = policy.probabilities(&[1e30, 0.0]).expect("discrete");
        assert!((p[0] - 1.0).abs() < 1e-12 && p.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn initial_policy_acts_zero_or_clipped_zero() {
        let cont = LinearPolicy::initial(identity(3), box_space());
        assert_eq!(cont.weights.shape(), (2, 4));
        assert_eq!(
            cont.act(&[1.0, 2.0, 3.0]),
            Action::Continuous(vec![0.0, 0.5])
        );
        let disc = LinearPolicy::initial(identity(3), ActionSpace::Discrete { n: 4 });
        assert_eq!(disc.act(&[1.0, -2.0, 3.0]), Action::Discrete(0));
        let p = disc.probabilities(&[0.0, 0.0, 0.0]).expect("discrete");
        assert!(p.iter().all(|&v| (v - 0.25).abs() < 1e-15));
    }

    #[test]
    fn shape_and_space_mismatches_are_rejected() {
        assert!(matches!(
            LinearPolicy::new(identity(2), DMatrix::zeros(3, 3), box_space()),
            Err(LearnError::ShapeMismatch {
                expected: 2,
                found: 3,
                ..
            })
        ));
        assert!(matches!(
            LinearPolicy::new(identity(2), DMatrix::zeros(2, 4), box_space()),
            Err(LearnError::ShapeMismatch {
                expected: 3,
                found: 4,
                ..
            })
        ));
        let mut nan = DMatrix::zeros(2, 3);
        nan[(0, 0)] = f64::NAN;
        assert!(LinearPolicy::new(identity(2), nan, box_space()).is_err());
        let reversed = ActionSpace::Continuous {
            low: vec![1.0],
            high: vec![0.0],
        };
        assert!(LinearPolicy::new(identity(2), DMatrix::zeros(1, 3), reversed).is_err());
        let ragged = ActionSpace::Continuous {
            low: vec![0.0],
            high: vec![1.0, 2.0],
        };
        assert!(LinearPolicy::new(identity(2), DMatrix::zeros(1, 3), ragged).is_err());
        let empty = ActionSpace::Discrete { n: 0 };
        assert!(LinearPolicy::new(identity(2), DMatrix::zeros(0, 3), empty).is_err());
    }

    #[test]
    fn serde_json_round_trip() {
        let map = FeatureMap::new(
            &FeatureMapSpec::RandomFourier {
                features: 6,
                bandwidth: 0.8,
                seed: 21,
            },
            2,
        )
        .expect("valid spec");
        let w = DMatrix::from_fn(3, map.dim(), |i, j| {
            (i as f64 + 1.0) * 0.1 - j as f64 * 0.03
        });
        let policy = LinearPolicy::new(map, w, ActionSpace::Discrete { n: 3 }).expect("valid");
        let text = serde_json::to_string(&policy).expect("serializable");
        let back: LinearPolicy = serde_json::from_str(&text).expect("round trip");
        assert_eq!(back, policy);
        assert_eq!(back.act(&[0.4, -0.7]), policy.act(&[0.4, -0.7]));
        let cont = LinearPolicy::initial(identity(2), box_space());
        let text = serde_json::to_string(&cont).expect("serializable");
        let back: LinearPolicy = serde_json::from_str(&text).expect("round trip");
        assert_eq!(back, cont);
        // A stored policy with the wrong shape is refused on the way in.
        let mut value: serde_json::Value = serde_json::from_str(&text).expect("json");
        value["action_space"] = serde_json::json!({"discrete": {"n": 5}});
        assert!(serde_json::from_value::<LinearPolicy>(value).is_err());
    }
}
