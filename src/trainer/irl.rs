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

use std::sync::Arc;

use crate::algo::bc::behaviour_cloning;
use crate::clock::now_ms;
use crate::domain::{ActionSpace, Algorithm, DatasetKind, RlSolver, RunSpec, Transition};
use crate::irl::discriminator::MlpDiscriminator;
use crate::irl::ppo::ppo;
use crate::irl::psdp::{psdp, TabularPolicy};
use crate::irl::psdp_mc::{psdp_monte_carlo, McConfig, ResetPoint};
use crate::irl::reward::StepReport;
use crate::irl::{mean_features, Discriminator};
use crate::learn::model::{Part, Policy};
use crate::service::faults::Work;
use crate::service::{PublishedPolicy, RunHandle, RunState, Service};

/// A learner visit of this iteration: (t, observation, simulator state).
type Visit = (u32, Vec<f32>, Vec<f32>);

/// The uploaded data a fit reads.
struct Datasets {
    expert: Vec<Transition>,
    offline: Vec<Transition>,
}

/// What the reward and RL players read, shared with their jobs on the compute pool: the
/// uploaded data and the learner's visits of this iteration.
struct PlayerData {
    expert: Vec<Transition>,
    offline: Vec<Transition>,
    learner: Vec<Visit>,
}

/// Fits the version of a dataset algorithm; returns it and the number of expert transitions.
pub(super) async fn fit_from_datasets(
    service: &Service,
    run: &Arc<RunHandle>,
    state: RunState,
) -> anyhow::Result<(Policy, u64)> {
    let spec = &run.spec;
    let Datasets { expert, offline } = load_datasets(service, run).await?;
    if matches!(spec.algorithm, Algorithm::BcExpert | Algorithm::BcMixed) {
        let mut data = expert;
        data.extend(offline);
        let n = data.len() as u64;
        let spec = spec.clone();
        let policy = service
            .compute(&run.id, Work::Fit, move || {
                behaviour_cloning(&spec, &data, &vec![1.0; data.len()])
            })
            .await?;
        return Ok((policy, n));
    }
    let learner = service
        .store
        .iteration_states(run.key, state.iteration)
        .await?;
    anyhow::ensure!(
        !learner.is_empty(),
        "iteration {} has no rollouts",
        state.iteration
    );
    let n = expert.len() as u64;
    let data = Arc::new(PlayerData {
        expert,
        offline,
        learner,
    });
    let discriminator = reward_step(service, run, state, &data).await?;
    let newest = run.newest_policy();
    let tabular = spec
        .environment
        .as_ref()
        .and_then(crate::envs::tabular_model)
        .filter(|_| spec.irl.rl == RlSolver::Auto);
    let policy = match tabular {
        Some((model, horizon)) => {
            let (spec, previous) = (spec.clone(), newest.policy.clone());
            service
                .compute(&run.id, Work::RlPlayer, move || {
                    let model = model.as_ref();
                    let support = reset_support(&spec, model, horizon, &data);
                    let previous = TabularPolicy::from_policy(&previous, model, horizon as usize);
                    let reward = |s: usize| discriminator.reward_of(&model.observation_of(s));
                    psdp(model, reward, &support, &previous).to_policy(model)
                })
                .await?
        }
        None => rl_response(service, run, state.iteration, &newest, &discriminator, data).await?,
    };
    Ok((policy, n))
}

/// The expert dataset, and the offline one where the algorithm reads it; an error names what
/// is missing.
async fn load_datasets(service: &Service, run: &RunHandle) -> anyhow::Result<Datasets> {
    let spec = &run.spec;
    let space = &spec.action_space;
    let expert = service
        .store
        .dataset_transitions(run.key, DatasetKind::Expert, space)
        .await?;
    anyhow::ensure!(
        !expert.is_empty(),
        "run {} has no expert dataset: upload one (Rewards.UploadDataset or POST /v1/runs/{}/datasets) before its first fit",
        run.id,
        run.id
    );
    let needs_offline = matches!(spec.algorithm, Algorithm::Guitar | Algorithm::BcMixed);
    let offline = if needs_offline {
        service
            .store
            .dataset_transitions(run.key, DatasetKind::Offline, space)
            .await?
    } else {
        Vec::new()
    };
    anyhow::ensure!(
        !needs_offline || !offline.is_empty(),
        "run {} ({}) needs an offline dataset as well",
        run.id,
        spec.algorithm.as_str()
    );
    Ok(Datasets { expert, offline })
}

