//! The CNN's architecture ([`CnnConfig`]), the shape of each convolution ([`ConvGeometry`])
//! and the im2col layout the convolutions are computed in.
//!
//! The image is what gymnasium gives, channels last, with the worker's frame stack in front:
//! element (f, y, x, c) of frame f (oldest first), row y, column x, channel c is observation
//! value ((f·H + y)·W + x)·C + c. The network reads the k frames of C channels as k·C input
//! channels, channel f·C + c. A grayscale image without a stack (C = k = 1) is plain
//! row-major H × W pixels, as before channels existed.

use serde::{Deserialize, Deserializer, Serialize};

use super::super::adam::NnError;
use crate::domain::limits::MAX_POLICY_NUMBERS;
use crate::domain::{FieldError, NeuralConfig};

/// A minibatch of observations as the CNN reads them.
#[derive(Debug, Clone, Copy)]
pub enum Images<'a> {
    /// Observations of `input_dim` values each (the image, then the extra features), one after
    /// another.
    Values(&'a [f32]),
    /// The images as bytes (`image_len` each, read as b/255), and the extra features, `extra`
    /// values per observation, one observation after another: pixels stay bytes until the
    /// convolution reads them.
    Bytes { pixels: &'a [u8], extra: &'a [f32] },
}

/// The largest image side accepted, to keep sizes far from overflow.
const MAX_SIDE: usize = 4096;

/// Architecture of a [`super::Cnn`]; see the module documentation for the image layout.
///
/// Serialized as a plain object; missing fields take the default values: a 48×48 one-channel
/// image, no stack, no extra features, channels [8, 16], kernels [5, 3], strides [2, 2],
/// dense [64]. `dense` also reads a single number, as versions before several dense layers
/// stored it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct CnnConfig {
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// Channels of one frame (C, last in the layout).
    pub image_channels: usize,
    /// Frames stacked in front (k, oldest first).
    pub frames: usize,
    /// Number of extra features after the image.
    pub extra: usize,
    /// Number of filters of each convolution.
    pub channels: Vec<usize>,
    /// Side of the square kernel of each convolution.
    pub kernels: Vec<usize>,
    /// Stride of each convolution (the same along both axes).
    pub strides: Vec<usize>,
    /// Units of each hidden dense layer (ReLU), in order.
    #[serde(deserialize_with = "one_or_many")]
    pub dense: Vec<usize>,
}

/// A number or a list of numbers, as a list.
fn one_or_many<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<usize>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(usize),
        Many(Vec<usize>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(n) => vec![n],
        OneOrMany::Many(v) => v,
    })
}

impl Default for CnnConfig {
    fn default() -> Self {
        CnnConfig {
            height: 48,
            width: 48,
            image_channels: 1,
            frames: 1,
            extra: 0,
            channels: vec![8, 16],
            kernels: vec![5, 3],
            strides: vec![2, 2],
            dense: vec![64],
        }
    }
}

/// Shape of one convolution: its input, kernel, stride and output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct ConvGeometry {
    pub in_channels: usize,
    pub in_height: usize,
    pub in_width: usize,
    pub kernel: usize,
    pub stride: usize,
    pub out_channels: usize,
    pub out_height: usize,
    pub out_width: usize,
}

impl ConvGeometry {
    /// Length of one im2col row: k·k·C_in.
    pub fn patch_len(&self) -> usize {
        self.in_channels * self.kernel * self.kernel
    }

    /// Output positions per filter per sample.
    pub fn positions(&self) -> usize {
        self.out_height * self.out_width
    }

    /// Scalars of input per sample.
    pub fn input_len(&self) -> usize {
        self.in_channels * self.in_height * self.in_width
    }

    /// Scalars of output per sample.
    pub fn output_len(&self) -> usize {
        self.out_channels * self.positions()
    }
}

