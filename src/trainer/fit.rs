//! One fit: "Train classifier π̂ᵢ₊₁ on D", then score the new version with β = 0 episodes of
//! the run's built-in simulator and publish it with its score and the learner's state in one
//! transaction.

use std::sync::Arc;
use std::time::Instant;

use super::learner::{Learner, OnlineState};
use super::pages::PAGE;
use super::Components;
use crate::algo::assemble::assemble;
use crate::algo::dart::fit_expert_noise;
use crate::algo::evaluate::evaluate;
use crate::domain::{ActionSpace, Algorithm, Evaluation, LearnerSpec, RunSpec, RunStatus};
use crate::learn::bootstrap::{bootstrap_weight, step_key};
use crate::learn::linear::continuous_target;
use crate::learn::model::{Part, Policy};
use crate::learn::{FeatureMap, LinearPolicy, RidgeStats};
use crate::service::aggregate::{LabeledRow, LateLabel, NewLabelsSnapshot, Scope};
use crate::service::faults::Work;
use crate::service::policies::{FitState, FittedVersion};
use crate::service::{RunHandle, RunState};

/// The fitted members, |D| they saw, and the learner state to keep if the version is
/// published.
struct Fitted {
    members: Vec<Part>,
    dataset_size: u64,
    learner: Option<Learner>,
}

/// A version ready to publish.
struct Candidate {
    policy: Policy,
    dataset_size: u64,
    learner: Option<Learner>,
    fit_seconds: f64,
    evaluation: Option<Evaluation>,
    /// Earlier versions the race for the best version evaluated again.
    reevaluated: Vec<(u32, Evaluation)>,
}

/// Fits π̂ᵢ₊₁ on the data the algorithm reads and publishes it.
#[tracing::instrument(skip_all, fields(run = %run.id, iteration = state.iteration))]
pub(super) async fn fit_iteration(
    service: &Components,
    run: &Arc<RunHandle>,
    feature_map: &FeatureMap,
    learner: &mut Learner,
    state: RunState,
) -> anyhow::Result<()> {
    run.set_status(RunStatus::Fitting);
    let started = Instant::now();
    let (policy, dataset_size, fitted_learner) = if run.spec.algorithm.uses_datasets() {
        let (policy, dataset_size) = super::irl::fit_from_datasets(service, run, state).await?;
        (policy, dataset_size, None)
    } else {
        fit_policy(service, run, feature_map, learner, state).await?
    };
    let fit_seconds = started.elapsed().as_secs_f64();
    let mut evaluation = evaluate_version(service, run, &policy).await?;
    let reevaluated = match &mut evaluation {
        Some(scored) => {
            let version = state.policy_version + 1;
            super::race::race_versions(service, run, version, &policy, scored).await?
        }
        None => Vec::new(),
    };
    let candidate = Candidate {
        policy,
        dataset_size,
        learner: fitted_learner,
        fit_seconds,
        evaluation,
        reevaluated,
    };
    if let Some(next_learner) = publish(service, run, state, candidate).await? {
        *learner = next_learner;
    }
    Ok(())
}

/// The run's learner fitted and assembled into the next policy (with DART's noise).
async fn fit_policy(
    service: &Components,
    run: &Arc<RunHandle>,
    feature_map: &FeatureMap,
    learner: &Learner,
    state: RunState,
) -> anyhow::Result<(Policy, u64, Option<Learner>)> {
    let spec = &run.spec;
    let Fitted {
        members,
        dataset_size,
        learner: fitted,
    } = fit_members(service, run, feature_map, learner, state).await?;
    let previous = run.newest_policy();
    let mut policy = assemble(
        spec,
        &previous.policy,
        previous.meta.trained_after_iteration,
        members,
    )?;
    if spec.algorithm == Algorithm::Dart {
        let samples =
            super::pages::read_samples(service, run, Scope::Iteration(state.iteration)).await?;
        let (fitted_policy, scale) = (policy.clone(), spec.options.dart_noise_scale);
        policy.expert_noise = service
            .core
            .compute(&run.id, Work::Fit, move || {
                fit_expert_noise(&fitted_policy, &samples, scale)
            })
            .await?;
    }
    Ok((policy, dataset_size, fitted))
}

