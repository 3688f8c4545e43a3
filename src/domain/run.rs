//! A run: one imitation-learning experiment with its spec, its progress through the iterations
//! and the versions it has published.

use serde::{Deserialize, Serialize};

use super::algorithm::{Algorithm, AlgorithmOptions};
use super::beta::BetaSchedule;
use super::env::{EnvSpec, SimulatorShape};
use super::error::FieldError;
use super::evaluation::{Evaluation, EvaluationSource, Validation};
use super::failure::Failures;
use super::irl::{IrlOptions, RewardClass};
use super::labeling::Labeling;
use super::learner::{FeatureMapSpec, LearnerSpec, LogisticConfig};
use super::limits::DEFAULT_QUERY_ENSEMBLE;
use super::live::LiveSpec;
use super::space::ActionSpace;

/// When an iteration has collected enough. Every non-zero bound must be met.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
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

/// Everything that defines a run. Created once; the server never changes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    /// Episodes with β = 0 that score each new version in the built-in environment; unset
    /// means [`DEFAULT_EVALUATION_EPISODES`] with one and none without. Read it through
    /// [`RunSpec::evaluation_episodes`].
    #[serde(default)]
    pub evaluation_episodes: Option<u32>,
    /// Where labels come from and how the queue orders its requests.
    #[serde(default)]
    pub labeling: Labeling,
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
    /// Where validation scores come from and which score picks the best version.
    #[serde(default)]
    pub validation: Validation,
    /// The actions' names, for the people who label: one per discrete action, per choice of
    /// each multi-discrete component in order, or per continuous dimension (empty: none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action_names: Vec<String>,
    /// The observation's values' names, for the people who label: one per value, or none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub observation_names: Vec<String>,
    /// People take over the run's workers live (HG-DAgger with a person for its gate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live: Option<LiveSpec>,
}

impl RunSpec {
    /// A spec as a client writes it in JSON (the HTTP API's body, a spec file), read strictly:
    /// an unknown field is refused with the one meant, a missing one named. A spec that names
    /// no learner gets [`LearnerSpec::natural_for`] its action space, as over gRPC.
    pub fn from_json(mut value: serde_json::Value) -> Result<RunSpec, FieldError> {
        if let Some(object) = value.as_object_mut() {
            if !object.contains_key("learner") {
                let space = object
                    .get("action_space")
                    .and_then(|space| serde_json::from_value::<ActionSpace>(space.clone()).ok());
                if let Some(space) = space {
                    let learner = serde_json::to_value(LearnerSpec::natural_for(&space))
                        .map_err(|e| FieldError::new("learner", e.to_string()))?;
                    object.insert("learner".into(), learner);
                }
            }
        }
        super::strict_json::from_value(value)
    }

    /// For a CNN learner, what the observation holds, for errors about its size:
    /// ` (a 2 x 96 x 96 x 3 image, frame_stack x height x width x channels, then 1 extra values)`;
    /// empty for other learners.
    pub fn image_hint(&self) -> String {
        match &self.learner {
            LearnerSpec::Cnn(n) => {
                let image = n.frames() * n.image_height * n.image_width * n.channels();
                format!(
                    " (a {} x {} x {} x {} image, frame_stack x height x width x channels, then {} extra values)",
                    n.frames(),
                    n.image_height,
                    n.image_width,
                    n.channels(),
                    (self.observation_dim as usize).saturating_sub(image)
                )
            }
            _ => String::new(),
        }
    }

    /// N, the β = 0 episodes that score each new version (run by the server or reported by
    /// workers): as set, else [`DEFAULT_EVALUATION_EPISODES`] where the server has the
    /// simulator and none where the simulator is the user's own.
    pub fn evaluation_episodes(&self) -> u32 {
        match (self.evaluation_episodes, &self.environment) {
            (Some(episodes), _) => episodes,
            (None, Some(_)) => DEFAULT_EVALUATION_EPISODES,
            (None, None) => 0,
        }
    }

    /// Who runs the evaluation episodes: as the validation says, else the server where it has
    /// the simulator (a built-in environment) and the workers where it does not.
    pub fn evaluation_source(&self) -> EvaluationSource {
        match (self.validation.source, &self.environment) {
            (Some(source), _) => source,
            (None, Some(_)) => EvaluationSource::Server,
            (None, None) => EvaluationSource::Workers,
        }
    }

    /// Whether the server scores each version itself, on the built-in environment.
    pub fn server_evaluates(&self) -> bool {
        self.evaluation_source() == EvaluationSource::Server && self.environment.is_some()
    }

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
            // People take over a live run's learner from its first iteration on.
            Algorithm::HgDagger if self.live.is_some() => 0.0,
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

