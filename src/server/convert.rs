//! Wire ↔ domain conversions. Every message from the wire becomes a checked domain value here
//! or an INVALID_ARGUMENT naming the field; nothing unchecked goes further in.

use crate::domain::{
    Action, ActionSpace, Algorithm, AlgorithmOptions, BetaSchedule, Evaluation, ExpertKind,
    FieldError, IrlOptions, IterationSummary, Labeling, QueueOrder, Quota, Run, RunSpec, RunStatus,
    Step, WebhookSpec,
};
use crate::envs::EnvSpec;
use crate::learn::beta::BetaPolicy;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::mlp::{Dense, Mlp};
use crate::learn::model::{ExpertNoise, Part, Policy, Structure};
use crate::learn::neural::NeuralConfig;
use crate::learn::{FeatureMap, FeatureMapSpec, LearnerSpec, LinearPolicy, LogisticConfig};
use crate::proto as pb;
use crate::service::PublishedPolicy;

fn missing(field: &str) -> FieldError {
    FieldError::new(field, "is required")
}

pub fn action_space_from_proto(space: Option<pb::ActionSpace>) -> Result<ActionSpace, FieldError> {
    match space.and_then(|s| s.kind) {
        Some(pb::action_space::Kind::Continuous(c)) => Ok(ActionSpace::Continuous {
            low: c.low,
            high: c.high,
        }),
        Some(pb::action_space::Kind::Discrete(d)) => Ok(ActionSpace::Discrete { n: d.n }),
        None => Err(FieldError::new("", "set continuous or discrete")),
    }
}

pub fn action_space_to_proto(space: &ActionSpace) -> pb::ActionSpace {
    let kind = match space {
        ActionSpace::Continuous { low, high } => {
            pb::action_space::Kind::Continuous(pb::ContinuousSpace {
                low: low.clone(),
                high: high.clone(),
            })
        }
        ActionSpace::Discrete { n } => {
            pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: *n })
        }
    };
    pb::ActionSpace { kind: Some(kind) }
}

/// An action read the way the run's space says: `values` for continuous, `index` for discrete.
pub fn action_from_proto(action: &pb::Action, space: &ActionSpace) -> Result<Action, FieldError> {
    match space {
        ActionSpace::Continuous { .. } => Ok(Action::Continuous(action.values.clone())),
        ActionSpace::Discrete { .. } => {
            if !action.values.is_empty() {
                return Err(FieldError::new(
                    "values",
                    "must be empty for a discrete action space; put the action in index",
                ));
            }
            Ok(Action::Discrete(action.index))
        }
    }
}

pub fn action_to_proto(action: &Action) -> pb::Action {
    match action {
        Action::Continuous(values) => pb::Action {
            values: values.clone(),
            index: 0,
        },
        Action::Discrete(index) => pb::Action {
            values: Vec::new(),
            index: *index,
        },
    }
}

