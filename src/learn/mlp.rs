//! A multilayer perceptron (fully connected network) trained with minibatch Adam.
//!
//! The network maps an observation x to raw outputs (regression values, or class logits):
//!
//! ```text
//! a₀ = (x − μ) ⊙ s                      input normalisation (μ, s from InputStats)
//! a_l = ReLU(W_l·a_{l−1} + b_l)          hidden layers l = 1 … L−1
//! ŷ  = W_L·a_{L−1} + b_L                 linear output layer
//! ```
//!
//! Weights start He-uniform, W_ij ~ U(−√(6/fan_in), √(6/fan_in)), biases at zero. A minibatch is
//! a matrix with one sample per row; the forward and backward passes are whole-minibatch matrix
//! products (nalgebra's `gemm`, which calls matrixmultiply's `sgemm` once every dimension is above
//! 5), so no per-sample loop runs in the hot path.
//!
//! The file is long for its unit tests (the lower third): backpropagation is checked against
//! finite differences, and a serialised network must give the same outputs and training.

use nalgebra::{DMatrix, DVector, Dyn};
use rand::distr::{Distribution, Uniform};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::adam::{loss_and_gradient, NnError, Targets, Trainable, Trainer};

/// Below this size in any dimension nalgebra's `gemm` does not call `sgemm` but loops over
/// columns; for such shapes a product of the form Aᵀ·B is faster as column dot products.
const SMALL_DIM: usize = 5;

/// One affine layer z = W·a + b (W is outputs × inputs), used by the MLP and, with im2col, by
/// the convolutions of [`super::cnn`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dense {
    weights: DMatrix<f32>,
    bias: DVector<f32>,
}

impl Dense {
    /// A layer from its weight matrix (outputs × inputs) and bias (one per output). Fails if the
    /// bias length differs from the number of weight rows, if either dimension is 0, or if a
    /// value is not finite.
    pub fn new(weights: DMatrix<f32>, bias: DVector<f32>) -> Result<Self, NnError> {
        if bias.len() != weights.nrows() {
            return Err(NnError::ShapeMismatch {
                what: "layer bias length (one per weight row)",
                expected: weights.nrows(),
                found: bias.len(),
            });
        }
        if weights.nrows() == 0 || weights.ncols() == 0 {
            return Err(NnError::InvalidConfig(format!(
                "layer weights are {}×{}; both dimensions must be at least 1",
                weights.nrows(),
                weights.ncols()
            )));
        }
        if !weights.iter().all(|w| w.is_finite()) {
            return Err(NnError::NonFinite("layer weights"));
        }
        if !bias.iter().all(|b| b.is_finite()) {
            return Err(NnError::NonFinite("layer bias"));
        }
        Ok(Dense { weights, bias })
    }

    /// A layer from `rows × cols` weights stored row by row, and `rows` biases (the form the
    /// wire layer exports, see [`Dense::weights_row_major`]).
    pub fn from_row_major(
        rows: usize,
        cols: usize,
        weights: &[f32],
        bias: &[f32],
    ) -> Result<Self, NnError> {
        let expected = rows.checked_mul(cols).ok_or_else(|| {
            NnError::InvalidConfig(format!("layer of {rows}×{cols} weights is too large"))
        })?;
        if weights.len() != expected {
            return Err(NnError::ShapeMismatch {
                what: "number of layer weights (rows × cols)",
                expected,
                found: weights.len(),
            });
        }
        Dense::new(
            DMatrix::from_row_slice(rows, cols, weights),
            DVector::from_column_slice(bias),
        )
    }

    /// He-uniform initialisation: W_ij ~ U(−√(6/inputs), √(6/inputs)), b = 0.
    pub(super) fn he_uniform<R: Rng + ?Sized>(inputs: usize, outputs: usize, rng: &mut R) -> Self {
        let limit = (6.0 / inputs.max(1) as f32).sqrt();
        let dist = Uniform::new_inclusive(-limit, limit).expect("a finite range, -limit <= limit");
        Dense {
            weights: DMatrix::from_fn(outputs, inputs, |_, _| dist.sample(rng)),
            bias: DVector::zeros(outputs),
        }
    }

    /// The weight matrix W, outputs × inputs.
    pub fn weights(&self) -> &DMatrix<f32> {
        &self.weights
    }

    /// The bias b, one per output.
    pub fn bias(&self) -> &DVector<f32> {
        &self.bias
    }

    /// The weights stored row by row (row i holds the weights into output i).
    pub fn weights_row_major(&self) -> Vec<f32> {
        self.weights.transpose().as_slice().to_vec()
    }

    /// Number of inputs (columns of W).
    pub fn inputs(&self) -> usize {
        self.weights.ncols()
    }

