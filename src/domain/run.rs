//! A run: one imitation-learning experiment with its spec, its progress through the iterations
//! and the versions it has published.

use serde::{Deserialize, Serialize};

use super::error::FieldError;
use super::space::ActionSpace;
pub use crate::algo::BetaSchedule;
use crate::envs::EnvSpec;
use crate::learn::{FeatureMapSpec, LearnerSpec};

/// Upper bounds that keep one run's memory and one fit's time sane.
pub const MAX_OBSERVATION_DIM: u32 = 1 << 16;
pub const MAX_ITERATIONS: u32 = 10_000;
pub const MAX_RANDOM_FEATURES: usize = 4096;
/// The largest feature dimension d of a ridge learner: its ΦᵀΦ is d × d (128 MiB at 4096).
pub const MAX_RIDGE_FEATURES: usize = 4096;
/// The most numbers a policy's weights and feature map may hold (32 MiB of f64), so that
/// every version fits in one gRPC message.
pub const MAX_POLICY_NUMBERS: usize = 1 << 22;
/// The longest episode a built-in simulator may be asked for, and the most evaluation steps
/// per version, so that scoring a version stays a matter of seconds.
pub const MAX_HORIZON: u32 = 100_000;
pub const MAX_EVALUATION_STEPS: u64 = 2_000_000;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algorithm {
    /// Behaviour cloning: the expert alone rolls out (β = 1 whatever the schedule says).
    Bc,
    /// DAgger (Algorithm 3.1 of Ross, Gordon & Bagnell 2011).
    Dagger,
}

impl Algorithm {
    pub fn as_str(self) -> &'static str {
        match self {
            Algorithm::Bc => "bc",
            Algorithm::Dagger => "dagger",
        }
    }
}

/// When an iteration has collected enough. Every non-zero bound must be met.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Quota {
    /// Completed episodes (a step with `done` ends one).
    #[serde(default)]
    pub episodes: u32,
    /// Labeled steps.
    #[serde(default)]
    pub steps: u32,
}

impl Quota {
    pub fn is_met(&self, labeled_steps: u64, episodes: u64) -> bool {
        labeled_steps >= u64::from(self.steps) && episodes >= u64::from(self.episodes)
    }
}

/// Evaluation episodes per version when a spec does not say.
pub const DEFAULT_EVALUATION_EPISODES: u32 = 5;

fn default_evaluation_episodes() -> u32 {
    DEFAULT_EVALUATION_EPISODES
}

/// Everything that defines a run. Created once; the server never changes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSpec {
    pub name: String,
    pub observation_dim: u32,
    pub action_space: ActionSpace,
    pub algorithm: Algorithm,
    #[serde(default)]
    pub beta: BetaSchedule,
    pub learner: LearnerSpec,
    #[serde(default)]
    pub feature_map: FeatureMapSpec,
    pub quota: Quota,
    /// N, the number of iterations; the run completes after N fits.
    pub iterations: u32,
    #[serde(default)]
    pub seed: u64,
    /// A built-in simulator used by `apprentice worker` and to evaluate each version.
    #[serde(default)]
    pub environment: Option<EnvSpec>,
    /// Episodes with β = 0 that score each new version (built-in environments only).
    #[serde(default = "default_evaluation_episodes")]
    pub evaluation_episodes: u32,
    /// Where labels come from and how the queue orders its requests.
    #[serde(default)]
    pub labeling: super::labeling::Labeling,
}

impl RunSpec {
    /// βᵢ as executed by workers: the schedule's for DAgger, always 1 for behaviour cloning.
    pub fn beta(&self, iteration: u32) -> f32 {
        match self.algorithm {
            Algorithm::Bc => 1.0,
            Algorithm::Dagger => self.beta.beta(iteration),
        }
    }

