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
mod conv;
#[cfg(test)]
mod tests;

use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Deserializer, Serialize};

use super::adam::{loss_and_gradient, NnError, Targets, Trainable, Trainer};
use super::mlp::{check_vector, relu_backward, relu_in_place, Dense};
use config::ConvGeometry;
pub use config::{CnnConfig, Images};
use conv::TILE;

/// Everything a forward pass computes that the backward pass needs.
struct Pass {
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
        let mut workspace = Workspace::default();
        Ok(self
            .forward_pass(Images::Values(x), &mut workspace, 1)?
            .output
            .as_slice()
            .to_vec())
    }

    /// The raw outputs for a batch of observations, one per row (batch × input_dim in, batch ×
    /// outputs out). Fails if the column count is wrong or a value is not finite.
    pub fn forward_batch(&self, x: &DMatrix<f32>) -> Result<DMatrix<f32>, NnError> {
        self.check_columns(x)?;
        let rows = x.transpose();
        let mut workspace = Workspace::default();
        Ok(self
            .forward_pass(Images::Values(rows.as_slice()), &mut workspace, 1)?
            .output)
    }

    /// The raw outputs for a batch of observations given as [`Images`], on `threads` threads.
    pub fn forward_images(&self, images: Images, threads: usize) -> Result<DMatrix<f32>, NnError> {
        let mut workspace = Workspace::default();
        Ok(self.forward_pass(images, &mut workspace, threads)?.output)
    }

    fn check_columns(&self, x: &DMatrix<f32>) -> Result<(), NnError> {
        if x.ncols() != self.input_dim() {
            return Err(NnError::ShapeMismatch {
                what: "observation columns (image + extra features)",
                expected: self.input_dim(),
                found: x.ncols(),
            });
        }
        Ok(())
    }

    /// The samples of `images`, after checking their shape and values.
    fn batch_of(&self, images: Images) -> Result<usize, NnError> {
        let (image, extra) = (self.config.image_len(), self.config.extra);
        let (batch, values) = match images {
            Images::Values(v) => (v.len() / self.input_dim(), v),
            Images::Bytes { pixels, extra: e } => {
                let batch = pixels.len() / image;
                if batch * extra != e.len() {
                    return Err(NnError::ShapeMismatch {
                        what: "extra feature values (batch × extra)",
                        expected: batch * extra,
                        found: e.len(),
                    });
                }
                (batch, e)
            }
        };
        let whole = match images {
            Images::Values(v) => v.len() == batch * self.input_dim(),
            Images::Bytes { pixels, .. } => pixels.len() == batch * image,
        };
        if !whole {
            return Err(NnError::ShapeMismatch {
                what: "observation values (a whole number of observations)",
                expected: (batch + 1) * self.input_dim(),
                found: values.len(),
            });
        }
        if !values.iter().all(|v| v.is_finite()) {
            return Err(NnError::NonFinite("observation batch"));
        }
        Ok(batch)
    }

    /// The forward pass; the convolutions' outputs are left in `ws.conv_out`.
    fn forward_pass(
        &self,
        images: Images,
        ws: &mut Workspace,
        threads: usize,
    ) -> Result<Pass, NnError> {
        let batch = self.batch_of(images)?;
        if batch == 0 {
            return Ok(Pass {
                dense_in: DMatrix::zeros(0, self.hidden[0].inputs()),
                hidden: Vec::new(),
                output: DMatrix::zeros(0, self.outputs()),
            });
        }
        let geometry = self.config.geometry()?;
        ws.prepare(&self.config, &geometry, batch, threads);
        // Every value is written by the convolutions below (sgemm with β = 0).
        let conv_out = &mut ws.conv_out;
        // The convolutions, tile by tile: every layer's outputs of a tile's samples.
        let mut tiles: Vec<(usize, Vec<&mut [f32]>)> = (0..batch.div_ceil(TILE))
            .map(|t| (t, Vec::with_capacity(geometry.len())))
            .collect();
        for (out, g) in conv_out.iter_mut().zip(&geometry) {
            for (tile, chunk) in tiles.iter_mut().zip(out.chunks_mut(TILE * g.output_len())) {
                tile.1.push(chunk);
            }
        }
        conv::for_each(tiles, &mut ws.scratch, |s, (t, mut outs)| {
            let samples = outs[0].len() / geometry[0].output_len();
            for i in 0..samples {
                self.config.decode(images, t * TILE + i, &mut s.input);
                for (l, (layer, g)) in self.conv.iter().zip(&geometry).enumerate() {
                    let (below, here) = outs.split_at_mut(l);
                    let input = match below.last() {
                        None => &s.input[..],
                        Some(prev) => sample(prev, geometry[l - 1].output_len(), i),
                    };
                    let len = g.output_len();
                    conv::forward(
                        layer,
                        g,
                        input,
                        &mut s.cols,
                        &mut here[0][i * len..(i + 1) * len],
                    );
                }
            }
        });

        // The last outputs, sample after sample, are the B × features matrix row by row.
        let features = geometry.last().map_or(0, ConvGeometry::output_len);
        let width = features + self.config.extra;
        let last = conv_out.last().expect("a CNN has at least one convolution");
        let mut dense_in = DMatrix::zeros(batch, width);
        for (b, row) in last.chunks_exact(features).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                dense_in[(b, j)] = v;
            }
        }
        for b in 0..batch {
            let extra = self.config.extra_of(images, b);
            for (e, ((&v, &m), &s)) in extra
                .iter()
                .zip(&self.extra_mean)
                .zip(&self.extra_scale)
                .enumerate()
            {
                dense_in[(b, features + e)] = (v - m) * s;
            }
        }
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
            dense_in,
            hidden,
            output,
        })
    }

    /// The minibatch loss and its gradient with respect to every parameter tensor, in the order
    /// conv₁ W, b, conv₂ W, b, …, dense₁ W, b, …, output W, b (each flattened column-major),
    /// the convolutions spread over `threads` threads (the result does not depend on how many).
    pub fn loss_and_gradients_images(
        &self,
        images: Images,
        targets: &Targets,
        threads: usize,
    ) -> Result<(f32, Vec<Vec<f32>>), NnError> {
        self.gradients_in(images, targets, &mut Workspace::default(), threads)
    }

    /// [`Cnn::loss_and_gradients_images`] with buffers kept from an earlier minibatch.
    fn gradients_in(
        &self,
        images: Images,
        targets: &Targets,
        ws: &mut Workspace,
        threads: usize,
    ) -> Result<(f32, Vec<Vec<f32>>), NnError> {
        let pass = self.forward_pass(images, ws, threads)?;
        let (loss, dz) = loss_and_gradient(&pass.output, targets)?;
        let batch = pass.output.nrows();
        let geometry = self.config.geometry()?;
        // Gradients collected from the output back, reversed at the end.
        let mut grads: Vec<Vec<f32>> = Vec::with_capacity(2 * self.layers().len());
        let mut push = |dw: Vec<f32>, db: Vec<f32>| {
            grads.push(db);
            grads.push(dw);
        };

        let last_hidden = pass
            .hidden
            .last()
            .expect("a CNN has at least one dense layer");
        let (dw, db, dh) = self.output.backward(last_hidden, &dz, true);
        push(dw.as_slice().to_vec(), db.as_slice().to_vec());
        let mut dh = dh.unwrap_or_default();
        for l in (0..self.hidden.len()).rev() {
            relu_backward(dh.as_mut_slice(), pass.hidden[l].as_slice());
            let input = if l == 0 {
                &pass.dense_in
            } else {
                &pass.hidden[l - 1]
            };
            let (dw, db, d) = self.hidden[l].backward(input, &dh, true);
            push(dw.as_slice().to_vec(), db.as_slice().to_vec());
            dh = d.unwrap_or_default();
        }

        // ∂L/∂(last convolution's output), sample after sample, from the first `features`
        // columns of ∂L/∂dense_in.
        let features = geometry.last().map_or(0, ConvGeometry::output_len);
        let d_last = &mut ws.d_last;
        d_last.resize(batch * features, 0.0);
        for (j, column) in dh.as_slice().chunks_exact(batch).take(features).enumerate() {
            for (b, &v) in column.iter().enumerate() {
                d_last[b * features + j] = v;
            }
        }
        let tiles = batch.div_ceil(TILE);
        let mut partials: Vec<Vec<(Vec<f32>, Vec<f32>)>> = (0..tiles)
            .map(|_| {
                geometry
                    .iter()
                    .map(|g| {
                        (
                            vec![0.0; g.out_channels * g.patch_len()],
                            vec![0.0; g.out_channels],
                        )
                    })
                    .collect()
            })
            .collect();
        let items: Vec<_> = partials
            .iter_mut()
            .zip(d_last.chunks_mut(TILE * features))
            .enumerate()
            .collect();
        let conv_out = &ws.conv_out;
        conv::for_each(items, &mut ws.scratch, |s, (t, (partial, d_tile))| {
            for (i, d_sample) in d_tile.chunks_exact_mut(features).enumerate() {
                let b = t * TILE + i;
                self.config.decode(images, b, &mut s.input);
                s.d_above[..features].copy_from_slice(d_sample);
                for l in (0..self.conv.len()).rev() {
                    let g = &geometry[l];
                    let input = if l == 0 {
                        &s.input[..]
                    } else {
                        sample(&conv_out[l - 1], geometry[l - 1].output_len(), b)
                    };
                    let out = sample(&conv_out[l], g.output_len(), b);
                    let (dw, db) = &mut partial[l];
                    let d_input = (l > 0).then_some(&mut s.d_below[..g.input_len()]);
                    conv::backward(
                        &self.conv[l],
                        g,
                        input,
                        out,
                        &mut s.d_above[..g.output_len()],
                        (dw, db),
                        (&mut s.cols, &mut s.d_cols),
                        d_input,
                    );
                    std::mem::swap(&mut s.d_above, &mut s.d_below);
                }
            }
        });
        for l in (0..self.conv.len()).rev() {
            let mut dw = vec![0.0f32; partials[0][l].0.len()];
            let mut db = vec![0.0f32; partials[0][l].1.len()];
            for tile in &partials {
                dw.iter_mut().zip(&tile[l].0).for_each(|(a, b)| *a += b);
                db.iter_mut().zip(&tile[l].1).for_each(|(a, b)| *a += b);
            }
            push(dw, db);
        }
        grads.reverse();
        Ok((loss, grads))
    }
}