/// The version's score on β = 0 episodes of the run's built-in simulator, if it has one.
async fn evaluate_version(
    service: &Components,
    run: &RunHandle,
    policy: &Policy,
) -> anyhow::Result<Option<Evaluation>> {
    let spec = &run.spec;
    // Runs whose workers report their evaluations (`Evaluations::report_evaluation`) get them
    // after the version is published.
    let Some(env_spec) = spec.environment.clone().filter(|_| spec.server_evaluates()) else {
        return Ok(None);
    };
    let episodes = spec.evaluation_episodes();
    if episodes == 0 {
        return Ok(None);
    }
    let (policy, seed, validation) = (policy.clone(), spec.seed, spec.validation.clone());
    let evaluation = service
        .core
        .compute(&run.id, Work::Evaluation, move || {
            let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
            Ok(evaluate(env.as_mut(), &policy, seed, episodes, &validation))
        })
        .await?;
    Ok(Some(evaluation))
}

/// Stores version i + 1 with its score and the learner's state, moves the run to the next
/// iteration (or completes it) and hands the version to readers and watchers. Returns the
/// learner state to keep.
async fn publish(
    service: &Components,
    run: &RunHandle,
    state: RunState,
    candidate: Candidate,
) -> anyhow::Result<Option<Learner>> {
    let Candidate {
        policy,
        dataset_size,
        learner,
        fit_seconds,
        evaluation,
        reevaluated,
    } = candidate;
    let (learner, fit_state) = saved_state(service, run, learner).await?;
    service
        .policies
        .publish(
            run,
            state,
            FittedVersion {
                policy,
                dataset_size,
                fit_seconds,
                evaluation,
                reevaluated,
                fit_state,
            },
        )
        .await?;
    Ok(learner)
}

/// The learner's state as it is saved with the version (the ridge statistics are d² numbers
/// per member), written on the compute pool by the trainer; the learner comes back with it.
async fn saved_state(
    service: &Components,
    run: &RunHandle,
    learner: Option<Learner>,
) -> anyhow::Result<(Option<Learner>, Option<FitState>)> {
    if learner.is_none() {
        return Ok((None, None));
    }
    service
        .core
        .compute(&run.id, Work::Trainer, move || {
            let saved = learner.as_ref().and_then(Learner::saved);
            Ok((learner, saved))
        })
        .await
}

/// The data iteration `state.iteration`'s fit reads.
pub(super) fn fit_scope(spec: &RunSpec, state: RunState) -> Scope {
    if spec.algorithm.fits_on_own_iteration() {
        Scope::Iteration(state.iteration)
    } else {
        Scope::All
    }
}

/// Fits the iteration's learner(s) on the data its algorithm reads.
async fn fit_members(
    service: &Components,
    run: &Arc<RunHandle>,
    feature_map: &FeatureMap,
    learner: &Learner,
    state: RunState,
) -> anyhow::Result<Fitted> {
    let spec = &run.spec;
    // The run's map with the input standardisation this fit keeps or fits.
    let learning = super::standardize::learning_map(
        service,
        run,
        feature_map,
        learner,
        fit_scope(spec, state),
    )
    .await?;
    let feature_map = &learning;
    match (learner, &spec.learner) {
        (
            Learner::Ridge {
                members,
                through_step,
                through_label,
            },
            LearnerSpec::Ridge { lambda, .. },
        ) => {
            // One snapshot: the labeled steps the statistics have not seen, and the labels
            // that arrived (or were overridden) for steps they had already passed over.
            let new = service
                .aggregate
                .new_labels(run, *through_step, *through_label)
                .await?;
            let members = members.clone();
            fit_ridge_members(service, run, feature_map, members, *lambda, new).await
        }
        (
            Learner::Online {
                state: online,
                through_step,
            },
            _,
        ) => {
            let (spec, map, online) = (spec.clone(), feature_map.clone(), online.clone());
            let through_step = *through_step;
            service
                .core
                .compute(&run.id, Work::Fit, move || {
                    fit_online(&spec, &map, online, through_step)
                })
                .await
        }
        (Learner::Refit, LearnerSpec::Mlp(config) | LearnerSpec::Cnn(config)) => {
            let (members, dataset_size) =
                super::neural::fit_neural(service, run, config, fit_scope(spec, state), state)
                    .await?;
            Ok(Fitted {
                members,
                dataset_size,
                learner: None,
            })
        }
        (Learner::Refit, _) => {
            let (members, dataset_size) = super::linear::LinearFit {
                service,
                run,
                feature_map,
                scope: fit_scope(spec, state),
                state,
            }
            .fit()
            .await?;
            Ok(Fitted {
                members,
                dataset_size,
                learner: None,
            })
        }
        _ => anyhow::bail!("the learner state does not match the run's learner"),
    }
}

