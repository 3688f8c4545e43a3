//! The learners of DAgger: how labeled steps become a policy.
//!
//! DAgger repeatedly asks an expert to label the states the current policy visits, adds those
//! labels to one growing dataset, and refits. This module holds the pure computation behind that
//! loop, with no I/O and no threads, so it can be tested exactly and run anywhere:
//!
//! - [`features`]: turns an observation into a feature vector φ(x) (identity with bias, or random
//!   Fourier features that let a linear model fit smooth non-linear policies);
//! - [`ridge`]: ridge regression kept as sufficient statistics (ΦᵀΦ, ΦᵀY), so a refit after every
//!   new batch of labels costs the same no matter how large the dataset has grown; used for
//!   continuous actions;
//! - [`logistic`]: multinomial logistic (softmax) regression for discrete actions;
//! - [`policy`]: the published policy, a weight matrix over a feature map, which anyone holding
//!   it can evaluate.
//!
//! All arithmetic is `f64`; observations arrive as `&[f32]` because that is what the wire
//! carries.

pub mod adam;
pub mod beta;
pub mod cnn;
pub mod features;
pub mod logistic;
pub mod mlp;
pub mod model;
pub mod neural;
pub mod online;
pub mod policy;
pub mod ridge;

pub use features::{FeatureMap, FeatureMapSpec, MAX_RANDOM_FEATURES, MAX_RANDOM_FOURIER_WEIGHTS};
pub use logistic::{fit_logistic, LogisticConfig};
pub use policy::LinearPolicy;
pub use ridge::{RidgeStats, DEFAULT_RIDGE_LAMBDA};

use serde::{Deserialize, Serialize};

/// Everything that can go wrong while building features, fitting or assembling a policy.
///
/// Each message names the offending quantity and, where it helps, the value that was expected,
/// so that an error passed back to a client tells it what to fix.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LearnError {
    /// A feature map specification or its stored parts cannot describe a usable map.
    #[error("invalid feature map: {0}")]
    InvalidFeatureMap(String),
    /// Two things that must agree in size do not (a vector length, a matrix dimension).
    #[error("{what}: expected {expected}, found {found}")]
    ShapeMismatch {
        /// Which quantity has the wrong size, in words.
        what: &'static str,
        /// The size it must have.
        expected: usize,
        /// The size it has.
        found: usize,
    },
    /// The ridge penalty is zero, negative, or not a finite number.
    #[error("ridge lambda is {0}; it must be a finite number above zero")]
    InvalidLambda(f64),
    /// The regularised Gram matrix could not be factorised; with λ > 0 this only happens when the
    /// accumulated statistics hold non-finite values or are astronomically large.
    #[error(
        "the regularised Gram matrix ΦᵀΦ + λI is not positive definite (are there non-finite or huge feature values?)"
    )]
    NotPositiveDefinite,
    /// Some input or result holds NaN or an infinity.
    #[error("{0} contains a value that is not a finite number")]
    NonFinite(&'static str),
    /// Serialized ridge statistics are truncated, too long, or not ridge statistics at all.
    #[error("malformed ridge statistics bytes: {0}")]
    MalformedBytes(String),
    /// A discrete label names a class that does not exist.
    #[error("label {label} of sample {index} is not below the {classes} classes")]
    LabelOutOfRange {
        /// Row of the offending sample.
        index: usize,
        /// The label it carries.
        label: u32,
        /// How many classes there are.
        classes: usize,
    },
    /// A fit was asked for with no samples (or with all sample weights zero).
    #[error("no training data: {0}")]
    EmptyData(&'static str),
    /// A per-sample weight is negative or not finite.
    #[error(
        "weight {weight} of sample {index} is invalid; weights must be finite and not negative"
    )]
    InvalidWeight {
        /// Row of the offending sample.
        index: usize,
        /// The weight it carries.
        weight: f64,
    },
    /// A learner or policy configuration value is out of range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
}

/// Which learner a run uses, as chosen by the client when it creates the run.
///
/// Serialized with a `kind` tag, e.g. `{"kind":"ridge","lambda":1.0}` or
/// `{"kind":"logistic","l2":0.001,"epochs":200,"learning_rate":1.0,"seed":0}`. Missing fields
/// take their defaults: `lambda` = [`DEFAULT_RIDGE_LAMBDA`] (1.0) and the fields of
/// [`LogisticConfig::default`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LearnerSpec {
    /// Ridge regression on the features, refit from sufficient statistics; the natural choice
    /// for continuous actions (and usable for discrete ones as one-hot regression).
    Ridge {
        /// Penalty λ of `(ΦᵀΦ + λI)⁻¹ΦᵀY`; must be finite and above zero.
        #[serde(default = "default_ridge_lambda")]
        lambda: f64,
    },
    /// Multinomial logistic regression; the natural choice for discrete actions.
    Logistic(LogisticConfig),
    /// A multilayer perceptron trained with Adam, either action kind.
    Mlp(neural::NeuralConfig),
    /// A small CNN over an image observation, either action kind.
    Cnn(neural::NeuralConfig),
}

fn default_ridge_lambda() -> f64 {
    DEFAULT_RIDGE_LAMBDA
}

impl Default for LearnerSpec {
    /// Ridge with λ = [`DEFAULT_RIDGE_LAMBDA`].
    fn default() -> Self {
        LearnerSpec::Ridge {
            lambda: DEFAULT_RIDGE_LAMBDA,
        }
    }
}

impl LearnerSpec {
    /// Whether the learner is a neural network (MLP or CNN).
    pub fn is_neural(&self) -> bool {
        matches!(self, LearnerSpec::Mlp(_) | LearnerSpec::Cnn(_))
    }

    /// Checks the numbers in the spec up front, so a bad choice is refused when a run is created
    /// rather than at its first refit.
    pub fn validate(&self) -> Result<(), LearnError> {
        match self {
            LearnerSpec::Ridge { lambda } => ridge::check_lambda(*lambda),
            LearnerSpec::Logistic(config) => config.validate(),
            LearnerSpec::Mlp(config) | LearnerSpec::Cnn(config) => {
                config.validate().map_err(LearnError::InvalidConfig)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learner_spec_serde_uses_kind_tag_and_defaults() {
        let ridge: LearnerSpec = serde_json::from_str(r#"{"kind":"ridge"}"#).expect("valid json");
        assert_eq!(ridge, LearnerSpec::Ridge { lambda: 1.0 });
        let logistic: LearnerSpec =
            serde_json::from_str(r#"{"kind":"logistic","l2":0.5}"#).expect("valid json");
        assert_eq!(
            logistic,
            LearnerSpec::Logistic(LogisticConfig {
                l2: 0.5,
                ..LogisticConfig::default()
            })
        );
        let text = serde_json::to_string(&logistic).expect("serializable");
        assert!(text.contains(r#""kind":"logistic""#));
        let back: LearnerSpec = serde_json::from_str(&text).expect("round trip");
        assert_eq!(back, logistic);
    }

    #[test]
    fn learner_spec_validate_rejects_bad_numbers() {
        assert!(LearnerSpec::default().validate().is_ok());
        assert!(LearnerSpec::Ridge { lambda: 0.0 }.validate().is_err());
        let bad = LearnerSpec::Logistic(LogisticConfig {
            learning_rate: -1.0,
            ..LogisticConfig::default()
        });
        assert!(bad.validate().is_err());
    }
}
