//! PPO's policy: a two-head network with a Beta distribution per action dimension.
//!
//! The network (an [`Mlp`]) maps an observation to 2k + 1 numbers for k action dimensions:
//! a₁..a_k, b₁..b_k and the value estimate v. With α = 1 + softplus(a) and β = 1 + softplus(b)
//! both above 1, each Beta(α, β) is unimodal on [0, 1], and an action u ∈ [0, 1]ᵏ maps onto
//! the box as low + (high − low) ⊙ u. The published policy acts with the mean α / (α + β); PPO's
//! rollouts sample. Beta rather than a Gaussian because the action is bounded: no probability
//! mass is wasted outside the box, and no clipping biases the gradient.

use serde::{Deserialize, Serialize};

use super::adam::NnError;
use super::mlp::Mlp;

/// A Beta policy over a box of actions, with a value head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "BetaParts")]
pub struct BetaPolicy {
    network: Mlp,
    low: Vec<f32>,
    high: Vec<f32>,
}

#[derive(Deserialize)]
struct BetaParts {
    network: Mlp,
    low: Vec<f32>,
    high: Vec<f32>,
}

impl TryFrom<BetaParts> for BetaPolicy {
    type Error = NnError;

    fn try_from(parts: BetaParts) -> Result<Self, NnError> {
        BetaPolicy::from_parts(parts.network, parts.low, parts.high)
    }
}

/// One state's heads: the Beta parameters per action dimension and the value.
#[derive(Clone, Debug, PartialEq)]
pub struct Heads {
    pub alpha: Vec<f64>,
    pub beta: Vec<f64>,
    pub value: f64,
}

impl BetaPolicy {
    /// A fresh policy: `input_dim → hidden → hidden → 2k + 1`, He-uniform hidden layers seeded
    /// by `seed`, and an output layer scaled down a hundredfold so that every Beta starts near
    /// Beta(1.69, 1.69) (acting in the middle of the box, exploring most of it) and v near 0.
    pub fn new(
        input_dim: usize,
        hidden: usize,
        low: Vec<f32>,
        high: Vec<f32>,
        seed: u64,
    ) -> Result<Self, NnError> {
        let k = low.len();
        let mut network = Mlp::new(input_dim, &[hidden, hidden], 2 * k + 1, seed)?;
        network.scale_last_layer(0.01);
        BetaPolicy::from_parts(network, low, high)
    }

    /// Rebuilds a policy, checking that the network has 2k + 1 outputs for the k bounds and
    /// that every bound is finite with low < high.
    pub fn from_parts(network: Mlp, low: Vec<f32>, high: Vec<f32>) -> Result<Self, NnError> {
        if low.is_empty() || low.len() != high.len() {
            return Err(NnError::ShapeMismatch {
                what: "Beta policy bounds (high, one per low)",
                expected: low.len().max(1),
                found: high.len(),
            });
        }
        if network.outputs() != 2 * low.len() + 1 {
            return Err(NnError::ShapeMismatch {
                what: "Beta policy network outputs (2 per action dimension, plus the value)",
                expected: 2 * low.len() + 1,
                found: network.outputs(),
            });
        }
        if !low
            .iter()
            .zip(&high)
            .all(|(l, h)| l.is_finite() && h.is_finite() && l < h)
        {
            return Err(NnError::InvalidConfig(
                "Beta policy bounds must be finite with low < high in every dimension".into(),
            ));
        }
        Ok(BetaPolicy { network, low, high })
    }

    pub fn network(&self) -> &Mlp {
        &self.network
    }

    pub(crate) fn network_mut(&mut self) -> &mut Mlp {
        &mut self.network
    }

    pub fn low(&self) -> &[f32] {
        &self.low
    }

    pub fn high(&self) -> &[f32] {
        &self.high
    }

    /// k, the number of action dimensions.
    pub fn dims(&self) -> usize {
        self.low.len()
    }

    pub fn input_dim(&self) -> usize {
        self.network.input_dim()
    }

    /// The heads in state `obs`.
    pub fn heads(&self, obs: &[f32]) -> Result<Heads, NnError> {
        Ok(heads_of(&self.network.forward(obs)?, self.dims()))
    }

