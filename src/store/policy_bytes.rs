//! The stored form of a policy version: a compact little-endian binary encoding, whose random
//! Fourier maps are kept once per run in the `feature_maps` table (`versions.rs`) and named by
//! key from every version and part that uses them. A run with D = 512 features on 32 inputs
//! stores its 128 KiB Ω once, not once per version and ensemble member.
//!
//! Why a form of our own and not the protobuf encoding of the wire's `Policy` (`types.proto`):
//!
//! - the wire message spells out every part's feature map, so a five-member ensemble carries
//!   Ω five times, and a single linear policy carries its weights twice (in `parts` and in the
//!   top-level fields clients evaluate); the stored form has to name a shared Ω instead, and
//!   the wire has no field for that;
//! - the generated types and prost live above the store (`proto`, see `docs/ARCHITECTURE.md`),
//!   and the trainer publishes versions without any transport.
//!
//! The bytes hold exactly what the learners' types hold, so a version reads back equal (`==`)
//! to what was published: f64 weights as f64, the networks' f32 weights as f32. Reading runs the
//! same checks as building (`Policy::new`, `LinearPolicy::new`, `Dense::from_row_major`, …) and
//! checks every count against the bytes left before allocating, so damaged bytes come back as
//! an error, never as a panic or an inconsistent policy.
//!
//! Layout (integers and floats little-endian; `[T]` is a u32 count followed by that many T):
//!
//! ```text
//! policy    = format: u8 (= 2) · maps: [i64] · space · structure · noise · parts: [part]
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
//!             (any other network; the fixed one keeps writing part 2)
//! beta      = mlp · low: [f32] · high: [f32]
//! dense     = outputs: u32 · inputs: u32 · weights: [f32], row-major · bias: [f32]
//! ```
//!
//! Format 1, written before input standardisation and the polynomial map, is read as well: its
//! `linear` has no basis, mean or scale (`input_dim · map · rows · cols · weights`).

use nalgebra::DMatrix;
use sha2::{Digest, Sha256};

use crate::domain::learner::POLYNOMIAL_DEGREE;
use crate::domain::{ActionSpace, FeatureMapSpec};
use crate::learn::beta::BetaPolicy;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::features::Standardization;
use crate::learn::mlp::{Dense, Mlp};
use crate::learn::model::{ExpertNoise, Part, Policy, Structure};
use crate::learn::{FeatureMap, LinearPolicy};

/// The first byte of every stored policy; a later layout takes the next number.
const FORMAT: u8 = 2;

/// The layout before input standardisation and the polynomial map, still read.
const FORMAT_1: u8 = 1;

/// A linear part's basis byte for the degree-2 polynomial map (0: the identity, or the shared
/// random Fourier map the part names).
const POLYNOMIAL_BASIS: u8 = 2;

/// The distinct random Fourier maps of a policy's linear parts, in order of first use: the
/// maps `feature_maps` must hold before [`encode`] can name them.
pub fn shared_maps(policy: &Policy) -> Vec<&FeatureMap> {
    let mut maps: Vec<&FeatureMap> = Vec::new();
    for part in &policy.parts {
        if let Part::Linear(p) = part {
            let map = &p.feature_map;
            // Parts that differ only in their standardisation share one stored Ω.
            if map.random_fourier_parts().is_some() && !maps.iter().any(|m| m.same_basis(map)) {
                maps.push(map);
            }
        }
    }
    maps
}

/// SHA-256 of a random Fourier map's numbers (n, s, Ω, b), with Ω and b given as their
/// little-endian bytes: the same map gets the same digest, so a run stores it once.
pub fn map_digest(input_dim: usize, scale: f64, omega: &[u8], phase: &[u8]) -> Vec<u8> {
    let mut hash = Sha256::new();
    hash.update((input_dim as u64).to_le_bytes());
    hash.update(scale.to_le_bytes());
    hash.update((omega.len() as u64).to_le_bytes());
    hash.update(omega);
    hash.update(phase);
    hash.finalize().to_vec()
}

/// The bytes of `policy`; `keys[j]` is the stored key of `shared_maps(policy)[j]`.
pub fn encode(policy: &Policy, keys: &[i64]) -> Vec<u8> {
    let maps = shared_maps(policy);
    debug_assert_eq!(maps.len(), keys.len(), "one key per shared map");
    let mut out = Writer::default();
    out.u8(FORMAT);
    out.len(keys.len());
    for &key in keys {
        out.bytes(&key.to_le_bytes());
    }
    write_space(&mut out, &policy.action_space);
    write_structure(&mut out, &policy.structure);
    match &policy.expert_noise {
        None => out.u8(0),
        Some(ExpertNoise::Gaussian { covariance }) => {
            out.u8(1);
            out.f64s(covariance);
        }
        Some(ExpertNoise::RandomAction { probability }) => {
            out.u8(2);
            out.bytes(&probability.to_le_bytes());
        }
    }
    out.len(policy.parts.len());
    for part in &policy.parts {
        write_part(&mut out, part, &maps);
    }
    out.0
}

/// The keys of the feature maps that stored `bytes` name, in the order [`decode`] wants the
/// maps.
pub fn map_keys(bytes: &[u8]) -> Result<Vec<i64>, String> {
    let mut input = Reader { bytes };
    read_keys(&mut input)
}

/// Reads back [`encode`]; `maps[j]` is the map keyed by `map_keys(bytes)[j]`.
pub fn decode(bytes: &[u8], maps: &[FeatureMap]) -> Result<Policy, String> {
    let mut input = Reader { bytes };
    let (format, keys) = read_header(&mut input)?;
    if keys.len() != maps.len() {
        return Err(format!(
            "names {} feature maps, {} given",
            keys.len(),
            maps.len()
        ));
    }
    let space = read_space(&mut input)?;
    let structure = read_structure(&mut input)?;
    let expert_noise = match input.u8()? {
        0 => None,
        1 => Some(ExpertNoise::Gaussian {
            covariance: input.f64s()?,
        }),
        2 => Some(ExpertNoise::RandomAction {
            probability: input.f64()?,
        }),
        tag => return Err(format!("unknown expert noise {tag}")),
    };
    let count = input.count(1)?;
    let mut parts = Vec::with_capacity(count);
    for j in 0..count {
        let part =
            read_part(&mut input, format, &space, maps).map_err(|e| format!("part {j}: {e}"))?;
        parts.push(part);
    }
    input.finish()?;
    Policy::new(structure, parts, space, expert_noise).map_err(|e| e.to_string())
}