    /// Checks the spec as a whole; the error names the offending field.
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.name.trim().is_empty() || self.name.len() > 200 {
            return Err(FieldError::new(
                "name",
                "must be 1 to 200 characters, not blank",
            ));
        }
        if self.observation_dim == 0 || self.observation_dim > MAX_OBSERVATION_DIM {
            return Err(FieldError::new(
                "observation_dim",
                format!(
                    "{} is not in 1..={MAX_OBSERVATION_DIM}",
                    self.observation_dim
                ),
            ));
        }
        validate_action_space(&self.action_space).map_err(|e| e.within("action_space"))?;
        self.beta.validate().map_err(|e| e.within("beta"))?;
        match (&self.learner, &self.action_space) {
            (LearnerSpec::Ridge { lambda }, ActionSpace::Continuous { .. }) => {
                if !(lambda.is_finite() && *lambda > 0.0) {
                    return Err(FieldError::new(
                        "learner.lambda",
                        format!("{lambda} must be a positive finite number"),
                    ));
                }
            }
            (LearnerSpec::Logistic(config), ActionSpace::Discrete { .. }) => {
                if !(config.l2.is_finite() && config.l2 >= 0.0) {
                    return Err(FieldError::new("learner.l2", "must be finite and >= 0"));
                }
                if !(config.learning_rate.is_finite() && config.learning_rate > 0.0) {
                    return Err(FieldError::new(
                        "learner.learning_rate",
                        "must be finite and > 0",
                    ));
                }
                if config.epochs == 0 || config.epochs > 100_000 {
                    return Err(FieldError::new("learner.epochs", "must be in 1..=100000"));
                }
            }
            (LearnerSpec::Ridge { .. }, ActionSpace::Discrete { .. }) => {
                return Err(FieldError::new(
                    "learner",
                    "ridge regression needs a continuous action space; use logistic for discrete actions",
                ))
            }
            (LearnerSpec::Logistic(_), ActionSpace::Continuous { .. }) => {
                return Err(FieldError::new(
                    "learner",
                    "logistic regression needs a discrete action space; use ridge for continuous actions",
                ))
            }
        }
        if let FeatureMapSpec::RandomFourier {
            features,
            bandwidth,
            ..
        } = self.feature_map
        {
            if features == 0 || features > MAX_RANDOM_FEATURES {
                return Err(FieldError::new(
                    "feature_map.features",
                    format!("{features} is not in 1..={MAX_RANDOM_FEATURES}"),
                ));
            }
            if !(bandwidth.is_finite() && bandwidth > 0.0) {
                return Err(FieldError::new(
                    "feature_map.bandwidth",
                    format!("{bandwidth} must be a positive finite number"),
                ));
            }
        }
        let input = self.observation_dim as usize;
        let features = match self.feature_map {
            FeatureMapSpec::Identity => input + 1,
            FeatureMapSpec::RandomFourier { features, .. } => input + 1 + features,
        };
        if matches!(self.learner, LearnerSpec::Ridge { .. }) && features > MAX_RIDGE_FEATURES {
            return Err(FieldError::new(
                "observation_dim",
                format!(
                    "gives {features} features; ridge regression keeps a d x d matrix and allows at most {MAX_RIDGE_FEATURES}"
                ),
            ));
        }
        let omega = match self.feature_map {
            FeatureMapSpec::Identity => 0,
            FeatureMapSpec::RandomFourier { features, .. } => features * input,
        };
        let numbers = self.action_space.outputs() * features + omega;
        if numbers > MAX_POLICY_NUMBERS {
            return Err(FieldError::new(
                "feature_map",
                format!(
                    "a policy would hold {numbers} numbers, more than the limit of {MAX_POLICY_NUMBERS}"
                ),
            ));
        }
        self.labeling.validate().map_err(|e| e.within("labeling"))?;
        if self.quota.episodes == 0 && self.quota.steps == 0 {
            return Err(FieldError::new(
                "quota",
                "set episodes or steps (or both) above 0, or no iteration would ever end",
            ));
        }
        if self.iterations == 0 || self.iterations > MAX_ITERATIONS {
            return Err(FieldError::new(
                "iterations",
                format!("{} is not in 1..={MAX_ITERATIONS}", self.iterations),
            ));
        }
        if self.evaluation_episodes > 1000 {
            return Err(FieldError::new(
                "evaluation_episodes",
                "must be at most 1000",
            ));
        }
        if let Some(env_spec) = &self.environment {
            if let Some(horizon) = env_spec.horizon {
                if horizon == 0 || horizon > MAX_HORIZON {
                    return Err(FieldError::new(
                        "environment.horizon",
                        format!("{horizon} is not in 1..={MAX_HORIZON}"),
                    ));
                }
            }
            let env = crate::envs::make(env_spec)
                .map_err(|message| FieldError::new("environment.name", message))?;
            if env.observation_dim() != self.observation_dim as usize {
                return Err(FieldError::new(
                    "observation_dim",
                    format!(
                        "is {}, but the {} environment observes {} values",
                        self.observation_dim,
                        env_spec.name,
                        env.observation_dim()
                    ),
                ));
            }
            let evaluation_steps = u64::from(self.evaluation_episodes) * u64::from(env.horizon());
            if evaluation_steps > MAX_EVALUATION_STEPS {
                return Err(FieldError::new(
                    "evaluation_episodes",
                    format!(
                        "{} episodes of {} steps is more than {MAX_EVALUATION_STEPS} evaluation steps per version",
                        self.evaluation_episodes,
                        env.horizon()
                    ),
                ));
            }
            if env.action_space() != self.action_space {
                return Err(FieldError::new(
                    "action_space",
                    format!(
                        "does not match the {} environment's {:?}",
                        env_spec.name,
                        env.action_space()
                    ),
                ));
            }
        }
        Ok(())
    }
}

