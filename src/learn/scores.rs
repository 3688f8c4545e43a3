//! From a part's scores to an action: clipped to the bounds for continuous actions, the
//! argmax for discrete ones (per component for multi-discrete ones, whose scores are one block
//! of nₖ per component, in order), and the softmax probabilities behind it.

use nalgebra::DVector;

use crate::domain::space::{Action, ActionSpace};

/// The index of the largest value, the lowest on ties; a NaN best is replaced by every next
/// index.
fn argmax(values: &[f64]) -> u32 {
    let mut best = 0usize;
    for (k, &s) in values.iter().enumerate().skip(1) {
        if s > values[best] || values[best].is_nan() {
            best = k;
        }
    }
    best as u32
}

/// Continuous: clip each score to its bounds (a NaN score becomes `low`). Discrete: the
/// largest score's index, the lowest on ties. Multi-discrete: the same within each
/// component's block.
pub fn action_from_scores(scores: &DVector<f64>, space: &ActionSpace) -> Action {
    match space {
        ActionSpace::Continuous { low, high } => Action::Continuous(
            scores
                .iter()
                .zip(low.iter().zip(high))
                .map(|(&s, (&lo, &hi))| (s as f32).max(lo).min(hi))
                .collect(),
        ),
        ActionSpace::Discrete { .. } => Action::Discrete(argmax(scores.as_slice())),
        ActionSpace::MultiDiscrete { nvec } => {
            let mut start = 0;
            Action::MultiDiscrete(
                nvec.iter()
                    .map(|&n| {
                        let end = start + n as usize;
                        let index = argmax(&scores.as_slice()[start..end]);
                        start = end;
                        index
                    })
                    .collect(),
            )
        }
    }
}

/// The probabilities of a categorical space's scores: the softmax of each block (one block for
/// a discrete space, one per component for a multi-discrete one), side by side; `None` for a
/// continuous space.
pub fn block_softmax(scores: &DVector<f64>, space: &ActionSpace) -> Option<DVector<f64>> {
    let blocks = space.blocks()?;
    let mut out = DVector::zeros(scores.len());
    let mut start = 0;
    for n in blocks {
        let block = DVector::from_column_slice(&scores.as_slice()[start..start + n]);
        out.rows_mut(start, n).copy_from(&softmax(&block));
        start += n;
    }
    Some(out)
}

/// Numerically stable softmax.
pub fn softmax(scores: &DVector<f64>) -> DVector<f64> {
    let max = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mut p = scores.map(|z| (z - max).exp());
    let total = p.sum();
    p /= total;
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multi_discrete_takes_the_argmax_and_the_softmax_of_each_block() {
        let space = ActionSpace::MultiDiscrete { nvec: vec![3, 2] };
        let scores = DVector::from_vec(vec![0.1, 2.0, 2.0, -1.0, f64::NAN]);
        // Ties go to the lowest index; a NaN loses to a number.
        assert_eq!(
            action_from_scores(&scores, &space),
            Action::MultiDiscrete(vec![1, 0])
        );
        let p = block_softmax(&DVector::from_vec(vec![0.0, 0.0, 0.0, 1.0, 1.0]), &space)
            .expect("categorical");
        for (got, want) in p.iter().zip([1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 0.5, 0.5]) {
            assert!((got - want).abs() < 1e-12);
        }
        assert!(block_softmax(
            &scores,
            &ActionSpace::Continuous {
                low: vec![0.0],
                high: vec![1.0]
            }
        )
        .is_none());
    }
}
