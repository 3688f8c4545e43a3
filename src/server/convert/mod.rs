//! Wire ↔ domain conversions. Every message from the wire becomes a domain value here or an
//! INVALID_ARGUMENT naming the field; nothing unchecked goes further in.
//!
//! | file | what converts |
//! | --- | --- |
//! | `mod.rs` | actions and action spaces, steps, runs and their iterations, the shared rules |
//! | [`spec`] | `RunSpec` both ways (`TryFrom<pb::RunSpec>`, `From<&RunSpec>`) |
//! | [`policy`] | a published policy both ways, every part kind |

mod policy;
mod spec;

pub use policy::policy_to_proto;
pub use spec::{control_lost_to_proto, late_action_to_proto, live_to_proto};

use crate::domain::{
    observation_from_bytes, observation_to_bytes, Action, ActionSpace, Evaluation,
    EvaluationEpisode, EvaluationRequest, EvaluationSource, FailureCause, Failures, FieldError,
    Frame, IterationSummary, Run, RunStatus, Step,
};
use crate::proto as pb;

fn missing(field: &str) -> FieldError {
    FieldError::new(field, "is required")
}

/// An enum field as its generated type, or an error naming `field` when the value is none of
/// the enum's (a newer client's value, or garbage). The one rule every enum on the wire
/// follows: an unknown value is refused, never read as the default.
pub(crate) fn enum_field<E: TryFrom<i32>>(value: i32, field: &str) -> Result<E, FieldError> {
    E::try_from(value).map_err(|_| {
        let name = std::any::type_name::<E>()
            .rsplit("::")
            .next()
            .unwrap_or("enum");
        FieldError::new(field, format!("{value} is not a value of {name}"))
    })
}

pub fn action_space_from_proto(space: Option<pb::ActionSpace>) -> Result<ActionSpace, FieldError> {
    match space.and_then(|s| s.kind) {
        Some(pb::action_space::Kind::Continuous(c)) => Ok(ActionSpace::Continuous {
            low: c.low,
            high: c.high,
        }),
        Some(pb::action_space::Kind::Discrete(d)) => Ok(ActionSpace::Discrete { n: d.n }),
        Some(pb::action_space::Kind::MultiDiscrete(m)) => {
            Ok(ActionSpace::MultiDiscrete { nvec: m.nvec })
        }
        None => Err(FieldError::new(
            "",
            "set continuous, discrete or multi_discrete",
        )),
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
        ActionSpace::MultiDiscrete { nvec } => {
            pb::action_space::Kind::MultiDiscrete(pb::MultiDiscreteSpace { nvec: nvec.clone() })
        }
    };
    pb::ActionSpace { kind: Some(kind) }
}

/// An action read the way the run's space says: `values` for continuous, `index` for discrete,
/// `indices` for multi-discrete.
pub fn action_from_proto(action: &pb::Action, space: &ActionSpace) -> Result<Action, FieldError> {
    take_action(action.clone(), space)
}

/// [`action_from_proto`] for an action the caller gives away: its values are moved, not copied.
fn take_action(action: pb::Action, space: &ActionSpace) -> Result<Action, FieldError> {
    match space {
        ActionSpace::Continuous { .. } => Ok(Action::Continuous(action.values)),
        ActionSpace::MultiDiscrete { .. } => {
            if !action.values.is_empty() {
                return Err(FieldError::new(
                    "values",
                    "must be empty for a multi-discrete action space; put the action in indices",
                ));
            }
            Ok(Action::MultiDiscrete(action.indices))
        }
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
            ..Default::default()
        },
        Action::Discrete(index) => pb::Action {
            index: *index,
            ..Default::default()
        },
        Action::MultiDiscrete(indices) => pb::Action {
            indices: indices.clone(),
            ..Default::default()
        },
    }
}

pub fn status_to_proto(status: RunStatus) -> pb::RunStatus {
    match status {
        RunStatus::Collecting => pb::RunStatus::Collecting,
        RunStatus::Fitting => pb::RunStatus::Fitting,
        RunStatus::Completed => pb::RunStatus::Completed,
        RunStatus::Failed => pb::RunStatus::Failed,
        RunStatus::Cancelled => pb::RunStatus::Cancelled,
    }
}

