//! A published policy on the wire: `policy_to_proto` writes a version with every part spelled
//! out (the format `types.proto` documents, which clients evaluate locally), and
//! `Policy::try_from(pb::Policy)` reads one back, checking every shape.

use super::{
    action_space_from_proto, action_space_to_proto, enum_field, evaluation_to_proto, missing,
};
use crate::domain::learner::POLYNOMIAL_DEGREE;
use crate::domain::{ActionSpace, FeatureMapSpec, FieldError};
use crate::learn::beta::BetaPolicy;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::features::Standardization;
use crate::learn::mlp::{Dense, Mlp};
use crate::learn::model::{ExpertNoise, Part, Policy, Structure};
use crate::learn::{FeatureMap, LinearPolicy};
use crate::proto as pb;
use crate::service::PublishedPolicy;

fn feature_map_to_proto(map: &FeatureMap) -> pb::FeatureMap {
    let kind = match map.random_fourier_parts() {
        None if map.is_polynomial() => pb::feature_map::Kind::Polynomial(pb::PolynomialFeatures {
            degree: POLYNOMIAL_DEGREE,
        }),
        None => pb::feature_map::Kind::Identity(pb::IdentityFeatures {}),
        Some((omega, phase, scale)) => {
            pb::feature_map::Kind::RandomFourier(pb::RandomFourierFeatures {
                features: phase.len() as u32,
                omega: omega.to_vec(),
                phase: phase.to_vec(),
                scale,
            })
        }
    };
    let (input_mean, input_scale) = match map.standardization() {
        Some(s) => (s.mean().to_vec(), s.scale().to_vec()),
        None => (Vec::new(), Vec::new()),
    };
    pb::FeatureMap {
        input_dim: map.input_dim() as u32,
        kind: Some(kind),
        input_mean,
        input_scale,
    }
}

fn linear_part_to_proto(policy: &LinearPolicy) -> pb::LinearPart {
    let (rows, cols) = policy.weights.shape();
    let mut weights = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            weights.push(policy.weights[(r, c)]);
        }
    }
    pb::LinearPart {
        feature_map: Some(feature_map_to_proto(&policy.feature_map)),
        outputs: rows as u32,
        features: cols as u32,
        weights,
    }
}

fn dense_to_proto(layer: &Dense) -> pb::DenseLayer {
    pb::DenseLayer {
        inputs: layer.inputs() as u32,
        outputs: layer.outputs() as u32,
        weights: layer.weights_row_major(),
        bias: layer.bias().iter().copied().collect(),
    }
}

fn dense_from_proto(layer: Option<pb::DenseLayer>, field: &str) -> Result<Dense, FieldError> {
    let layer = layer.ok_or_else(|| missing(field))?;
    Dense::from_row_major(
        layer.outputs as usize,
        layer.inputs as usize,
        &layer.weights,
        &layer.bias,
    )
    .map_err(|e| FieldError::new(field, e.to_string()))
}

fn part_to_proto(part: &Part) -> pb::PolicyPart {
    let kind = match part {
        Part::Linear(p) => pb::policy_part::Kind::Linear(linear_part_to_proto(p)),
        Part::Mlp(m) => pb::policy_part::Kind::Mlp(mlp_to_proto(m)),
        Part::Beta(b) => pb::policy_part::Kind::Beta(pb::BetaPart {
            network: Some(mlp_to_proto(b.network())),
            low: b.low().to_vec(),
            high: b.high().to_vec(),
        }),
        Part::Cnn(c) => {
            let config = c.config();
            let (first, more) = c
                .hidden_layers()
                .split_first()
                .expect("a CNN has at least one dense layer");
            pb::policy_part::Kind::Cnn(pb::CnnPart {
                height: config.height as u32,
                width: config.width as u32,
                extra: config.extra as u32,
                kernels: config.kernels.iter().map(|&k| k as u32).collect(),
                strides: config.strides.iter().map(|&s| s as u32).collect(),
                conv: c.conv_layers().iter().map(dense_to_proto).collect(),
                hidden: Some(dense_to_proto(first)),
                output: Some(dense_to_proto(c.output_layer())),
                extra_mean: c.extra_mean().to_vec(),
                extra_scale: c.extra_scale().to_vec(),
                channels: config.image_channels as u32,
                frames: config.frames as u32,
                more_hidden: more.iter().map(dense_to_proto).collect(),
            })
        }
    };
    pb::PolicyPart { kind: Some(kind) }
}

fn mlp_to_proto(m: &Mlp) -> pb::MlpPart {
    pb::MlpPart {
        layers: m.layers().iter().map(dense_to_proto).collect(),
        input_mean: m.input_mean().to_vec(),
        input_scale: m.input_scale().to_vec(),
    }
}

