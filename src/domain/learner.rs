//! What a run asks of its learner: the learner kind and its settings, and the feature map of
//! the linear learners. Plain data with the checks that need nothing but the numbers; the
//! learners themselves are in `learn`.

use serde::{Deserialize, Serialize};

use super::error::FieldError;

#[cfg(doc)]
use super::limits::{MAX_POLYNOMIAL_INPUTS, MAX_RANDOM_FEATURES};

/// The ridge penalty λ used when a client does not choose one.
///
/// Statistics are sums (not means), so λ = 1 acts like one pseudo-observation pulling each
/// weight toward zero: strong enough to keep the very first refits (a handful of labels, fewer
/// than the feature dimension) well posed, and negligible once thousands of labels are in.
pub const DEFAULT_RIDGE_LAMBDA: f64 = 1.0;

/// Which learner a run uses, as chosen by the client when it creates the run.
///
/// Serialized with a `kind` tag, e.g. `{"kind":"ridge","lambda":1.0}` or
/// `{"kind":"logistic","l2":0.001,"epochs":200,"learning_rate":1.0,"seed":0}`. Missing fields
/// take their defaults: `lambda` = [`DEFAULT_RIDGE_LAMBDA`] (1.0) and the fields of
/// [`LogisticConfig::default`]; `standardize` unset takes the run's default
/// ([`RunSpec::default_standardize`](super::RunSpec::default_standardize)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LearnerSpec {
    /// Ridge regression on the features, refit from sufficient statistics; the natural choice
    /// for continuous actions (and usable for discrete ones as one-hot regression).
    Ridge {
        /// Penalty λ of `(ΦᵀΦ + λI)⁻¹ΦᵀY`; must be finite and above zero.
        #[serde(default = "default_ridge_lambda")]
        lambda: f64,
        /// Standardise each observation value by a mean and scale fitted on D before the
        /// feature map; `None` (unset) takes the run's default.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        standardize: Option<bool>,
    },
    /// Multinomial logistic regression; the natural choice for discrete actions.
    Logistic(LogisticConfig),
    /// A multilayer perceptron trained with Adam, either action kind.
    Mlp(NeuralConfig),
    /// A small CNN over an image observation, either action kind.
    Cnn(NeuralConfig),
}

fn default_ridge_lambda() -> f64 {
    DEFAULT_RIDGE_LAMBDA
}

impl LearnerSpec {
    /// The learner a run gets when its spec names none, on every transport: ridge regression
    /// for continuous actions, logistic regression for discrete and multi-discrete ones.
    pub fn natural_for(space: &super::ActionSpace) -> Self {
        match space {
            super::ActionSpace::Continuous { .. } => LearnerSpec::default(),
            super::ActionSpace::Discrete { .. } | super::ActionSpace::MultiDiscrete { .. } => {
                LearnerSpec::Logistic(LogisticConfig::default())
            }
        }
    }
}

impl Default for LearnerSpec {
    /// Ridge with λ = [`DEFAULT_RIDGE_LAMBDA`].
    fn default() -> Self {
        LearnerSpec::Ridge {
            lambda: DEFAULT_RIDGE_LAMBDA,
            standardize: None,
        }
    }
}

impl LearnerSpec {
    /// Whether the learner is a neural network (MLP or CNN).
    pub fn is_neural(&self) -> bool {
        matches!(self, LearnerSpec::Mlp(_) | LearnerSpec::Cnn(_))
    }

    /// Ridge with penalty `lambda` and the run's default standardisation.
    pub fn ridge(lambda: f64) -> Self {
        LearnerSpec::Ridge {
            lambda,
            standardize: None,
        }
    }

    /// The linear learners' `standardize` as the spec says it (`None`: unset, or a network,
    /// which normalises its inputs itself).
    pub fn standardize(&self) -> Option<bool> {
        match self {
            LearnerSpec::Ridge { standardize, .. } => *standardize,
            LearnerSpec::Logistic(config) => config.standardize,
            LearnerSpec::Mlp(_) | LearnerSpec::Cnn(_) => None,
        }
    }

    /// Sets the linear learners' `standardize`; networks have none and are left as they are.
    pub fn set_standardize(&mut self, value: Option<bool>) {
        match self {
            LearnerSpec::Ridge { standardize, .. } => *standardize = value,
            LearnerSpec::Logistic(config) => config.standardize = value,
            LearnerSpec::Mlp(_) | LearnerSpec::Cnn(_) => {}
        }
    }

