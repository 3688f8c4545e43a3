//! From a part's scores to an action: clipped to the bounds for continuous actions, the
//! argmax for discrete ones, and the softmax probabilities behind it.

use nalgebra::DVector;

use crate::domain::space::{Action, ActionSpace};

/// Continuous: clip each score to its bounds (a NaN score becomes `low`). Discrete: the
/// largest score's index, the lowest on ties.
pub fn action_from_scores(scores: &DVector<f64>, space: &ActionSpace) -> Action {
    match space {
        ActionSpace::Continuous { low, high } => Action::Continuous(
            scores
                .iter()
                .zip(low.iter().zip(high))
                .map(|(&s, (&lo, &hi))| (s as f32).max(lo).min(hi))
                .collect(),
        ),
        ActionSpace::Discrete { .. } => {
            let mut best = 0usize;
            for (k, &s) in scores.iter().enumerate().skip(1) {
                if s > scores[best] || scores[best].is_nan() {
                    best = k;
                }
            }
            Action::Discrete(best as u32)
        }
    }
}

/// Numerically stable softmax.
pub fn softmax(scores: &DVector<f64>) -> DVector<f64> {
    let max = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mut p = scores.map(|z| (z - max).exp());
    let total = p.sum();
    p /= total;
    p
}
