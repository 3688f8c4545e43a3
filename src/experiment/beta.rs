//! `apprentice experiment beta`: DAgger with several β schedules (β₁ = 1 then 0, 0.5ⁱ⁻¹,
//! constant 0.5, a linear ramp, and β = 1, which is behaviour cloning): Figure 4 of the DAgger
//! paper, falls per lap against the number of training data.

use crate::domain::{Algorithm, BetaSchedule};

use super::report::{falls_per_lap, iteration_report, Report};
use super::trial::{base_spec, Outcome, Trial};
use super::ExperimentArgs;

/// One seed's trials: one DAgger run per schedule.
pub(super) fn trials(args: &ExperimentArgs, seed: u64) -> anyhow::Result<Vec<Trial>> {
    let n = args.iterations;
    let mut out = Vec::new();
    for (group, schedule) in [
        ("β₁ = 1, then 0", BetaSchedule::FirstThenZero),
        ("βᵢ = 0.5ⁱ⁻¹", BetaSchedule::Exponential { p: 0.5 }),
        ("βᵢ = 0.5", BetaSchedule::Constant { beta: 0.5 }),
        ("linear ramp", BetaSchedule::Linear { iterations: n / 2 }),
        ("β = 1 (BC)", BetaSchedule::Constant { beta: 1.0 }),
    ] {
        let mut spec = base_spec(args, Algorithm::Dagger, seed, None)?;
        spec.beta = schedule;
        out.push(Trial::new(group, seed, 0, spec));
    }
    Ok(out)
}

pub(super) fn report(outcomes: &[Outcome]) -> Report {
    iteration_report(
        outcomes,
        "DAgger's β schedules: falls per lap against training data",
        "Number of training data (labeled steps)",
        "Average falls per lap",
        falls_per_lap,
    )
}