fn write_space(out: &mut Writer, space: &ActionSpace) {
    match space {
        ActionSpace::Continuous { low, high } => {
            out.u8(0);
            out.f32s(low);
            out.f32s(high);
        }
        ActionSpace::Discrete { n } => {
            out.u8(1);
            out.u32(*n);
        }
        ActionSpace::MultiDiscrete { nvec } => {
            out.u8(2);
            out.len(nvec.len());
            for &n in nvec {
                out.u32(n);
            }
        }
    }
}

fn write_structure(out: &mut Writer, structure: &Structure) {
    match structure {
        Structure::Single => out.u8(0),
        Structure::Ensemble => out.u8(1),
        Structure::Mixture { weights } => {
            out.u8(2);
            out.f64s(weights);
        }
        Structure::PerTimestep { steps_per_part } => {
            out.u8(3);
            out.u32(*steps_per_part);
        }
    }
}

fn write_part(out: &mut Writer, part: &Part, maps: &[&FeatureMap]) {
    match part {
        Part::Linear(p) => {
            out.u8(0);
            let feature_map = &p.feature_map;
            out.len(feature_map.input_dim());
            // No shared map is 0; a random Fourier map is always among the shared maps.
            let map = maps
                .iter()
                .position(|m| m.same_basis(feature_map))
                .map_or(0, |j| j + 1);
            out.len(map);
            out.u8(if feature_map.is_polynomial() {
                POLYNOMIAL_BASIS
            } else {
                0
            });
            match feature_map.standardization() {
                Some(s) => {
                    out.f64s(s.mean());
                    out.f64s(s.scale());
                }
                None => {
                    out.f64s(&[]);
                    out.f64s(&[]);
                }
            }
            out.len(p.weights.nrows());
            out.len(p.weights.ncols());
            for w in p.weights.as_slice() {
                out.bytes(&w.to_le_bytes());
            }
        }
        Part::Mlp(m) => {
            out.u8(1);
            write_mlp(out, m);
        }
        Part::Cnn(c) => write_cnn(out, c),
        Part::Beta(b) => {
            out.u8(3);
            write_mlp(out, b.network());
            out.f32s(b.low());
            out.f32s(b.high());
        }
    }
}

/// A CNN as part 2 when it is the fixed network (so its bytes are what they always were),
/// else as part 4.
fn write_cnn(out: &mut Writer, c: &Cnn) {
    let config = c.config();
    let fixed = config.image_channels == 1
        && config.frames == 1
        && config.channels.len() == 2
        && config.dense.len() == 1;
    if fixed {
        out.u8(2);
        for value in [config.height, config.width, config.extra]
            .into_iter()
            .chain(config.channels.iter().copied())
            .chain(config.kernels.iter().copied())
            .chain(config.strides.iter().copied())
            .chain(config.dense.iter().copied())
        {
            out.len(value);
        }
    } else {
        out.u8(4);
        for value in [
            config.height,
            config.width,
            config.image_channels,
            config.frames,
            config.extra,
        ] {
            out.len(value);
        }
        for list in [
            &config.channels,
            &config.kernels,
            &config.strides,
            &config.dense,
        ] {
            out.len(list.len());
            list.iter().for_each(|&v| out.len(v));
        }
    }
    for layer in c.conv_layers().iter().chain(c.hidden_layers()) {
        write_dense(out, layer);
    }
    write_dense(out, c.output_layer());
    out.f32s(c.extra_mean());
    out.f32s(c.extra_scale());
}

fn write_mlp(out: &mut Writer, mlp: &Mlp) {
    out.len(mlp.layers().len());
    for layer in mlp.layers() {
        write_dense(out, layer);
    }
    out.f32s(mlp.input_mean());
    out.f32s(mlp.input_scale());
}

fn write_dense(out: &mut Writer, layer: &Dense) {
    out.len(layer.outputs());
    out.len(layer.inputs());
    out.f32s(&layer.weights_row_major());
    out.f32s(layer.bias().as_slice());
}

fn read_keys(input: &mut Reader) -> Result<Vec<i64>, String> {
    read_header(input).map(|(_, keys)| keys)
}

/// The format byte and the keys of the shared maps.
fn read_header(input: &mut Reader) -> Result<(u8, Vec<i64>), String> {
    let format = match input.u8()? {
        format @ (FORMAT | FORMAT_1) => format,
        other => return Err(format!("unknown policy format {other}")),
    };
    let count = input.count(8)?;
    let keys = (0..count).map(|_| input.i64()).collect::<Result<_, _>>()?;
    Ok((format, keys))
}

fn read_space(input: &mut Reader) -> Result<ActionSpace, String> {
    match input.u8()? {
        0 => Ok(ActionSpace::Continuous {
            low: input.f32s()?,
            high: input.f32s()?,
        }),
        1 => Ok(ActionSpace::Discrete { n: input.u32()? }),
        2 => {
            let count = input.count(4)?;
            let nvec = (0..count)
                .map(|_| input.u32())
                .collect::<Result<Vec<_>, _>>()?;
            Ok(ActionSpace::MultiDiscrete { nvec })
        }
        tag => Err(format!("unknown action space {tag}")),
    }
}

fn read_structure(input: &mut Reader) -> Result<Structure, String> {
    match input.u8()? {
        0 => Ok(Structure::Single),
        1 => Ok(Structure::Ensemble),
        2 => Ok(Structure::Mixture {
            weights: input.f64s()?,
        }),
        3 => Ok(Structure::PerTimestep {
            steps_per_part: input.u32()?,
        }),
        tag => Err(format!("unknown structure {tag}")),
    }
}

