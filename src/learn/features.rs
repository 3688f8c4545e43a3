//! Feature maps φ(x): what the linear learners actually see of an observation.
//!
//! A linear model on the raw observation can only draw straight decision boundaries and flat
//! regression surfaces. Random Fourier features (Rahimi & Recht, 2007) approximate a Gaussian
//! kernel with a fixed random projection, and a degree-2 polynomial map adds every product of
//! two inputs, so the same cheap linear learners (ridge, softmax) can fit non-linear policies
//! while keeping the sufficient-statistics trick of ridge.
//!
//! Every map keeps the (standardised) observation and a constant 1 at the front, so the linear
//! part and the bias are always available to the learner. With z the observation, or its
//! standardisation z = (x − μ) ⊙ c when the map carries one (below):
//!
//! - identity with bias: φ(x) = [z₁, …, zₙ, 1], dimension n + 1;
//! - random Fourier: φ(x) = [z₁, …, zₙ, 1, s·cos(ω₁·z + b₁), …, s·cos(ω_D·z + b_D)],
//!   s = √(2/D), dimension n + 1 + D;
//! - polynomial of degree 2: φ(x) = [z₁, …, zₙ, 1, z₁z₁, z₁z₂, …, z₁zₙ, z₂z₂, …, zₙzₙ] (every
//!   zᵢzⱼ with i ≤ j, i the outer index), dimension n + 1 + n(n + 1)/2.
//!
//! Input standardisation: a map may carry a mean μ and a scale c per input, fitted on the
//! run's data (c = 1/σ, σ the population standard deviation; 1 for an input that does not
//! vary), and then every evaluator replaces x by z = (x − μ) ⊙ c, in f64, before the map.
//! Random Fourier features need it most: their bandwidth is one length for every input, so an
//! input in the hundreds next to one in hundredths leaves the kernel blind to one of them.
//!
//! A [`FeatureMapSpec`] is what a client asks for; a [`FeatureMap`] is the built map holding the
//! concrete frequencies and phases (and the standardisation), so a published policy carries
//! everything needed to evaluate it without re-running the random number generator.

use std::f64::consts::PI;

use nalgebra::DVector;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{StandardNormal, Uniform};
use serde::{Deserialize, Serialize};

use super::mlp::InputStats;
use super::LearnError;
use crate::domain::learner::{polynomial_terms, POLYNOMIAL_DEGREE};
use crate::domain::limits::MAX_POLYNOMIAL_INPUTS;
use crate::domain::FeatureMapSpec;

/// Largest number of random Fourier features a spec may ask for; a guard against a client
/// request that would exhaust memory.
pub const MAX_RANDOM_FEATURES: usize = 65_536;

/// Largest size of the frequency matrix (features × input dimension), 16 Mi values = 128 MiB;
/// the same guard for wide observations.
pub const MAX_RANDOM_FOURIER_WEIGHTS: usize = 1 << 24;

/// A standard deviation at or below this is an input that does not vary in the data: it is
/// centred but not scaled (scale 1), so that a later value off the constant is not blown up.
pub const MIN_STANDARD_DEVIATION: f64 = 1e-6;

/// A built feature map: the spec turned into concrete numbers (the RFF frequencies and phases),
/// and the input standardisation if the map has one, so a policy carries everything needed to
/// evaluate it.
///
/// Serde validates shapes on deserialization, so a map read back from storage is as usable as
/// one built by [`FeatureMap::new`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "FeatureMapRepr", into = "FeatureMapRepr")]
pub struct FeatureMap {
    input_dim: usize,
    basis: Basis,
    standardization: Option<Standardization>,
}

/// What the map computes from the (standardised) observation after [z, 1].
#[derive(Debug, Clone, PartialEq)]
enum Basis {
    Identity,
    RandomFourier(RandomFourier),
    /// Every zᵢzⱼ, i ≤ j.
    Polynomial,
}

/// The concrete numbers of a random Fourier map.
#[derive(Debug, Clone, PartialEq)]
struct RandomFourier {
    /// Ω, `features` rows × `input_dim` columns, row-major: row k is ωₖ.
    omega: Vec<f64>,
    /// b, one phase per feature.
    phase: Vec<f64>,
    /// s, the factor in front of every cosine (√(2/D) when built from a spec).
    scale: f64,
}

