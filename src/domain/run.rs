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
    /// Forward Training: a non-stationary policy learned one block of timesteps per iteration.
    Forward,
    /// SMILe (Algorithm 4.1 of the DAgger paper): a stochastic mixture of per-iteration parts.
    Smile,
    /// HG-DAgger: the expert takes over when it judges the state unsafe; only takeovers are
    /// aggregated.
    HgDagger,
    /// Query-efficient DAgger: an ensemble drives, and the expert is asked where its members
    /// disagree beyond a running quantile (ThriftyDAgger's rule).
    QueryEfficient,
    /// DART: the expert drives with noise fitted to the learner's error.
    Dart,
    /// Inverse RL resetting to the start states μ.
    Mm,
    /// Inverse RL resetting to the expert's states ρ_E.
    Filter,
    /// Inverse RL resetting to the mixture ρ_mix of expert and offline states.
    Guitar,
    /// Behaviour cloning on the uploaded expert data.
    BcExpert,
    /// Behaviour cloning on the uploaded expert and offline data.
    BcMixed,
}

impl Algorithm {
    pub const ALL: [Algorithm; 12] = [
        Algorithm::Bc,
        Algorithm::Dagger,
        Algorithm::Forward,
        Algorithm::Smile,
        Algorithm::HgDagger,
        Algorithm::QueryEfficient,
        Algorithm::Dart,
        Algorithm::Mm,
        Algorithm::Filter,
        Algorithm::Guitar,
        Algorithm::BcExpert,
        Algorithm::BcMixed,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Algorithm::Bc => "bc",
            Algorithm::Dagger => "dagger",
            Algorithm::Forward => "forward",
            Algorithm::Smile => "smile",
            Algorithm::HgDagger => "hg_dagger",
            Algorithm::QueryEfficient => "query_efficient",
            Algorithm::Dart => "dart",
            Algorithm::Mm => "mm",
            Algorithm::Filter => "filter",
            Algorithm::Guitar => "guitar",
            Algorithm::BcExpert => "bc_expert",
            Algorithm::BcMixed => "bc_mixed",
        }
    }

    /// The inverse-RL algorithms, whose workers roll out the learner alone and label nothing.
    pub fn is_irl(self) -> bool {
        matches!(self, Algorithm::Mm | Algorithm::Filter | Algorithm::Guitar)
    }

    /// The algorithms that learn from uploaded datasets rather than from labeled rollouts.
    pub fn uses_datasets(self) -> bool {
        self.is_irl() || matches!(self, Algorithm::BcExpert | Algorithm::BcMixed)
    }

    pub fn parse(text: &str) -> Option<Self> {
        Algorithm::ALL.into_iter().find(|a| a.as_str() == text)
    }

    /// Whether iteration i learns from its own data only (SMILe's parts, Forward's blocks)
    /// instead of from everything aggregated so far.
    pub fn fits_on_own_iteration(self) -> bool {
        matches!(self, Algorithm::Smile | Algorithm::Forward)
    }
}

/// The parameters of the algorithms that have any.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AlgorithmOptions {
    /// SMILe's α in (0, 1]: πᵢ = (1 − α)πᵢ₋₁ + α π̂ᵢ.
    pub smile_alpha: f64,
    /// Forward Training: timesteps per learned part.
    pub forward_steps_per_part: u32,
    /// Query-efficient: the target fraction of steps to ask the expert about.
    pub query_fraction: f64,
    /// Query-efficient: how many recent disagreements the threshold's quantile is taken over.
    pub query_window: u32,
    /// HG-DAgger: consecutive calm steps after which the expert hands control back.
    pub takeover_release: u32,
    /// DART: factor on the covariance fitted to the learner's error.
    pub dart_noise_scale: f64,
}

impl Default for AlgorithmOptions {
    fn default() -> Self {
        AlgorithmOptions {
            smile_alpha: 0.3,
            forward_steps_per_part: 1,
            query_fraction: 0.1,
            query_window: 2000,
            takeover_release: 5,
            dart_noise_scale: 1.0,
        }
    }
}

impl AlgorithmOptions {
    fn validate(&self) -> Result<(), FieldError> {
        if !(self.smile_alpha > 0.0 && self.smile_alpha <= 1.0) {
            return Err(FieldError::new(
                "smile_alpha",
                format!("{} is not in (0, 1]", self.smile_alpha),
            ));
        }
        if self.forward_steps_per_part == 0 {
            return Err(FieldError::new(
                "forward_steps_per_part",
                "must be at least 1",
            ));
        }
        if !(self.query_fraction > 0.0 && self.query_fraction < 1.0) {
            return Err(FieldError::new(
                "query_fraction",
                format!("{} is not in (0, 1)", self.query_fraction),
            ));
        }
        if !(10..=1_000_000).contains(&self.query_window) {
            return Err(FieldError::new(
                "query_window",
                format!("{} is not in 10..=1000000", self.query_window),
            ));
        }
        if self.takeover_release == 0 || self.takeover_release > 100_000 {
            return Err(FieldError::new("takeover_release", "must be in 1..=100000"));
        }
        if !(self.dart_noise_scale.is_finite() && self.dart_noise_scale >= 0.0) {
            return Err(FieldError::new(
                "dart_noise_scale",
                "must be finite and >= 0",
            ));
        }
        Ok(())
    }
}

