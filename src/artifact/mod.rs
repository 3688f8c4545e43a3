//! The published policy as data: one set of serde types for a policy version, from which its
//! three forms are made, the stored bytes, the wire message and the HTTP JSON.
//!
//! A fitted [`Policy`](crate::learn::model::Policy) holds matrices and checked types; what leaves
//! the process is plain numbers in the shape `types.proto` documents for `Policy`: a
//! [`PolicyArtifact`] and its parts. [`PolicyArtifact::from_policy`] copies a policy out (weights
//! row-major, as the wire has them); [`PolicyArtifact::into_policy`] reads one back through the
//! same checks as building (`Policy::new`, `LinearPolicy::new`, `Dense::from_row_major`,
//! `Cnn::from_parts`, …), so no form reads into a policy that could not have been built, and a
//! refusal is an [`ArtifactError`] naming the field (`convert.rs`).
//!
//! The forms differ only in how a random Fourier map's numbers travel, the type parameter `R`:
//!
//! | form | where | `R` | what |
//! | --- | --- | --- | --- |
//! | stored | [`stored`] | [`SharedMap`] | a format byte (3) and the artifact's postcard bytes; each Ω named by key from the run's `feature_maps` rows, stored once per run; formats 1 and 2 still read (`legacy.rs`) |
//! | wire | `server/convert/policy.rs` | [`RandomFourier`] | `pb::Policy`, field for field |
//! | JSON | [`json`] | [`RandomFourier`] | `GET /v1/runs/{id}/policy`: serde's JSON of the same types, with the parts' `kind` tags |
//!
//! Why a module of its own, on floor 3: the store (floor 5) writes and reads versions without
//! the wire (the generated types and prost are floor 8, and the trainer publishes with no
//! transport), and the server (floor 9) sends them in the same shape; so the one owner of that
//! shape sits below both. It converts `learn`'s types, so it cannot sit on `learn`'s floor, and
//! `learn` stays the learners alone. Only the wire conversion stays in the server, as thin as
//! the generated types allow.
//!
//! The stored form is these types' derived serde encoding, and postcard writes fields in
//! declaration order and enum variants by index, without names: reordering or adding a field or
//! a variant changes the stored layout. Such a change takes a new format byte, with the types of
//! format 3 kept to read what was stored (the test `format_3_layout_is_pinned` fails first).

use serde::{Deserialize, Serialize};

mod convert;
mod error;
pub mod json;
mod legacy;
pub mod stored;
#[cfg(test)]
mod tests;

pub use error::ArtifactError;

/// A policy as the wire and JSON carry it: every random Fourier map spelled out.
pub type WirePolicy = PolicyArtifact<RandomFourier>;

/// A policy as the store keeps it: every random Fourier map named by the version's map keys.
pub type StoredPolicy = PolicyArtifact<SharedMap>;

/// A policy version's numbers: its action space, how its parts combine, DART's noise, and the
/// parts. `types.proto`'s `Policy` without the version's facts and without the top-level copy of
/// a single linear part ([`PolicyArtifact::single_linear`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyArtifact<R> {
    pub action_space: SpaceArtifact,
    pub structure: StructureKind,
    /// Mixture: part j acts with probability `mixture_weights[j]`; empty otherwise.
    pub mixture_weights: Vec<f64>,
    /// Per timestep: part ⌊t / steps_per_part⌋ acts at step t; 0 otherwise.
    pub steps_per_part: u32,
    /// DART's noise on the expert's actions: for a continuous space the row-major k × k
    /// covariance of a Gaussian, for a discrete one the probability of a random action; empty
    /// for none.
    pub expert_noise: Vec<f64>,
    pub parts: Vec<PartArtifact<R>>,
}

/// The set of actions, as `domain::ActionSpace` (the same JSON), kept apart from it so that the
/// stored layout does not move when the domain type does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpaceArtifact {
    Continuous { low: Vec<f32>, high: Vec<f32> },
    Discrete { n: u32 },
    MultiDiscrete { nvec: Vec<u32> },
}

/// How the parts combine; the numbers it needs are beside it in the policy, as on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StructureKind {
    Single,
    Ensemble,
    Mixture,
    PerTimestep,
}

/// One fitted function from an observation to scores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum PartArtifact<R> {
    Linear(LinearArtifact<R>),
    Mlp(MlpArtifact),
    Cnn(CnnArtifact),
    Beta(BetaArtifact),
}

/// scores = W φ(x).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearArtifact<R> {
    pub feature_map: FeatureMapArtifact<R>,
    pub outputs: u32,
    pub features: u32,
    /// W, row-major `outputs` × `features`.
    pub weights: Vec<f64>,
}

/// φ: a basis over the (standardised) observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureMapArtifact<R> {
    pub input_dim: u32,
    pub basis: Basis<R>,
    /// The input standardisation z = (x − mean) · scale: n values each, or both empty for none.
    pub input_mean: Vec<f64>,
    pub input_scale: Vec<f64>,
}

/// Which features φ(x) holds after [z, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Basis<R> {
    Identity,
    /// Every z_i z_j with i ≤ j; the degree is always 2.
    Polynomial {
        degree: u32,
    },
    /// s cos(ω_k · z + b_k), k = 1 … D.
    RandomFourier(R),
}

/// A random Fourier map's numbers, spelled out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RandomFourier {
    /// D (the length of `phase`, which is what is read).
    pub features: u32,
    /// Ω, row-major D × n.
    pub omega: Vec<f64>,
    pub phase: Vec<f64>,
    pub scale: f64,
}

/// A random Fourier map stored once per run: its index among the map keys the stored version
/// begins with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SharedMap {
    pub map: u32,
}

/// y = W x + b.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DenseArtifact {
    pub inputs: u32,
    pub outputs: u32,
    /// W, row-major `outputs` × `inputs`.
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

/// A multilayer perceptron: ReLU between the layers, after the input normalisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpArtifact {
    pub layers: Vec<DenseArtifact>,
    pub input_mean: Vec<f32>,
    pub input_scale: Vec<f32>,
}

/// PPO's Beta policy: a network of 2k + 1 outputs and the box it acts in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BetaArtifact {
    pub network: MlpArtifact,
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

/// A convolutional network (`types.proto`'s `CnnPart`): its filters and dense widths are its
/// layers' outputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CnnArtifact {
    pub height: u32,
    pub width: u32,
    pub extra: u32,
    pub kernels: Vec<u32>,
    pub strides: Vec<u32>,
    pub conv: Vec<DenseArtifact>,
    /// The first dense layer; the rest are `more_hidden`.
    pub hidden: DenseArtifact,
    pub output: DenseArtifact,
    pub extra_mean: Vec<f32>,
    pub extra_scale: Vec<f32>,
    /// Channels of one frame (0 reads as 1, as on the wire).
    pub channels: u32,
    /// Frames stacked (0 reads as 1).
    pub frames: u32,
    pub more_hidden: Vec<DenseArtifact>,
}
