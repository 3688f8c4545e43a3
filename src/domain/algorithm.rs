//! The algorithms of the papers and their parameters, as a run spec names them. What each
//! one does is in `algo` (the rollout rules, β, assembling a version) and the trainer.

use serde::{Deserialize, Serialize};

use super::error::FieldError;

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
#[serde(default, deny_unknown_fields)]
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
    pub(super) fn validate(&self) -> Result<(), FieldError> {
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