impl CnnConfig {
    /// The architecture of a run's CNN learner for an observation of `observation_dim` values:
    /// the image and layers the learner names (the defaults where it names none), the rest of
    /// the observation as extra features. Errors name the spec's field (`learner.conv[1].kernel`
    /// when a kernel does not fit the image that reaches it).
    pub fn for_learner(learner: &NeuralConfig, observation_dim: usize) -> Result<Self, FieldError> {
        let values = learner.image_values(observation_dim)?;
        let conv = learner.conv_layers();
        let config = CnnConfig {
            height: learner.image_height,
            width: learner.image_width,
            image_channels: learner.channels(),
            frames: learner.frames(),
            extra: observation_dim - values,
            channels: conv.iter().map(|c| c.filters).collect(),
            kernels: conv.iter().map(|c| c.kernel).collect(),
            strides: conv.iter().map(|c| c.stride).collect(),
            dense: learner.dense_widths(),
        };
        let (mut h, mut w) = (config.height, config.width);
        for (i, layer) in conv.iter().enumerate() {
            if layer.kernel > h || layer.kernel > w {
                return Err(FieldError::new(
                    format!("learner.conv[{i}].kernel"),
                    format!(
                        "is {} but the image reaching convolution {i} is only {h}×{w}",
                        layer.kernel
                    ),
                ));
            }
            (h, w) = (
                (h - layer.kernel) / layer.stride + 1,
                (w - layer.kernel) / layer.stride + 1,
            );
        }
        let geometry = config
            .geometry()
            .map_err(|e| FieldError::new("learner", e.to_string()))?;
        let numbers = config.hidden_numbers(&geometry);
        if numbers > MAX_POLICY_NUMBERS {
            return Err(FieldError::new(
                "learner.dense",
                format!(
                    "the network would hold {numbers} numbers, more than the limit of {MAX_POLICY_NUMBERS}; use fewer filters or more stride"
                ),
            ));
        }
        Ok(config)
    }

    /// Values of the image: k·H·W·C.
    pub fn image_len(&self) -> usize {
        self.frames * self.height * self.width * self.image_channels
    }

    /// Length of an observation: the image plus the extra features.
    pub fn input_dim(&self) -> usize {
        self.image_len() + self.extra
    }

    /// Number of features the convolutions produce (before the extra features are joined).
    pub fn conv_features(&self) -> Result<usize, NnError> {
        let geometry = self.geometry()?;
        Ok(geometry.last().map_or(0, ConvGeometry::output_len))
    }

    /// Checks that every size is at least 1, that there is at least one convolution and one
    /// dense layer, that the lists of filters, kernels and strides agree in length, that the
    /// image sides are at most 4096, and that each kernel fits inside its layer's input.
    pub fn validate(&self) -> Result<(), NnError> {
        self.geometry().map(|_| ())
    }

    /// Trainable numbers of the convolutions and the hidden dense layers (not the output).
    fn hidden_numbers(&self, geometry: &[ConvGeometry]) -> usize {
        let conv: usize = geometry
            .iter()
            .map(|g| (g.patch_len() + 1) * g.out_channels)
            .sum();
        let mut inputs = geometry.last().map_or(0, ConvGeometry::output_len) + self.extra;
        let mut dense = 0usize;
        for &width in &self.dense {
            dense = dense.saturating_add((inputs + 1).saturating_mul(width));
            inputs = width;
        }
        conv.saturating_add(dense)
    }