fn read_part(
    input: &mut Reader,
    format: u8,
    space: &ActionSpace,
    maps: &[FeatureMap],
) -> Result<Part, String> {
    match input.u8()? {
        0 => read_linear(input, format, space, maps).map(Part::Linear),
        1 => read_mlp(input).map(Part::Mlp),
        2 => read_cnn(input).map(|c| Part::Cnn(Box::new(c))),
        4 => read_cnn_layers(input).map(|c| Part::Cnn(Box::new(c))),
        3 => {
            let network = read_mlp(input)?;
            let low = input.f32s()?;
            let high = input.f32s()?;
            BetaPolicy::from_parts(network, low, high)
                .map(Part::Beta)
                .map_err(|e| e.to_string())
        }
        tag => Err(format!("unknown part kind {tag}")),
    }
}

fn read_linear(
    input: &mut Reader,
    format: u8,
    space: &ActionSpace,
    maps: &[FeatureMap],
) -> Result<LinearPolicy, String> {
    let input_dim = input.usize()?;
    let map = input.usize()?;
    let (basis, mean, scale) = if format == FORMAT_1 {
        (0, Vec::new(), Vec::new())
    } else {
        (input.u8()?, input.f64s()?, input.f64s()?)
    };
    let feature_map = match (map, basis) {
        (0, 0) => {
            FeatureMap::new(&FeatureMapSpec::Identity, input_dim).map_err(|e| e.to_string())?
        }
        (0, POLYNOMIAL_BASIS) => FeatureMap::new(
            &FeatureMapSpec::Polynomial {
                degree: POLYNOMIAL_DEGREE,
            },
            input_dim,
        )
        .map_err(|e| e.to_string())?,
        (j, 0) if j > 0 => maps
            .get(j - 1)
            .cloned()
            .ok_or_else(|| format!("names feature map {j} of {}", maps.len()))?,
        (j, basis) => return Err(format!("names feature map {j} with basis {basis}")),
    };
    if feature_map.input_dim() != input_dim {
        return Err(format!(
            "reads {input_dim} inputs, its feature map {}",
            feature_map.input_dim()
        ));
    }
    let standardization = match (mean.is_empty(), scale.is_empty()) {
        (true, true) => None,
        _ => Some(Standardization::new(mean, scale).map_err(|e| e.to_string())?),
    };
    let feature_map = feature_map
        .with_standardization(standardization)
        .map_err(|e| e.to_string())?;
    let rows = input.usize()?;
    let cols = input.usize()?;
    let values = rows
        .checked_mul(cols)
        .ok_or_else(|| format!("{rows} x {cols} weights overflow"))?;
    let weights = input.f64s_exact(values)?;
    LinearPolicy::new(
        feature_map,
        DMatrix::from_vec(rows, cols, weights),
        space.clone(),
    )
    .map_err(|e| e.to_string())
}

fn read_mlp(input: &mut Reader) -> Result<Mlp, String> {
    // A dense layer takes at least 16 bytes (its four counts).
    let count = input.count(16)?;
    let layers = (0..count)
        .map(|_| read_dense(input))
        .collect::<Result<Vec<_>, _>>()?;
    let input_mean = input.f32s()?;
    let input_scale = input.f32s()?;
    Mlp::from_layers(layers, input_mean, input_scale).map_err(|e| e.to_string())
}

fn read_cnn(input: &mut Reader) -> Result<Cnn, String> {
    let mut numbers = [0usize; 10];
    for n in &mut numbers {
        *n = input.usize()?;
    }
    let [height, width, extra, c0, c1, k0, k1, s0, s1, dense] = numbers;
    let config = CnnConfig {
        height,
        width,
        extra,
        channels: vec![c0, c1],
        kernels: vec![k0, k1],
        strides: vec![s0, s1],
        dense: vec![dense],
        ..CnnConfig::default()
    };
    read_cnn_weights(input, config)
}

fn read_cnn_layers(input: &mut Reader) -> Result<Cnn, String> {
    let mut numbers = [0usize; 5];
    for n in &mut numbers {
        *n = input.usize()?;
    }
    let [height, width, image_channels, frames, extra] = numbers;
    let mut lists: [Vec<usize>; 4] = Default::default();
    for list in &mut lists {
        let n = input.count(4)?;
        *list = (0..n).map(|_| input.usize()).collect::<Result<_, _>>()?;
    }
    let [channels, kernels, strides, dense] = lists;
    let config = CnnConfig {
        height,
        width,
        image_channels,
        frames,
        extra,
        channels,
        kernels,
        strides,
        dense,
    };
    read_cnn_weights(input, config)
}

/// The layers and extra normalisation of a CNN of `config`, checked by `Cnn::from_parts`.
fn read_cnn_weights(input: &mut Reader, config: CnnConfig) -> Result<Cnn, String> {
    let conv = (0..config.channels.len())
        .map(|_| read_dense(input))
        .collect::<Result<Vec<_>, _>>()?;
    let hidden = (0..config.dense.len())
        .map(|_| read_dense(input))
        .collect::<Result<Vec<_>, _>>()?;
    let output = read_dense(input)?;
    let extra_mean = input.f32s()?;
    let extra_scale = input.f32s()?;
    Cnn::from_parts(config, conv, hidden, output, extra_mean, extra_scale)
        .map_err(|e| e.to_string())
}

fn read_dense(input: &mut Reader) -> Result<Dense, String> {
    let outputs = input.usize()?;
    let inputs = input.usize()?;
    let weights = input.f32s()?;
    let bias = input.f32s()?;
    Dense::from_row_major(outputs, inputs, &weights, &bias).map_err(|e| e.to_string())
}

/// The bytes being written.
#[derive(Default)]
struct Writer(Vec<u8>);

impl Writer {
    fn bytes(&mut self, bytes: &[u8]) {
        self.0.extend_from_slice(bytes);
    }

    fn u8(&mut self, value: u8) {
        self.0.push(value);
    }

    fn u32(&mut self, value: u32) {
        self.bytes(&value.to_le_bytes());
    }

