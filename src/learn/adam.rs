//! The Adam optimiser, the two training losses, and the error type shared by [`super::mlp`] and
//! [`super::cnn`].
//!
//! - [`Adam`]: Adam (Kingma & Ba 2015) with bias correction of both moment estimates, and
//!   optional decoupled weight decay (AdamW, Loshchilov & Hutter 2019).
//! - [`loss_and_gradient`]: the loss of a minibatch of network outputs against [`Targets`], and
//!   its gradient with respect to those outputs, which the networks back-propagate:
//!   - continuous targets: mean squared error, L = (1/B) Σ_b ½‖y_b − ŷ_b‖²;
//!   - class labels: softmax cross-entropy, L = Σ_b w_b · (−log softmax(z_b)_{l_b}) / Σ_b w_b,
//!     where w_b is the weight of sample b's class (1 when no class weights are given).
//! - [`inverse_frequency_weights`]: class weights that make every class present in the data
//!   contribute equally to the cross-entropy.
//! - [`Trainer`]: minibatch Adam for any [`Trainable`] network (the MLP and the CNN).
//!
//! All arithmetic is `f32`; sums over a minibatch (the loss value) are accumulated in `f64`.
//!
//! The file is long for its unit tests (the lower third): the update rule, weight decay, both
//! losses with their gradients and class weights, and the batching, each checked next to the
//! code it checks.

use std::marker::PhantomData;

use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Everything that can go wrong while building, evaluating or training a network.
///
/// Each message names the quantity at fault and, where it helps, the value that was expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NnError {
    /// Two things that must agree in size do not (a vector length, a matrix dimension, a number
    /// of parameter tensors).
    #[error("{what}: expected {expected}, found {found}")]
    ShapeMismatch {
        /// Which quantity has the wrong size, in words.
        what: &'static str,
        /// The size it must have.
        expected: usize,
        /// The size it has.
        found: usize,
    },
    /// A network architecture or optimiser setting cannot be used; the message says which and
    /// why.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// Some input, parameter or result holds NaN or an infinity.
    #[error("{0} contains a value that is not a finite number")]
    NonFinite(&'static str),
    /// A class label is not below the number of network outputs.
    #[error("label {label} of sample {sample} is out of range: the network has {classes} outputs")]
    LabelOutOfRange {
        /// Row of the offending sample in the minibatch.
        sample: usize,
        /// The label given.
        label: u32,
        /// The number of classes (network outputs).
        classes: usize,
    },
    /// A class weight is negative or not a finite number.
    #[error("class weight of class {class} is {value}; it must be a finite number, zero or above")]
    InvalidClassWeight {
        /// The class whose weight is invalid.
        class: usize,
        /// The weight given.
        value: f32,
    },
    /// A minibatch, data set or list that needs at least one element has none.
    #[error("{0} is empty; at least one element is needed")]
    Empty(&'static str),
}

/// Settings of [`Adam`].
///
/// Serialized as a plain object; missing fields take their default values:
/// `learning_rate` = 1e-3, `beta1` = 0.9, `beta2` = 0.999, `epsilon` = 1e-8,
/// `weight_decay` = 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AdamConfig {
    /// Step size α; finite and > 0.
    pub learning_rate: f32,
    /// Decay rate β₁ of the first-moment (mean) estimate; in [0, 1).
    pub beta1: f32,
    /// Decay rate β₂ of the second-moment (uncentred variance) estimate; in [0, 1).
    pub beta2: f32,
    /// ε added to √v̂ in the denominator of the update, for numerical stability; finite and > 0.
    pub epsilon: f32,
    /// Decoupled weight decay λ (AdamW): every step also does θ ← θ − α·λ·θ, independently of
    /// the gradient. Applied to every parameter tensor, biases included. Finite and ≥ 0; 0 gives
    /// plain Adam.
    pub weight_decay: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            learning_rate: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            weight_decay: 0.0,
        }
    }
}

impl AdamConfig {
    /// Checks every setting against the range documented on its field.
    pub fn validate(&self) -> Result<(), NnError> {
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(NnError::InvalidConfig(format!(
                "Adam learning_rate is {}; it must be a finite number above zero",
                self.learning_rate
            )));
        }
        for (name, beta) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&beta) {
                return Err(NnError::InvalidConfig(format!(
                    "Adam {name} is {beta}; it must be at least 0 and below 1"
                )));
            }
        }
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return Err(NnError::InvalidConfig(format!(
                "Adam epsilon is {}; it must be a finite number above zero",
                self.epsilon
            )));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(NnError::InvalidConfig(format!(
                "Adam weight_decay is {}; it must be a finite number, zero or above",
                self.weight_decay
            )));
        }
        Ok(())
    }
}

