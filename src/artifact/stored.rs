//! The stored form of a policy version: a format byte (3), then the postcard bytes of the
//! version's map keys and its [`StoredPolicy`]. A random Fourier map is kept once per run in the
//! store's `feature_maps` table and named by key from every version and part that uses it
//! (SMILe's parts and an ensemble's members share one Ω): a run with D = 512 features on 32
//! inputs stores its 128 KiB Ω once, not once per version and member.
//!
//! Why not the protobuf encoding of the wire's `Policy`: the wire message spells out every
//! part's map, so a five-member ensemble would carry Ω five times, and it has no field to name
//! a shared one; and the store stands below the wire.
//!
//! Postcard writes the artifact as serde sees it (varint counts and integers, floats
//! little-endian as they are, f64 weights as f64 and the networks' f32 as f32), so a version
//! reads back equal (`==`) to what was published. Reading checks the bytes (a count beyond the
//! bytes left fails before it allocates more than serde's cautious 1 MiB, nothing may follow the
//! policy) and then runs the learners' checks ([`PolicyArtifact::into_policy`]), so damaged
//! bytes come back as an [`ArtifactError`], never as a panic or an inconsistent policy.
//! Versions stored in formats 1 and 2 (the hand-written layout before postcard) still read.
//!
//! The store calls [`shared_maps`] for the maps a version needs, stores each (keyed by
//! [`map_digest`], so the same numbers are stored once), [`encode`]s with their keys; to read,
//! [`map_keys`] says which maps to load and [`decode`] takes them in that order.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{legacy, ArtifactError, PolicyArtifact, SharedMap, StoredPolicy};
use crate::learn::model::{Part, Policy};
use crate::learn::{FeatureMap, LearnError};

/// The first byte of a policy stored by this layout; a later layout takes the next number.
pub const FORMAT: u8 = 3;

/// What follows the format byte. `maps` comes first, so [`map_keys`] reads it alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Stored {
    /// The stored keys of the random Fourier maps the policy names, `SharedMap { map: j }`
    /// naming `maps[j]`.
    pub maps: Vec<i64>,
    pub policy: StoredPolicy,
}

/// The distinct random Fourier maps of a policy's linear parts, in order of first use: the
/// maps the store must hold before [`encode`] can name them.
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
    // The maps in order of first use, as `shared_maps` lists them.
    let mut named: Vec<&FeatureMap> = Vec::new();
    let artifact = PolicyArtifact::from_policy(policy, |map, _, _, _| {
        let index = match named.iter().position(|m| m.same_basis(map)) {
            Some(index) => index,
            None => {
                named.push(map);
                named.len() - 1
            }
        };
        SharedMap { map: index as u32 }
    });
    debug_assert_eq!(named.len(), keys.len(), "one key per shared map");
    let stored = Stored {
        maps: keys.to_vec(),
        policy: artifact,
    };
    // Writing into a Vec fails for neither of postcard's reasons (a full buffer, a sequence of
    // unknown length: derived types know every length).
    postcard::to_extend(&stored, vec![FORMAT]).expect("postcard writes an artifact into a Vec")
}

/// The keys of the feature maps stored `bytes` name, in the order [`decode`] wants the maps.
pub fn map_keys(bytes: &[u8]) -> Result<Vec<i64>, ArtifactError> {
    match bytes.split_first() {
        None => Err(ArtifactError::Truncated),
        Some((&FORMAT, rest)) => Ok(postcard::take_from_bytes::<Vec<i64>>(rest)?.0),
        Some((&format @ (legacy::FORMAT_1 | legacy::FORMAT_2), rest)) => {
            legacy::map_keys(format, rest)
        }
        Some((&other, _)) => Err(ArtifactError::UnknownFormat(other)),
    }
}

/// Reads back [`encode`] (or a version stored in format 1 or 2); `maps[j]` is the map keyed by
/// `map_keys(bytes)[j]`.
pub fn decode(bytes: &[u8], maps: &[FeatureMap]) -> Result<Policy, ArtifactError> {
    let stored = read(bytes)?;
    if stored.maps.len() != maps.len() {
        return Err(ArtifactError::MapCount {
            named: stored.maps.len(),
            given: maps.len(),
        });
    }
    stored.policy.into_policy(|SharedMap { map }, input_dim| {
        let index = map as usize;
        let shared = maps.get(index).ok_or(ArtifactError::UnknownMap {
            index,
            maps: maps.len(),
        })?;
        if shared.input_dim() != input_dim {
            return Err(LearnError::ShapeMismatch {
                what: "inputs of the shared feature map",
                expected: input_dim,
                found: shared.input_dim(),
            }
            .into());
        }
        Ok(shared.clone())
    })
}

/// The bytes as a [`Stored`], whichever format wrote them.
fn read(bytes: &[u8]) -> Result<Stored, ArtifactError> {
    match bytes.split_first() {
        None => Err(ArtifactError::Truncated),
        Some((&FORMAT, rest)) => match postcard::take_from_bytes::<Stored>(rest)? {
            (stored, []) => Ok(stored),
            (_, left) => Err(ArtifactError::TrailingBytes(left.len())),
        },
        Some((&format @ (legacy::FORMAT_1 | legacy::FORMAT_2), rest)) => {
            let (maps, policy) = legacy::read(format, rest)?;
            Ok(Stored { maps, policy })
        }
        Some((&other, _)) => Err(ArtifactError::UnknownFormat(other)),
    }
}