    /// A count or a dimension, as u32.
    fn len(&mut self, value: usize) {
        self.u32(
            u32::try_from(value)
                .expect("under 2^32: the learners' size limits keep every count far below"),
        );
    }

    fn f32s(&mut self, values: &[f32]) {
        self.len(values.len());
        for v in values {
            self.bytes(&v.to_le_bytes());
        }
    }

    fn f64s(&mut self, values: &[f64]) {
        self.len(values.len());
        for v in values {
            self.bytes(&v.to_le_bytes());
        }
    }
}

/// The bytes not read yet.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl<'a> Reader<'a> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let Some((head, rest)) = self.bytes.split_first_chunk::<N>() else {
            return Err(format!("ends after {} more bytes", self.bytes.len()));
        };
        self.bytes = rest;
        Ok(*head)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(u8::from_le_bytes(self.take()?))
    }

    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take()?))
    }

    fn usize(&mut self) -> Result<usize, String> {
        Ok(self.u32()? as usize)
    }

    fn i64(&mut self) -> Result<i64, String> {
        Ok(i64::from_le_bytes(self.take()?))
    }

    fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_le_bytes(self.take()?))
    }

    /// A count of items taking at least `width` bytes each, refused when the bytes left cannot
    /// hold them, so a damaged count never asks for a huge allocation.
    fn count(&mut self, width: usize) -> Result<usize, String> {
        let n = self.usize()?;
        if n.saturating_mul(width) > self.bytes.len() {
            return Err(format!(
                "counts {n} items of {width} bytes with {} bytes left",
                self.bytes.len()
            ));
        }
        Ok(n)
    }

    fn f32s(&mut self) -> Result<Vec<f32>, String> {
        let n = self.count(4)?;
        (0..n)
            .map(|_| Ok(f32::from_le_bytes(self.take()?)))
            .collect()
    }

    fn f64s(&mut self) -> Result<Vec<f64>, String> {
        let n = self.count(8)?;
        self.f64s_exact(n)
    }

    /// `n` f64 values with no count in front.
    fn f64s_exact(&mut self, n: usize) -> Result<Vec<f64>, String> {
        if n.saturating_mul(8) > self.bytes.len() {
            return Err(format!(
                "wants {n} f64 values with {} bytes left",
                self.bytes.len()
            ));
        }
        (0..n).map(|_| self.f64()).collect()
    }

    fn finish(self) -> Result<(), String> {
        match self.bytes.len() {
            0 => Ok(()),
            extra => Err(format!("{extra} bytes after the policy")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rff(features: usize, input_dim: usize, seed: u64) -> FeatureMap {
        let spec = FeatureMapSpec::RandomFourier {
            features,
            bandwidth: 0.7,
            seed,
        };
        FeatureMap::new(&spec, input_dim).expect("a valid map")
    }

    /// A linear part on `map` with weights that differ in every entry.
    fn linear(map: &FeatureMap, space: &ActionSpace, salt: f64) -> Part {
        let weights = DMatrix::from_fn(space.outputs(), map.dim(), |r, c| {
            ((r * 31 + c * 7) as f64 * 0.37 + salt).sin()
        });
        Part::Linear(LinearPolicy::new(map.clone(), weights, space.clone()).expect("valid"))
    }

    fn round_trip(policy: &Policy) -> Vec<u8> {
        let maps: Vec<FeatureMap> = shared_maps(policy).into_iter().cloned().collect();
        let keys: Vec<i64> = (0..maps.len() as i64).map(|j| 40 + 3 * j).collect();
        let bytes = encode(policy, &keys);
        assert_eq!(map_keys(&bytes).expect("the keys"), keys);
        assert_eq!(&decode(&bytes, &maps).expect("reads back"), policy);
        bytes
    }

    fn boxed(k: usize) -> ActionSpace {
        ActionSpace::Continuous {
            low: vec![-1.5; k],
            high: vec![2.0; k],
        }
    }

    fn policies() -> Vec<Policy> {
        let discrete = ActionSpace::Discrete { n: 3 };
        let multi = ActionSpace::MultiDiscrete {
            nvec: vec![3, 2, 4],
        };
        let identity = FeatureMap::new(&FeatureMapSpec::Identity, 4).expect("valid");
        let (a, b) = (rff(16, 4, 1), rff(8, 4, 2));
        let mut mlp = Mlp::new(4, &[5, 3], 2, 9).expect("valid");
        mlp.set_normalisation(vec![0.5, -1.0, 0.0, 2.0], vec![1.0, 0.25, 3.0, 0.5])
            .expect("valid");
        let cnn_config = CnnConfig {
            height: 9,
            width: 8,
            extra: 2,
            channels: vec![2, 3],
            kernels: vec![3, 2],
            strides: vec![2, 1],
            dense: vec![4],
            ..CnnConfig::default()
        };
        let cnn = Cnn::new(cnn_config, 3, 5).expect("valid");
        let stacked_rgb = CnnConfig {
            height: 7,
            width: 6,
            image_channels: 3,
            frames: 2,
            extra: 1,
            channels: vec![3, 4, 2],
            kernels: vec![3, 2, 2],
            strides: vec![1, 1, 2],
            dense: vec![5, 4],
        };
        let stacked_rgb = Cnn::new(stacked_rgb, 2, 6).expect("valid");
        let beta = BetaPolicy::new(4, 6, vec![-1.5, -1.5], vec![2.0, 2.0], 3).expect("valid");
        let standardization = |salt: f64| {
            Some(
                Standardization::new(
                    vec![0.5 + salt, -1.0, 0.0, 2.0],
                    vec![1.0, 0.25, 3.0 + salt, 0.5],
                )
                .expect("valid"),
            )
        };
        let polynomial = FeatureMap::new(&FeatureMapSpec::Polynomial { degree: 2 }, 4)
            .and_then(|m| m.with_standardization(standardization(0.0)))
            .expect("valid");
        let (a1, a2) = (
            a.with_standardization(standardization(1.0)).expect("valid"),
            a.with_standardization(standardization(2.0)).expect("valid"),
        );
        vec![
            // SMILe's parts: one Ω under two standardisations, a polynomial and a plain map.
            Policy::new(
                Structure::Mixture {
                    weights: vec![0.25, 0.25, 0.25, 0.25],
                },
                vec![
                    linear(&a1, &discrete, 0.0),
                    linear(&a2, &discrete, 1.0),
                    linear(&polynomial, &discrete, 2.0),
                    linear(&a, &discrete, 3.0),
                ],
                discrete.clone(),
                None,
            )
            .expect("valid"),
            Policy::single(linear(&polynomial, &boxed(2), 0.3), boxed(2)),
            Policy::new(
                Structure::Ensemble,
                (0..2).map(|j| linear(&a1, &multi, j as f64)).collect(),
                multi.clone(),
                Some(ExpertNoise::RandomAction { probability: 0.1 }),
            )
            .expect("valid"),
            Policy::new(
                Structure::Single,
                vec![linear(&identity, &boxed(2), 0.1)],
                boxed(2),
                Some(ExpertNoise::Gaussian {
                    covariance: vec![0.3, 0.1, 0.1, 0.2],
                }),
            )
            .expect("valid"),
            Policy::new(
                Structure::Ensemble,
                (0..3).map(|j| linear(&a, &discrete, j as f64)).collect(),
                discrete.clone(),
                Some(ExpertNoise::RandomAction { probability: 0.15 }),
            )
            .expect("valid"),
            Policy::new(
                Structure::Mixture {
                    weights: vec![0.2, 0.3, 0.5],
                },
                vec![
                    linear(&a, &discrete, 0.0),
                    linear(&b, &discrete, 1.0),
                    linear(&identity, &discrete, 2.0),
                ],
                discrete.clone(),
                None,
            )
            .expect("valid"),
            Policy::new(
                Structure::PerTimestep { steps_per_part: 4 },
                vec![Part::Mlp(mlp.clone()), Part::Mlp(mlp)],
                boxed(2),
                None,
            )
            .expect("valid"),
            Policy::single(Part::Cnn(Box::new(cnn)), discrete),
            Policy::single(Part::Cnn(Box::new(stacked_rgb)), boxed(2)),
            Policy::single(Part::Beta(beta), boxed(2)),
        ]
    }

    #[test]
    fn every_structure_and_part_kind_reads_back_equal() {
        let policies = policies();
        for policy in &policies {
            round_trip(policy);
        }
        // The ensemble names its one map once, the mixture its two distinct maps, and the
        // standardised mixture its one Ω once.
        assert_eq!(shared_maps(&policies[4]).len(), 1);
        assert_eq!(shared_maps(&policies[5]).len(), 2);
        assert_eq!(shared_maps(&policies[3]).len(), 0);
        assert_eq!(shared_maps(&policies[0]).len(), 1);
        assert_eq!(shared_maps(&policies[1]).len(), 0);
    }

    /// A version written in format 1 (before standardisation and the polynomial map) reads back
    /// as the identity and random Fourier policy it was.
    #[test]
    fn format_1_still_reads() {
        let map = rff(3, 2, 8);
        let mut bytes = vec![FORMAT_1];
        let push_u32 = |bytes: &mut Vec<u8>, v: u32| bytes.extend_from_slice(&v.to_le_bytes());
        push_u32(&mut bytes, 1); // one shared map
        bytes.extend_from_slice(&17i64.to_le_bytes());
        bytes.push(1); // discrete
        push_u32(&mut bytes, 2);
        bytes.push(1); // ensemble
        bytes.push(0); // no noise
        push_u32(&mut bytes, 2); // two parts
        let weights = |dim: usize| DMatrix::from_fn(2, dim, |r, c| (r * 10 + c) as f64 * 0.5);
        for (j, dim) in [(0u32, 3usize), (1, 6)] {
            bytes.push(0); // linear
            push_u32(&mut bytes, 2);
            push_u32(&mut bytes, j);
            push_u32(&mut bytes, 2);
            push_u32(&mut bytes, dim as u32);
            for w in weights(dim).as_slice() {
                bytes.extend_from_slice(&w.to_le_bytes());
            }
        }
        assert_eq!(map_keys(&bytes).expect("keys"), vec![17]);
        let policy = decode(&bytes, std::slice::from_ref(&map)).expect("format 1 reads");
        let space = ActionSpace::Discrete { n: 2 };
        let identity = FeatureMap::new(&FeatureMapSpec::Identity, 2).expect("valid");
        let expected = Policy::new(
            Structure::Ensemble,
            vec![
                Part::Linear(LinearPolicy::new(identity, weights(3), space.clone()).expect("ok")),
                Part::Linear(LinearPolicy::new(map, weights(6), space.clone()).expect("ok")),
            ],
            space,
            None,
        )
        .expect("valid");
        assert_eq!(policy, expected);
        // Written again, it is format 2 and reads back equal.
        round_trip(&policy);
    }

    #[test]
    fn the_fixed_cnn_keeps_its_bytes_and_a_layered_one_takes_part_4() {
        // format · no maps · space · single · no noise · one part: its tag after 16 bytes for
        // a discrete space, 36 for a box of two dimensions (two [f32] of 2).
        let policies = policies();
        let cnns: Vec<&Policy> = policies
            .iter()
            .filter(|p| matches!(p.parts[0], Part::Cnn(_)))
            .collect();
        let (fixed, layered) = (cnns[0], cnns[1]);
        assert_eq!(
            encode(fixed, &[])[16],
            2,
            "the fixed network is written as before"
        );
        assert_eq!(encode(layered, &[])[36], 4);
        // The fixed network's part, as the writer before chosen layers wrote it.
        let Part::Cnn(c) = &fixed.parts[0] else {
            panic!("a CNN")
        };
        let mut old = vec![2u8];
        for v in [9u32, 8, 2, 2, 3, 3, 2, 2, 1, 4] {
            old.extend_from_slice(&v.to_le_bytes());
        }
        let mut layers = Writer::default();
        for layer in c.conv_layers().iter().chain(c.hidden_layers()) {
            write_dense(&mut layers, layer);
        }
        write_dense(&mut layers, c.output_layer());
        layers.f32s(c.extra_mean());
        layers.f32s(c.extra_scale());
        old.extend_from_slice(&layers.0);
        assert_eq!(&encode(fixed, &[])[16..], &old[..]);
    }

    #[test]
    fn a_random_fourier_part_stores_its_weights_and_no_omega() {
        // Logistic regression on 32 inputs with D = 512: 4 classes × 545 features, five members.
        let map = rff(512, 32, 7);
        let space = ActionSpace::Discrete { n: 4 };
        let members = (0..5).map(|j| linear(&map, &space, j as f64)).collect();
        let policy = Policy::new(Structure::Ensemble, members, space, None).expect("valid");
        let bytes = round_trip(&policy);
        let weights = 5 * 4 * 545 * 8;
        assert!(
            // Per member 25 bytes of shape and basis; the rest is the header.
            bytes.len() >= weights && bytes.len() < weights + 192,
            "{} bytes for {weights} bytes of weights",
            bytes.len()
        );
        let json = serde_json::to_string(&policy).expect("serializable").len();
        assert!(
            json > 20 * bytes.len(),
            "JSON {json} bytes, binary {}",
            bytes.len()
        );
        // One member alone: its weights, and Ω (stored once per run) no longer in every version.
        let single = Policy::single(policy.parts[0].clone(), policy.action_space.clone());
        let bytes = round_trip(&single).len();
        let json = serde_json::to_string(&single).expect("serializable").len();
        assert!(bytes < 4 * 545 * 8 + 80, "{bytes} bytes");
        eprintln!("logistic 4 x 545 on RFF 512 x 32: JSON {json} bytes, binary {bytes} bytes");
    }

    #[test]
    fn damaged_bytes_are_an_error_never_a_panic() {
        for policy in policies() {
            let maps: Vec<FeatureMap> = shared_maps(&policy).into_iter().cloned().collect();
            let keys: Vec<i64> = (1..=maps.len() as i64).collect();
            let bytes = encode(&policy, &keys);
            for end in 0..bytes.len() {
                assert!(decode(&bytes[..end], &maps).is_err(), "cut at {end}");
            }
            let mut longer = bytes.clone();
            longer.push(0);
            assert!(decode(&longer, &maps).is_err(), "a byte after the end");
            if !maps.is_empty() {
                assert!(decode(&bytes, &maps[1..]).is_err(), "a map missing");
            }
            // Every byte flipped in turn (a sample of positions for the big ones): whatever it
            // becomes, reading returns.
            let step = (bytes.len() / 2000).max(1);
            for at in (0..bytes.len()).step_by(step) {
                let mut damaged = bytes.clone();
                damaged[at] ^= 0xA5;
                let _ = decode(&damaged, &maps);
            }
        }
    }

    // ---- format 2 fixtures: policies with every number given exactly (dyadic values, no RNG
    // and no libm), so the expected policy is the same on every platform and release.

    /// The n-th value of a pattern that differs in neighbouring entries: a multiple of 1/8 in
    /// [-1, 1).
    fn pattern(n: usize) -> f64 {
        ((n * 7 + 3) % 17) as f64 * 0.125 - 1.0
    }

    /// `layer`'s shape with patterned weights and biases.
    fn patterned_dense(layer: &Dense, salt: usize) -> Dense {
        let (outputs, inputs) = (layer.outputs(), layer.inputs());
        let weights: Vec<f32> = (0..outputs * inputs)
            .map(|i| pattern(i + salt) as f32)
            .collect();
        let bias: Vec<f32> = (0..outputs).map(|i| pattern(i + salt + 5) as f32).collect();
        Dense::from_row_major(outputs, inputs, &weights, &bias).expect("valid")
    }

    fn patterned_mlp(mlp: &Mlp, salt: usize) -> Mlp {
        let layers = mlp
            .layers()
            .iter()
            .enumerate()
            .map(|(k, layer)| patterned_dense(layer, salt + k))
            .collect();
        let n = mlp.input_dim();
        let mean = (0..n).map(|i| pattern(i + salt) as f32 * 0.5).collect();
        let scale = (0..n).map(|i| 1.0 + (i as f32) * 0.25).collect();
        Mlp::from_layers(layers, mean, scale).expect("valid")
    }

    fn patterned_cnn(cnn: &Cnn, salt: usize) -> Cnn {
        let extra = cnn.config().extra;
        Cnn::from_parts(
            cnn.config().clone(),
            cnn.conv_layers()
                .iter()
                .enumerate()
                .map(|(k, l)| patterned_dense(l, salt + k))
                .collect(),
            cnn.hidden_layers()
                .iter()
                .enumerate()
                .map(|(k, l)| patterned_dense(l, salt + 10 + k))
                .collect(),
            patterned_dense(cnn.output_layer(), salt + 20),
            (0..extra).map(|i| pattern(i) as f32).collect(),
            (0..extra).map(|i| 0.5 + i as f32).collect(),
        )
        .expect("valid")
    }

    /// A random Fourier map of D features on n inputs with patterned Ω and b.
    fn patterned_rff(features: usize, n: usize, salt: usize) -> FeatureMap {
        let omega = (0..features * n).map(|i| pattern(i + salt)).collect();
        let phase = (0..features).map(|i| pattern(i + salt + 3) + 1.0).collect();
        FeatureMap::from_random_fourier_parts(n, omega, phase, 0.5).expect("valid")
    }

    fn patterned_standardization(n: usize, salt: usize) -> Option<Standardization> {
        Some(
            Standardization::new(
                (0..n).map(|i| pattern(i + salt)).collect(),
                (0..n).map(|i| 0.5 + 0.25 * i as f64).collect(),
            )
            .expect("valid"),
        )
    }

    fn patterned_linear(map: &FeatureMap, space: &ActionSpace, salt: usize) -> Part {
        let weights = DMatrix::from_fn(space.outputs(), map.dim(), |r, c| {
            pattern(r * 31 + c * 5 + salt)
        });
        Part::Linear(LinearPolicy::new(map.clone(), weights, space.clone()).expect("valid"))
    }

    /// The policies of the format 2 fixtures, with the maps they name and those maps' keys.
    fn fixture_policies() -> Vec<(Policy, Vec<FeatureMap>, Vec<i64>)> {
        let n = 3;
        let space = boxed(2);
        let omega = patterned_rff(2, n, 0);
        let identity = FeatureMap::new(&FeatureMapSpec::Identity, n).expect("valid");
        let polynomial = FeatureMap::new(&FeatureMapSpec::Polynomial { degree: 2 }, n)
            .and_then(|m| m.with_standardization(patterned_standardization(n, 1)))
            .expect("valid");
        let mlp = patterned_mlp(&Mlp::new(n, &[4], 2, 1).expect("valid"), 2);
        let beta = BetaPolicy::new(n, 4, vec![-1.5; 2], vec![2.0; 2], 1).expect("valid");
        let beta = BetaPolicy::from_parts(
            patterned_mlp(beta.network(), 3),
            beta.low().to_vec(),
            beta.high().to_vec(),
        )
        .expect("valid");
        // Every part kind but the CNN, one Ω under two standardisations, and DART's noise.
        let every_kind = Policy::new(
            Structure::PerTimestep { steps_per_part: 3 },
            vec![
                patterned_linear(
                    &omega
                        .with_standardization(patterned_standardization(n, 4))
                        .expect("valid"),
                    &space,
                    0,
                ),
                patterned_linear(
                    &omega
                        .with_standardization(patterned_standardization(n, 5))
                        .expect("valid"),
                    &space,
                    1,
                ),
                patterned_linear(&polynomial, &space, 2),
                patterned_linear(&identity, &space, 3),
                Part::Mlp(mlp),
                Part::Beta(beta),
            ],
            space.clone(),
            Some(ExpertNoise::Gaussian {
                covariance: vec![0.25, 0.125, 0.125, 0.5],
            }),
        )
        .expect("valid");
        // SMILe's mixture over two distinct Ω and the identity.
        let discrete = ActionSpace::Discrete { n: 2 };
        let (a, b) = (patterned_rff(2, 2, 6), patterned_rff(3, 2, 7));
        let identity_2 = FeatureMap::new(&FeatureMapSpec::Identity, 2).expect("valid");
        let mixture = Policy::new(
            Structure::Mixture {
                weights: vec![0.25, 0.5, 0.25],
            },
            vec![
                patterned_linear(&a, &discrete, 0),
                patterned_linear(&b, &discrete, 1),
                patterned_linear(&identity_2, &discrete, 2),
            ],
            discrete.clone(),
            None,
        )
        .expect("valid");
        // An ensemble on a multi-discrete space with a random-action probability.
        let multi = ActionSpace::MultiDiscrete { nvec: vec![2, 3] };
        let ensemble = Policy::new(
            Structure::Ensemble,
            (0..2)
                .map(|j| patterned_linear(&identity_2, &multi, j))
                .collect(),
            multi,
            Some(ExpertNoise::RandomAction { probability: 0.125 }),
        )
        .expect("valid");
        // The fixed CNN (part 2) and one of chosen layers (part 4).
        let fixed = CnnConfig {
            height: 3,
            width: 3,
            extra: 1,
            channels: vec![1, 2],
            kernels: vec![2, 1],
            strides: vec![1, 1],
            dense: vec![2],
            ..CnnConfig::default()
        };
        let fixed = patterned_cnn(&Cnn::new(fixed, 2, 1).expect("valid"), 8);
        let layered = CnnConfig {
            height: 2,
            width: 2,
            image_channels: 1,
            frames: 2,
            extra: 0,
            channels: vec![1],
            kernels: vec![1],
            strides: vec![1],
            dense: vec![2, 2],
        };
        let layered = patterned_cnn(&Cnn::new(layered, 2, 1).expect("valid"), 9);
        vec![
            (every_kind, vec![omega], vec![17]),
            (mixture, vec![a, b], vec![17, 23]),
            (ensemble, vec![], vec![]),
            (
                Policy::single(Part::Cnn(Box::new(fixed)), discrete),
                vec![],
                vec![],
            ),
            (
                Policy::single(Part::Cnn(Box::new(layered)), space),
                vec![],
                vec![],
            ),
        ]
    }

    /// Format 2 bytes as the format 2 writer wrote them for [`fixture_policies`], in order.
    const FORMAT_2: [&str; 5] = [
        // every part kind but the CNN, per timestep, with a Gaussian noise (1274 bytes).
        concat!(
            "0201000000110000000000000000020000000000c0bf0000c0bf020000000000004000000040030300000001",
            "04000000000000000000d03f000000000000c03f000000000000c03f000000000000e03f0600000000030000",
            "00010000000003000000000000000000e83f000000000000e0bf000000000000d83f03000000000000000000",
            "e03f000000000000e83f000000000000f03f0200000006000000000000000000e4bf000000000000f03f0000",
            "00000000e0bf000000000000f0bf000000000000d8bf000000000000ecbf000000000000d0bf000000000000",
            "e8bf000000000000c0bf000000000000e4bf0000000000000000000000000000e0bf00030000000100000000",
            "03000000000000000000e0bf000000000000d83f000000000000ecbf03000000000000000000e03f00000000",
            "0000e83f000000000000f03f0200000006000000000000000000d03f000000000000d0bf000000000000d83f",
            "000000000000c0bf000000000000e03f0000000000000000000000000000e43f000000000000c03f00000000",
            "0000e83f000000000000d03f000000000000ec3f000000000000d83f00030000000000000002030000000000",
            "00000000d03f000000000000f0bf000000000000c0bf03000000000000000000e03f000000000000e83f0000",
            "00000000f03f020000000a000000000000000000f0bf000000000000e43f000000000000ecbf000000000000",
            "e83f000000000000e8bf000000000000ec3f000000000000e4bf000000000000f03f000000000000e0bf0000",
            "00000000f0bf000000000000d8bf000000000000ecbf000000000000d0bf000000000000e8bf000000000000",
            "c0bf000000000000e4bf0000000000000000000000000000e0bf000000000000c03f000000000000d8bf0003",
            "000000000000000000000000000000000200000004000000000000000000c0bf000000000000e4bf00000000",
            "00000000000000000000e0bf000000000000c03f000000000000d8bf000000000000d03f000000000000d0bf",
            "010200000004000000030000000c000000000080bf000000be0000403f000000bf0000c03e000060bf000000",
            "000000603f0000c0be0000003f000040bf0000003e04000000000060bf000000000000603f0000c0be020000",
            "000400000008000000000000be0000403f000000bf0000c03e000060bf000000000000603f0000c0be020000",
            "00000000000000603f03000000000000bf000080bd0000c03e030000000000803f0000a03f0000c03f030300",
            "000004000000030000000c000000000000be0000403f000000bf0000c03e000060bf000000000000603f0000",
            "c0be0000003f000040bf0000003e0000803f04000000000000000000603f0000c0be0000003f040000000400",
            "0000100000000000403f000000bf0000c03e000060bf000000000000603f0000c0be0000003f000040bf0000",
            "003e0000803f000080be0000203f000020bf0000803e000080bf040000000000603f0000c0be0000003f0000",
            "40bf050000000400000014000000000000bf0000c03e000060bf000000000000603f0000c0be0000003f0000",
            "40bf0000003e0000803f000080be0000203f000020bf0000803e000080bf000000be0000403f000000bf0000",
            "c03e000060bf050000000000c0be0000003f000040bf0000003e0000803f03000000000080bd0000c03e0000",
            "80be030000000000803f0000a03f0000c03f020000000000c0bf0000c0bf020000000000004000000040",
        ),
        // a mixture over two shared maps and the identity (362 bytes).
        concat!(
            "02020000001100000000000000170000000000000001020000000203000000000000000000d03f0000000000",
            "00e03f000000000000d03f000300000000020000000100000000000000000000000002000000050000000000",
            "00000000e4bf000000000000f03f000000000000e0bf000000000000f0bf000000000000d8bf000000000000",
            "ecbf000000000000d0bf000000000000e8bf000000000000c0bf000000000000e4bf00020000000200000000",
            "00000000000000000200000006000000000000000000d03f000000000000d0bf000000000000d83f00000000",
            "0000c0bf000000000000e03f0000000000000000000000000000e43f000000000000c03f000000000000e83f",
            "000000000000d03f000000000000ec3f000000000000d83f0002000000000000000000000000000000000200",
            "000003000000000000000000f0bf000000000000e43f000000000000ecbf000000000000e83f000000000000",
            "e8bf000000000000ec3f",
        ),
        // an ensemble on a multi-discrete space with a random-action probability (324 bytes).
        concat!(
            "0200000000020200000002000000030000000102000000000000c03f02000000000200000000000000000000",
            "0000000000000500000003000000000000000000e4bf000000000000f03f000000000000e03f000000000000",
            "0000000000000000e0bf000000000000e0bf000000000000f0bf000000000000e43f000000000000c03f0000",
            "00000000d8bf000000000000d8bf000000000000ecbf000000000000e83f000000000000d03f000000000000",
            "d0bf0002000000000000000000000000000000000500000003000000000000000000d03f000000000000d0bf",
            "000000000000e8bf000000000000ec3f000000000000d83f000000000000d83f000000000000c0bf00000000",
            "0000e4bf000000000000f03f000000000000e03f000000000000e03f0000000000000000000000000000e0bf",
            "000000000000f0bf000000000000e43f",
        ),
        // the fixed CNN (part 2) on a discrete space (277 bytes).
        concat!(
            "0200000000010200000000000100000002030000000300000001000000010000000200000002000000010000",
            "00010000000100000002000000010000000400000004000000000000000000603f0000c0be0000003f010000",
            "000000003e0200000001000000020000000000603f0000c0be020000000000803f000080be02000000090000",
            "00120000000000803e000080bf000000be0000403f000000bf0000c03e000060bf000000000000603f0000c0",
            "be0000003f000040bf0000003e0000803f000080be0000203f000020bf0000803e020000000000c03e000060",
            "bf0200000002000000040000000000003f000040bf0000003e0000803f020000000000203f000020bf010000",
            "00000020bf010000000000003f",
        ),
        // a CNN of chosen layers (part 4) on a box (265 bytes).
        concat!(
            "020000000000020000000000c0bf0000c0bf0200000000000040000000400000010000000402000000020000",
            "0001000000020000000000000001000000010000000100000001000000010000000100000002000000020000",
            "00020000000100000002000000020000000000603f0000c0be010000000000803f0200000004000000080000",
            "00000080bf000000be0000403f000000bf0000c03e000060bf000000000000603f02000000000060bf000000",
            "00020000000200000004000000000000be0000403f000000bf0000c03e02000000000000000000603f020000",
            "000200000004000000000040bf0000003e0000803f000080be02000000000020bf0000803e00000000000000",
            "00",
        ),
    ];

    fn unhex(text: &str) -> Vec<u8> {
        (0..text.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&text[i..i + 2], 16).expect("hex"))
            .collect()
    }

    /// Versions written in format 2 read back as the policies they were, from fixed bytes (the
    /// fixed CNN's part 2 after 16 bytes, the layered one's part 4 after 36).
    #[test]
    fn format_2_still_reads() {
        let fixtures = fixture_policies();
        assert_eq!(fixtures.len(), FORMAT_2.len());
        for ((policy, maps, keys), text) in fixtures.iter().zip(FORMAT_2) {
            let bytes = unhex(text);
            assert_eq!(bytes[0], FORMAT);
            assert_eq!(&map_keys(&bytes).expect("the keys"), keys);
            assert_eq!(&decode(&bytes, maps).expect("format 2 reads"), policy);
            assert_eq!(encode(policy, keys), bytes, "the format 2 writer's bytes");
        }
        assert_eq!(unhex(FORMAT_2[3])[16], 2, "the fixed CNN");
        assert_eq!(unhex(FORMAT_2[4])[36], 4, "a CNN of chosen layers");
    }
}