/// Adam (Kingma & Ba 2015) with bias correction, over a fixed list of parameter tensors.
///
/// For each parameter θ with gradient g, step t (counting from 1) does
///
/// ```text
/// m ← β₁·m + (1 − β₁)·g          v ← β₂·v + (1 − β₂)·g²
/// m̂ = m / (1 − β₁ᵗ)              v̂ = v / (1 − β₂ᵗ)
/// θ ← θ − α·m̂ / (√v̂ + ε) − α·λ·θ
/// ```
///
/// where λ is the decoupled weight decay (0 by default). The moments and the step count are
/// serialized, so training can resume exactly where it stopped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    config: AdamConfig,
    /// First-moment estimate m, one vector per parameter tensor.
    first: Vec<Vec<f32>>,
    /// Second-moment estimate v, one vector per parameter tensor.
    second: Vec<Vec<f32>>,
    /// Number of steps taken so far (t).
    steps: u64,
}

impl Adam {
    /// An optimiser for tensors of the given sizes (number of scalars each), with zero moments
    /// and no steps taken. The configuration is validated by [`Adam::step`].
    pub fn new(config: AdamConfig, param_sizes: &[usize]) -> Self {
        Adam {
            config,
            first: param_sizes.iter().map(|&n| vec![0.0; n]).collect(),
            second: param_sizes.iter().map(|&n| vec![0.0; n]).collect(),
            steps: 0,
        }
    }

    /// The settings in use.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Replaces the settings (for example a lower learning rate for a warm-started fit); the
    /// moment estimates and step count are kept.
    pub fn set_config(&mut self, config: AdamConfig) {
        self.config = config;
    }

    /// Number of steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The sizes of the parameter tensors this optimiser was built for.
    pub fn param_sizes(&self) -> Vec<usize> {
        self.first.iter().map(Vec::len).collect()
    }

    /// One Adam step: updates every tensor of `params` in place from the matching tensor of
    /// `grads`.
    ///
    /// Fails, changing nothing, if the configuration is invalid, if the number or sizes of the
    /// tensors differ from those given to [`Adam::new`], or if a gradient is not finite.
    pub fn step(&mut self, params: &mut [&mut [f32]], grads: &[&[f32]]) -> Result<(), NnError> {
        self.config.validate()?;
        let tensors = self.first.len();
        for (what, found) in [
            ("number of parameter tensors", params.len()),
            ("number of gradient tensors", grads.len()),
        ] {
            if found != tensors {
                return Err(NnError::ShapeMismatch {
                    what,
                    expected: tensors,
                    found,
                });
            }
        }
        for ((p, g), m) in params.iter().zip(grads).zip(&self.first) {
            if p.len() != m.len() {
                return Err(NnError::ShapeMismatch {
                    what: "parameter tensor length",
                    expected: m.len(),
                    found: p.len(),
                });
            }
            if g.len() != m.len() {
                return Err(NnError::ShapeMismatch {
                    what: "gradient tensor length",
                    expected: m.len(),
                    found: g.len(),
                });
            }
            if !g.iter().all(|x| x.is_finite()) {
                return Err(NnError::NonFinite("gradient"));
            }
        }

        self.steps += 1;
        let AdamConfig {
            learning_rate: lr,
            beta1,
            beta2,
            epsilon,
            weight_decay,
        } = self.config;
        let t = self.steps as f64;
        let correction1 = (1.0 - f64::from(beta1).powf(t)) as f32;
        let correction2 = (1.0 - f64::from(beta2).powf(t)) as f32;
        let (inv1, inv2) = (1.0 / correction1, 1.0 / correction2);
        let decay = lr * weight_decay;
        for (((p, g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(&mut self.first)
            .zip(&mut self.second)
        {
            for (((p, &g), m), v) in p.iter_mut().zip(g.iter()).zip(m).zip(v) {
                *m = beta1 * *m + (1.0 - beta1) * g;
                *v = beta2 * *v + (1.0 - beta2) * g * g;
                let m_hat = *m * inv1;
                let v_hat = *v * inv2;
                *p -= lr * m_hat / (v_hat.sqrt() + epsilon) + decay * *p;
            }
        }
        Ok(())
    }
}

/// What a minibatch of network outputs is trained towards; one entry per row (sample).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Targets<'a> {
    /// Real-valued targets, batch × outputs; trained with mean squared error.
    Continuous(&'a DMatrix<f32>),
    /// One class label per sample, each below the number of outputs; trained with softmax
    /// cross-entropy. `class_weights`, if given, has one finite weight ≥ 0 per output.
    Classes {
        /// The class of each sample.
        labels: &'a [u32],
        /// Weight of each class in the loss (see [`inverse_frequency_weights`]); `None` weighs
        /// every sample equally.
        class_weights: Option<&'a [f32]>,
    },
    /// A multi-discrete action: one class per component, the outputs one block of
    /// `blocks[k]` scores per component, in order; trained with the sum over components of
    /// each block's softmax cross-entropy.
    MultiClasses {
        /// The number of classes of each component; they sum to the number of outputs.
        blocks: &'a [usize],
        /// Row-major, one row of `blocks.len()` classes per sample.
        labels: &'a [u32],
        /// One weight per output (each block's class weights side by side); `None` weighs
        /// every sample equally.
        class_weights: Option<&'a [f32]>,
    },
}

impl Targets<'_> {
    /// Number of samples (rows) the targets describe.
    pub fn len(&self) -> usize {
        match self {
            Targets::Continuous(y) => y.nrows(),
            Targets::Classes { labels, .. } => labels.len(),
            Targets::MultiClasses { blocks, labels, .. } => {
                labels.len().checked_div(blocks.len()).unwrap_or(0)
            }
        }
    }

    /// Whether the targets describe no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The targets of the given rows, in that order (indices must be in range).
    pub(super) fn select(&self, rows: &[usize]) -> OwnedTargets {
        match self {
            Targets::Continuous(y) => OwnedTargets::Continuous(y.select_rows(rows.iter())),
            Targets::Classes {
                labels,
                class_weights,
            } => OwnedTargets::Classes {
                labels: rows.iter().map(|&r| labels[r]).collect(),
                class_weights: class_weights.map(<[f32]>::to_vec),
            },
            Targets::MultiClasses {
                blocks,
                labels,
                class_weights,
            } => {
                let k = blocks.len();
                OwnedTargets::MultiClasses {
                    blocks: blocks.to_vec(),
                    labels: rows
                        .iter()
                        .flat_map(|&r| labels[r * k..(r + 1) * k].iter().copied())
                        .collect(),
                    class_weights: class_weights.map(<[f32]>::to_vec),
                }
            }
        }
    }
}

/// An owned copy of some [`Targets`], used for the minibatches of an epoch.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum OwnedTargets {
    Continuous(DMatrix<f32>),
    Classes {
        labels: Vec<u32>,
        class_weights: Option<Vec<f32>>,
    },
    MultiClasses {
        blocks: Vec<usize>,
        labels: Vec<u32>,
        class_weights: Option<Vec<f32>>,
    },
}

impl OwnedTargets {
    pub(super) fn as_targets(&self) -> Targets<'_> {
        match self {
            OwnedTargets::Continuous(y) => Targets::Continuous(y),
            OwnedTargets::Classes {
                labels,
                class_weights,
            } => Targets::Classes {
                labels,
                class_weights: class_weights.as_deref(),
            },
            OwnedTargets::MultiClasses {
                blocks,
                labels,
                class_weights,
            } => Targets::MultiClasses {
                blocks,
                labels,
                class_weights: class_weights.as_deref(),
            },
        }
    }
}