/// Incremental ridge: the new labels folded into each member's statistics, page by page,
/// then solved.
async fn fit_ridge_members(
    service: &Components,
    run: &RunHandle,
    feature_map: &FeatureMap,
    mut members: Vec<RidgeStats>,
    lambda: f64,
    mut new: NewLabelsSnapshot,
) -> anyhow::Result<Fitted> {
    let spec = &run.spec;
    let (through_step, through_label, dataset_size) =
        (new.through_step, new.through_label, new.dataset_size);
    loop {
        let rows = new.next_steps(PAGE).await?;
        if rows.is_empty() {
            break;
        }
        let (map, space, seed) = (feature_map.clone(), spec.action_space.clone(), spec.seed);
        members = service
            .core
            .compute(&run.id, Work::Fit, move || {
                fold_steps(&mut members, &map, &space, &rows, seed)?;
                Ok(members)
            })
            .await?;
    }
    let late = new.late_labels().await?;
    new.finish().await?;
    let (map, space, seed) = (feature_map.clone(), spec.action_space.clone(), spec.seed);
    let (members, parts) = service
        .core
        .compute(&run.id, Work::Fit, move || {
            fold_late(&mut members, &map, &space, &late, seed)?;
            let parts = members
                .iter()
                .map(|stats| {
                    let weights = stats.solve(lambda)?;
                    Ok(Part::Linear(LinearPolicy::new(
                        map.clone(),
                        weights,
                        space.clone(),
                    )?))
                })
                .collect::<anyhow::Result<Vec<Part>>>()?;
            Ok((members, parts))
        })
        .await?;
    Ok(Fitted {
        members: parts,
        dataset_size,
        learner: Some(Learner::Ridge {
            members,
            through_step,
            through_label,
        }),
    })
}

/// Online mode: the learner as the inbox left it, published as it is (ridge's weights solved
/// from its statistics).
fn fit_online(
    spec: &RunSpec,
    feature_map: &FeatureMap,
    online: OnlineState,
    through_step: i64,
) -> anyhow::Result<Fitted> {
    let weights = match (&online, &spec.learner) {
        (OnlineState::Ridge(stats), LearnerSpec::Ridge { lambda, .. }) => stats.solve(*lambda)?,
        (OnlineState::Logistic(ogd), _) => ogd.weights.clone(),
        _ => anyhow::bail!("the online state does not match the run's learner"),
    };
    // |D| as folded in: the steps the statistics (or gradient steps) have seen.
    let dataset_size = match &online {
        OnlineState::Ridge(stats) => stats.count(),
        OnlineState::Logistic(ogd) => ogd.n,
    };
    let part = Part::Linear(LinearPolicy::new(
        feature_map.clone(),
        weights,
        spec.action_space.clone(),
    )?);
    Ok(Fitted {
        members: vec![part],
        dataset_size,
        learner: Some(Learner::Online {
            state: online,
            through_step,
        }),
    })
}

/// Folds newly labeled steps into each member's ridge statistics: ΦᵀΦ += w φφᵀ, ΦᵀY += w φyᵀ
/// (w the step's bootstrap weight in that member).
fn fold_steps(
    members: &mut [RidgeStats],
    map: &FeatureMap,
    space: &ActionSpace,
    rows: &[LabeledRow],
    seed: u64,
) -> anyhow::Result<()> {
    let k = members.len();
    let mut phi = vec![0.0; map.dim()];
    for row in rows {
        let sample = row.decode(map.input_dim(), space)?;
        map.apply_into(&sample.observation, &mut phi);
        let target = continuous_target(&sample.label, sample.id)?;
        let key = step_key(&sample.observation);
        for (member, stats) in members.iter_mut().enumerate() {
            stats.add_weighted(&phi, &target, bootstrap_weight(seed, member, k, key));
        }
    }
    Ok(())
}

/// Folds labels that arrived for steps already folded in: the old sample is taken out first
/// when the label replaces one.
fn fold_late(
    members: &mut [RidgeStats],
    map: &FeatureMap,
    space: &ActionSpace,
    late: &[LateLabel],
    seed: u64,
) -> anyhow::Result<()> {
    let k = members.len();
    let mut phi = vec![0.0; map.dim()];
    for late in late {
        let sample = late.decode(map.input_dim(), space)?;
        map.apply_into(&sample.observation, &mut phi);
        let key = step_key(&sample.observation);
        let previous = late.previous(space)?;
        for (member, stats) in members.iter_mut().enumerate() {
            let w = bootstrap_weight(seed, member, k, key);
            if let Some(previous) = &previous {
                stats.add_weighted(&phi, &continuous_target(previous, late.step_id)?, -w);
            }
            stats.add_weighted(&phi, &continuous_target(&sample.label, late.step_id)?, w);
        }
    }
    Ok(())
}