    /// Checks the numbers in the spec up front, so a bad choice is refused when a run is created
    /// rather than at its first refit. Whether the learner suits the action space is
    /// [`RunSpec::validate`](super::RunSpec::validate)'s to say.
    pub fn validate(&self) -> Result<(), LearnerError> {
        match self {
            LearnerSpec::Ridge { lambda, .. } => check_lambda(*lambda),
            LearnerSpec::Logistic(config) => config.validate(),
            LearnerSpec::Mlp(config) | LearnerSpec::Cnn(config) => config.validate(),
        }
    }
}

/// λ must be finite and above zero, or (ΦᵀΦ + λI) may not be invertible.
fn check_lambda(lambda: f64) -> Result<(), LearnerError> {
    if lambda.is_finite() && lambda > 0.0 {
        Ok(())
    } else {
        Err(LearnerError::Lambda(lambda))
    }
}

/// A learner setting that cannot work ([`LearnerSpec::validate`]); each variant holds the value
/// and [`field`](LearnerError::field) names the setting.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LearnerError {
    /// Ridge's λ is zero, negative or not finite, so (ΦᵀΦ + λI) may not be invertible.
    #[error("ridge lambda is {0}; it must be a finite number above zero")]
    Lambda(f64),
    /// Logistic regression's l2 is negative or not finite.
    #[error("logistic l2 is {0}; it must be a finite number, zero or above")]
    LogisticL2(f64),
    /// Logistic regression's first step length is zero, negative or not finite.
    #[error("logistic learning_rate is {0}; it must be a finite number above zero")]
    LogisticLearningRate(f64),
    /// A network's hidden widths: more than 8 layers, or a layer of 0 or more than 4096 units.
    #[error("hidden {0:?}: at most 8 layers of 1 to 4096 units")]
    Hidden(Vec<usize>),
    /// A network's epochs per fit outside 1..=1000.
    #[error("epochs is {0}; it must be in 1..=1000")]
    Epochs(u32),
    /// A network's minibatch size outside 1..=65536.
    #[error("batch_size is {0}; it must be in 1..=65536")]
    BatchSize(usize),
    /// A network's Adam learning rate is zero, negative or not finite.
    #[error("learning_rate is {0}; it must be a positive finite number")]
    LearningRate(f32),
}

impl LearnerError {
    /// The setting at fault, as the spec's learner names it.
    pub fn field(&self) -> &'static str {
        match self {
            LearnerError::Lambda(_) => "lambda",
            LearnerError::LogisticL2(_) => "l2",
            LearnerError::LogisticLearningRate(_) | LearnerError::LearningRate(_) => {
                "learning_rate"
            }
            LearnerError::Hidden(_) => "hidden",
            LearnerError::Epochs(_) => "epochs",
            LearnerError::BatchSize(_) => "batch_size",
        }
    }
}

/// Settings of multinomial logistic regression (`learn::logistic::fit_logistic`).
///
/// Serialized as a plain object; missing fields take their default values:
/// `l2` = 1e-3, `epochs` = 200, `learning_rate` = 1.0, `seed` = 0, `class_weighted` = false,
/// `standardize` unset (the run's default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LogisticConfig {
    /// Strength of the (l2/2)‖W‖² penalty on every weight, bias included; finite and ≥ 0.
    /// Keeps the weights finite on separable data (which DAgger datasets often are) and the
    /// problem strongly convex. The default 1e-3 is light next to the mean cross-entropy.
    pub l2: f64,
    /// Maximum number of L-BFGS iterations; each is one full pass over the data (plus one per
    /// halved step, which is rare). 0 returns the starting weights unchanged. Default 200,
    /// which is far more than a well-scaled problem needs: the fit usually stops earlier on the
    /// gradient tolerance (max |∂f/∂W| ≤ 1e-6).
    pub epochs: usize,
    /// The first trial step length, along the negative gradient, whenever L-BFGS has no
    /// curvature memory (the first iteration, or after a reset). Later steps start at 1, the
    /// natural quasi-Newton step. Steps are halved until the objective decreases enough, so any
    /// finite value above zero is safe; default 1.0.
    pub learning_rate: f64,
    /// Reserved for stochastic variants (sample shuffling, mini-batches). The current fit is
    /// full-batch and draws no random numbers, so the result does not depend on the seed;
    /// default 0.
    pub seed: u64,
    /// Weigh each sample by the inverse frequency of its class in the data (w_c = N / (C·n_c)),
    /// so that rare actions count as much as common ones; default false.
    pub class_weighted: bool,
    /// Standardise each observation value by a mean and scale fitted on D before the feature
    /// map; `None` (unset) takes the run's default.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub standardize: Option<bool>,
}