/// The loss of a minibatch of network outputs (batch × outputs, one row per sample) and its
/// gradient with respect to those outputs (same shape).
///
/// - [`Targets::Continuous`]: L = (1/B) Σ_b ½‖y_b − ŷ_b‖², gradient (ŷ − y)/B.
/// - [`Targets::Classes`]: with p_b = softmax(z_b) and sample weight w_b = class_weights\[l_b\]
///   (1 without class weights), L = Σ_b w_b·(−log p_b(l_b)) / W where W = Σ_b w_b, gradient
///   w_b·(p_b − e_{l_b}) / W. If every sample of the batch has weight 0, the loss and gradient
///   are 0. The softmax is computed stably (the row maximum is subtracted first).
/// - [`Targets::MultiClasses`]: the sum over components of that loss on each component's
///   block of outputs, and each block's gradient in its columns.
///
/// Fails if the batch is empty, if the targets do not match the outputs in shape, if a label is
/// out of range, if a class weight is negative or not finite, or if the outputs are not finite.
pub fn loss_and_gradient(
    outputs: &DMatrix<f32>,
    targets: &Targets,
) -> Result<(f32, DMatrix<f32>), NnError> {
    let batch = outputs.nrows();
    if batch == 0 {
        return Err(NnError::Empty("minibatch"));
    }
    if targets.len() != batch {
        return Err(NnError::ShapeMismatch {
            what: "number of targets (one per sample of the minibatch)",
            expected: batch,
            found: targets.len(),
        });
    }
    if !outputs.iter().all(|x| x.is_finite()) {
        return Err(NnError::NonFinite("network output"));
    }
    match *targets {
        Targets::Continuous(y) => squared_error(outputs, y),
        Targets::Classes {
            labels,
            class_weights,
        } => cross_entropy(outputs, labels, class_weights),
        Targets::MultiClasses {
            blocks,
            labels,
            class_weights,
        } => block_cross_entropy(outputs, blocks, labels, class_weights),
    }
}

