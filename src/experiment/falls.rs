//! `apprentice experiment falls`: falls per lap against the number of training data on
//! `track` for DAgger, SMILe, BC and Forward Training: Figure 2 of the DAgger paper (Ross,
//! Gordon & Bagnell 2011).

use crate::domain::Algorithm;

use super::report::{falls_per_lap, iteration_report, Report};
use super::trial::{base_spec, Outcome, Trial};
use super::ExperimentArgs;

/// One seed's trials: DAgger, SMILe, BC, and Forward Training with ten parts of the lap.
pub(super) fn trials(args: &ExperimentArgs, seed: u64) -> anyhow::Result<Vec<Trial>> {
    let mut forward = base_spec(args, Algorithm::Forward, seed, None)?;
    // Ten parts of 45 steps over the 450-step lap.
    forward.options.forward_steps_per_part = 45;
    forward.iterations = 10;
    Ok(vec![
        Trial::new(
            "DAgger",
            seed,
            0,
            base_spec(args, Algorithm::Dagger, seed, None)?,
        ),
        Trial::new(
            "SMILe",
            seed,
            0,
            base_spec(args, Algorithm::Smile, seed, None)?,
        ),
        Trial::new("BC", seed, 0, base_spec(args, Algorithm::Bc, seed, None)?),
        Trial::new("Forward", seed, 0, forward),
    ])
}

pub(super) fn report(outcomes: &[Outcome]) -> Report {
    iteration_report(
        outcomes,
        "Falls per lap on the track against training data",
        "Number of training data (labeled steps)",
        "Average falls per lap",
        falls_per_lap,
    )
}
