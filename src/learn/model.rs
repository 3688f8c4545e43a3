//! The published policy of every algorithm: one or more fitted parts and how they combine.
//!
//! - DAgger, behaviour cloning, HG-DAgger and DART publish a [`Structure::Single`] part.
//! - A bootstrapped ensemble ([`Structure::Ensemble`]) acts with the members' mean (continuous)
//!   or their mean probabilities (discrete), and reports how much its members disagree, which
//!   the query-efficient variant uses to decide when to ask the expert.
//! - SMILe's πᴺ is a stochastic mixture ([`Structure::Mixture`]): each step executes part j
//!   with probability `weights[j]`. The expert's share is not part of the published policy;
//!   rollouts execute the expert with probability βᵢ = (1 − α)ⁱ⁻¹ instead.
//! - Forward Training's policy is non-stationary ([`Structure::PerTimestep`]): part ⌊t / k⌋
//!   acts at step t.

use nalgebra::DVector;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::beta::BetaPolicy;
use super::cnn::Cnn;
use super::mlp::Mlp;
use super::policy::LinearPolicy;
use super::scores::{action_from_scores, block_softmax};
use super::LearnError;
use crate::domain::space::{Action, ActionSpace};

/// One fitted map from observation to action scores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Part {
    /// Scores W φ(x) on a feature map.
    Linear(LinearPolicy),
    /// A multilayer perceptron's outputs.
    Mlp(Mlp),
    /// A convolutional network's outputs, for image observations.
    Cnn(Box<Cnn>),
    /// PPO's Beta policy: its scores are the mean action (already inside the box).
    Beta(BetaPolicy),
}

impl Part {
    /// The raw scores, one per output (action dimension or discrete action).
    /// A network that cannot read the observation (wrong length, not finite) scores NaN,
    /// which acts as the lower bounds (continuous) or the last action (discrete: every
    /// comparison with NaN fails, so [`action_from_scores`] ends on the last index).
    pub fn scores(&self, obs: &[f32]) -> DVector<f64> {
        let net = match self {
            Part::Linear(p) if obs.len() == p.feature_map.input_dim() => return p.scores(obs),
            Part::Linear(p) => {
                return DVector::from_element(p.weights.nrows(), f64::NAN);
            }
            Part::Mlp(m) => m.forward(obs),
            Part::Cnn(c) => c.forward(obs),
            Part::Beta(b) => {
                return match b.mean_action(obs) {
                    Ok(action) => DVector::from_vec(action),
                    Err(_) => DVector::from_element(b.dims(), f64::NAN),
                }
            }
        };
        match net {
            Ok(out) => DVector::from_iterator(out.len(), out.iter().map(|&v| f64::from(v))),
            Err(_) => DVector::from_element(self.outputs(), f64::NAN),
        }
    }

    pub fn input_dim(&self) -> usize {
        match self {
            Part::Linear(p) => p.feature_map.input_dim(),
            Part::Mlp(m) => m.input_dim(),
            Part::Cnn(c) => c.input_dim(),
            Part::Beta(b) => b.input_dim(),
        }
    }

    pub fn outputs(&self) -> usize {
        match self {
            Part::Linear(p) => p.weights.nrows(),
            Part::Mlp(m) => m.outputs(),
            Part::Cnn(c) => c.outputs(),
            Part::Beta(b) => b.dims(),
        }
    }

    /// How many numbers the part holds (for message-size limits).
    pub fn numbers(&self) -> usize {
        match self {
            Part::Linear(p) => p.weights.len() + p.feature_map.input_dim() * p.feature_map.dim(),
            Part::Mlp(m) => m.parameter_count(),
            Part::Cnn(c) => c.parameter_count(),
            Part::Beta(b) => b.network().parameter_count() + 2 * b.dims(),
        }
    }
}

/// How a policy's parts combine into one action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Structure {
    /// One part.
    Single,
    /// A bootstrapped ensemble: every part votes.
    Ensemble,
    /// SMILe: part j acts with probability `weights[j]` (they sum to 1).
    Mixture { weights: Vec<f64> },
    /// Forward Training: part ⌊t / steps_per_part⌋ acts at step t; the last part acts beyond.
    PerTimestep { steps_per_part: u32 },
}

/// DART's noise on the expert's executed actions, fitted to the learner's error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ExpertNoise {
    /// Continuous actions: add ε ~ N(0, Σ), Σ row-major k × k, then clip to the bounds.
    Gaussian { covariance: Vec<f64> },
    /// Discrete actions: with this probability execute a uniformly random action instead;
    /// multi-discrete actions: each component independently, with this probability.
    RandomAction { probability: f64 },
}

