//! The layout of formats 1 and 2, read only: versions stored before the postcard form (format
//! 3) are never rewritten, so they are read from their bytes into the same [`StoredPolicy`] a
//! format 3 version reads into, and through the same checks from there (`stored.rs`). The
//! writer of this layout is gone.
//!
//! The layout (integers and floats little-endian; `[T]` is a u32 count followed by that many T):
//!
//! ```text
//! policy    = format: u8 (1 or 2) · maps: [i64] · space · structure · noise · parts: [part]
//! space     = 0 · low: [f32] · high: [f32]                  continuous
//!           | 1 · n: u32                                    discrete
//!           | 2 · nvec: [u32]                               multi-discrete
//! structure = 0 (single) | 1 (ensemble) | 2 · weights: [f64] (mixture)
//!           | 3 · steps_per_part: u32 (per timestep)
//! noise     = 0 (none) | 1 · covariance: [f64] (Gaussian) | 2 · probability: f64 (random action)
//! part      = 0 · linear | 1 · mlp | 2 · cnn | 3 · beta | 4 · cnn layers
//! linear    = input_dim: u32 · map: u32 · basis: u8 · mean: [f64] · scale: [f64]
//!             · rows: u32 · cols: u32 · rows × cols f64, column-major
//!             (map 0: no shared map, basis 0 the identity, basis 2 the degree-2 polynomial;
//!             map j ≥ 1: the random Fourier map keyed maps[j − 1], basis 0; mean and scale:
//!             the input standardisation, both empty for none)
//! mlp       = layers: [dense] · input_mean: [f32] · input_scale: [f32]
//! cnn       = height · width · extra · channels ×2 · kernels ×2 · strides ×2 · dense: u32
//!             · conv ×2 · hidden · output: dense · extra_mean: [f32] · extra_scale: [f32]
//!             (the fixed network: one channel, no stack, two convolutions, one dense layer)
//! cnn layers = height · width · image_channels · frames · extra · channels: [u32]
//!             · kernels: [u32] · strides: [u32] · dense: [u32] · conv ×n · hidden ×m
//!             · output: dense · extra_mean: [f32] · extra_scale: [f32]
//!             (any other network)
//! beta      = mlp · low: [f32] · high: [f32]
//! dense     = outputs: u32 · inputs: u32 · weights: [f32], row-major · bias: [f32]
//! ```
//!
//! Format 1, written before input standardisation and the polynomial map, has no basis, mean
//! or scale in its `linear` (`input_dim · map · rows · cols · weights`).
//!
//! Every count is checked against the bytes left before anything is allocated for it.

use super::{
    ArtifactError, Basis, BetaArtifact, CnnArtifact, DenseArtifact, FeatureMapArtifact,
    LinearArtifact, MlpArtifact, PartArtifact, PolicyArtifact, SharedMap, SpaceArtifact,
    StoredPolicy, StructureKind,
};
use crate::domain::learner::POLYNOMIAL_DEGREE;
use crate::learn::adam::NnError;
use crate::learn::LearnError;

/// The layout before input standardisation and the polynomial map.
pub(super) const FORMAT_1: u8 = 1;

/// The layout with them, the last before postcard.
pub(super) const FORMAT_2: u8 = 2;

/// A linear part's basis byte for the degree-2 polynomial map (0: the identity, or the shared
/// random Fourier map the part names).
const POLYNOMIAL_BASIS: u8 = 2;

/// The map keys of a version of `format`; `bytes` follow the format byte.
pub(super) fn map_keys(format: u8, bytes: &[u8]) -> Result<Vec<i64>, ArtifactError> {
    debug_assert!(matches!(format, FORMAT_1 | FORMAT_2));
    let mut input = Reader { bytes };
    let count = input.count(8)?;
    (0..count).map(|_| input.i64()).collect()
}

