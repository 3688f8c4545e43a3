//! A small convolutional network for egocentric images with channels and a frame stack, with
//! optional extra features (such as the car's speed) joined in after the convolutions.
//!
//! An observation is a k × H × W × C image, channels last as gymnasium gives them, the worker's
//! k stacked frames oldest first (see [`config`] for the exact layout), values nominally in
//! [0, 1] (uint8 pixels are read as b/255), followed by `extra` real values. The network is
//!
//! ```text
//! conv  channels[i] filters kernels[i]×kernels[i], stride strides[i], no padding → ReLU   (i = 0, 1, …)
//! flatten ⊕ normalised extra features → dense dense[0] → ReLU → … → dense dense[m] → ReLU
//!     → linear outputs
//! ```
//!
//! The k·C image channels are the first convolution's input channels. A convolution without
//! padding over an H×W input gives ⌊(H − k)/s⌋ + 1 by ⌊(W − k)/s⌋ + 1 outputs per filter; the
//! default layers (8×5×5/2, 16×3×3/2, dense 64) over a 48×48 input give 22×22×8 and then
//! 10×10×16 = 1600 features.
//!
//! Convolutions are computed by im2col: every k×k×C patch of the whole minibatch becomes one row
//! of a matrix, so each layer is one matrix product per minibatch (the [`Dense`] layer of
//! [`super::mlp`], through `sgemm`), and its gradient is two more products plus col2im, the
//! adjoint scatter-add of im2col. Activations are stored with the batch index fastest,
//! element (c, y, x, b) at ((c·H + y)·W + x)·B + b, which makes three things free: the pixel
//! columns of a one-channel input matrix are already in that layout, each im2col step copies a
//! contiguous run of B values, and the output of the last convolution, read column-major, is
//! already the flattened batch × features matrix.
//!
//! Weights start He-uniform (fan-in k·k·C for a convolution), biases at zero.
//!
//! The unit tests (`tests.rs`) check the im2col layout and the gradients against a direct
//! convolution and finite differences, and the channel layout against a direct reading.

mod config;
#[cfg(test)]
mod tests;

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Deserializer, Serialize};

use super::adam::{loss_and_gradient, NnError, Targets, Trainable, Trainer};
use super::mlp::{check_vector, relu_backward, relu_in_place, Dense};
pub use config::CnnConfig;
use config::{col2im, im2col};

/// Everything a forward pass computes that the backward pass needs.
struct Pass {
    /// im2col matrices of the convolutions.
    cols: Vec<DMatrix<f32>>,
    /// ReLU outputs of the convolutions, (positions·B) × channels.
    conv_out: Vec<DMatrix<f32>>,
    /// Flattened features ⊕ normalised extras, B × (features + extra).
    dense_in: DMatrix<f32>,
    /// ReLU outputs of the hidden dense layers, B × dense[i].
    hidden: Vec<DMatrix<f32>>,
    /// Raw outputs, B × outputs.
    output: DMatrix<f32>,
}

/// The convolutional network described in the module documentation.
///
/// Deserialization checks the same invariants as [`Cnn::from_parts`]; it also reads the form
/// stored before the layers could be chosen (one `hidden` layer object).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CnnParts")]
pub struct Cnn {
    config: CnnConfig,
    /// The convolutions as affine maps of im2col rows: W is channels × (k·k·C_in).
    conv: Vec<Dense>,
    /// The hidden dense layers, in order.
    hidden: Vec<Dense>,
    output: Dense,
    /// Normalisation of the extra features, x' = (x − mean) ⊙ scale.
    extra_mean: Vec<f32>,
    extra_scale: Vec<f32>,
}

/// The unchecked serialized form of [`Cnn`].
#[derive(Deserialize)]
struct CnnParts {
    config: CnnConfig,
    conv: Vec<Dense>,
    #[serde(deserialize_with = "one_or_many_layers")]
    hidden: Vec<Dense>,
    output: Dense,
    extra_mean: Vec<f32>,
    extra_scale: Vec<f32>,
}

