//! How observations and actions are packed into SQLite BLOBs: little-endian f32 values, or for
//! a discrete action a single little-endian u32. The run's action space says which. The
//! numbers of a random Fourier map (`feature_maps`) are little-endian f64 values.
//!
//! A step's observation blob is one of two encodings, told apart by its first four bytes:
//!
//! ```text
//! f32 row = observation_dim little-endian f32 values          (every value finite)
//! u8 row  = U8_OBSERVATION (4 bytes, an f32 NaN) · observation_dim bytes, each read as b / 255
//! ```
//!
//! Ingest refuses non-finite observations, so no f32 row starts with a NaN and rows stored
//! before the u8 encoding existed read as before.

use std::borrow::Cow;

use anyhow::Context;

use crate::domain::{observation_from_bytes, observation_to_bytes, Action, ActionSpace};
use crate::learn::linear::Sample;

/// The marker that opens a u8 observation row: the bytes of a quiet NaN (0x7FC0_5538).
const U8_OBSERVATION: [u8; 4] = 0x7FC0_5538u32.to_le_bytes();

/// A step's observation as a u8 row (pixels sent as `observation_bytes`) or an f32 row.
pub fn encode_observation(values: &[f32], as_bytes: bool) -> Vec<u8> {
    if !as_bytes {
        return encode_f32s(values);
    }
    let mut row = Vec::with_capacity(4 + values.len());
    row.extend_from_slice(&U8_OBSERVATION);
    row.extend(observation_to_bytes(values));
    row
}

/// Reads back [`encode_observation`] of either encoding; `None` when an f32 row's length is
/// not a multiple of 4.
pub fn decode_observation(bytes: &[u8]) -> Option<Vec<f32>> {
    match bytes.strip_prefix(&U8_OBSERVATION) {
        Some(pixels) => Some(observation_from_bytes(pixels)),
        None => decode_f32s(bytes),
    }
}

/// The bytes of a u8 observation row (each read as b/255); `None` for an f32 row.
pub fn observation_bytes(bytes: &[u8]) -> Option<&[u8]> {
    bytes.strip_prefix(&U8_OBSERVATION)
}

/// [`encode_f32s`] without the copy where it can: on a little-endian machine the values'
/// own memory is already that encoding, and is lent as it is.
pub fn f32_bytes(values: &[f32]) -> Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        Cow::Borrowed(bytemuck::cast_slice(values))
    } else {
        Cow::Owned(encode_f32s(values))
    }
}

/// [`encode_action`] without the copy where it can, as [`f32_bytes`].
pub fn action_bytes(action: &Action) -> Cow<'_, [u8]> {
    if !cfg!(target_endian = "little") {
        return Cow::Owned(encode_action(action));
    }
    match action {
        Action::Continuous(values) => Cow::Borrowed(bytemuck::cast_slice(values)),
        Action::Discrete(index) => Cow::Borrowed(bytemuck::bytes_of(index)),
        Action::MultiDiscrete(indices) => Cow::Borrowed(bytemuck::cast_slice(indices)),
    }
}

pub fn encode_f32s(values: &[f32]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(values.len() * 4);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    bytes
}

/// Reads back [`encode_f32s`]; `None` when the length is not a multiple of 4.
pub fn decode_f32s(bytes: &[u8]) -> Option<Vec<f32>> {
    if bytes.len() % 4 != 0 {
        return None;
    }
    Some(
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    )
}

pub fn encode_f64s(values: &[f64]) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(values.len() * 8);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    bytes
}

/// Reads back [`encode_f64s`]; `None` when the length is not a multiple of 8.
pub fn decode_f64s(bytes: &[u8]) -> Option<Vec<f64>> {
    if bytes.len() % 8 != 0 {
        return None;
    }
    Some(
        bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("chunks of exactly 8 bytes")))
            .collect(),
    )
}

pub fn encode_action(action: &Action) -> Vec<u8> {
    match action {
        Action::Continuous(values) => encode_f32s(values),
        Action::Discrete(index) => index.to_le_bytes().to_vec(),
        Action::MultiDiscrete(indices) => indices.iter().flat_map(|i| i.to_le_bytes()).collect(),
    }
}

