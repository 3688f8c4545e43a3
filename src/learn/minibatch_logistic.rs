//! Softmax regression fit by minibatch Adam over pages of feature rows, for data too large to
//! hold as one feature matrix.
//!
//! [`fit_logistic`](super::fit_logistic) is exact (L-BFGS on the full objective) but needs
//! the N × d matrix Φ, and every L-BFGS iteration is a pass over it. Once Φ no longer fits a
//! fixed memory budget, a fit sees D one page at a time instead, and each page only once per
//! epoch: its rows' features are computed, shuffled into minibatches, and each minibatch
//! takes one Adam step on
//!
//! f_B(W) = (1/|B|) Σ_{i∈B} wᵢ (log Σ_b exp z_ib − z_i,yᵢ) + (l2/2)‖W‖²_F,  zᵢ = W φᵢ,
//!
//! the minibatch estimate of the same weighted cross-entropy (with weights of mean about 1,
//! as bootstrap counts and inverse-frequency class weights are). The first step size is set
//! so that a step moves a score by about `score_step` (Adam moves each weight by about its
//! step size, so that is `score_step` over the mean ‖φ‖₁), and it decays linearly to a
//! tenth of that over the fit's planned steps, so the last epoch settles instead of
//! rattling around the optimum. Started from the previous version's
//! weights, an iteration of DAgger that added a tenth to D needs only a few epochs.
//!
//! Cost: one epoch computes every row's features once (N·D·n multiply-adds and N·D cosines
//! for random Fourier features, which dominate) and 2·N·d·classes for the scores and
//! gradients; memory is one page of features plus 3 × classes × d for W and Adam's moments.

use nalgebra::DMatrix;
use rand::seq::SliceRandom;
use rand::Rng;

use super::logistic::{check_labels, check_sample_weights};
use super::LearnError;

/// Adam's decay rates and the guard against division by zero.
const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPSILON: f64 = 1e-8;

/// The step size at the end of the planned steps, as a fraction of the first.
const FINAL_RATE_FRACTION: f64 = 0.1;

/// How a minibatch fit steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MinibatchConfig {
    /// How far one Adam step may move a score zₐ = wₐ·φ, at first: Adam moves each weight by
    /// about its step size, so the step size is this over the mean ‖φ‖₁ of the first page.
    /// That keeps the fit's behaviour the same for 3 features or 3,000.
    pub score_step: f64,
    /// The (l2/2)‖W‖² penalty, as in [`LogisticConfig`](crate::domain::LogisticConfig).
    pub l2: f64,
    /// Rows per Adam step.
    pub batch_size: usize,
    /// The steps the fit will take in all (epochs × ⌈N / batch_size⌉), for the decay.
    pub planned_steps: u64,
}

/// Softmax weights W (classes × d) and Adam's state, trained page by page.
#[derive(Debug, Clone)]
pub struct MinibatchLogistic {
    classes: usize,
    /// W row-major, class a's weights wₐ at [a·d, (a + 1)·d), as the hot loop reads them.
    weights: Vec<f64>,
    first_moment: Vec<f64>,
    second_moment: Vec<f64>,
    steps: u64,
    config: MinibatchConfig,
    /// Adam's first step size, set from the first page's features.
    learning_rate: Option<f64>,
}

impl MinibatchLogistic {
    /// Starts from `start` (zeros, or the previous version's weights). Errors: a batch size of
    /// 0, a step size that is not finite and positive, a negative or non-finite l2, or a
    /// non-finite start.
    pub fn new(start: DMatrix<f64>, config: MinibatchConfig) -> Result<Self, LearnError> {
        if config.batch_size == 0 {
            return Err(LearnError::InvalidConfig(
                "batch_size must be at least 1".into(),
            ));
        }
        if !(config.score_step.is_finite() && config.score_step > 0.0) {
            return Err(LearnError::InvalidConfig(format!(
                "score_step is {}; it must be finite and above zero",
                config.score_step
            )));
        }
        if !(config.l2.is_finite() && config.l2 >= 0.0) {
            return Err(LearnError::InvalidConfig(format!(
                "l2 is {}; it must be finite and at least zero",
                config.l2
            )));
        }
        if !start.iter().all(|v| v.is_finite()) {
            return Err(LearnError::NonFinite("the starting weights"));
        }
        let (classes, cols) = start.shape();
        let weights: Vec<f64> = start.transpose().as_slice().to_vec();
        Ok(MinibatchLogistic {
            classes,
            first_moment: vec![0.0; classes * cols],
            second_moment: vec![0.0; classes * cols],
            weights,
            steps: 0,
            config,
            learning_rate: None,
        })
    }

    fn dim(&self) -> usize {
        self.weights.len() / self.classes.max(1)
    }

    /// W, classes × d.
    pub fn weights(&self) -> DMatrix<f64> {
        DMatrix::from_row_slice(self.classes, self.dim(), &self.weights)
    }