/// A version of `format` as its map keys and the artifact it stores; `bytes` follow the format
/// byte.
pub(super) fn read(format: u8, bytes: &[u8]) -> Result<(Vec<i64>, StoredPolicy), ArtifactError> {
    let mut input = Reader { bytes };
    let count = input.count(8)?;
    let maps = (0..count)
        .map(|_| input.i64())
        .collect::<Result<Vec<_>, _>>()?;
    let action_space = read_space(&mut input)?;
    let (structure, mixture_weights, steps_per_part) = match input.u8()? {
        0 => (StructureKind::Single, Vec::new(), 0),
        1 => (StructureKind::Ensemble, Vec::new(), 0),
        2 => (StructureKind::Mixture, input.f64s()?, 0),
        3 => (StructureKind::PerTimestep, Vec::new(), input.u32()?),
        tag => return Err(unknown("structure", tag)),
    };
    let continuous = matches!(action_space, SpaceArtifact::Continuous { .. });
    // The artifact tells the noises apart by the action space; so did `Policy::new`.
    let expert_noise = match (input.u8()?, continuous) {
        (0, _) => Vec::new(),
        (1, true) => input.f64s()?,
        (2, false) => vec![input.f64()?],
        (1 | 2, _) => {
            return Err(ArtifactError::from(LearnError::InvalidConfig(
                "the expert noise does not match the action space".into(),
            ))
            .within("expert_noise"))
        }
        (tag, _) => return Err(unknown("expert noise", tag)),
    };
    let count = input.count(1)?;
    let mut parts = Vec::with_capacity(count);
    for j in 0..count {
        let part = read_part(&mut input, format).map_err(|e| e.within(&format!("parts[{j}]")))?;
        parts.push(part);
    }
    match input.bytes.len() {
        0 => Ok((
            maps,
            PolicyArtifact {
                action_space,
                structure,
                mixture_weights,
                steps_per_part,
                expert_noise,
                parts,
            },
        )),
        extra => Err(ArtifactError::TrailingBytes(extra)),
    }
}

fn unknown(what: &'static str, tag: u8) -> ArtifactError {
    ArtifactError::UnknownTag { what, tag }
}

fn read_space(input: &mut Reader) -> Result<SpaceArtifact, ArtifactError> {
    match input.u8()? {
        0 => Ok(SpaceArtifact::Continuous {
            low: input.f32s()?,
            high: input.f32s()?,
        }),
        1 => Ok(SpaceArtifact::Discrete { n: input.u32()? }),
        2 => Ok(SpaceArtifact::MultiDiscrete {
            nvec: input.u32s()?,
        }),
        tag => Err(unknown("action space", tag)),
    }
}

fn read_part(input: &mut Reader, format: u8) -> Result<PartArtifact<SharedMap>, ArtifactError> {
    match input.u8()? {
        0 => read_linear(input, format).map(PartArtifact::Linear),
        1 => read_mlp(input).map(PartArtifact::Mlp),
        2 => read_cnn(input).map(PartArtifact::Cnn),
        4 => read_cnn_layers(input).map(PartArtifact::Cnn),
        3 => Ok(PartArtifact::Beta(BetaArtifact {
            network: read_mlp(input)?,
            low: input.f32s()?,
            high: input.f32s()?,
        })),
        tag => Err(unknown("part kind", tag)),
    }
}

fn read_linear(input: &mut Reader, format: u8) -> Result<LinearArtifact<SharedMap>, ArtifactError> {
    let input_dim = input.u32()?;
    let map = input.u32()?;
    let (basis, input_mean, input_scale) = if format == FORMAT_1 {
        (0, Vec::new(), Vec::new())
    } else {
        (input.u8()?, input.f64s()?, input.f64s()?)
    };
    let basis = match (map, basis) {
        (0, 0) => Basis::Identity,
        (0, POLYNOMIAL_BASIS) => Basis::Polynomial {
            degree: POLYNOMIAL_DEGREE,
        },
        (j, 0) => Basis::RandomFourier(SharedMap { map: j - 1 }),
        (_, basis) => return Err(unknown("basis", basis).within("feature_map")),
    };
    let rows = input.u32()?;
    let cols = input.u32()?;
    let (r, c) = (rows as usize, cols as usize);
    let column_major = input.f64s_exact(r.checked_mul(c).ok_or(ArtifactError::Truncated)?)?;
    Ok(LinearArtifact {
        feature_map: FeatureMapArtifact {
            input_dim,
            basis,
            input_mean,
            input_scale,
        },
        outputs: rows,
        features: cols,
        weights: (0..r * c)
            .map(|i| column_major[(i % c) * r + i / c])
            .collect(),
    })
}

fn read_mlp(input: &mut Reader) -> Result<MlpArtifact, ArtifactError> {
    // A dense layer takes at least 16 bytes (its four counts).
    let count = input.count(16)?;
    Ok(MlpArtifact {
        layers: (0..count)
            .map(|_| read_dense(input))
            .collect::<Result<_, _>>()?,
        input_mean: input.f32s()?,
        input_scale: input.f32s()?,
    })
}

