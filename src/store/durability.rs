//! How durable a commit is ([`Durability`]), as the settings and the command line name it, and
//! the error of a name that is neither.

use std::str::FromStr;

/// How durable a commit is. `Normal` (WAL) survives a crash of the process; `Full` also
/// survives losing power, at the price of an fsync per transaction. (PostgreSQL's durability
/// is its own server's setting: every commit waits for its WAL flush unless the database says
/// otherwise.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Durability {
    #[default]
    Normal,
    Full,
}

/// A durability that is neither `normal` nor `full`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("durability must be normal or full, not {0:?}")]
pub struct DurabilityError(pub String);

impl FromStr for Durability {
    type Err = DurabilityError;
    fn from_str(s: &str) -> Result<Self, DurabilityError> {
        match s {
            "normal" => Ok(Durability::Normal),
            "full" => Ok(Durability::Full),
            other => Err(DurabilityError(other.to_string())),
        }
    }
}