/// The reward player's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct IrlOptions {
    pub reward_update: crate::irl::reward::Update,
    /// B, the ℓ1 radius of the linear reward class.
    pub bound: f64,
    /// η₀ of the reward steps η_i = η₀/√i.
    pub learning_rate: f64,
    /// GUITAR's share of expert states in ρ_mix; `None`: the expert share of the data.
    pub expert_weight: Option<f64>,
    /// Linear (w·φ) or an MLP discriminator with a gradient penalty.
    pub reward_class: RewardClass,
    /// The MLP discriminator's hidden units per layer.
    pub mlp_hidden: u32,
    /// The RL player: exact PSDP on tabular built-in environments, Monte-Carlo PSDP on the
    /// others (or on tabular ones too, when asked).
    pub rl: RlSolver,
    /// Monte-Carlo PSDP: steps per non-stationary block (0: a tenth of the horizon).
    pub psdp_steps_per_part: u32,
    /// PPO, the RL player on built-in simulators with continuous actions.
    pub ppo: crate::irl::ppo::PpoConfig,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RlSolver {
    /// Exact PSDP where the environment is tabular, Monte-Carlo PSDP elsewhere.
    #[default]
    Auto,
    /// Monte-Carlo PSDP with linear policies everywhere.
    MonteCarlo,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RewardClass {
    #[default]
    Linear,
    Mlp,
}

impl Default for IrlOptions {
    fn default() -> Self {
        IrlOptions {
            reward_update: Default::default(),
            bound: 1.0,
            learning_rate: 1.0,
            expert_weight: None,
            reward_class: RewardClass::Linear,
            mlp_hidden: 64,
            rl: RlSolver::Auto,
            psdp_steps_per_part: 0,
            ppo: Default::default(),
        }
    }
}

impl IrlOptions {
    fn validate(&self) -> Result<(), FieldError> {
        if !(self.bound.is_finite() && self.bound > 0.0) {
            return Err(FieldError::new("bound", "must be a positive finite number"));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(FieldError::new(
                "learning_rate",
                "must be a positive finite number",
            ));
        }
        if self.mlp_hidden == 0 || self.mlp_hidden > 1024 {
            return Err(FieldError::new("mlp_hidden", "must be in 1..=1024"));
        }
        if let Some(w) = self.expert_weight {
            if !(0.0..=1.0).contains(&w) {
                return Err(FieldError::new(
                    "expert_weight",
                    format!("{w} is not a probability in [0, 1]"),
                ));
            }
        }
        self.ppo
            .validate()
            .map_err(|(field, why)| FieldError::new(format!("ppo.{field}"), why))
    }
}

/// Ensemble members of a query-efficient run that does not say.
pub const DEFAULT_QUERY_ENSEMBLE: u32 = 5;
/// The most members an ensemble may have.
pub const MAX_ENSEMBLE: u32 = 32;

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
    #[serde(default)]
    pub options: AlgorithmOptions,
    /// Bootstrapped copies of the learner (0 or 1: one).
    #[serde(default)]
    pub ensemble: u32,
    /// The learner is updated as labeled steps arrive and never reads D back.
    #[serde(default)]
    pub online: bool,
    /// The reward player of MM, FILTER and GUITAR.
    #[serde(default)]
    pub irl: IrlOptions,
}

impl RunSpec {
    /// βᵢ as executed by workers, the probability that a step executes the expert:
    /// - DAgger: the schedule's;
    /// - behaviour cloning and DART: 1 (the expert drives; DART adds noise);
    /// - SMILe: (1 − α)ⁱ⁻¹, the expert's share of the mixture πᵢ₋₁;
    /// - HG-DAgger and query-efficient: 1 in iteration 1 (expert data to start from), then 0
    ///   (the learner drives, and the expert takes over by its own rule);
    /// - Forward Training: 0, meaning the learned parts drive up to the iteration's block
    ///   and the expert after it.
    pub fn beta(&self, iteration: u32) -> f32 {
        let i = iteration.max(1);
        match self.algorithm {
            Algorithm::Bc | Algorithm::Dart => 1.0,
            // The learner alone rolls out: its visits are the learner side of the reward's
            // loss (and MM's resets).
            Algorithm::Mm
            | Algorithm::Filter
            | Algorithm::Guitar
            | Algorithm::BcExpert
            | Algorithm::BcMixed => 0.0,
            Algorithm::Dagger => self.beta.beta(i),
            Algorithm::Smile => (1.0 - self.options.smile_alpha).powi(i as i32 - 1) as f32,
            Algorithm::HgDagger | Algorithm::QueryEfficient => {
                if i == 1 {
                    1.0
                } else {
                    0.0
                }
            }
            Algorithm::Forward => 0.0,
        }
    }

