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
//! Return best π̂ᵢ on validation.                  [`race`](super::race::race) over the evaluations
//! ```

use rand::Rng;

pub use crate::domain::Quota;

/// The per-step β-mixture: true when this step executes the expert's action, which happens
/// with probability βᵢ. Sampling per step (rather than per episode) is the paper's choice.
pub fn expert_executes(beta: f32, rng: &mut impl Rng) -> bool {
    beta >= 1.0 || (beta > 0.0 && rng.random::<f32>() < beta)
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
