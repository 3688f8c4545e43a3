//! What the HTTP routes share: the components their handlers call, and how a query string
//! that cannot be read is reported.

use std::sync::Arc;

use axum::extract::rejection::QueryRejection;

use crate::domain::{strict_json, FieldError};
use crate::service::{Core, Labeling, Policies, Rewards, Runs, Service};

/// What the handlers call: the components the HTTP API reaches and nothing else (steps
/// arrive over gRPC, so ingest is not among them).
#[derive(Clone)]
pub(crate) struct Api {
    pub(crate) core: Arc<Core>,
    pub(crate) runs: Arc<Runs>,
    pub(crate) labeling: Arc<Labeling>,
    pub(crate) policies: Arc<Policies>,
    pub(crate) rewards: Arc<Rewards>,
}

impl Api {
    pub(crate) fn of(service: &Service) -> Self {
        Api {
            core: service.core.clone(),
            runs: service.runs.clone(),
            labeling: service.labeling.clone(),
            policies: service.policies.clone(),
            rewards: service.rewards.clone(),
        }
    }
}

/// A query string that could not be read: an unknown or missing parameter named (with the one
/// meant), any other fault reported against `field`, the parameter whose value it reads.
pub(crate) fn query_error(rejection: QueryRejection, field: &str) -> FieldError {
    let text = rejection.body_text();
    let message = text
        .strip_prefix("Failed to deserialize query string: ")
        .unwrap_or(&text);
    // axum puts the parameter's name first where it knows it: `verison: unknown field …`.
    let (at, what) = match message.split_once(": ") {
        Some((at, what)) if !at.contains(' ') => (at, what),
        _ => ("", message),
    };
    if what.starts_with("unknown field ") || what.starts_with("missing field ") {
        strict_json::from_message(at, what)
    } else {
        FieldError::new(if at.is_empty() { field } else { at }, what)
    }
}