    /// Number of outputs (rows of W).
    pub fn outputs(&self) -> usize {
        self.weights.nrows()
    }

    /// Number of scalars in W and b.
    pub fn parameter_count(&self) -> usize {
        self.weights.len() + self.bias.len()
    }

    /// Sizes of the two parameter tensors (W, b), as [`Adam`] needs them.
    pub(super) fn param_sizes(&self) -> [usize; 2] {
        [self.weights.len(), self.bias.len()]
    }

    /// W and b as flat mutable slices (W column-major), for [`Adam::step`].
    pub(super) fn params_mut(&mut self) -> [&mut [f32]; 2] {
        [self.weights.as_mut_slice(), self.bias.as_mut_slice()]
    }

    /// Z = A·Wᵀ + 1·bᵀ for a minibatch A with one sample per row (batch × inputs); the caller
    /// guarantees `a.ncols() == self.inputs()`.
    pub(super) fn forward_batch(&self, a: &DMatrix<f32>) -> DMatrix<f32> {
        let batch = a.nrows();
        if batch == 1 {
            let x = a.row(0).transpose();
            let z = self.forward_vector(&x);
            return DMatrix::from_column_slice(1, self.outputs(), z.as_slice());
        }
        let mut z = DMatrix::from_fn(batch, self.outputs(), |_, j| self.bias[j]);
        z.gemm(1.0, a, &transposed(&self.weights), 1.0);
        z
    }

    /// z = W·x + b for a single sample.
    pub(super) fn forward_vector(&self, x: &DVector<f32>) -> DVector<f32> {
        let mut z = self.bias.clone();
        z.gemv(1.0, &self.weights, x, 1.0);
        z
    }

    /// Back-propagates through Z = A·Wᵀ + 1·bᵀ: given the layer input A (batch × inputs) and
    /// ∂L/∂Z (batch × outputs), returns ∂L/∂W = (∂L/∂Z)ᵀ·A, ∂L/∂b = column sums of ∂L/∂Z, and,
    /// if asked for, ∂L/∂A = (∂L/∂Z)·W.
    pub(super) fn backward(
        &self,
        a: &DMatrix<f32>,
        dz: &DMatrix<f32>,
        input_gradient: bool,
    ) -> (DMatrix<f32>, DVector<f32>, Option<DMatrix<f32>>) {
        let (outputs, inputs) = self.weights.shape();
        let batch = a.nrows();
        let mut dw = DMatrix::zeros(outputs, inputs);
        if outputs <= SMALL_DIM || inputs <= SMALL_DIM || batch <= SMALL_DIM {
            // Column dot products: dW_ij = ⟨dZ_{·i}, A_{·j}⟩ (both columns contiguous).
            dw.gemm_tr(1.0, dz, a, 0.0);
        } else {
            dw.gemm(1.0, &transposed(dz), a, 0.0);
        }
        let db = DVector::from_iterator(outputs, dz.column_iter().map(|c| c.sum()));
        let da = input_gradient.then(|| {
            let mut da = DMatrix::zeros(batch, inputs);
            da.gemm(1.0, dz, &self.weights, 0.0);
            da
        });
        (dw, db, da)
    }
}

/// Mᵀ as a view on M's storage (strides swapped), so products with Mᵀ need no copy.
pub(super) fn transposed(m: &DMatrix<f32>) -> nalgebra::DMatrixView<'_, f32, Dyn, Dyn> {
    let (rows, cols) = m.shape();
    nalgebra::DMatrixView::from_slice_with_strides(m.as_slice(), cols, rows, rows, 1)
}

/// ReLU in place: x ← max(x, 0).
pub(super) fn relu_in_place(values: &mut [f32]) {
    for v in values {
        *v = v.max(0.0);
    }
}

/// Multiplies each gradient entry by ReLU′ of the activation it flowed through: zero where the
/// ReLU output `activation` is 0 (the derivative at 0 is taken as 0).
pub(super) fn relu_backward(gradient: &mut [f32], activation: &[f32]) {
    for (g, &a) in gradient.iter_mut().zip(activation) {
        if a <= 0.0 {
            *g = 0.0;
        }
    }
}

/// Checks that `values` has `expected` entries, all finite.
pub(super) fn check_vector(
    values: &[f32],
    expected: usize,
    what: &'static str,
) -> Result<(), NnError> {
    if values.len() != expected {
        return Err(NnError::ShapeMismatch {
            what,
            expected,
            found: values.len(),
        });
    }
    if !values.iter().all(|v| v.is_finite()) {
        return Err(NnError::NonFinite(what));
    }
    Ok(())
}

