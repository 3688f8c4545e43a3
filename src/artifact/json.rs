//! The HTTP JSON of a published version (`GET /v1/runs/{id}/policy`): the wire message's fields
//! under their `types.proto` names, which HTTP clients evaluate exactly as gRPC ones do (the
//! Python client's `LocalPolicy.from_json`).
//!
//! Every number comes from the [`WirePolicy`]'s derived `Serialize`. What the views below add is
//! the `kind` beside each part's and feature map's numbers ("linear", "mlp", "cnn", "beta";
//! "identity", "random_fourier", "polynomial"): the artifact's own enums are written the way
//! postcard reads them back (a variant index, then its fields), and serde's internally tagged
//! enums, which the JSON's shape is, need a self-describing format to be read; so the JSON
//! borrows the artifact through these views, which only choose the tags. As on the wire, a
//! single linear policy is also spelled out at the top level.

use serde::Serialize;

use super::{
    Basis, CnnArtifact, FeatureMapArtifact, LinearArtifact, MlpArtifact, PartArtifact,
    RandomFourier, SpaceArtifact, StructureKind, WirePolicy,
};
use crate::domain::Evaluation;

/// A version's facts, written beside its policy.
#[derive(Debug, Clone, Serialize)]
pub struct VersionFacts<'a> {
    pub run_id: &'a str,
    pub version: u32,
    /// The iteration whose data ended in this fit (0 for the initial policy).
    pub trained_after_iteration: u32,
    pub dataset_size: u64,
    pub created_at_ms: i64,
    pub evaluation: Option<&'a Evaluation>,
}

/// The JSON of a version: its facts and its policy.
///
/// Written through `serde_json::Value`, as the JSON was before it was derived: a Value holds a
/// number as f64, so the networks' f32 weights read as the f64 of the same value (a client
/// rounding it to f32 gets the weight back exactly), and the keys come sorted.
pub fn to_vec(facts: VersionFacts<'_>, policy: &WirePolicy) -> serde_json::Result<Vec<u8>> {
    serde_json::to_vec(&serde_json::to_value(PolicyJson::new(facts, policy))?)
}

#[derive(Serialize)]
struct PolicyJson<'a> {
    #[serde(flatten)]
    facts: VersionFacts<'a>,
    /// The top-level copy of a single linear part (`None`, 0, 0, [] for any other policy).
    feature_map: Option<FeatureMapJson<'a>>,
    outputs: u32,
    features: u32,
    weights: &'a [f64],
    action_space: &'a SpaceArtifact,
    structure: StructureKind,
    parts: Vec<PartJson<'a>>,
    mixture_weights: &'a [f64],
    steps_per_part: u32,
    expert_noise: &'a [f64],
}

impl<'a> PolicyJson<'a> {
    fn new(facts: VersionFacts<'a>, policy: &'a WirePolicy) -> Self {
        let top = policy.single_linear();
        PolicyJson {
            facts,
            feature_map: top.map(|p| FeatureMapJson::from(&p.feature_map)),
            outputs: top.map_or(0, |p| p.outputs),
            features: top.map_or(0, |p| p.features),
            weights: top.map_or(&[], |p| &p.weights),
            action_space: &policy.action_space,
            structure: policy.structure,
            parts: policy.parts.iter().map(PartJson::from).collect(),
            mixture_weights: &policy.mixture_weights,
            steps_per_part: policy.steps_per_part,
            expert_noise: &policy.expert_noise,
        }
    }
}

#[derive(Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum PartJson<'a> {
    Linear(LinearJson<'a>),
    Mlp(&'a MlpArtifact),
    Cnn(&'a CnnArtifact),
    Beta {
        network: NetworkJson<'a>,
        low: &'a [f32],
        high: &'a [f32],
    },
}

impl<'a> From<&'a PartArtifact<RandomFourier>> for PartJson<'a> {
    fn from(part: &'a PartArtifact<RandomFourier>) -> Self {
        match part {
            PartArtifact::Linear(p) => PartJson::Linear(LinearJson::from(p)),
            PartArtifact::Mlp(m) => PartJson::Mlp(m),
            PartArtifact::Cnn(c) => PartJson::Cnn(c),
            PartArtifact::Beta(b) => PartJson::Beta {
                network: NetworkJson::Mlp(&b.network),
                low: &b.low,
                high: &b.high,
            },
        }
    }
}

/// A Beta part's network, an MLP part with its own `kind`.
#[derive(Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum NetworkJson<'a> {
    Mlp(&'a MlpArtifact),
}

#[derive(Serialize)]
struct LinearJson<'a> {
    feature_map: FeatureMapJson<'a>,
    outputs: u32,
    features: u32,
    weights: &'a [f64],
}

impl<'a> From<&'a LinearArtifact<RandomFourier>> for LinearJson<'a> {
    fn from(part: &'a LinearArtifact<RandomFourier>) -> Self {
        LinearJson {
            feature_map: FeatureMapJson::from(&part.feature_map),
            outputs: part.outputs,
            features: part.features,
            weights: &part.weights,
        }
    }
}

/// A feature map: its `kind` and the basis's numbers beside `input_dim`, and the
/// standardisation only where it has one.
#[derive(Serialize)]
struct FeatureMapJson<'a> {
    #[serde(flatten)]
    basis: BasisJson<'a>,
    input_dim: u32,
    #[serde(skip_serializing_if = "<[f64]>::is_empty")]
    input_mean: &'a [f64],
    #[serde(skip_serializing_if = "<[f64]>::is_empty")]
    input_scale: &'a [f64],
}

impl<'a> From<&'a FeatureMapArtifact<RandomFourier>> for FeatureMapJson<'a> {
    fn from(map: &'a FeatureMapArtifact<RandomFourier>) -> Self {
        FeatureMapJson {
            basis: match &map.basis {
                Basis::Identity => BasisJson::Identity,
                Basis::Polynomial { degree } => BasisJson::Polynomial { degree: *degree },
                Basis::RandomFourier(r) => BasisJson::RandomFourier(r),
            },
            input_dim: map.input_dim,
            input_mean: &map.input_mean,
            input_scale: &map.input_scale,
        }
    }
}

#[derive(Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum BasisJson<'a> {
    Identity,
    Polynomial { degree: u32 },
    RandomFourier(&'a RandomFourier),
}
