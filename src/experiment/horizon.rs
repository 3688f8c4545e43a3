//! `apprentice experiment horizon`: the total cost over T steps of BC's and DAgger's final
//! policies against the horizon T, with the log-log slopes: the reduction argument of the
//! DAgger paper (Ross, Gordon & Bagnell 2011) bounds behaviour cloning's cost by O(εT²) and
//! DAgger's by O(εT), so the slopes should come out near 2 and 1.
//!
//! The cost is measured here, not by the server: the final published policy drives the track
//! alone and every step where it acts differently from the expert counts.

use anyhow::Context;

use crate::domain::{Action, Algorithm, EnvSpec};
use crate::learn::model::{ActContext, Policy};
use crate::report::plot::{Plot, Series, PALETTE};

use super::report::{mean_std, over_seeds, Report, OVER_SEEDS};
use super::trial::{base_spec, Outcome, Trial};
use super::ExperimentArgs;

/// The horizons T compared.
const HORIZONS: [u32; 5] = [50, 100, 200, 400, 800];

/// One seed's trials: BC and DAgger at every horizon, at most 5 iterations each.
pub(super) fn trials(args: &ExperimentArgs, seed: u64) -> anyhow::Result<Vec<Trial>> {
    let mut out = Vec::new();
    for horizon in HORIZONS {
        for (group, algorithm) in [("BC", Algorithm::Bc), ("DAgger", Algorithm::Dagger)] {
            let mut spec = base_spec(args, algorithm, seed, Some(horizon))?;
            spec.iterations = args.iterations.min(5);
            out.push(Trial::new(group, seed, horizon, spec));
        }
    }
    Ok(out)
}

/// Per group, the (T, cost) of each of its trials.
type Costs = Vec<(String, Vec<(u32, f64)>)>;

pub(super) fn report(outcomes: &[Outcome]) -> anyhow::Result<Report> {
    let (csv, by_group) = costs(outcomes)?;
    let horizons: Vec<u32> = {
        let mut h: Vec<u32> = outcomes.iter().map(|o| o.trial.horizon).collect();
        h.sort_unstable();
        h.dedup();
        h
    };
    let mut md = cost_table(&horizons, &by_group);
    let (series, slopes) = log_log_series(&horizons, &by_group);
    md.push_str("\nLog-log slope of cost against T (2 means εT², 1 means εT):\n\n");
    for (group, slope) in &slopes {
        md.push_str(&format!("- {group}: {slope:.2}\n"));
        println!("log-log slope of {group}: {slope:.2}");
    }
    Ok(Report {
        csv,
        markdown: md,
        plots: vec![(
            "",
            Plot {
                title: "Total cost against horizon (log-log)".into(),
                x_label: "log10 T".into(),
                y_label: "log10 total cost".into(),
                series,
            },
        )],
    })
}

/// Rolls out every trial's final policy: the CSV of its cost, and the costs by group.
fn costs(outcomes: &[Outcome]) -> anyhow::Result<(String, Costs)> {
    let mut csv = String::from("group,seed,horizon,cost,final_falls_per_lap,dataset_size\n");
    let mut by_group: Costs = Vec::new();
    for o in outcomes {
        let env_spec = o
            .run
            .spec
            .environment
            .clone()
            .context("horizon trials run on the track")?;
        let cost = total_cost(&o.policy, &env_spec, o.trial.seed, 10)?;
        let last = o.run.iterations.last();
        csv.push_str(&format!(
            "{},{},{},{cost:.2},{:.4},{}\n",
            o.trial.group,
            o.trial.seed,
            o.trial.horizon,
            last.and_then(|s| s.evaluation.as_ref())
                .map_or(f64::NAN, |e| e.falls_per_lap),
            last.map_or(0, |s| s.dataset_size)
        ));
        match by_group.iter_mut().find(|(g, _)| *g == o.trial.group) {
            Some((_, costs)) => costs.push((o.trial.horizon, cost)),
            None => by_group.push((o.trial.group.clone(), vec![(o.trial.horizon, cost)])),
        }
    }
    Ok((csv, by_group))
}

/// The costs at horizon `h`.
fn at_horizon(costs: &[(u32, f64)], h: u32) -> Vec<f64> {
    costs
        .iter()
        .filter(|(t, _)| *t == h)
        .map(|(_, c)| *c)
        .collect()
}