impl ExpertNoise {
    /// Perturbs the expert's action as DART executes it.
    pub fn perturb(&self, action: &Action, space: &ActionSpace, rng: &mut impl Rng) -> Action {
        match (self, action, space) {
            (
                ExpertNoise::Gaussian { covariance },
                Action::Continuous(values),
                ActionSpace::Continuous { low, high },
            ) => {
                let k = values.len();
                let Some(chol) = nalgebra::DMatrix::from_row_slice(k, k, covariance)
                    .cholesky()
                    .map(|c| c.l())
                else {
                    return action.clone();
                };
                let z =
                    DVector::from_fn(k, |_, _| rng.sample::<f64, _>(rand_distr::StandardNormal));
                let eps = chol * z;
                Action::Continuous(
                    values
                        .iter()
                        .zip(eps.iter())
                        .zip(low.iter().zip(high))
                        .map(|((&v, &e), (&lo, &hi))| (v + e as f32).max(lo).min(hi))
                        .collect(),
                )
            }
            (
                ExpertNoise::RandomAction { probability },
                Action::Discrete(_),
                ActionSpace::Discrete { n },
            ) if rng.random::<f64>() < *probability => Action::Discrete(rng.random_range(0..*n)),
            (
                ExpertNoise::RandomAction { probability },
                Action::MultiDiscrete(indices),
                ActionSpace::MultiDiscrete { nvec },
            ) => Action::MultiDiscrete(
                indices
                    .iter()
                    .zip(nvec)
                    .map(|(&index, &n)| {
                        if rng.random::<f64>() < *probability {
                            rng.random_range(0..n)
                        } else {
                            index
                        }
                    })
                    .collect(),
            ),
            _ => action.clone(),
        }
    }
}

/// What acting needs besides the observation: the step within the episode (Forward
/// Training) and a uniform draw in [0, 1) (SMILe's choice of part).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ActContext {
    pub t: u32,
    pub draw: f64,
}

/// A published policy version. Deserialising runs the checks of [`Policy::new`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PolicyRepr")]
pub struct Policy {
    pub structure: Structure,
    pub parts: Vec<Part>,
    pub action_space: ActionSpace,
    /// DART's noise for the next iteration's rollouts; `None` for other algorithms.
    #[serde(default)]
    pub expert_noise: Option<ExpertNoise>,
}

/// The unchecked stored form of a [`Policy`].
#[derive(Deserialize)]
struct PolicyRepr {
    structure: Structure,
    parts: Vec<Part>,
    action_space: ActionSpace,
    #[serde(default)]
    expert_noise: Option<ExpertNoise>,
}

impl TryFrom<PolicyRepr> for Policy {
    type Error = LearnError;

    fn try_from(r: PolicyRepr) -> Result<Self, LearnError> {
        Policy::new(r.structure, r.parts, r.action_space, r.expert_noise)
    }
}

impl Policy {
    /// One part acting alone.
    pub fn single(part: Part, action_space: ActionSpace) -> Self {
        Policy {
            structure: Structure::Single,
            parts: vec![part],
            action_space,
            expert_noise: None,
        }
    }

    /// One linear policy acting alone.
    pub fn linear(policy: LinearPolicy) -> Self {
        let space = policy.action_space.clone();
        Policy::single(Part::Linear(policy), space)
    }

    /// Checks that the parts agree with each other and with the structure.
    pub fn new(
        structure: Structure,
        parts: Vec<Part>,
        action_space: ActionSpace,
        expert_noise: Option<ExpertNoise>,
    ) -> Result<Self, LearnError> {
        check_parts(&parts, &action_space)?;
        check_structure(&structure, parts.len())?;
        check_noise(expert_noise.as_ref(), &action_space)?;
        Ok(Policy {
            structure,
            parts,
            action_space,
            expert_noise,
        })
    }

    pub fn input_dim(&self) -> usize {
        self.parts.first().map_or(0, Part::input_dim)
    }

    /// How many numbers the policy holds.
    pub fn numbers(&self) -> usize {
        self.parts.iter().map(Part::numbers).sum()
    }

