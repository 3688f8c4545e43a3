//! What the experiments' reports share: the [`Report`] an experiment writes (CSV, markdown,
//! SVG plots), the mean over seeds with its 95 % interval, per-iteration curves of a metric
//! with their markdown tables and plots, and the raw per-iteration CSV.

use crate::domain::{IterationSummary, Run, ScoreInterval};
use crate::report::plot::{Plot, Series, PALETTE};

use super::trial::Outcome;

/// An experiment's results: `NAME.csv`, `NAME.md` and one `NAME{suffix}.svg` per plot.
pub(super) struct Report {
    pub(super) csv: String,
    pub(super) markdown: String,
    pub(super) plots: Vec<(&'static str, Plot)>,
}

/// Mean and sample standard deviation.
pub(super) fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// The mean of `values` over seeds with its 95 % confidence interval (Student's t, as a
/// version's evaluation carries it: [`ScoreInterval`]), `"12.30 [10.10, 14.50]"`, to
/// `decimals` places. Values that are not finite (an iteration not evaluated) are left out;
/// with one value left there is no interval, only the value; with none, `"–"`.
pub(super) fn over_seeds(values: &[f64], decimals: usize) -> String {
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    match (finite.as_slice(), ScoreInterval::of(&finite)) {
        ([], _) => "–".into(),
        (_, Some(i)) => format!(
            "{:.d$} [{:.d$}, {:.d$}]",
            i.mean,
            i.low,
            i.high,
            d = decimals
        ),
        ([only, ..], None) => format!("{only:.decimals$}"),
    }
}

/// What [`over_seeds`] prints, for a table's caption.
pub(super) const OVER_SEEDS: &str =
    "mean over seeds [95 % confidence interval of the mean, Student's t]";

/// The groups in the order the trials named them.
pub(super) fn groups(outcomes: &[Outcome]) -> Vec<String> {
    let mut groups: Vec<String> = Vec::new();
    for o in outcomes {
        if !groups.contains(&o.trial.group) {
            groups.push(o.trial.group.clone());
        }
    }
    groups
}

/// One iteration of a curve: the seeds' mean training data, and the seeds' values of a
/// metric with their mean.
pub(super) struct Point {
    pub(super) data: f64,
    pub(super) mean: f64,
    pub(super) values: Vec<f64>,
}

/// A group's points, one per iteration.
pub(super) type Curve = (String, Vec<Point>);

/// Per group and iteration, the seeds' mean training data and their values of `metric`.
pub(super) fn iteration_curves(
    outcomes: &[Outcome],
    metric: impl Fn(&IterationSummary) -> f64,
) -> Vec<Curve> {
    groups(outcomes)
        .into_iter()
        .map(|group| {
            let runs: Vec<&Run> = outcomes
                .iter()
                .filter(|o| o.trial.group == group)
                .map(|o| &o.run)
                .collect();
            let iterations = runs.iter().map(|r| r.iterations.len()).min().unwrap_or(0);
            let curve = (0..iterations)
                .map(|k| {
                    // Labels collected so far: the data DAgger's fit sees, and what SMILe's
                    // and Forward Training's parts were trained on together.
                    let data: Vec<f64> = runs
                        .iter()
                        .map(|r| {
                            r.iterations[..=k]
                                .iter()
                                .map(|s| s.labeled_steps as f64)
                                .sum()
                        })
                        .collect();
                    let values: Vec<f64> = runs.iter().map(|r| metric(&r.iterations[k])).collect();
                    Point {
                        data: mean_std(&data).0,
                        mean: mean_std(&values).0,
                        values,
                    }
                })
                .collect();
            (group, curve)
        })
        .collect()
}

/// One row per trial and iteration: the iteration's counts and its evaluation.
pub(super) fn raw_csv(outcomes: &[Outcome]) -> String {
    let mut out = String::from(
        "group,seed,horizon,iteration,beta,steps,labeled_steps,takeovers,dataset_size,falls_per_lap,laps,mean_return,episodes,return_low,return_high,fit_seconds\n",
    );
    for o in outcomes {
        for s in &o.run.iterations {
            let e = s.evaluation.clone().unwrap_or_default();
            // The evaluation's own 95 % interval over its episodes (empty under two episodes).
            let (low, high) = e.interval.map_or((String::new(), String::new()), |i| {
                (format!("{:.3}", i.low), format!("{:.3}", i.high))
            });
            out.push_str(&format!(
                "{},{},{},{},{:.4},{},{},{},{},{:.4},{:.4},{:.3},{},{},{},{:.6}\n",
                o.trial.group,
                o.trial.seed,
                o.trial.horizon,
                s.iteration,
                s.beta,
                s.steps,
                s.labeled_steps,
                s.takeovers,
                s.dataset_size,
                e.falls_per_lap,
                e.laps,
                e.mean_return,
                e.episodes,
                low,
                high,
                s.fit_seconds
            ));
        }
    }
    out
}

/// The curves' means against their training data, one series per group.
pub(super) fn curve_plot(curves: &[Curve], title: &str, x_label: &str, y_label: &str) -> Plot {
    Plot {
        title: title.into(),
        x_label: x_label.into(),
        y_label: y_label.into(),
        series: curves
            .iter()
            .enumerate()
            .map(|(k, (group, curve))| Series {
                name: group.clone(),
                color: PALETTE[k % PALETTE.len()],
                points: curve.iter().map(|p| (p.data, p.mean)).collect(),
                reference: false,
            })
            .collect(),
    }
}

/// Markdown: one row per iteration, per group "mean [interval] (data)".
pub(super) fn curve_table(curves: &[Curve], what: &str) -> String {
    curve_table_with(curves, what, true)
}

/// [`curve_table`], with the training data in parentheses or not.
pub(super) fn curve_table_with(curves: &[Curve], what: &str, show_data: bool) -> String {
    let mut md = format!(
        "| iteration | {} |\n|---|{}\n",
        curves
            .iter()
            .map(|(g, _)| g.as_str())
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(curves.len())
    );
    let rows = curves.iter().map(|(_, c)| c.len()).max().unwrap_or(0);
    for k in 0..rows {
        md.push_str(&format!("| {} |", k + 1));
        for (_, curve) in curves {
            match curve.get(k) {
                Some(p) if show_data => {
                    md.push_str(&format!(" {} ({:.0}) |", over_seeds(&p.values, 2), p.data))
                }
                Some(p) => md.push_str(&format!(" {} |", over_seeds(&p.values, 2))),
                None => md.push_str(" |"),
            }
        }
        md.push('\n');
    }
    if show_data {
        md.push_str(&format!(
            "\nEach cell: {what}, {OVER_SEEDS}, with the mean number of training data (expert labels collected so far) in parentheses.\n"
        ));
    } else {
        md.push_str(&format!("\nEach cell: {what}, {OVER_SEEDS}.\n"));
    }
    md
}

/// An iteration's evaluated falls per lap (NaN when it was not evaluated).
pub(super) fn falls_per_lap(s: &IterationSummary) -> f64 {
    s.evaluation.as_ref().map_or(f64::NAN, |e| e.falls_per_lap)
}

/// An iteration's evaluated mean return (NaN when it was not evaluated).
pub(super) fn mean_return(s: &IterationSummary) -> f64 {
    s.evaluation
        .as_ref()
        .map(|e| e.mean_return)
        .unwrap_or(f64::NAN)
}

/// The report of a comparison along iterations: the raw CSV, a table of falls per lap and one
/// plot of `metric` against training data.
pub(super) fn iteration_report(
    outcomes: &[Outcome],
    title: &str,
    x_label: &str,
    y_label: &str,
    metric: impl Fn(&IterationSummary) -> f64,
) -> Report {
    let curves = iteration_curves(outcomes, metric);
    Report {
        csv: raw_csv(outcomes),
        markdown: curve_table(
            &curves,
            "falls per lap of the version fit after the iteration",
        ),
        plots: vec![("", curve_plot(&curves, title, x_label, y_label))],
    }
}