/// Sample `i` of a batch stored sample after sample, `len` values each.
fn sample(values: &[f32], len: usize, i: usize) -> &[f32] {
    &values[i * len..(i + 1) * len]
}

/// The buffers of a fit's minibatches, kept from one to the next (buffers of 128 KiB and more
/// would otherwise be mapped and zeroed afresh each minibatch).
#[derive(Default)]
pub struct Workspace {
    /// ReLU outputs of the convolutions, sample after sample, each channels × positions.
    conv_out: Vec<Vec<f32>>,
    /// ∂L/∂ of the last convolution's output, sample after sample.
    d_last: Vec<f32>,
    /// One per thread.
    scratch: Vec<Scratch>,
}

impl Workspace {
    fn prepare(
        &mut self,
        config: &CnnConfig,
        geometry: &[ConvGeometry],
        batch: usize,
        threads: usize,
    ) {
        self.conv_out.resize_with(geometry.len(), Vec::new);
        for (out, g) in self.conv_out.iter_mut().zip(geometry) {
            out.resize(g.output_len() * batch, 0.0);
        }
        let fits = |s: &Scratch| s.input.len() == config.image_len();
        if self.scratch.len() != threads.max(1) || !self.scratch.iter().all(fits) {
            self.scratch = (0..threads.max(1))
                .map(|_| Scratch::new(config, geometry))
                .collect();
        }
    }
}