fn failures_to_proto(f: &Failures) -> pb::RunFailures {
    pb::RunFailures {
        total: f.total,
        in_a_row: f.in_a_row,
        panics_in_a_row: f.panics_in_a_row,
        last: f.last.as_ref().map(|last| pb::FitFailure {
            iteration: last.iteration,
            cause: match last.cause {
                FailureCause::Panic => pb::FailureCause::Panic,
                FailureCause::Error => pb::FailureCause::Error,
            } as i32,
            message: last.message.clone(),
            at_ms: last.at_ms,
            retry_at_ms: last.retry_at_ms.unwrap_or(0),
        }),
    }
}

pub fn evaluation_to_proto(e: &Evaluation) -> pb::Evaluation {
    pb::Evaluation {
        episodes: e.episodes,
        mean_return: e.mean_return,
        falls_per_lap: e.falls_per_lap,
        laps: e.laps,
        mean_steps: e.mean_steps,
        metrics: e.metrics.iter().map(|(k, v)| (k.clone(), *v)).collect(),
        source: match e.source {
            EvaluationSource::Server => pb::EvaluationSource::Server,
            EvaluationSource::Workers => pb::EvaluationSource::Workers,
        } as i32,
        score: e.score,
        interval: e.interval.as_ref().map(|i| pb::ScoreInterval {
            episodes: i.episodes,
            mean: i.mean,
            std: i.std,
            low: i.low,
            high: i.high,
        }),
    }
}

pub fn evaluation_request_to_proto(r: &EvaluationRequest) -> pb::EvaluationRequest {
    pb::EvaluationRequest {
        policy_version: r.version,
        seeds: r.seeds.clone(),
    }
}

/// A reported evaluation episode, checked by `domain::evaluation::validate_report` later.
pub fn evaluation_episode_from_proto(e: pb::EvaluationEpisode) -> EvaluationEpisode {
    EvaluationEpisode {
        seed: e.seed,
        total_return: e.total_return,
        steps: e.steps,
        metrics: e.metrics.into_iter().collect(),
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
        episodes: s.episodes,
        surplus_steps: s.surplus_steps,
    }
}

pub fn run_to_proto(run: &Run) -> pb::Run {
    pb::Run {
        id: run.id.clone(),
        spec: Some(pb::RunSpec::from(&run.spec)),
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
        failures: Some(failures_to_proto(&run.failures)),
        failed_reason: run.failed_reason.clone().unwrap_or_default(),
        archived: run.archived,
        last_worker_seen_ms: run.last_worker_seen_ms.unwrap_or(0),
    }
}

/// A step as the run's spec reads it; field errors name the field inside the step.
pub fn step_from_proto(step: pb::Step, space: &ActionSpace) -> Result<Step, FieldError> {
    let observation_bytes = !step.observation_bytes.is_empty();
    if observation_bytes && !step.observation.is_empty() {
        return Err(FieldError::new(
            "observation_bytes",
            "is set together with observation; send the observation one way",
        ));
    }
    let observation = if observation_bytes {
        observation_from_bytes(&step.observation_bytes)
    } else {
        step.observation
    };
    let executed = step
        .executed_action
        .ok_or_else(|| missing("executed_action"))?;
    // The actions' values are moved out of the message, not copied.
    let read = |a: pb::Action, field: &str| take_action(a, space).map_err(|e| e.within(field));
    Ok(Step {
        episode: step.episode,
        t: step.t,
        executed_action: read(executed, "executed_action")?,
        learner_action: step
            .learner_action
            .map(|a| read(a, "learner_action"))
            .transpose()?,
        expert_label: step
            .expert_label
            .map(|a| read(a, "expert_label"))
            .transpose()?,
        observation,
        reward: step.reward,
        done: step.done,
        policy_version: step.policy_version,
        beta: step.beta,
        expert_executed: step.expert_executed,
        simulator_state: step.simulator_state,
        aggregate: step.aggregate.unwrap_or(true),
        takeover: step.takeover,
        observation_bytes,
        frame: step
            .frame
            .map(|f| Frame::parse(f.data, &f.media_type))
            .transpose()?,
    })
}

pub fn step_to_proto(step: &Step) -> pb::Step {
    pb::Step {
        episode: step.episode,
        t: step.t,
        observation: if step.observation_bytes {
            Vec::new()
        } else {
            step.observation.clone()
        },
        observation_bytes: if step.observation_bytes {
            observation_to_bytes(&step.observation)
        } else {
            Vec::new()
        },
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
        // The segment lives beside the steps (`takeovers`), not in them.
        takeover_segment: 0,
        frame: step.frame.as_ref().map(|f| pb::Frame {
            data: f.data.clone(),
            media_type: f.media_type.as_str().into(),
        }),
    }
}
