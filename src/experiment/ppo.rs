//! `apprentice experiment ppo`: MM, FILTER and GUITAR with PPO as the RL player, against
//! BC(πE) and BC(πE+πB), on the continuous `reach` simulator and on `track`: the comparison
//! of `guitar.rs` carried to continuous control. The
//! report follows the true return of the policy published after each outer iteration, and on
//! the track falls per lap.
//!
//! The uploaded data is the simulators' own expert, recorded here ([`record_expert`]): clean
//! demonstrations, and Gaussian-perturbed episodes as the offline data.

use crate::domain::{Action, ActionSpace, Algorithm, DatasetKind, EnvSpec, Transition};
use crate::report::plot::{Plot, Series, PALETTE};

use super::report::{
    curve_table_with, falls_per_lap, iteration_curves, mean_return, raw_csv, Curve, Report,
};
use super::trial::{Datasets, Outcome, Trial};
use super::ExperimentArgs;

/// One seed's trials: every algorithm on `reach` and on `track`, each with 10 expert
/// demonstrations and 10 episodes of the expert perturbed by noise 0.3.
pub(super) fn trials(args: &ExperimentArgs, seed: u64) -> anyhow::Result<Vec<Trial>> {
    let mut out = Vec::new();
    for env in ["reach", "track"] {
        let env = EnvSpec {
            name: env.into(),
            seed,
            horizon: None,
            image: None,
        };
        let datasets: Datasets = vec![
            (
                "expert".into(),
                DatasetKind::Expert,
                record_expert(&env, 10, 0.0, seed)?,
            ),
            (
                "offline".into(),
                DatasetKind::Offline,
                record_expert(&env, 10, 0.3, seed + 1)?,
            ),
        ];
        for (group, algorithm) in [
            ("MM", Algorithm::Mm),
            ("FILTER", Algorithm::Filter),
            ("GUITAR", Algorithm::Guitar),
            ("BC(πE)", Algorithm::BcExpert),
            ("BC(πE+πB)", Algorithm::BcMixed),
        ] {
            let mut spec = crate::envs::run_spec(env.clone(), algorithm)?;
            spec.name = format!("experiment-{}-{}-{seed}", env.name, algorithm.as_str());
            spec.seed = seed;
            spec.quota.episodes = 2;
            spec.evaluation_episodes = Some(args.evaluation_episodes);
            // The curves compare point by point: no race re-evaluates a version.
            spec.validation.race_episodes = Some(0);
            spec.iterations = if algorithm.is_irl() { 4 } else { 1 };
            out.push(Trial {
                datasets: datasets.clone(),
                ..Trial::new(group, seed, 0, spec)
            });
        }
    }
    Ok(out)
}

/// Episodes of a built-in simulator driven by its expert, every action perturbed by Gaussian
/// noise of standard deviation `noise` (times the action range) and clipped: demonstrations
/// with `noise` = 0, sub-optimal offline data above. Continuous action spaces only.
pub fn record_expert(
    env: &EnvSpec,
    episodes: u64,
    noise: f64,
    seed: u64,
) -> anyhow::Result<Vec<Transition>> {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut sim = crate::envs::make(env).map_err(anyhow::Error::msg)?;
    let ActionSpace::Continuous { low, high } = sim.action_space() else {
        anyhow::bail!(
            "record_expert perturbs continuous actions; {} has discrete ones",
            env.name
        );
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ (noise * 1e6) as u64);
    let normal = Normal::new(0.0, noise.max(0.0))?;
    let mut out = Vec::new();
    for episode in 0..episodes {
        let mut observation = sim.reset(seed.wrapping_mul(1_000).wrapping_add(episode));
        for t in 0..sim.horizon() {
            let Action::Continuous(mut a) = sim.expert_action() else {
                anyhow::bail!("the expert of {} gave a discrete action", env.name);
            };
            for (v, (&lo, &hi)) in a.iter_mut().zip(low.iter().zip(&high)) {
                let jitter = normal.sample(&mut rng) * f64::from(hi - lo);
                *v = (f64::from(*v) + jitter).clamp(f64::from(lo), f64::from(hi)) as f32;
            }
            let simulator_state = sim.simulator_state();
            let transition = sim.step(&Action::Continuous(a.clone()));
            out.push(Transition {
                episode,
                t,
                observation: std::mem::replace(&mut observation, transition.observation),
                action: Action::Continuous(a),
                simulator_state,
            });
            if transition.done {
                break;
            }
        }
    }
    Ok(out)
}

/// Per simulator, the true return (and on the track falls per lap) of the policy published
/// after each outer iteration.
pub(super) fn report(outcomes: &[Outcome]) -> Report {
    let (reach, track) = (on(outcomes, "reach"), on(outcomes, "track"));
    let mut md = String::from(
        "PPO answers the learned reward for MM, FILTER and GUITAR; BC fits once. Each cell: the mean over seeds [its 95 % confidence interval, Student's t].\n\n**reach**: true return of the policy published after each outer iteration (standing still scores about −79, the expert about −13).\n\n",
    );
    let reach_returns = iteration_curves(&reach, mean_return);
    md.push_str(&curve_table_with(&reach_returns, "mean true return", false));
    let track_returns = iteration_curves(&track, mean_return);
    md.push_str("\n**track**: true return per episode:\n\n");
    md.push_str(&curve_table_with(&track_returns, "mean true return", false));
    md.push_str("\n**track**: falls per lap:\n\n");
    md.push_str(&curve_table_with(
        &iteration_curves(&track, falls_per_lap),
        "falls per lap",
        false,
    ));
    Report {
        csv: env_csv(&[("reach", &reach), ("track", &track)]),
        markdown: md,
        plots: vec![
            (
                "",
                iteration_plot(&reach_returns, "reach: true return per outer iteration"),
            ),
            (
                "-track",
                iteration_plot(&track_returns, "track: true return per outer iteration"),
            ),
        ],
    }
}

/// The outcomes of the trials on simulator `name`.
fn on(outcomes: &[Outcome], name: &str) -> Vec<Outcome> {
    outcomes
        .iter()
        .filter(|o| o.trial.spec.environment.as_ref().map(|e| e.name.as_str()) == Some(name))
        .cloned()
        .collect()
}

/// The curves' mean true return against the outer iteration.
fn iteration_plot(curves: &[Curve], title: &str) -> Plot {
    Plot {
        title: title.into(),
        x_label: "Outer iteration".into(),
        y_label: "True return".into(),
        series: curves
            .iter()
            .enumerate()
            .map(|(k, (group, curve))| Series {
                name: group.clone(),
                color: PALETTE[k % PALETTE.len()],
                points: curve
                    .iter()
                    .enumerate()
                    .map(|(i, p)| ((i + 1) as f64, p.mean))
                    .collect(),
                reference: false,
            })
            .collect(),
    }
}

/// The raw CSVs of each simulator's outcomes under one header, with a first column naming it.
fn env_csv(by_env: &[(&str, &[Outcome])]) -> String {
    let mut csv = String::new();
    for (name, outcomes) in by_env {
        for (k, line) in raw_csv(outcomes).lines().enumerate() {
            match k {
                0 if csv.is_empty() => csv.push_str(&format!("env,{line}\n")),
                0 => {}
                _ => csv.push_str(&format!("{name},{line}\n")),
            }
        }
    }
    csv
}