/// The reward player: one no-regret step against this iteration's learner, published as
/// the next discriminator version, unless an interrupted fit of the same iteration already
/// took it.
async fn reward_step(
    service: &Service,
    run: &RunHandle,
    state: RunState,
    data: &Arc<PlayerData>,
) -> anyhow::Result<Arc<Discriminator>> {
    let previous = run.newest_discriminator();
    if previous.iteration == state.iteration && previous.version > 0 {
        return Ok(previous);
    }
    let spec = &run.spec;
    let (reward, mlp, report, penalty) = match &previous.mlp {
        None => {
            let (mut reward, data) = (previous.reward.clone(), data.clone());
            let dim = spec.observation_dim as usize;
            service
                .compute(&run.id, Work::RewardPlayer, move || {
                    let expert = data.expert.iter().map(|t| t.observation.as_slice());
                    let learner = data.learner.iter().map(|(_, o, _)| o.as_slice());
                    let (expert_mean, learner_mean) =
                        (mean_features(expert, dim), mean_features(learner, dim));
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
    service.publish_discriminator(run, next.clone()).await?;
    Ok(Arc::new(next))
}

/// The MLP reward class's step: the discriminator f trained on the IPM loss with its gradient
/// penalty, r = −f. Returns the network, the step's report and the mean penalty.
async fn train_mlp_reward(
    service: &Service,
    run: &RunHandle,
    mut net: MlpDiscriminator,
    iteration: u32,
    data: &Arc<PlayerData>,
) -> anyhow::Result<(MlpDiscriminator, StepReport, f64)> {
    let spec = &run.spec;
    let (iterations, seed, data) = (
        spec.iterations,
        spec.seed ^ u64::from(iteration),
        data.clone(),
    );
    let (net, trained) = service
        .compute(&run.id, Work::RewardPlayer, move || {
            let expert: Vec<Vec<f32>> = data.expert.iter().map(|t| t.observation.clone()).collect();
            let learner: Vec<Vec<f32>> = data.learner.iter().map(|(_, o, _)| o.clone()).collect();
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

/// Exact PSDP's reset support per timestep: the states of the mode's reset distribution.
fn reset_support(
    spec: &RunSpec,
    model: &dyn crate::envs::tabular::Tabular,
    horizon: u32,
    data: &PlayerData,
) -> Vec<Vec<bool>> {
    let mut support = vec![vec![false; model.states()]; horizon as usize];
    let mut mark = |t: u32, observation: &[f32]| {
        if let (Some(row), Some(s)) = (support.get_mut(t as usize), model.state_of(observation)) {
            row[s] = true;
        }
    };
    match spec.algorithm {
        Algorithm::Mm => data.learner.iter().for_each(|(t, o, _)| mark(*t, o)),
        Algorithm::Filter => data.expert.iter().for_each(|t| mark(t.t, &t.observation)),
        _ => data
            .expert
            .iter()
            .chain(&data.offline)
            .for_each(|t| mark(t.t, &t.observation)),
    }
    support
}

/// Where the RL player's rollouts may start: MM the learner's own visits, FILTER the expert's
/// states, GUITAR the expert's and the offline data's.
fn reset_points(spec: &RunSpec, data: &PlayerData) -> Vec<ResetPoint> {
    let point = |t: &Transition| ResetPoint {
        t: t.t,
        observation: t.observation.clone(),
        simulator_state: t.simulator_state.clone(),
    };
    match spec.algorithm {
        Algorithm::Mm => data
            .learner
            .iter()
            .map(|(t, o, s)| ResetPoint {
                t: *t,
                observation: o.clone(),
                simulator_state: s.clone(),
            })
            .collect(),
        Algorithm::Filter => data.expert.iter().map(point).collect(),
        _ => data.expert.iter().chain(&data.offline).map(point).collect(),
    }
}

/// The RL player's answer to the new reward on a built-in simulator, from the mode's reset
/// states: Monte-Carlo PSDP with discrete actions, PPO with continuous ones; the previous
/// policy where there is no built-in simulator (clients then run their own RL with `Reward`
/// and `SampleResets`).
async fn rl_response(
    service: &Service,
    run: &RunHandle,
    iteration: u32,
    newest: &PublishedPolicy,
    discriminator: &Arc<Discriminator>,
    data: Arc<PlayerData>,
) -> anyhow::Result<Policy> {
    let spec = &run.spec;
    let Some(env_spec) = spec.environment.clone() else {
        return Ok(newest.policy.clone());
    };
    let reset_spec = spec.clone();
    let resets = move || reset_points(&reset_spec, &data);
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
            .compute(&run.id, Work::RlPlayer, move || {
                let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
                let reward = |o: &[f32]| discriminator.reward_of(o);
                let resets = resets();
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
        .compute(&run.id, Work::RlPlayer, move || {
            let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
            let reward = |o: &[f32]| discriminator.reward_of(o);
            psdp_monte_carlo(env.as_mut(), &reward, &resets(), &previous, &config)
        })
        .await
}
