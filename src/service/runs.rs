//! Runs: created from a checked spec with their initial policy π̂₁, loaded back from the store
//! at start-up, and their stored versions read.

use std::sync::Arc;

use super::rewards::load_discriminators;
use super::run::{PublishedPolicy, RewardVersions, RunHandle, RunParts, RunState};
use super::Service;
use crate::clock::now_ms;
use crate::domain::error::clip;
use crate::domain::failure::clip_message;
use crate::domain::{ApiError, Evaluation, FieldError, LearnerSpec, Run, RunSpec, RunStatus};
use crate::irl::Discriminator;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::mlp::Mlp;
use crate::learn::model::{Part, Policy};
use crate::learn::{FeatureMap, LinearPolicy};
use crate::store::{PolicyMeta, RunRow};

impl Service {
    /// Validates and stores a new run with its initial policy π̂₁ (all-zero weights), and
    /// starts its trainer.
    pub async fn create_run(self: &Arc<Self>, mut spec: RunSpec) -> Result<Run, ApiError> {
        spec.resolve_defaults();
        crate::envs::validate_spec(&spec)?;
        let _one_at_a_time = self.creating.lock().await;
        self.create_checked_run(spec).await
    }

    /// The run named `spec.name` if there is one, else a new run. Names need not be unique:
    /// of several runs with the name, the newest (last created) is the one found, as by every
    /// look-up by name (`apprentice worker --run-name`, the Python client). Its spec must be
    /// `spec`, or the answer is ALREADY_EXISTS, naming the run: a changed spec under an old
    /// name is a mistake to report, not a run to hand back. Returns the run and whether it was
    /// created; concurrent calls with one name create it once.
    pub async fn create_run_if_absent(
        self: &Arc<Self>,
        mut spec: RunSpec,
    ) -> Result<(Run, bool), ApiError> {
        spec.resolve_defaults();
        crate::envs::validate_spec(&spec)?;
        let _one_at_a_time = self.creating.lock().await;
        match self.run_named(&spec.name) {
            Some(existing) if existing.spec == spec => Ok((existing.snapshot(), false)),
            Some(existing) => Err(ApiError::AlreadyExists(format!(
                "run {} is named {} and has another spec; give the new spec another name, or create it without if_absent",
                existing.id,
                clip(&spec.name)
            ))),
            None => Ok((self.create_checked_run(spec).await?, true)),
        }
    }

    /// The newest run named `name`, the one every look-up by name finds.
    pub fn run_named(&self, name: &str) -> Option<Arc<RunHandle>> {
        self.runs()
            .into_iter()
            .filter(|run| run.spec.name == name)
            .max_by_key(|run| (run.created_at_ms, run.key))
    }

    async fn create_checked_run(self: &Arc<Self>, spec: RunSpec) -> Result<Run, ApiError> {
        let initial = initial_policy(&spec)?;
        let id = format!("run-{}", &uuid::Uuid::new_v4().simple().to_string()[..12]);
        let created = now_ms();
        let row = self.store.create_run(&id, &spec, created, &initial).await?;
        let state = RunState {
            iteration: 1,
            policy_version: 1,
            beta: spec.beta(1),
            status: RunStatus::Collecting,
            best_version: 0,
        };
        let meta = PolicyMeta {
            version: 1,
            created_at_ms: created,
            trained_after_iteration: 0,
            beta: spec.beta(1),
            dataset_size: 0,
            fit_seconds: 0.0,
            evaluation: None,
        };
        let discriminator = Discriminator::initial(
            spec.observation_dim as usize,
            &spec.irl_options_in_use(),
            created,
        );
        let handle = Arc::new(RunHandle::new(RunParts {
            key: row.key,
            id,
            spec,
            created_at_ms: created,
            state,
            counts: Vec::new(),
            history: vec![meta.clone()],
            newest: PublishedPolicy {
                meta,
                policy: initial,
            },
            discriminators: RewardVersions::new(discriminator, None, Vec::new()),
            failed_reason: None,
        }));
        tracing::info!(run = %handle.id, name = %handle.spec.name, algorithm = handle.spec.algorithm.as_str(), "created run");
        let run = handle.snapshot();
        self.register(handle);
        Ok(run)
    }

