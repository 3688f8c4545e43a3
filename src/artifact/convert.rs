//! A [`Policy`] as a [`PolicyArtifact`] and back, for every form at once.
//!
//! Writing copies the numbers out, each matrix row-major; a random Fourier map becomes what
//! the caller makes of it (its numbers, or the index of a map stored once per run). Reading
//! goes through the learners' own constructors, so an artifact from anywhere (stored bytes, a
//! client's message) becomes a policy only if building that policy from those numbers would
//! succeed; the caller resolves each random Fourier map (from its numbers, or from the run's
//! stored maps).

use nalgebra::DMatrix;

use super::{
    ArtifactError, Basis, BetaArtifact, CnnArtifact, DenseArtifact, FeatureMapArtifact,
    LinearArtifact, MlpArtifact, PartArtifact, PolicyArtifact, RandomFourier, SpaceArtifact,
    StructureKind, WirePolicy,
};
use crate::domain::learner::POLYNOMIAL_DEGREE;
use crate::domain::{ActionSpace, FeatureMapSpec};
use crate::learn::beta::BetaPolicy;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::features::Standardization;
use crate::learn::mlp::{Dense, Mlp};
use crate::learn::model::{ExpertNoise, Part, Policy, Structure};
use crate::learn::{FeatureMap, LinearPolicy};

impl<R> PolicyArtifact<R> {
    /// `policy`'s numbers; `random_fourier(map, omega, phase, scale)` gives what each linear
    /// part's random Fourier map is written as.
    pub fn from_policy<'a>(
        policy: &'a Policy,
        mut random_fourier: impl FnMut(&'a FeatureMap, &'a [f64], &'a [f64], f64) -> R,
    ) -> Self {
        let (structure, mixture_weights, steps_per_part) = match &policy.structure {
            Structure::Single => (StructureKind::Single, Vec::new(), 0),
            Structure::Ensemble => (StructureKind::Ensemble, Vec::new(), 0),
            Structure::Mixture { weights } => (StructureKind::Mixture, weights.clone(), 0),
            Structure::PerTimestep { steps_per_part } => {
                (StructureKind::PerTimestep, Vec::new(), *steps_per_part)
            }
        };
        PolicyArtifact {
            action_space: SpaceArtifact::from(&policy.action_space),
            structure,
            mixture_weights,
            steps_per_part,
            expert_noise: match &policy.expert_noise {
                None => Vec::new(),
                Some(ExpertNoise::Gaussian { covariance }) => covariance.clone(),
                Some(ExpertNoise::RandomAction { probability }) => vec![*probability],
            },
            parts: policy
                .parts
                .iter()
                .map(|part| PartArtifact::from_part(part, &mut random_fourier))
                .collect(),
        }
    }

