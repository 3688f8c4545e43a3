//! A published policy on the wire: `policy_to_proto` writes a version with every part spelled
//! out (the format `types.proto` documents, which clients evaluate locally), and
//! `Policy::try_from(pb::Policy)` reads one back, checking every shape.
//!
//! Both go through the policy's artifact (`crate::artifact`), which has the message's shape, so
//! what is left here is field for field: the generated types live on this floor and the
//! artifact below it. What only the wire has is here too: the version's facts, the top-level
//! copy of a single linear part (a message may carry only that), proto3's defaults (an unset
//! message, a polynomial degree of 0, an unspecified structure).

use super::{
    action_space_from_proto, action_space_to_proto, enum_field, evaluation_to_proto, missing,
};
use crate::artifact::{
    Basis, BetaArtifact, CnnArtifact, DenseArtifact, FeatureMapArtifact, LinearArtifact,
    MlpArtifact, PartArtifact, RandomFourier, SpaceArtifact, StructureKind, WirePolicy,
};
use crate::domain::learner::POLYNOMIAL_DEGREE;
use crate::domain::FieldError;
use crate::learn::model::Policy;
use crate::proto as pb;
use crate::service::PublishedPolicy;

/// The documented, evaluatable policy message.
pub fn policy_to_proto(run_id: &str, published: &PublishedPolicy) -> pb::Policy {
    let policy = WirePolicy::from(&published.policy);
    // A single linear policy is also spelled out in the top-level fields.
    let top = policy
        .single_linear()
        .cloned()
        .map(linear_to_proto)
        .unwrap_or_default();
    pb::Policy {
        run_id: run_id.to_string(),
        version: published.meta.version,
        feature_map: top.feature_map,
        outputs: top.outputs,
        features: top.features,
        weights: top.weights,
        action_space: Some(action_space_to_proto(&published.policy.action_space)),
        trained_after_iteration: published.meta.trained_after_iteration,
        dataset_size: published.meta.dataset_size,
        evaluation: published.meta.evaluation.as_ref().map(evaluation_to_proto),
        created_at_ms: published.meta.created_at_ms,
        structure: match policy.structure {
            StructureKind::Single => pb::PolicyStructure::Single,
            StructureKind::Ensemble => pb::PolicyStructure::Ensemble,
            StructureKind::Mixture => pb::PolicyStructure::Mixture,
            StructureKind::PerTimestep => pb::PolicyStructure::PerTimestep,
        } as i32,
        parts: policy.parts.into_iter().map(part_to_proto).collect(),
        mixture_weights: policy.mixture_weights,
        steps_per_part: policy.steps_per_part,
        expert_noise: policy.expert_noise,
    }
}

/// A policy message read back into an evaluatable policy (workers and clients do this).
impl TryFrom<pb::Policy> for Policy {
    type Error = FieldError;

    fn try_from(policy: pb::Policy) -> Result<Self, FieldError> {
        let space =
            action_space_from_proto(policy.action_space).map_err(|e| e.within("action_space"))?;
        if policy.parts.is_empty() {
            // The top-level fields alone: one linear policy.
            let part = linear_from_proto(pb::LinearPart {
                feature_map: policy.feature_map,
                outputs: policy.outputs,
                features: policy.features,
                weights: policy.weights,
            })?
            .into_linear(&space, &mut RandomFourier::into_map)?;
            return Ok(Policy::linear(part));
        }
        let parts = policy
            .parts
            .into_iter()
            .enumerate()
            .map(|(j, part)| part_from_proto(part).map_err(|e| e.within(&format!("parts[{j}]"))))
            .collect::<Result<_, _>>()?;
        let structure = match enum_field::<pb::PolicyStructure>(policy.structure, "structure")? {
            pb::PolicyStructure::Ensemble => StructureKind::Ensemble,
            pb::PolicyStructure::Mixture => StructureKind::Mixture,
            pb::PolicyStructure::PerTimestep => StructureKind::PerTimestep,
            pb::PolicyStructure::Single | pb::PolicyStructure::Unspecified => StructureKind::Single,
        };
        let artifact = WirePolicy {
            action_space: SpaceArtifact::from(&space),
            structure,
            mixture_weights: policy.mixture_weights,
            steps_per_part: policy.steps_per_part,
            expert_noise: policy.expert_noise,
            parts,
        };
        Ok(Policy::try_from(artifact)?)
    }
}

fn part_to_proto(part: PartArtifact<RandomFourier>) -> pb::PolicyPart {
    use pb::policy_part::Kind;
    let kind = match part {
        PartArtifact::Linear(p) => Kind::Linear(linear_to_proto(p)),
        PartArtifact::Mlp(m) => Kind::Mlp(mlp_to_proto(m)),
        PartArtifact::Beta(b) => Kind::Beta(pb::BetaPart {
            network: Some(mlp_to_proto(b.network)),
            low: b.low,
            high: b.high,
        }),
        PartArtifact::Cnn(c) => Kind::Cnn(pb::CnnPart {
            height: c.height,
            width: c.width,
            extra: c.extra,
            kernels: c.kernels,
            strides: c.strides,
            conv: c.conv.into_iter().map(dense_to_proto).collect(),
            hidden: Some(dense_to_proto(c.hidden)),
            output: Some(dense_to_proto(c.output)),
            extra_mean: c.extra_mean,
            extra_scale: c.extra_scale,
            channels: c.channels,
            frames: c.frames,
            more_hidden: c.more_hidden.into_iter().map(dense_to_proto).collect(),
        }),
    };
    pb::PolicyPart { kind: Some(kind) }
}

