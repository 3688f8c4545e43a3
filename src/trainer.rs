//! The background trainer of one run: "Train classifier π̂ᵢ₊₁ on D" whenever iteration i's
//! quota of labeled steps is committed.
//!
//! One task per unfinished run. It sleeps until the ingest path wakes it, checks the quota, and
//! then fits on the aggregated dataset of all iterations (numeric work on the blocking pool),
//! scores the new version with β = 0 episodes of the run's built-in simulator, and publishes
//! version i + 1 with its score and the learner's state in one transaction. Workers see the
//! new version in their next ack or through `WatchPolicy`.
//!
//! Ridge regression keeps ΦᵀΦ and ΦᵀY with the id of the last step folded in, so a refit
//! reads only the steps committed since the previous fit; after a restart it resumes from the
//! statistics saved with the newest version. Logistic regression is refit on the whole
//! dataset, read in pages, warm-started from the previous weights.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use nalgebra::DMatrix;

use crate::algo::dagger::best_version;
use crate::algo::evaluate::evaluate;
use crate::domain::{Action, Evaluation, RunStatus};
use crate::learn::{fit_logistic, FeatureMap, LearnerSpec, LinearPolicy, RidgeStats};
use crate::service::{now_ms, PublishedPolicy, RunHandle, RunState, Service};
use crate::store::codec::{decode_action, decode_f32s};
use crate::store::queue::NewLabels;
use crate::store::{FitState, LabeledRow, NewVersion, PolicyMeta};

/// Steps read from SQLite per page while folding new data into a fit.
const PAGE: u32 = 8192;

/// Backoff between attempts at a fit that failed (a full disk, a locked file).
const RETRY_START: Duration = Duration::from_secs(1);
const RETRY_MAX: Duration = Duration::from_secs(60);

/// Starts the trainer of `run` on the service's task tracker.
pub fn spawn(service: Arc<Service>, run: Arc<RunHandle>) {
    let tasks = service.tasks.clone();
    tasks.spawn(async move {
        // A trainer that cannot even start (the saved state unreadable for a moment) tries
        // again, so a run is never left waiting for a fit that will not come.
        let mut retry = RETRY_START;
        loop {
            match train(service.clone(), run.clone()).await {
                Ok(()) => return,
                Err(err) => {
                    tracing::error!(run = %run.id, error = format!("{err:#}"), retry_in = ?retry, "trainer failed")
                }
            }
            tokio::select! {
                _ = tokio::time::sleep(retry) => {}
                _ = service.shutdown.cancelled() => return,
            }
            retry = (retry * 2).min(RETRY_MAX);
        }
    });
}

/// The learner's state between fits.
enum Learner {
    /// ΦᵀΦ, ΦᵀY and the last step id and label id they include.
    Ridge {
        stats: RidgeStats,
        through_step: i64,
        through_label: i64,
    },
    /// Refit on all of D each time; the previous weights warm-start the next fit.
    Logistic,
}

async fn train(service: Arc<Service>, run: Arc<RunHandle>) -> anyhow::Result<()> {
    let feature_map = run.newest_policy().policy.feature_map.clone();
    let mut learner = match &run.spec.learner {
        LearnerSpec::Ridge { .. } => {
            let outputs = run.spec.action_space.outputs();
            match service.store.fit_state(run.key).await? {
                Some(saved) => {
                    let stats = RidgeStats::from_bytes(&saved.state)
                        .context("reading the saved ridge statistics")?;
                    anyhow::ensure!(
                        stats.feature_dim() == feature_map.dim() && stats.outputs() == outputs,
                        "the saved ridge statistics are {}x{}, the run needs {}x{}",
                        stats.feature_dim(),
                        stats.outputs(),
                        feature_map.dim(),
                        outputs
                    );
                    Learner::Ridge {
                        stats,
                        through_step: saved.through_step,
                        through_label: saved.through_label,
                    }
                }
                None => Learner::Ridge {
                    stats: RidgeStats::new(feature_map.dim(), outputs),
                    through_step: 0,
                    through_label: 0,
                },
            }
        }
        LearnerSpec::Logistic(_) => Learner::Logistic,
    };
    let mut retry = RETRY_START;
    loop {
        let state = run.state();
        if state.status == RunStatus::Completed || service.shutdown.is_cancelled() {
            return Ok(());
        }
        if run.ready_to_fit(service.clock.now_ms()) {
            match fit_iteration(&service, &run, &feature_map, &mut learner, state).await {
                Ok(()) => retry = RETRY_START,
                Err(err) => {
                    // Nothing of a failed fit was published; the iteration is fit again, so
                    // workers waiting for the next version are not left waiting forever.
                    tracing::error!(run = %run.id, iteration = state.iteration, error = format!("{err:#}"), retry_in = ?retry, "fit failed");
                    run.set_status(RunStatus::Collecting);
                    tokio::select! {
                        _ = tokio::time::sleep(retry) => {}
                        _ = service.shutdown.cancelled() => return Ok(()),
                    }
                    retry = (retry * 2).min(RETRY_MAX);
                }
            }
            continue;
        }
        // Sleep until new data arrives, or until the fit deadline if the run has one.
        let until_deadline = run
            .fit_deadline_ms()
            .map(|deadline| {
                Duration::from_millis((deadline - service.clock.now_ms()).max(0) as u64 + 1)
            })
            .unwrap_or(Duration::from_secs(3600));
        tokio::select! {
            _ = run.wake.notified() => {}
            _ = tokio::time::sleep(until_deadline) => {}
            _ = service.shutdown.cancelled() => return Ok(()),
        }
    }
}