pub fn run_spec_from_proto(spec: pb::RunSpec) -> Result<RunSpec, FieldError> {
    let action_space =
        action_space_from_proto(spec.action_space).map_err(|e| e.within("action_space"))?;
    let algorithm = match pb::Algorithm::try_from(spec.algorithm) {
        Ok(pb::Algorithm::Bc) => Algorithm::Bc,
        Ok(pb::Algorithm::Dagger) => Algorithm::Dagger,
        Ok(pb::Algorithm::Forward) => Algorithm::Forward,
        Ok(pb::Algorithm::Smile) => Algorithm::Smile,
        Ok(pb::Algorithm::HgDagger) => Algorithm::HgDagger,
        Ok(pb::Algorithm::QueryEfficient) => Algorithm::QueryEfficient,
        Ok(pb::Algorithm::Dart) => Algorithm::Dart,
        Ok(pb::Algorithm::Mm) => Algorithm::Mm,
        Ok(pb::Algorithm::Filter) => Algorithm::Filter,
        Ok(pb::Algorithm::Guitar) => Algorithm::Guitar,
        Ok(pb::Algorithm::BcExpert) => Algorithm::BcExpert,
        Ok(pb::Algorithm::BcMixed) => Algorithm::BcMixed,
        _ => {
            return Err(FieldError::new(
                "algorithm",
                "set one of ALGORITHM_BC, _DAGGER, _FORWARD, _SMILE, _HG_DAGGER, _QUERY_EFFICIENT, _DART, _MM, _FILTER, _GUITAR, _BC_EXPERT, _BC_MIXED",
            ))
        }
    };
    let irl = {
        let given = spec.irl.unwrap_or_default();
        let d = IrlOptions::default();
        IrlOptions {
            reward_update: match pb::RewardUpdate::try_from(given.reward_update) {
                Ok(pb::RewardUpdate::GradientDescent) => {
                    crate::irl::reward::Update::GradientDescent
                }
                Ok(_) => crate::irl::reward::Update::MirrorDescent,
                Err(_) => {
                    return Err(FieldError::new(
                        "irl.reward_update",
                        format!("{} is not a RewardUpdate", given.reward_update),
                    ))
                }
            },
            bound: given.bound.unwrap_or(d.bound),
            learning_rate: given.learning_rate.unwrap_or(d.learning_rate),
            expert_weight: given.expert_weight,
            reward_class: match pb::RewardClass::try_from(given.reward_class) {
                Ok(pb::RewardClass::Mlp) => crate::domain::run::RewardClass::Mlp,
                Ok(_) => crate::domain::run::RewardClass::Linear,
                Err(_) => {
                    return Err(FieldError::new(
                        "irl.reward_class",
                        format!("{} is not a RewardClass", given.reward_class),
                    ))
                }
            },
            mlp_hidden: if given.mlp_hidden == 0 {
                d.mlp_hidden
            } else {
                given.mlp_hidden
            },
            rl: if given.monte_carlo_psdp {
                crate::domain::run::RlSolver::MonteCarlo
            } else {
                crate::domain::run::RlSolver::Auto
            },
            psdp_steps_per_part: given.psdp_steps_per_part,
            ppo: ppo_from_proto(given.ppo.unwrap_or_default()),
        }
    };
    let options = {
        let given = spec.options.unwrap_or_default();
        let d = AlgorithmOptions::default();
        AlgorithmOptions {
            smile_alpha: given.smile_alpha.unwrap_or(d.smile_alpha),
            forward_steps_per_part: given
                .forward_steps_per_part
                .unwrap_or(d.forward_steps_per_part),
            query_fraction: given.query_fraction.unwrap_or(d.query_fraction),
            query_window: given.query_window.unwrap_or(d.query_window),
            takeover_release: given.takeover_release.unwrap_or(d.takeover_release),
            dart_noise_scale: given.dart_noise_scale.unwrap_or(d.dart_noise_scale),
        }
    };
    let beta = match spec.beta.and_then(|b| b.kind) {
        Some(pb::beta_schedule::Kind::Constant(c)) => BetaSchedule::Constant { beta: c.beta },
        Some(pb::beta_schedule::Kind::Exponential(e)) => BetaSchedule::Exponential { p: e.p },
        Some(pb::beta_schedule::Kind::Linear(l)) => BetaSchedule::Linear {
            iterations: l.iterations,
        },
        Some(pb::beta_schedule::Kind::FirstThenZero(_)) | None => BetaSchedule::FirstThenZero,
    };
    let learner = match spec.learner.and_then(|l| l.kind) {
        Some(pb::learner::Kind::Ridge(r)) => LearnerSpec::Ridge {
            lambda: r.lambda.unwrap_or(crate::learn::DEFAULT_RIDGE_LAMBDA),
        },
        Some(pb::learner::Kind::Logistic(l)) => {
            let default = LogisticConfig::default();
            LearnerSpec::Logistic(LogisticConfig {
                l2: l.l2.unwrap_or(default.l2),
                epochs: if l.epochs == 0 {
                    default.epochs
                } else {
                    l.epochs as usize
                },
                learning_rate: if l.learning_rate == 0.0 {
                    default.learning_rate
                } else {
                    l.learning_rate
                },
                seed: spec.seed,
                class_weighted: l.class_weighted,
            })
        }
        Some(pb::learner::Kind::Mlp(n)) => LearnerSpec::Mlp(neural_from_proto(n)),
        Some(pb::learner::Kind::Cnn(n)) => LearnerSpec::Cnn(neural_from_proto(n)),
        None => match action_space {
            ActionSpace::Continuous { .. } => LearnerSpec::default(),
            ActionSpace::Discrete { .. } => LearnerSpec::Logistic(LogisticConfig::default()),
        },
    };
    let feature_map = match spec.feature_map.and_then(|f| f.kind) {
        Some(pb::feature_map_spec::Kind::RandomFourier(r)) => FeatureMapSpec::RandomFourier {
            features: r.features as usize,
            bandwidth: r.bandwidth,
            seed: r.seed,
        },
        Some(pb::feature_map_spec::Kind::Identity(_)) | None => FeatureMapSpec::Identity,
    };
    let quota = spec.quota.ok_or_else(|| missing("quota"))?;
    let environment = spec
        .environment
        .filter(|e| !e.name.is_empty())
        .map(|e| EnvSpec {
            name: e.name,
            seed: e.seed,
            horizon: (e.horizon > 0).then_some(e.horizon),
            image: (e.image > 0).then_some(e.image),
        });
    Ok(RunSpec {
        name: spec.name,
        observation_dim: spec.observation_dim,
        action_space,
        algorithm,
        beta,
        learner,
        feature_map,
        quota: Quota {
            episodes: quota.episodes,
            steps: quota.steps,
        },
        iterations: spec.iterations,
        seed: spec.seed,
        environment,
        evaluation_episodes: spec
            .evaluation_episodes
            .unwrap_or(crate::domain::run::DEFAULT_EVALUATION_EPISODES),
        labeling: labeling_from_proto(spec.labeling),
        options,
        ensemble: spec.ensemble,
        online: spec.online,
        irl,
    })
}