/// Σₖ of the cross-entropy of each component's block of outputs, and its gradient.
fn block_cross_entropy(
    outputs: &DMatrix<f32>,
    blocks: &[usize],
    labels: &[u32],
    class_weights: Option<&[f32]>,
) -> Result<(f32, DMatrix<f32>), NnError> {
    let (batch, width) = outputs.shape();
    let total: usize = blocks.iter().sum();
    if total != width {
        return Err(NnError::ShapeMismatch {
            what: "network outputs (the components' classes in all)",
            expected: total,
            found: width,
        });
    }
    if labels.len() != batch * blocks.len() {
        return Err(NnError::ShapeMismatch {
            what: "multi-discrete labels (one per component and sample)",
            expected: batch * blocks.len(),
            found: labels.len(),
        });
    }
    if let Some(w) = class_weights {
        if w.len() != width {
            return Err(NnError::ShapeMismatch {
                what: "number of class weights (one per network output)",
                expected: width,
                found: w.len(),
            });
        }
    }
    let k = blocks.len();
    let mut loss = 0.0f32;
    let mut grad = DMatrix::zeros(batch, width);
    let mut start = 0;
    for (component, &classes) in blocks.iter().enumerate() {
        let block = outputs.columns(start, classes).into_owned();
        let block_labels: Vec<u32> = (0..batch).map(|b| labels[b * k + component]).collect();
        let weights = class_weights.map(|w| &w[start..start + classes]);
        let (block_loss, block_grad) = cross_entropy(&block, &block_labels, weights)?;
        loss += block_loss;
        grad.columns_mut(start, classes).copy_from(&block_grad);
        start += classes;
    }
    Ok((loss, grad))
}

/// ½ mean ‖z_b − y_b‖² and its gradient (z − y)/B.
fn squared_error(outputs: &DMatrix<f32>, y: &DMatrix<f32>) -> Result<(f32, DMatrix<f32>), NnError> {
    let (batch, classes) = outputs.shape();
    if y.ncols() != classes {
        return Err(NnError::ShapeMismatch {
            what: "columns of the continuous targets (one per network output)",
            expected: classes,
            found: y.ncols(),
        });
    }
    if !y.iter().all(|x| x.is_finite()) {
        return Err(NnError::NonFinite("continuous targets"));
    }
    let inv_batch = 1.0 / batch as f32;
    let mut sum = 0.0f64;
    let mut grad = outputs - y;
    for g in grad.iter_mut() {
        sum += f64::from(*g) * f64::from(*g);
        *g *= inv_batch;
    }
    Ok(((0.5 * sum / batch as f64) as f32, grad))
}

/// The class-weighted softmax cross-entropy and its gradient w_b (p_b − e_{l_b}) / Σ w,
/// computed stably (the row maximum subtracted first).
fn cross_entropy(
    outputs: &DMatrix<f32>,
    labels: &[u32],
    class_weights: Option<&[f32]>,
) -> Result<(f32, DMatrix<f32>), NnError> {
    let (batch, classes) = outputs.shape();
    if let Some(w) = class_weights {
        if w.len() != classes {
            return Err(NnError::ShapeMismatch {
                what: "number of class weights (one per network output)",
                expected: classes,
                found: w.len(),
            });
        }
        if let Some((class, &value)) = w
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
        {
            return Err(NnError::InvalidClassWeight { class, value });
        }
    }
    if let Some((sample, &label)) = labels
        .iter()
        .enumerate()
        .find(|(_, &l)| l as usize >= classes)
    {
        return Err(NnError::LabelOutOfRange {
            sample,
            label,
            classes,
        });
    }
    let weight_of = |label: u32| class_weights.map_or(1.0, |w| w[label as usize]);
    let total: f64 = labels.iter().map(|&l| f64::from(weight_of(l))).sum();
    let mut grad = DMatrix::zeros(batch, classes);
    if total <= 0.0 {
        return Ok((0.0, grad));
    }
    let mut loss = 0.0f64;
    let mut row = vec![0.0f32; classes];
    for (b, &label) in labels.iter().enumerate() {
        let w = weight_of(label);
        if w == 0.0 {
            continue;
        }
        for (j, r) in row.iter_mut().enumerate() {
            *r = outputs[(b, j)];
        }
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0f32;
        for r in row.iter_mut() {
            *r = (*r - max).exp();
            sum += *r;
        }
        let log_sum = sum.ln() + max;
        loss += f64::from(w) * f64::from(log_sum - outputs[(b, label as usize)]);
        let scale = (f64::from(w) / total) as f32;
        for (j, r) in row.iter().enumerate() {
            let indicator = if j == label as usize { 1.0 } else { 0.0 };
            grad[(b, j)] = scale * (r / sum - indicator);
        }
    }
    Ok(((loss / total) as f32, grad))
}