    /// One pass over a page: `phis` holds one row of d features per sample (row-major),
    /// `labels` and `weights` one value per row. Rows of weight 0 are skipped (a bootstrap
    /// member that drew the sample zero times).
    ///
    /// Errors: shapes that do not match, a label ≥ classes, a weight or feature that is not
    /// finite (or a negative weight).
    pub fn train_page<R: Rng + ?Sized>(
        &mut self,
        phis: &[f64],
        labels: &[u32],
        weights: &[f64],
        rng: &mut R,
    ) -> Result<(), LearnError> {
        let (classes, d) = (self.classes, self.dim());
        check_page(phis, labels, weights, classes, d)?;
        if self.learning_rate.is_none() && !labels.is_empty() {
            let mean_l1 = phis.iter().map(|v| v.abs()).sum::<f64>() / labels.len() as f64;
            self.learning_rate = Some(self.config.score_step / mean_l1.max(1e-12));
        }
        let mut order: Vec<usize> = (0..labels.len()).filter(|&i| weights[i] > 0.0).collect();
        order.shuffle(rng);
        let mut gradient = vec![0.0; classes * d];
        for batch in order.chunks(self.config.batch_size) {
            self.batch_gradient(phis, labels, weights, batch, &mut gradient);
            self.adam_step(&gradient);
        }
        Ok(())
    }

    /// ∇f_B(W) into `gradient` (row-major like W).
    fn batch_gradient(
        &self,
        phis: &[f64],
        labels: &[u32],
        weights: &[f64],
        batch: &[usize],
        gradient: &mut [f64],
    ) {
        let d = self.dim();
        for (g, w) in gradient.iter_mut().zip(&self.weights) {
            *g = self.config.l2 * w;
        }
        let scale = 1.0 / batch.len() as f64;
        let mut z = vec![0.0; self.classes];
        for &i in batch {
            let phi = &phis[i * d..(i + 1) * d];
            for (zk, w) in z.iter_mut().zip(self.weights.chunks_exact(d)) {
                *zk = super::features::dot(w, phi);
            }
            let max = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let mut total = 0.0;
            for zk in z.iter_mut() {
                *zk = (*zk - max).exp();
                total += *zk;
            }
            let label = labels[i] as usize;
            for (k, (&e, row)) in z.iter().zip(gradient.chunks_exact_mut(d)).enumerate() {
                let target = if k == label { 1.0 } else { 0.0 };
                let residual = scale * weights[i] * (e / total - target);
                if residual != 0.0 {
                    for (g, x) in row.iter_mut().zip(phi) {
                        *g += residual * x;
                    }
                }
            }
        }
    }

    /// W ← W − ηₜ m̂ / (√v̂ + ε), ηₜ decaying linearly over the planned steps.
    fn adam_step(&mut self, gradient: &[f64]) {
        self.steps += 1;
        let t = self.steps as f64;
        let progress = (t / self.config.planned_steps.max(1) as f64).min(1.0);
        let first = self.learning_rate.unwrap_or(self.config.score_step);
        let rate = first * (1.0 - (1.0 - FINAL_RATE_FRACTION) * progress);
        let (correct1, correct2) = (1.0 - BETA1.powf(t), 1.0 - BETA2.powf(t));
        for ((w, m), (v, &g)) in self
            .weights
            .iter_mut()
            .zip(self.first_moment.iter_mut())
            .zip(self.second_moment.iter_mut().zip(gradient))
        {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            *w -= rate * (*m / correct1) / ((*v / correct2).sqrt() + EPSILON);
        }
    }
}