/// Reads back [`encode_action`] for a run with `space`; `None` when the bytes don't fit it.
pub fn decode_action(bytes: &[u8], space: &ActionSpace) -> Option<Action> {
    match space {
        ActionSpace::Continuous { low, .. } => {
            let values = decode_f32s(bytes)?;
            (values.len() == low.len()).then_some(Action::Continuous(values))
        }
        ActionSpace::Discrete { .. } => {
            let raw: [u8; 4] = bytes.try_into().ok()?;
            Some(Action::Discrete(u32::from_le_bytes(raw)))
        }
        ActionSpace::MultiDiscrete { nvec } => {
            if bytes.len() != 4 * nvec.len() {
                return None;
            }
            Some(Action::MultiDiscrete(
                bytes
                    .chunks_exact(4)
                    .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ))
        }
    }
}

/// A stored step `id` as a learner's sample, read as the run's observation dimension and
/// action space say.
pub fn decode_sample(
    id: i64,
    observation: &[u8],
    label: &[u8],
    input_dim: usize,
    space: &ActionSpace,
) -> anyhow::Result<Sample> {
    let observation = decode_observation(observation)
        .filter(|o| o.len() == input_dim)
        .with_context(|| format!("step {id} has a malformed observation"))?;
    let label = decode_action(label, space)
        .with_context(|| format!("step {id} has a malformed expert label"))?;
    Ok(Sample {
        id,
        observation,
        label,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_round_trip_through_their_space() {
        let continuous = ActionSpace::Continuous {
            low: vec![-1.0, 0.0],
            high: vec![1.0, 1.0],
        };
        let action = Action::Continuous(vec![-0.25, 0.75]);
        assert_eq!(
            decode_action(&encode_action(&action), &continuous),
            Some(action)
        );
        let multi = ActionSpace::MultiDiscrete { nvec: vec![3, 2] };
        let action = Action::MultiDiscrete(vec![2, 1]);
        assert_eq!(encode_action(&action).len(), 8);
        assert_eq!(decode_action(&encode_action(&action), &multi), Some(action));
        assert_eq!(decode_action(&[0; 4], &multi), None, "one component short");
        let discrete = ActionSpace::Discrete { n: 3 };
        assert_eq!(
            decode_action(&encode_action(&Action::Discrete(2)), &discrete),
            Some(Action::Discrete(2))
        );
        assert_eq!(decode_action(&[1, 2, 3], &continuous), None);
    }

    #[test]
    fn the_lent_bytes_are_the_encoded_ones() {
        let values = [0.25f32, -3.5, 1e9, f32::MIN_POSITIVE];
        assert_eq!(&*f32_bytes(&values), &encode_f32s(&values)[..]);
        assert!(f32_bytes(&[]).is_empty());
        for action in [
            Action::Continuous(vec![-0.25, 0.75]),
            Action::Discrete(0x0102_0304),
            Action::MultiDiscrete(vec![2, 1, 70_000]),
        ] {
            assert_eq!(
                &*action_bytes(&action),
                &encode_action(&action)[..],
                "{action:?}"
            );
        }
    }

    #[test]
    fn observations_round_trip_as_f32_and_as_bytes() {
        let pixels: Vec<f32> = [0u8, 1, 128, 254, 255]
            .iter()
            .map(|&b| f32::from(b) / 255.0)
            .collect();
        let row = encode_observation(&pixels, true);
        assert_eq!(row.len(), 4 + 5);
        assert_eq!(&row[4..], &[0, 1, 128, 254, 255]);
        assert_eq!(decode_observation(&row), Some(pixels.clone()));
        // An f32 row (the only kind before bytes) reads as before, whatever its values.
        let floats = vec![0.25f32, -3.5, 1e9];
        let row = encode_observation(&floats, false);
        assert_eq!(row, encode_f32s(&floats));
        assert_eq!(decode_observation(&row), Some(floats));
        assert_eq!(decode_observation(&[1, 2, 3]), None);
    }
}
