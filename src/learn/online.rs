//! Online learners for runs that cannot keep the aggregated dataset: each labeled step updates
//! the learner once, as it arrives, and is never read again.
//!
//! - Ridge regression needs nothing new: its sufficient statistics ΦᵀΦ and ΦᵀY are already an
//!   online learner ([`RidgeStats`](super::RidgeStats)), and solving them gives exactly the
//!   batch fit.
//! - Multinomial logistic regression takes one online (stochastic) gradient step per sample,
//!   Wₙ = Wₙ₋₁ − ηₙ ((pₙ − e_yₙ) φₙᵀ + λ Wₙ₋₁) with ηₙ = η₀ / √n, the no-regret step size of
//!   online gradient descent on a convex loss.

use nalgebra::{DMatrix, DVector};

use super::scores::softmax;
use super::LearnError;

/// First bytes of [`OnlineLogistic::to_bytes`].
const MAGIC: &[u8; 8] = b"APROGDLR";

/// Softmax regression trained by online gradient descent.
#[derive(Debug, Clone, PartialEq)]
pub struct OnlineLogistic {
    /// W, classes × features.
    pub weights: DMatrix<f64>,
    /// Samples seen.
    pub n: u64,
    /// η₀.
    pub eta0: f64,
    /// λ, the l2 penalty per step.
    pub l2: f64,
}

impl OnlineLogistic {
    pub fn new(classes: usize, features: usize, eta0: f64, l2: f64) -> Self {
        OnlineLogistic {
            weights: DMatrix::zeros(classes, features),
            n: 0,
            eta0,
            l2,
        }
    }

    /// One gradient step on the cross-entropy of sample (φ, y).
    pub fn update(&mut self, phi: &[f64], label: u32) -> Result<(), LearnError> {
        let classes = self.weights.nrows();
        if label as usize >= classes {
            return Err(LearnError::LabelOutOfRange {
                index: self.n as usize,
                label,
                classes,
            });
        }
        if phi.len() != self.weights.ncols() {
            return Err(LearnError::ShapeMismatch {
                what: "online logistic feature vector",
                expected: self.weights.ncols(),
                found: phi.len(),
            });
        }
        self.n += 1;
        let eta = self.eta0 / (self.n as f64).sqrt();
        let phi = DVector::from_column_slice(phi);
        let mut residual = softmax(&(&self.weights * &phi));
        residual[label as usize] -= 1.0;
        self.weights *= 1.0 - eta * self.l2;
        self.weights -= eta * residual * phi.transpose();
        Ok(())
    }

    /// The state as bytes: magic, n, η₀, λ, rows, cols, then W column-major, little-endian.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(48 + 8 * self.weights.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&self.n.to_le_bytes());
        out.extend_from_slice(&self.eta0.to_le_bytes());
        out.extend_from_slice(&self.l2.to_le_bytes());
        out.extend_from_slice(&(self.weights.nrows() as u64).to_le_bytes());
        out.extend_from_slice(&(self.weights.ncols() as u64).to_le_bytes());
        for v in self.weights.iter() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, LearnError> {
        let malformed = |what: &str| LearnError::MalformedBytes(format!("online logistic: {what}"));
        if bytes.len() < 48 || &bytes[..8] != MAGIC {
            return Err(malformed("no header"));
        }
        let word = |k: usize| -> [u8; 8] {
            let mut w = [0u8; 8];
            w.copy_from_slice(&bytes[8 + 8 * k..16 + 8 * k]);
            w
        };
        let n = u64::from_le_bytes(word(0));
        let eta0 = f64::from_le_bytes(word(1));
        let l2 = f64::from_le_bytes(word(2));
        let rows = u64::from_le_bytes(word(3)) as usize;
        let cols = u64::from_le_bytes(word(4)) as usize;
        let count = rows
            .checked_mul(cols)
            .ok_or_else(|| malformed("shape overflows"))?;
        if bytes.len() != 48 + 8 * count {
            return Err(malformed("length does not match the shape"));
        }
        let values = bytes[48..]
            .chunks_exact(8)
            .map(|c| {
                let mut w = [0u8; 8];
                w.copy_from_slice(c);
                f64::from_le_bytes(w)
            })
            .collect::<Vec<_>>();
        Ok(OnlineLogistic {
            weights: DMatrix::from_vec(rows, cols, values),
            n,
            eta0,
            l2,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn online_gradient_descent_learns_a_separable_rule_in_one_pass() {
        let mut learner = OnlineLogistic::new(2, 2, 1.0, 1e-4);
        // φ = [x, 1]; class 1 when x > 0.
        for k in 0..4000 {
            let x = ((k * 37) % 200) as f64 / 100.0 - 1.0;
            learner
                .update(&[x, 1.0], u32::from(x > 0.0))
                .expect("valid");
        }
        let correct = (0..200)
            .filter(|k| {
                let x = *k as f64 / 100.0 - 0.995;
                let s = &learner.weights * DVector::from_vec(vec![x, 1.0]);
                (s[1] > s[0]) == (x > 0.0)
            })
            .count();
        assert!(correct >= 195, "{correct} of 200");
        assert_eq!(learner.n, 4000);
        let back = OnlineLogistic::from_bytes(&learner.to_bytes()).expect("round trip");
        assert_eq!(back, learner);
        assert!(learner.update(&[0.0, 1.0], 2).is_err());
    }
}
