//! The HTTP API's state: the components its handlers call.

use std::sync::Arc;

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