/// Markdown: one row per horizon, per group the cost's mean over seeds with its interval.
fn cost_table(horizons: &[u32], by_group: &Costs) -> String {
    let mut md = format!("Total cost over T steps of the final policy driving alone (steps where it acts differently from the expert), {OVER_SEEDS}:\n\n| T |");
    for (group, _) in by_group {
        md.push_str(&format!(" {group} |"));
    }
    md.push_str(&format!("\n|---|{}\n", "---|".repeat(by_group.len())));
    for &h in horizons {
        md.push_str(&format!("| {h} |"));
        for (_, costs) in by_group {
            md.push_str(&format!(" {} |", over_seeds(&at_horizon(costs, h), 1)));
        }
        md.push('\n');
    }
    md
}

/// Per group, its mean cost against T on log-log axes, and the slope of that line.
fn log_log_series(horizons: &[u32], by_group: &Costs) -> (Vec<Series>, Vec<(String, f64)>) {
    let mut series = Vec::new();
    let mut slopes = Vec::new();
    for (k, (group, costs)) in by_group.iter().enumerate() {
        let points: Vec<(f64, f64)> = horizons
            .iter()
            .map(|&h| (f64::from(h), mean_std(&at_horizon(costs, h)).0))
            .collect();
        slopes.push((group.clone(), log_log_slope(&points)));
        series.push(Series {
            name: group.clone(),
            color: PALETTE[k % PALETTE.len()],
            points: points
                .iter()
                .filter(|(_, y)| *y > 0.0)
                .map(|(x, y)| (x.log10(), y.log10()))
                .collect(),
            reference: false,
        });
    }
    (series, slopes)
}

/// The horizon experiment's cost of a policy over T steps: the steps where the learner,
/// driving alone, acts differently from the expert in the state it reached (steering off by
/// more than 0.1 or throttle off by more than 0.1), the 0-1 surrogate loss the reduction
/// bounds, summed over the episode; averaged over `episodes` evaluation starts.
fn total_cost(
    policy: &Policy,
    env_spec: &EnvSpec,
    seed: u64,
    episodes: u32,
) -> anyhow::Result<f64> {
    let mut env = crate::envs::make(env_spec).map_err(anyhow::Error::msg)?;
    let mut total = 0.0;
    for k in 0..episodes {
        let mut observation = env.reset(crate::algo::evaluate::evaluation_seed(seed, k));
        for t in 0..env.horizon() {
            let action = policy.act(&observation, ActContext { t, draw: 0.0 });
            let mistake = match (&action, env.expert_action()) {
                (Action::Continuous(a), Action::Continuous(e)) => {
                    a.iter().zip(&e).any(|(a, e)| (a - e).abs() > 0.1)
                }
                (a, e) => *a != e,
            };
            total += f64::from(u8::from(mistake));
            let transition = env.step(&action);
            observation = transition.observation;
            if transition.done {
                break;
            }
        }
    }
    Ok(total / f64::from(episodes.max(1)))
}

/// Least-squares slope of log y against log x.
fn log_log_slope(points: &[(f64, f64)]) -> f64 {
    let logs: Vec<(f64, f64)> = points
        .iter()
        .filter(|(x, y)| *x > 0.0 && *y > 0.0)
        .map(|(x, y)| (x.ln(), y.ln()))
        .collect();
    let n = logs.len() as f64;
    if logs.len() < 2 {
        return f64::NAN;
    }
    let mx = logs.iter().map(|p| p.0).sum::<f64>() / n;
    let my = logs.iter().map(|p| p.1).sum::<f64>() / n;
    let sxy: f64 = logs.iter().map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = logs.iter().map(|(x, _)| (x - mx).powi(2)).sum();
    sxy / sxx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slopes_of_power_laws() {
        let quadratic: Vec<(f64, f64)> = [10.0, 20.0, 40.0]
            .iter()
            .map(|&t| (t, 3.0 * t * t))
            .collect();
        assert!((log_log_slope(&quadratic) - 2.0).abs() < 1e-9);
        let linear: Vec<(f64, f64)> = [10.0, 20.0, 40.0].iter().map(|&t| (t, 0.5 * t)).collect();
        assert!((log_log_slope(&linear) - 1.0).abs() < 1e-9);
    }
}