/// The input standardisation z = (x − mean) ⊙ scale of a feature map, one mean and one scale
/// per input, all finite, no scale zero.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "StandardizationRepr")]
pub struct Standardization {
    mean: Vec<f64>,
    scale: Vec<f64>,
}

#[derive(Deserialize)]
struct StandardizationRepr {
    mean: Vec<f64>,
    scale: Vec<f64>,
}

impl TryFrom<StandardizationRepr> for Standardization {
    type Error = LearnError;

    fn try_from(repr: StandardizationRepr) -> Result<Self, LearnError> {
        Standardization::new(repr.mean, repr.scale)
    }
}

impl Standardization {
    /// z = (x − mean) ⊙ scale. Errors: no values, lengths that differ, a value not finite or a
    /// scale of zero.
    pub fn new(mean: Vec<f64>, scale: Vec<f64>) -> Result<Self, LearnError> {
        check_input_dim(mean.len())?;
        if scale.len() != mean.len() {
            return Err(LearnError::ShapeMismatch {
                what: "standardisation scale (one per mean)",
                expected: mean.len(),
                found: scale.len(),
            });
        }
        if !mean.iter().all(|v| v.is_finite()) {
            return Err(LearnError::NonFinite("standardisation mean"));
        }
        if !scale.iter().all(|v| v.is_finite() && *v != 0.0) {
            return Err(LearnError::InvalidFeatureMap(
                "every standardisation scale must be finite and not zero".into(),
            ));
        }
        Ok(Standardization { mean, scale })
    }

    /// The standardisation of the observations `stats` has seen: their mean, and scale 1/σ
    /// with σ the population standard deviation (1 where σ ≤ [`MIN_STANDARD_DEVIATION`]).
    /// `None` when it has seen none.
    pub fn fit(stats: &InputStats) -> Option<Self> {
        let (mean, deviation) = stats.mean_and_deviation()?;
        let scale = deviation
            .iter()
            .map(|&sigma| {
                if sigma > MIN_STANDARD_DEVIATION {
                    1.0 / sigma
                } else {
                    1.0
                }
            })
            .collect();
        Standardization::new(mean, scale).ok()
    }

    /// μ, one per input.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// c, one per input: z = (x − μ) ⊙ c.
    pub fn scale(&self) -> &[f64] {
        &self.scale
    }

    /// n, the inputs it standardises.
    pub fn len(&self) -> usize {
        self.mean.len()
    }

    /// Never true: a standardisation has at least one input.
    pub fn is_empty(&self) -> bool {
        self.mean.is_empty()
    }
}

/// The stored form of a [`FeatureMap`], with a `kind` tag like the spec.
#[derive(Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum FeatureMapRepr {
    Identity {
        input_dim: usize,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        standardization: Option<Standardization>,
    },
    RandomFourier {
        input_dim: usize,
        omega: Vec<f64>,
        phase: Vec<f64>,
        scale: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        standardization: Option<Standardization>,
    },
    Polynomial {
        input_dim: usize,
        degree: u32,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        standardization: Option<Standardization>,
    },
}

impl TryFrom<FeatureMapRepr> for FeatureMap {
    type Error = LearnError;

    fn try_from(repr: FeatureMapRepr) -> Result<Self, LearnError> {
        let (map, standardization) = match repr {
            FeatureMapRepr::Identity {
                input_dim,
                standardization,
            } => (
                FeatureMap::new(&FeatureMapSpec::Identity, input_dim)?,
                standardization,
            ),
            FeatureMapRepr::RandomFourier {
                input_dim,
                omega,
                phase,
                scale,
                standardization,
            } => (
                FeatureMap::from_random_fourier_parts(input_dim, omega, phase, scale)?,
                standardization,
            ),
            FeatureMapRepr::Polynomial {
                input_dim,
                degree,
                standardization,
            } => (
                FeatureMap::new(&FeatureMapSpec::Polynomial { degree }, input_dim)?,
                standardization,
            ),
        };
        map.with_standardization(standardization)
    }
}

impl From<FeatureMap> for FeatureMapRepr {
    fn from(map: FeatureMap) -> Self {
        let (input_dim, standardization) = (map.input_dim, map.standardization);
        match map.basis {
            Basis::Identity => FeatureMapRepr::Identity {
                input_dim,
                standardization,
            },
            Basis::RandomFourier(rff) => FeatureMapRepr::RandomFourier {
                input_dim,
                omega: rff.omega,
                phase: rff.phase,
                scale: rff.scale,
                standardization,
            },
            Basis::Polynomial => FeatureMapRepr::Polynomial {
                input_dim,
                degree: POLYNOMIAL_DEGREE,
                standardization,
            },
        }
    }
}

