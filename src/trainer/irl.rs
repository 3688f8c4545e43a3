//! The fits of MM, FILTER, GUITAR and the BC baselines, which learn from the uploaded
//! datasets.
//!
//! The BC baselines fit the run's learner on the expert data (and the offline data). The
//! inverse-RL algorithms take one no-regret step of the reward against the learner's visits
//! in this iteration, publish the new discriminator version, and answer it with the RL player
//! from their reset distribution: MM the learner's own visits from the start states, FILTER the
//! expert's states, GUITAR the expert's and the offline data's. PSDP runs exactly on tabular
//! built-in environments, Monte-Carlo PSDP or PPO on the other built-ins; on a simulator of
//! the user's own the policy is left to the client's own RL (the version republishes the
//! previous policy).
//!
//! No fit holds a dataset whole. The BC baselines go through the linear refit of DAgger
//! ([`Refit`]) over the datasets' pages: ridge sums ΦᵀΦ and ΦᵀY page by page, logistic
//! regression is exact while the feature matrix fits its bound and streams minibatch Adam
//! past it. The players read what they need in one pass over the pages ([`players`]).
//!
//! [`players`]: super::players

use std::sync::Arc;

use super::linear::Refit;
use super::pages::Rows;
use super::players::{gather, Gathered, Needs, ResetNeed, Support};
use super::Components;
use crate::algo::bc::{bc_feature_map, bc_learner};
use crate::clock::now_ms;
use crate::domain::{ActionSpace, Algorithm, DatasetKind, RlSolver};
use crate::irl::discriminator::MlpDiscriminator;
use crate::irl::ppo::ppo;
use crate::irl::psdp::{psdp, TabularPolicy};
use crate::irl::psdp_mc::{psdp_monte_carlo, McConfig, ResetPoint};
use crate::irl::reward::StepReport;
use crate::irl::Discriminator;
use crate::learn::model::{Part, Policy};
use crate::service::faults::Work;
use crate::service::rewards::DatasetSelection;
use crate::service::{PublishedPolicy, RunHandle, RunState};

/// The uploaded data a fit reads: which datasets, and how many transitions they hold.
struct Datasets {
    expert: DatasetSelection,
    offline: DatasetSelection,
}

/// What the reward player reads: the mean features, or the MLP's samples of states.
struct RewardData {
    expert_mean: Vec<f64>,
    learner_mean: Vec<f64>,
    expert_states: Vec<Vec<f32>>,
    learner_states: Vec<Vec<f32>>,
}

/// Fits the version of a dataset algorithm; returns it and the number of expert transitions.
pub(super) async fn fit_from_datasets(
    service: &Components,
    run: &Arc<RunHandle>,
    state: RunState,
) -> anyhow::Result<(Policy, u64)> {
    let spec = &run.spec;
    let Datasets { expert, offline } = select_datasets(service, run).await?;
    if matches!(spec.algorithm, Algorithm::BcExpert | Algorithm::BcMixed) {
        return behaviour_cloning(service, run, state, expert, offline).await;
    }
    let n = expert.transitions;
    let previous = run.newest_discriminator();
    let step_taken = previous.iteration == state.iteration && previous.version > 0;
    let tabular = spec
        .environment
        .as_ref()
        .and_then(crate::envs::tabular_model)
        .filter(|_| spec.irl.rl == RlSolver::Auto);
    let resets = match (tabular, &spec.environment) {
        (Some((model, horizon)), _) => ResetNeed::Support { model, horizon },
        (None, Some(_)) => ResetNeed::Points,
        (None, None) => ResetNeed::Nothing,
    };
    let needs = Needs {
        states: previous.mlp.is_some() && !step_taken,
        resets,
    };
    let Gathered {
        expert_mean,
        learner_mean,
        expert_states,
        learner_states,
        resets,
        support,
        learner_seen,
    } = gather(service, run, state.iteration, &expert, &offline, needs).await?;
    anyhow::ensure!(
        learner_seen > 0,
        "iteration {} has no rollouts",
        state.iteration
    );
    let reward_data = RewardData {
        expert_mean,
        learner_mean,
        expert_states,
        learner_states,
    };
    let discriminator = reward_step(service, run, state, reward_data).await?;
    let newest = run.newest_policy();
    let policy = match support {
        Some(Support {
            model,
            marks: support,
        }) => {
            let (horizon, previous) = (support.len(), newest.policy.clone());
            service
                .core
                .compute(&run.id, Work::RlPlayer, move || {
                    let model = model.as_ref();
                    let previous = TabularPolicy::from_policy(&previous, model, horizon);
                    let reward = |s: usize| discriminator.reward_of(&model.observation_of(s));
                    psdp(model, reward, &support, &previous).to_policy(model)
                })
                .await?
        }
        None => {
            rl_response(
                service,
                run,
                state.iteration,
                &newest,
                &discriminator,
                resets,
            )
            .await?
        }
    };
    Ok((policy, n))
}