pub fn run_spec_to_proto(spec: &RunSpec) -> pb::RunSpec {
    use pb::beta_schedule::Kind as B;
    let beta = match spec.beta {
        BetaSchedule::Constant { beta } => B::Constant(pb::ConstantBeta { beta }),
        BetaSchedule::Exponential { p } => B::Exponential(pb::ExponentialBeta { p }),
        BetaSchedule::FirstThenZero => B::FirstThenZero(pb::FirstThenZero {}),
        BetaSchedule::Linear { iterations } => B::Linear(pb::LinearBeta { iterations }),
    };
    let learner = match &spec.learner {
        LearnerSpec::Ridge { lambda } => pb::learner::Kind::Ridge(pb::RidgeLearner {
            lambda: Some(*lambda),
        }),
        LearnerSpec::Logistic(c) => pb::learner::Kind::Logistic(pb::LogisticLearner {
            l2: Some(c.l2),
            epochs: c.epochs as u32,
            learning_rate: c.learning_rate,
            class_weighted: c.class_weighted,
        }),
        LearnerSpec::Mlp(n) => pb::learner::Kind::Mlp(neural_to_proto(n)),
        LearnerSpec::Cnn(n) => pb::learner::Kind::Cnn(neural_to_proto(n)),
    };
    let feature_map = match spec.feature_map {
        FeatureMapSpec::Identity => pb::feature_map_spec::Kind::Identity(pb::IdentitySpec {}),
        FeatureMapSpec::RandomFourier {
            features,
            bandwidth,
            seed,
        } => pb::feature_map_spec::Kind::RandomFourier(pb::RandomFourierSpec {
            features: features as u32,
            bandwidth,
            seed,
        }),
    };
    pb::RunSpec {
        name: spec.name.clone(),
        observation_dim: spec.observation_dim,
        action_space: Some(action_space_to_proto(&spec.action_space)),
        algorithm: match spec.algorithm {
            Algorithm::Bc => pb::Algorithm::Bc,
            Algorithm::Dagger => pb::Algorithm::Dagger,
            Algorithm::Forward => pb::Algorithm::Forward,
            Algorithm::Smile => pb::Algorithm::Smile,
            Algorithm::HgDagger => pb::Algorithm::HgDagger,
            Algorithm::QueryEfficient => pb::Algorithm::QueryEfficient,
            Algorithm::Dart => pb::Algorithm::Dart,
            Algorithm::Mm => pb::Algorithm::Mm,
            Algorithm::Filter => pb::Algorithm::Filter,
            Algorithm::Guitar => pb::Algorithm::Guitar,
            Algorithm::BcExpert => pb::Algorithm::BcExpert,
            Algorithm::BcMixed => pb::Algorithm::BcMixed,
        } as i32,
        beta: Some(pb::BetaSchedule { kind: Some(beta) }),
        learner: Some(pb::Learner {
            kind: Some(learner),
        }),
        feature_map: Some(pb::FeatureMapSpec {
            kind: Some(feature_map),
        }),
        quota: Some(pb::Quota {
            episodes: spec.quota.episodes,
            steps: spec.quota.steps,
        }),
        iterations: spec.iterations,
        seed: spec.seed,
        environment: spec.environment.as_ref().map(|e| pb::Environment {
            name: e.name.clone(),
            seed: e.seed,
            horizon: e.horizon.unwrap_or(0),
            image: e.image.unwrap_or(0),
        }),
        evaluation_episodes: Some(spec.evaluation_episodes),
        labeling: Some(labeling_to_proto(&spec.labeling)),
        options: Some(pb::AlgorithmOptions {
            smile_alpha: Some(spec.options.smile_alpha),
            forward_steps_per_part: Some(spec.options.forward_steps_per_part),
            query_fraction: Some(spec.options.query_fraction),
            query_window: Some(spec.options.query_window),
            takeover_release: Some(spec.options.takeover_release),
            dart_noise_scale: Some(spec.options.dart_noise_scale),
        }),
        ensemble: spec.ensemble,
        online: spec.online,
        irl: Some(pb::IrlOptions {
            reward_update: match spec.irl.reward_update {
                crate::irl::reward::Update::MirrorDescent => pb::RewardUpdate::MirrorDescent,
                crate::irl::reward::Update::GradientDescent => pb::RewardUpdate::GradientDescent,
            } as i32,
            bound: Some(spec.irl.bound),
            learning_rate: Some(spec.irl.learning_rate),
            expert_weight: spec.irl.expert_weight,
            reward_class: match spec.irl.reward_class {
                crate::domain::run::RewardClass::Linear => pb::RewardClass::Linear,
                crate::domain::run::RewardClass::Mlp => pb::RewardClass::Mlp,
            } as i32,
            mlp_hidden: spec.irl.mlp_hidden,
            monte_carlo_psdp: spec.irl.rl == crate::domain::run::RlSolver::MonteCarlo,
            psdp_steps_per_part: spec.irl.psdp_steps_per_part,
            ppo: Some(ppo_to_proto(&spec.irl.ppo)),
        }),
    }
}