    /// What `standardize` means when a new run leaves it unset: on for the linear learners
    /// over random Fourier or polynomial features (both read raw magnitudes: a bandwidth, a
    /// product), off over the identity (a linear map of x is a linear map of standardised x)
    /// and off where nothing is fitted on D before the learner sees a step (online mode) or
    /// the fit is not on the run's labeled steps (the algorithms of uploaded datasets).
    pub fn default_standardize(&self) -> bool {
        !self.learner.is_neural()
            && !self.online
            && !self.algorithm.uses_datasets()
            && self.feature_map != FeatureMapSpec::Identity
    }

    /// Whether the linear learner standardises the observations. A spec stored before the
    /// option existed has it unset and did not standardise, so unset reads as off here; a new
    /// run has it written out by [`RunSpec::resolve_defaults`] when it is created.
    pub fn standardizes(&self) -> bool {
        self.learner.standardize().unwrap_or(false)
    }

    /// Writes out the defaults that must not change under a stored run: `standardize` (see
    /// [`RunSpec::default_standardize`]). The service calls this once, when it creates a run.
    pub fn resolve_defaults(&mut self) {
        if self.learner.standardize().is_none() && !self.learner.is_neural() {
            let default = self.default_standardize();
            self.learner.set_standardize(Some(default));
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

    /// A spec for a built-in simulator with the defaults a first run wants: ridge on the
    /// identity features for continuous actions (logistic for discrete), 3 episodes per
    /// iteration, 10 iterations (Forward Training: one per part), β₁ = 1 then 0. `simulator`
    /// is what the simulator `environment` names says about itself (`envs::run_spec` builds
    /// it to ask).
    pub fn for_simulator(
        environment: EnvSpec,
        simulator: &SimulatorShape,
        algorithm: Algorithm,
    ) -> RunSpec {
        let action_space = simulator.action_space.clone();
        let learner = match action_space {
            ActionSpace::Continuous { .. } => LearnerSpec::default(),
            ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. } => {
                LearnerSpec::Logistic(LogisticConfig::default())
            }
        };
        let options = AlgorithmOptions::default();
        let iterations = match algorithm {
            Algorithm::Forward => simulator.horizon.div_ceil(options.forward_steps_per_part),
            _ => 10,
        };
        RunSpec {
            name: format!("{}-{}", environment.name, algorithm.as_str()),
            observation_dim: simulator.observation_dim as u32,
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
            evaluation_episodes: None,
            labeling: Default::default(),
            options,
            ensemble: 0,
            online: false,
            irl: IrlOptions::default(),
            validation: Validation::default(),
            action_names: simulator.action_names.clone(),
            observation_names: Vec::new(),
            live: None,
        }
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
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    Collecting,
    Fitting,
    Completed,
    /// Its fits panicked too many times in a row; the run has no trainer any more and its
    /// `failed_reason` says why. Its data and versions stay readable.
    Failed,
    /// An admin stopped it (`Runs.CancelRun`): no trainer, no version follows, workers are
    /// told to stop. Its data and versions stay readable.
    Cancelled,
}

impl RunStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Collecting => "collecting",
            RunStatus::Fitting => "fitting",
            RunStatus::Completed => "completed",
            RunStatus::Failed => "failed",
            RunStatus::Cancelled => "cancelled",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "collecting" => Some(RunStatus::Collecting),
            "fitting" => Some(RunStatus::Fitting),
            "completed" => Some(RunStatus::Completed),
            "failed" => Some(RunStatus::Failed),
            "cancelled" => Some(RunStatus::Cancelled),
            _ => None,
        }
    }

    /// No version will follow: the run completed, failed or was cancelled.
    pub fn is_finished(self) -> bool {
        match self {
            RunStatus::Completed | RunStatus::Failed | RunStatus::Cancelled => true,
            RunStatus::Collecting | RunStatus::Fitting => false,
        }
    }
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
    /// Whole episodes the iteration aggregated.
    #[serde(default)]
    pub episodes: u64,
    /// Steps stored beyond the iteration's quota: kept, outside D, never labeled.
    #[serde(default)]
    pub surplus_steps: u64,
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
    /// Fits that failed since the server started, and the newest failure.
    #[serde(default)]
    pub failures: Failures,
    /// Why the run failed, when its status is [`RunStatus::Failed`].
    #[serde(default)]
    pub failed_reason: Option<String>,
    /// Left out of the lists of runs unless they are asked for (`Runs.ArchiveRun`).
    #[serde(default)]
    pub archived: bool,
    /// When a worker last opened a session or had a batch committed (ms, the server's clock);
    /// `None` before any has.
    #[serde(default)]
    pub last_worker_seen_ms: Option<i64>,
}
