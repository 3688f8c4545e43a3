//! `apprentice experiment gating`: return against labels asked for DAgger, HG-DAgger (the
//! expert labels only its takeovers; Kelly et al. 2019) and query-efficient DAgger (the expert
//! is asked where an ensemble disagrees, ThriftyDAgger's rule, with a label budget). No paper
//! figure: it compares what each gate costs in labels for the return it reaches.

use crate::domain::{Algorithm, Labeling, Run};

use super::report::{
    curve_plot, curve_table, falls_per_lap, groups, iteration_curves, mean_return, mean_std,
    over_seeds, raw_csv, Report,
};
use super::trial::{base_spec, Outcome, Trial};
use super::ExperimentArgs;

/// One seed's trials: DAgger, HG-DAgger, and the query-efficient variant asking about a tenth
/// of the steps, at most 400 labels an iteration.
pub(super) fn trials(args: &ExperimentArgs, seed: u64) -> anyhow::Result<Vec<Trial>> {
    let mut thrifty = base_spec(args, Algorithm::QueryEfficient, seed, None)?;
    thrifty.options.query_fraction = 0.1;
    thrifty.labeling = Labeling {
        budget_per_iteration: Some(400),
        ..Labeling::default()
    };
    Ok(vec![
        Trial::new(
            "DAgger",
            seed,
            0,
            base_spec(args, Algorithm::Dagger, seed, None)?,
        ),
        Trial::new(
            "HG-DAgger",
            seed,
            0,
            base_spec(args, Algorithm::HgDagger, seed, None)?,
        ),
        Trial::new("query-efficient", seed, 0, thrifty),
    ])
}

pub(super) fn report(outcomes: &[Outcome]) -> Report {
    let returns = iteration_curves(outcomes, mean_return);
    let falls = iteration_curves(outcomes, falls_per_lap);
    let mut md = String::from("Return per episode against labels asked:\n\n");
    md.push_str(&curve_table(
        &returns,
        "mean return of the version fit after the iteration",
    ));
    md.push_str(&totals_table(outcomes));
    Report {
        csv: raw_csv(outcomes),
        markdown: md,
        plots: vec![
            (
                "",
                curve_plot(
                    &returns,
                    "Return against labels asked",
                    "Labels asked (labeled steps in D)",
                    "Mean return per episode",
                ),
            ),
            (
                "_falls",
                curve_plot(
                    &falls,
                    "Falls per lap against labels asked",
                    "Labels asked (labeled steps in D)",
                    "Average falls per lap",
                ),
            ),
        ],
    }
}

/// Markdown: per algorithm, what it asked for over all iterations and where it ended.
fn totals_table(outcomes: &[Outcome]) -> String {
    let mut md = String::from("\nWhat each algorithm asked for, totals over all iterations (mean over seeds; the final return with its 95 % confidence interval over seeds, Student's t):\n\n| algorithm | steps rolled out | labels asked | fraction asked | labels saved vs DAgger | takeovers | final falls/lap | final return |\n|---|---|---|---|---|---|---|---|\n");
    let dagger_labels = mean_of(outcomes, "DAgger", |r| r.labeled_steps as f64);
    for group in groups(outcomes) {
        let steps = mean_of(outcomes, &group, |r| r.steps as f64);
        let labels = mean_of(outcomes, &group, |r| r.labeled_steps as f64);
        let takeovers = mean_of(outcomes, &group, |r| {
            r.iterations.iter().map(|s| s.takeovers as f64).sum()
        });
        let final_falls = mean_of(outcomes, &group, |r| {
            r.iterations.last().map_or(f64::NAN, falls_per_lap)
        });
        let finals: Vec<f64> = outcomes
            .iter()
            .filter(|o| o.trial.group == group)
            .map(|o| o.run.iterations.last().map_or(f64::NAN, mean_return))
            .collect();
        md.push_str(&format!(
            "| {group} | {steps:.0} | {labels:.0} | {:.3} | {:.0} | {takeovers:.1} | {final_falls:.2} | {} |\n",
            labels / steps.max(1.0),
            dagger_labels - labels,
            over_seeds(&finals, 1),
        ));
    }
    md
}

/// The mean over a group's seeds of `f` of its run.
fn mean_of(outcomes: &[Outcome], group: &str, f: impl Fn(&Run) -> f64) -> f64 {
    let values: Vec<f64> = outcomes
        .iter()
        .filter(|o| o.trial.group == group)
        .map(|o| f(&o.run))
        .collect();
    mean_std(&values).0
}