impl Default for LogisticConfig {
    fn default() -> Self {
        LogisticConfig {
            l2: 1e-3,
            epochs: 200,
            learning_rate: 1.0,
            seed: 0,
            class_weighted: false,
            standardize: None,
        }
    }
}

impl LogisticConfig {
    /// Checks that `l2` is finite and ≥ 0 and `learning_rate` is finite and > 0.
    pub fn validate(&self) -> Result<(), LearnerError> {
        if !(self.l2.is_finite() && self.l2 >= 0.0) {
            return Err(LearnerError::LogisticL2(self.l2));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(LearnerError::LogisticLearningRate(self.learning_rate));
        }
        Ok(())
    }
}

/// Settings of the MLP and CNN learners. Serialized as a plain object; missing fields take
/// the defaults: hidden [256, 256], 10 epochs per fit, minibatches of 64, learning rate 1e-3,
/// no class weighting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NeuralConfig {
    /// MLP hidden layer widths (ReLU); the CNN's layers are fixed (see `learn::cnn`).
    pub hidden: Vec<usize>,
    /// Passes over the fit's data per refit (each refit warm-starts from the last version).
    pub epochs: u32,
    pub batch_size: usize,
    pub learning_rate: f32,
    /// Discrete actions: weigh each sample by the inverse frequency of its class in the data,
    /// so rare actions (a hard brake) are not drowned by common ones.
    pub class_weighted: bool,
    /// CNN: the observation starts with an image of height × width pixels, row-major; the
    /// values after it are extra features (for `track`'s image option, the speed).
    pub image_height: usize,
    pub image_width: usize,
    /// CNN: channels of one frame, last (gymnasium's H × W × C); 0 means 1 (grayscale).
    pub image_channels: usize,
    /// CNN: frames the worker stacks, oldest first (gymnasium's `FrameStackObservation`), so
    /// the image is k × H × W × C values; 0 means 1 (no stack).
    pub frame_stack: usize,
    /// CNN: the convolutions in order; empty means [`DEFAULT_CNN_CONV`].
    pub conv: Vec<ConvLayerSpec>,
    /// CNN: widths of the hidden dense layers after the convolutions; empty means [64].
    pub dense: Vec<usize>,
}

/// One valid (unpadded) convolution of the CNN learner: `filters` square kernels of side
/// `kernel`, moved `stride` pixels at a time along both axes, then ReLU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvLayerSpec {
    pub filters: usize,
    pub kernel: usize,
    pub stride: usize,
}

/// The CNN's convolutions when a spec names none: 8 filters 5×5 stride 2, then 16 filters 3×3
/// stride 2 (the network every run had before the layers could be chosen).
pub const DEFAULT_CNN_CONV: [ConvLayerSpec; 2] = [
    ConvLayerSpec {
        filters: 8,
        kernel: 5,
        stride: 2,
    },
    ConvLayerSpec {
        filters: 16,
        kernel: 3,
        stride: 2,
    },
];

/// The CNN's hidden dense widths when a spec names none.
pub const DEFAULT_CNN_DENSE: [usize; 1] = [64];

/// Limits of a CNN spec: convolutions, filters, kernel side, stride, dense layers, channels and
/// frames.
pub const MAX_CNN_CONV_LAYERS: usize = 6;
pub const MAX_CNN_FILTERS: usize = 512;
pub const MAX_CNN_KERNEL: usize = 16;
pub const MAX_CNN_STRIDE: usize = 8;
pub const MAX_CNN_DENSE_LAYERS: usize = 4;
pub const MAX_IMAGE_CHANNELS: usize = 64;
pub const MAX_FRAME_STACK: usize = 16;

impl Default for NeuralConfig {
    fn default() -> Self {
        NeuralConfig {
            hidden: vec![256, 256],
            epochs: 10,
            batch_size: 64,
            learning_rate: 1e-3,
            class_weighted: false,
            image_height: 0,
            image_width: 0,
            image_channels: 0,
            frame_stack: 0,
            conv: Vec::new(),
            dense: Vec::new(),
        }
    }
}

