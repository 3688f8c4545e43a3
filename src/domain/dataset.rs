//! Datasets uploaded to a run for GUITAR, FILTER, MM and the BC baselines: the expert's
//! demonstrations and offline data from another policy, each a list of transitions.

use serde::{Deserialize, Serialize};

use super::error::{clip, FieldError};
use super::run::RunSpec;
use super::space::Action;
use super::step::MAX_SIMULATOR_STATE;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DatasetKind {
    /// ρ_E: the expert's demonstrations.
    Expert,
    /// Offline (for example sub-optimal but realizable) data: the rest of ρ_mix.
    Offline,
}

impl DatasetKind {
    pub fn as_str(self) -> &'static str {
        match self {
            DatasetKind::Expert => "expert",
            DatasetKind::Offline => "offline",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "expert" => Some(DatasetKind::Expert),
            "offline" => Some(DatasetKind::Offline),
            _ => None,
        }
    }
}

/// One step of a demonstration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Transition {
    pub episode: u64,
    pub t: u32,
    pub observation: Vec<f32>,
    pub action: Action,
    #[serde(default)]
    pub simulator_state: Vec<f32>,
}

/// A stored dataset's summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub name: String,
    pub kind: DatasetKind,
    pub transitions: u64,
    pub episodes: u64,
    pub created_at_ms: i64,
}

/// The most transitions one dataset may hold.
pub const MAX_DATASET_TRANSITIONS: usize = 1_000_000;

/// Checks a dataset's name.
pub fn validate_name(name: &str) -> Result<(), FieldError> {
    let ok = !name.is_empty()
        && name.len() <= 100
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
    if ok {
        Ok(())
    } else {
        Err(FieldError::new(
            "name",
            format!(
                "{} must be 1 to 100 characters of letters, digits, '-', '_' or '.'",
                clip(name)
            ),
        ))
    }
}

impl Transition {
    /// Checks the transition against the run's observation dimension and action space.
    pub fn validate(&self, spec: &RunSpec) -> Result<(), FieldError> {
        if self.episode > i64::MAX as u64 {
            return Err(FieldError::new(
                "episode",
                "is above the largest episode number",
            ));
        }
        if self.observation.len() != spec.observation_dim as usize {
            return Err(FieldError::new(
                "observation",
                format!(
                    "has {} values, the run's observation_dim is {}",
                    self.observation.len(),
                    spec.observation_dim
                ),
            ));
        }
        if let Some(k) = self.observation.iter().position(|v| !v.is_finite()) {
            return Err(FieldError::new(
                format!("observation[{k}]"),
                "is not a finite number",
            ));
        }
        spec.action_space
            .check(&self.action)
            .map_err(|m| FieldError::new("action", m))?;
        if self.simulator_state.len() > MAX_SIMULATOR_STATE
            || self.simulator_state.iter().any(|v| !v.is_finite())
        {
            return Err(FieldError::new(
                "simulator_state",
                format!("must hold at most {MAX_SIMULATOR_STATE} finite values"),
            ));
        }
        Ok(())
    }
}