/// One thread's buffers for the convolutions of one sample at a time.
struct Scratch {
    /// The sample's image as the first convolution's C × H × W input.
    input: Vec<f32>,
    cols: Vec<f32>,
    d_cols: Vec<f32>,
    /// ∂L/∂ of the output of the layer being back-propagated, and of its input.
    d_above: Vec<f32>,
    d_below: Vec<f32>,
}

impl Scratch {
    fn new(config: &CnnConfig, geometry: &[ConvGeometry]) -> Self {
        let cols = geometry
            .iter()
            .map(|g| g.patch_len() * g.positions())
            .max()
            .unwrap_or(0);
        let largest = geometry
            .iter()
            .map(|g| g.input_len().max(g.output_len()))
            .max()
            .unwrap_or(0);
        Scratch {
            input: vec![0.0; config.image_len()],
            cols: vec![0.0; cols],
            d_cols: vec![0.0; cols],
            d_above: vec![0.0; largest],
            d_below: vec![0.0; largest],
        }
    }
}

/// Minibatch Adam training of a [`Cnn`].
pub type CnnTrainer = Trainer<Cnn>;

impl Trainer<Cnn> {
    /// One Adam step on a minibatch of [`Images`], the convolutions on `threads` threads (the
    /// step is the same on any number); returns the loss before the step. Fails, leaving `cnn`
    /// unchanged, as [`Trainer::train_batch`] does.
    pub fn train_images(
        &mut self,
        cnn: &mut Cnn,
        images: Images,
        targets: Targets,
        threads: usize,
    ) -> Result<f32, NnError> {
        self.train_images_in(cnn, images, targets, &mut Workspace::default(), threads)
    }

    /// [`Trainer::train_images`] with buffers kept from an earlier minibatch of the same fit.
    pub fn train_images_in(
        &mut self,
        cnn: &mut Cnn,
        images: Images,
        targets: Targets,
        workspace: &mut Workspace,
        threads: usize,
    ) -> Result<f32, NnError> {
        let (loss, grads) = cnn.gradients_in(images, &targets, workspace, threads)?;
        self.apply(cnn, loss, grads)
    }
}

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
        self.check_columns(x)?;
        let rows = x.transpose();
        self.loss_and_gradients_images(Images::Values(rows.as_slice()), targets, 1)
    }
}