    pub(super) fn geometry(&self) -> Result<Vec<ConvGeometry>, NnError> {
        let invalid = |m: String| Err(NnError::InvalidConfig(m));
        let layers = self.channels.len();
        if layers == 0 || self.kernels.len() != layers || self.strides.len() != layers {
            return invalid(format!(
                "CNN has {} filter counts, {} kernels and {} strides; it needs one of each per convolution, at least one",
                layers,
                self.kernels.len(),
                self.strides.len()
            ));
        }
        if self.dense.is_empty() {
            return invalid("CNN has no dense layer; it needs at least one".to_string());
        }
        let named = [
            ("height", self.height),
            ("width", self.width),
            ("image_channels", self.image_channels),
            ("frames", self.frames),
        ];
        let lists = [
            ("channels", &self.channels),
            ("kernels", &self.kernels),
            ("strides", &self.strides),
            ("dense", &self.dense),
        ];
        for (name, value) in named {
            if value == 0 {
                return invalid(format!("CNN {name} is 0; it must be at least 1"));
            }
        }
        for (name, values) in lists {
            if let Some(i) = values.iter().position(|&v| v == 0) {
                return invalid(format!("CNN {name}[{i}] is 0; it must be at least 1"));
            }
        }
        if self.height > MAX_SIDE || self.width > MAX_SIDE {
            return invalid(format!(
                "CNN image is {}×{}; each side must be at most {MAX_SIDE}",
                self.height, self.width
            ));
        }
        let plausible = |v: usize| v <= 1 << 16;
        if self.extra > MAX_SIDE * MAX_SIDE
            || !plausible(self.image_channels.saturating_mul(self.frames))
            || layers > 64
            || self.dense.len() > 64
            || !self
                .channels
                .iter()
                .chain(&self.dense)
                .all(|&c| plausible(c))
        {
            return invalid(
                "CNN extra features, channels, frames or layers are implausibly many".to_string(),
            );
        }
        let mut geometry = Vec::with_capacity(layers);
        let (mut c, mut h, mut w) = (self.image_channels * self.frames, self.height, self.width);
        for i in 0..layers {
            let (k, s) = (self.kernels[i], self.strides[i]);
            if k > h || k > w {
                return invalid(format!(
                    "CNN kernels[{i}] is {k} but that layer's input is only {h}×{w}"
                ));
            }
            let g = ConvGeometry {
                in_channels: c,
                in_height: h,
                in_width: w,
                kernel: k,
                stride: s,
                out_channels: self.channels[i],
                out_height: (h - k) / s + 1,
                out_width: (w - k) / s + 1,
            };
            (c, h, w) = (g.out_channels, g.out_height, g.out_width);
            geometry.push(g);
        }
        Ok(geometry)
    }

    /// Writes observation `b` of `images` as the first convolution's C × H × W input:
    /// channel ch = f·C + c of frame f, from the observation's (f, y, x, c) order, bytes read
    /// as b/255. `dst` holds [`CnnConfig::image_len`] values.
    pub(super) fn decode(&self, images: Images, b: usize, dst: &mut [f32]) {
        let (c_count, plane, image) = (
            self.image_channels,
            self.height * self.width,
            self.image_len(),
        );
        match images {
            Images::Values(values) => {
                let src = &values[b * self.input_dim()..b * self.input_dim() + image];
                spread(src, c_count, plane, dst, |v| v);
            }
            Images::Bytes { pixels, .. } => {
                let src = &pixels[b * image..(b + 1) * image];
                spread(src, c_count, plane, dst, |v| f32::from(v) / 255.0);
            }
        }
    }

    /// The extra features of observation `b` of `images`.
    pub(super) fn extra_of<'a>(&self, images: Images<'a>, b: usize) -> &'a [f32] {
        match images {
            Images::Values(values) => {
                &values[b * self.input_dim() + self.image_len()..(b + 1) * self.input_dim()]
            }
            Images::Bytes { extra, .. } => &extra[b * self.extra..(b + 1) * self.extra],
        }
    }
}

/// Frames of `c_count` interleaved channels (pixel-major) to channel planes of `plane` pixels.
fn spread<T: Copy>(
    src: &[T],
    c_count: usize,
    plane: usize,
    dst: &mut [f32],
    read: impl Fn(T) -> f32,
) {
    if c_count == 1 {
        for (d, &v) in dst.iter_mut().zip(src) {
            *d = read(v);
        }
        return;
    }
    for (f, frame) in src.chunks_exact(plane * c_count).enumerate() {
        let planes = &mut dst[f * plane * c_count..(f + 1) * plane * c_count];
        for (p, pixel) in frame.chunks_exact(c_count).enumerate() {
            for (c, &v) in pixel.iter().enumerate() {
                planes[c * plane + p] = read(v);
            }
        }
    }
}