    /// The part that acts at step t under a draw (Single, Mixture, PerTimestep); `None` for
    /// an ensemble, where every part acts.
    pub fn acting_part(&self, context: ActContext) -> Option<&Part> {
        match &self.structure {
            Structure::Single => self.parts.first(),
            Structure::Ensemble => None,
            Structure::Mixture { weights } => {
                let mut cumulative = 0.0;
                for (part, w) in self.parts.iter().zip(weights) {
                    cumulative += w;
                    if context.draw < cumulative {
                        return Some(part);
                    }
                }
                self.parts.last()
            }
            Structure::PerTimestep { steps_per_part } => {
                let index = (context.t / steps_per_part) as usize;
                self.parts
                    .get(index.min(self.parts.len().saturating_sub(1)))
            }
        }
    }

    /// The action the policy takes in state `obs` at `context`.
    pub fn act(&self, obs: &[f32], context: ActContext) -> Action {
        match self.acting_part(context) {
            Some(part) => action_from_scores(&part.scores(obs), &self.action_space),
            None => self.ensemble_action(obs),
        }
    }

    fn ensemble_action(&self, obs: &[f32]) -> Action {
        match &self.action_space {
            ActionSpace::Continuous { .. } => {
                let members = self.member_actions(obs);
                let k = members.first().map_or(0, Vec::len);
                let mean: Vec<f64> = (0..k)
                    .map(|j| members.iter().map(|m| m[j]).sum::<f64>() / members.len() as f64)
                    .collect();
                action_from_scores(&DVector::from_vec(mean), &self.action_space)
            }
            ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. } => {
                let p = self
                    .probabilities(obs, ActContext::default())
                    .unwrap_or_else(|| DVector::zeros(self.action_space.outputs()));
                action_from_scores(&p, &self.action_space)
            }
        }
    }

    /// Each part's action as numbers: clipped continuous actions, or discrete probabilities.
    fn member_actions(&self, obs: &[f32]) -> Vec<Vec<f64>> {
        self.parts
            .iter()
            .map(|part| {
                let scores = part.scores(obs);
                match &self.action_space {
                    ActionSpace::Continuous { low, high } => scores
                        .iter()
                        .zip(low.iter().zip(high))
                        .map(|(&s, (&lo, &hi))| {
                            let s = if s.is_nan() { f64::from(lo) } else { s };
                            s.max(f64::from(lo)).min(f64::from(hi))
                        })
                        .collect(),
                    ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. } => {
                        block_softmax(&scores, &self.action_space)
                            .map_or_else(Vec::new, |p| p.iter().copied().collect())
                    }
                }
            })
            .collect()
    }

    /// Categorical policies: p(a | x) (for a multi-discrete space, each component's
    /// probabilities side by side), averaged over an ensemble's members or a mixture's parts
    /// (by weight); the acting part's for the rest. `None` for continuous policies.
    pub fn probabilities(&self, obs: &[f32], context: ActContext) -> Option<DVector<f64>> {
        if !self.action_space.is_categorical() {
            return None;
        }
        let weighted: Vec<(f64, &Part)> = match &self.structure {
            Structure::Ensemble => {
                let w = 1.0 / self.parts.len() as f64;
                self.parts.iter().map(|p| (w, p)).collect()
            }
            Structure::Mixture { weights } => weights.iter().copied().zip(&self.parts).collect(),
            _ => vec![(1.0, self.acting_part(context)?)],
        };
        let mut total = DVector::zeros(self.action_space.outputs());
        for (w, part) in weighted {
            total += block_softmax(&part.scores(obs), &self.action_space)? * w;
        }
        Some(total)
    }

    /// How unsure the policy is in state `obs`, in [0, 1], as a live worker reports it: for a
    /// categorical policy 1 − (p₁ − p₂), the margin between its two likeliest actions (the
    /// most of that over a multi-discrete space's components); otherwise an ensemble's
    /// [`Policy::disagreement`], at most 1; 0 for a single continuous policy.
    pub fn uncertainty(&self, obs: &[f32], context: ActContext) -> f64 {
        let Some(p) = self.probabilities(obs, context) else {
            return self.disagreement(obs).clamp(0.0, 1.0);
        };
        let mut most: f64 = 0.0;
        let mut start = 0;
        for n in self.action_space.blocks().unwrap_or_default() {
            let mut block: Vec<f64> = p.iter().skip(start).take(n).copied().collect();
            start += n;
            block.sort_by(|a, b| b.total_cmp(a));
            let first = block.first().copied().unwrap_or(1.0);
            most = most.max(1.0 - (first - block.get(1).copied().unwrap_or(0.0)));
        }
        if most.is_finite() {
            most.clamp(0.0, 1.0)
        } else {
            1.0
        }
    }

    /// How much an ensemble's members disagree in state `obs`: the trace of the covariance of
    /// their actions (continuous, each dimension scaled by its range; discrete, of their
    /// probability vectors). 0 for a policy that is not an ensemble.
    pub fn disagreement(&self, obs: &[f32]) -> f64 {
        if self.structure != Structure::Ensemble || self.parts.len() < 2 {
            return 0.0;
        }
        let members = self.member_actions(obs);
        let scale: Vec<f64> = match &self.action_space {
            ActionSpace::Continuous { low, high } => low
                .iter()
                .zip(high)
                .map(|(&lo, &hi)| {
                    let range = f64::from(hi - lo);
                    if range.is_finite() && range > 0.0 {
                        1.0 / range
                    } else {
                        1.0
                    }
                })
                .collect(),
            ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. } => {
                vec![1.0; self.action_space.outputs()]
            }
        };
        let n = members.len() as f64;
        (0..scale.len())
            .map(|j| {
                let mean = members.iter().map(|m| m[j]).sum::<f64>() / n;
                let var = members.iter().map(|m| (m[j] - mean).powi(2)).sum::<f64>() / n;
                var * scale[j] * scale[j]
            })
            .sum()
    }
}

