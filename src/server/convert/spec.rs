//! A run spec on the wire and in the domain: `RunSpec::try_from(pb::RunSpec)` reads a client's
//! spec (unset fields take their documented defaults, an unknown enum value is refused naming
//! its field), `pb::RunSpec::from(&RunSpec)` writes one back with every default spelled out.
//! Whether the spec as a whole makes sense is `RunSpec::validate`'s to say, not this file's.

use super::{action_space_from_proto, action_space_to_proto, enum_field, missing};
use crate::domain::learner::{DEFAULT_RIDGE_LAMBDA, POLYNOMIAL_DEGREE};
use crate::domain::{
    ActionSpace, Algorithm, AlgorithmOptions, BetaSchedule, ControlLost, ConvLayerSpec, EnvSpec,
    EvaluationSource, ExpertKind, FeatureMapSpec, FieldError, IrlOptions, Labeling, LateAction,
    LearnerSpec, LiveSpec, LogisticConfig, NeuralConfig, PpoConfig, QueueOrder, Quota, RewardClass,
    RewardUpdate, RlSolver, RunSpec, Validation, ValidationGoal, WebhookSpec,
};
use crate::proto as pb;

impl TryFrom<pb::RunSpec> for RunSpec {
    type Error = FieldError;

    fn try_from(spec: pb::RunSpec) -> Result<Self, FieldError> {
        let action_space =
            action_space_from_proto(spec.action_space).map_err(|e| e.within("action_space"))?;
        let algorithm = algorithm_from_proto(spec.algorithm)?;
        let irl = irl_from_proto(spec.irl.unwrap_or_default()).map_err(|e| e.within("irl"))?;
        let learner = learner_from_proto(spec.learner, &action_space, spec.seed);
        let quota = spec.quota.ok_or_else(|| missing("quota"))?;
        Ok(RunSpec {
            name: spec.name,
            observation_dim: spec.observation_dim,
            action_space,
            algorithm,
            beta: beta_from_proto(spec.beta),
            learner,
            feature_map: feature_map_from_proto(spec.feature_map),
            quota: Quota {
                episodes: quota.episodes,
                steps: quota.steps,
            },
            iterations: spec.iterations,
            seed: spec.seed,
            environment: spec
                .environment
                .filter(|e| !e.name.is_empty())
                .map(|e| EnvSpec {
                    name: e.name,
                    seed: e.seed,
                    horizon: (e.horizon > 0).then_some(e.horizon),
                    image: (e.image > 0).then_some(e.image),
                }),
            evaluation_episodes: spec.evaluation_episodes,
            labeling: labeling_from_proto(spec.labeling.unwrap_or_default())
                .map_err(|e| e.within("labeling"))?,
            options: options_from_proto(spec.options.unwrap_or_default()),
            ensemble: spec.ensemble,
            online: spec.online,
            irl,
            validation: validation_from_proto(spec.validation.unwrap_or_default())
                .map_err(|e| e.within("validation"))?,
            action_names: spec.action_names,
            observation_names: spec.observation_names,
            live: spec
                .live
                .map(live_from_proto)
                .transpose()
                .map_err(|e| e.within("live"))?,
        })
    }
}

impl From<&RunSpec> for pb::RunSpec {
    fn from(spec: &RunSpec) -> Self {
        pb::RunSpec {
            name: spec.name.clone(),
            observation_dim: spec.observation_dim,
            action_space: Some(action_space_to_proto(&spec.action_space)),
            algorithm: algorithm_to_proto(spec.algorithm) as i32,
            beta: Some(beta_to_proto(&spec.beta)),
            learner: Some(learner_to_proto(&spec.learner)),
            feature_map: Some(feature_map_to_proto(&spec.feature_map)),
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
            evaluation_episodes: spec.evaluation_episodes,
            labeling: Some(labeling_to_proto(&spec.labeling)),
            options: Some(options_to_proto(&spec.options)),
            ensemble: spec.ensemble,
            online: spec.online,
            irl: Some(irl_to_proto(&spec.irl)),
            validation: Some(validation_to_proto(&spec.validation)),
            action_names: spec.action_names.clone(),
            observation_names: spec.observation_names.clone(),
            live: spec.live.as_ref().map(live_to_proto),
        }
    }
}