impl NeuralConfig {
    /// Checks the hidden widths, epochs, minibatch size and learning rate.
    pub fn validate(&self) -> Result<(), LearnerError> {
        if self.hidden.len() > 8 || self.hidden.iter().any(|&h| h == 0 || h > 4096) {
            return Err(LearnerError::Hidden(self.hidden.clone()));
        }
        if self.epochs == 0 || self.epochs > 1000 {
            return Err(LearnerError::Epochs(self.epochs));
        }
        if self.batch_size == 0 || self.batch_size > 65_536 {
            return Err(LearnerError::BatchSize(self.batch_size));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(LearnerError::LearningRate(self.learning_rate));
        }
        Ok(())
    }

    /// Channels of one image frame (C ≥ 1).
    pub fn channels(&self) -> usize {
        self.image_channels.max(1)
    }

    /// Frames in the stack (k ≥ 1).
    pub fn frames(&self) -> usize {
        self.frame_stack.max(1)
    }

    /// The CNN's convolutions, the defaults when the spec names none.
    pub fn conv_layers(&self) -> Vec<ConvLayerSpec> {
        if self.conv.is_empty() {
            DEFAULT_CNN_CONV.to_vec()
        } else {
            self.conv.clone()
        }
    }

    /// The CNN's hidden dense widths, the defaults when the spec names none.
    pub fn dense_widths(&self) -> Vec<usize> {
        if self.dense.is_empty() {
            DEFAULT_CNN_DENSE.to_vec()
        } else {
            self.dense.clone()
        }
    }

    /// The CNN's image: k × `image_height` × `image_width` × C values at the start of an
    /// observation of `observation_dim` values (the rest are extra features); checks the image
    /// settings and the layers' limits. Returns the image's value count. Errors name the field
    /// under `learner.` (`learner.conv[1].kernel`).
    pub fn image_values(&self, observation_dim: usize) -> Result<usize, FieldError> {
        let field =
            |name: &str, message: String| FieldError::new(format!("learner.{name}"), message);
        let limits = [
            ("image_channels", self.image_channels, MAX_IMAGE_CHANNELS),
            ("frame_stack", self.frame_stack, MAX_FRAME_STACK),
        ];
        for (name, value, max) in limits {
            if value > max {
                return Err(field(name, format!("is {value}; at most {max}")));
            }
        }
        if self.conv.len() > MAX_CNN_CONV_LAYERS {
            return Err(field(
                "conv",
                format!(
                    "has {} layers; at most {MAX_CNN_CONV_LAYERS}",
                    self.conv.len()
                ),
            ));
        }
        for (i, layer) in self.conv.iter().enumerate() {
            let checks = [
                ("filters", layer.filters, MAX_CNN_FILTERS),
                ("kernel", layer.kernel, MAX_CNN_KERNEL),
                ("stride", layer.stride, MAX_CNN_STRIDE),
            ];
            for (name, value, max) in checks {
                if value == 0 || value > max {
                    return Err(field(
                        &format!("conv[{i}].{name}"),
                        format!("is {value}; it must be in 1..={max}"),
                    ));
                }
            }
        }
        if self.dense.len() > MAX_CNN_DENSE_LAYERS {
            return Err(field(
                "dense",
                format!(
                    "has {} layers; at most {MAX_CNN_DENSE_LAYERS}",
                    self.dense.len()
                ),
            ));
        }
        if let Some(i) = self.dense.iter().position(|&d| d == 0 || d > 4096) {
            return Err(field(
                &format!("dense[{i}]"),
                format!("is {}; it must be in 1..=4096", self.dense[i]),
            ));
        }
        let values = [self.image_width, self.channels(), self.frames()]
            .iter()
            .fold(self.image_height, |n, &m| n.saturating_mul(m));
        if values == 0 || values > observation_dim {
            return Err(field(
                "image_height",
                format!(
                    "frame_stack x image_height x image_width x image_channels = {} x {} x {} x {} = {values} values must be between 1 and observation_dim {observation_dim}",
                    self.frames(),
                    self.image_height,
                    self.image_width,
                    self.channels()
                ),
            ));
        }
        Ok(values)
    }
}