/// a·b in f64 with eight partial sums s_r = Σ a_j b_j over j ≡ r (mod 8), j below the last
/// multiple of 8, added as ((s₀ + s₁) + (s₂ + s₃)) + ((s₄ + s₅) + (s₆ + s₇)), plus the in-order sum
/// of the remaining products. The Python client sums the same way, so its actions are bit-equal.
///
/// One running sum makes every multiply-add wait for the previous one; eight independent ones
/// let the processor overlap them (and use its vector lanes), which makes random Fourier
/// features, dominated by these dot products, about twice as fast to compute. The result
/// differs from an in-order sum only by rounding.
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    const LANES: usize = 8;
    // -0.0 is the identity of addition (0.0 + -0.0 would turn a negative zero positive).
    let mut partial = [-0.0f64; LANES];
    let (a_chunks, b_chunks) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f64 = a_chunks
        .remainder()
        .iter()
        .zip(b_chunks.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (ca, cb) in a_chunks.zip(b_chunks) {
        for r in 0..LANES {
            partial[r] += ca[r] * cb[r];
        }
    }
    let [p0, p1, p2, p3, p4, p5, p6, p7] = partial;
    ((p0 + p1) + (p2 + p3)) + ((p4 + p5) + (p6 + p7)) + tail
}

fn check_input_dim(input_dim: usize) -> Result<(), LearnError> {
    if input_dim == 0 {
        return Err(LearnError::InvalidFeatureMap(
            "the observation dimension is 0; observations need at least one value".into(),
        ));
    }
    Ok(())
}

impl FeatureMap {
    /// Builds the map a spec describes for observations of `input_dim` values.
    ///
    /// For random Fourier features the numbers are drawn from
    /// `ChaCha8Rng::seed_from_u64(seed)` in this order: first all of Ω row by row
    /// (ω₁₁, ω₁₂, …, ω₁ₙ, ω₂₁, …), each ωₖⱼ = z/σ with z from `rand_distr::StandardNormal`;
    /// then all phases b₁ … b_D from `rand_distr::Uniform::new(0, 2π)`. The draw is only
    /// reproducible with the same crate versions (rand 0.8, rand_distr 0.4); other clients
    /// should use [`FeatureMap::random_fourier_parts`] rather than re-drawing.
    ///
    /// The map has no standardisation; [`with_standardization`](Self::with_standardization)
    /// gives it one.
    ///
    /// Errors: `input_dim` = 0, `features` = 0 or above [`MAX_RANDOM_FEATURES`], a frequency
    /// matrix above [`MAX_RANDOM_FOURIER_WEIGHTS`] values, `bandwidth` ≤ 0 or not finite; a
    /// polynomial degree other than 2, or on more than [`MAX_POLYNOMIAL_INPUTS`] inputs.
    pub fn new(spec: &FeatureMapSpec, input_dim: usize) -> Result<Self, LearnError> {
        check_input_dim(input_dim)?;
        match *spec {
            FeatureMapSpec::Identity => Ok(FeatureMap {
                input_dim,
                basis: Basis::Identity,
                standardization: None,
            }),
            FeatureMapSpec::Polynomial { degree } => {
                if degree != POLYNOMIAL_DEGREE {
                    return Err(LearnError::InvalidFeatureMap(format!(
                        "polynomial degree {degree} is not offered; the polynomial map has degree {POLYNOMIAL_DEGREE}"
                    )));
                }
                if input_dim > MAX_POLYNOMIAL_INPUTS {
                    return Err(LearnError::InvalidFeatureMap(format!(
                        "a degree-2 polynomial map on {input_dim} inputs would make {} products; it takes at most {MAX_POLYNOMIAL_INPUTS} inputs",
                        polynomial_terms(input_dim)
                    )));
                }
                Ok(FeatureMap {
                    input_dim,
                    basis: Basis::Polynomial,
                    standardization: None,
                })
            }
            FeatureMapSpec::RandomFourier {
                features,
                bandwidth,
                seed,
            } => {
                if features == 0 {
                    return Err(LearnError::InvalidFeatureMap(
                        "random Fourier features need at least 1 feature, got 0".into(),
                    ));
                }
                if features > MAX_RANDOM_FEATURES {
                    return Err(LearnError::InvalidFeatureMap(format!(
                        "{features} random Fourier features requested, at most {MAX_RANDOM_FEATURES} allowed"
                    )));
                }
                let weights = features
                    .checked_mul(input_dim)
                    .filter(|&w| w <= MAX_RANDOM_FOURIER_WEIGHTS)
                    .ok_or_else(|| {
                        LearnError::InvalidFeatureMap(format!(
                            "{features} features × {input_dim} inputs exceeds {MAX_RANDOM_FOURIER_WEIGHTS} frequency values"
                        ))
                    })?;
                if !(bandwidth.is_finite() && bandwidth > 0.0) {
                    return Err(LearnError::InvalidFeatureMap(format!(
                        "bandwidth is {bandwidth}; it must be a finite number above zero"
                    )));
                }
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let omega: Vec<f64> = (0..weights)
                    .map(|_| rng.sample::<f64, _>(StandardNormal) / bandwidth)
                    .collect();
                let uniform = Uniform::new(0.0, 2.0 * PI).expect("0 < 2π");
                let phase: Vec<f64> = (0..features).map(|_| rng.sample(uniform)).collect();
                let scale = (2.0 / features as f64).sqrt();
                Ok(FeatureMap {
                    input_dim,
                    basis: Basis::RandomFourier(RandomFourier {
                        omega,
                        phase,
                        scale,
                    }),
                    standardization: None,
                })
            }
        }
    }