/// Fits π̂ᵢ₊₁ on everything aggregated so far and publishes it.
#[tracing::instrument(skip_all, fields(run = %run.id, iteration = state.iteration))]
async fn fit_iteration(
    service: &Service,
    run: &Arc<RunHandle>,
    feature_map: &FeatureMap,
    learner: &mut Learner,
    state: RunState,
) -> anyhow::Result<()> {
    run.set_status(RunStatus::Fitting);
    let started = Instant::now();
    let spec = &run.spec;
    let (policy, dataset_size, fit_state) = match (&*learner, &spec.learner) {
        (
            Learner::Ridge {
                stats,
                through_step,
                through_label,
            },
            LearnerSpec::Ridge { lambda },
        ) => {
            // One snapshot: the labeled steps the statistics have not seen, and the labels
            // that arrived (or were overridden) for steps they had already passed over.
            let new = service
                .store
                .new_labels(run.key, *through_step, *through_label)
                .await?;
            let (stats, map, space, lambda) = (
                stats.clone(),
                feature_map.clone(),
                spec.action_space.clone(),
                *lambda,
            );
            let (through_step, through_label, dataset_size) =
                (new.through_step, new.through_label, new.dataset_size);
            let (stats, policy) = tokio::task::spawn_blocking(
                move || -> anyhow::Result<(RidgeStats, LinearPolicy)> {
                    let stats = fold_ridge(stats, &map, &space, &new)?;
                    let weights = stats.solve(lambda)?;
                    let policy = LinearPolicy::new(map, weights, space)?;
                    Ok((stats, policy))
                },
            )
            .await??;
            let learner_state = Learner::Ridge {
                stats,
                through_step,
                through_label,
            };
            (policy, dataset_size, Some(learner_state))
        }
        (Learner::Logistic, LearnerSpec::Logistic(config)) => {
            let mut rows = Vec::new();
            let mut through = 0;
            loop {
                let page = service
                    .store
                    .labeled_steps_after(run.key, through, PAGE)
                    .await?;
                let Some(last) = page.last() else { break };
                through = last.id;
                rows.extend(page);
            }
            let n = rows.len() as u64;
            let (config, map, space) = (
                config.clone(),
                feature_map.clone(),
                spec.action_space.clone(),
            );
            let warm = run.newest_policy().policy.weights.clone();
            let policy = tokio::task::spawn_blocking(move || {
                fit_discrete(&rows, &map, &space, &config, &warm)
            })
            .await??;
            (policy, n, None)
        }
        _ => anyhow::bail!("the learner state does not match the run's learner"),
    };
    let fit_seconds = started.elapsed().as_secs_f64();

    let evaluation = match &spec.environment {
        Some(env_spec) if spec.evaluation_episodes > 0 => {
            let (env_spec, policy, seed, episodes) = (
                env_spec.clone(),
                policy.clone(),
                spec.seed,
                spec.evaluation_episodes,
            );
            Some(
                tokio::task::spawn_blocking(move || -> anyhow::Result<Evaluation> {
                    let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
                    Ok(evaluate(env.as_mut(), &policy, seed, episodes))
                })
                .await??,
            )
        }
        _ => None,
    };

    let version = state.policy_version + 1;
    let mut evaluated = Service::evaluated_versions(run);
    if let Some(e) = evaluation {
        evaluated.push((version, e));
    }
    // Without a simulator to validate on, the newest version (trained on the most data) is
    // reported as the best.
    let best = best_version(&evaluated).unwrap_or(version);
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
        created_at_ms: now_ms(),
        trained_after_iteration: state.iteration,
        beta: state.beta,
        dataset_size,
        fit_seconds,
        evaluation,
    };
    let saved_state = match &fit_state {
        Some(Learner::Ridge {
            stats,
            through_step,
            through_label,
        }) => Some(FitState {
            through_step: *through_step,
            through_label: *through_label,
            state: stats.to_bytes(),
        }),
        _ => None,
    };
    service
        .store
        .publish_version(NewVersion {
            run_key: run.key,
            version,
            created_at_ms: meta.created_at_ms,
            trained_after_iteration: state.iteration,
            beta: state.beta,
            dataset_size,
            fit_seconds,
            policy: &policy,
            evaluation,
            fit_state: saved_state,
            next_iteration: next.iteration,
            status: next.status,
            best_version: best,
        })
        .await?;
    if let Some(state) = fit_state {
        *learner = state;
    }

    service.metrics.fit(&run.id, fit_seconds, dataset_size);
    service
        .metrics
        .run_progress(&run.id, next.iteration, version);
    if let Some(e) = evaluation {
        service
            .metrics
            .iteration_score(&run.id, state.iteration, "mean_return", e.mean_return);
        service
            .metrics
            .iteration_score(&run.id, state.iteration, "falls_per_lap", e.falls_per_lap);
        service
            .metrics
            .iteration_score(&run.id, state.iteration, "laps", e.laps);
    }
    tracing::info!(
        version,
        dataset_size,
        fit_seconds,
        falls_per_lap = evaluation.map(|e| e.falls_per_lap),
        mean_return = evaluation.map(|e| e.mean_return),
        best_version = best,
        "published policy version"
    );
    run.publish(PublishedPolicy { meta, policy }, next);
    Ok(())
}

