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
//!   it can evaluate;
//! - [`linear`]: one linear part fit on a set of labeled states, with sample and class weights;
//! - [`bootstrap`]: the Poisson resample each ensemble member fits on;
//! - [`mlp`], [`cnn`], [`adam`], [`neural`]: the neural learners and their optimiser; [`beta`]:
//!   PPO's Beta-distribution policy; [`model`]: a published version's structure and parts.
//!
//! All arithmetic is `f64`; observations arrive as `&[f32]` because that is what the wire
//! carries.

pub mod adam;
pub mod beta;
pub mod bootstrap;
pub mod cnn;
pub mod features;
pub mod linear;
pub mod logistic;
pub mod minibatch_logistic;
pub mod mlp;
pub mod model;
pub mod neural;
pub mod online;
pub mod policy;
pub mod ridge;
pub mod scores;

pub use features::{FeatureMap, MAX_RANDOM_FOURIER_WEIGHTS};
pub use logistic::fit_logistic;
pub use policy::LinearPolicy;
pub use ridge::RidgeStats;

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
