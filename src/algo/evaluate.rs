//! Scoring a policy version: episodes of a built-in simulator driven by the learner alone
//! (β = 0), the validation that "return the best π̂ᵢ on validation" ranks by.

use crate::domain::Evaluation;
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
/// (Σ falls / Σ laps), the SuperTuxKart measure.
pub fn evaluate(env: &mut dyn Env, policy: &Policy, run_seed: u64, episodes: u32) -> Evaluation {
    let reports: Vec<EpisodeReport> = (0..episodes)
        .map(|k| run_episode(env, policy, evaluation_seed(run_seed, k)))
        .collect();
    summarize(&reports)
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