fn part_from_proto(part: pb::PolicyPart) -> Result<PartArtifact<RandomFourier>, FieldError> {
    use pb::policy_part::Kind;
    Ok(match part.kind.ok_or_else(|| missing("kind"))? {
        Kind::Linear(p) => PartArtifact::Linear(linear_from_proto(p)?),
        Kind::Mlp(m) => PartArtifact::Mlp(mlp_from_proto(m)),
        Kind::Beta(b) => PartArtifact::Beta(BetaArtifact {
            network: mlp_from_proto(b.network.ok_or_else(|| missing("network"))?),
            low: b.low,
            high: b.high,
        }),
        Kind::Cnn(c) => PartArtifact::Cnn(CnnArtifact {
            height: c.height,
            width: c.width,
            extra: c.extra,
            kernels: c.kernels,
            strides: c.strides,
            conv: c.conv.into_iter().map(dense_from_proto).collect(),
            hidden: c
                .hidden
                .map(dense_from_proto)
                .ok_or_else(|| missing("hidden"))?,
            output: c
                .output
                .map(dense_from_proto)
                .ok_or_else(|| missing("output"))?,
            extra_mean: c.extra_mean,
            extra_scale: c.extra_scale,
            channels: c.channels,
            frames: c.frames,
            more_hidden: c.more_hidden.into_iter().map(dense_from_proto).collect(),
        }),
    })
}

fn linear_to_proto(part: LinearArtifact<RandomFourier>) -> pb::LinearPart {
    use pb::feature_map::Kind;
    let map = part.feature_map;
    let kind = match map.basis {
        Basis::Identity => Kind::Identity(pb::IdentityFeatures {}),
        Basis::Polynomial { degree } => Kind::Polynomial(pb::PolynomialFeatures { degree }),
        Basis::RandomFourier(r) => Kind::RandomFourier(pb::RandomFourierFeatures {
            features: r.features,
            omega: r.omega,
            phase: r.phase,
            scale: r.scale,
        }),
    };
    pb::LinearPart {
        feature_map: Some(pb::FeatureMap {
            input_dim: map.input_dim,
            kind: Some(kind),
            input_mean: map.input_mean,
            input_scale: map.input_scale,
        }),
        outputs: part.outputs,
        features: part.features,
        weights: part.weights,
    }
}

fn linear_from_proto(part: pb::LinearPart) -> Result<LinearArtifact<RandomFourier>, FieldError> {
    use pb::feature_map::Kind;
    let map = part.feature_map.ok_or_else(|| missing("feature_map"))?;
    let basis = match map.kind {
        Some(Kind::RandomFourier(r)) => Basis::RandomFourier(RandomFourier {
            features: r.features,
            omega: r.omega,
            phase: r.phase,
            scale: r.scale,
        }),
        Some(Kind::Polynomial(p)) => Basis::Polynomial {
            degree: match p.degree {
                0 => POLYNOMIAL_DEGREE,
                degree => degree,
            },
        },
        Some(Kind::Identity(_)) | None => Basis::Identity,
    };
    Ok(LinearArtifact {
        feature_map: FeatureMapArtifact {
            input_dim: map.input_dim,
            basis,
            input_mean: map.input_mean,
            input_scale: map.input_scale,
        },
        outputs: part.outputs,
        features: part.features,
        weights: part.weights,
    })
}

fn mlp_to_proto(mlp: MlpArtifact) -> pb::MlpPart {
    pb::MlpPart {
        layers: mlp.layers.into_iter().map(dense_to_proto).collect(),
        input_mean: mlp.input_mean,
        input_scale: mlp.input_scale,
    }
}

fn mlp_from_proto(mlp: pb::MlpPart) -> MlpArtifact {
    MlpArtifact {
        layers: mlp.layers.into_iter().map(dense_from_proto).collect(),
        input_mean: mlp.input_mean,
        input_scale: mlp.input_scale,
    }
}

fn dense_to_proto(layer: DenseArtifact) -> pb::DenseLayer {
    pb::DenseLayer {
        inputs: layer.inputs,
        outputs: layer.outputs,
        weights: layer.weights,
        bias: layer.bias,
    }
}

fn dense_from_proto(layer: pb::DenseLayer) -> DenseArtifact {
    DenseArtifact {
        inputs: layer.inputs,
        outputs: layer.outputs,
        weights: layer.weights,
        bias: layer.bias,
    }
}