fn validate_action_space(space: &ActionSpace) -> Result<(), FieldError> {
    match space {
        ActionSpace::Continuous { low, high } => {
            if low.is_empty() || low.len() > 1024 {
                return Err(FieldError::new("low", "must have 1 to 1024 dimensions"));
            }
            if low.len() != high.len() {
                return Err(FieldError::new(
                    "high",
                    format!("has {} bounds but low has {}", high.len(), low.len()),
                ));
            }
            for (k, (l, h)) in low.iter().zip(high).enumerate() {
                if !l.is_finite() || !h.is_finite() || l > h {
                    return Err(FieldError::new(
                        format!("low[{k}]"),
                        format!("bounds [{l}, {h}] must be finite with low <= high"),
                    ));
                }
            }
            Ok(())
        }
        ActionSpace::Discrete { n } => {
            if *n < 2 || *n > 65_536 {
                return Err(FieldError::new("n", format!("{n} is not in 2..=65536")));
            }
            Ok(())
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    Collecting,
    Fitting,
    Completed,
}

impl RunStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Collecting => "collecting",
            RunStatus::Fitting => "fitting",
            RunStatus::Completed => "completed",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "collecting" => Some(RunStatus::Collecting),
            "fitting" => Some(RunStatus::Fitting),
            "completed" => Some(RunStatus::Completed),
            _ => None,
        }
    }
}

/// How a version drove in evaluation episodes with β = 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Evaluation {
    pub episodes: u32,
    pub mean_return: f64,
    pub falls_per_lap: f64,
    pub laps: f64,
    pub mean_steps: f64,
}

/// One finished iteration and the version fit at its end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationSummary {
    pub iteration: u32,
    pub beta: f32,
    pub steps: u64,
    pub labeled_steps: u64,
    /// Labeled steps in the aggregated dataset D the fit used.
    pub dataset_size: u64,
    pub policy_version: u32,
    pub fit_seconds: f64,
    pub evaluation: Option<Evaluation>,
}

/// A run as clients see it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Run {
    pub id: String,
    pub spec: RunSpec,
    pub status: RunStatus,
    /// The iteration being collected; equals the policy version workers roll out.
    pub iteration: u32,
    pub policy_version: u32,
    pub beta: f32,
    pub steps: u64,
    pub labeled_steps: u64,
    pub episodes: u64,
    pub iterations: Vec<IterationSummary>,
    /// The best version on validation so far (0 before the first fit).
    pub best_version: u32,
    pub created_at_ms: i64,
}