fn ppo_from_proto(given: pb::PpoOptions) -> crate::irl::ppo::PpoConfig {
    let d = crate::irl::ppo::PpoConfig::default();
    let or = |value: u32, default: u32| if value == 0 { default } else { value };
    crate::irl::ppo::PpoConfig {
        updates: or(given.updates, d.updates),
        steps_per_update: or(given.steps_per_update, d.steps_per_update),
        segment: or(given.segment, d.segment),
        epochs: or(given.epochs, d.epochs),
        minibatch: or(given.minibatch, d.minibatch),
        clip: given.clip.unwrap_or(d.clip),
        learning_rate: given.learning_rate.unwrap_or(d.learning_rate),
        gamma: given.gamma.unwrap_or(d.gamma),
        gae_lambda: given.gae_lambda.unwrap_or(d.gae_lambda),
        hidden: or(given.hidden, d.hidden),
        value_coefficient: given.value_coefficient.unwrap_or(d.value_coefficient),
        entropy_coefficient: given.entropy_coefficient.unwrap_or(d.entropy_coefficient),
    }
}

fn ppo_to_proto(c: &crate::irl::ppo::PpoConfig) -> pb::PpoOptions {
    pb::PpoOptions {
        updates: c.updates,
        steps_per_update: c.steps_per_update,
        segment: c.segment,
        epochs: c.epochs,
        minibatch: c.minibatch,
        clip: Some(c.clip),
        learning_rate: Some(c.learning_rate),
        gamma: Some(c.gamma),
        gae_lambda: Some(c.gae_lambda),
        hidden: c.hidden,
        value_coefficient: Some(c.value_coefficient),
        entropy_coefficient: Some(c.entropy_coefficient),
    }
}

fn neural_from_proto(n: pb::NeuralLearner) -> NeuralConfig {
    let d = NeuralConfig::default();
    NeuralConfig {
        hidden: if n.hidden.is_empty() {
            d.hidden
        } else {
            n.hidden.iter().map(|&h| h as usize).collect()
        },
        epochs: if n.epochs == 0 { d.epochs } else { n.epochs },
        batch_size: if n.batch_size == 0 {
            d.batch_size
        } else {
            n.batch_size as usize
        },
        learning_rate: if n.learning_rate == 0.0 {
            d.learning_rate
        } else {
            n.learning_rate
        },
        class_weighted: n.class_weighted,
        image_height: n.image_height as usize,
        image_width: n.image_width as usize,
    }
}

