//! What a comparison is made of: its trials (one run each, with the datasets uploaded before
//! its workers start), the shared settings of the track's trials, and what a finished trial
//! leaves for the reports.

use super::ExperimentArgs;
use crate::domain::{Algorithm, DatasetKind, EnvSpec, LearnerSpec, Run, RunSpec, Transition};
use crate::learn::model::Policy;

/// Datasets uploaded to a run before its workers start: name, kind and transitions.
pub(super) type Datasets = Vec<(String, DatasetKind, Vec<Transition>)>;

/// One run of a comparison.
#[derive(Debug, Clone)]
pub(super) struct Trial {
    /// The curve it belongs to ("DAgger", "β = 0.5", ...).
    pub(super) group: String,
    pub(super) seed: u64,
    /// The horizon experiment's T; 0 elsewhere.
    pub(super) horizon: u32,
    pub(super) spec: RunSpec,
    /// Datasets uploaded before the workers start (inverse RL and its BC baselines).
    pub(super) datasets: Datasets,
    /// The finite-expert-data setting's number of offline episodes.
    pub(super) offline_episodes: Option<u64>,
}

impl Trial {
    /// A trial of `spec` in `group` with no datasets to upload.
    pub(super) fn new(group: &str, seed: u64, horizon: u32, spec: RunSpec) -> Trial {
        Trial {
            group: group.to_string(),
            seed,
            horizon,
            spec,
            datasets: Vec::new(),
            offline_episodes: None,
        }
    }
}

/// A finished trial: its run as the server reports it, and its final policy.
#[derive(Clone)]
pub(super) struct Outcome {
    pub(super) trial: Trial,
    pub(super) run: Run,
    pub(super) policy: Policy,
}

fn track(seed: u64, horizon: Option<u32>) -> EnvSpec {
    EnvSpec {
        name: "track".into(),
        seed,
        horizon,
        image: None,
    }
}

/// The shared settings of the track's trials: ridge (λ = 0.01) on the track's rays and speed.
pub(super) fn base_spec(
    args: &ExperimentArgs,
    algorithm: Algorithm,
    seed: u64,
    horizon: Option<u32>,
) -> anyhow::Result<RunSpec> {
    let mut spec = crate::envs::run_spec(track(seed, horizon), algorithm)?;
    spec.name = format!("experiment-{}-{seed}", algorithm.as_str());
    spec.learner = LearnerSpec::ridge(0.01);
    spec.seed = seed;
    spec.quota.episodes = args.episodes;
    spec.evaluation_episodes = Some(args.evaluation_episodes);
    // Every version on the same evaluation episodes (no race for the best one), so the
    // curves compare point by point.
    spec.validation.race_episodes = Some(0);
    if algorithm != Algorithm::Forward {
        spec.iterations = args.iterations;
    }
    Ok(spec)
}