/// Part 2, the fixed network.
fn read_cnn(input: &mut Reader) -> Result<CnnArtifact, ArtifactError> {
    let mut numbers = [0u32; 10];
    for n in &mut numbers {
        *n = input.u32()?;
    }
    let [height, width, extra, c0, c1, k0, k1, s0, s1, dense] = numbers;
    let conv = vec![read_dense(input)?, read_dense(input)?];
    let hidden = read_dense(input)?;
    check_widths("convolution filters", &[c0, c1], &conv)?;
    check_widths(
        "dense layer outputs",
        &[dense],
        std::slice::from_ref(&hidden),
    )?;
    Ok(CnnArtifact {
        height,
        width,
        extra,
        kernels: vec![k0, k1],
        strides: vec![s0, s1],
        conv,
        hidden,
        output: read_dense(input)?,
        extra_mean: input.f32s()?,
        extra_scale: input.f32s()?,
        channels: 1,
        frames: 1,
        more_hidden: Vec::new(),
    })
}

/// Part 4, a network of chosen layers.
fn read_cnn_layers(input: &mut Reader) -> Result<CnnArtifact, ArtifactError> {
    let mut numbers = [0u32; 5];
    for n in &mut numbers {
        *n = input.u32()?;
    }
    let [height, width, channels, frames, extra] = numbers;
    let filters = input.u32s()?;
    let kernels = input.u32s()?;
    let strides = input.u32s()?;
    let dense = input.u32s()?;
    let conv = (0..filters.len())
        .map(|_| read_dense(input))
        .collect::<Result<Vec<_>, _>>()?;
    let mut hidden = (0..dense.len())
        .map(|_| read_dense(input))
        .collect::<Result<Vec<_>, _>>()?;
    check_widths("convolution filters", &filters, &conv)?;
    check_widths("dense layer outputs", &dense, &hidden)?;
    if hidden.is_empty() {
        return Err(ArtifactError::Missing.within("hidden"));
    }
    let first = hidden.remove(0);
    Ok(CnnArtifact {
        height,
        width,
        extra,
        kernels,
        strides,
        conv,
        hidden: first,
        output: read_dense(input)?,
        extra_mean: input.f32s()?,
        extra_scale: input.f32s()?,
        channels,
        frames,
        more_hidden: hidden,
    })
}

/// The widths the layout states agree with the layers' outputs (the artifact, like the wire,
/// reads the widths from the layers).
fn check_widths(
    what: &'static str,
    widths: &[u32],
    layers: &[DenseArtifact],
) -> Result<(), ArtifactError> {
    for (&width, layer) in widths.iter().zip(layers) {
        if width != layer.outputs {
            return Err(NnError::ShapeMismatch {
                what,
                expected: width as usize,
                found: layer.outputs as usize,
            }
            .into());
        }
    }
    Ok(())
}

fn read_dense(input: &mut Reader) -> Result<DenseArtifact, ArtifactError> {
    Ok(DenseArtifact {
        outputs: input.u32()?,
        inputs: input.u32()?,
        weights: input.f32s()?,
        bias: input.f32s()?,
    })
}

/// The bytes not read yet.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], ArtifactError> {
        let (head, rest) = self
            .bytes
            .split_first_chunk::<N>()
            .ok_or(ArtifactError::Truncated)?;
        self.bytes = rest;
        Ok(*head)
    }

    fn u8(&mut self) -> Result<u8, ArtifactError> {
        Ok(u8::from_le_bytes(self.take()?))
    }

    fn u32(&mut self) -> Result<u32, ArtifactError> {
        Ok(u32::from_le_bytes(self.take()?))
    }

    fn i64(&mut self) -> Result<i64, ArtifactError> {
        Ok(i64::from_le_bytes(self.take()?))
    }

    fn f64(&mut self) -> Result<f64, ArtifactError> {
        Ok(f64::from_le_bytes(self.take()?))
    }

    /// A count of items taking at least `width` bytes each, refused when the bytes left cannot
    /// hold them, so a damaged count never asks for a huge allocation.
    fn count(&mut self, width: usize) -> Result<usize, ArtifactError> {
        let n = self.u32()? as usize;
        if n.saturating_mul(width) > self.bytes.len() {
            return Err(ArtifactError::Truncated);
        }
        Ok(n)
    }

    fn u32s(&mut self) -> Result<Vec<u32>, ArtifactError> {
        let n = self.count(4)?;
        (0..n).map(|_| self.u32()).collect()
    }

    fn f32s(&mut self) -> Result<Vec<f32>, ArtifactError> {
        let n = self.count(4)?;
        (0..n)
            .map(|_| Ok(f32::from_le_bytes(self.take()?)))
            .collect()
    }

    fn f64s(&mut self) -> Result<Vec<f64>, ArtifactError> {
        let n = self.count(8)?;
        self.f64s_exact(n)
    }

    /// `n` f64 values with no count in front.
    fn f64s_exact(&mut self, n: usize) -> Result<Vec<f64>, ArtifactError> {
        if n.saturating_mul(8) > self.bytes.len() {
            return Err(ArtifactError::Truncated);
        }
        (0..n).map(|_| self.f64()).collect()
    }
}
