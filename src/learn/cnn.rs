//! A small convolutional network for egocentric grayscale images, with optional extra features
//! (such as the car's speed) joined in after the convolutions.
//!
//! An observation is `height × width` pixels, row-major, values nominally in [0, 1], followed by
//! `extra` real values. The network is
//!
//! ```text
//! conv  channels[0] filters kernels[0]×kernels[0], stride strides[0], no padding → ReLU
//! conv  channels[1] filters kernels[1]×kernels[1], stride strides[1], no padding → ReLU
//! flatten ⊕ normalised extra features → dense `dense` units → ReLU → linear outputs
//! ```
//!
//! A convolution without padding over an H×W input gives ⌊(H − k)/s⌋ + 1 by ⌊(W − k)/s⌋ + 1
//! outputs per filter; the default 48×48 input gives 22×22×8 and then 10×10×16 = 1600 features.
//!
//! Convolutions are computed by im2col: every k×k×C patch of the whole minibatch becomes one row
//! of a matrix, so each layer is one matrix product per minibatch (the [`Dense`] layer of
//! [`super::mlp`], through `sgemm`), and its gradient is two more products plus col2im, the
//! adjoint scatter-add of im2col. Activations are stored with the batch index fastest,
//! element (c, y, x, b) at ((c·H + y)·W + x)·B + b, which makes three things free: the pixel
//! columns of the input matrix are already in that layout, each im2col step copies a contiguous
//! run of B values, and the output of the last convolution, read column-major, is already the
//! flattened batch × features matrix.
//!
//! Weights start He-uniform (fan-in k·k·C for a convolution), biases at zero.
//!
//! The file is long for its unit tests (the lower part): the im2col layout and the gradients
//! are checked against a direct convolution and finite differences.

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::adam::{loss_and_gradient, NnError, Targets, Trainable, Trainer};
use super::mlp::{check_vector, relu_backward, relu_in_place, Dense};
use crate::domain::NeuralConfig;

/// The largest image side accepted, to keep sizes far from overflow.
const MAX_SIDE: usize = 4096;

/// Architecture of a [`Cnn`]; see the module documentation for the layers.
///
/// Serialized as a plain object; missing fields take the default values: a 48×48 image, no
/// extra features, channels [8, 16], kernels [5, 3], strides [2, 2], 64 dense units.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct CnnConfig {
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// Number of extra features after the pixels.
    pub extra: usize,
    /// Number of filters of the first and second convolution.
    pub channels: [usize; 2],
    /// Side of the square kernel of each convolution.
    pub kernels: [usize; 2],
    /// Stride of each convolution (the same along both axes).
    pub strides: [usize; 2],
    /// Units of the hidden dense layer.
    pub dense: usize,
}

impl Default for CnnConfig {
    fn default() -> Self {
        CnnConfig {
            height: 48,
            width: 48,
            extra: 0,
            channels: [8, 16],
            kernels: [5, 3],
            strides: [2, 2],
            dense: 64,
        }
    }
}

/// Shape of one convolution: its input, kernel, stride and output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct ConvGeometry {
    in_channels: usize,
    in_height: usize,
    in_width: usize,
    kernel: usize,
    stride: usize,
    out_channels: usize,
    out_height: usize,
    out_width: usize,
}

impl ConvGeometry {
    /// Length of one im2col row: k·k·C_in.
    fn patch_len(&self) -> usize {
        self.in_channels * self.kernel * self.kernel
    }

    /// Output positions per filter per sample.
    fn positions(&self) -> usize {
        self.out_height * self.out_width
    }

    /// Scalars of input per sample.
    fn input_len(&self) -> usize {
        self.in_channels * self.in_height * self.in_width
    }
}

impl CnnConfig {
    /// The architecture of a run's CNN learner for an observation of `observation_dim` values:
    /// the image the learner names, the default layers, the rest of the observation as extra
    /// features.
    pub fn for_learner(learner: &NeuralConfig, observation_dim: usize) -> Result<Self, String> {
        let pixels = learner.image_pixels(observation_dim)?;
        let config = CnnConfig {
            height: learner.image_height,
            width: learner.image_width,
            extra: observation_dim - pixels,
            ..CnnConfig::default()
        };
        config.validate().map_err(|e| e.to_string())?;
        Ok(config)
    }

    /// Length of an observation: height·width pixels plus the extra features.
    pub fn input_dim(&self) -> usize {
        self.height * self.width + self.extra
    }

    /// Number of features the convolutions produce (before the extra features are joined).
    pub fn conv_features(&self) -> Result<usize, NnError> {
        let [_, g] = self.geometry()?;
        Ok(g.out_channels * g.positions())
    }