    /// Members of the learner's ensemble: 1 unless the spec asks for more (the
    /// query-efficient variant defaults to [`DEFAULT_QUERY_ENSEMBLE`]).
    pub fn ensemble_size(&self) -> u32 {
        match (self.algorithm, self.ensemble) {
            (Algorithm::QueryEfficient, 0 | 1) => DEFAULT_QUERY_ENSEMBLE,
            (_, 0) => 1,
            (_, k) => k,
        }
    }

    /// Forward Training's block of timesteps for `iteration`: `[start, end)`.
    pub fn forward_block(&self, iteration: u32) -> (u32, u32) {
        let k = self.options.forward_steps_per_part.max(1);
        let start = iteration.saturating_sub(1).saturating_mul(k);
        (start, start.saturating_add(k))
    }

    /// A spec for a built-in environment with the defaults a first run wants: ridge on the
    /// identity features for continuous actions (logistic for discrete), 3 episodes per
    /// iteration, 10 iterations (Forward Training: one per part), β₁ = 1 then 0.
    pub fn for_env(environment: EnvSpec, algorithm: Algorithm) -> anyhow::Result<RunSpec> {
        let env = crate::envs::make(&environment).map_err(anyhow::Error::msg)?;
        let action_space = env.action_space();
        let learner = match action_space {
            ActionSpace::Continuous { .. } => LearnerSpec::default(),
            ActionSpace::Discrete { .. } => {
                LearnerSpec::Logistic(crate::learn::LogisticConfig::default())
            }
        };
        let options = AlgorithmOptions::default();
        let iterations = match algorithm {
            Algorithm::Forward => env.horizon().div_ceil(options.forward_steps_per_part),
            _ => 10,
        };
        Ok(RunSpec {
            name: format!("{}-{}", environment.name, algorithm.as_str()),
            observation_dim: env.observation_dim() as u32,
            action_space,
            algorithm,
            beta: BetaSchedule::FirstThenZero,
            learner,
            feature_map: FeatureMapSpec::Identity,
            quota: Quota {
                episodes: 3,
                steps: 0,
            },
            iterations,
            seed: 0,
            environment: Some(environment),
            evaluation_episodes: DEFAULT_EVALUATION_EPISODES,
            labeling: Default::default(),
            options,
            ensemble: 0,
            online: false,
            irl: IrlOptions::default(),
        })
    }

    /// The reward player's options as the run uses them: an MLP discriminator only for the
    /// inverse-RL algorithms (the others have no reward player to train).
    pub fn irl_options_in_use(&self) -> IrlOptions {
        let mut options = self.irl;
        if !self.algorithm.is_irl() {
            options.reward_class = RewardClass::Linear;
        }
        options
    }