/// A live spec as the client sent it; unknown enum values are refused naming their field
/// (relative to `live`).
fn live_from_proto(live: pb::LiveSpec) -> Result<LiveSpec, FieldError> {
    let late_action = match enum_field::<pb::LateAction>(live.late_action, "late_action")? {
        pb::LateAction::Unspecified | pb::LateAction::Hold => LateAction::Hold,
        pb::LateAction::Pause => LateAction::Pause,
    };
    let control_lost = match enum_field::<pb::ControlLost>(live.control_lost, "control_lost")? {
        pb::ControlLost::Unspecified | pb::ControlLost::Learner => ControlLost::Learner,
        pb::ControlLost::Pause => ControlLost::Pause,
    };
    Ok(LiveSpec {
        frames_per_second: live.frames_per_second,
        late_action,
        late_after_ms: live.late_after_ms,
        control_lost,
        help_uncertainty: live.help_uncertainty,
        help_timeout_seconds: live.help_timeout_seconds,
    })
}

/// A live spec with its defaults spelled out.
pub fn live_to_proto(live: &LiveSpec) -> pb::LiveSpec {
    pb::LiveSpec {
        frames_per_second: Some(live.fps()),
        late_action: late_action_to_proto(live.late_action) as i32,
        late_after_ms: Some(live.late_after_ms()),
        control_lost: control_lost_to_proto(live.control_lost) as i32,
        help_uncertainty: live.help_uncertainty,
        help_timeout_seconds: Some(live.help_timeout_seconds()),
    }
}

pub fn late_action_to_proto(late: LateAction) -> pb::LateAction {
    match late {
        LateAction::Hold => pb::LateAction::Hold,
        LateAction::Pause => pb::LateAction::Pause,
    }
}

pub fn control_lost_to_proto(lost: ControlLost) -> pb::ControlLost {
    match lost {
        ControlLost::Learner => pb::ControlLost::Learner,
        ControlLost::Pause => pb::ControlLost::Pause,
    }
}

fn validation_from_proto(v: pb::Validation) -> Result<Validation, FieldError> {
    let source = match enum_field::<pb::ValidationSource>(v.source, "source")? {
        pb::ValidationSource::Unspecified => None,
        pb::ValidationSource::Server => Some(EvaluationSource::Server),
        pb::ValidationSource::Workers => Some(EvaluationSource::Workers),
    };
    let goal = match enum_field::<pb::ValidationGoal>(v.goal, "goal")? {
        pb::ValidationGoal::Unspecified | pb::ValidationGoal::Maximize => ValidationGoal::Maximize,
        pb::ValidationGoal::Minimize => ValidationGoal::Minimize,
    };
    Ok(Validation {
        source,
        metric: (!v.metric.is_empty()).then_some(v.metric),
        goal,
        max_episodes: v.max_episodes,
        race_episodes: v.race_episodes,
    })
}

fn validation_to_proto(v: &Validation) -> pb::Validation {
    pb::Validation {
        source: match v.source {
            None => pb::ValidationSource::Unspecified,
            Some(EvaluationSource::Server) => pb::ValidationSource::Server,
            Some(EvaluationSource::Workers) => pb::ValidationSource::Workers,
        } as i32,
        metric: v.metric.clone().unwrap_or_default(),
        max_episodes: v.max_episodes,
        race_episodes: v.race_episodes,
        goal: match v.goal {
            ValidationGoal::Maximize => pb::ValidationGoal::Maximize,
            ValidationGoal::Minimize => pb::ValidationGoal::Minimize,
        } as i32,
    }
}