    /// Checks that every size is at least 1, that the image sides are at most 4096, and that
    /// each kernel fits inside its layer's input.
    pub fn validate(&self) -> Result<(), NnError> {
        self.geometry().map(|_| ())
    }

    fn geometry(&self) -> Result<[ConvGeometry; 2], NnError> {
        let positive = [
            ("height", self.height),
            ("width", self.width),
            ("channels[0]", self.channels[0]),
            ("channels[1]", self.channels[1]),
            ("kernels[0]", self.kernels[0]),
            ("kernels[1]", self.kernels[1]),
            ("strides[0]", self.strides[0]),
            ("strides[1]", self.strides[1]),
            ("dense", self.dense),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(NnError::InvalidConfig(format!(
                "CNN {name} is 0; it must be at least 1"
            )));
        }
        if self.height > MAX_SIDE || self.width > MAX_SIDE {
            return Err(NnError::InvalidConfig(format!(
                "CNN image is {}×{}; each side must be at most {MAX_SIDE}",
                self.height, self.width
            )));
        }
        if self.extra > MAX_SIDE * MAX_SIDE || self.channels.iter().any(|&c| c > 1 << 16) {
            return Err(NnError::InvalidConfig(
                "CNN extra features or channels are implausibly many".to_string(),
            ));
        }
        let mut layers = [ConvGeometry {
            in_channels: 1,
            in_height: self.height,
            in_width: self.width,
            kernel: 0,
            stride: 0,
            out_channels: 0,
            out_height: 0,
            out_width: 0,
        }; 2];
        let (mut c, mut h, mut w) = (1, self.height, self.width);
        for (i, layer) in layers.iter_mut().enumerate() {
            let (k, s) = (self.kernels[i], self.strides[i]);
            if k > h || k > w {
                return Err(NnError::InvalidConfig(format!(
                    "CNN kernels[{i}] is {k} but that layer's input is only {h}×{w}"
                )));
            }
            *layer = ConvGeometry {
                in_channels: c,
                in_height: h,
                in_width: w,
                kernel: k,
                stride: s,
                out_channels: self.channels[i],
                out_height: (h - k) / s + 1,
                out_width: (w - k) / s + 1,
            };
            (c, h, w) = (layer.out_channels, layer.out_height, layer.out_width);
        }
        Ok(layers)
    }
}

/// im2col for a minibatch of `batch` samples stored batch-fastest (see the module docs): row
/// (oy·W_out + ox)·B + b, column (c·k + ky)·k + kx holds input (c, oy·s + ky, ox·s + kx, b).
fn im2col(input: &[f32], g: &ConvGeometry, batch: usize) -> DMatrix<f32> {
    let rows = g.positions() * batch;
    let mut cols = vec![0.0f32; rows * g.patch_len()];
    let k = g.kernel;
    for c in 0..g.in_channels {
        for ky in 0..k {
            for kx in 0..k {
                let col = (c * k + ky) * k + kx;
                let dst = &mut cols[col * rows..(col + 1) * rows];
                for oy in 0..g.out_height {
                    let y = oy * g.stride + ky;
                    for ox in 0..g.out_width {
                        let x = ox * g.stride + kx;
                        let src = ((c * g.in_height + y) * g.in_width + x) * batch;
                        let d = (oy * g.out_width + ox) * batch;
                        dst[d..d + batch].copy_from_slice(&input[src..src + batch]);
                    }
                }
            }
        }
    }
    DMatrix::from_vec(rows, g.patch_len(), cols)
}

/// col2im, the adjoint of [`im2col`]: adds every entry of the patch matrix back onto the input
/// position it was copied from, giving the gradient with respect to the layer input.
fn col2im(cols: &DMatrix<f32>, g: &ConvGeometry, batch: usize) -> Vec<f32> {
    let rows = g.positions() * batch;
    let mut input = vec![0.0f32; g.input_len() * batch];
    let k = g.kernel;
    let data = cols.as_slice();
    for c in 0..g.in_channels {
        for ky in 0..k {
            for kx in 0..k {
                let col = (c * k + ky) * k + kx;
                let src = &data[col * rows..(col + 1) * rows];
                for oy in 0..g.out_height {
                    let y = oy * g.stride + ky;
                    for ox in 0..g.out_width {
                        let x = ox * g.stride + kx;
                        let dst = ((c * g.in_height + y) * g.in_width + x) * batch;
                        let s = (oy * g.out_width + ox) * batch;
                        for (d, v) in input[dst..dst + batch].iter_mut().zip(&src[s..s + batch]) {
                            *d += v;
                        }
                    }
                }
            }
        }
    }
    input
}