/// One layer object (the stored form of the fixed network) or a list of them.
fn one_or_many_layers<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Dense>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(Dense),
        Many(Vec<Dense>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(layer) => vec![layer],
        OneOrMany::Many(layers) => layers,
    })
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
        let conv = geometry
            .iter()
            .map(|g| Dense::he_uniform(g.patch_len(), g.out_channels, &mut rng))
            .collect();
        let mut inputs = config.conv_features()? + config.extra;
        let mut hidden = Vec::with_capacity(config.dense.len());
        for &width in &config.dense {
            hidden.push(Dense::he_uniform(inputs, width, &mut rng));
            inputs = width;
        }
        let output = Dense::he_uniform(inputs, outputs, &mut rng);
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
    /// convolution weights are channels\[i\] × (kernels\[i\]²·C_in), the first hidden layer
    /// takes the flattened features plus `extra` inputs, each hidden layer has `dense[i]`
    /// outputs and feeds the next, the output layer takes the last hidden width, every value
    /// is finite, and the extra normalisation has `extra` values each.
    pub fn from_parts(
        config: CnnConfig,
        conv: Vec<Dense>,
        hidden: Vec<Dense>,
        output: Dense,
        extra_mean: Vec<f32>,
        extra_scale: Vec<f32>,
    ) -> Result<Self, NnError> {
        let geometry = config.geometry()?;
        let counts = [
            ("convolutions", geometry.len(), conv.len()),
            ("hidden dense layers", config.dense.len(), hidden.len()),
        ];
        for (what, expected, found) in counts {
            if expected != found {
                return Err(NnError::ShapeMismatch {
                    what,
                    expected,
                    found,
                });
            }
        }
        let mut shapes = Vec::new();
        for (layer, g) in conv.iter().zip(&geometry) {
            shapes.push((
                layer,
                "convolution filters",
                g.out_channels,
                "convolution patch length",
                g.patch_len(),
            ));
        }
        let mut inputs = config.conv_features()? + config.extra;
        for (layer, &width) in hidden.iter().zip(&config.dense) {
            shapes.push((
                layer,
                "dense layer outputs",
                width,
                "dense layer inputs",
                inputs,
            ));
            inputs = width;
        }
        shapes.push((
            &output,
            "output layer outputs",
            output.outputs(),
            "output layer inputs",
            inputs,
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

    /// The convolutions, as affine maps of im2col rows (weights channels × k·k·C_in, columns
    /// ordered (input channel, kernel row, kernel column); the first layer's input channel
    /// f·C + c is channel c of frame f).
    pub fn conv_layers(&self) -> &[Dense] {
        &self.conv
    }

    /// The hidden dense layers; the first one's inputs are the flattened convolution features,
    /// ordered (channel, row, column), followed by the normalised extra features.
    pub fn hidden_layers(&self) -> &[Dense] {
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

    /// Length of an observation: the k·H·W·C image followed by `extra` values.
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

    fn layers(&self) -> Vec<&Dense> {
        self.conv
            .iter()
            .chain(&self.hidden)
            .chain([&self.output])
            .collect()
    }

    fn layers_mut(&mut self) -> Vec<&mut Dense> {
        self.conv
            .iter_mut()
            .chain(self.hidden.iter_mut())
            .chain([&mut self.output])
            .collect()
    }

    /// The raw outputs for one observation (the image, then the extra features). Fails if `x`
    /// does not have [`Cnn::input_dim`] finite values.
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
                what: "observation columns (image + extra features)",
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
                cols: Vec::new(),
                conv_out: Vec::new(),
                dense_in: DMatrix::zeros(0, self.hidden[0].inputs()),
                hidden: Vec::new(),
                output: DMatrix::zeros(0, self.outputs()),
            });
        }
        let geometry = self.config.geometry()?;
        let image = self.config.image_len();
        let data = x.as_slice();

        let mut cols = Vec::with_capacity(geometry.len());
        let mut conv_out: Vec<DMatrix<f32>> = Vec::with_capacity(geometry.len());
        let first = self.config.image_channel_major(data, batch);
        for (layer, g) in self.conv.iter().zip(&geometry) {
            let input = conv_out.last().map_or(&first[..], |o| o.as_slice());
            let c = im2col(input, g, batch);
            let mut out = layer.forward_batch(&c);
            relu_in_place(out.as_mut_slice());
            cols.push(c);
            conv_out.push(out);
        }

        // The last output read column-major is the B × features matrix; append the extras.
        let last = conv_out.last().expect("a CNN has at least one convolution");
        let features = last.len() / batch;
        let mut dense = Vec::with_capacity((features + self.config.extra) * batch);
        dense.extend_from_slice(last.as_slice());
        for (e, (&m, &s)) in self.extra_mean.iter().zip(&self.extra_scale).enumerate() {
            let column = &data[(image + e) * batch..(image + e + 1) * batch];
            dense.extend(column.iter().map(|v| (v - m) * s));
        }
        let dense_in = DMatrix::from_vec(batch, features + self.config.extra, dense);
        let mut hidden: Vec<DMatrix<f32>> = Vec::with_capacity(self.hidden.len());
        for layer in &self.hidden {
            let mut h = layer.forward_batch(hidden.last().unwrap_or(&dense_in));
            relu_in_place(h.as_mut_slice());
            hidden.push(h);
        }
        let output = self
            .output
            .forward_batch(hidden.last().expect("a CNN has at least one dense layer"));
        Ok(Pass {
            cols,
            conv_out,
            dense_in,
            hidden,
            output,
        })
    }

    /// The minibatch loss and its gradient with respect to every parameter tensor, in the order
    /// conv₁ W, b, conv₂ W, b, …, dense₁ W, b, …, output W, b (each flattened column-major).
    fn minibatch_gradients(
        &self,
        x: &DMatrix<f32>,
        targets: &Targets,
    ) -> Result<(f32, Vec<Vec<f32>>), NnError> {
        let pass = self.forward_pass(x)?;
        let (loss, dz) = loss_and_gradient(&pass.output, targets)?;
        let batch = x.nrows();
        let geometry = self.config.geometry()?;
        // Gradients collected from the output back, reversed at the end.
        let mut grads: Vec<Vec<f32>> = Vec::with_capacity(2 * self.layers().len());
        let mut push = |dw: DMatrix<f32>, db: nalgebra::DVector<f32>| {
            grads.push(db.as_slice().to_vec());
            grads.push(dw.as_slice().to_vec());
        };

        let last_hidden = pass
            .hidden
            .last()
            .expect("a CNN has at least one dense layer");
        let (dw, db, dh) = self.output.backward(last_hidden, &dz, true);
        push(dw, db);
        let mut dh = dh.unwrap_or_default();
        for l in (0..self.hidden.len()).rev() {
            relu_backward(dh.as_mut_slice(), pass.hidden[l].as_slice());
            let input = if l == 0 {
                &pass.dense_in
            } else {
                &pass.hidden[l - 1]
            };
            let (dw, db, d) = self.hidden[l].backward(input, &dh, true);
            push(dw, db);
            dh = d.unwrap_or_default();
        }

        // The first `features` columns of ∂L/∂dense_in are ∂L/∂(last conv) in its own layout.
        let last = pass
            .conv_out
            .last()
            .expect("a CNN has at least one convolution");
        let mut d =
            DMatrix::from_column_slice(last.nrows(), last.ncols(), &dh.as_slice()[..last.len()]);
        for i in (0..self.conv.len()).rev() {
            relu_backward(d.as_mut_slice(), pass.conv_out[i].as_slice());
            let (dw, db, dcols) = self.conv[i].backward(&pass.cols[i], &d, i > 0);
            push(dw, db);
            if i > 0 {
                let below = &pass.conv_out[i - 1];
                let dcols = dcols.unwrap_or_default();
                let d_input = col2im(&dcols, &geometry[i], batch);
                d = DMatrix::from_vec(below.nrows(), below.ncols(), d_input);
            }
        }
        grads.reverse();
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