fn check_page(
    phis: &[f64],
    labels: &[u32],
    weights: &[f64],
    classes: usize,
    d: usize,
) -> Result<(), LearnError> {
    let n = labels.len();
    if phis.len() != n * d {
        return Err(LearnError::ShapeMismatch {
            what: "feature values (d per label)",
            expected: n * d,
            found: phis.len(),
        });
    }
    if weights.len() != n {
        return Err(LearnError::ShapeMismatch {
            what: "number of sample weights (one per label)",
            expected: n,
            found: weights.len(),
        });
    }
    check_labels(labels, classes)?;
    check_sample_weights(weights)?;
    if !phis.iter().all(|v| v.is_finite()) {
        return Err(LearnError::NonFinite("the feature rows"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{FeatureMapSpec, LogisticConfig};
    use crate::learn::{fit_logistic, FeatureMap};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Three overlapping classes in two dimensions (so the optimum is finite), as φ rows of
    /// `map` (identity or random Fourier features).
    fn data(n: usize, seed: u64, map: &FeatureMap) -> (Vec<f64>, Vec<u32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let centres = [(-1.0f32, 0.0f32), (1.0, 0.0), (0.0, 1.5)];
        let mut phis = vec![0.0; n * map.dim()];
        let mut labels = Vec::with_capacity(n);
        for phi in phis.chunks_exact_mut(map.dim()) {
            let label = rng.random_range(0..3u32);
            let (cx, cy) = centres[label as usize];
            let x = [
                cx + rng.random::<f32>() * 2.0 - 1.0,
                cy + rng.random::<f32>() * 2.0 - 1.0,
            ];
            map.apply_into(&x, phi);
            labels.push(label);
        }
        (phis, labels)
    }

    fn map(features: usize) -> FeatureMap {
        let spec = if features == 0 {
            FeatureMapSpec::Identity
        } else {
            FeatureMapSpec::RandomFourier {
                features,
                bandwidth: 1.0,
                seed: 9,
            }
        };
        FeatureMap::new(&spec, 2).expect("valid map")
    }

    fn accuracy(weights: &DMatrix<f64>, phis: &[f64], labels: &[u32]) -> f64 {
        let d = weights.ncols();
        let correct = labels
            .iter()
            .zip(phis.chunks_exact(d))
            .filter(|&(&y, phi)| {
                let scores = weights * nalgebra::DVector::from_column_slice(phi);
                scores.argmax().0 == y as usize
            })
            .count();
        correct as f64 / labels.len() as f64
    }

    /// Mean −log p(y|x) of the softmax scores W φ.
    fn log_loss(weights: &DMatrix<f64>, phis: &[f64], labels: &[u32]) -> f64 {
        let d = weights.ncols();
        let total: f64 = labels
            .iter()
            .zip(phis.chunks_exact(d))
            .map(|(&y, phi)| {
                let z = weights * nalgebra::DVector::from_column_slice(phi);
                let max = z.max();
                let sum: f64 = z.iter().map(|v| (v - max).exp()).sum();
                sum.ln() - (z[y as usize] - max)
            })
            .sum();
        total / labels.len() as f64
    }

    /// Two epochs over pages of 8,192 rows, as the trainer streams, against L-BFGS on the
    /// whole matrix: held-out (accuracy, log loss) of the exact fit and of the minibatch one.
    fn compare(features: usize, n: usize) -> ((f64, f64), (f64, f64)) {
        let map = map(features);
        let d = map.dim();
        let (phis, labels) = data(n, 1, &map);
        let exact = fit_logistic(
            &DMatrix::from_row_slice(n, d, &phis),
            &labels,
            3,
            None,
            &LogisticConfig::default(),
            None,
        )
        .expect("exact fit");
        let epochs = 2;
        let config = MinibatchConfig {
            score_step: 1.0,
            l2: LogisticConfig::default().l2,
            batch_size: 256,
            planned_steps: (epochs * n.div_ceil(256)) as u64,
        };
        let mut fit = MinibatchLogistic::new(DMatrix::zeros(3, d), config).expect("config");
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let page = 8192;
        let ones = vec![1.0; page];
        for _ in 0..epochs {
            for (rows, ys) in phis.chunks(page * d).zip(labels.chunks(page)) {
                fit.train_page(rows, ys, &ones[..ys.len()], &mut rng)
                    .expect("page");
            }
        }
        let (held_out, held_labels) = data(5_000, 3, &map);
        let score = |w: &DMatrix<f64>| {
            (
                accuracy(w, &held_out, &held_labels),
                log_loss(w, &held_out, &held_labels),
            )
        };
        (score(&exact), score(&fit.weights()))
    }

    #[test]
    fn two_epochs_over_pages_predict_as_well_as_the_exact_fit() {
        for features in [0, 64] {
            let (exact, minibatch) = compare(features, 40_000);
            assert!(exact.0 > 0.8, "the problem is learnable: {exact:?}");
            assert!(
                minibatch.0 > exact.0 - 0.01 && minibatch.1 < exact.1 * 1.03,
                "{features} features: (accuracy, log loss) {minibatch:?} against exact {exact:?}"
            );
        }
    }

    #[test]
    fn rows_of_weight_zero_do_not_move_the_weights() {
        let (phis, labels) = data(1_000, 4, &map(0));
        let config = MinibatchConfig {
            score_step: 0.5,
            l2: 0.0,
            batch_size: 64,
            planned_steps: 100,
        };
        let mut fit = MinibatchLogistic::new(DMatrix::zeros(3, 3), config).expect("config");
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        fit.train_page(&phis, &labels, &vec![0.0; labels.len()], &mut rng)
            .expect("page");
        assert_eq!(fit.weights(), DMatrix::zeros(3, 3));
    }

    #[test]
    fn a_page_that_does_not_fit_is_refused() {
        let config = MinibatchConfig {
            score_step: 0.5,
            l2: 0.0,
            batch_size: 64,
            planned_steps: 100,
        };
        let mut fit = MinibatchLogistic::new(DMatrix::zeros(3, 3), config).expect("config");
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        assert!(fit.train_page(&[0.0; 5], &[0], &[1.0], &mut rng).is_err());
        assert!(fit.train_page(&[0.0; 3], &[3], &[1.0], &mut rng).is_err());
        assert!(fit.train_page(&[0.0; 3], &[0], &[-1.0], &mut rng).is_err());
        assert!(fit
            .train_page(&[f64::NAN, 0.0, 0.0], &[0], &[1.0], &mut rng)
            .is_err());
    }
}