/// Everything a forward pass computes that the backward pass needs.
struct Pass {
    /// im2col matrices of the two convolutions.
    cols: [DMatrix<f32>; 2],
    /// ReLU outputs of the two convolutions, (positions·B) × channels.
    conv_out: [DMatrix<f32>; 2],
    /// Flattened features ⊕ normalised extras, B × (features + extra).
    dense_in: DMatrix<f32>,
    /// ReLU output of the hidden dense layer, B × dense.
    hidden: DMatrix<f32>,
    /// Raw outputs, B × outputs.
    output: DMatrix<f32>,
}

/// The convolutional network described in the module documentation.
///
/// Deserialization checks the same invariants as [`Cnn::from_parts`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CnnParts")]
pub struct Cnn {
    config: CnnConfig,
    /// The two convolutions as affine maps of im2col rows: W is channels × (k·k·C_in).
    conv: [Dense; 2],
    hidden: Dense,
    output: Dense,
    /// Normalisation of the extra features, x' = (x − mean) ⊙ scale.
    extra_mean: Vec<f32>,
    extra_scale: Vec<f32>,
}

/// The unchecked serialized form of [`Cnn`].
#[derive(Deserialize)]
struct CnnParts {
    config: CnnConfig,
    conv: [Dense; 2],
    hidden: Dense,
    output: Dense,
    extra_mean: Vec<f32>,
    extra_scale: Vec<f32>,
}

impl TryFrom<CnnParts> for Cnn {
    type Error = NnError;

    fn try_from(p: CnnParts) -> Result<Self, NnError> {
        Cnn::from_parts(
            p.config,
            p.conv,
            p.hidden,
            p.output,
            p.extra_mean,
            p.extra_scale,
        )
    }
}