/// The expert datasets, and the offline ones where the algorithm reads them; an error names
/// what is missing.
async fn select_datasets(service: &Components, run: &RunHandle) -> anyhow::Result<Datasets> {
    let spec = &run.spec;
    let expert = service
        .rewards
        .select_datasets(run, DatasetKind::Expert)
        .await?;
    anyhow::ensure!(
        expert.transitions > 0,
        "run {} has no expert dataset: upload one (Rewards.UploadDataset or POST /v1/runs/{}/datasets) before its first fit",
        run.id,
        run.id
    );
    let needs_offline = matches!(spec.algorithm, Algorithm::Guitar | Algorithm::BcMixed);
    let offline = if needs_offline {
        service
            .rewards
            .select_datasets(run, DatasetKind::Offline)
            .await?
    } else {
        DatasetSelection::default()
    };
    anyhow::ensure!(
        !needs_offline || offline.transitions > 0,
        "run {} ({}) needs an offline dataset as well",
        run.id,
        spec.algorithm.as_str()
    );
    Ok(Datasets { expert, offline })
}

/// BC(π_E) and BC(π_E + π_B): the linear learner of the run (ridge or logistic regression on
/// the observation itself) fit on the expert transitions, and the offline ones, read page by
/// page; returns the policy and the transitions it saw.
async fn behaviour_cloning(
    service: &Components,
    run: &RunHandle,
    state: RunState,
    mut data: DatasetSelection,
    offline: DatasetSelection,
) -> anyhow::Result<(Policy, u64)> {
    data.extend(offline);
    let n = data.transitions;
    let (learner, map) = (bc_learner(&run.spec), bc_feature_map(&run.spec)?);
    let members = Refit {
        service,
        run,
        feature_map: &map,
        learner: &learner,
        rows: Rows::Datasets(data),
        n,
        members: 1,
        // The exact fit starts from nothing each time, as the baselines always have; only a
        // streamed one carries on from the previous version.
        warm_exact: false,
        iteration: state.iteration,
    }
    .fit()
    .await?;
    match members.into_iter().next() {
        Some(Part::Linear(linear)) => Ok((Policy::linear(linear), n)),
        _ => anyhow::bail!("behaviour cloning gave no linear part"),
    }
}

/// The reward player: one no-regret step against this iteration's learner, published as
/// the next discriminator version, unless an interrupted fit of the same iteration already
/// took it.
async fn reward_step(
    service: &Components,
    run: &RunHandle,
    state: RunState,
    data: RewardData,
) -> anyhow::Result<Arc<Discriminator>> {
    let previous = run.newest_discriminator();
    if previous.iteration == state.iteration && previous.version > 0 {
        return Ok(previous);
    }
    let (reward, mlp, report, penalty) = match &previous.mlp {
        None => {
            let mut reward = previous.reward.clone();
            let (expert_mean, learner_mean) = (data.expert_mean, data.learner_mean);
            service
                .core
                .compute(&run.id, Work::RewardPlayer, move || {
                    let report = reward.step(&expert_mean, &learner_mean);
                    Ok((reward, None, report, None))
                })
                .await?
        }
        Some(net) => {
            let (net, report, penalty) =
                train_mlp_reward(service, run, net.clone(), state.iteration, data).await?;
            (previous.reward.clone(), Some(net), report, Some(penalty))
        }
    };
    let next = Discriminator {
        version: previous.version + 1,
        iteration: state.iteration,
        reward,
        mlp,
        report: Some(report),
        penalty,
        created_at_ms: now_ms(),
    };
    tracing::info!(
        version = next.version,
        ipm_gap = report.ipm_gap,
        loss = report.loss,
        "reward step"
    );
    anyhow::ensure!(
        next.reward.is_finite() && report.loss.is_finite(),
        "the reward step gave non-finite numbers (are the observations finite and of a sane scale?)"
    );
    service
        .rewards
        .publish_discriminator(run, next.clone())
        .await?;
    Ok(Arc::new(next))
}

