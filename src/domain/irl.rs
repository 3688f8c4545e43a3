//! What a run asks of inverse RL (MM, FILTER, GUITAR): the reward player's class and update,
//! and the RL player, Monte-Carlo PSDP or PPO, with their settings. The maths is in `irl`.

use serde::{Deserialize, Serialize};

use super::error::FieldError;
use super::limits::MAX_HORIZON;

/// How the linear reward takes its no-regret step (see `irl::reward`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RewardUpdate {
    /// Online Mirror Descent with the negative-entropy divergence (EG±).
    #[default]
    MirrorDescent,
    /// Projected online gradient ascent.
    GradientDescent,
}

/// The reward player's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IrlOptions {
    pub reward_update: RewardUpdate,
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
    pub ppo: PpoConfig,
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
    pub(super) fn validate(&self) -> Result<(), FieldError> {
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
        self.ppo.validate().map_err(|e| e.within("ppo"))
    }
}

/// PPO's settings (the defaults follow the paper's CarRacing experiment where it gives them).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Collect-then-optimise rounds per call.
    pub updates: u32,
    /// Steps collected per round.
    pub steps_per_update: u32,
    /// Longest rollout from one reset state.
    pub segment: u32,
    /// Passes of minibatch Adam over each round's steps.
    pub epochs: u32,
    pub minibatch: u32,
    /// ε of the clipped ratio.
    pub clip: f64,
    pub learning_rate: f64,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// Units in each of the two shared hidden layers.
    pub hidden: u32,
    pub value_coefficient: f64,
    pub entropy_coefficient: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            updates: 8,
            steps_per_update: 2048,
            segment: 100,
            epochs: 10,
            minibatch: 64,
            clip: 0.1,
            learning_rate: 1e-3,
            gamma: 0.99,
            gae_lambda: 0.95,
            hidden: 64,
            value_coefficient: 0.5,
            entropy_coefficient: 0.0,
        }
    }
}

impl PpoConfig {
    /// Names the first setting that cannot work (`updates`, `clip`, …: the field under the
    /// PPO settings).
    pub fn validate(&self) -> Result<(), FieldError> {
        // Upper bounds keep one run's settings from exhausting the server's memory or time.
        let counts = [
            ("updates", self.updates, 1_000),
            ("steps_per_update", self.steps_per_update, 1 << 20),
            ("segment", self.segment, MAX_HORIZON),
            ("epochs", self.epochs, 100),
            ("minibatch", self.minibatch, 1 << 16),
            ("hidden", self.hidden, 1_024),
        ];
        for (field, value, most) in counts {
            if !(1..=most).contains(&value) {
                return Err(FieldError::new(
                    field,
                    format!("{value} is not in 1..={most}"),
                ));
            }
        }
        if !(self.clip > 0.0 && self.clip < 1.0) {
            return Err(FieldError::new(
                "clip",
                format!("{} is not in (0, 1)", self.clip),
            ));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(FieldError::new(
                "learning_rate",
                "must be a positive finite number",
            ));
        }
        for (field, value) in [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)] {
            if !(0.0..=1.0).contains(&value) {
                return Err(FieldError::new(field, format!("{value} is not in [0, 1]")));
            }
        }
        for (field, value) in [
            ("value_coefficient", self.value_coefficient),
            ("entropy_coefficient", self.entropy_coefficient),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(FieldError::new(field, "must be a finite number, 0 or more"));
            }
        }
        Ok(())
    }
}
