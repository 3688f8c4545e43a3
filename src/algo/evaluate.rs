//! Scoring a policy version: episodes of a built-in simulator driven by the learner alone
//! (β = 0), the validation that "return the best π̂ᵢ on validation" ranks by.

use crate::domain::{Evaluation, ScoreInterval, Validation};
use crate::envs::{Env, EpisodeReport, LAPS_FLOOR};
use rand::{Rng, SeedableRng};

use crate::learn::model::{ActContext, Policy};

/// Episode seeds of evaluation episodes: the same for every version, so versions are compared
/// on the same start states, and far from the seeds workers use for training rollouts.
pub fn evaluation_seed(run_seed: u64, episode: u32) -> u64 {
    run_seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0xE7A1_0000_0000 + u64::from(episode))
}

/// Runs one episode of `env` with `policy` acting at every step (a mixture draws its part
/// from a generator seeded by the episode seed).
pub fn run_episode(env: &mut dyn Env, policy: &Policy, episode_seed: u64) -> EpisodeReport {
    let mut observation = env.reset(episode_seed);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(episode_seed);
    for t in 0..env.horizon() {
        let context = ActContext {
            t,
            draw: rng.random(),
        };
        let action = policy.act(&observation, context);
        let transition = env.step(&action);
        observation = transition.observation;
        if transition.done {
            break;
        }
    }
    env.report()
}

/// Mean return and steps per episode; falls per lap pooled over all episodes
/// (Σ falls / Σ laps), the SuperTuxKart measure; `validation`'s score, and each episode's
/// with their [`ScoreInterval`]. Episode k is reset with [`evaluation_seed`]`(run_seed, k)`,
/// so evaluating a version on more episodes repeats the first ones exactly.
pub fn evaluate(
    env: &mut dyn Env,
    policy: &Policy,
    run_seed: u64,
    episodes: u32,
    validation: &Validation,
) -> Evaluation {
    let reports: Vec<EpisodeReport> = (0..episodes)
        .map(|k| run_episode(env, policy, evaluation_seed(run_seed, k)))
        .collect();
    let mut evaluation = summarize(&reports);
    evaluation.score = validation.score(&evaluation);
    evaluation.scores = reports
        .iter()
        .map(|r| episode_score(validation, r))
        .collect::<Option<Vec<f64>>>()
        .unwrap_or_default();
    evaluation.interval = ScoreInterval::of(&evaluation.scores);
    evaluation
}

/// One episode's validated score: its return, or the named field of the evaluation
/// (`falls_per_lap` is the episode's own falls over its laps, so the interval of a track
/// run's score is over episodes' rates, while its score pools them). `None` for a metric the
/// server's episodes do not measure.
pub fn episode_score(validation: &Validation, report: &EpisodeReport) -> Option<f64> {
    match validation.metric.as_deref() {
        None => Some(report.total_return),
        Some("falls_per_lap") => Some(f64::from(report.falls) / report.laps.max(LAPS_FLOOR)),
        Some("laps") => Some(report.laps),
        Some("mean_steps") => Some(f64::from(report.steps)),
        Some(_) => None,
    }
    .filter(|s| s.is_finite())
}

pub fn summarize(reports: &[EpisodeReport]) -> Evaluation {
    let n = reports.len().max(1) as f64;
    let falls: f64 = reports.iter().map(|r| f64::from(r.falls)).sum();
    let laps: f64 = reports.iter().map(|r| r.laps).sum();
    Evaluation {
        episodes: reports.len() as u32,
        mean_return: reports.iter().map(|r| r.total_return).sum::<f64>() / n,
        falls_per_lap: falls / laps.max(LAPS_FLOOR),
        laps: laps / n,
        mean_steps: reports.iter().map(|r| f64::from(r.steps)).sum::<f64>() / n,
        ..Default::default()
    }
}

/// The expert's own score on the same evaluation episodes, the level DAgger should reach.
pub fn evaluate_expert(env: &mut dyn Env, run_seed: u64, episodes: u32) -> Evaluation {
    let reports: Vec<EpisodeReport> = (0..episodes)
        .map(|k| {
            env.reset(evaluation_seed(run_seed, k));
            for _ in 0..env.horizon() {
                let action = env.expert_action();
                if env.step(&action).done {
                    break;
                }
            }
            env.report()
        })
        .collect();
    summarize(&reports)
}