fn algorithm_from_proto(value: i32) -> Result<Algorithm, FieldError> {
    let unset = || {
        FieldError::new(
            "algorithm",
            "set one of ALGORITHM_BC, _DAGGER, _FORWARD, _SMILE, _HG_DAGGER, _QUERY_EFFICIENT, _DART, _MM, _FILTER, _GUITAR, _BC_EXPERT, _BC_MIXED",
        )
    };
    Ok(
        match enum_field::<pb::Algorithm>(value, "algorithm").map_err(|_| unset())? {
            pb::Algorithm::Unspecified => return Err(unset()),
            pb::Algorithm::Bc => Algorithm::Bc,
            pb::Algorithm::Dagger => Algorithm::Dagger,
            pb::Algorithm::Forward => Algorithm::Forward,
            pb::Algorithm::Smile => Algorithm::Smile,
            pb::Algorithm::HgDagger => Algorithm::HgDagger,
            pb::Algorithm::QueryEfficient => Algorithm::QueryEfficient,
            pb::Algorithm::Dart => Algorithm::Dart,
            pb::Algorithm::Mm => Algorithm::Mm,
            pb::Algorithm::Filter => Algorithm::Filter,
            pb::Algorithm::Guitar => Algorithm::Guitar,
            pb::Algorithm::BcExpert => Algorithm::BcExpert,
            pb::Algorithm::BcMixed => Algorithm::BcMixed,
        },
    )
}

fn algorithm_to_proto(algorithm: Algorithm) -> pb::Algorithm {
    match algorithm {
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
    }
}

fn beta_from_proto(beta: Option<pb::BetaSchedule>) -> BetaSchedule {
    match beta.and_then(|b| b.kind) {
        Some(pb::beta_schedule::Kind::Constant(c)) => BetaSchedule::Constant { beta: c.beta },
        Some(pb::beta_schedule::Kind::Exponential(e)) => BetaSchedule::Exponential { p: e.p },
        Some(pb::beta_schedule::Kind::Linear(l)) => BetaSchedule::Linear {
            iterations: l.iterations,
        },
        Some(pb::beta_schedule::Kind::FirstThenZero(_)) | None => BetaSchedule::FirstThenZero,
    }
}

fn beta_to_proto(beta: &BetaSchedule) -> pb::BetaSchedule {
    use pb::beta_schedule::Kind as B;
    let kind = match *beta {
        BetaSchedule::Constant { beta } => B::Constant(pb::ConstantBeta { beta }),
        BetaSchedule::Exponential { p } => B::Exponential(pb::ExponentialBeta { p }),
        BetaSchedule::FirstThenZero => B::FirstThenZero(pb::FirstThenZero {}),
        BetaSchedule::Linear { iterations } => B::Linear(pb::LinearBeta { iterations }),
    };
    pb::BetaSchedule { kind: Some(kind) }
}

/// The learner a client names; none named is the natural one for the action space.
fn learner_from_proto(
    learner: Option<pb::Learner>,
    action_space: &ActionSpace,
    seed: u64,
) -> LearnerSpec {
    match learner.and_then(|l| l.kind) {
        Some(pb::learner::Kind::Ridge(r)) => LearnerSpec::Ridge {
            lambda: r.lambda.unwrap_or(DEFAULT_RIDGE_LAMBDA),
            standardize: r.standardize,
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
                seed,
                class_weighted: l.class_weighted,
                standardize: l.standardize,
            })
        }
        Some(pb::learner::Kind::Mlp(n)) => LearnerSpec::Mlp(neural_from_proto(n)),
        Some(pb::learner::Kind::Cnn(n)) => LearnerSpec::Cnn(neural_from_proto(n)),
        None => LearnerSpec::natural_for(action_space),
    }
}