/// What feature map a run wants, as the client writes it.
///
/// Serialized with a `kind` tag: `{"kind":"identity"}`,
/// `{"kind":"random_fourier","features":256,"bandwidth":1.0,"seed":7}` or
/// `{"kind":"polynomial","degree":2}` (`degree` may be left out).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum FeatureMapSpec {
    /// φ(x) = [x, 1].
    #[default]
    Identity,
    /// φ(x) = [x, 1, √(2/D)·cos(Ωx + b)] with D = `features` random frequencies of kernel
    /// bandwidth σ = `bandwidth`, drawn from `seed`.
    RandomFourier {
        /// D, the number of cosine features (a run allows 1 ..= [`MAX_RANDOM_FEATURES`]).
        features: usize,
        /// σ, the length scale of the approximated Gaussian kernel exp(−‖x−y‖²/(2σ²)); finite
        /// and above zero. Larger values give smoother policies.
        bandwidth: f64,
        /// Seed of the ChaCha8 generator that draws the frequencies and phases.
        seed: u64,
    },
    /// φ(x) = [x, 1, x₁x₁, x₁x₂, …, x₁xₙ, x₂x₂, …, xₙxₙ]: every product xᵢxⱼ with i ≤ j, for
    /// observations of at most [`MAX_POLYNOMIAL_INPUTS`] values.
    Polynomial {
        /// The degree; only 2 is offered.
        #[serde(default = "default_polynomial_degree")]
        degree: u32,
    },
}

/// The one polynomial degree offered.
pub const POLYNOMIAL_DEGREE: u32 = 2;

fn default_polynomial_degree() -> u32 {
    POLYNOMIAL_DEGREE
}

impl FeatureMapSpec {
    /// The length of φ(x) for observations of `input_dim` values: n + 1 for the identity,
    /// n + 1 + D for random Fourier features, n + 1 + n(n + 1)/2 for the polynomial.
    pub fn dim(&self, input_dim: usize) -> usize {
        let extra = match *self {
            FeatureMapSpec::Identity => 0,
            FeatureMapSpec::RandomFourier { features, .. } => features,
            FeatureMapSpec::Polynomial { .. } => polynomial_terms(input_dim),
        };
        input_dim.saturating_add(1).saturating_add(extra)
    }
}

/// n(n + 1)/2, the products xᵢxⱼ (i ≤ j) of a degree-2 polynomial map on n inputs.
pub fn polynomial_terms(input_dim: usize) -> usize {
    input_dim.saturating_mul(input_dim.saturating_add(1)) / 2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learner_spec_serde_uses_kind_tag_and_defaults() {
        let ridge: LearnerSpec = serde_json::from_str(r#"{"kind":"ridge"}"#).expect("valid json");
        assert_eq!(ridge, LearnerSpec::ridge(1.0));
        let text = serde_json::to_string(&ridge).expect("serializable");
        assert_eq!(
            text, r#"{"kind":"ridge","lambda":1.0}"#,
            "unset stays unset"
        );
        let on: LearnerSpec =
            serde_json::from_str(r#"{"kind":"ridge","standardize":true}"#).expect("valid json");
        assert_eq!(on.standardize(), Some(true));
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
        let off: LearnerSpec =
            serde_json::from_str(r#"{"kind":"logistic","standardize":false}"#).expect("valid json");
        assert_eq!(off.standardize(), Some(false));
    }

    #[test]
    fn polynomial_spec_serde_and_dimension() {
        let spec: FeatureMapSpec =
            serde_json::from_str(r#"{"kind":"polynomial"}"#).expect("valid json");
        assert_eq!(spec, FeatureMapSpec::Polynomial { degree: 2 });
        assert_eq!(
            serde_json::to_string(&spec).expect("serializable"),
            r#"{"kind":"polynomial","degree":2}"#
        );
        // n + 1 + n(n + 1)/2.
        assert_eq!(spec.dim(3), 3 + 1 + 6);
        assert_eq!(FeatureMapSpec::Identity.dim(3), 4);
    }

    #[test]
    fn learner_spec_validate_rejects_bad_numbers() {
        assert!(LearnerSpec::default().validate().is_ok());
        assert_eq!(
            LearnerSpec::ridge(0.0).validate(),
            Err(LearnerError::Lambda(0.0))
        );
        let bad = LearnerSpec::Logistic(LogisticConfig {
            learning_rate: -1.0,
            ..LogisticConfig::default()
        });
        let err = bad.validate().expect_err("a negative step");
        assert_eq!(err, LearnerError::LogisticLearningRate(-1.0));
        assert_eq!(err.field(), "learning_rate");
        let bad = LearnerSpec::Mlp(NeuralConfig {
            epochs: 0,
            ..NeuralConfig::default()
        });
        assert_eq!(bad.validate(), Err(LearnerError::Epochs(0)));
    }
}