/// Every part reads the same input and gives one output per action output; a Beta part
/// draws inside the action space's box.
fn check_parts(parts: &[Part], action_space: &ActionSpace) -> Result<(), LearnError> {
    let Some(first) = parts.first() else {
        return Err(LearnError::InvalidConfig(
            "a policy needs at least one part".into(),
        ));
    };
    for part in parts {
        if part.input_dim() != first.input_dim() {
            return Err(LearnError::ShapeMismatch {
                what: "part input dimension",
                expected: first.input_dim(),
                found: part.input_dim(),
            });
        }
        if part.outputs() != action_space.outputs() {
            return Err(LearnError::ShapeMismatch {
                what: "part outputs (one per action output)",
                expected: action_space.outputs(),
                found: part.outputs(),
            });
        }
        if let Part::Beta(beta) = part {
            let same_box = matches!(&action_space, ActionSpace::Continuous { low, high }
                if low.as_slice() == beta.low() && high.as_slice() == beta.high());
            if !same_box {
                return Err(LearnError::InvalidConfig(
                    "a Beta part needs a continuous action space with the part's bounds".into(),
                ));
            }
        }
    }
    Ok(())
}

/// A single policy has one part, a mixture one weight per part summing to 1, and a
/// per-timestep policy blocks of at least one step.
fn check_structure(structure: &Structure, parts: usize) -> Result<(), LearnError> {
    match &structure {
        Structure::Single if parts != 1 => {
            return Err(LearnError::InvalidConfig(format!(
                "a single policy has exactly one part, not {}",
                parts
            )))
        }
        Structure::Mixture { weights } => {
            if weights.len() != parts {
                return Err(LearnError::ShapeMismatch {
                    what: "mixture weights (one per part)",
                    expected: parts,
                    found: weights.len(),
                });
            }
            let total: f64 = weights.iter().sum();
            if weights.iter().any(|w| !w.is_finite() || *w < 0.0) || (total - 1.0).abs() > 1e-6 {
                return Err(LearnError::InvalidConfig(format!(
                    "mixture weights must be non-negative and sum to 1 (they sum to {total})"
                )));
            }
        }
        Structure::PerTimestep { steps_per_part: 0 } => {
            return Err(LearnError::InvalidConfig(
                "steps_per_part must be at least 1".into(),
            ))
        }
        _ => {}
    }
    Ok(())
}