fn learner_to_proto(learner: &LearnerSpec) -> pb::Learner {
    let kind = match learner {
        LearnerSpec::Ridge {
            lambda,
            standardize,
        } => pb::learner::Kind::Ridge(pb::RidgeLearner {
            lambda: Some(*lambda),
            standardize: *standardize,
        }),
        LearnerSpec::Logistic(c) => pb::learner::Kind::Logistic(pb::LogisticLearner {
            l2: Some(c.l2),
            epochs: c.epochs as u32,
            learning_rate: c.learning_rate,
            class_weighted: c.class_weighted,
            standardize: c.standardize,
        }),
        LearnerSpec::Mlp(n) => pb::learner::Kind::Mlp(neural_to_proto(n)),
        LearnerSpec::Cnn(n) => pb::learner::Kind::Cnn(neural_to_proto(n)),
    };
    pb::Learner { kind: Some(kind) }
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
        image_channels: n.image_channels as usize,
        frame_stack: n.frame_stack as usize,
        conv: n
            .conv
            .iter()
            .map(|c| ConvLayerSpec {
                filters: c.filters as usize,
                kernel: c.kernel as usize,
                stride: c.stride as usize,
            })
            .collect(),
        dense: n.dense.iter().map(|&d| d as usize).collect(),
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
        image_channels: n.image_channels as u32,
        frame_stack: n.frame_stack as u32,
        conv: n
            .conv
            .iter()
            .map(|c| pb::ConvLayer {
                filters: c.filters as u32,
                kernel: c.kernel as u32,
                stride: c.stride as u32,
            })
            .collect(),
        dense: n.dense.iter().map(|&d| d as u32).collect(),
    }
}

fn feature_map_from_proto(map: Option<pb::FeatureMapSpec>) -> FeatureMapSpec {
    match map.and_then(|f| f.kind) {
        Some(pb::feature_map_spec::Kind::RandomFourier(r)) => FeatureMapSpec::RandomFourier {
            features: r.features as usize,
            bandwidth: r.bandwidth,
            seed: r.seed,
        },
        Some(pb::feature_map_spec::Kind::Polynomial(p)) => FeatureMapSpec::Polynomial {
            degree: if p.degree == 0 {
                POLYNOMIAL_DEGREE
            } else {
                p.degree
            },
        },
        Some(pb::feature_map_spec::Kind::Identity(_)) | None => FeatureMapSpec::Identity,
    }
}

fn feature_map_to_proto(map: &FeatureMapSpec) -> pb::FeatureMapSpec {
    let kind = match *map {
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
        FeatureMapSpec::Polynomial { degree } => {
            pb::feature_map_spec::Kind::Polynomial(pb::PolynomialSpec { degree })
        }
    };
    pb::FeatureMapSpec { kind: Some(kind) }
}

fn options_from_proto(given: pb::AlgorithmOptions) -> AlgorithmOptions {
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
}

fn options_to_proto(options: &AlgorithmOptions) -> pb::AlgorithmOptions {
    pb::AlgorithmOptions {
        smile_alpha: Some(options.smile_alpha),
        forward_steps_per_part: Some(options.forward_steps_per_part),
        query_fraction: Some(options.query_fraction),
        query_window: Some(options.query_window),
        takeover_release: Some(options.takeover_release),
        dart_noise_scale: Some(options.dart_noise_scale),
    }
}