    /// The action the published policy takes: each Beta's mean, mapped onto the box.
    pub fn mean_action(&self, obs: &[f32]) -> Result<Vec<f64>, NnError> {
        let heads = self.heads(obs)?;
        Ok(self.from_unit(
            &heads
                .alpha
                .iter()
                .zip(&heads.beta)
                .map(|(a, b)| a / (a + b))
                .collect::<Vec<_>>(),
        ))
    }

    /// u ∈ [0, 1]ᵏ onto the box.
    pub fn from_unit(&self, u: &[f64]) -> Vec<f64> {
        u.iter()
            .zip(self.low.iter().zip(&self.high))
            .map(|(u, (&lo, &hi))| f64::from(lo) + (f64::from(hi) - f64::from(lo)) * u)
            .collect()
    }
}

/// The heads read from one row of network outputs (a₁..a_k, b₁..b_k, v).
pub fn heads_of(outputs: &[f32], k: usize) -> Heads {
    let concentration = |x: f32| 1.0 + softplus(f64::from(x));
    Heads {
        alpha: outputs[..k].iter().map(|&a| concentration(a)).collect(),
        beta: outputs[k..2 * k]
            .iter()
            .map(|&b| concentration(b))
            .collect(),
        value: f64::from(outputs[2 * k]),
    }
}

/// log(1 + eˣ), without overflow.
pub fn softplus(x: f64) -> f64 {
    if x > 30.0 {
        x
    } else {
        x.exp().ln_1p()
    }
}

/// 1 / (1 + e⁻ˣ), the derivative of softplus.
pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Keeps u inside (0, 1) so that its log-density is finite.
pub fn clamp_unit(u: f64) -> f64 {
    u.clamp(1e-6, 1.0 - 1e-6)
}

/// log p(u) of Beta(α, β): (α − 1) ln u + (β − 1) ln(1 − u) − ln B(α, β).
pub fn log_density(alpha: f64, beta: f64, u: f64) -> f64 {
    let u = clamp_unit(u);
    (alpha - 1.0) * u.ln() + (beta - 1.0) * (1.0 - u).ln() - ln_beta(alpha, beta)
}

/// ∂ log p(u) / ∂α and ∂ log p(u) / ∂β.
pub fn log_density_gradient(alpha: f64, beta: f64, u: f64) -> (f64, f64) {
    let u = clamp_unit(u);
    let both = digamma(alpha + beta);
    (
        u.ln() - digamma(alpha) + both,
        (1.0 - u).ln() - digamma(beta) + both,
    )
}

/// The differential entropy of Beta(α, β):
/// ln B(α, β) − (α − 1) ψ(α) − (β − 1) ψ(β) + (α + β − 2) ψ(α + β).
pub fn entropy(alpha: f64, beta: f64) -> f64 {
    ln_beta(alpha, beta) - (alpha - 1.0) * digamma(alpha) - (beta - 1.0) * digamma(beta)
        + (alpha + beta - 2.0) * digamma(alpha + beta)
}

/// ∂H / ∂α and ∂H / ∂β, with ψ′ the trigamma function:
/// −(α − 1) ψ′(α) + (α + β − 2) ψ′(α + β), and the same with β.
pub fn entropy_gradient(alpha: f64, beta: f64) -> (f64, f64) {
    let both = (alpha + beta - 2.0) * trigamma(alpha + beta);
    (
        -(alpha - 1.0) * trigamma(alpha) + both,
        -(beta - 1.0) * trigamma(beta) + both,
    )
}

/// ln B(α, β) = ln Γ(α) + ln Γ(β) − ln Γ(α + β).
pub fn ln_beta(alpha: f64, beta: f64) -> f64 {
    ln_gamma(alpha) + ln_gamma(beta) - ln_gamma(alpha + beta)
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, nine coefficients; about 15 digits).
pub fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x) Γ(1 − x) = π / sin(πx).
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut sum = C[0];
    for (i, c) in C.iter().enumerate().skip(1) {
        sum += c / (x + i as f64);
    }
    let t = x + G + 0.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