    /// The quota with its labeled steps held to the label budget, if the run has one: an
    /// iteration that has spent its budget needs no more labels.
    pub fn labeled_quota(&self) -> Quota {
        let steps = match self.labeling.budget_per_iteration {
            Some(budget) => self.quota.steps.min(budget),
            None => self.quota.steps,
        };
        Quota {
            steps,
            ..self.quota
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
            (LearnerSpec::Mlp(config) | LearnerSpec::Cnn(config), _) => {
                config
                    .validate()
                    .map_err(|m| FieldError::new("learner", m))?;
                if self.feature_map != FeatureMapSpec::Identity {
                    return Err(FieldError::new(
                        "feature_map",
                        "neural learners read the observation itself; leave the feature map as identity",
                    ));
                }
                if self.online {
                    return Err(FieldError::new(
                        "online",
                        "online mode updates ridge or logistic learners; neural learners train on minibatches of D",
                    ));
                }
                if let LearnerSpec::Cnn(config) = &self.learner {
                    config
                        .cnn(self.observation_dim as usize)
                        .map_err(|m| FieldError::new("learner.image_height", m))?;
                }
                if let LearnerSpec::Mlp(config) = &self.learner {
                    let mut sizes = vec![self.observation_dim as usize];
                    sizes.extend(&config.hidden);
                    sizes.push(self.action_space.outputs());
                    let numbers: usize = sizes.windows(2).map(|w| (w[0] + 1) * w[1]).sum();
                    let total = numbers.saturating_mul(self.ensemble_size() as usize);
                    if total > MAX_POLICY_NUMBERS {
                        return Err(FieldError::new(
                            "learner.hidden",
                            format!(
                                "the networks would hold {total} numbers, more than the limit of {MAX_POLICY_NUMBERS}"
                            ),
                        ));
                    }
                }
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
        self.options.validate().map_err(|e| e.within("options"))?;
        self.irl.validate().map_err(|e| e.within("irl"))?;
        self.validate_algorithm()?;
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
            if self.algorithm == Algorithm::Forward {
                let k = self.options.forward_steps_per_part;
                let blocks = env.horizon().div_ceil(k);
                if self.iterations != blocks {
                    return Err(FieldError::new(
                        "iterations",
                        format!(
                            "is {}, but Forward Training learns one part per {k} steps of the {}-step horizon: set iterations to {blocks}",
                            self.iterations,
                            env.horizon()
                        ),
                    ));
                }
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

impl RunSpec {
    /// The combinations the algorithms allow.
    fn validate_algorithm(&self) -> Result<(), FieldError> {
        let ensemble = self.ensemble_size();
        if ensemble > MAX_ENSEMBLE {
            return Err(FieldError::new(
                "ensemble",
                format!("{ensemble} is more than {MAX_ENSEMBLE} members"),
            ));
        }
        if self.algorithm == Algorithm::QueryEfficient && ensemble < 2 {
            return Err(FieldError::new(
                "ensemble",
                "the query-efficient algorithm measures disagreement between at least 2 members",
            ));
        }
        if matches!(self.algorithm, Algorithm::Forward | Algorithm::Smile) && ensemble > 1 {
            return Err(FieldError::new(
                "ensemble",
                format!(
                    "{} learns one part per iteration; ensembles are for the other algorithms",
                    self.algorithm.as_str()
                ),
            ));
        }
        if self.algorithm.is_irl() && self.irl.reward_class == RewardClass::Mlp {
            let dim = self.observation_dim as usize;
            let h = self.irl.mlp_hidden as usize;
            let numbers = (dim + 1) * h + (h + 1) * h + h + 1;
            if numbers > MAX_POLICY_NUMBERS {
                return Err(FieldError::new(
                    "irl.mlp_hidden",
                    format!(
                        "a discriminator of {numbers} numbers is more than the limit of {MAX_POLICY_NUMBERS}"
                    ),
                ));
            }
        }
        if let (true, ActionSpace::Continuous { low, .. }) =
            (self.algorithm.is_irl(), &self.action_space)
        {
            // PPO's two-head network: dim → h → h → 2k + 1.
            let (dim, h, outputs) = (
                self.observation_dim as usize,
                self.irl.ppo.hidden as usize,
                2 * low.len() + 1,
            );
            let numbers = (dim + 1) * h + (h + 1) * h + (h + 1) * outputs;
            if numbers > MAX_POLICY_NUMBERS {
                return Err(FieldError::new(
                    "irl.ppo.hidden",
                    format!(
                        "PPO's network of {numbers} numbers is more than the limit of {MAX_POLICY_NUMBERS}"
                    ),
                ));
            }
        }
        if self.algorithm.uses_datasets() {
            if ensemble > 1 || self.online {
                return Err(FieldError::new(
                    "algorithm",
                    format!(
                        "{} learns from uploaded datasets; it takes no ensemble and no online mode",
                        self.algorithm.as_str()
                    ),
                ));
            }
            if self.labeling.labels_arrive_later() {
                return Err(FieldError::new(
                    "labeling.expert",
                    "the expert's part comes from uploaded datasets; leave labeling at the worker default",
                ));
            }
        }
        if self.algorithm == Algorithm::HgDagger && self.labeling.labels_arrive_later() {
            return Err(FieldError::new(
                "labeling.expert",
                "HG-DAgger needs the expert in the loop to take over: use the worker expert",
            ));
        }
        if self.online {
            if self.algorithm.fits_on_own_iteration() {
                return Err(FieldError::new(
                    "online",
                    format!(
                        "{} fits each part on its own iteration's data; online mode is for bc, dagger, dart, hg_dagger and query_efficient",
                        self.algorithm.as_str()
                    ),
                ));
            }
            if ensemble > 1 {
                return Err(FieldError::new(
                    "online",
                    "online mode keeps one learner; it cannot bootstrap an ensemble",
                ));
            }
            if self.labeling.labels_arrive_later() {
                return Err(FieldError::new(
                    "online",
                    "online mode learns from labels as steps arrive: use the worker expert",
                ));
            }
            if self.algorithm == Algorithm::Dart {
                return Err(FieldError::new(
                    "online",
                    "DART fits its noise on the iteration's stored steps; online mode never reads them",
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
    /// Times control passed from the learner to the expert.
    #[serde(default)]
    pub takeovers: u64,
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
