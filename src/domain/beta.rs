//! β schedules: βᵢ is the probability that a step of iteration i executes the expert's action
//! instead of the learner's, in DAgger's mixture πᵢ = βᵢ π* + (1 − βᵢ) π̂ᵢ.

use serde::{Deserialize, Serialize};

use super::error::FieldError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum BetaSchedule {
    /// βᵢ = β for every iteration. β = 1 is behaviour cloning's data collection.
    Constant { beta: f32 },
    /// βᵢ = pⁱ⁻¹: the expert's share decays geometrically (Ross et al. use p = 0.5 on Mario).
    Exponential { p: f32 },
    /// β₁ = 1 and βᵢ = 0 for i > 1, "often performs best in practice" (Section 3 of the paper);
    /// the default.
    #[default]
    FirstThenZero,
    /// βᵢ = max(0, 1 − (i − 1)/n): a linear ramp from 1 at i = 1 down to 0 at i = n + 1.
    Linear { iterations: u32 },
}

impl BetaSchedule {
    /// βᵢ for iteration `iteration` (1-based).
    pub fn beta(&self, iteration: u32) -> f32 {
        let i = iteration.max(1);
        match *self {
            BetaSchedule::Constant { beta } => beta,
            BetaSchedule::Exponential { p } => p.powi(i as i32 - 1),
            BetaSchedule::FirstThenZero => {
                if i == 1 {
                    1.0
                } else {
                    0.0
                }
            }
            BetaSchedule::Linear { iterations } => {
                (1.0 - (i - 1) as f32 / iterations.max(1) as f32).max(0.0)
            }
        }
    }

    pub fn validate(&self) -> Result<(), FieldError> {
        let (name, value) = match *self {
            BetaSchedule::Constant { beta } => ("beta", beta),
            BetaSchedule::Exponential { p } => ("p", p),
            BetaSchedule::FirstThenZero => return Ok(()),
            BetaSchedule::Linear { iterations } => {
                if iterations == 0 {
                    return Err(FieldError::new("iterations", "must be at least 1"));
                }
                return Ok(());
            }
        };
        if !(0.0..=1.0).contains(&value) {
            return Err(FieldError::new(
                name,
                format!("{value} is not a probability in [0, 1]"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedules_give_the_papers_betas() {
        let first = BetaSchedule::FirstThenZero;
        assert_eq!(
            (1..=4).map(|i| first.beta(i)).collect::<Vec<_>>(),
            [1.0, 0.0, 0.0, 0.0]
        );
        let decay = BetaSchedule::Exponential { p: 0.5 };
        assert_eq!(
            (1..=4).map(|i| decay.beta(i)).collect::<Vec<_>>(),
            [1.0, 0.5, 0.25, 0.125]
        );
        let constant = BetaSchedule::Constant { beta: 0.3 };
        assert_eq!(constant.beta(7), 0.3);
        let ramp = BetaSchedule::Linear { iterations: 4 };
        assert_eq!(
            (1..=6).map(|i| ramp.beta(i)).collect::<Vec<_>>(),
            [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
        );
        assert!(BetaSchedule::Linear { iterations: 0 }.validate().is_err());
    }

    #[test]
    fn probabilities_outside_unit_interval_are_rejected() {
        let err = BetaSchedule::Exponential { p: 1.5 }.validate().unwrap_err();
        assert_eq!(err.field, "p");
        assert!(BetaSchedule::Constant { beta: -0.1 }.validate().is_err());
    }
}
