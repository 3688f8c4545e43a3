//! Multinomial logistic (softmax) regression for discrete actions.
//!
//! When the expert answers with one of a few discrete actions, regressing on one-hot targets
//! works but gives no calibrated confidence. Softmax regression fits class probabilities
//! directly, which also gives DAgger a measure of uncertainty (how sure the policy is about a
//! state) for deciding where to ask the expert. The objective is convex, so a deterministic
//! quasi-Newton method (L-BFGS) reaches the same optimum from any start, and a warm start from
//! the previous refit only makes it faster.

use std::collections::VecDeque;

use nalgebra::DMatrix;

use super::LearnError;
use crate::domain::LogisticConfig;

/// How many past steps L-BFGS remembers to approximate the curvature.
const MEMORY: usize = 10;
/// The fit stops once every entry of the gradient is at most this in absolute value.
const GRADIENT_TOLERANCE: f64 = 1e-6;
/// The fit stops once an iteration lowers the objective by less than this relative amount.
const RELATIVE_DECREASE_TOLERANCE: f64 = 1e-12;
/// Sufficient-decrease constant c of the Armijo condition f(W + tD) ≤ f(W) + c·t·⟨D, ∇f⟩.
const ARMIJO: f64 = 1e-4;
/// How many times a step may be halved before the fit concludes it cannot make progress.
const MAX_BACKTRACKS: usize = 50;

/// The objective being minimised, with the data it needs.
struct Objective<'a> {
    phis: &'a DMatrix<f64>,
    labels: &'a [u32],
    /// wᵢ / Σⱼ wⱼ, so the loss is a weighted mean.
    normalized_weights: Vec<f64>,
    l2: f64,
}

impl Objective<'_> {
    /// Returns f(W) and ∇f(W) (classes×d):
    ///
    /// zᵢ = W φᵢ, pᵢ = softmax(zᵢ), f = Σᵢ ŵᵢ (log Σ_b exp z_ib − z_i,yᵢ) + (l2/2)‖W‖²,
    /// ∇f = Σᵢ ŵᵢ (pᵢ − e_yᵢ) φᵢᵀ + l2·W, with ŵᵢ = wᵢ/Σⱼwⱼ. The log-sum-exp subtracts
    /// max_b z_ib first so no exponential overflows.
    fn evaluate(&self, w: &DMatrix<f64>) -> (f64, DMatrix<f64>) {
        let n = self.phis.nrows();
        let classes = w.nrows();
        // N×K scores; becomes the residual ŵᵢ(pᵢ − e_yᵢ) in place.
        let mut z = self.phis * w.transpose();
        let mut loss = 0.0;
        {
            let zs = z.as_mut_slice(); // column-major: z[i, k] = zs[i + k n]
            for (i, (&label, &weight)) in
                self.labels.iter().zip(&self.normalized_weights).enumerate()
            {
                let label = label as usize;
                let max = (0..classes)
                    .map(|k| zs[i + k * n])
                    .fold(f64::NEG_INFINITY, f64::max);
                let label_margin = zs[i + label * n] - max;
                let mut total = 0.0;
                for k in 0..classes {
                    let e = (zs[i + k * n] - max).exp();
                    zs[i + k * n] = e;
                    total += e;
                }
                // −log pᵢ,yᵢ = log Σ_b exp(z_ib − max) − (z_iyᵢ − max); total ≥ 1.
                loss += weight * (total.ln() - label_margin);
                for k in 0..classes {
                    let p = zs[i + k * n] / total;
                    let target = if k == label { 1.0 } else { 0.0 };
                    zs[i + k * n] = weight * (p - target);
                }
            }
        }
        let mut gradient = z.tr_mul(self.phis); // K×d
        add_scaled(&mut gradient, self.l2, w);
        let value = loss + 0.5 * self.l2 * w.norm_squared();
        (value, gradient)
    }
}