impl Cnn {
    /// A network of the given architecture and number of outputs, with He-uniform weights
    /// drawn from ChaCha8 seeded with `seed` (the same seed gives the same network), zero biases
    /// and the identity normalisation of the extra features. Fails if the configuration is
    /// invalid (see [`CnnConfig::validate`]) or `outputs` is 0.
    pub fn new(config: CnnConfig, outputs: usize, seed: u64) -> Result<Self, NnError> {
        let geometry = config.geometry()?;
        if outputs == 0 {
            return Err(NnError::InvalidConfig(
                "CNN outputs is 0; it must be at least 1".to_string(),
            ));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let conv = geometry.map(|g| Dense::he_uniform(g.patch_len(), g.out_channels, &mut rng));
        let features = geometry[1].out_channels * geometry[1].positions() + config.extra;
        let hidden = Dense::he_uniform(features, config.dense, &mut rng);
        let output = Dense::he_uniform(config.dense, outputs, &mut rng);
        Ok(Cnn {
            extra_mean: vec![0.0; config.extra],
            extra_scale: vec![1.0; config.extra],
            config,
            conv,
            hidden,
            output,
        })
    }

    /// Rebuilds a network from exported parts. Fails unless the configuration is valid, the
    /// convolution weights are channels\[i\] × (kernels\[i\]²·C_in), the hidden layer takes the
    /// flattened features plus `extra` inputs and has `dense` outputs, the output layer takes
    /// `dense` inputs, every value is finite, and the extra normalisation has `extra` values
    /// each.
    pub fn from_parts(
        config: CnnConfig,
        conv: [Dense; 2],
        hidden: Dense,
        output: Dense,
        extra_mean: Vec<f32>,
        extra_scale: Vec<f32>,
    ) -> Result<Self, NnError> {
        let geometry = config.geometry()?;
        let mut shapes = Vec::new();
        for (i, g) in geometry.iter().enumerate() {
            shapes.push((
                &conv[i],
                "convolution filters",
                g.out_channels,
                "convolution patch length",
                g.patch_len(),
            ));
        }
        let features = geometry[1].out_channels * geometry[1].positions() + config.extra;
        shapes.push((
            &hidden,
            "dense layer outputs",
            config.dense,
            "dense layer inputs (features + extra)",
            features,
        ));
        shapes.push((
            &output,
            "output layer outputs",
            output.outputs(),
            "output layer inputs",
            config.dense,
        ));
        for (layer, out_what, outs, in_what, ins) in shapes {
            if layer.outputs() != outs {
                return Err(NnError::ShapeMismatch {
                    what: out_what,
                    expected: outs,
                    found: layer.outputs(),
                });
            }
            if layer.inputs() != ins {
                return Err(NnError::ShapeMismatch {
                    what: in_what,
                    expected: ins,
                    found: layer.inputs(),
                });
            }
            // Re-check what `Dense::new` checks, for layers that were deserialized.
            Dense::new(layer.weights().clone(), layer.bias().clone())?;
        }
        let mut cnn = Cnn {
            extra_mean: vec![0.0; config.extra],
            extra_scale: vec![1.0; config.extra],
            config,
            conv,
            hidden,
            output,
        };
        cnn.set_extra_normalisation(extra_mean, extra_scale)?;
        Ok(cnn)
    }

    /// Sets the normalisation x' = (x − mean) ⊙ scale of the extra features (pixels are used
    /// as given). Fails unless both have one finite value per extra feature.
    pub fn set_extra_normalisation(
        &mut self,
        mean: Vec<f32>,
        scale: Vec<f32>,
    ) -> Result<(), NnError> {
        check_vector(&mean, self.config.extra, "extra feature normalisation mean")?;
        check_vector(
            &scale,
            self.config.extra,
            "extra feature normalisation scale",
        )?;
        self.extra_mean = mean;
        self.extra_scale = scale;
        Ok(())
    }

    /// The architecture.
    pub fn config(&self) -> &CnnConfig {
        &self.config
    }

    /// The two convolutions, as affine maps of im2col rows (weights channels × k·k·C_in, columns
    /// ordered (input channel, kernel row, kernel column)).
    pub fn conv_layers(&self) -> &[Dense; 2] {
        &self.conv
    }

    /// The hidden dense layer; its inputs are the flattened convolution features, ordered
    /// (channel, row, column), followed by the normalised extra features.
    pub fn hidden_layer(&self) -> &Dense {
        &self.hidden
    }

    /// The linear output layer.
    pub fn output_layer(&self) -> &Dense {
        &self.output
    }

    /// The extra-feature normalisation mean.
    pub fn extra_mean(&self) -> &[f32] {
        &self.extra_mean
    }

    /// The extra-feature normalisation scale.
    pub fn extra_scale(&self) -> &[f32] {
        &self.extra_scale
    }

    /// Length of an observation: height·width pixels followed by `extra` values.
    pub fn input_dim(&self) -> usize {
        self.config.input_dim()
    }

    /// Number of raw outputs.
    pub fn outputs(&self) -> usize {
        self.output.outputs()
    }

    /// Number of trainable scalars (all filters, weights and biases).
    pub fn parameter_count(&self) -> usize {
        self.layers().iter().map(|l| l.parameter_count()).sum()
    }

    fn layers(&self) -> [&Dense; 4] {
        [&self.conv[0], &self.conv[1], &self.hidden, &self.output]
    }

    fn layers_mut(&mut self) -> [&mut Dense; 4] {
        let [c0, c1] = &mut self.conv;
        [c0, c1, &mut self.hidden, &mut self.output]
    }

    /// The raw outputs for one observation (height·width pixels, row-major, then the extra
    /// features). Fails if `x` does not have [`Cnn::input_dim`] finite values.
    pub fn forward(&self, x: &[f32]) -> Result<Vec<f32>, NnError> {
        check_vector(x, self.input_dim(), "observation")?;
        let x = DMatrix::from_row_slice(1, x.len(), x);
        Ok(self.forward_pass(&x)?.output.as_slice().to_vec())
    }

    /// The raw outputs for a batch of observations, one per row (batch × input_dim in, batch ×
    /// outputs out). Fails if the column count is wrong or a value is not finite.
    pub fn forward_batch(&self, x: &DMatrix<f32>) -> Result<DMatrix<f32>, NnError> {
        Ok(self.forward_pass(x)?.output)
    }

    fn forward_pass(&self, x: &DMatrix<f32>) -> Result<Pass, NnError> {
        if x.ncols() != self.input_dim() {
            return Err(NnError::ShapeMismatch {
                what: "observation columns (pixels + extra features)",
                expected: self.input_dim(),
                found: x.ncols(),
            });
        }
        if !x.iter().all(|v| v.is_finite()) {
            return Err(NnError::NonFinite("observation batch"));
        }
        let batch = x.nrows();
        if batch == 0 {
            return Ok(Pass {
                cols: [DMatrix::zeros(0, 0), DMatrix::zeros(0, 0)],
                conv_out: [DMatrix::zeros(0, 0), DMatrix::zeros(0, 0)],
                dense_in: DMatrix::zeros(0, self.hidden.inputs()),
                hidden: DMatrix::zeros(0, self.config.dense),
                output: DMatrix::zeros(0, self.outputs()),
            });
        }
        let geometry = self.config.geometry()?;
        let pixels = self.config.height * self.config.width;
        let data = x.as_slice();

        // Column-major pixel columns are already (y, x, b) with b fastest.
        let cols0 = im2col(&data[..pixels * batch], &geometry[0], batch);
        let mut out0 = self.conv[0].forward_batch(&cols0);
        relu_in_place(out0.as_mut_slice());
        let cols1 = im2col(out0.as_slice(), &geometry[1], batch);
        let mut out1 = self.conv[1].forward_batch(&cols1);
        relu_in_place(out1.as_mut_slice());

        // out1 read column-major is the B × features matrix; append the extra columns.
        let features = out1.len() / batch;
        let mut dense = Vec::with_capacity((features + self.config.extra) * batch);
        dense.extend_from_slice(out1.as_slice());
        for (e, (&m, &s)) in self.extra_mean.iter().zip(&self.extra_scale).enumerate() {
            let column = &data[(pixels + e) * batch..(pixels + e + 1) * batch];
            dense.extend(column.iter().map(|v| (v - m) * s));
        }
        let dense_in = DMatrix::from_vec(batch, features + self.config.extra, dense);
        let mut hidden = self.hidden.forward_batch(&dense_in);
        relu_in_place(hidden.as_mut_slice());
        let output = self.output.forward_batch(&hidden);
        Ok(Pass {
            cols: [cols0, cols1],
            conv_out: [out0, out1],
            dense_in,
            hidden,
            output,
        })
    }

    /// The minibatch loss and its gradient with respect to every parameter tensor, in the order
    /// conv₁ W, b, conv₂ W, b, dense W, b, output W, b (each flattened column-major).
    fn minibatch_gradients(
        &self,
        x: &DMatrix<f32>,
        targets: &Targets,
    ) -> Result<(f32, Vec<Vec<f32>>), NnError> {
        let pass = self.forward_pass(x)?;
        let (loss, dz) = loss_and_gradient(&pass.output, targets)?;
        let batch = x.nrows();
        let geometry = self.config.geometry()?;

        let (dw_out, db_out, dh) = self.output.backward(&pass.hidden, &dz, true);
        let mut dh = dh.unwrap_or_default();
        relu_backward(dh.as_mut_slice(), pass.hidden.as_slice());
        let (dw_hid, db_hid, dd) = self.hidden.backward(&pass.dense_in, &dh, true);
        let dd = dd.unwrap_or_default();

        // The first `features` columns of ∂L/∂dense_in are ∂L/∂out1 in its own layout.
        let out1 = &pass.conv_out[1];
        let mut d1 =
            DMatrix::from_column_slice(out1.nrows(), out1.ncols(), &dd.as_slice()[..out1.len()]);
        relu_backward(d1.as_mut_slice(), out1.as_slice());
        let (dw1, db1, dcols1) = self.conv[1].backward(&pass.cols[1], &d1, true);
        let dcols1 = dcols1.unwrap_or_default();

        let out0 = &pass.conv_out[0];
        let mut d0 = col2im(&dcols1, &geometry[1], batch);
        relu_backward(&mut d0, out0.as_slice());
        let d0 = DMatrix::from_vec(out0.nrows(), out0.ncols(), d0);
        let (dw0, db0, _) = self.conv[0].backward(&pass.cols[0], &d0, false);

        let grads = [
            dw0.as_slice(),
            db0.as_slice(),
            dw1.as_slice(),
            db1.as_slice(),
        ]
        .into_iter()
        .chain([dw_hid.as_slice(), db_hid.as_slice()])
        .chain([dw_out.as_slice(), db_out.as_slice()])
        .map(<[f32]>::to_vec)
        .collect();
        Ok((loss, grads))
    }
}

/// Minibatch Adam training of a [`Cnn`].
pub type CnnTrainer = Trainer<Cnn>;

impl Trainable for Cnn {
    fn param_sizes(&self) -> Vec<usize> {
        self.layers().iter().flat_map(|l| l.param_sizes()).collect()
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        self.layers_mut()
            .into_iter()
            .flat_map(Dense::params_mut)
            .collect()
    }