/// A multilayer perceptron: ReLU hidden layers and a linear output layer, after a per-feature
/// input normalisation x' = (x − mean) ⊙ scale.
///
/// Deserialization checks the same invariants as [`Mlp::from_layers`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "MlpParts")]
pub struct Mlp {
    layers: Vec<Dense>,
    input_mean: Vec<f32>,
    input_scale: Vec<f32>,
}

/// The unchecked serialized form of [`Mlp`].
#[derive(Deserialize)]
struct MlpParts {
    layers: Vec<Dense>,
    input_mean: Vec<f32>,
    input_scale: Vec<f32>,
}

impl TryFrom<MlpParts> for Mlp {
    type Error = NnError;

    fn try_from(parts: MlpParts) -> Result<Self, NnError> {
        Mlp::from_layers(parts.layers, parts.input_mean, parts.input_scale)
    }
}

impl Mlp {
    /// A network `input_dim → hidden[0] → … → hidden[k−1] → outputs` with He-uniform weights
    /// drawn from ChaCha8 seeded with `seed` (the same seed gives the same network), zero
    /// biases, and the identity normalisation (mean 0, scale 1). `hidden` may be empty (a linear
    /// model). Fails if any size is 0.
    pub fn new(
        input_dim: usize,
        hidden: &[usize],
        outputs: usize,
        seed: u64,
    ) -> Result<Self, NnError> {
        if input_dim == 0 || outputs == 0 || hidden.contains(&0) {
            return Err(NnError::InvalidConfig(format!(
                "MLP sizes {input_dim} → {hidden:?} → {outputs}: every layer needs at least one unit"
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut sizes = vec![input_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(outputs);
        let layers = sizes
            .windows(2)
            .map(|w| Dense::he_uniform(w[0], w[1], &mut rng))
            .collect();
        Ok(Mlp {
            layers,
            input_mean: vec![0.0; input_dim],
            input_scale: vec![1.0; input_dim],
        })
    }

    /// Rebuilds a network from its layers (first to last) and input normalisation. Fails unless
    /// there is at least one layer, each layer's inputs equal the previous layer's outputs, and
    /// `input_mean` and `input_scale` have one finite value per input.
    pub fn from_layers(
        layers: Vec<Dense>,
        input_mean: Vec<f32>,
        input_scale: Vec<f32>,
    ) -> Result<Self, NnError> {
        let first = layers.first().ok_or(NnError::Empty("MLP layer list"))?;
        let input_dim = first.inputs();
        for pair in layers.windows(2) {
            if pair[1].inputs() != pair[0].outputs() {
                return Err(NnError::ShapeMismatch {
                    what: "layer inputs (the previous layer's outputs)",
                    expected: pair[0].outputs(),
                    found: pair[1].inputs(),
                });
            }
        }
        for layer in &layers {
            // Re-check what `Dense::new` checks, for layers that were deserialized.
            Dense::new(layer.weights.clone(), layer.bias.clone())?;
        }
        let mut mlp = Mlp {
            layers,
            input_mean: vec![0.0; input_dim],
            input_scale: vec![1.0; input_dim],
        };
        mlp.set_normalisation(input_mean, input_scale)?;
        Ok(mlp)
    }

    /// Sets the input normalisation x' = (x − mean) ⊙ scale, applied before the first layer
    /// (see [`InputStats::normalisation`]). Fails unless both have one finite value per input.
    pub fn set_normalisation(&mut self, mean: Vec<f32>, scale: Vec<f32>) -> Result<(), NnError> {
        check_vector(&mean, self.input_dim(), "input normalisation mean")?;
        check_vector(&scale, self.input_dim(), "input normalisation scale")?;
        self.input_mean = mean;
        self.input_scale = scale;
        Ok(())
    }

    /// Multiplies the output layer's weights and bias by `factor` (a small factor makes a fresh
    /// network's outputs start near 0).
    pub fn scale_last_layer(&mut self, factor: f32) {
        if let Some(last) = self.layers.last_mut() {
            for p in last.params_mut() {
                p.iter_mut().for_each(|v| *v *= factor);
            }
        }
    }

    /// The normalisation mean μ.
    pub fn input_mean(&self) -> &[f32] {
        &self.input_mean
    }

    /// The normalisation scale s.
    pub fn input_scale(&self) -> &[f32] {
        &self.input_scale
    }

    /// The layers, first to last, for export.
    pub fn layers(&self) -> &[Dense] {
        &self.layers
    }

    /// Length of an observation.
    pub fn input_dim(&self) -> usize {
        self.input_mean.len()
    }

    /// Number of raw outputs.
    pub fn outputs(&self) -> usize {
        self.layers.last().map_or(0, Dense::outputs)
    }

    /// Number of trainable scalars (all weights and biases).
    pub fn parameter_count(&self) -> usize {
        self.layers.iter().map(Dense::parameter_count).sum()
    }

    /// The raw outputs (regression values or class logits) for one observation. Fails if `x`
    /// does not have [`Mlp::input_dim`] finite values.
    pub fn forward(&self, x: &[f32]) -> Result<Vec<f32>, NnError> {
        check_vector(x, self.input_dim(), "observation")?;
        let mut a = DVector::from_iterator(
            x.len(),
            x.iter()
                .zip(&self.input_mean)
                .zip(&self.input_scale)
                .map(|((x, m), s)| (x - m) * s),
        );
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            a = layer.forward_vector(&a);
            if i < last {
                relu_in_place(a.as_mut_slice());
            }
        }
        Ok(a.as_slice().to_vec())
    }

    /// The raw outputs for a batch of observations, one per row (batch × input_dim in, batch ×
    /// outputs out). Fails if the column count is wrong or a value is not finite.
    pub fn forward_batch(&self, x: &DMatrix<f32>) -> Result<DMatrix<f32>, NnError> {
        let mut activations = self.forward_all(x)?;
        Ok(activations.pop().unwrap_or_else(|| x.clone()))
    }

    /// The normalised input followed by every layer's output (ReLU applied on hidden layers).
    fn forward_all(&self, x: &DMatrix<f32>) -> Result<Vec<DMatrix<f32>>, NnError> {
        if x.ncols() != self.input_dim() {
            return Err(NnError::ShapeMismatch {
                what: "observation columns",
                expected: self.input_dim(),
                found: x.ncols(),
            });
        }
        if !x.iter().all(|v| v.is_finite()) {
            return Err(NnError::NonFinite("observation batch"));
        }
        let mut a0 = x.clone();
        for ((mut column, &m), &s) in a0
            .column_iter_mut()
            .zip(&self.input_mean)
            .zip(&self.input_scale)
        {
            for v in column.iter_mut() {
                *v = (*v - m) * s;
            }
        }
        let last = self.layers.len() - 1;
        let mut activations = Vec::with_capacity(self.layers.len() + 1);
        activations.push(a0);
        for (i, layer) in self.layers.iter().enumerate() {
            let mut z = layer.forward_batch(&activations[i]);
            if i < last {
                relu_in_place(z.as_mut_slice());
            }
            activations.push(z);
        }
        Ok(activations)
    }

    /// The minibatch loss and its gradient with respect to every parameter tensor, in the order
    /// W₁, b₁, W₂, b₂, … (each flattened column-major, as [`Dense::params_mut`] gives them),
    /// for a loss the caller computes from the outputs: `loss` maps the batch's outputs (batch ×
    /// outputs) to the loss and ∂loss/∂outputs of the same shape.
    pub(crate) fn gradients_of(
        &self,
        x: &DMatrix<f32>,
        loss: impl FnOnce(&DMatrix<f32>) -> Result<(f32, DMatrix<f32>), NnError>,
    ) -> Result<(f32, Vec<Vec<f32>>), NnError> {
        let activations = self.forward_all(x)?;
        let n = self.layers.len();
        let (loss, mut dz) = loss(&activations[n])?;
        if dz.shape() != activations[n].shape() {
            return Err(NnError::ShapeMismatch {
                what: "loss gradient columns",
                expected: activations[n].ncols(),
                found: dz.ncols(),
            });
        }
        let mut grads = vec![Vec::new(); 2 * n];
        for i in (0..n).rev() {
            let (dw, db, da) = self.layers[i].backward(&activations[i], &dz, i > 0);
            grads[2 * i] = dw.as_slice().to_vec();
            grads[2 * i + 1] = db.as_slice().to_vec();
            if let Some(mut da) = da {
                relu_backward(da.as_mut_slice(), activations[i].as_slice());
                dz = da;
            }
        }
        Ok((loss, grads))
    }
}

/// Minibatch Adam training of an [`Mlp`].
pub type MlpTrainer = Trainer<Mlp>;

impl Trainable for Mlp {
    fn param_sizes(&self) -> Vec<usize> {
        self.layers.iter().flat_map(Dense::param_sizes).collect()
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        self.layers.iter_mut().flat_map(Dense::params_mut).collect()
    }

    fn loss_and_gradients(
        &self,
        x: &DMatrix<f32>,
        targets: &Targets,
    ) -> Result<(f32, Vec<Vec<f32>>), NnError> {
        self.gradients_of(x, |outputs| loss_and_gradient(outputs, targets))
    }
}

impl Trainer<Mlp> {
    /// One Adam step on one minibatch for a loss the caller computes from the network's
    /// outputs (see [`Mlp::gradients_of`]); returns the loss before the step. Fails, leaving
    /// `mlp` unchanged, as [`Trainer::train_batch`] does.
    pub fn train_batch_with(
        &mut self,
        mlp: &mut Mlp,
        x: &DMatrix<f32>,
        loss: impl FnOnce(&DMatrix<f32>) -> Result<(f32, DMatrix<f32>), NnError>,
    ) -> Result<f32, NnError> {
        let (loss, grads) = mlp.gradients_of(x, loss)?;
        self.apply(mlp, loss, grads)
    }
}

/// Running per-feature mean and variance (Welford's algorithm, in `f64`), to compute the input
/// normalisation in one streaming pass over the data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputStats {
    count: u64,
    mean: Vec<f64>,
    /// Σ (x − mean)², per feature.
    m2: Vec<f64>,
}

impl InputStats {
    /// Empty statistics for observations of length `dim`.
    pub fn new(dim: usize) -> Self {
        InputStats {
            count: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        }
    }

    /// Adds one observation. Fails, changing nothing, if its length is not `dim` or a value is
    /// not finite.
    pub fn add(&mut self, x: &[f32]) -> Result<(), NnError> {
        check_vector(x, self.mean.len(), "observation")?;
        self.count += 1;
        let n = self.count as f64;
        for ((&x, mean), m2) in x.iter().zip(&mut self.mean).zip(&mut self.m2) {
            let x = f64::from(x);
            let delta = x - *mean;
            *mean += delta / n;
            *m2 += delta * (x - *mean);
        }
        Ok(())
    }

    /// Number of observations added.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The per-feature mean and population standard deviation √(Σ(x − mean)²/n), in f64;
    /// `None` with no observations.
    pub fn mean_and_deviation(&self) -> Option<(Vec<f64>, Vec<f64>)> {
        if self.count == 0 {
            return None;
        }
        let n = self.count as f64;
        let deviation = self.m2.iter().map(|&m2| (m2 / n).sqrt()).collect();
        Some((self.mean.clone(), deviation))
    }

    /// `(mean, scale)` for [`Mlp::set_normalisation`]: the per-feature mean, and
    /// scale = 1 / max(σ, 1e-3) with σ the population standard deviation (so constant features
    /// are not blown up). With no observations: mean 0, scale 1.
    pub fn normalisation(&self) -> (Vec<f32>, Vec<f32>) {
        if self.count == 0 {
            return (vec![0.0; self.mean.len()], vec![1.0; self.mean.len()]);
        }
        let n = self.count as f64;
        let mean = self.mean.iter().map(|&m| m as f32).collect();
        let scale = self
            .m2
            .iter()
            .map(|&m2| (1.0 / (m2 / n).sqrt().max(1e-3)) as f32)
            .collect();
        (mean, scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::adam::AdamConfig;

    fn random_matrix(rows: usize, cols: usize, rng: &mut ChaCha8Rng) -> DMatrix<f32> {
        DMatrix::from_fn(rows, cols, |_, _| rng.random_range(-1.0..1.0))
    }

    /// Loss of `mlp` with the parameter at flat position `index` of tensor `tensor` moved by
    /// `delta`.
    fn shifted_loss(
        mlp: &Mlp,
        tensor: usize,
        index: usize,
        delta: f32,
        x: &DMatrix<f32>,
        t: &Targets,
    ) -> f32 {
        let mut m = mlp.clone();
        let mut params: Vec<&mut [f32]> = m.layers.iter_mut().flat_map(Dense::params_mut).collect();
        params[tensor][index] += delta;
        m.loss_and_gradients(x, t).unwrap().0
    }

    /// Compares every analytic gradient entry with the central difference
    /// (L(θ + h) − L(θ − h)) / 2h.
    fn gradient_check(mlp: &Mlp, x: &DMatrix<f32>, t: &Targets) {
        let (_, grads) = mlp.loss_and_gradients(x, t).unwrap();
        let h = 3e-3;
        let mut worst = 0.0f32;
        for (tensor, g) in grads.iter().enumerate() {
            for (index, &analytic) in g.iter().enumerate() {
                let numeric = (shifted_loss(mlp, tensor, index, h, x, t)
                    - shifted_loss(mlp, tensor, index, -h, x, t))
                    / (2.0 * h);
                let err = (numeric - analytic).abs() / (1e-2 + numeric.abs().max(analytic.abs()));
                worst = worst.max(err);
                assert!(
                    err < 2e-2,
                    "tensor {tensor} entry {index}: numeric {numeric}, analytic {analytic}"
                );
            }
        }
        assert!(worst < 2e-2);
    }

    fn small_net() -> (Mlp, DMatrix<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut mlp = Mlp::new(4, &[7, 6], 3, 3).unwrap();
        mlp.set_normalisation(vec![0.1, -0.2, 0.3, 0.0], vec![1.5, 0.5, 2.0, 1.0])
            .unwrap();
        // Non-zero biases so the bias gradients are exercised away from the initial state.
        for layer in &mut mlp.layers {
            layer.bias = DVector::from_fn(layer.outputs(), |_, _| rng.random_range(-0.1..0.1));
        }
        let x = random_matrix(9, 4, &mut rng);
        (mlp, x)
    }

    #[test]
    fn gradient_check_mean_squared_error() {
        let (mlp, x) = small_net();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let y = random_matrix(9, 3, &mut rng);
        gradient_check(&mlp, &x, &Targets::Continuous(&y));
    }

    #[test]
    fn gradient_check_weighted_cross_entropy() {
        let (mlp, x) = small_net();
        let labels = [0u32, 1, 2, 2, 1, 0, 0, 2, 1];
        let weights = [0.5f32, 2.0, 1.0];
        gradient_check(
            &mlp,
            &x,
            &Targets::Classes {
                labels: &labels,
                class_weights: Some(&weights),
            },
        );
    }

    #[test]
    fn gradient_check_large_layers_use_sgemm_path() {
        // Every dimension above SMALL_DIM, so the backward pass takes the transposed-view sgemm
        // branch; checks a sample of entries only.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mlp = Mlp::new(8, &[12], 7, 5).unwrap();
        let x = random_matrix(10, 8, &mut rng);
        let y = random_matrix(10, 7, &mut rng);
        let t = Targets::Continuous(&y);
        let (_, grads) = mlp.loss_and_gradients(&x, &t).unwrap();
        for (tensor, g) in grads.iter().enumerate() {
            for index in (0..g.len()).step_by(5) {
                let h = 3e-3;
                let numeric = (shifted_loss(&mlp, tensor, index, h, &x, &t)
                    - shifted_loss(&mlp, tensor, index, -h, &x, &t))
                    / (2.0 * h);
                let err = (numeric - g[index]).abs() / (1e-2 + numeric.abs().max(g[index].abs()));
                assert!(err < 2e-2, "tensor {tensor} entry {index}");
            }
        }
    }

    #[test]
    fn seeded_init_is_reproducible_and_he_uniform() {
        let a = Mlp::new(32, &[64, 64], 2, 11).unwrap();
        let b = Mlp::new(32, &[64, 64], 2, 11).unwrap();
        let c = Mlp::new(32, &[64, 64], 2, 12).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(
            a.parameter_count(),
            32 * 64 + 64 + 64 * 64 + 64 + 64 * 2 + 2
        );
        for layer in a.layers() {
            let limit = (6.0 / layer.inputs() as f32).sqrt();
            assert!(layer.weights().iter().all(|w| w.abs() <= limit));
            // Variance of U(−l, l) is l²/3 = 2/fan_in (He).
            let var =
                layer.weights().iter().map(|w| w * w).sum::<f32>() / layer.weights().len() as f32;
            assert!((var - limit * limit / 3.0).abs() < 0.25 * limit * limit / 3.0);
            assert!(layer.bias().iter().all(|&b| b == 0.0));
        }
    }

    #[test]
    fn forward_matches_forward_batch() {
        let (mlp, x) = small_net();
        let batch = mlp.forward_batch(&x).unwrap();
        for r in 0..x.nrows() {
            let row: Vec<f32> = x.row(r).iter().copied().collect();
            let one = mlp.forward(&row).unwrap();
            for (j, v) in one.iter().enumerate() {
                assert!((v - batch[(r, j)]).abs() < 1e-5);
            }
            let single = mlp.forward_batch(&x.rows(r, 1).into_owned()).unwrap();
            assert!((single.row(0) - batch.row(r)).abs().max() < 1e-5);
        }
    }

    #[test]
    fn learns_a_regression() {
        // y = (sin(2x₀) + x₁·x₂, x₀ − x₂²) on x ∈ [−1, 1]³; 2000 samples, 60 epochs.
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let n = 2000;
        let x = random_matrix(n, 3, &mut rng);
        let y = DMatrix::from_fn(n, 2, |r, c| {
            let (a, b, d) = (x[(r, 0)], x[(r, 1)], x[(r, 2)]);
            if c == 0 {
                (2.0 * a).sin() + b * d
            } else {
                a - d * d
            }
        });
        let mut mlp = Mlp::new(3, &[32, 32], 2, 1).unwrap();
        let config = AdamConfig {
            learning_rate: 3e-3,
            ..AdamConfig::default()
        };
        let mut trainer = MlpTrainer::new(&mlp, config);
        let before = trainer
            .train_epoch(&mut mlp, &x, Targets::Continuous(&y), 32, &mut rng)
            .unwrap();
        for _ in 0..59 {
            trainer
                .train_epoch(&mut mlp, &x, Targets::Continuous(&y), 32, &mut rng)
                .unwrap();
        }
        let test_x = random_matrix(500, 3, &mut rng);
        let test_y = DMatrix::from_fn(500, 2, |r, c| {
            let (a, b, d) = (test_x[(r, 0)], test_x[(r, 1)], test_x[(r, 2)]);
            if c == 0 {
                (2.0 * a).sin() + b * d
            } else {
                a - d * d
            }
        });
        let pred = mlp.forward_batch(&test_x).unwrap();
        let mse = (pred - &test_y).map(|e| e * e).sum() / (500.0 * 2.0);
        // Target variance is about 0.45 per output; require held-out MSE below 0.005.
        assert!(mse < 5e-3, "held-out MSE {mse} (first epoch loss {before})");
    }

    #[test]
    fn learns_a_classification() {
        // Three classes by angle sector in the plane, with a radius-dependent twist:
        // not linearly separable. 1500 samples, 40 epochs, held-out accuracy ≥ 95 %.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let make = |n: usize, rng: &mut ChaCha8Rng| {
            let x = DMatrix::from_fn(n, 2, |_, _| rng.random_range(-1.0f32..1.0));
            let labels: Vec<u32> = (0..n)
                .map(|r| {
                    let (a, b) = (x[(r, 0)], x[(r, 1)]);
                    let angle = b.atan2(a) + 2.0 * (a * a + b * b).sqrt();
                    let sector = (angle.rem_euclid(std::f32::consts::TAU)
                        / (std::f32::consts::TAU / 3.0)) as u32;
                    sector.min(2)
                })
                .collect();
            (x, labels)
        };
        let (x, labels) = make(1500, &mut rng);
        let mut mlp = Mlp::new(2, &[32, 32], 3, 2).unwrap();
        let config = AdamConfig {
            learning_rate: 5e-3,
            ..AdamConfig::default()
        };
        let mut trainer = MlpTrainer::new(&mlp, config);
        let t = Targets::Classes {
            labels: &labels,
            class_weights: None,
        };
        for _ in 0..40 {
            trainer.train_epoch(&mut mlp, &x, t, 32, &mut rng).unwrap();
        }
        let (tx, tl) = make(1000, &mut rng);
        let scores = mlp.forward_batch(&tx).unwrap();
        let correct = (0..1000)
            .filter(|&r| scores.row(r).transpose().argmax().0 as u32 == tl[r])
            .count();
        assert!(correct >= 950, "held-out accuracy {correct}/1000");
    }

    #[test]
    fn serde_round_trip_gives_identical_outputs_and_training() {
        let (mut mlp, x) = small_net();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let y = random_matrix(9, 3, &mut rng);
        let mut trainer = MlpTrainer::new(&mlp, AdamConfig::default());
        trainer
            .train_batch(&mut mlp, &x, Targets::Continuous(&y))
            .unwrap();
        let mlp_json = serde_json::to_string(&mlp).unwrap();
        let trainer_json = serde_json::to_string(&trainer).unwrap();
        let mut mlp2: Mlp = serde_json::from_str(&mlp_json).unwrap();
        let mut trainer2: MlpTrainer = serde_json::from_str(&trainer_json).unwrap();
        assert_eq!(mlp, mlp2);
        assert_eq!(
            mlp.forward_batch(&x).unwrap(),
            mlp2.forward_batch(&x).unwrap()
        );
        // Resuming from the serialized optimiser continues exactly as the original would.
        let l1 = trainer
            .train_batch(&mut mlp, &x, Targets::Continuous(&y))
            .unwrap();
        let l2 = trainer2
            .train_batch(&mut mlp2, &x, Targets::Continuous(&y))
            .unwrap();
        assert_eq!(l1, l2);
        assert_eq!(mlp, mlp2);
        assert_eq!(trainer, trainer2);
    }

    #[test]
    fn deserialization_checks_shapes() {
        let mlp = Mlp::new(3, &[4], 2, 0).unwrap();
        let mut value: serde_json::Value = serde_json::to_value(&mlp).unwrap();
        value["input_mean"] = serde_json::json!([0.0, 0.0]);
        assert!(serde_json::from_value::<Mlp>(value).is_err());
    }

    #[test]
    fn export_and_rebuild_from_layers() {
        let (mlp, x) = small_net();
        let rebuilt_layers = mlp
            .layers()
            .iter()
            .map(|l| {
                Dense::from_row_major(
                    l.outputs(),
                    l.inputs(),
                    &l.weights_row_major(),
                    l.bias().as_slice(),
                )
            })
            .collect::<Result<Vec<_>, _>>()
            .unwrap();
        let rebuilt = Mlp::from_layers(
            rebuilt_layers,
            mlp.input_mean().to_vec(),
            mlp.input_scale().to_vec(),
        )
        .unwrap();
        assert_eq!(rebuilt, mlp);
        assert_eq!(
            rebuilt.forward_batch(&x).unwrap(),
            mlp.forward_batch(&x).unwrap()
        );
        // Row-major really is row by row.
        let l = Dense::from_row_major(2, 3, &[1., 2., 3., 4., 5., 6.], &[0., 0.]).unwrap();
        assert_eq!(l.weights()[(0, 2)], 3.0);
        assert_eq!(l.weights()[(1, 0)], 4.0);

        let a = Dense::he_uniform(3, 4, &mut ChaCha8Rng::seed_from_u64(0));
        let b = Dense::he_uniform(5, 2, &mut ChaCha8Rng::seed_from_u64(0));
        assert!(matches!(
            Mlp::from_layers(vec![a.clone(), b], vec![0.0; 3], vec![1.0; 3]),
            Err(NnError::ShapeMismatch { .. })
        ));
        assert!(Mlp::from_layers(vec![a.clone()], vec![0.0; 2], vec![1.0; 3]).is_err());
        assert_eq!(
            Mlp::from_layers(vec![], vec![], vec![]).unwrap_err(),
            NnError::Empty("MLP layer list")
        );
        assert!(Dense::from_row_major(2, 2, &[1.0; 3], &[0.0; 2]).is_err());
        assert!(Dense::from_row_major(2, 2, &[1.0; 4], &[0.0; 3]).is_err());
        assert!(Dense::from_row_major(1, 1, &[f32::NAN], &[0.0]).is_err());
    }

    #[test]
    fn rejects_malformed_inputs() {
        let mut mlp = Mlp::new(3, &[4], 2, 0).unwrap();
        assert!(Mlp::new(0, &[4], 2, 0).is_err());
        assert!(Mlp::new(3, &[0], 2, 0).is_err());
        assert!(Mlp::new(3, &[4], 0, 0).is_err());
        assert!(mlp.forward(&[1.0, 2.0]).is_err());
        assert_eq!(
            mlp.forward(&[1.0, f32::INFINITY, 0.0]).unwrap_err(),
            NnError::NonFinite("observation")
        );
        assert!(mlp.forward_batch(&DMatrix::zeros(2, 4)).is_err());
        assert!(mlp.set_normalisation(vec![0.0; 2], vec![1.0; 3]).is_err());
        assert!(mlp
            .set_normalisation(vec![0.0; 3], vec![1.0, f32::NAN, 1.0])
            .is_err());
        let mut trainer = MlpTrainer::new(&mlp, AdamConfig::default());
        let before = mlp.clone();
        let x = DMatrix::zeros(2, 3);
        let bad = Targets::Classes {
            labels: &[0, 5],
            class_weights: None,
        };
        assert!(trainer.train_batch(&mut mlp, &x, bad).is_err());
        let other = Mlp::new(3, &[5], 2, 0).unwrap();
        let mut wrong_trainer = MlpTrainer::new(&other, AdamConfig::default());
        let ok = Targets::Classes {
            labels: &[0, 1],
            class_weights: None,
        };
        assert!(matches!(
            wrong_trainer.train_batch(&mut mlp, &x, ok),
            Err(NnError::ShapeMismatch { .. })
        ));
        assert_eq!(mlp, before);
    }

    #[test]
    fn normalisation_is_applied_and_computed_by_input_stats() {
        let mut stats = InputStats::new(2);
        assert_eq!(stats.normalisation(), (vec![0.0, 0.0], vec![1.0, 1.0]));
        for x in [[1.0f32, 5.0], [3.0, 5.0], [5.0, 5.0]] {
            stats.add(&x).unwrap();
        }
        assert!(stats.add(&[1.0]).is_err());
        assert_eq!(stats.count(), 3);
        let (mean, scale) = stats.normalisation();
        assert!((mean[0] - 3.0).abs() < 1e-6 && (mean[1] - 5.0).abs() < 1e-6);
        // Population σ of {1, 3, 5} is √(8/3); the constant feature gets 1/1e-3.
        assert!((scale[0] - (3.0f32 / 8.0).sqrt()).abs() < 1e-6);
        assert!((scale[1] - 1e3).abs() < 1e-2);

        // A network with identity first layer sees the normalised input.
        let eye = Dense::new(DMatrix::identity(2, 2), DVector::zeros(2)).unwrap();
        let mut mlp = Mlp::from_layers(vec![eye], vec![0.0; 2], vec![1.0; 2]).unwrap();
        mlp.set_normalisation(mean, scale).unwrap();
        let out = mlp.forward(&[5.0, 5.0]).unwrap();
        assert!((out[0] - 2.0 * (3.0f32 / 8.0).sqrt()).abs() < 1e-5);
        assert_eq!(out[1], 0.0);
    }
}