/// Softmax regression: p(a|x) = exp(wₐ·φ(x)) / Σ_b exp(w_b·φ(x)), fit by minimising the
/// weighted mean cross-entropy plus an l2 penalty:
///
/// f(W) = (1/Σᵢwᵢ) Σᵢ wᵢ · (−log p(yᵢ|xᵢ)) + (l2/2)‖W‖²_F
///
/// `phis` holds one feature vector per row (N×d), `labels` the expert's action per row,
/// `weights` optional per-sample weights (e.g. inverse class frequency, so rare actions are not
/// drowned out; `None` means all 1). Returns W as classes×d, one row wₐ per action.
///
/// The minimiser is L-BFGS (memory 10) with a backtracking Armijo line search, starting from
/// `warm_start` (e.g. the previous refit's weights) or zeros; see [`LogisticConfig`] for the
/// stopping rules. It is deterministic: the same inputs give bit-identical weights.
///
/// Errors: no rows or all weights zero ([`LearnError::EmptyData`]); `labels`, `weights` or
/// `warm_start` of the wrong size ([`LearnError::ShapeMismatch`]); a label ≥ `classes`
/// ([`LearnError::LabelOutOfRange`]); a negative or non-finite weight; non-finite features or
/// warm start; `classes` = 0 or a bad config ([`LearnError::InvalidConfig`]).
pub fn fit_logistic(
    phis: &DMatrix<f64>,
    labels: &[u32],
    classes: usize,
    weights: Option<&[f64]>,
    config: &LogisticConfig,
    warm_start: Option<&DMatrix<f64>>,
) -> Result<DMatrix<f64>, LearnError> {
    config
        .validate()
        .map_err(|e| LearnError::InvalidConfig(e.to_string()))?;
    let normalized_weights = checked_weights(phis, labels, classes, weights)?;
    let start = starting_point(warm_start, classes, phis.ncols())?;
    let objective = Objective {
        phis,
        labels,
        normalized_weights,
        l2: config.l2,
    };
    Ok(lbfgs(&objective, start, config))
}

/// The sample weights wᵢ / Σⱼ wⱼ, once the data is known to fit: one finite feature row and
/// one label below `classes` per sample, weights finite, not negative and not all zero.
fn checked_weights(
    phis: &DMatrix<f64>,
    labels: &[u32],
    classes: usize,
    weights: Option<&[f64]>,
) -> Result<Vec<f64>, LearnError> {
    let n = phis.nrows();
    if classes == 0 {
        return Err(LearnError::InvalidConfig(
            "logistic regression needs at least 1 class, got 0".into(),
        ));
    }
    if n == 0 {
        return Err(LearnError::EmptyData("the feature matrix has no rows"));
    }
    if labels.len() != n {
        return Err(LearnError::ShapeMismatch {
            what: "number of labels (one per feature row)",
            expected: n,
            found: labels.len(),
        });
    }
    check_labels(labels, classes)?;
    let raw_weights: Vec<f64> = match weights {
        None => vec![1.0; n],
        Some(ws) => {
            if ws.len() != n {
                return Err(LearnError::ShapeMismatch {
                    what: "number of sample weights (one per feature row)",
                    expected: n,
                    found: ws.len(),
                });
            }
            check_sample_weights(ws)?;
            ws.to_vec()
        }
    };
    let total: f64 = raw_weights.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return Err(LearnError::EmptyData("every sample weight is zero"));
    }
    if !phis.iter().all(|v| v.is_finite()) {
        return Err(LearnError::NonFinite("the feature matrix"));
    }
    Ok(raw_weights.iter().map(|x| x / total).collect())
}

/// Every label names one of the `classes`.
pub(super) fn check_labels(labels: &[u32], classes: usize) -> Result<(), LearnError> {
    match labels
        .iter()
        .enumerate()
        .find(|&(_, &l)| l as usize >= classes)
    {
        Some((index, &label)) => Err(LearnError::LabelOutOfRange {
            index,
            label,
            classes,
        }),
        None => Ok(()),
    }
}

/// Every sample weight is finite and not negative.
pub(super) fn check_sample_weights(weights: &[f64]) -> Result<(), LearnError> {
    match weights
        .iter()
        .enumerate()
        .find(|&(_, &w)| !(w.is_finite() && w >= 0.0))
    {
        Some((index, &weight)) => Err(LearnError::InvalidWeight { index, weight }),
        None => Ok(()),
    }
}