    fn loss_and_gradients(
        &self,
        x: &DMatrix<f32>,
        targets: &Targets,
    ) -> Result<(f32, Vec<Vec<f32>>), NnError> {
        self.minibatch_gradients(x, targets)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::adam::AdamConfig;
    use rand::Rng;

    fn random_matrix(rows: usize, cols: usize, rng: &mut ChaCha8Rng) -> DMatrix<f32> {
        DMatrix::from_fn(rows, cols, |_, _| rng.random_range(0.0..1.0))
    }

    fn shifted_loss(
        cnn: &Cnn,
        tensor: usize,
        index: usize,
        delta: f32,
        x: &DMatrix<f32>,
        t: &Targets,
    ) -> f32 {
        let mut c = cnn.clone();
        let mut params: Vec<&mut [f32]> = c
            .layers_mut()
            .into_iter()
            .flat_map(Dense::params_mut)
            .collect();
        params[tensor][index] += delta;
        c.loss_and_gradients(x, t).unwrap().0
    }

    /// Compares every `stride`-th analytic gradient entry of every tensor with the central
    /// difference (L(θ + h) − L(θ − h)) / 2h.
    fn gradient_check(
        cnn: &Cnn,
        x: &DMatrix<f32>,
        t: &Targets,
        stride: usize,
        tensor_relative: bool,
    ) {
        let (_, grads) = cnn.loss_and_gradients(x, t).unwrap();
        assert_eq!(grads.len(), 8);
        let h = 1e-3;
        for (tensor, g) in grads.iter().enumerate() {
            let largest = g.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            for index in (0..g.len()).step_by(stride) {
                let numeric = (shifted_loss(cnn, tensor, index, h, x, t)
                    - shifted_loss(cnn, tensor, index, -h, x, t))
                    / (2.0 * h);
                let analytic = g[index];
                let scale = if tensor_relative {
                    largest
                } else {
                    numeric.abs().max(analytic.abs())
                };
                let err = (numeric - analytic).abs() / (1e-2 + scale);
                assert!(
                    err < 2e-2,
                    "tensor {tensor} entry {index}: numeric {numeric}, analytic {analytic}"
                );
            }
        }
    }

    fn tiny() -> (Cnn, DMatrix<f32>) {
        // 9×8 image → 2×4×3 → 3×3×2 = 18 features, + 2 extra → 5 → 3 outputs.
        let config = CnnConfig {
            height: 9,
            width: 8,
            extra: 2,
            channels: [2, 3],
            kernels: [3, 2],
            strides: [2, 1],
            dense: 5,
        };
        let mut cnn = Cnn::new(config, 3, 4).unwrap();
        cnn.set_extra_normalisation(vec![0.5, 0.2], vec![2.0, 1.5])
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        for layer in cnn.layers_mut() {
            layer.params_mut()[1]
                .iter_mut()
                .for_each(|b| *b = rng.random_range(0.0..0.2));
        }
        let x = random_matrix(4, cnn.input_dim(), &mut rng);
        (cnn, x)
    }

    #[test]
    fn geometry_of_default_and_large_images() {
        let cnn = Cnn::new(CnnConfig::default(), 3, 0).unwrap();
        assert_eq!(cnn.config().conv_features().unwrap(), 16 * 10 * 10);
        assert_eq!(cnn.input_dim(), 48 * 48);
        let expected = (8 * 25 + 8) + (16 * 72 + 16) + (64 * 1600 + 64) + (3 * 64 + 3);
        assert_eq!(cnn.parameter_count(), expected);
        let big = CnnConfig {
            height: 96,
            width: 96,
            extra: 1,
            ..CnnConfig::default()
        };
        assert_eq!(big.conv_features().unwrap(), 16 * 22 * 22);
        let cnn = Cnn::new(big, 2, 0).unwrap();
        let x = vec![0.5f32; 96 * 96 + 1];
        assert_eq!(cnn.forward(&x).unwrap().len(), 2);
    }

    #[test]
    fn rejects_bad_configs_and_inputs() {
        let bad = CnnConfig {
            height: 4,
            ..CnnConfig::default()
        };
        assert!(matches!(
            Cnn::new(bad, 2, 0),
            Err(NnError::InvalidConfig(_))
        ));
        let bad = CnnConfig {
            strides: [2, 0],
            ..CnnConfig::default()
        };
        assert!(Cnn::new(bad, 2, 0).is_err());
        // 48 → 22 after the first layer; a 23×23 second kernel does not fit.
        let bad = CnnConfig {
            kernels: [5, 23],
            ..CnnConfig::default()
        };
        assert!(Cnn::new(bad, 2, 0).is_err());
        assert!(Cnn::new(CnnConfig::default(), 0, 0).is_err());
        let (mut cnn, _) = tiny();
        assert!(cnn.forward(&[0.0; 10]).is_err());
        assert!(cnn.forward_batch(&DMatrix::zeros(2, 3)).is_err());
        let mut nan = vec![0.0f32; cnn.input_dim()];
        nan[3] = f32::NAN;
        assert_eq!(
            cnn.forward(&nan).unwrap_err(),
            NnError::NonFinite("observation")
        );
        assert!(cnn.set_extra_normalisation(vec![0.0], vec![1.0]).is_err());
    }

    #[test]
    fn im2col_and_col2im_are_adjoint() {
        // ⟨im2col(u), V⟩ = ⟨u, col2im(V)⟩ for random u, V.
        let g = ConvGeometry {
            in_channels: 2,
            in_height: 7,
            in_width: 6,
            kernel: 3,
            stride: 2,
            out_channels: 1,
            out_height: 3,
            out_width: 2,
        };
        let batch = 3;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let u: Vec<f32> = (0..g.input_len() * batch).map(|_| rng.random()).collect();
        let v = random_matrix(g.positions() * batch, g.patch_len(), &mut rng);
        let lhs: f32 = im2col(&u, &g, batch).component_mul(&v).sum();
        let rhs: f32 = u
            .iter()
            .zip(col2im(&v, &g, batch))
            .map(|(a, b)| a * b)
            .sum();
        assert!((lhs - rhs).abs() < 1e-3 * lhs.abs());
        // One explicit entry: sample 1, output (1, 1), patch (c 1, ky 2, kx 0) is input
        // (c 1, y 4, x 2).
        let cols = im2col(&u, &g, batch);
        let row = (g.out_width + 1) * batch + 1;
        let col = 9 + 2 * 3;
        assert_eq!(cols[(row, col)], u[((7 + 4) * 6 + 2) * batch + 1]);
    }

    #[test]
    fn convolution_matches_direct_computation() {
        let (cnn, x) = tiny();
        let pass = cnn.forward_pass(&x).unwrap();
        // First filter of the first layer at output (1, 2) of sample 3, computed directly.
        let (f, oy, ox, b) = (1, 1, 2, 3);
        let w = cnn.conv[0].weights();
        let mut z = cnn.conv[0].bias()[f];
        for ky in 0..3 {
            for kx in 0..3 {
                z += w[(f, ky * 3 + kx)] * x[(b, (oy * 2 + ky) * 8 + ox * 2 + kx)];
            }
        }
        let got = pass.conv_out[0][((oy * 3 + ox) * 4 + b, f)];
        assert!((got - z.max(0.0)).abs() < 1e-5, "{got} vs {z}");
    }

    #[test]
    fn gradient_check_mean_squared_error() {
        let (cnn, x) = tiny();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let y = random_matrix(4, 3, &mut rng);
        gradient_check(&cnn, &x, &Targets::Continuous(&y), 1, false);
    }

    #[test]
    fn gradient_check_weighted_cross_entropy() {
        let (cnn, x) = tiny();
        let labels = [2u32, 0, 1, 2];
        gradient_check(
            &cnn,
            &x,
            &Targets::Classes {
                labels: &labels,
                class_weights: Some(&[1.5, 0.5, 1.0]),
            },
            1,
            false,
        );
    }

    #[test]
    fn gradient_check_sgemm_sized_layers() {
        // Every matrix dimension above 5, so all products go through sgemm; sampled entries.
        // Each first-layer filter feeds hundreds of ReLUs, so a central difference often
        // straddles a kink; errors are measured relative to the largest entry of the tensor.
        let config = CnnConfig {
            height: 12,
            width: 11,
            extra: 1,
            channels: [6, 7],
            kernels: [3, 3],
            strides: [1, 1],
            dense: 6,
        };
        let cnn = Cnn::new(config, 6, 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let x = random_matrix(6, cnn.input_dim(), &mut rng);
        let y = random_matrix(6, 6, &mut rng);
        gradient_check(&cnn, &x, &Targets::Continuous(&y), 7, true);
    }

    #[test]
    fn forward_matches_forward_batch_and_seed_reproduces() {
        let (cnn, x) = tiny();
        let batch = cnn.forward_batch(&x).unwrap();
        for r in 0..x.nrows() {
            let row: Vec<f32> = x.row(r).iter().copied().collect();
            let one = cnn.forward(&row).unwrap();
            for (j, v) in one.iter().enumerate() {
                assert!((v - batch[(r, j)]).abs() < 1e-5);
            }
        }
        let a = Cnn::new(CnnConfig::default(), 2, 9).unwrap();
        assert_eq!(a, Cnn::new(CnnConfig::default(), 2, 9).unwrap());
        assert_ne!(a, Cnn::new(CnnConfig::default(), 2, 10).unwrap());
        assert_eq!(
            cnn.forward_batch(&DMatrix::zeros(0, cnn.input_dim()))
                .unwrap()
                .nrows(),
            0
        );
    }

    #[test]
    fn serde_round_trip_and_rebuild_give_identical_outputs() {
        let (mut cnn, x) = tiny();
        let mut trainer = CnnTrainer::new(&cnn, AdamConfig::default());
        let labels = [0u32, 1, 2, 0];
        let t = Targets::Classes {
            labels: &labels,
            class_weights: None,
        };
        trainer.train_batch(&mut cnn, &x, t).unwrap();
        let mut cnn2: Cnn = serde_json::from_str(&serde_json::to_string(&cnn).unwrap()).unwrap();
        let mut trainer2: CnnTrainer =
            serde_json::from_str(&serde_json::to_string(&trainer).unwrap()).unwrap();
        assert_eq!(cnn, cnn2);
        assert_eq!(
            cnn.forward_batch(&x).unwrap(),
            cnn2.forward_batch(&x).unwrap()
        );
        trainer.train_batch(&mut cnn, &x, t).unwrap();
        trainer2.train_batch(&mut cnn2, &x, t).unwrap();
        assert_eq!(cnn, cnn2);

        let rebuilt = Cnn::from_parts(
            cnn.config().clone(),
            cnn.conv_layers().clone(),
            cnn.hidden_layer().clone(),
            cnn.output_layer().clone(),
            cnn.extra_mean().to_vec(),
            cnn.extra_scale().to_vec(),
        )
        .unwrap();
        assert_eq!(rebuilt, cnn);
        // Parts of the wrong shape are refused, also when deserializing.
        let wrong = Cnn::from_parts(
            cnn.config().clone(),
            [cnn.conv_layers()[1].clone(), cnn.conv_layers()[1].clone()],
            cnn.hidden_layer().clone(),
            cnn.output_layer().clone(),
            cnn.extra_mean().to_vec(),
            cnn.extra_scale().to_vec(),
        );
        assert!(matches!(wrong, Err(NnError::ShapeMismatch { .. })));
        let mut value = serde_json::to_value(&cnn).unwrap();
        value["config"]["dense"] = serde_json::json!(6);
        assert!(serde_json::from_value::<Cnn>(value).is_err());
    }

    /// 17×17 images ((17 − 5)/2 + 1 = 7 and (7 − 3)/2 + 1 = 3 are exact, so both stride-2
    /// convolutions cover every pixel) of a bright 3×3 square at a random place on a dim noisy background, plus one
    /// extra feature drawn from U(−1, 1). Returns the images, the square's column centre scaled
    /// to [0, 1], and a label: 2 if the extra feature is ≥ 0.3, else 0 (square in the left half)
    /// or 1 (right half).
    fn squares(n: usize, rng: &mut ChaCha8Rng) -> (DMatrix<f32>, Vec<f32>, Vec<u32>) {
        let side = 17;
        let mut x = DMatrix::zeros(n, side * side + 1);
        let mut centre = Vec::with_capacity(n);
        let mut labels = Vec::with_capacity(n);
        for r in 0..n {
            for p in 0..side * side {
                x[(r, p)] = rng.random_range(0.0..0.2);
            }
            let (top, left) = (rng.random_range(0..side - 2), rng.random_range(0..side - 2));
            for dy in 0..3 {
                for dx in 0..3 {
                    x[(r, (top + dy) * side + left + dx)] = 1.0;
                }
            }
            let extra: f32 = rng.random_range(-1.0..1.0);
            x[(r, side * side)] = extra;
            let c = left as f32 + 1.0;
            centre.push(c / 16.0);
            labels.push(if extra >= 0.3 { 2 } else { u32::from(c >= 8.0) });
        }
        (x, centre, labels)
    }

    fn small_config() -> CnnConfig {
        CnnConfig {
            height: 17,
            width: 17,
            extra: 1,
            channels: [4, 8],
            kernels: [5, 3],
            strides: [2, 2],
            dense: 16,
        }
    }

    #[test]
    fn learns_a_classification_using_pixels_and_extra() {
        // Train 2000 images for 12 epochs; require ≥ 95 % held-out accuracy on 400.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (x, _, labels) = squares(2000, &mut rng);
        let mut cnn = Cnn::new(small_config(), 3, 1).unwrap();
        let config = AdamConfig {
            learning_rate: 3e-3,
            ..AdamConfig::default()
        };
        let mut trainer = CnnTrainer::new(&cnn, config);
        let t = Targets::Classes {
            labels: &labels,
            class_weights: None,
        };
        for _ in 0..12 {
            trainer.train_epoch(&mut cnn, &x, t, 32, &mut rng).unwrap();
        }
        let (tx, _, tl) = squares(400, &mut rng);
        let scores = cnn.forward_batch(&tx).unwrap();
        let correct = (0..400)
            .filter(|&r| scores.row(r).transpose().argmax().0 as u32 == tl[r])
            .count();
        assert!(correct >= 380, "held-out accuracy {correct}/400");
    }

    #[test]
    fn learns_a_regression_of_position() {
        // Regress the square's column centre (in [0, 1], variance ≈ 0.09); require held-out
        // MSE below 0.01 after 20 epochs on 800 images.
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let (x, centre, _) = squares(800, &mut rng);
        let y = DMatrix::from_column_slice(800, 1, &centre);
        let mut cnn = Cnn::new(small_config(), 1, 2).unwrap();
        let config = AdamConfig {
            learning_rate: 3e-3,
            ..AdamConfig::default()
        };
        let mut trainer = CnnTrainer::new(&cnn, config);
        for _ in 0..20 {
            trainer
                .train_epoch(&mut cnn, &x, Targets::Continuous(&y), 32, &mut rng)
                .unwrap();
        }
        let (tx, tc, _) = squares(400, &mut rng);
        let pred = cnn.forward_batch(&tx).unwrap();
        let mse = pred
            .iter()
            .zip(&tc)
            .map(|(p, c)| (p - c) * (p - c))
            .sum::<f32>()
            / 400.0;
        assert!(mse < 0.01, "held-out MSE {mse}");
    }
}