/// Class weights inversely proportional to class frequency: w_c = N / (C·n_c), where n_c is the
/// count of class c, N = Σ n_c, and C is the number of classes with n_c > 0; absent classes get
/// weight 0.
///
/// With these weights every present class contributes the same total weight N/C, and the
/// weights of the N samples still sum to N. All counts zero gives all weights zero.
pub fn inverse_frequency_weights(counts: &[u64]) -> Vec<f32> {
    let total: u64 = counts.iter().sum();
    let present = counts.iter().filter(|&&n| n > 0).count();
    counts
        .iter()
        .map(|&n| {
            if n == 0 {
                0.0
            } else {
                (total as f64 / (present as f64 * n as f64)) as f32
            }
        })
        .collect()
}

/// The sample indices 0..n in a uniformly random order (Fisher–Yates), cut into consecutive
/// minibatches of `batch_size` (the last one may be smaller). Fails if `batch_size` is 0.
pub fn shuffled_batches<R: Rng + ?Sized>(
    n: usize,
    batch_size: usize,
    rng: &mut R,
) -> Result<Vec<Vec<usize>>, NnError> {
    if batch_size == 0 {
        return Err(NnError::InvalidConfig(
            "batch size is 0; it must be at least 1".to_string(),
        ));
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(rng);
    Ok(order.chunks(batch_size).map(<[usize]>::to_vec).collect())
}

/// One epoch of minibatch training: shuffles the rows of `x` (samples) and `targets`, and calls
/// `step` on each minibatch of `batch_size` rows. Returns the mean of the minibatch losses,
/// weighted by minibatch size (the loss over the epoch, each batch measured before its step).
pub(super) fn run_epoch<R: Rng + ?Sized>(
    x: &DMatrix<f32>,
    targets: &Targets,
    batch_size: usize,
    rng: &mut R,
    mut step: impl FnMut(&DMatrix<f32>, Targets) -> Result<f32, NnError>,
) -> Result<f32, NnError> {
    let n = x.nrows();
    if n == 0 {
        return Err(NnError::Empty("training set"));
    }
    if targets.len() != n {
        return Err(NnError::ShapeMismatch {
            what: "number of targets (one per training sample)",
            expected: n,
            found: targets.len(),
        });
    }
    let mut sum = 0.0f64;
    for rows in shuffled_batches(n, batch_size, rng)? {
        let xb = x.select_rows(rows.iter());
        let tb = targets.select(&rows);
        let loss = step(&xb, tb.as_targets())?;
        sum += f64::from(loss) * rows.len() as f64;
    }
    Ok((sum / n as f64) as f32)
}

/// A network that minibatch Adam can train: its parameter tensors in a fixed order, and the
/// gradient of a minibatch loss with respect to each of them, in the same order.
pub trait Trainable {
    /// The length of every parameter tensor.
    fn param_sizes(&self) -> Vec<usize>;
    /// Every parameter tensor as a flat mutable slice.
    fn params_mut(&mut self) -> Vec<&mut [f32]>;
    /// The minibatch loss against `targets` and its gradients.
    fn loss_and_gradients(
        &self,
        x: &DMatrix<f32>,
        targets: &Targets,
    ) -> Result<(f32, Vec<Vec<f32>>), NnError>;
}

/// Minibatch Adam training of a network `N`. Holds only the optimiser state, so it serializes
/// compactly and a later fit can continue (warm start) from where the last one stopped.
#[derive(Serialize, Deserialize)]
pub struct Trainer<N> {
    adam: Adam,
    #[serde(skip)]
    network: PhantomData<fn() -> N>,
}

impl<N> Clone for Trainer<N> {
    fn clone(&self) -> Self {
        Trainer {
            adam: self.adam.clone(),
            network: PhantomData,
        }
    }
}

impl<N> std::fmt::Debug for Trainer<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer").field("adam", &self.adam).finish()
    }
}

impl<N> PartialEq for Trainer<N> {
    fn eq(&self, other: &Self) -> bool {
        self.adam == other.adam
    }
}

impl<N: Trainable> Trainer<N> {
    /// A trainer with fresh Adam state sized for `network`.
    pub fn new(network: &N, config: AdamConfig) -> Self {
        Trainer {
            adam: Adam::new(config, &network.param_sizes()),
            network: PhantomData,
        }
    }

    /// One Adam step on one minibatch (one sample per row of `x`); returns the minibatch loss
    /// before the step. Fails, leaving `network` unchanged, if the inputs or targets are
    /// malformed, if the loss or a gradient is not finite, or if `network` is not the shape
    /// this trainer was built for.
    pub fn train_batch(
        &mut self,
        network: &mut N,
        x: &DMatrix<f32>,
        targets: Targets,
    ) -> Result<f32, NnError> {
        let (loss, grads) = network.loss_and_gradients(x, &targets)?;
        self.apply(network, loss, grads)
    }