fn neural_to_proto(n: &NeuralConfig) -> pb::NeuralLearner {
    pb::NeuralLearner {
        hidden: n.hidden.iter().map(|&h| h as u32).collect(),
        epochs: n.epochs,
        batch_size: n.batch_size as u32,
        learning_rate: n.learning_rate,
        class_weighted: n.class_weighted,
        image_height: n.image_height as u32,
        image_width: n.image_width as u32,
    }
}

fn labeling_from_proto(labeling: Option<pb::Labeling>) -> Labeling {
    let labeling = labeling.unwrap_or_default();
    Labeling {
        expert: match pb::ExpertKind::try_from(labeling.expert) {
            Ok(pb::ExpertKind::Human) => ExpertKind::Human,
            Ok(pb::ExpertKind::Webhook) => ExpertKind::Webhook,
            _ => ExpertKind::Worker,
        },
        order: match pb::QueueOrder::try_from(labeling.order) {
            Ok(pb::QueueOrder::MostUncertainFirst) => QueueOrder::MostUncertainFirst,
            _ => QueueOrder::OldestFirst,
        },
        budget_per_iteration: labeling.budget_per_iteration,
        fit_deadline_seconds: labeling.fit_deadline_seconds,
        webhook: labeling.webhook.map(|hook| WebhookSpec {
            url: hook.url,
            batch: if hook.batch == 0 { 64 } else { hook.batch },
            timeout_ms: if hook.timeout_ms == 0 {
                10_000
            } else {
                hook.timeout_ms
            },
        }),
    }
}

fn labeling_to_proto(labeling: &Labeling) -> pb::Labeling {
    pb::Labeling {
        expert: match labeling.expert {
            ExpertKind::Worker => pb::ExpertKind::Worker,
            ExpertKind::Human => pb::ExpertKind::Human,
            ExpertKind::Webhook => pb::ExpertKind::Webhook,
        } as i32,
        order: match labeling.order {
            QueueOrder::OldestFirst => pb::QueueOrder::OldestFirst,
            QueueOrder::MostUncertainFirst => pb::QueueOrder::MostUncertainFirst,
        } as i32,
        budget_per_iteration: labeling.budget_per_iteration,
        fit_deadline_seconds: labeling.fit_deadline_seconds,
        webhook: labeling.webhook.as_ref().map(|hook| pb::Webhook {
            url: hook.url.clone(),
            batch: hook.batch,
            timeout_ms: hook.timeout_ms,
        }),
    }
}

pub fn status_to_proto(status: RunStatus) -> pb::RunStatus {
    match status {
        RunStatus::Collecting => pb::RunStatus::Collecting,
        RunStatus::Fitting => pb::RunStatus::Fitting,
        RunStatus::Completed => pb::RunStatus::Completed,
    }
}

pub fn evaluation_to_proto(e: &Evaluation) -> pb::Evaluation {
    pb::Evaluation {
        episodes: e.episodes,
        mean_return: e.mean_return,
        falls_per_lap: e.falls_per_lap,
        laps: e.laps,
        mean_steps: e.mean_steps,
    }
}

fn iteration_to_proto(s: &IterationSummary) -> pb::IterationSummary {
    pb::IterationSummary {
        iteration: s.iteration,
        beta: s.beta,
        steps: s.steps,
        labeled_steps: s.labeled_steps,
        dataset_size: s.dataset_size,
        policy_version: s.policy_version,
        fit_seconds: s.fit_seconds,
        evaluation: s.evaluation.as_ref().map(evaluation_to_proto),
        takeovers: s.takeovers,
    }
}

pub fn run_to_proto(run: &Run) -> pb::Run {
    pb::Run {
        id: run.id.clone(),
        spec: Some(run_spec_to_proto(&run.spec)),
        status: status_to_proto(run.status) as i32,
        iteration: run.iteration,
        policy_version: run.policy_version,
        beta: run.beta,
        steps: run.steps,
        labeled_steps: run.labeled_steps,
        episodes: run.episodes,
        iterations: run.iterations.iter().map(iteration_to_proto).collect(),
        best_version: run.best_version,
        created_at_ms: run.created_at_ms,
    }
}