    /// n, the number of values an observation must have.
    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    /// The length of φ(x): n + 1 for identity, n + 1 + D for random Fourier features,
    /// n + 1 + n(n + 1)/2 for the polynomial.
    pub fn dim(&self) -> usize {
        self.input_dim
            + 1
            + match &self.basis {
                Basis::Identity => 0,
                Basis::RandomFourier(r) => r.phase.len(),
                Basis::Polynomial => polynomial_terms(self.input_dim),
            }
    }

    /// The same map with `standardization` in place of its own (`None`: none).
    ///
    /// Errors: a standardisation of another number of inputs than the map's.
    pub fn with_standardization(
        &self,
        standardization: Option<Standardization>,
    ) -> Result<FeatureMap, LearnError> {
        if let Some(s) = &standardization {
            if s.len() != self.input_dim {
                return Err(LearnError::ShapeMismatch {
                    what: "standardisation inputs (the feature map's input dimension)",
                    expected: self.input_dim,
                    found: s.len(),
                });
            }
        }
        Ok(FeatureMap {
            input_dim: self.input_dim,
            basis: self.basis.clone(),
            standardization,
        })
    }

    /// The input standardisation, if the map has one.
    pub fn standardization(&self) -> Option<&Standardization> {
        self.standardization.as_ref()
    }

    /// Whether this is the degree-2 polynomial map.
    pub fn is_polynomial(&self) -> bool {
        matches!(self.basis, Basis::Polynomial)
    }

    /// Whether the two maps compute the same φ from the same standardised input z: the same
    /// input dimension and basis (the same random Fourier numbers), whatever their
    /// standardisations.
    pub fn same_basis(&self, other: &FeatureMap) -> bool {
        self.input_dim == other.input_dim && self.basis == other.basis
    }

