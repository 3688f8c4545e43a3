//! Policies: a run's versions, read back and published. The component owns the `policies`,
//! `feature_maps` and `fit_state` tables. A fitted version is published here and only here: the
//! version, its score, the learner's state and the run's next iteration are written in one
//! transaction, and then the run hands the version to its watchers (`WatchPolicy`, the acks,
//! `GetPolicy`, `Act`), so a reader never sees a version the store does not hold.

use std::sync::Arc;

use super::core::Core;
use super::run::{PublishedPolicy, RunHandle, RunState};
use crate::algo::race::race_evaluated;
use crate::domain::{ApiError, Evaluation, PolicyMeta, RunSpec, RunStatus};
use crate::learn::model::Policy;
use crate::store::{NewVersion, RunRow, Store, StoreError};

pub use crate::store::FitState;

pub struct Policies {
    core: Arc<Core>,
    store: Store,
}

/// A version the trainer fitted, ready to publish.
pub struct FittedVersion {
    pub policy: Policy,
    /// |D| it was trained on.
    pub dataset_size: u64,
    pub fit_seconds: f64,
    /// Its score on the server's own β = 0 episodes, where the server evaluates.
    pub evaluation: Option<Evaluation>,
    /// Earlier versions the race for the best version evaluated on more episodes, with their
    /// new evaluations (written with this version).
    pub reevaluated: Vec<(u32, Evaluation)>,
    /// The learner's state to resume from, saved with the version.
    pub fit_state: Option<FitState>,
}

impl Policies {
    pub(super) fn new(core: Arc<Core>, store: Store) -> Self {
        Policies { core, store }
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

    /// The learner's state saved with the newest version, if any: what a restarted trainer
    /// resumes from.
    pub async fn fit_state(&self, run: &RunHandle) -> Result<Option<FitState>, StoreError> {
        self.store.fit_state(run.key).await
    }

    /// Publishes version i + 1, fitted while the run was at `state`: chooses the best version
    /// on validation, moves the run to the next iteration (or completes it), writes it all in
    /// one transaction and then hands the version to readers and watchers.
    pub async fn publish(
        &self,
        run: &RunHandle,
        state: RunState,
        fitted: FittedVersion,
    ) -> Result<(), StoreError> {
        let spec = &run.spec;
        let FittedVersion {
            policy,
            dataset_size,
            fit_seconds,
            evaluation,
            reevaluated,
            fit_state,
        } = fitted;
        let version = state.policy_version + 1;
        // Held until the version is installed, so a reported evaluation ranks with it.
        let _ranking = run.evaluation_lock.lock().await;
        let mut evaluated = run.evaluated_versions();
        for (v, e) in &reevaluated {
            if let Some(entry) = evaluated.iter_mut().find(|(old, _)| old == v) {
                entry.1 = e.clone();
            }
        }
        if let Some(e) = &evaluation {
            evaluated.push((version, e.clone()));
        }
        // The server's evaluations were raced by the trainer; workers' reports are raced as
        // they arrive (`Evaluations`), and a new version, not yet reported, changes no race.
        // While no version is ranked (no simulator to validate on, no reports yet), the
        // newest version (trained on the most data) is reported as the best.
        let ranked = if spec.server_evaluates() {
            race_evaluated(spec, &evaluated).best
        } else {
            let wanted = spec.evaluation_episodes().max(1);
            evaluated
                .iter()
                .any(|(_, e)| e.episodes >= wanted)
                .then(|| run.state().best_version)
        };
        let best = ranked.unwrap_or(version);
        let completed = state.iteration >= spec.iterations;
        // A completed run stays at its last iteration; only a running one moves on.
        let next_iteration = if completed {
            state.iteration
        } else {
            state.iteration + 1
        };
        let next = RunState {
            iteration: next_iteration,
            policy_version: version,
            beta: spec.beta(next_iteration),
            status: if completed {
                RunStatus::Completed
            } else {
                RunStatus::Collecting
            },
            best_version: best,
        };
        let meta = PolicyMeta {
            version,
            created_at_ms: self.core.clock.now_ms(),
            trained_after_iteration: state.iteration,
            beta: state.beta,
            dataset_size,
            fit_seconds,
            evaluation,
        };
        self.store
            .publish_version(NewVersion {
                run_key: run.key,
                meta: &meta,
                policy: &policy,
                fit_state,
                next_iteration: next.iteration,
                status: next.status,
                best_version: best,
                reevaluated: &reevaluated,
            })
            .await?;
        for (v, e) in reevaluated {
            run.record_evaluation(v, e, best);
        }
        self.report(run, &next, &meta);
        run.publish(PublishedPolicy { meta, policy }, next);
        let best_evaluation = evaluated.iter().find(|(v, _)| *v == best).map(|(_, e)| e);
        let newest_evaluated = evaluated.last().map(|(_, e)| e);
        self.core
            .metrics
            .validation_scores(&run.id, newest_evaluated, best_evaluation);
        Ok(())
    }

    /// The metrics and the log line of a published version.
    fn report(&self, run: &RunHandle, next: &RunState, meta: &PolicyMeta) {
        let metrics = &self.core.metrics;
        metrics.fit(&run.id, meta.fit_seconds, meta.dataset_size);
        metrics.run_progress(&run.id, next.iteration, meta.version);
        if let Some(e) = &meta.evaluation {
            metrics.evaluation_scores(&run.id, e);
        }
        tracing::info!(
            run = %run.id,
            version = meta.version,
            dataset_size = meta.dataset_size,
            fit_seconds = meta.fit_seconds,
            falls_per_lap = meta.evaluation.as_ref().map(|e| e.falls_per_lap),
            mean_return = meta.evaluation.as_ref().map(|e| e.mean_return),
            best_version = next.best_version,
            "published policy version"
        );
    }
}

/// A stored run's versions without weights, oldest first, and its newest version with its
/// weights: what the run holds in memory after a restart or when another replica moved it.
pub(super) async fn load_versions(
    store: &Store,
    row: &RunRow,
) -> anyhow::Result<(Vec<PolicyMeta>, PublishedPolicy)> {
    let mut history = store.policy_metas(row.key).await?;
    history
        .iter_mut()
        .for_each(|meta| fill_score(meta, &row.spec));
    let (mut meta, policy) = store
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
    Ok((history, PublishedPolicy { meta, policy }))
}

/// The validation score of a stored evaluation written before evaluations carried one.
fn fill_score(meta: &mut PolicyMeta, spec: &RunSpec) {
    if let Some(evaluation) = &mut meta.evaluation {
        if evaluation.score.is_none() {
            evaluation.score = spec.validation.score(evaluation);
        }
    }
}