    /// The policy these numbers describe, checked as building checks it;
    /// `random_fourier(map, input_dim)` gives the random Fourier map a linear part of
    /// `input_dim` inputs names.
    pub fn into_policy(
        self,
        mut random_fourier: impl FnMut(R, usize) -> Result<FeatureMap, ArtifactError>,
    ) -> Result<Policy, ArtifactError> {
        let space = ActionSpace::from(self.action_space);
        let parts = self
            .parts
            .into_iter()
            .enumerate()
            .map(|(j, part)| {
                part.into_part(&space, &mut random_fourier)
                    .map_err(|e| e.within(&format!("parts[{j}]")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let structure = match self.structure {
            StructureKind::Single => Structure::Single,
            StructureKind::Ensemble => Structure::Ensemble,
            StructureKind::Mixture => Structure::Mixture {
                weights: self.mixture_weights,
            },
            StructureKind::PerTimestep => Structure::PerTimestep {
                steps_per_part: self.steps_per_part,
            },
        };
        let expert_noise =
            expert_noise(self.expert_noise, &space).map_err(|e| e.within("expert_noise"))?;
        Policy::new(structure, parts, space, expert_noise)
            .map_err(|e| ArtifactError::from(e).within("parts"))
    }

    /// The one linear part of a single policy, which the wire and the JSON also spell out at
    /// the top level (`types.proto`: a client may evaluate it from those fields alone).
    pub fn single_linear(&self) -> Option<&LinearArtifact<R>> {
        match (self.structure, self.parts.as_slice()) {
            (StructureKind::Single, [PartArtifact::Linear(part)]) => Some(part),
            _ => None,
        }
    }
}

/// Every random Fourier map spelled out.
impl From<&Policy> for WirePolicy {
    fn from(policy: &Policy) -> Self {
        PolicyArtifact::from_policy(policy, |_, omega, phase, scale| RandomFourier {
            features: phase.len() as u32,
            omega: omega.to_vec(),
            phase: phase.to_vec(),
            scale,
        })
    }
}

/// A client's numbers, every random Fourier map built from its own.
impl TryFrom<WirePolicy> for Policy {
    type Error = ArtifactError;

    fn try_from(policy: WirePolicy) -> Result<Self, ArtifactError> {
        policy.into_policy(RandomFourier::into_map)
    }
}

impl RandomFourier {
    /// The map of these numbers on `input_dim` inputs (D is the number of phases).
    pub fn into_map(self, input_dim: usize) -> Result<FeatureMap, ArtifactError> {
        Ok(FeatureMap::from_random_fourier_parts(
            input_dim, self.omega, self.phase, self.scale,
        )?)
    }
}

/// The noise the flat numbers mean in `space`: a k × k covariance, or one probability.
fn expert_noise(
    values: Vec<f64>,
    space: &ActionSpace,
) -> Result<Option<ExpertNoise>, ArtifactError> {
    match (space, values.as_slice()) {
        (_, []) => Ok(None),
        (ActionSpace::Continuous { low, .. }, _) if values.len() == low.len() * low.len() => {
            Ok(Some(ExpertNoise::Gaussian { covariance: values }))
        }
        (ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. }, &[probability]) => {
            Ok(Some(ExpertNoise::RandomAction { probability }))
        }
        (ActionSpace::Continuous { low, .. }, _) => Err(ArtifactError::BadCount {
            found: values.len(),
            expected: low.len() * low.len(),
            what: "a k x k covariance",
        }),
        (ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. }, _) => {
            Err(ArtifactError::BadCount {
                found: values.len(),
                expected: 1,
                what: "one probability",
            })
        }
    }
}

impl<R> PartArtifact<R> {
    fn from_part<'a>(
        part: &'a Part,
        random_fourier: &mut impl FnMut(&'a FeatureMap, &'a [f64], &'a [f64], f64) -> R,
    ) -> Self {
        match part {
            Part::Linear(p) => PartArtifact::Linear(LinearArtifact::from_linear(p, random_fourier)),
            Part::Mlp(m) => PartArtifact::Mlp(MlpArtifact::from(m)),
            Part::Cnn(c) => PartArtifact::Cnn(CnnArtifact::from(&**c)),
            Part::Beta(b) => PartArtifact::Beta(BetaArtifact {
                network: MlpArtifact::from(b.network()),
                low: b.low().to_vec(),
                high: b.high().to_vec(),
            }),
        }
    }

    fn into_part(
        self,
        space: &ActionSpace,
        random_fourier: &mut impl FnMut(R, usize) -> Result<FeatureMap, ArtifactError>,
    ) -> Result<Part, ArtifactError> {
        match self {
            PartArtifact::Linear(p) => p.into_linear(space, random_fourier).map(Part::Linear),
            PartArtifact::Mlp(m) => Mlp::try_from(m).map(Part::Mlp),
            PartArtifact::Cnn(c) => Cnn::try_from(c).map(|c| Part::Cnn(Box::new(c))),
            PartArtifact::Beta(b) => BetaPolicy::try_from(b).map(Part::Beta),
        }
    }
}

impl TryFrom<BetaArtifact> for BetaPolicy {
    type Error = ArtifactError;

    /// The bounds checked first, each error naming its bound, then the network, then the two
    /// together (`BetaPolicy::from_parts`).
    fn try_from(beta: BetaArtifact) -> Result<Self, ArtifactError> {
        if beta.low.is_empty() {
            return Err(ArtifactError::Missing.within("low"));
        }
        if beta.high.len() != beta.low.len() {
            return Err(ArtifactError::BadCount {
                found: beta.high.len(),
                expected: beta.low.len(),
                what: "one per low",
            }
            .within("high"));
        }
        let ordered = |(lo, hi): (&f32, &f32)| lo.is_finite() && hi.is_finite() && lo < hi;
        if let Some(j) = beta.low.iter().zip(&beta.high).position(|b| !ordered(b)) {
            return Err(ArtifactError::Bounds.within(&format!("high[{j}]")));
        }
        let network = Mlp::try_from(beta.network).map_err(|e| e.within("network"))?;
        BetaPolicy::from_parts(network, beta.low, beta.high)
            .map_err(|e| ArtifactError::from(e).within("network.layers"))
    }
}

impl<R> LinearArtifact<R> {
    fn from_linear<'a>(
        policy: &'a LinearPolicy,
        random_fourier: &mut impl FnMut(&'a FeatureMap, &'a [f64], &'a [f64], f64) -> R,
    ) -> Self {
        let map = &policy.feature_map;
        let basis = match map.random_fourier_parts() {
            Some((omega, phase, scale)) => {
                Basis::RandomFourier(random_fourier(map, omega, phase, scale))
            }
            None if map.is_polynomial() => Basis::Polynomial {
                degree: POLYNOMIAL_DEGREE,
            },
            None => Basis::Identity,
        };
        let (input_mean, input_scale) = match map.standardization() {
            Some(s) => (s.mean().to_vec(), s.scale().to_vec()),
            None => (Vec::new(), Vec::new()),
        };
        let (rows, cols) = policy.weights.shape();
        LinearArtifact {
            feature_map: FeatureMapArtifact {
                input_dim: map.input_dim() as u32,
                basis,
                input_mean,
                input_scale,
            },
            outputs: rows as u32,
            features: cols as u32,
            // The transpose's column-major storage is the matrix row by row.
            weights: policy.weights.transpose().as_slice().to_vec(),
        }
    }

    /// The linear policy these numbers describe on `space`; `random_fourier` as for
    /// [`PolicyArtifact::into_policy`].
    pub fn into_linear(
        self,
        space: &ActionSpace,
        random_fourier: &mut impl FnMut(R, usize) -> Result<FeatureMap, ArtifactError>,
    ) -> Result<LinearPolicy, ArtifactError> {
        let feature_map = self
            .feature_map
            .into_map(random_fourier)
            .map_err(|e| e.within("feature_map"))?;
        let (rows, cols) = (self.outputs as usize, self.features as usize);
        if rows.checked_mul(cols) != Some(self.weights.len()) {
            return Err(ArtifactError::BadCount {
                found: self.weights.len(),
                expected: rows.saturating_mul(cols),
                what: "outputs x features",
            }
            .within("weights"));
        }
        let weights = DMatrix::from_row_slice(rows, cols, &self.weights);
        LinearPolicy::new(feature_map, weights, space.clone())
            .map_err(|e| ArtifactError::from(e).within("weights"))
    }
}

impl<R> FeatureMapArtifact<R> {
    fn into_map(
        self,
        random_fourier: &mut impl FnMut(R, usize) -> Result<FeatureMap, ArtifactError>,
    ) -> Result<FeatureMap, ArtifactError> {
        let input_dim = self.input_dim as usize;
        let map = match self.basis {
            Basis::Identity => FeatureMap::new(&FeatureMapSpec::Identity, input_dim)?,
            Basis::Polynomial { degree } => {
                FeatureMap::new(&FeatureMapSpec::Polynomial { degree }, input_dim)?
            }
            Basis::RandomFourier(r) => random_fourier(r, input_dim)?,
        };
        let standardization = match (self.input_mean.is_empty(), self.input_scale.is_empty()) {
            (true, true) => None,
            _ => Some(
                Standardization::new(self.input_mean, self.input_scale)
                    .map_err(|e| ArtifactError::from(e).within("input_scale"))?,
            ),
        };
        map.with_standardization(standardization)
            .map_err(|e| ArtifactError::from(e).within("input_mean"))
    }
}

impl From<&Dense> for DenseArtifact {
    fn from(layer: &Dense) -> Self {
        DenseArtifact {
            inputs: layer.inputs() as u32,
            outputs: layer.outputs() as u32,
            weights: layer.weights_row_major(),
            bias: layer.bias().as_slice().to_vec(),
        }
    }
}

impl TryFrom<DenseArtifact> for Dense {
    type Error = ArtifactError;

    fn try_from(layer: DenseArtifact) -> Result<Self, ArtifactError> {
        Ok(Dense::from_row_major(
            layer.outputs as usize,
            layer.inputs as usize,
            &layer.weights,
            &layer.bias,
        )?)
    }
}

/// Each layer read in turn, an error naming `field[k]`.
fn layers(list: Vec<DenseArtifact>, field: &str) -> Result<Vec<Dense>, ArtifactError> {
    list.into_iter()
        .enumerate()
        .map(|(k, layer)| Dense::try_from(layer).map_err(|e| e.within(&format!("{field}[{k}]"))))
        .collect()
}

impl From<&Mlp> for MlpArtifact {
    fn from(mlp: &Mlp) -> Self {
        MlpArtifact {
            layers: mlp.layers().iter().map(DenseArtifact::from).collect(),
            input_mean: mlp.input_mean().to_vec(),
            input_scale: mlp.input_scale().to_vec(),
        }
    }
}

impl TryFrom<MlpArtifact> for Mlp {
    type Error = ArtifactError;

    fn try_from(mlp: MlpArtifact) -> Result<Self, ArtifactError> {
        let layers = layers(mlp.layers, "layers")?;
        Mlp::from_layers(layers, mlp.input_mean, mlp.input_scale)
            .map_err(|e| ArtifactError::from(e).within("layers"))
    }
}

impl From<&Cnn> for CnnArtifact {
    fn from(cnn: &Cnn) -> Self {
        let config = cnn.config();
        let (first, more) = cnn
            .hidden_layers()
            .split_first()
            .expect("a CNN has at least one dense layer (CnnConfig::geometry)");
        let numbers = |values: &[usize]| values.iter().map(|&v| v as u32).collect();
        CnnArtifact {
            height: config.height as u32,
            width: config.width as u32,
            extra: config.extra as u32,
            kernels: numbers(&config.kernels),
            strides: numbers(&config.strides),
            conv: cnn.conv_layers().iter().map(DenseArtifact::from).collect(),
            hidden: DenseArtifact::from(first),
            output: DenseArtifact::from(cnn.output_layer()),
            extra_mean: cnn.extra_mean().to_vec(),
            extra_scale: cnn.extra_scale().to_vec(),
            channels: config.image_channels as u32,
            frames: config.frames as u32,
            more_hidden: more.iter().map(DenseArtifact::from).collect(),
        }
    }
}

impl TryFrom<CnnArtifact> for Cnn {
    type Error = ArtifactError;

    fn try_from(cnn: CnnArtifact) -> Result<Self, ArtifactError> {
        let convolutions = cnn.conv.len();
        for (field, values) in [("kernels", &cnn.kernels), ("strides", &cnn.strides)] {
            if values.len() != convolutions {
                return Err(ArtifactError::BadCount {
                    found: values.len(),
                    expected: convolutions,
                    what: "one per convolution",
                }
                .within(field));
            }
        }
        let conv = layers(cnn.conv, "conv")?;
        let mut hidden = vec![Dense::try_from(cnn.hidden).map_err(|e| e.within("hidden"))?];
        hidden.extend(layers(cnn.more_hidden, "more_hidden")?);
        let output = Dense::try_from(cnn.output).map_err(|e| e.within("output"))?;
        let numbers = |values: &[u32]| values.iter().map(|&v| v as usize).collect();
        let config = CnnConfig {
            height: cnn.height as usize,
            width: cnn.width as usize,
            image_channels: cnn.channels.max(1) as usize,
            frames: cnn.frames.max(1) as usize,
            extra: cnn.extra as usize,
            channels: conv.iter().map(Dense::outputs).collect(),
            kernels: numbers(&cnn.kernels),
            strides: numbers(&cnn.strides),
            dense: hidden.iter().map(Dense::outputs).collect(),
        };
        Cnn::from_parts(
            config,
            conv,
            hidden,
            output,
            cnn.extra_mean,
            cnn.extra_scale,
        )
        .map_err(|e| ArtifactError::from(e).within("conv"))
    }
}

impl From<&ActionSpace> for SpaceArtifact {
    fn from(space: &ActionSpace) -> Self {
        match space {
            ActionSpace::Continuous { low, high } => SpaceArtifact::Continuous {
                low: low.clone(),
                high: high.clone(),
            },
            ActionSpace::Discrete { n } => SpaceArtifact::Discrete { n: *n },
            ActionSpace::MultiDiscrete { nvec } => {
                SpaceArtifact::MultiDiscrete { nvec: nvec.clone() }
            }
        }
    }
}

impl From<SpaceArtifact> for ActionSpace {
    fn from(space: SpaceArtifact) -> Self {
        match space {
            SpaceArtifact::Continuous { low, high } => ActionSpace::Continuous { low, high },
            SpaceArtifact::Discrete { n } => ActionSpace::Discrete { n },
            SpaceArtifact::MultiDiscrete { nvec } => ActionSpace::MultiDiscrete { nvec },
        }
    }
}