    /// Writes φ(obs) into `out` without allocating; this is the hot path of acting and of
    /// accumulating statistics.
    ///
    /// z is `obs` widened to `f64`, or with a standardisation zⱼ = (xⱼ − μⱼ)·cⱼ in f64 (the
    /// subtraction, then the product). Then out = [z₁, …, zₙ, 1] followed by
    /// s·cos(ω₁·z + b₁), …, s·cos(ω_D·z + b_D), each ωₖ·z summed in f64 (in eight interleaved
    /// partial sums, see [`dot`]) and then bₖ added; or by z₁z₁, z₁z₂, …, zₙzₙ.
    ///
    /// `obs.len()` must be [`input_dim`](Self::input_dim) and `out.len()` must be
    /// [`dim`](Self::dim); this is checked in debug builds only (release builds panic on a
    /// too-short slice and ignore extra values).
    pub fn apply_into(&self, obs: &[f32], out: &mut [f64]) {
        debug_assert_eq!(obs.len(), self.input_dim, "observation length");
        debug_assert_eq!(out.len(), self.dim(), "feature buffer length");
        let n = self.input_dim;
        let (head, tail) = out.split_at_mut(n + 1);
        match &self.standardization {
            None => {
                for (o, &x) in head.iter_mut().zip(&obs[..n]) {
                    *o = f64::from(x);
                }
            }
            Some(s) => {
                for (((o, &x), &mean), &scale) in
                    head.iter_mut().zip(&obs[..n]).zip(&s.mean).zip(&s.scale)
                {
                    *o = (f64::from(x) - mean) * scale;
                }
            }
        }
        head[n] = 1.0;
        let z = &head[..n];
        match &self.basis {
            Basis::Identity => {}
            Basis::RandomFourier(rff) => {
                for ((o, row), &b) in tail
                    .iter_mut()
                    .zip(rff.omega.chunks_exact(n))
                    .zip(&rff.phase)
                {
                    *o = rff.scale * (dot(row, z) + b).cos();
                }
            }
            Basis::Polynomial => {
                let mut products = tail.iter_mut();
                for (i, &zi) in z.iter().enumerate() {
                    // z first: zip stops on it without taking one more output slot.
                    for (&zj, o) in z[i..].iter().zip(products.by_ref()) {
                        *o = zi * zj;
                    }
                }
            }
        }
    }

    /// φ(obs) as a fresh vector; see [`apply_into`](Self::apply_into) for the formula.
    pub fn apply(&self, obs: &[f32]) -> DVector<f64> {
        let mut out = DVector::zeros(self.dim());
        self.apply_into(obs, out.as_mut_slice());
        out
    }

    /// The concrete numbers of a random Fourier map, borrowed, for the wire format:
    /// `Some((omega, phase, scale))` where `omega` is row-major with D rows (one per feature)
    /// and n columns, `phase` has D values and `scale` is s. `None` for the identity and the
    /// polynomial map.
    pub fn random_fourier_parts(&self) -> Option<(&[f64], &[f64], f64)> {
        match &self.basis {
            Basis::RandomFourier(r) => Some((r.omega.as_slice(), r.phase.as_slice(), r.scale)),
            Basis::Identity | Basis::Polynomial => None,
        }
    }

