//! Fitting one linear part π̂(s) = argmax / W φ(s) on a set of labeled states: ridge
//! regression for continuous actions, multinomial logistic regression for discrete ones,
//! each sample counted by its weight (a bootstrap count, a class weight, or both).
//!
//! The trainer's incremental ridge keeps ΦᵀΦ and ΦᵀY between fits ([`super::ridge`]); the
//! fits here start from nothing (or, for logistic regression, from warm weights) and are the
//! ones for data read back whole: an iteration's own steps, an ensemble member's resample,
//! an uploaded dataset.

use anyhow::Context;
use nalgebra::DMatrix;

use super::adam::inverse_frequency_weights;
use super::{fit_logistic, FeatureMap, LinearPolicy, RidgeStats};
use crate::domain::{Action, ActionSpace, LearnerSpec, LogisticConfig};

/// A labeled state: the observation and the expert's action there. `id` names it in errors
/// (the step's id in the store).
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub id: i64,
    pub observation: Vec<f32>,
    pub label: Action,
}

/// One linear part on `samples`, sample i counted `weights[i]` times: ridge with λ on
/// continuous labels, `(ΦᵀWΦ + λI)⁻¹ΦᵀWY`; logistic regression on discrete ones, warm-started
/// from `warm` when its shape fits, with class weights when the learner asks for them.
pub fn fit_linear(
    learner: &LearnerSpec,
    space: &ActionSpace,
    samples: &[Sample],
    weights: &[f64],
    map: &FeatureMap,
    warm: Option<&DMatrix<f64>>,
) -> anyhow::Result<LinearPolicy> {
    match learner {
        LearnerSpec::Ridge { lambda, .. } => {
            let mut stats = RidgeStats::new(map.dim(), space.outputs());
            let mut phi = vec![0.0; map.dim()];
            for (sample, &w) in samples.iter().zip(weights) {
                map.apply_into(&sample.observation, &mut phi);
                stats.add_weighted(&phi, &continuous_target(&sample.label, sample.id)?, w);
            }
            Ok(LinearPolicy::new(
                map.clone(),
                stats.solve(*lambda)?,
                space.clone(),
            )?)
        }
        LearnerSpec::Logistic(config) => {
            if samples.is_empty() || weights.iter().all(|&w| w == 0.0) {
                // Nothing to fit on (an iteration whose episodes all ended before its block):
                // the part keeps the initial weights.
                return Ok(LinearPolicy::initial(map.clone(), space.clone()));
            }
            let warm = warm.filter(|w| w.shape() == (space.outputs(), map.dim()));
            fit_discrete(samples, weights, map, space, config, warm)
        }
        LearnerSpec::Mlp(_) | LearnerSpec::Cnn(_) => {
            anyhow::bail!("neural learners are trained on minibatches, not fit as a linear part")
        }
    }
}

/// A continuous label as a regression target.
pub fn continuous_target(label: &Action, id: i64) -> anyhow::Result<Vec<f64>> {
    match label {
        Action::Continuous(values) => Ok(values.iter().map(|&v| f64::from(v)).collect()),
        other => anyhow::bail!("step {id} has {} label in a continuous run", other.kind()),
    }
}

/// A categorical label as one class per block of the space (one for a discrete space, one per
/// component for a multi-discrete one), checked to be in range.
pub fn block_labels(label: &Action, space: &ActionSpace, id: i64) -> anyhow::Result<Vec<u32>> {
    space
        .check(label)
        .map_err(|e| anyhow::anyhow!("step {id}'s label {e}"))?;
    ActionSpace::block_indices(label)
        .with_context(|| format!("step {id} has a continuous label in a {} run", space.kind()))
}

