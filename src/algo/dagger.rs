//! DAgger, Algorithm 3.1 of Ross, Gordon & Bagnell (2011), and behaviour cloning as its β = 1
//! special case. The loop is spread over the service; each line lives here or names where:
//!
//! ```text
//! Initialize D ← ∅.                              store: an empty `steps` table for the run
//! Initialize π̂₁ to any policy in Π.              LinearPolicy::initial, stored as version 1
//! for i = 1 to N do
//!   Let πᵢ = βᵢπ* + (1 − βᵢ)π̂ᵢ.                  [`expert_executes`], per step, in each worker
//!   Sample T-step trajectories using πᵢ.          worker: episodes of the built-in simulator
//!   Get dataset Dᵢ = {(s, π*(s))} of visited      worker: `expert_label` on every step;
//!     states by πᵢ and actions given by expert.   store: rows tagged with iteration i
//!   Aggregate datasets: D ← D ∪ Dᵢ.               store::append_batch, each batch all or nothing
//!   Train classifier π̂ᵢ₊₁ on D.                   trainer: when [`Quota::is_met`] for iteration i
//! end for
//! Return best π̂ᵢ on validation.                  [`best_version`] over the evaluations
//! ```

use rand::Rng;

pub use crate::domain::Quota;
use crate::domain::{Evaluation, Validation};

/// The per-step β-mixture: true when this step executes the expert's action, which happens
/// with probability βᵢ. Sampling per step (rather than per episode) is the paper's choice.
pub fn expert_executes(beta: f32, rng: &mut impl Rng) -> bool {
    beta >= 1.0 || (beta > 0.0 && rng.random::<f32>() < beta)
}

/// "Return best π̂ᵢ on validation": of the versions whose evaluation has all `wanted`
/// episodes (the spec's `evaluation_episodes`; the server's own evaluations always do,
/// workers' reports once they are in), the one with the best score under `validation` (the
/// highest mean return unless it names another metric or asks to minimise); on a tie the
/// earlier (trained on less data) wins. `None` when no version is ranked yet.
pub fn best_version(
    evaluated: &[(u32, Evaluation)],
    validation: &Validation,
    wanted: u32,
) -> Option<u32> {
    let mut best: Option<(u32, f64)> = None;
    for (version, evaluation) in evaluated {
        if evaluation.episodes < wanted.max(1) {
            continue;
        }
        let Some(score) = validation.score(evaluation) else {
            continue;
        };
        if best.is_none_or(|(_, best_score)| validation.better(score, best_score)) {
            best = Some((*version, score));
        }
    }
    best.map(|(version, _)| version)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_mixture_executes_the_expert_with_probability_beta() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 20_000;
        let expert = (0..n).filter(|_| expert_executes(0.3, &mut rng)).count();
        let share = expert as f64 / n as f64;
        assert!((share - 0.3).abs() < 0.015, "expert share {share}");
        assert!((0..100).all(|_| expert_executes(1.0, &mut rng)));
        assert!((0..100).all(|_| !expert_executes(0.0, &mut rng)));
    }

    #[test]
    fn the_best_version_is_the_highest_return() {
        let eval = |r| Evaluation {
            episodes: 5,
            mean_return: r,
            ..Default::default()
        };
        let by_return = Validation::default();
        assert_eq!(
            best_version(
                &[
                    (2, eval(1.0)),
                    (3, eval(5.0)),
                    (4, eval(5.0)),
                    (5, eval(2.0))
                ],
                &by_return,
                5
            ),
            Some(3)
        );
        assert_eq!(best_version(&[], &by_return, 5), None);
    }

    #[test]
    fn the_best_version_may_minimise_a_named_metric_over_complete_evaluations() {
        let eval = |episodes, crashes: f64| Evaluation {
            episodes,
            mean_return: -crashes,
            metrics: [("crashes".to_string(), crashes)].into(),
            ..Default::default()
        };
        let fewest_crashes = Validation {
            metric: Some("crashes".into()),
            goal: crate::domain::ValidationGoal::Minimize,
            ..Default::default()
        };
        let evaluated = [
            (2, eval(3, 4.0)),
            (3, eval(3, 1.0)),
            // Fewer crashes, but only 2 of its 3 episodes are in: not ranked yet.
            (4, eval(2, 0.0)),
            (5, eval(3, 2.0)),
        ];
        assert_eq!(best_version(&evaluated, &fewest_crashes, 3), Some(3));
        let no_such_metric = Validation {
            metric: Some("success".into()),
            ..Default::default()
        };
        assert_eq!(best_version(&evaluated, &no_such_metric, 3), None);
    }

    #[test]
    fn quotas_need_every_nonzero_bound() {
        let quota = Quota {
            episodes: 2,
            steps: 100,
        };
        assert!(!quota.is_met(150, 1));
        assert!(!quota.is_met(50, 3));
        assert!(quota.is_met(100, 2));
    }
}