fn beta_from_proto(part: pb::BetaPart) -> Result<BetaPolicy, FieldError> {
    if part.low.is_empty() {
        return Err(missing("low"));
    }
    if part.high.len() != part.low.len() {
        return Err(FieldError::new(
            "high",
            format!(
                "has {} values, one per low ({})",
                part.high.len(),
                part.low.len()
            ),
        ));
    }
    if let Some(j) = (0..part.low.len()).find(|&j| {
        let (lo, hi) = (part.low[j], part.high[j]);
        !(lo.is_finite() && hi.is_finite() && lo < hi)
    }) {
        return Err(FieldError::new(
            format!("high[{j}]"),
            "the bounds must be finite with low < high",
        ));
    }
    let network = part.network.ok_or_else(|| missing("network"))?;
    let network = mlp_from_proto(network).map_err(|e| e.within("network"))?;
    BetaPolicy::from_parts(network, part.low, part.high)
        .map_err(|e| FieldError::new("network.layers", e.to_string()))
}

fn mlp_from_proto(part: pb::MlpPart) -> Result<Mlp, FieldError> {
    let layers = part
        .layers
        .into_iter()
        .enumerate()
        .map(|(k, layer)| dense_from_proto(Some(layer), &format!("layers[{k}]")))
        .collect::<Result<Vec<_>, _>>()?;
    Mlp::from_layers(layers, part.input_mean, part.input_scale)
        .map_err(|e| FieldError::new("layers", e.to_string()))
}

fn cnn_from_proto(part: pb::CnnPart) -> Result<Cnn, FieldError> {
    let layers = part.conv.len();
    for (field, values) in [("kernels", &part.kernels), ("strides", &part.strides)] {
        if values.len() != layers {
            return Err(FieldError::new(
                field,
                format!(
                    "has {} values; it needs one per convolution ({layers})",
                    values.len()
                ),
            ));
        }
    }
    let conv = part
        .conv
        .into_iter()
        .enumerate()
        .map(|(i, layer)| dense_from_proto(Some(layer), &format!("conv[{i}]")))
        .collect::<Result<Vec<_>, _>>()?;
    let mut hidden = vec![dense_from_proto(part.hidden, "hidden")?];
    for (i, layer) in part.more_hidden.into_iter().enumerate() {
        hidden.push(dense_from_proto(Some(layer), &format!("more_hidden[{i}]"))?);
    }
    let output = dense_from_proto(part.output, "output")?;
    let config = CnnConfig {
        height: part.height as usize,
        width: part.width as usize,
        image_channels: part.channels.max(1) as usize,
        frames: part.frames.max(1) as usize,
        extra: part.extra as usize,
        channels: conv.iter().map(Dense::outputs).collect(),
        kernels: part.kernels.iter().map(|&k| k as usize).collect(),
        strides: part.strides.iter().map(|&s| s as usize).collect(),
        dense: hidden.iter().map(Dense::outputs).collect(),
    };
    Cnn::from_parts(
        config,
        conv,
        hidden,
        output,
        part.extra_mean,
        part.extra_scale,
    )
    .map_err(|e| FieldError::new("conv", e.to_string()))
}

/// The documented, evaluatable policy message.
pub fn policy_to_proto(run_id: &str, published: &PublishedPolicy) -> pb::Policy {
    let policy = &published.policy;
    let (structure, mixture_weights, steps_per_part) = match &policy.structure {
        Structure::Single => (pb::PolicyStructure::Single, Vec::new(), 0),
        Structure::Ensemble => (pb::PolicyStructure::Ensemble, Vec::new(), 0),
        Structure::Mixture { weights } => (pb::PolicyStructure::Mixture, weights.clone(), 0),
        Structure::PerTimestep { steps_per_part } => (
            pb::PolicyStructure::PerTimestep,
            Vec::new(),
            *steps_per_part,
        ),
    };
    // A single linear policy is also spelled out in the top-level fields.
    let top = match (&policy.structure, policy.parts.as_slice()) {
        (Structure::Single, [Part::Linear(p)]) => linear_part_to_proto(p),
        _ => pb::LinearPart::default(),
    };
    pb::Policy {
        run_id: run_id.to_string(),
        version: published.meta.version,
        feature_map: top.feature_map,
        outputs: top.outputs,
        features: top.features,
        weights: top.weights,
        action_space: Some(action_space_to_proto(&policy.action_space)),
        trained_after_iteration: published.meta.trained_after_iteration,
        dataset_size: published.meta.dataset_size,
        evaluation: published.meta.evaluation.as_ref().map(evaluation_to_proto),
        created_at_ms: published.meta.created_at_ms,
        structure: structure as i32,
        parts: policy.parts.iter().map(part_to_proto).collect(),
        mixture_weights,
        steps_per_part,
        expert_noise: match &policy.expert_noise {
            None => Vec::new(),
            Some(ExpertNoise::Gaussian { covariance }) => covariance.clone(),
            Some(ExpertNoise::RandomAction { probability }) => vec![*probability],
        },
    }
}