/// A step as the run's spec reads it; field errors name the field inside the step.
pub fn step_from_proto(step: pb::Step, space: &ActionSpace) -> Result<Step, FieldError> {
    let executed = step
        .executed_action
        .ok_or_else(|| missing("executed_action"))?;
    let read =
        |a: &pb::Action, field: &str| action_from_proto(a, space).map_err(|e| e.within(field));
    Ok(Step {
        episode: step.episode,
        t: step.t,
        executed_action: read(&executed, "executed_action")?,
        learner_action: step
            .learner_action
            .as_ref()
            .map(|a| read(a, "learner_action"))
            .transpose()?,
        expert_label: step
            .expert_label
            .as_ref()
            .map(|a| read(a, "expert_label"))
            .transpose()?,
        observation: step.observation,
        reward: step.reward,
        done: step.done,
        policy_version: step.policy_version,
        beta: step.beta,
        expert_executed: step.expert_executed,
        simulator_state: step.simulator_state,
        aggregate: step.aggregate.unwrap_or(true),
        takeover: step.takeover,
    })
}

pub fn step_to_proto(step: &Step) -> pb::Step {
    pb::Step {
        episode: step.episode,
        t: step.t,
        observation: step.observation.clone(),
        executed_action: Some(action_to_proto(&step.executed_action)),
        learner_action: step.learner_action.as_ref().map(action_to_proto),
        expert_label: step.expert_label.as_ref().map(action_to_proto),
        reward: step.reward,
        done: step.done,
        policy_version: step.policy_version,
        beta: step.beta,
        expert_executed: step.expert_executed,
        simulator_state: step.simulator_state.clone(),
        aggregate: (!step.aggregate).then_some(false),
        takeover: step.takeover,
    }
}

fn feature_map_to_proto(map: &FeatureMap) -> pb::FeatureMap {
    let kind = match map.random_fourier_parts() {
        None => pb::feature_map::Kind::Identity(pb::IdentityFeatures {}),
        Some((omega, phase, scale)) => {
            pb::feature_map::Kind::RandomFourier(pb::RandomFourierFeatures {
                features: phase.len() as u32,
                omega: omega.to_vec(),
                phase: phase.to_vec(),
                scale,
            })
        }
    };
    pb::FeatureMap {
        input_dim: map.input_dim() as u32,
        kind: Some(kind),
    }
}

fn linear_part_to_proto(policy: &LinearPolicy) -> pb::LinearPart {
    let (rows, cols) = policy.weights.shape();
    let mut weights = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            weights.push(policy.weights[(r, c)]);
        }
    }
    pb::LinearPart {
        feature_map: Some(feature_map_to_proto(&policy.feature_map)),
        outputs: rows as u32,
        features: cols as u32,
        weights,
    }
}

fn dense_to_proto(layer: &Dense) -> pb::DenseLayer {
    pb::DenseLayer {
        inputs: layer.inputs() as u32,
        outputs: layer.outputs() as u32,
        weights: layer.weights_row_major(),
        bias: layer.bias().iter().copied().collect(),
    }
}

fn dense_from_proto(layer: Option<pb::DenseLayer>, field: &str) -> Result<Dense, FieldError> {
    let layer = layer.ok_or_else(|| missing(field))?;
    Dense::from_row_major(
        layer.outputs as usize,
        layer.inputs as usize,
        &layer.weights,
        &layer.bias,
    )
    .map_err(|e| FieldError::new(field, e.to_string()))
}

fn part_to_proto(part: &Part) -> pb::PolicyPart {
    let kind = match part {
        Part::Linear(p) => pb::policy_part::Kind::Linear(linear_part_to_proto(p)),
        Part::Mlp(m) => pb::policy_part::Kind::Mlp(mlp_to_proto(m)),
        Part::Beta(b) => pb::policy_part::Kind::Beta(pb::BetaPart {
            network: Some(mlp_to_proto(b.network())),
            low: b.low().to_vec(),
            high: b.high().to_vec(),
        }),
        Part::Cnn(c) => {
            let config = c.config();
            pb::policy_part::Kind::Cnn(pb::CnnPart {
                height: config.height as u32,
                width: config.width as u32,
                extra: config.extra as u32,
                kernels: config.kernels.iter().map(|&k| k as u32).collect(),
                strides: config.strides.iter().map(|&s| s as u32).collect(),
                conv: c.conv_layers().iter().map(dense_to_proto).collect(),
                hidden: Some(dense_to_proto(c.hidden_layer())),
                output: Some(dense_to_proto(c.output_layer())),
                extra_mean: c.extra_mean().to_vec(),
                extra_scale: c.extra_scale().to_vec(),
            })
        }
    };
    pb::PolicyPart { kind: Some(kind) }
}

fn mlp_to_proto(m: &Mlp) -> pb::MlpPart {
    pb::MlpPart {
        layers: m.layers().iter().map(dense_to_proto).collect(),
        input_mean: m.input_mean().to_vec(),
        input_scale: m.input_scale().to_vec(),
    }
}