/// A stored step's observation and expert label, read as the run's spaces say.
fn decode_row(
    row: &LabeledRow,
    map: &FeatureMap,
    space: &crate::domain::ActionSpace,
) -> anyhow::Result<(Vec<f32>, Action)> {
    let observation = decode_f32s(&row.observation)
        .filter(|o| o.len() == map.input_dim())
        .with_context(|| format!("step {} has a malformed observation", row.id))?;
    let label = decode_action(&row.expert_label, space)
        .with_context(|| format!("step {} has a malformed expert label", row.id))?;
    Ok((observation, label))
}

/// Folds new data into ridge statistics: ΦᵀΦ += φφᵀ, ΦᵀY += φyᵀ for each newly labeled
/// step; for a label that replaces one already folded in, the old sample is taken out first.
fn fold_ridge(
    mut stats: RidgeStats,
    map: &FeatureMap,
    space: &crate::domain::ActionSpace,
    new: &NewLabels,
) -> anyhow::Result<RidgeStats> {
    let mut phi = vec![0.0; map.dim()];
    let target = |label: Action, id: i64| -> anyhow::Result<Vec<f64>> {
        match label {
            Action::Continuous(values) => Ok(values.iter().map(|&v| f64::from(v)).collect()),
            Action::Discrete(_) => {
                anyhow::bail!("step {id} has a discrete label in a continuous run")
            }
        }
    };
    for row in &new.steps {
        let (observation, label) = decode_row(row, map, space)?;
        map.apply_into(&observation, &mut phi);
        stats.add(&phi, &target(label, row.id)?);
    }
    for late in &new.late {
        let row = LabeledRow {
            id: late.step_id,
            observation: late.observation.clone(),
            expert_label: late.label.clone(),
        };
        let (observation, label) = decode_row(&row, map, space)?;
        map.apply_into(&observation, &mut phi);
        if let Some(previous) = &late.previous_label {
            let previous = decode_action(previous, space)
                .with_context(|| format!("label {} replaces a malformed label", late.label_id))?;
            stats.remove(&phi, &target(previous, late.step_id)?);
        }
        stats.add(&phi, &target(label, late.step_id)?);
    }
    Ok(stats)
}

/// Multinomial logistic regression on every labeled step.
fn fit_discrete(
    rows: &[LabeledRow],
    map: &FeatureMap,
    space: &crate::domain::ActionSpace,
    config: &crate::learn::LogisticConfig,
    warm: &DMatrix<f64>,
) -> anyhow::Result<LinearPolicy> {
    let d = map.dim();
    let mut phis = DMatrix::zeros(rows.len(), d);
    let mut labels = Vec::with_capacity(rows.len());
    let mut phi = vec![0.0; d];
    for (i, row) in rows.iter().enumerate() {
        let (observation, label) = decode_row(row, map, space)?;
        let Action::Discrete(label) = label else {
            anyhow::bail!("step {} has a continuous label in a discrete run", row.id);
        };
        map.apply_into(&observation, &mut phi);
        for (j, v) in phi.iter().enumerate() {
            phis[(i, j)] = *v;
        }
        labels.push(label);
    }
    let weights = fit_logistic(&phis, &labels, space.outputs(), None, config, Some(warm))?;
    Ok(LinearPolicy::new(map.clone(), weights, space.clone())?)
}