/// DART's noise fits the action space: a k × k finite covariance, or a probability.
fn check_noise(
    expert_noise: Option<&ExpertNoise>,
    action_space: &ActionSpace,
) -> Result<(), LearnError> {
    match (expert_noise, action_space) {
        (Some(ExpertNoise::Gaussian { covariance }), ActionSpace::Continuous { low, .. })
            if covariance.len() != low.len() * low.len()
                || covariance.iter().any(|v| !v.is_finite()) =>
        {
            return Err(LearnError::ShapeMismatch {
                what: "expert noise covariance (k x k finite values)",
                expected: low.len() * low.len(),
                found: covariance.len(),
            })
        }
        (
            Some(ExpertNoise::Gaussian { .. }),
            ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. },
        )
        | (Some(ExpertNoise::RandomAction { .. }), ActionSpace::Continuous { .. }) => {
            return Err(LearnError::InvalidConfig(
                "the expert noise does not match the action space".into(),
            ))
        }
        (Some(ExpertNoise::RandomAction { probability }), _)
            if !(0.0..=1.0).contains(probability) =>
        {
            return Err(LearnError::InvalidConfig(format!(
                "a random-action probability of {probability} is not in [0, 1]"
            )))
        }
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::FeatureMapSpec;
    use crate::learn::FeatureMap;
    use nalgebra::DMatrix;

    fn constant_part(value: f64, space: &ActionSpace) -> Part {
        let map = FeatureMap::new(&FeatureMapSpec::Identity, 1).expect("valid");
        // φ = [x, 1]: score = value (the bias column).
        let w = DMatrix::from_fn(space.outputs(), 2, |r, c| {
            if c == 1 {
                value + r as f64
            } else {
                0.0
            }
        });
        Part::Linear(LinearPolicy::new(map, w, space.clone()).expect("valid"))
    }

    fn box1() -> ActionSpace {
        ActionSpace::Continuous {
            low: vec![-10.0],
            high: vec![10.0],
        }
    }

    #[test]
    fn a_mixture_acts_with_each_part_in_proportion_to_its_weight() {
        let space = box1();
        let policy = Policy::new(
            Structure::Mixture {
                weights: vec![0.25, 0.75],
            },
            vec![constant_part(1.0, &space), constant_part(2.0, &space)],
            space,
            None,
        )
        .expect("valid");
        let act = |draw| policy.act(&[0.0], ActContext { t: 0, draw });
        assert_eq!(act(0.1), Action::Continuous(vec![1.0]));
        assert_eq!(act(0.3), Action::Continuous(vec![2.0]));
        assert_eq!(act(0.99), Action::Continuous(vec![2.0]));
    }

    #[test]
    fn a_per_timestep_policy_switches_part_every_k_steps() {
        let space = box1();
        let parts = (0..3).map(|j| constant_part(j as f64, &space)).collect();
        let policy = Policy::new(
            Structure::PerTimestep { steps_per_part: 2 },
            parts,
            space,
            None,
        )
        .expect("valid");
        let at = |t| policy.act(&[0.0], ActContext { t, draw: 0.0 });
        let actions: Vec<Action> = (0..8).map(at).collect();
        let expect = [0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0];
        for (a, e) in actions.iter().zip(expect) {
            assert_eq!(*a, Action::Continuous(vec![e]));
        }
    }

    #[test]
    fn an_ensemble_averages_and_measures_disagreement() {
        let space = box1();
        let agree = Policy::new(
            Structure::Ensemble,
            vec![constant_part(1.0, &space), constant_part(1.0, &space)],
            space.clone(),
            None,
        )
        .expect("valid");
        assert_eq!(agree.disagreement(&[0.0]), 0.0);
        let split = Policy::new(
            Structure::Ensemble,
            vec![constant_part(-2.0, &space), constant_part(4.0, &space)],
            space,
            None,
        )
        .expect("valid");
        assert_eq!(
            split.act(&[0.0], ActContext::default()),
            Action::Continuous(vec![1.0])
        );
        // Variance 9 over a range of 20: 9 / 400.
        assert!((split.disagreement(&[0.0]) - 9.0 / 400.0).abs() < 1e-12);
    }

    #[test]
    fn mixture_weights_must_sum_to_one() {
        let space = box1();
        let err = Policy::new(
            Structure::Mixture {
                weights: vec![0.5, 0.2],
            },
            vec![constant_part(1.0, &space), constant_part(2.0, &space)],
            space,
            None,
        );
        assert!(err.is_err());
    }

    #[test]
    fn gaussian_expert_noise_has_the_fitted_covariance() {
        use rand::SeedableRng;
        let space = ActionSpace::Continuous {
            low: vec![-100.0, -100.0],
            high: vec![100.0, 100.0],
        };
        let noise = ExpertNoise::Gaussian {
            covariance: vec![4.0, 1.0, 1.0, 1.0],
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = 20_000;
        let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let Action::Continuous(v) =
                noise.perturb(&Action::Continuous(vec![0.0, 0.0]), &space, &mut rng)
            else {
                panic!("continuous");
            };
            let (x, y) = (f64::from(v[0]), f64::from(v[1]));
            sxx += x * x;
            sxy += x * y;
            syy += y * y;
        }
        let n = f64::from(n);
        assert!((sxx / n - 4.0).abs() < 0.15, "{}", sxx / n);
        assert!((sxy / n - 1.0).abs() < 0.08, "{}", sxy / n);
        assert!((syy / n - 1.0).abs() < 0.05, "{}", syy / n);
    }
}