fn beta_from_proto(part: pb::BetaPart) -> Result<BetaPolicy, FieldError> {
    if part.low.is_empty() {
        return Err(missing("low"));
    }
    if part.high.len() != part.low.len() {
        return Err(FieldError::new(
            "high",
            format!(
                "has {} values, one per low ({})",
                part.high.len(),
                part.low.len()
            ),
        ));
    }
    if let Some(j) = (0..part.low.len()).find(|&j| {
        let (lo, hi) = (part.low[j], part.high[j]);
        !(lo.is_finite() && hi.is_finite() && lo < hi)
    }) {
        return Err(FieldError::new(
            format!("high[{j}]"),
            "the bounds must be finite with low < high",
        ));
    }
    let network = part.network.ok_or_else(|| missing("network"))?;
    let network = mlp_from_proto(network).map_err(|e| e.within("network"))?;
    BetaPolicy::from_parts(network, part.low, part.high)
        .map_err(|e| FieldError::new("network.layers", e.to_string()))
}

fn mlp_from_proto(part: pb::MlpPart) -> Result<Mlp, FieldError> {
    let layers = part
        .layers
        .into_iter()
        .enumerate()
        .map(|(k, layer)| dense_from_proto(Some(layer), &format!("layers[{k}]")))
        .collect::<Result<Vec<_>, _>>()?;
    Mlp::from_layers(layers, part.input_mean, part.input_scale)
        .map_err(|e| FieldError::new("layers", e.to_string()))
}

fn cnn_from_proto(part: pb::CnnPart) -> Result<Cnn, FieldError> {
    let pair = |values: &[u32], field: &str| -> Result<[usize; 2], FieldError> {
        match values {
            [a, b] => Ok([*a as usize, *b as usize]),
            _ => Err(FieldError::new(
                field,
                "must have 2 values, one per convolution",
            )),
        }
    };
    let mut conv = part.conv.into_iter();
    let first = dense_from_proto(conv.next(), "conv[0]")?;
    let second = dense_from_proto(conv.next(), "conv[1]")?;
    let hidden = dense_from_proto(part.hidden, "hidden")?;
    let output = dense_from_proto(part.output, "output")?;
    let config = CnnConfig {
        height: part.height as usize,
        width: part.width as usize,
        extra: part.extra as usize,
        channels: [first.outputs(), second.outputs()],
        kernels: pair(&part.kernels, "kernels")?,
        strides: pair(&part.strides, "strides")?,
        dense: hidden.outputs(),
    };
    Cnn::from_parts(
        config,
        [first, second],
        hidden,
        output,
        part.extra_mean,
        part.extra_scale,
    )
    .map_err(|e| FieldError::new("conv", e.to_string()))
}

/// The documented, evaluatable policy message.
pub fn policy_to_proto(run_id: &str, published: &PublishedPolicy) -> pb::Policy {
    let policy = &published.policy;
    let (structure, mixture_weights, steps_per_part) = match &policy.structure {
        Structure::Single => (pb::PolicyStructure::Single, Vec::new(), 0),
        Structure::Ensemble => (pb::PolicyStructure::Ensemble, Vec::new(), 0),
        Structure::Mixture { weights } => (pb::PolicyStructure::Mixture, weights.clone(), 0),
        Structure::PerTimestep { steps_per_part } => (
            pb::PolicyStructure::PerTimestep,
            Vec::new(),
            *steps_per_part,
        ),
    };
    // A single linear policy is also spelled out in the top-level fields.
    let top = match (&policy.structure, policy.parts.as_slice()) {
        (Structure::Single, [Part::Linear(p)]) => linear_part_to_proto(p),
        _ => pb::LinearPart::default(),
    };
    pb::Policy {
        run_id: run_id.to_string(),
        version: published.meta.version,
        feature_map: top.feature_map,
        outputs: top.outputs,
        features: top.features,
        weights: top.weights,
        action_space: Some(action_space_to_proto(&policy.action_space)),
        trained_after_iteration: published.meta.trained_after_iteration,
        dataset_size: published.meta.dataset_size,
        evaluation: published.meta.evaluation.as_ref().map(evaluation_to_proto),
        created_at_ms: published.meta.created_at_ms,
        structure: structure as i32,
        parts: policy.parts.iter().map(part_to_proto).collect(),
        mixture_weights,
        steps_per_part,
        expert_noise: match &policy.expert_noise {
            None => Vec::new(),
            Some(ExpertNoise::Gaussian { covariance }) => covariance.clone(),
            Some(ExpertNoise::RandomAction { probability }) => vec![*probability],
        },
    }
}