    /// The Adam step for gradients already computed (`loss` is the minibatch loss they come
    /// from); fails, changing nothing, as [`Trainer::train_batch`] does.
    pub(super) fn apply(
        &mut self,
        network: &mut N,
        loss: f32,
        grads: Vec<Vec<f32>>,
    ) -> Result<f32, NnError> {
        if !loss.is_finite() {
            return Err(NnError::NonFinite("minibatch loss"));
        }
        let mut params = network.params_mut();
        let grads: Vec<&[f32]> = grads.iter().map(Vec::as_slice).collect();
        self.adam.step(&mut params, &grads)?;
        Ok(loss)
    }

    /// One epoch: the rows of `x` and `targets` in a random order drawn from `rng`, one
    /// [`Trainer::train_batch`] per `batch_size` rows. Returns the mean minibatch loss
    /// (weighted by minibatch size).
    pub fn train_epoch<R: Rng + ?Sized>(
        &mut self,
        network: &mut N,
        x: &DMatrix<f32>,
        targets: Targets,
        batch_size: usize,
        rng: &mut R,
    ) -> Result<f32, NnError> {
        run_epoch(x, &targets, batch_size, rng, |xb, tb| {
            self.train_batch(network, xb, tb)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
    }

    #[test]
    fn config_defaults_and_validation() {
        let c = AdamConfig::default();
        assert_eq!(c.learning_rate, 1e-3);
        assert_eq!(
            (c.beta1, c.beta2, c.epsilon, c.weight_decay),
            (0.9, 0.999, 1e-8, 0.0)
        );
        assert!(c.validate().is_ok());
        let parsed: AdamConfig = serde_json::from_str(r#"{"learning_rate":0.01}"#).unwrap();
        assert_eq!(parsed.learning_rate, 0.01);
        assert_eq!(parsed.beta2, 0.999);
        for bad in [
            AdamConfig {
                learning_rate: 0.0,
                ..c
            },
            AdamConfig { beta1: 1.0, ..c },
            AdamConfig { beta2: -0.1, ..c },
            AdamConfig {
                epsilon: f32::NAN,
                ..c
            },
            AdamConfig {
                weight_decay: -1.0,
                ..c
            },
        ] {
            assert!(matches!(bad.validate(), Err(NnError::InvalidConfig(_))));
        }
    }

    #[test]
    fn multi_class_loss_is_the_sum_of_each_components_cross_entropy() {
        // Two samples, components of 3 and 2 classes.
        let out =
            DMatrix::from_row_slice(2, 5, &[0.1, 0.5, -0.2, 1.0, 0.0, 0.3, -1.0, 0.2, 0.0, 2.0]);
        let labels = [2u32, 0, 0, 1];
        let weights = [1.0f32, 2.0, 0.5, 1.5, 1.0];
        let (loss, grad) = loss_and_gradient(
            &out,
            &Targets::MultiClasses {
                blocks: &[3, 2],
                labels: &labels,
                class_weights: Some(&weights),
            },
        )
        .unwrap();
        let first = out.columns(0, 3).into_owned();
        let second = out.columns(3, 2).into_owned();
        let (l0, g0) = cross_entropy(&first, &[2, 0], Some(&weights[..3])).unwrap();
        let (l1, g1) = cross_entropy(&second, &[0, 1], Some(&weights[3..])).unwrap();
        assert!((loss - (l0 + l1)).abs() < 1e-6);
        assert_eq!(grad.columns(0, 3).into_owned(), g0);
        assert_eq!(grad.columns(3, 2).into_owned(), g1);
        // A label past its component's classes is refused.
        assert!(loss_and_gradient(
            &out,
            &Targets::MultiClasses {
                blocks: &[3, 2],
                labels: &[0, 2, 0, 0],
                class_weights: None,
            },
        )
        .is_err());
        // Selecting rows keeps each sample's components together.
        let t = Targets::MultiClasses {
            blocks: &[3, 2],
            labels: &labels,
            class_weights: None,
        };
        assert_eq!(
            t.select(&[1]),
            OwnedTargets::MultiClasses {
                blocks: vec![3, 2],
                labels: vec![0, 1],
                class_weights: None
            }
        );
    }

    #[test]
    fn first_step_moves_by_learning_rate_against_gradient_sign() {
        // With bias correction, m̂ = g and v̂ = g² on step 1, so the step is α·g/(|g| + ε).
        let mut adam = Adam::new(AdamConfig::default(), &[3]);
        let mut p = vec![1.0f32, 2.0, 3.0];
        let g = [0.5f32, -4.0, 1e-3];
        adam.step(&mut [&mut p], &[&g]).unwrap();
        let expected = [1.0 - 1e-3, 2.0 + 1e-3, 3.0 - 1e-3];
        for (a, b) in p.iter().zip(expected) {
            assert!(close(*a, b, 1e-5), "{a} vs {b}");
        }
        assert_eq!(adam.steps(), 1);
    }

    #[test]
    fn weight_decay_is_decoupled() {
        let config = AdamConfig {
            weight_decay: 0.1,
            ..AdamConfig::default()
        };
        let mut adam = Adam::new(config, &[1]);
        let mut p = vec![2.0f32];
        adam.step(&mut [&mut p], &[&[0.0]]).unwrap();
        // Zero gradient: only the decay acts, θ − α·λ·θ.
        assert!(close(p[0], 2.0 - 1e-3 * 0.1 * 2.0, 1e-6));
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        // f(θ) = Σ (θ_i − c_i)², ∇f = 2(θ − c).
        let c = [3.0f32, -1.0, 0.5];
        let config = AdamConfig {
            learning_rate: 0.05,
            ..AdamConfig::default()
        };
        let mut adam = Adam::new(config, &[2, 1]);
        let (mut a, mut b) = (vec![0.0f32; 2], vec![0.0f32; 1]);
        for _ in 0..2000 {
            let ga = [2.0 * (a[0] - c[0]), 2.0 * (a[1] - c[1])];
            let gb = [2.0 * (b[0] - c[2])];
            adam.step(&mut [&mut a, &mut b], &[&ga, &gb]).unwrap();
        }
        assert!((a[0] - c[0]).abs() < 1e-2 && (a[1] - c[1]).abs() < 1e-2);
        assert!((b[0] - c[2]).abs() < 1e-2);
    }

    #[test]
    fn step_rejects_mismatched_or_non_finite_gradients() {
        let mut adam = Adam::new(AdamConfig::default(), &[2]);
        let mut p = vec![0.0f32; 2];
        let err = adam.step(&mut [&mut p], &[&[1.0]]).unwrap_err();
        assert!(matches!(err, NnError::ShapeMismatch { .. }), "{err}");
        let err = adam.step(&mut [&mut p], &[]).unwrap_err();
        assert!(matches!(err, NnError::ShapeMismatch { .. }), "{err}");
        let err = adam.step(&mut [&mut p], &[&[1.0, f32::NAN]]).unwrap_err();
        assert_eq!(err, NnError::NonFinite("gradient"));
        assert_eq!(p, vec![0.0, 0.0]);
        assert_eq!(adam.steps(), 0);
    }

    #[test]
    fn mse_loss_and_gradient() {
        let out = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 0.0, -1.0]);
        let y = DMatrix::from_row_slice(2, 2, &[0.0, 2.0, 1.0, 1.0]);
        let (loss, grad) = loss_and_gradient(&out, &Targets::Continuous(&y)).unwrap();
        // ½(1 + 0)/… : sample 0: ½·1, sample 1: ½·(1 + 4) → mean (0.5 + 2.5)/2.
        assert!(close(loss, 1.5, 1e-6));
        let expected = DMatrix::from_row_slice(2, 2, &[0.5, 0.0, -0.5, -1.0]);
        assert_eq!(grad, expected);
    }

    #[test]
    fn cross_entropy_matches_direct_formula() {
        let out = DMatrix::from_row_slice(2, 3, &[1.0, 2.0, 3.0, 0.5, -0.5, 100.0]);
        let labels = [2u32, 0];
        let targets = Targets::Classes {
            labels: &labels,
            class_weights: None,
        };
        let (loss, grad) = loss_and_gradient(&out, &targets).unwrap();
        let lse0 = (1f64.exp() + 2f64.exp() + 3f64.exp()).ln();
        let l0 = lse0 - 3.0;
        let l1 = 100.0 - 0.5; // softmax is dominated by the last logit; stable computation.
        assert!(close(loss, ((l0 + l1) / 2.0) as f32, 1e-5), "{loss}");
        let p02 = (3f64 - lse0).exp();
        assert!(close(grad[(0, 2)], ((p02 - 1.0) / 2.0) as f32, 1e-5));
        assert!(close(grad[(1, 0)], -0.5, 1e-5));
        // Each row of the gradient sums to zero.
        for b in 0..2 {
            assert!(grad.row(b).sum().abs() < 1e-6);
        }
    }

    #[test]
    fn class_weights_scale_each_samples_gradient() {
        let out = DMatrix::from_row_slice(2, 2, &[0.3, -0.2, 1.0, 0.4]);
        let labels = [0u32, 1];
        let weights = [3.0f32, 1.0];
        let weighted = Targets::Classes {
            labels: &labels,
            class_weights: Some(&weights),
        };
        let (lw, gw) = loss_and_gradient(&out, &weighted).unwrap();
        // Per-sample losses and gradients, each as a batch of one.
        let mut per = Vec::new();
        for b in 0..2 {
            let o = out.rows(b, 1).into_owned();
            let t = Targets::Classes {
                labels: &labels[b..b + 1],
                class_weights: None,
            };
            per.push(loss_and_gradient(&o, &t).unwrap());
        }
        // Weighted mean: (3·l₀ + 1·l₁)/4, gradient rows 3/4·g₀ and 1/4·g₁.
        assert!(close(lw, (3.0 * per[0].0 + per[1].0) / 4.0, 1e-6));
        for j in 0..2 {
            assert!(close(gw[(0, j)], 0.75 * per[0].1[(0, j)], 1e-6));
            assert!(close(gw[(1, j)], 0.25 * per[1].1[(0, j)], 1e-6));
        }
        // Equal weights are the same as no weights.
        let uniform = [2.5f32, 2.5];
        let (lu, gu) = loss_and_gradient(
            &out,
            &Targets::Classes {
                labels: &labels,
                class_weights: Some(&uniform),
            },
        )
        .unwrap();
        let (ln, gn) = loss_and_gradient(
            &out,
            &Targets::Classes {
                labels: &labels,
                class_weights: None,
            },
        )
        .unwrap();
        assert!(close(lu, ln, 1e-6));
        assert!((gu - gn).abs().max() < 1e-6);
        // A weight of zero removes the sample; all-zero weights give zero loss and gradient.
        let zero_one = [0.0f32, 1.0];
        let (lz, gz) = loss_and_gradient(
            &out,
            &Targets::Classes {
                labels: &labels,
                class_weights: Some(&zero_one),
            },
        )
        .unwrap();
        assert!(close(lz, per[1].0, 1e-6));
        assert_eq!(gz.row(0).abs().max(), 0.0);
        let (l0, g0) = loss_and_gradient(
            &out,
            &Targets::Classes {
                labels: &labels,
                class_weights: Some(&[0.0, 0.0]),
            },
        )
        .unwrap();
        assert_eq!((l0, g0.abs().max()), (0.0, 0.0));
    }

    #[test]
    fn loss_rejects_bad_targets() {
        let out = DMatrix::from_element(2, 3, 0.0f32);
        let bad_label = Targets::Classes {
            labels: &[0, 3],
            class_weights: None,
        };
        assert_eq!(
            loss_and_gradient(&out, &bad_label).unwrap_err(),
            NnError::LabelOutOfRange {
                sample: 1,
                label: 3,
                classes: 3
            }
        );
        let bad_weight = Targets::Classes {
            labels: &[0, 1],
            class_weights: Some(&[1.0, -1.0, 1.0]),
        };
        assert!(matches!(
            loss_and_gradient(&out, &bad_weight),
            Err(NnError::InvalidClassWeight { class: 1, .. })
        ));
        let short_weights = Targets::Classes {
            labels: &[0, 1],
            class_weights: Some(&[1.0]),
        };
        assert!(matches!(
            loss_and_gradient(&out, &short_weights),
            Err(NnError::ShapeMismatch { .. })
        ));
        let y = DMatrix::from_element(2, 2, 0.0f32);
        assert!(matches!(
            loss_and_gradient(&out, &Targets::Continuous(&y)),
            Err(NnError::ShapeMismatch { .. })
        ));
        let few = Targets::Classes {
            labels: &[0],
            class_weights: None,
        };
        assert!(matches!(
            loss_and_gradient(&out, &few),
            Err(NnError::ShapeMismatch { .. })
        ));
        let empty = DMatrix::<f32>::zeros(0, 3);
        assert_eq!(
            loss_and_gradient(&empty, &Targets::Continuous(&DMatrix::zeros(0, 3))).unwrap_err(),
            NnError::Empty("minibatch")
        );
        let nan = DMatrix::from_element(2, 3, f32::NAN);
        let two = Targets::Classes {
            labels: &[0, 1],
            class_weights: None,
        };
        assert_eq!(
            loss_and_gradient(&nan, &two).unwrap_err(),
            NnError::NonFinite("network output")
        );
    }

    #[test]
    fn inverse_frequency_weights_balance_present_classes() {
        let w = inverse_frequency_weights(&[30, 10, 0, 60]);
        // N = 100, C_present = 3.
        assert!(close(w[0], 100.0 / 90.0, 1e-6));
        assert!(close(w[1], 100.0 / 30.0, 1e-6));
        assert_eq!(w[2], 0.0);
        assert!(close(w[3], 100.0 / 180.0, 1e-6));
        // Every present class carries the same total weight.
        assert!(close(30.0 * w[0], 60.0 * w[3], 1e-6));
        assert_eq!(inverse_frequency_weights(&[0, 0]), vec![0.0, 0.0]);
        assert!(inverse_frequency_weights(&[]).is_empty());
    }

    #[test]
    fn shuffled_batches_cover_every_index_once() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let batches = shuffled_batches(10, 4, &mut rng).unwrap();
        assert_eq!(batches.iter().map(Vec::len).collect::<Vec<_>>(), [4, 4, 2]);
        let mut all: Vec<usize> = batches.concat();
        all.sort_unstable();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
        assert!(shuffled_batches(10, 0, &mut rng).is_err());
    }
}