    /// Rebuilds a random Fourier map from the numbers of
    /// [`random_fourier_parts`](Self::random_fourier_parts), e.g. received from a client.
    ///
    /// Errors: `input_dim` = 0, no phases, more than [`MAX_RANDOM_FEATURES`] phases,
    /// `omega.len()` ≠ D·n, or any value (including `scale`) not finite.
    pub fn from_random_fourier_parts(
        input_dim: usize,
        omega: Vec<f64>,
        phase: Vec<f64>,
        scale: f64,
    ) -> Result<Self, LearnError> {
        check_input_dim(input_dim)?;
        let features = phase.len();
        if features == 0 {
            return Err(LearnError::InvalidFeatureMap(
                "random Fourier parts have no phases, so no features".into(),
            ));
        }
        if features > MAX_RANDOM_FEATURES {
            return Err(LearnError::InvalidFeatureMap(format!(
                "{features} random Fourier features given, at most {MAX_RANDOM_FEATURES} allowed"
            )));
        }
        let expected = features.checked_mul(input_dim).ok_or_else(|| {
            LearnError::InvalidFeatureMap("features × input dimension overflows".into())
        })?;
        if omega.len() != expected {
            return Err(LearnError::ShapeMismatch {
                what: "random Fourier omega length (features × input dimension)",
                expected,
                found: omega.len(),
            });
        }
        if !omega.iter().all(|v| v.is_finite()) {
            return Err(LearnError::NonFinite("random Fourier omega"));
        }
        if !phase.iter().all(|v| v.is_finite()) {
            return Err(LearnError::NonFinite("random Fourier phase"));
        }
        if !scale.is_finite() {
            return Err(LearnError::NonFinite("random Fourier scale"));
        }
        Ok(FeatureMap {
            input_dim,
            basis: Basis::RandomFourier(RandomFourier {
                omega,
                phase,
                scale,
            }),
            standardization: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rff(features: usize, bandwidth: f64, seed: u64) -> FeatureMapSpec {
        FeatureMapSpec::RandomFourier {
            features,
            bandwidth,
            seed,
        }
    }

    #[test]
    fn identity_appends_bias() {
        let map = FeatureMap::new(&FeatureMapSpec::Identity, 3).expect("valid spec");
        assert_eq!(map.input_dim(), 3);
        assert_eq!(map.dim(), 4);
        assert!(map.random_fourier_parts().is_none());
        let phi = map.apply(&[1.5, -2.0, 0.25]);
        assert_eq!(phi.as_slice(), &[1.5, -2.0, 0.25, 1.0]);
    }

    #[test]
    fn same_seed_same_map_different_seed_different_map() {
        let a = FeatureMap::new(&rff(16, 0.7, 42), 3).expect("valid spec");
        let b = FeatureMap::new(&rff(16, 0.7, 42), 3).expect("valid spec");
        let c = FeatureMap::new(&rff(16, 0.7, 43), 3).expect("valid spec");
        assert_eq!(a, b);
        assert_ne!(a, c);
        let obs = [0.3f32, -1.2, 2.0];
        assert_eq!(a.apply(&obs), b.apply(&obs));
        assert_ne!(a.apply(&obs), c.apply(&obs));
    }

    #[test]
    fn rff_dimension_and_draw_statistics() {
        let (n, d, sigma) = (4, 2000, 0.5);
        let map = FeatureMap::new(&rff(d, sigma, 1), n).expect("valid spec");
        assert_eq!(map.dim(), n + 1 + d);
        let (omega, phase, scale) = map.random_fourier_parts().expect("rff map");
        assert_eq!(omega.len(), d * n);
        assert_eq!(phase.len(), d);
        assert!((scale - (2.0 / d as f64).sqrt()).abs() < 1e-15);
        // ω ~ N(0, 1/σ²): the sample variance should be near 4 (8000 draws, ±5%).
        let var = omega.iter().map(|w| w * w).sum::<f64>() / omega.len() as f64;
        assert!((var - 1.0 / (sigma * sigma)).abs() < 0.2, "variance {var}");
        assert!(phase.iter().all(|&b| (0.0..2.0 * PI).contains(&b)));
    }

    #[test]
    fn rff_approximates_gaussian_kernel() {
        // φ_rff(x)·φ_rff(y) ≈ exp(−‖x−y‖²/(2σ²)) for large D.
        let map = FeatureMap::new(&rff(4000, 1.0, 9), 2).expect("valid spec");
        let (x, y) = ([0.2f32, -0.4], [0.9f32, 0.1]);
        let (px, py) = (map.apply(&x), map.apply(&y));
        let k: f64 = px.rows(3, 4000).dot(&py.rows(3, 4000));
        let d2 = (0.7f64).powi(2) + (0.5f64).powi(2);
        let exact = (-d2 / 2.0).exp();
        assert!((k - exact).abs() < 0.05, "approx {k} exact {exact}");
    }

    #[test]
    fn parts_round_trip() {
        let map = FeatureMap::new(&rff(8, 2.0, 5), 3).expect("valid spec");
        let (omega, phase, scale) = map.random_fourier_parts().expect("rff map");
        let back = FeatureMap::from_random_fourier_parts(3, omega.to_vec(), phase.to_vec(), scale)
            .expect("valid parts");
        assert_eq!(back, map);
        // Shape and value checks.
        assert!(matches!(
            FeatureMap::from_random_fourier_parts(3, omega[..23].to_vec(), phase.to_vec(), scale),
            Err(LearnError::ShapeMismatch {
                expected: 24,
                found: 23,
                ..
            })
        ));
        assert!(FeatureMap::from_random_fourier_parts(3, vec![], vec![], scale).is_err());
        assert!(FeatureMap::from_random_fourier_parts(0, vec![], vec![1.0], scale).is_err());
        let mut nan_phase = phase.to_vec();
        nan_phase[0] = f64::NAN;
        assert!(
            FeatureMap::from_random_fourier_parts(3, omega.to_vec(), nan_phase, scale).is_err()
        );
    }

    #[test]
    fn hand_computed_rff_matches_apply() {
        // D = 2, n = 2, s = √(2/2) = 1.
        let omega = vec![0.5, -1.0, 2.0, 0.25];
        let phase = vec![0.1, 3.0];
        let map = FeatureMap::from_random_fourier_parts(2, omega, phase, 1.0).expect("valid parts");
        let x = [0.5f32, -2.0];
        let z1 = 0.5 * 0.5 + (-1.0) * (-2.0) + 0.1; // 2.35
        let z2 = 2.0 * 0.5 + 0.25 * (-2.0) + 3.0; // 3.5
        let expected = [0.5, -2.0, 1.0, f64::cos(z1), f64::cos(z2)];
        let phi = map.apply(&x);
        assert_eq!(map.dim(), 5);
        for (a, b) in phi.iter().zip(expected) {
            assert!((a - b).abs() < 1e-15, "{a} vs {b}");
        }
        // The spec-built map uses s = √(2/D) too.
        let built = FeatureMap::new(&rff(2, 1.0, 3), 2).expect("valid spec");
        let (o, p, s) = built.random_fourier_parts().expect("rff map");
        assert_eq!(s, 1.0);
        let phi = built.apply(&x);
        for k in 0..2 {
            let z = o[2 * k] * 0.5 + o[2 * k + 1] * -2.0 + p[k];
            assert!((phi[3 + k] - s * z.cos()).abs() < 1e-15);
        }
    }

    #[test]
    fn bad_specs_are_rejected() {
        assert!(FeatureMap::new(&rff(0, 1.0, 0), 2).is_err());
        assert!(FeatureMap::new(&rff(4, 0.0, 0), 2).is_err());
        assert!(FeatureMap::new(&rff(4, -1.0, 0), 2).is_err());
        assert!(FeatureMap::new(&rff(4, f64::NAN, 0), 2).is_err());
        assert!(FeatureMap::new(&rff(4, f64::INFINITY, 0), 2).is_err());
        assert!(FeatureMap::new(&rff(MAX_RANDOM_FEATURES + 1, 1.0, 0), 2).is_err());
        assert!(FeatureMap::new(&FeatureMapSpec::Identity, 0).is_err());
    }

    fn poly() -> FeatureMapSpec {
        FeatureMapSpec::Polynomial { degree: 2 }
    }

    #[test]
    fn polynomial_appends_every_product_once() {
        let map = FeatureMap::new(&poly(), 3).expect("valid spec");
        assert!(map.is_polynomial());
        assert_eq!(map.dim(), 3 + 1 + 6);
        assert!(map.random_fourier_parts().is_none());
        let phi = map.apply(&[2.0, -3.0, 0.5]);
        // [x, 1, x1x1, x1x2, x1x3, x2x2, x2x3, x3x3]
        assert_eq!(
            phi.as_slice(),
            &[2.0, -3.0, 0.5, 1.0, 4.0, -6.0, 1.0, 9.0, -1.5, 0.25]
        );
        let one = FeatureMap::new(&poly(), 1).expect("valid spec");
        assert_eq!(one.apply(&[3.0]).as_slice(), &[3.0, 1.0, 9.0]);
    }

    #[test]
    fn polynomial_limits_are_clear_errors() {
        assert!(FeatureMap::new(&poly(), MAX_POLYNOMIAL_INPUTS).is_ok());
        let err = FeatureMap::new(&poly(), MAX_POLYNOMIAL_INPUTS + 1)
            .expect_err("too wide")
            .to_string();
        assert!(
            err.contains("257 inputs") && err.contains("at most 256"),
            "{err}"
        );
        let err = FeatureMap::new(&FeatureMapSpec::Polynomial { degree: 3 }, 2)
            .expect_err("degree 3")
            .to_string();
        assert!(err.contains("degree 3"), "{err}");
    }

    fn standardization(mean: &[f64], scale: &[f64]) -> Standardization {
        Standardization::new(mean.to_vec(), scale.to_vec()).expect("valid")
    }

    #[test]
    fn standardisation_comes_before_every_basis() {
        let s = standardization(&[1.0, -2.0], &[0.5, 4.0]);
        let x = [3.0f32, -1.75];
        // z = (x − μ) ⊙ c = [1, 1]
        let z = [1.0, 1.0];
        let identity = FeatureMap::new(&FeatureMapSpec::Identity, 2)
            .and_then(|m| m.with_standardization(Some(s.clone())))
            .expect("valid");
        assert_eq!(identity.apply(&x).as_slice(), &[z[0], z[1], 1.0]);
        let polynomial = FeatureMap::new(&poly(), 2)
            .and_then(|m| m.with_standardization(Some(s.clone())))
            .expect("valid");
        assert_eq!(
            polynomial.apply(&x).as_slice(),
            &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
        );
        // Random Fourier features of x standardised are those of z unstandardised.
        let plain = FeatureMap::new(&rff(16, 0.8, 4), 2).expect("valid");
        let standardised = plain.with_standardization(Some(s)).expect("valid");
        assert!(standardised.same_basis(&plain));
        assert_ne!(standardised, plain);
        assert_eq!(standardised.apply(&x), plain.apply(&[1.0, 1.0]));
        assert!(plain
            .with_standardization(None)
            .expect("valid")
            .standardization()
            .is_none());
    }

    #[test]
    fn a_standardisation_must_fit_the_map_and_be_finite() {
        let map = FeatureMap::new(&FeatureMapSpec::Identity, 3).expect("valid");
        assert!(map
            .with_standardization(Some(standardization(&[0.0, 0.0], &[1.0, 1.0])))
            .is_err());
        assert!(Standardization::new(vec![0.0], vec![0.0]).is_err());
        assert!(Standardization::new(vec![f64::NAN], vec![1.0]).is_err());
        assert!(Standardization::new(vec![0.0], vec![f64::INFINITY]).is_err());
        assert!(Standardization::new(vec![0.0, 1.0], vec![1.0]).is_err());
        assert!(Standardization::new(vec![], vec![]).is_err());
    }

    #[test]
    fn fitted_standardisation_is_the_mean_and_inverse_deviation() {
        let mut stats = InputStats::new(3);
        assert!(Standardization::fit(&stats).is_none(), "no data, none");
        // Input 0: 1000 ± 500; input 1: 0.001 ± 0.002; input 2 constant.
        for (a, b) in [(500.0f32, -0.001f32), (1500.0, 0.003)] {
            stats.add(&[a, b, 7.0]).expect("finite");
        }
        let s = Standardization::fit(&stats).expect("data");
        assert!((s.mean()[0] - 1000.0).abs() < 1e-9);
        assert!((s.mean()[1] - 0.001).abs() < 1e-9);
        assert_eq!(s.mean()[2], 7.0);
        assert!((s.scale()[0] - 1.0 / 500.0).abs() < 1e-12);
        assert!((s.scale()[1] - 500.0).abs() < 1e-3);
        // A constant input is centred, not scaled.
        assert_eq!(s.scale()[2], 1.0);
        let map = FeatureMap::new(&FeatureMapSpec::Identity, 3)
            .and_then(|m| m.with_standardization(Some(s)))
            .expect("valid");
        let phi = map.apply(&[500.0, 0.003, 8.0]);
        assert!((phi[0] + 1.0).abs() < 1e-9 && (phi[1] - 1.0).abs() < 1e-3);
        assert_eq!(phi[2], 1.0);
    }

    #[test]
    fn serde_round_trips_and_validates() {
        let spec: FeatureMapSpec = serde_json::from_str(
            r#"{"kind":"random_fourier","features":4,"bandwidth":1.5,"seed":3}"#,
        )
        .expect("valid json");
        assert_eq!(spec, rff(4, 1.5, 3));
        let map = FeatureMap::new(&spec, 2).expect("valid spec");
        let text = serde_json::to_string(&map).expect("serializable");
        let back: FeatureMap = serde_json::from_str(&text).expect("round trip");
        assert_eq!(back, map);
        let id = FeatureMap::new(&FeatureMapSpec::Identity, 5).expect("valid spec");
        let text = serde_json::to_string(&id).expect("serializable");
        assert_eq!(text, r#"{"kind":"identity","input_dim":5}"#);
        let bad =
            r#"{"kind":"random_fourier","input_dim":2,"omega":[1.0],"phase":[0.0],"scale":1.0}"#;
        assert!(serde_json::from_str::<FeatureMap>(bad).is_err());
        // Polynomial and standardised maps; a standardisation of the wrong length is refused.
        let standardised = FeatureMap::new(&poly(), 2)
            .and_then(|m| m.with_standardization(Some(standardization(&[1.0, 2.0], &[0.5, 0.25]))))
            .expect("valid");
        let text = serde_json::to_string(&standardised).expect("serializable");
        assert_eq!(
            text,
            r#"{"kind":"polynomial","input_dim":2,"degree":2,"standardization":{"mean":[1.0,2.0],"scale":[0.5,0.25]}}"#
        );
        let back: FeatureMap = serde_json::from_str(&text).expect("round trip");
        assert_eq!(back, standardised);
        let bad =
            r#"{"kind":"identity","input_dim":2,"standardization":{"mean":[1.0],"scale":[1.0]}}"#;
        assert!(serde_json::from_str::<FeatureMap>(bad).is_err());
    }
}