/// The MLP reward class's step: the discriminator f trained on the IPM loss with its gradient
/// penalty, r = −f, from the samples of the expert's and the learner's states. Returns the
/// network, the step's report and the mean penalty.
async fn train_mlp_reward(
    service: &Components,
    run: &RunHandle,
    mut net: MlpDiscriminator,
    iteration: u32,
    data: RewardData,
) -> anyhow::Result<(MlpDiscriminator, StepReport, f64)> {
    let (iterations, seed) = (run.spec.iterations, run.spec.seed ^ u64::from(iteration));
    let (expert, learner) = (data.expert_states, data.learner_states);
    let (net, trained) = service
        .core
        .compute(&run.id, Work::RewardPlayer, move || {
            let trained = net.train(&expert, &learner, iteration, iterations, seed);
            Ok((net, trained))
        })
        .await?;
    let trained = trained?;
    // r = −f: the expert's and the learner's mean rewards, and the gap between.
    let report = StepReport {
        expert_value: -trained.expert_mean,
        learner_value: -trained.learner_mean,
        ipm_gap: trained.learner_mean - trained.expert_mean,
        loss: trained.learner_mean - trained.expert_mean,
        learning_rate: trained.learning_rate,
    };
    Ok((net, report, trained.penalty))
}

/// The RL player's answer to the new reward on a built-in simulator, from `resets` (a sample
/// of the mode's reset states): Monte-Carlo PSDP with discrete actions, PPO with continuous
/// ones; the previous policy where there is no built-in simulator (clients then run their own
/// RL with `Reward` and `SampleResets`).
async fn rl_response(
    service: &Components,
    run: &RunHandle,
    iteration: u32,
    newest: &PublishedPolicy,
    discriminator: &Arc<Discriminator>,
    resets: Vec<ResetPoint>,
) -> anyhow::Result<Policy> {
    let spec = &run.spec;
    let Some(env_spec) = spec.environment.clone() else {
        return Ok(newest.policy.clone());
    };
    let (previous, discriminator) = (newest.policy.clone(), discriminator.clone());
    if let ActionSpace::Continuous { .. } = &spec.action_space {
        let warm = match previous.parts.as_slice() {
            [Part::Beta(policy)] => Some(policy.clone()),
            _ => None,
        };
        let (config, seed, space) = (
            spec.irl.ppo,
            spec.seed ^ u64::from(iteration).wrapping_mul(0x9E37_79B9),
            spec.action_space.clone(),
        );
        return service
            .core
            .compute(&run.id, Work::RlPlayer, move || {
                let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
                let reward = |o: &[f32]| discriminator.reward_of(o);
                let (policy, rounds) = ppo(env.as_mut(), &reward, &resets, warm, &config, seed)?;
                if let (Some(first), Some(last)) = (rounds.first(), rounds.last()) {
                    tracing::info!(
                        iteration,
                        rounds = rounds.len(),
                        first_reward = first.mean_reward,
                        last_reward = last.mean_reward,
                        clip_fraction = last.clip_fraction,
                        "PPO on the learned reward"
                    );
                }
                Ok(Policy::single(Part::Beta(policy), space))
            })
            .await;
    }
    let config = McConfig {
        steps_per_part: spec.irl.psdp_steps_per_part,
        seed: spec.seed,
        ..McConfig::default()
    };
    service
        .core
        .compute(&run.id, Work::RlPlayer, move || {
            let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
            let reward = |o: &[f32]| discriminator.reward_of(o);
            psdp_monte_carlo(env.as_mut(), &reward, &resets, &previous, &config)
        })
        .await
}
