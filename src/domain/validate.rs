//! Checking a [`RunSpec`] as a whole, so that a run the server accepts can be trained: every
//! number in range, the learner suited to the action space, the policy small enough to
//! publish, and the algorithm's combinations allowed. The first problem found is reported,
//! with the path of its field.
//!
//! [`RunSpec::validate`] needs nothing but the spec. A spec that names a built-in simulator is
//! also checked against what the simulator says about itself, [`RunSpec::validate_simulator`];
//! `envs::validate_spec` builds the simulator and runs both.

use super::algorithm::Algorithm;
use super::env::SimulatorShape;
use super::error::{check_name, FieldError};
use super::evaluation::{EvaluationSource, EVALUATION_FIELDS};
use super::irl::RewardClass;
use super::labeling::ExpertKind;
use super::learner::{
    polynomial_terms, FeatureMapSpec, LearnerSpec, NeuralConfig, POLYNOMIAL_DEGREE,
};
use super::limits::{
    MAX_ENSEMBLE, MAX_EVALUATION_EPISODES, MAX_EVALUATION_STEPS, MAX_HORIZON, MAX_ITERATIONS,
    MAX_OBSERVATION_DIM, MAX_POLICY_NUMBERS, MAX_POLYNOMIAL_INPUTS, MAX_QUOTA_EPISODES,
    MAX_QUOTA_STEPS, MAX_RANDOM_FEATURES, MAX_RIDGE_FEATURES, MAX_RUN_NAME_CHARS,
};
use super::run::{Quota, RunSpec};
use super::space::ActionSpace;