fn linear_part_from_proto(
    part: pb::LinearPart,
    space: &ActionSpace,
) -> Result<LinearPolicy, FieldError> {
    let map = part.feature_map.ok_or_else(|| missing("feature_map"))?;
    let input_dim = map.input_dim as usize;
    let invalid = |e: crate::learn::LearnError| FieldError::new("feature_map", e.to_string());
    let feature_map = match map.kind {
        Some(pb::feature_map::Kind::RandomFourier(r)) => {
            FeatureMap::from_random_fourier_parts(input_dim, r.omega, r.phase, r.scale)
                .map_err(invalid)?
        }
        Some(pb::feature_map::Kind::Polynomial(p)) => FeatureMap::new(
            &FeatureMapSpec::Polynomial {
                degree: if p.degree == 0 {
                    POLYNOMIAL_DEGREE
                } else {
                    p.degree
                },
            },
            input_dim,
        )
        .map_err(invalid)?,
        Some(pb::feature_map::Kind::Identity(_)) | None => {
            FeatureMap::new(&FeatureMapSpec::Identity, input_dim).map_err(invalid)?
        }
    };
    let standardization = match (map.input_mean.is_empty(), map.input_scale.is_empty()) {
        (true, true) => None,
        _ => Some(
            Standardization::new(map.input_mean, map.input_scale)
                .map_err(|e| FieldError::new("feature_map.input_scale", e.to_string()))?,
        ),
    };
    let feature_map = feature_map
        .with_standardization(standardization)
        .map_err(|e| FieldError::new("feature_map.input_mean", e.to_string()))?;
    let (rows, cols) = (part.outputs as usize, part.features as usize);
    if rows.checked_mul(cols) != Some(part.weights.len()) {
        return Err(FieldError::new(
            "weights",
            format!(
                "has {} values, not outputs x features = {rows} x {cols}",
                part.weights.len()
            ),
        ));
    }
    let weights = nalgebra::DMatrix::from_row_slice(rows, cols, &part.weights);
    LinearPolicy::new(feature_map, weights, space.clone())
        .map_err(|e| FieldError::new("weights", e.to_string()))
}

/// A policy message read back into an evaluatable policy (workers and clients do this).
impl TryFrom<pb::Policy> for Policy {
    type Error = FieldError;

    fn try_from(policy: pb::Policy) -> Result<Self, FieldError> {
        let space =
            action_space_from_proto(policy.action_space).map_err(|e| e.within("action_space"))?;
        if policy.parts.is_empty() {
            // The top-level fields alone: one linear policy.
            let part = linear_part_from_proto(
                pb::LinearPart {
                    feature_map: policy.feature_map,
                    outputs: policy.outputs,
                    features: policy.features,
                    weights: policy.weights,
                },
                &space,
            )?;
            return Ok(Policy::linear(part));
        }
        let mut parts = Vec::with_capacity(policy.parts.len());
        for (j, part) in policy.parts.into_iter().enumerate() {
            let part = match part.kind {
                Some(pb::policy_part::Kind::Linear(p)) => Part::Linear(
                    linear_part_from_proto(p, &space)
                        .map_err(|e| e.within(&format!("parts[{j}]")))?,
                ),
                Some(pb::policy_part::Kind::Mlp(p)) => {
                    Part::Mlp(mlp_from_proto(p).map_err(|e| e.within(&format!("parts[{j}]")))?)
                }
                Some(pb::policy_part::Kind::Beta(p)) => {
                    Part::Beta(beta_from_proto(p).map_err(|e| e.within(&format!("parts[{j}]")))?)
                }
                Some(pb::policy_part::Kind::Cnn(p)) => Part::Cnn(Box::new(
                    cnn_from_proto(p).map_err(|e| e.within(&format!("parts[{j}]")))?,
                )),
                None => return Err(missing(&format!("parts[{j}].kind"))),
            };
            parts.push(part);
        }
        let structure = match enum_field::<pb::PolicyStructure>(policy.structure, "structure")? {
            pb::PolicyStructure::Ensemble => Structure::Ensemble,
            pb::PolicyStructure::Mixture => Structure::Mixture {
                weights: policy.mixture_weights,
            },
            pb::PolicyStructure::PerTimestep => Structure::PerTimestep {
                steps_per_part: policy.steps_per_part,
            },
            pb::PolicyStructure::Single | pb::PolicyStructure::Unspecified => Structure::Single,
        };
        let expert_noise = match (&space, policy.expert_noise.as_slice()) {
            (_, []) => None,
            (ActionSpace::Discrete { .. }, [p]) => {
                Some(ExpertNoise::RandomAction { probability: *p })
            }
            (ActionSpace::Continuous { low, .. }, values) if values.len() == low.len().pow(2) => {
                Some(ExpertNoise::Gaussian {
                    covariance: values.to_vec(),
                })
            }
            (_, values) => {
                return Err(FieldError::new(
                    "expert_noise",
                    format!(
                        "{} values fit neither a k x k covariance nor one probability",
                        values.len()
                    ),
                ))
            }
        };
        Policy::new(structure, parts, space, expert_noise)
            .map_err(|e| FieldError::new("parts", e.to_string()))
    }
}