/// The weights L-BFGS starts from: the warm start when its shape fits, else zeros.
fn starting_point(
    warm_start: Option<&DMatrix<f64>>,
    classes: usize,
    d: usize,
) -> Result<DMatrix<f64>, LearnError> {
    let Some(start) = warm_start else {
        return Ok(DMatrix::zeros(classes, d));
    };
    if start.nrows() != classes {
        return Err(LearnError::ShapeMismatch {
            what: "warm start rows (one per class)",
            expected: classes,
            found: start.nrows(),
        });
    }
    if start.ncols() != d {
        return Err(LearnError::ShapeMismatch {
            what: "warm start columns (feature dimension)",
            expected: d,
            found: start.ncols(),
        });
    }
    if !start.iter().all(|v| v.is_finite()) {
        return Err(LearnError::NonFinite("the warm start"));
    }
    Ok(start.clone())
}

/// L-BFGS from `w`: at most `config.epochs` iterations, each a two-loop direction and a
/// backtracking Armijo line search, stopping on the gradient or relative-decrease tolerance.
fn lbfgs(objective: &Objective<'_>, mut w: DMatrix<f64>, config: &LogisticConfig) -> DMatrix<f64> {
    let (mut f, mut g) = objective.evaluate(&w);
    // (s, y, 1/⟨s, y⟩) of the most recent accepted steps, oldest first.
    let mut history: VecDeque<(DMatrix<f64>, DMatrix<f64>, f64)> = VecDeque::with_capacity(MEMORY);
    for _ in 0..config.epochs {
        if g.amax() <= GRADIENT_TOLERANCE {
            break;
        }
        let mut direction = lbfgs_direction(&g, &history);
        let mut slope = direction.dot(&g);
        if !(slope < 0.0 && slope.is_finite()) {
            // The curvature memory no longer gives a descent direction: start afresh.
            history.clear();
            direction = -&g;
            slope = -g.norm_squared();
        }
        let first_step = if history.is_empty() {
            config.learning_rate
        } else {
            1.0
        };
        let Some((candidate, fc, gc)) =
            line_search(objective, &w, f, &direction, slope, first_step)
        else {
            break; // No step lowers the objective measurably: numerically at the optimum.
        };
        let s = &candidate - &w;
        let y = &gc - &g;
        let sy = s.dot(&y);
        if sy > f64::EPSILON * y.norm_squared().max(f64::MIN_POSITIVE) {
            if history.len() == MEMORY {
                history.pop_front();
            }
            history.push_back((s, y, 1.0 / sy));
        }
        let decrease = f - fc;
        w = candidate;
        f = fc;
        g = gc;
        if decrease <= RELATIVE_DECREASE_TOLERANCE * f.abs().max(1.0) {
            break;
        }
    }
    w
}

/// Backtracking along `direction` from `step`, halving until the Armijo condition
/// f(W + tD) ≤ f(W) + c·t·⟨D, ∇f⟩ holds; the accepted point with its value and gradient.
fn line_search(
    objective: &Objective<'_>,
    w: &DMatrix<f64>,
    f: f64,
    direction: &DMatrix<f64>,
    slope: f64,
    mut step: f64,
) -> Option<(DMatrix<f64>, f64, DMatrix<f64>)> {
    for _ in 0..MAX_BACKTRACKS {
        let candidate = w + direction * step;
        let (fc, gc) = objective.evaluate(&candidate);
        if fc.is_finite() && fc <= f + ARMIJO * step * slope {
            return Some((candidate, fc, gc));
        }
        step *= 0.5;
    }
    None
}

/// target += a · x, element by element (nalgebra's `axpy` is for vectors only).
fn add_scaled(target: &mut DMatrix<f64>, a: f64, x: &DMatrix<f64>) {
    debug_assert_eq!(target.shape(), x.shape());
    for (t, &v) in target.as_mut_slice().iter_mut().zip(x.as_slice()) {
        *t += a * v;
    }
}