impl RunSpec {
    /// Checks the spec as a whole; the error names the offending field.
    pub fn validate(&self) -> Result<(), FieldError> {
        check_name("name", &self.name, MAX_RUN_NAME_CHARS)?;
        if self.observation_dim == 0 {
            return Err(FieldError::new(
                "observation_dim",
                format!(
                    "is missing (or 0): the number of values in one observation, in 1..={MAX_OBSERVATION_DIM}"
                ),
            ));
        }
        if self.observation_dim > MAX_OBSERVATION_DIM {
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
        self.validate_learner()?;
        self.validate_feature_map()?;
        self.labeling.validate().map_err(|e| e.within("labeling"))?;
        self.options.validate().map_err(|e| e.within("options"))?;
        self.irl.validate().map_err(|e| e.within("irl"))?;
        self.validate_algorithm()?;
        self.validate_people()?;
        if self.iterations == 0 {
            // Over gRPC a field left out reads 0.
            return Err(FieldError::new(
                "iterations",
                format!("is missing (or 0): N, the number of fits, in 1..={MAX_ITERATIONS}"),
            ));
        }
        if self.iterations > MAX_ITERATIONS {
            return Err(FieldError::new(
                "iterations",
                format!("{} is not in 1..={MAX_ITERATIONS}", self.iterations),
            ));
        }
        self.validate_quota()?;
        self.validate_validation()?;
        if let Some(horizon) = self.environment.as_ref().and_then(|e| e.horizon) {
            if horizon == 0 || horizon > MAX_HORIZON {
                return Err(FieldError::new(
                    "environment.horizon",
                    format!("{horizon} is not in 1..={MAX_HORIZON}"),
                ));
            }
        }
        Ok(())
    }

    /// The evaluation episodes and the validation: the server evaluates only on a built-in
    /// environment, and only the metrics its evaluation has.
    fn validate_validation(&self) -> Result<(), FieldError> {
        if let Some(episodes) = self.evaluation_episodes {
            if episodes > MAX_EVALUATION_EPISODES {
                return Err(FieldError::new(
                    "evaluation_episodes",
                    format!("{episodes} is more than {MAX_EVALUATION_EPISODES}"),
                ));
            }
        }
        self.validation
            .validate()
            .map_err(|e| e.within("validation"))?;
        if let Some(most) = self.validation.max_episodes {
            let wanted = self.evaluation_episodes();
            if most < wanted {
                return Err(FieldError::new(
                    "validation.max_episodes",
                    format!(
                        "{most} is fewer than the {wanted} evaluation_episodes every version gets"
                    ),
                ));
            }
        }
        if self.evaluation_source() != EvaluationSource::Server {
            return Ok(());
        }
        if self.environment.is_none() {
            return Err(FieldError::new(
                "validation.source",
                "the server scores a version by rolling it out in a built-in environment, and a simulator of your own is not one it can run: leave the source unset or choose workers, and report evaluations with Rollouts.ReportEvaluation",
            ));
        }
        match self.validation.metric.as_deref() {
            Some(metric) if !EVALUATION_FIELDS.contains(&metric) => Err(FieldError::new(
                "validation.metric",
                format!(
                    "the server's own evaluation measures the return and {}; {metric:?} is a metric workers would report (choose the workers as the source)",
                    EVALUATION_FIELDS.join(", ")
                ),
            )),
            _ => Ok(()),
        }
    }

    /// An iteration's quota: something to wait for, and not more than a run could collect.
    fn validate_quota(&self) -> Result<(), FieldError> {
        let Quota { episodes, steps } = self.quota;
        if episodes == 0 && steps == 0 {
            return Err(FieldError::new(
                "quota",
                "set episodes or steps (or both) above 0, or no iteration would ever end",
            ));
        }
        if steps > MAX_QUOTA_STEPS {
            return Err(FieldError::new(
                "quota.steps",
                format!("{steps} is more than {MAX_QUOTA_STEPS} labeled steps per iteration"),
            ));
        }
        if episodes > MAX_QUOTA_EPISODES {
            return Err(FieldError::new(
                "quota.episodes",
                format!("{episodes} is more than {MAX_QUOTA_EPISODES} episodes per iteration"),
            ));
        }
        Ok(())
    }

    /// Checks the spec against the built-in simulator it names: the observations and actions
    /// it gives, the evaluation steps per version, and Forward Training's one part per block.
    pub fn validate_simulator(&self, simulator: &SimulatorShape) -> Result<(), FieldError> {
        let name = self.environment.as_ref().map_or("", |e| e.name.as_str());
        if simulator.observation_dim != self.observation_dim as usize {
            return Err(FieldError::new(
                "observation_dim",
                format!(
                    "is {}, but the {name} environment observes {} values",
                    self.observation_dim, simulator.observation_dim
                ),
            ));
        }
        let horizon = simulator.horizon;
        let evaluation_steps = u64::from(self.evaluation_episodes()) * u64::from(horizon);
        if self.server_evaluates() && evaluation_steps > MAX_EVALUATION_STEPS {
            return Err(FieldError::new(
                "evaluation_episodes",
                format!(
                    "{} episodes of {horizon} steps is more than {MAX_EVALUATION_STEPS} evaluation steps per version",
                    self.evaluation_episodes()
                ),
            ));
        }
        if self.algorithm == Algorithm::Forward {
            let k = self.options.forward_steps_per_part;
            let blocks = horizon.div_ceil(k);
            if self.iterations != blocks {
                return Err(FieldError::new(
                    "iterations",
                    format!(
                        "is {}, but Forward Training learns one part per {k} steps of the {horizon}-step horizon: set iterations to {blocks}",
                        self.iterations
                    ),
                ));
            }
        }
        if simulator.action_space != self.action_space {
            return Err(FieldError::new(
                "action_space",
                format!(
                    "does not match the {name} environment's {:?}",
                    simulator.action_space
                ),
            ));
        }
        Ok(())
    }

    /// The learner's numbers, and whether it suits the action space.
    fn validate_learner(&self) -> Result<(), FieldError> {
        match (&self.learner, &self.action_space) {
            (LearnerSpec::Ridge { lambda, .. }, ActionSpace::Continuous { .. }) => {
                if !(lambda.is_finite() && *lambda > 0.0) {
                    return Err(FieldError::new(
                        "learner.lambda",
                        format!("{lambda} must be a positive finite number"),
                    ));
                }
            }
            (
                LearnerSpec::Logistic(config),
                ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. },
            ) => {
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
            (
                LearnerSpec::Ridge { .. },
                ActionSpace::Discrete { .. } | ActionSpace::MultiDiscrete { .. },
            ) => {
                return Err(FieldError::new(
                    "learner",
                    format!(
                        "ridge regression needs a continuous action space; use logistic for {} actions",
                        self.action_space.kind()
                    ),
                ))
            }
            (LearnerSpec::Logistic(_), ActionSpace::Continuous { .. }) => {
                return Err(FieldError::new(
                    "learner",
                    "logistic regression needs a discrete action space; use ridge for continuous actions",
                ))
            }
            (LearnerSpec::Mlp(config) | LearnerSpec::Cnn(config), _) => {
                self.validate_network(config)?;
            }
        }
        if self.learner.standardize() == Some(true) {
            if self.online {
                return Err(FieldError::new(
                    "learner.standardize",
                    "online mode folds each step into the learner as it arrives, before there is a D to fit a mean and scale on; leave standardize unset or false",
                ));
            }
            if self.algorithm.uses_datasets() {
                return Err(FieldError::new(
                    "learner.standardize",
                    format!(
                        "{} fits its learners on uploaded datasets over the identity features; leave standardize unset or false",
                        self.algorithm.as_str()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// An MLP or CNN learner: its settings, the observation it reads, and its size.
    fn validate_network(&self, config: &NeuralConfig) -> Result<(), FieldError> {
        config
            .validate()
            .map_err(|e| FieldError::new("learner", e.to_string()))?;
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
        match &self.learner {
            // The convolutions' geometry is checked when the network is built (the service
            // builds π̂₁ before storing a run).
            LearnerSpec::Cnn(config) => config
                .image_values(self.observation_dim as usize)
                .map(|_| ()),
            LearnerSpec::Mlp(config) => {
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
                Ok(())
            }
            LearnerSpec::Ridge { .. } | LearnerSpec::Logistic(_) => Ok(()),
        }
    }

    /// The random Fourier or polynomial features, and the size of the linear policy over the
    /// features.
    fn validate_feature_map(&self) -> Result<(), FieldError> {
        let input = self.observation_dim as usize;
        match self.feature_map {
            FeatureMapSpec::Identity => {}
            FeatureMapSpec::RandomFourier {
                features,
                bandwidth,
                ..
            } => {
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
            FeatureMapSpec::Polynomial { degree } => {
                if degree != POLYNOMIAL_DEGREE {
                    return Err(FieldError::new(
                        "feature_map.degree",
                        format!("{degree} is not offered; the polynomial map has degree {POLYNOMIAL_DEGREE}"),
                    ));
                }
                if input > MAX_POLYNOMIAL_INPUTS {
                    return Err(FieldError::new(
                        "feature_map",
                        format!(
                            "a degree-2 polynomial map on observation_dim {input} would make {} products; it takes at most {MAX_POLYNOMIAL_INPUTS} inputs ({} products): use random_fourier features for wider observations",
                            polynomial_terms(input),
                            polynomial_terms(MAX_POLYNOMIAL_INPUTS)
                        ),
                    ));
                }
            }
        }
        let features = self.feature_map.dim(input);
        if matches!(self.learner, LearnerSpec::Ridge { .. }) && features > MAX_RIDGE_FEATURES {
            let hint = match self.feature_map {
                FeatureMapSpec::Polynomial { .. } => {
                    " (a polynomial map on n inputs gives n + 1 + n(n + 1)/2 features: at most 89 inputs)"
                }
                _ => "",
            };
            return Err(FieldError::new(
                "observation_dim",
                format!(
                    "gives {features} features; ridge regression keeps a d x d matrix and allows at most {MAX_RIDGE_FEATURES}{hint}"
                ),
            ));
        }
        let omega = match self.feature_map {
            FeatureMapSpec::Identity | FeatureMapSpec::Polynomial { .. } => 0,
            FeatureMapSpec::RandomFourier { features, .. } => features * input,
        };
        // The standardisation's mean and scale: two numbers per input.
        let standardizes = self
            .learner
            .standardize()
            .unwrap_or_else(|| self.default_standardize());
        let standardization = if standardizes { 2 * input } else { 0 };
        let numbers = self.action_space.outputs() * features + omega + standardization;
        if numbers > MAX_POLICY_NUMBERS {
            return Err(FieldError::new(
                "feature_map",
                format!(
                    "a policy would hold {numbers} numbers, more than the limit of {MAX_POLICY_NUMBERS}"
                ),
            ));
        }
        Ok(())
    }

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
        self.validate_irl_networks()?;
        if self.algorithm.is_irl() && matches!(self.action_space, ActionSpace::MultiDiscrete { .. })
        {
            return Err(FieldError::new(
                "algorithm",
                format!(
                    "{}'s RL player acts in discrete or continuous spaces, not multi-discrete ones",
                    self.algorithm.as_str()
                ),
            ));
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
        if let Some(live) = &self.live {
            live.validate().map_err(|e| e.within("live"))?;
            if self.algorithm != Algorithm::HgDagger {
                return Err(FieldError::new(
                    "live",
                    format!(
                        "people take over live workers as HG-DAgger's gate; set algorithm to hg_dagger (not {})",
                        self.algorithm.as_str()
                    ),
                ));
            }
            if self.online {
                return Err(FieldError::new(
                    "live",
                    "a live run is not online: the steps people drove are aggregated into D",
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
            self.validate_online(ensemble)?;
        }
        Ok(())
    }

    /// The inverse-RL networks fit in a message: the MLP discriminator and PPO's policy.
    fn validate_irl_networks(&self) -> Result<(), FieldError> {
        if !self.algorithm.is_irl() {
            return Ok(());
        }
        if self.irl.reward_class == RewardClass::Mlp {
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
        if let ActionSpace::Continuous { low, .. } = &self.action_space {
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
        Ok(())
    }

    /// Online mode keeps one learner fed from the ingest path.
    fn validate_online(&self, ensemble: u32) -> Result<(), FieldError> {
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
        if matches!(self.action_space, ActionSpace::MultiDiscrete { .. }) {
            return Err(FieldError::new(
                "online",
                "online mode's logistic learner keeps one softmax; a multi-discrete run fits one per component on D: leave online off",
            ));
        }
        Ok(())
    }
}

/// The longest name of an action.
pub const MAX_ACTION_NAME_CHARS: usize = 64;

impl RunSpec {
    /// What a run labeled by people needs: the action names fit the action space, and the
    /// rollouts never give the expert control when the workers have no expert that can act
    /// (a person answering through the queue cannot drive in real time).
    fn validate_people(&self) -> Result<(), FieldError> {
        if !self.action_names.is_empty() {
            let (expected, per) = match &self.action_space {
                ActionSpace::Discrete { n } => (*n as usize, "action"),
                ActionSpace::MultiDiscrete { nvec } => (
                    nvec.iter().map(|&n| n as usize).sum(),
                    "choice of every component",
                ),
                ActionSpace::Continuous { low, .. } => (low.len(), "dimension"),
            };
            if self.action_names.len() != expected {
                return Err(FieldError::new(
                    "action_names",
                    format!(
                        "has {} names; the action space needs one per {per}: {expected}",
                        self.action_names.len()
                    ),
                ));
            }
            for (k, name) in self.action_names.iter().enumerate() {
                check_name(&format!("action_names[{k}]"), name, MAX_ACTION_NAME_CHARS)?;
            }
        }
        if !self.observation_names.is_empty() {
            if self.observation_names.len() != self.observation_dim as usize {
                return Err(FieldError::new(
                    "observation_names",
                    format!(
                        "has {} names; give one per observation value ({}), or none",
                        self.observation_names.len(),
                        self.observation_dim
                    ),
                ));
            }
            for (k, name) in self.observation_names.iter().enumerate() {
                check_name(
                    &format!("observation_names[{k}]"),
                    name,
                    MAX_ACTION_NAME_CHARS,
                )?;
            }
        }
        let drives = self.labeling.local_expert || self.environment.is_some();
        if self.labeling.expert != ExpertKind::Human || drives {
            return Ok(());
        }
        let remedy = "a person answering through the queue cannot drive; set labeling.local_expert if the workers have an expert that can act";
        match self.algorithm {
            Algorithm::Dagger | Algorithm::Smile if self.beta.beta(1) > 0.0 => {
                Err(FieldError::new(
                    "beta",
                    format!(
                        "beta_1 = {} lets the expert act in iteration 1 of a human run; give a schedule where the learner acts (constant 0), or {remedy}",
                        self.beta.beta(1)
                    ),
                ))
            }
            Algorithm::Bc | Algorithm::Forward | Algorithm::QueryEfficient | Algorithm::Dart => {
                Err(FieldError::new(
                    "algorithm",
                    format!(
                        "{} lets the expert act whatever beta says; in a human run {remedy}",
                        self.algorithm.as_str()
                    ),
                ))
            }
            _ => Ok(()),
        }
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
        ActionSpace::MultiDiscrete { nvec } => {
            if nvec.is_empty() || nvec.len() > 1024 {
                return Err(FieldError::new(
                    "nvec",
                    format!("has {} components; set 1 to 1024", nvec.len()),
                ));
            }
            for (k, &n) in nvec.iter().enumerate() {
                if n == 0 || n > 65_536 {
                    return Err(FieldError::new(
                        format!("nvec[{k}]"),
                        format!("component {k} has {n} actions, not 1 to 65536"),
                    ));
                }
            }
            let total: u64 = nvec.iter().map(|&n| u64::from(n)).sum();
            if total > 65_536 {
                return Err(FieldError::new(
                    "nvec",
                    format!("the components have {total} actions in all, more than 65536"),
                ));
            }
            Ok(())
        }
    }
}
