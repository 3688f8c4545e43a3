//! What of the core a run's trainer works with ([`Components`]): five of its components, none
//! that writes a step, a label or an episode.

use std::sync::Arc;

use crate::service::{Aggregate, Core, Policies, Rewards, Runs, Service};

/// The parts of the core a run's trainer works with: its lease and the run's fate (`runs`),
/// D (`aggregate`), the uploaded datasets and the learned reward (`rewards`), its saved state
/// and the versions it publishes (`policies`), and the clock, metrics and compute pool
/// (`core`). It holds no ingest, labeling or evaluation component: it never writes a step, a
/// label or an episode.
pub struct Components {
    pub core: Arc<Core>,
    pub runs: Arc<Runs>,
    pub aggregate: Arc<Aggregate>,
    pub policies: Arc<Policies>,
    pub rewards: Arc<Rewards>,
}

impl Components {
    pub fn of(service: &Service) -> Arc<Self> {
        Arc::new(Components {
            core: service.core.clone(),
            runs: service.runs.clone(),
            aggregate: service.aggregate.clone(),
            policies: service.policies.clone(),
            rewards: service.rewards.clone(),
        })
    }
}