/// ψ(x) = d ln Γ(x) / dx for x > 0: the recurrence ψ(x) = ψ(x + 1) − 1/x up to x ≥ 10, then the
/// asymptotic series.
pub fn digamma(mut x: f64) -> f64 {
    let mut result = 0.0;
    while x < 10.0 {
        result -= 1.0 / x;
        x += 1.0;
    }
    let inv = 1.0 / x;
    let inv2 = inv * inv;
    result + x.ln()
        - 0.5 * inv
        - inv2 * (1.0 / 12.0 - inv2 * (1.0 / 120.0 - inv2 * (1.0 / 252.0 - inv2 / 240.0)))
}

/// ψ′(x) for x > 0: ψ′(x) = ψ′(x + 1) + 1/x² up to x ≥ 10, then the asymptotic series.
pub fn trigamma(mut x: f64) -> f64 {
    let mut result = 0.0;
    while x < 10.0 {
        result += 1.0 / (x * x);
        x += 1.0;
    }
    let inv = 1.0 / x;
    let inv2 = inv * inv;
    result
        + inv
        + 0.5 * inv2
        + inv * inv2 * (1.0 / 6.0 - inv2 * (1.0 / 30.0 - inv2 * (1.0 / 42.0 - inv2 / 30.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn special_functions_match_known_values() {
        // Γ(5) = 24, Γ(0.5) = √π, ψ(1) = −γ, ψ′(1) = π²/6.
        assert!((ln_gamma(5.0) - 24f64.ln()).abs() < 1e-12);
        assert!((ln_gamma(0.5) - std::f64::consts::PI.sqrt().ln()).abs() < 1e-12);
        assert!((digamma(1.0) + 0.577_215_664_901_532_9).abs() < 1e-11);
        let pi2 = std::f64::consts::PI.powi(2);
        assert!((trigamma(1.0) - pi2 / 6.0).abs() < 1e-10);
        // Beta(1, 1) is uniform: density 1, entropy 0. Beta(2, 2) at 0.5: 6 · 0.25 = 1.5.
        assert!(log_density(1.0, 1.0, 0.3).abs() < 1e-12);
        assert!(entropy(1.0, 1.0).abs() < 1e-12);
        assert!((log_density(2.0, 2.0, 0.5) - 1.5f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn density_and_entropy_gradients_match_finite_differences() {
        let h = 1e-6;
        for &(a, b, u) in &[(1.3, 2.7, 0.2), (4.0, 1.1, 0.9), (7.5, 7.5, 0.5)] {
            let (da, db) = log_density_gradient(a, b, u);
            let fa = (log_density(a + h, b, u) - log_density(a - h, b, u)) / (2.0 * h);
            let fb = (log_density(a, b + h, u) - log_density(a, b - h, u)) / (2.0 * h);
            assert!(
                (da - fa).abs() < 1e-6 && (db - fb).abs() < 1e-6,
                "{a} {b} {u}: {da} {fa} {db} {fb}"
            );
            let (ea, eb) = entropy_gradient(a, b);
            let fa = (entropy(a + h, b) - entropy(a - h, b)) / (2.0 * h);
            let fb = (entropy(a, b + h) - entropy(a, b - h)) / (2.0 * h);
            assert!(
                (ea - fa).abs() < 1e-6 && (eb - fb).abs() < 1e-6,
                "{a} {b}: {ea} {fa} {eb} {fb}"
            );
        }
    }

    #[test]
    fn a_fresh_policy_acts_in_the_middle_of_the_box_and_bad_shapes_are_refused() {
        let policy = BetaPolicy::new(3, 8, vec![-1.0, 0.0], vec![1.0, 2.0], 7).expect("builds");
        let action = policy.mean_action(&[0.1, -0.2, 0.3]).expect("acts");
        assert!((action[0] - 0.0).abs() < 0.05 && (action[1] - 1.0).abs() < 0.05);
        let heads = policy.heads(&[0.1, -0.2, 0.3]).expect("heads");
        assert!(heads.alpha.iter().all(|&a| a > 1.0) && heads.value.abs() < 0.1);
        let wrong = Mlp::new(3, &[4], 4, 1).expect("mlp");
        assert!(BetaPolicy::from_parts(wrong, vec![0.0], vec![1.0]).is_err());
        let net = Mlp::new(3, &[4], 3, 1).expect("mlp");
        assert!(BetaPolicy::from_parts(net, vec![1.0], vec![0.0]).is_err());
    }
}