    /// A stored run as it was at the last commit: its counters, versions and rewards.
    pub(super) async fn load_run(&self, row: RunRow) -> anyhow::Result<RunHandle> {
        let counts = self.store.iteration_stats(row.key).await?;
        let mut history = self.store.policy_metas(row.key).await?;
        history
            .iter_mut()
            .for_each(|meta| fill_score(meta, &row.spec));
        let (mut meta, policy) = self
            .store
            .policy(row.key, row.policy_version)
            .await?
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "run {} lost its policy version {}",
                    row.id,
                    row.policy_version
                )
            })?;
        fill_score(&mut meta, &row.spec);
        // A fit that was interrupted left the status at collecting; the trainer redoes it. A
        // failed run stays failed: its fits panicked before, and would again.
        let status = match row.status {
            RunStatus::Completed => RunStatus::Completed,
            RunStatus::Failed => RunStatus::Failed,
            RunStatus::Collecting | RunStatus::Fitting => RunStatus::Collecting,
        };
        let state = RunState {
            iteration: row.iteration,
            policy_version: row.policy_version,
            beta: row.spec.beta(row.iteration),
            status,
            best_version: row.best_version,
        };
        let discriminators =
            load_discriminators(&self.store, row.key, &row.spec, row.created_at_ms).await?;
        tracing::info!(run = %row.id, iteration = state.iteration, status = status.as_str(), "loaded run");
        Ok(RunHandle::new(RunParts {
            key: row.key,
            id: row.id,
            spec: row.spec,
            created_at_ms: row.created_at_ms,
            state,
            counts,
            history,
            newest: PublishedPolicy { meta, policy },
            discriminators,
            failed_reason: row.failed_reason,
        }))
    }

    /// Marks `run` failed with `reason`, in the store and then in memory; its trainer stops,
    /// its data and versions stay readable, and a restart leaves it failed.
    pub async fn fail_run(&self, run: &RunHandle, reason: &str) -> anyhow::Result<()> {
        let reason = clip_message(reason);
        self.store.fail_run(run.key, &reason).await?;
        self.metrics.run_failed(&run.id);
        tracing::error!(run = %run.id, reason = %reason, "run failed");
        run.mark_failed(reason);
        Ok(())
    }

    /// A stored version of a run with its weights; `version` 0 is the newest.
    pub async fn policy(
        &self,
        run: &RunHandle,
        version: u32,
    ) -> Result<Arc<PublishedPolicy>, ApiError> {
        let newest = run.newest_policy();
        if version == 0 || version == newest.meta.version {
            return Ok(newest);
        }
        let (mut meta, policy) = self.store.policy(run.key, version).await?.ok_or_else(|| {
            ApiError::NotFound(format!(
                "version: run {} has no policy version {version} (newest is {})",
                run.id, newest.meta.version
            ))
        })?;
        fill_score(&mut meta, &run.spec);
        Ok(Arc::new(PublishedPolicy { meta, policy }))
    }

    /// Scores of evaluated versions, for picking the best.
    pub fn evaluated_versions(run: &RunHandle) -> Vec<(u32, Evaluation)> {
        run.history()
            .iter()
            .filter_map(|m| m.evaluation.clone().map(|e| (m.version, e)))
            .collect()
    }
}

/// The validation score of a stored evaluation written before evaluations carried one.
fn fill_score(meta: &mut PolicyMeta, spec: &RunSpec) {
    if let Some(evaluation) = &mut meta.evaluation {
        if evaluation.score.is_none() {
            evaluation.score = spec.validation.score(evaluation);
        }
    }
}

/// π̂₁, "any policy in Π": all-zero weights for the linear learners, a seeded fresh network
/// for the neural ones.
fn initial_policy(spec: &RunSpec) -> Result<Policy, ApiError> {
    let input = spec.observation_dim as usize;
    let outputs = spec.action_space.outputs();
    let part = match &spec.learner {
        LearnerSpec::Mlp(config) => Part::Mlp(
            Mlp::new(input, &config.hidden, outputs, spec.seed)
                .map_err(|e| FieldError::new("learner", e.to_string()))?,
        ),
        LearnerSpec::Cnn(config) => {
            let architecture = CnnConfig::for_learner(config, input)?;
            Part::Cnn(Box::new(
                Cnn::new(architecture, outputs, spec.seed)
                    .map_err(|e| FieldError::new("learner", e.to_string()))?,
            ))
        }
        LearnerSpec::Ridge { .. } | LearnerSpec::Logistic(_) => {
            let feature_map = FeatureMap::new(&spec.feature_map, input)
                .map_err(|e| FieldError::new("feature_map", e.to_string()))?;
            Part::Linear(LinearPolicy::initial(
                feature_map,
                spec.action_space.clone(),
            ))
        }
    };
    Ok(Policy::single(part, spec.action_space.clone()))
}