/// The L-BFGS two-loop recursion: −H∇f, where H approximates the inverse Hessian from the
/// remembered (s, y) pairs, scaled initially by γ = ⟨s, y⟩/⟨y, y⟩ of the newest pair.
fn lbfgs_direction(
    gradient: &DMatrix<f64>,
    history: &VecDeque<(DMatrix<f64>, DMatrix<f64>, f64)>,
) -> DMatrix<f64> {
    let mut q = gradient.clone();
    let mut alphas = Vec::with_capacity(history.len());
    for (s, y, rho) in history.iter().rev() {
        let alpha = rho * s.dot(&q);
        add_scaled(&mut q, -alpha, y);
        alphas.push(alpha);
    }
    if let Some((s, y, _)) = history.back() {
        q *= s.dot(y) / y.norm_squared();
    }
    for ((s, y, rho), alpha) in history.iter().zip(alphas.iter().rev()) {
        let beta = rho * y.dot(&q);
        add_scaled(&mut q, alpha - beta, s);
    }
    -q
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// Gaussian blobs: `counts[c]` points around `centers[c]` with standard deviation `spread`;
    /// features [x, y, 1].
    fn blobs(
        centers: &[[f64; 2]],
        counts: &[usize],
        spread: f64,
        seed: u64,
    ) -> (DMatrix<f64>, Vec<u32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let total: usize = counts.iter().sum();
        let mut phis = DMatrix::zeros(total, 3);
        let mut labels = Vec::with_capacity(total);
        let mut row = 0;
        for (c, (center, &count)) in centers.iter().zip(counts).enumerate() {
            for _ in 0..count {
                phis[(row, 0)] = center[0] + spread * rng.sample::<f64, _>(StandardNormal);
                phis[(row, 1)] = center[1] + spread * rng.sample::<f64, _>(StandardNormal);
                phis[(row, 2)] = 1.0;
                labels.push(c as u32);
                row += 1;
            }
        }
        (phis, labels)
    }

    fn predict(w: &DMatrix<f64>, phis: &DMatrix<f64>) -> Vec<u32> {
        let scores = phis * w.transpose();
        (0..phis.nrows())
            .map(|i| {
                let row = scores.row(i);
                let mut best = 0;
                for k in 1..row.len() {
                    if row[k] > row[best] {
                        best = k;
                    }
                }
                best as u32
            })
            .collect()
    }

    #[test]
    fn separates_three_blobs() {
        let (phis, labels) = blobs(
            &[[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]],
            &[200, 200, 200],
            0.5,
            1,
        );
        let w =
            fit_logistic(&phis, &labels, 3, None, &LogisticConfig::default(), None).expect("fit");
        assert_eq!(w.shape(), (3, 3));
        let predicted = predict(&w, &phis);
        let correct = predicted
            .iter()
            .zip(&labels)
            .filter(|(p, l)| p == l)
            .count();
        let accuracy = correct as f64 / labels.len() as f64;
        assert!(accuracy >= 0.98, "accuracy {accuracy}");
    }

    #[test]
    fn reaches_the_optimum_and_warm_start_agrees() {
        let (phis, labels) = blobs(
            &[[0.0, 0.0], [1.0, 0.5], [0.0, 1.0]],
            &[100, 80, 60],
            0.7,
            2,
        );
        let config = LogisticConfig {
            l2: 0.01,
            ..LogisticConfig::default()
        };
        let w = fit_logistic(&phis, &labels, 3, None, &config, None).expect("fit");
        let objective = Objective {
            phis: &phis,
            labels: &labels,
            normalized_weights: vec![1.0 / 240.0; 240],
            l2: 0.01,
        };
        let (_, g) = objective.evaluate(&w);
        assert!(g.amax() <= 1e-5, "gradient {}", g.amax());
        let start = DMatrix::from_element(3, 3, 0.5);
        let warm = fit_logistic(&phis, &labels, 3, None, &config, Some(&start)).expect("fit");
        assert!((warm - &w).amax() < 1e-4);
        // Deterministic.
        let again = fit_logistic(&phis, &labels, 3, None, &config, None).expect("fit");
        assert_eq!(again, w);
    }

    #[test]
    fn inverse_frequency_weights_help_the_minority() {
        // 95 / 5 imbalance with overlapping classes.
        let (phis, labels) = blobs(&[[0.0, 0.0], [1.5, 0.0]], &[950, 50], 1.0, 3);
        let config = LogisticConfig::default();
        let counts = [950.0, 50.0];
        let weights: Vec<f64> = labels
            .iter()
            .map(|&l| 1000.0 / (2.0 * counts[l as usize]))
            .collect();
        let plain = fit_logistic(&phis, &labels, 2, None, &config, None).expect("fit");
        let weighted = fit_logistic(&phis, &labels, 2, Some(&weights), &config, None).expect("fit");
        let recall = |w: &DMatrix<f64>| {
            let predicted = predict(w, &phis);
            let hits = predicted
                .iter()
                .zip(&labels)
                .filter(|&(&p, &l)| l == 1 && p == 1)
                .count();
            hits as f64 / 50.0
        };
        let (r_plain, r_weighted) = (recall(&plain), recall(&weighted));
        assert!(
            r_weighted >= r_plain + 0.3,
            "weighted {r_weighted} vs plain {r_plain}"
        );
    }

    #[test]
    fn bad_inputs_are_rejected() {
        let (phis, mut labels) = blobs(&[[0.0, 0.0], [2.0, 0.0]], &[5, 5], 0.5, 4);
        let config = LogisticConfig::default();
        labels[3] = 2;
        assert_eq!(
            fit_logistic(&phis, &labels, 2, None, &config, None),
            Err(LearnError::LabelOutOfRange {
                index: 3,
                label: 2,
                classes: 2
            })
        );
        labels[3] = 0;
        assert!(matches!(
            fit_logistic(&phis, &labels[..9], 2, None, &config, None),
            Err(LearnError::ShapeMismatch { .. })
        ));
        assert!(matches!(
            fit_logistic(&DMatrix::zeros(0, 3), &[], 2, None, &config, None),
            Err(LearnError::EmptyData(_))
        ));
        assert!(fit_logistic(&phis, &labels, 2, Some(&[1.0; 9]), &config, None).is_err());
        assert!(fit_logistic(&phis, &labels, 2, Some(&[0.0; 10]), &config, None).is_err());
        let mut negative = [1.0; 10];
        negative[0] = -1.0;
        assert!(matches!(
            fit_logistic(&phis, &labels, 2, Some(&negative), &config, None),
            Err(LearnError::InvalidWeight { index: 0, .. })
        ));
        assert!(fit_logistic(&phis, &labels, 0, None, &config, None).is_err());
        assert!(fit_logistic(
            &phis,
            &labels,
            2,
            None,
            &config,
            Some(&DMatrix::zeros(2, 4))
        )
        .is_err());
        let bad = LogisticConfig {
            l2: f64::NAN,
            ..config
        };
        assert!(fit_logistic(&phis, &labels, 2, None, &bad, None).is_err());
        let mut nan = phis.clone();
        nan[(0, 0)] = f64::NAN;
        assert!(fit_logistic(&nan, &labels, 2, None, &LogisticConfig::default(), None).is_err());
    }

    #[test]
    fn survives_badly_scaled_features_and_huge_steps() {
        let (mut phis, labels) = blobs(&[[0.0, 0.0], [3.0, 0.0]], &[50, 50], 0.5, 5);
        phis.column_mut(0).scale_mut(1000.0);
        let config = LogisticConfig {
            learning_rate: 1e6,
            ..LogisticConfig::default()
        };
        let w = fit_logistic(&phis, &labels, 2, None, &config, None).expect("fit");
        assert!(w.iter().all(|v| v.is_finite()));
        let predicted = predict(&w, &phis);
        let correct = predicted
            .iter()
            .zip(&labels)
            .filter(|(p, l)| p == l)
            .count();
        assert!(correct >= 98, "{correct} / 100");
    }
}