/// Sample weights times the inverse frequency of each sample's class, w_c = N / (C·n_c) over
/// the C classes present (a discrete space's one block).
pub fn class_weighted(
    samples: &[Sample],
    weights: &[f64],
    space: &ActionSpace,
) -> anyhow::Result<Vec<f64>> {
    let labels = samples
        .iter()
        .map(|sample| match sample.label {
            Action::Discrete(label) => Ok(label as usize),
            _ => anyhow::bail!("step {} has no discrete label", sample.id),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    block_class_weighted(&labels, weights, space.outputs())
}

/// `weights` times the inverse frequency of each label among `classes` classes.
fn block_class_weighted(
    labels: &[usize],
    weights: &[f64],
    classes: usize,
) -> anyhow::Result<Vec<f64>> {
    let mut counts = vec![0u64; classes];
    for &label in labels {
        *counts
            .get_mut(label)
            .with_context(|| format!("label {label} is out of range"))? += 1;
    }
    let class = inverse_frequency_weights(&counts);
    Ok(labels
        .iter()
        .zip(weights)
        .map(|(&label, &w)| w * f64::from(class[label]))
        .collect())
}

/// Multinomial logistic regression on the samples, sample i counted `weights[i]` times: one
/// softmax per block of the space (a discrete space's one, a multi-discrete space's one per
/// component), each fit on its own labels over the same features, its weight rows stacked in
/// block order.
fn fit_discrete(
    samples: &[Sample],
    weights: &[f64],
    map: &FeatureMap,
    space: &ActionSpace,
    config: &LogisticConfig,
    warm: Option<&DMatrix<f64>>,
) -> anyhow::Result<LinearPolicy> {
    let blocks = space
        .blocks()
        .context("logistic regression needs a categorical action space")?;
    let d = map.dim();
    let mut phis = DMatrix::zeros(samples.len(), d);
    let mut labels = Vec::with_capacity(samples.len());
    let mut phi = vec![0.0; d];
    for (i, sample) in samples.iter().enumerate() {
        labels.push(block_labels(&sample.label, space, sample.id)?);
        map.apply_into(&sample.observation, &mut phi);
        for (j, v) in phi.iter().enumerate() {
            phis[(i, j)] = *v;
        }
    }
    let mut stacked = DMatrix::zeros(space.outputs(), d);
    let mut row = 0;
    for (k, &classes) in blocks.iter().enumerate() {
        let block: Vec<u32> = labels.iter().map(|l| l[k]).collect();
        let block_weights = if config.class_weighted {
            let indices: Vec<usize> = block.iter().map(|&l| l as usize).collect();
            block_class_weighted(&indices, weights, classes)?
        } else {
            weights.to_vec()
        };
        let block_warm = warm.map(|w| w.rows(row, classes).into_owned());
        let fitted = fit_logistic(
            &phis,
            &block,
            classes,
            Some(&block_weights),
            config,
            block_warm.as_ref(),
        )?;
        stacked.rows_mut(row, classes).copy_from(&fitted);
        row += classes;
    }
    Ok(LinearPolicy::new(map.clone(), stacked, space.clone())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::FeatureMapSpec;
    use crate::learn::features::Standardization;
    use crate::learn::mlp::InputStats;

    /// Held-out mean squared error of ridge on random Fourier features of badly scaled
    /// observations (one input in the thousands, one in thousandths) of a smooth expert,
    /// without and with the standardisation fitted on the training data.
    #[test]
    fn standardisation_lets_random_fourier_features_see_badly_scaled_inputs() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let space = ActionSpace::Continuous {
            low: vec![-2.0],
            high: vec![2.0],
        };
        let mut draw = |id: i64| {
            let (u, v): (f32, f32) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let label = (2.0 * u).sin() * (2.0 * v).cos();
            Sample {
                id,
                observation: vec![1000.0 * u + 500.0, 0.001 * v],
                label: Action::Continuous(vec![label]),
            }
        };
        let train: Vec<Sample> = (0..800).map(&mut draw).collect();
        let test: Vec<Sample> = (0..200).map(&mut draw).collect();
        let spec = FeatureMapSpec::RandomFourier {
            features: 200,
            bandwidth: 1.0,
            seed: 1,
        };
        let plain = FeatureMap::new(&spec, 2).expect("valid");
        let mut stats = InputStats::new(2);
        for sample in &train {
            stats.add(&sample.observation).expect("finite");
        }
        let standardised = plain
            .with_standardization(Standardization::fit(&stats))
            .expect("fits");
        let learner = LearnerSpec::ridge(1e-3);
        let mse = |map: &FeatureMap| {
            let policy = fit_linear(&learner, &space, &train, &[1.0; 800], map, None).expect("fit");
            test.iter()
                .map(|s| {
                    let Action::Continuous(want) = &s.label else {
                        unreachable!()
                    };
                    let got = policy.scores(&s.observation)[0];
                    (got - f64::from(want[0])).powi(2)
                })
                .sum::<f64>()
                / test.len() as f64
        };
        let (without, with) = (mse(&plain), mse(&standardised));
        assert!(with < 0.01, "standardised: held-out MSE {with}");
        assert!(
            without > 10.0 * with,
            "raw {without} vs standardised {with}"
        );
    }

    /// One softmax per component: each component's labels follow their own rule of the
    /// observation, and the fit recovers both.
    #[test]
    fn multi_discrete_logistic_regression_fits_each_component() {
        let space = ActionSpace::MultiDiscrete { nvec: vec![3, 2] };
        let samples: Vec<Sample> = (0..300)
            .map(|i| {
                let x = (i % 30) as f32 / 15.0 - 1.0;
                let y = ((i * 7) % 20) as f32 / 10.0 - 1.0;
                let first = if x < -0.33 {
                    0
                } else if x < 0.33 {
                    1
                } else {
                    2
                };
                Sample {
                    id: i,
                    observation: vec![x, y],
                    label: Action::MultiDiscrete(vec![first, u32::from(y > 0.0)]),
                }
            })
            .collect();
        let map = FeatureMap::new(&FeatureMapSpec::Identity, 2).expect("valid");
        let learner = LearnerSpec::Logistic(LogisticConfig {
            class_weighted: true,
            ..LogisticConfig::default()
        });
        let policy = fit_linear(&learner, &space, &samples, &[1.0; 300], &map, None).expect("fits");
        assert_eq!(policy.weights.shape(), (5, 3));
        let right = samples
            .iter()
            .filter(|s| policy.act(&s.observation) == s.label)
            .count();
        assert!(right >= 285, "{right} of 300 right");
        let p = policy.probabilities(&[0.9, 0.9]).expect("categorical");
        assert!((p.rows(0, 3).sum() - 1.0).abs() < 1e-9 && (p.rows(3, 2).sum() - 1.0).abs() < 1e-9);
        // A label of the wrong shape names the step.
        let mut bad = samples[..3].to_vec();
        bad[1].label = Action::MultiDiscrete(vec![1, 2]);
        let err = fit_linear(&learner, &space, &bad, &[1.0; 3], &map, None)
            .expect_err("component 1 out of range")
            .to_string();
        assert!(
            err.contains("step 1") && err.contains("component 1"),
            "{err}"
        );
    }

    #[test]
    fn class_weights_even_out_a_rare_action() {
        let space = ActionSpace::Discrete { n: 3 };
        let samples: Vec<Sample> = [0u32, 0, 0, 1]
            .iter()
            .enumerate()
            .map(|(id, &label)| Sample {
                id: id as i64,
                observation: Vec::new(),
                label: Action::Discrete(label),
            })
            .collect();
        let weights = class_weighted(&samples, &[1.0; 4], &space).expect("discrete labels");
        // N / (C · n_c) with N = 4, C = 2 present classes: 4/6 for class 0, 2 for class 1.
        assert!((weights[0] - 4.0 / 6.0).abs() < 1e-6);
        assert!((weights[3] - 2.0).abs() < 1e-6);
        let class_0: f64 = weights[..3].iter().sum();
        assert!(
            (class_0 - weights[3]).abs() < 1e-6,
            "each class weighs the same"
        );
    }
}