/// The reward player's and the RL player's settings; field errors are relative to `irl`.
fn irl_from_proto(given: pb::IrlOptions) -> Result<IrlOptions, FieldError> {
    let d = IrlOptions::default();
    let reward_update = match enum_field::<pb::RewardUpdate>(given.reward_update, "reward_update")?
    {
        pb::RewardUpdate::GradientDescent => RewardUpdate::GradientDescent,
        pb::RewardUpdate::MirrorDescent | pb::RewardUpdate::Unspecified => {
            RewardUpdate::MirrorDescent
        }
    };
    let reward_class = match enum_field::<pb::RewardClass>(given.reward_class, "reward_class")? {
        pb::RewardClass::Mlp => RewardClass::Mlp,
        pb::RewardClass::Linear | pb::RewardClass::Unspecified => RewardClass::Linear,
    };
    Ok(IrlOptions {
        reward_update,
        bound: given.bound.unwrap_or(d.bound),
        learning_rate: given.learning_rate.unwrap_or(d.learning_rate),
        expert_weight: given.expert_weight,
        reward_class,
        mlp_hidden: if given.mlp_hidden == 0 {
            d.mlp_hidden
        } else {
            given.mlp_hidden
        },
        rl: if given.monte_carlo_psdp {
            RlSolver::MonteCarlo
        } else {
            RlSolver::Auto
        },
        psdp_steps_per_part: given.psdp_steps_per_part,
        ppo: ppo_from_proto(given.ppo.unwrap_or_default()),
    })
}

fn irl_to_proto(irl: &IrlOptions) -> pb::IrlOptions {
    pb::IrlOptions {
        reward_update: match irl.reward_update {
            RewardUpdate::MirrorDescent => pb::RewardUpdate::MirrorDescent,
            RewardUpdate::GradientDescent => pb::RewardUpdate::GradientDescent,
        } as i32,
        bound: Some(irl.bound),
        learning_rate: Some(irl.learning_rate),
        expert_weight: irl.expert_weight,
        reward_class: match irl.reward_class {
            RewardClass::Linear => pb::RewardClass::Linear,
            RewardClass::Mlp => pb::RewardClass::Mlp,
        } as i32,
        mlp_hidden: irl.mlp_hidden,
        monte_carlo_psdp: irl.rl == RlSolver::MonteCarlo,
        psdp_steps_per_part: irl.psdp_steps_per_part,
        ppo: Some(ppo_to_proto(&irl.ppo)),
    }
}

fn ppo_from_proto(given: pb::PpoOptions) -> PpoConfig {
    let d = PpoConfig::default();
    let or = |value: u32, default: u32| if value == 0 { default } else { value };
    PpoConfig {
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

fn ppo_to_proto(c: &PpoConfig) -> pb::PpoOptions {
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

/// Where labels come from; unset enums take their defaults (the workers' expert, oldest
/// first), unknown ones are refused. Field errors are relative to `labeling`.
fn labeling_from_proto(labeling: pb::Labeling) -> Result<Labeling, FieldError> {
    let expert = match enum_field::<pb::ExpertKind>(labeling.expert, "expert")? {
        pb::ExpertKind::Human => ExpertKind::Human,
        pb::ExpertKind::Webhook => ExpertKind::Webhook,
        pb::ExpertKind::Worker | pb::ExpertKind::Unspecified => ExpertKind::Worker,
    };
    let order = match enum_field::<pb::QueueOrder>(labeling.order, "order")? {
        pb::QueueOrder::MostUncertainFirst => QueueOrder::MostUncertainFirst,
        pb::QueueOrder::OldestFirst | pb::QueueOrder::Unspecified => QueueOrder::OldestFirst,
    };
    Ok(Labeling {
        expert,
        order,
        budget_per_iteration: labeling.budget_per_iteration,
        fit_deadline_seconds: labeling.fit_deadline_seconds,
        local_expert: labeling.local_expert,
        keep_frames: labeling.keep_frames,
        webhook: labeling.webhook.map(|hook| WebhookSpec {
            url: hook.url,
            batch: if hook.batch == 0 { 64 } else { hook.batch },
            timeout_ms: if hook.timeout_ms == 0 {
                10_000
            } else {
                hook.timeout_ms
            },
        }),
    })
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
        local_expert: labeling.local_expert,
        keep_frames: labeling.keep_frames,
        webhook: labeling.webhook.as_ref().map(|hook| pb::Webhook {
            url: hook.url.clone(),
            batch: hook.batch,
            timeout_ms: hook.timeout_ms,
        }),
    }
}