fn linear_part_from_proto(
    part: pb::LinearPart,
    space: &ActionSpace,
) -> Result<LinearPolicy, FieldError> {
    let map = part.feature_map.ok_or_else(|| missing("feature_map"))?;
    let input_dim = map.input_dim as usize;
    let feature_map = match map.kind {
        Some(pb::feature_map::Kind::RandomFourier(r)) => {
            FeatureMap::from_random_fourier_parts(input_dim, r.omega, r.phase, r.scale)
                .map_err(|e| FieldError::new("feature_map", e.to_string()))?
        }
        Some(pb::feature_map::Kind::Identity(_)) | None => {
            FeatureMap::new(&FeatureMapSpec::Identity, input_dim)
                .map_err(|e| FieldError::new("feature_map", e.to_string()))?
        }
    };
    let (rows, cols) = (part.outputs as usize, part.features as usize);
    if rows.checked_mul(cols) != Some(part.weights.len()) {
        return Err(FieldError::new(
            "weights",
            format!(
                "has {} values, not outputs x features = {rows} x {cols}",
                part.weights.len()
            ),
        ));
    }
    let weights = nalgebra::DMatrix::from_row_slice(rows, cols, &part.weights);
    LinearPolicy::new(feature_map, weights, space.clone())
        .map_err(|e| FieldError::new("weights", e.to_string()))
}

/// Reads a policy message back into an evaluatable policy (used by workers).
pub fn policy_from_proto(policy: pb::Policy) -> Result<Policy, FieldError> {
    let space =
        action_space_from_proto(policy.action_space).map_err(|e| e.within("action_space"))?;
    if policy.parts.is_empty() {
        // The top-level fields alone: one linear policy.
        let part = linear_part_from_proto(
            pb::LinearPart {
                feature_map: policy.feature_map,
                outputs: policy.outputs,
                features: policy.features,
                weights: policy.weights,
            },
            &space,
        )?;
        return Ok(Policy::linear(part));
    }
    let mut parts = Vec::with_capacity(policy.parts.len());
    for (j, part) in policy.parts.into_iter().enumerate() {
        let part = match part.kind {
            Some(pb::policy_part::Kind::Linear(p)) => Part::Linear(
                linear_part_from_proto(p, &space).map_err(|e| e.within(&format!("parts[{j}]")))?,
            ),
            Some(pb::policy_part::Kind::Mlp(p)) => {
                Part::Mlp(mlp_from_proto(p).map_err(|e| e.within(&format!("parts[{j}]")))?)
            }
            Some(pb::policy_part::Kind::Beta(p)) => {
                Part::Beta(beta_from_proto(p).map_err(|e| e.within(&format!("parts[{j}]")))?)
            }
            Some(pb::policy_part::Kind::Cnn(p)) => Part::Cnn(Box::new(
                cnn_from_proto(p).map_err(|e| e.within(&format!("parts[{j}]")))?,
            )),
            None => return Err(missing(&format!("parts[{j}].kind"))),
        };
        parts.push(part);
    }
    let structure = match pb::PolicyStructure::try_from(policy.structure) {
        Ok(pb::PolicyStructure::Ensemble) => Structure::Ensemble,
        Ok(pb::PolicyStructure::Mixture) => Structure::Mixture {
            weights: policy.mixture_weights,
        },
        Ok(pb::PolicyStructure::PerTimestep) => Structure::PerTimestep {
            steps_per_part: policy.steps_per_part,
        },
        _ => Structure::Single,
    };
    let expert_noise = match (&space, policy.expert_noise.as_slice()) {
        (_, []) => None,
        (ActionSpace::Discrete { .. }, [p]) => Some(ExpertNoise::RandomAction { probability: *p }),
        (ActionSpace::Continuous { low, .. }, values) if values.len() == low.len().pow(2) => {
            Some(ExpertNoise::Gaussian {
                covariance: values.to_vec(),
            })
        }
        (_, values) => {
            return Err(FieldError::new(
                "expert_noise",
                format!(
                    "{} values fit neither a k x k covariance nor one probability",
                    values.len()
                ),
            ))
        }
    };
    Policy::new(structure, parts, space, expert_noise)
        .map_err(|e| FieldError::new("parts", e.to_string()))
}
