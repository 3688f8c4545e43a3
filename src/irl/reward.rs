//! The reward player of GUITAR, FILTER and MM: a reward r(s) = w·φ(s) that separates the
//! expert's states from the learner's, updated by a no-regret step on the loss
//! L̂(π, r) = E_{ρ_E}[r] − E_{d^π_μ}[r] = w·(μ̂_E − μ̂_π), where μ̂ are mean feature vectors.
//!
//! The reward class is the ℓ1 ball {w : ‖w‖₁ ≤ B}, whose dual gives the integral probability
//! metric sup_r L̂(π, r) = B ‖μ̂_E − μ̂_π‖_∞, the *IPM gap* reported with every version.
//!
//! - [`RewardUpdate::MirrorDescent`]: Online Mirror Descent with the negative-entropy Bregman
//!   divergence (Eq. 50 of the GUITAR paper), r_i = argmax_r ⟨∇L̂, r⟩ − η⁻¹ Δ_R(r ‖ r_{i−1}),
//!   whose closed form over the simplex is the exponentiated-gradient step. Signed weights use
//!   EG±: w = B (p − q) with (p, q) on the 2d-simplex, p_j ← p_j e^{ηB g_j}, q_j ← q_j e^{−ηB g_j},
//!   then both renormalised together, where g = μ̂_E − μ̂_π.
//! - [`RewardUpdate::GradientDescent`]: projected online gradient ascent, w ← Π_{‖w‖₁≤B}(w + η g).
//!
//! The step size decays as η_i = η₀ / √i over outer iterations i, the no-regret schedule.

use serde::{Deserialize, Serialize};

use crate::domain::RewardUpdate;

/// A linear reward and its optimiser state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearReward {
    pub update: RewardUpdate,
    /// B, the ℓ1 radius of the reward class.
    pub bound: f64,
    /// η₀.
    pub learning_rate: f64,
    /// EG±'s weights on the 2d-simplex (mirror descent only).
    pub plus: Vec<f64>,
    pub minus: Vec<f64>,
    /// w.
    pub weights: Vec<f64>,
    /// Steps taken.
    pub steps: u32,
}

/// What one step measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    /// E_E[r] and E_π[r] under the updated reward.
    pub expert_value: f64,
    pub learner_value: f64,
    /// B ‖μ̂_E − μ̂_π‖_∞.
    pub ipm_gap: f64,
    /// L̂(π, r) = E_E[r] − E_π[r] under the updated reward.
    pub loss: f64,
    /// The η of this step.
    pub learning_rate: f64,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Euclidean projection onto {w : ‖w‖₁ ≤ radius} (Duchi et al. 2008).
pub fn project_l1(w: &[f64], radius: f64) -> Vec<f64> {
    let norm: f64 = w.iter().map(|v| v.abs()).sum();
    if norm <= radius {
        return w.to_vec();
    }
    let mut magnitudes: Vec<f64> = w.iter().map(|v| v.abs()).collect();
    magnitudes.sort_by(|a, b| b.total_cmp(a));
    let mut cumulative = 0.0;
    let mut theta = 0.0;
    for (k, &m) in magnitudes.iter().enumerate() {
        cumulative += m;
        let candidate = (cumulative - radius) / (k + 1) as f64;
        if m > candidate {
            theta = candidate;
        }
    }
    w.iter()
        .map(|&v| v.signum() * (v.abs() - theta).max(0.0))
        .collect()
}

impl LinearReward {
    /// The zero reward over `dim` features (EG± starts at the simplex's centre).
    pub fn new(dim: usize, update: RewardUpdate, bound: f64, learning_rate: f64) -> Self {
        let uniform = 1.0 / (2 * dim.max(1)) as f64;
        LinearReward {
            update,
            bound,
            learning_rate,
            plus: vec![uniform; dim],
            minus: vec![uniform; dim],
            weights: vec![0.0; dim],
            steps: 0,
        }
    }

    pub fn reward(&self, phi: &[f64]) -> f64 {
        dot(&self.weights, phi)
    }

    /// Whether every number of the reward is finite (what a step on finite means keeps).
    pub fn is_finite(&self) -> bool {
        self.weights
            .iter()
            .chain(&self.plus)
            .chain(&self.minus)
            .all(|v| v.is_finite())
    }

    /// One no-regret step against the learner whose mean features are `learner_mean`.
    pub fn step(&mut self, expert_mean: &[f64], learner_mean: &[f64]) -> StepReport {
        self.steps += 1;
        let eta = self.learning_rate / f64::from(self.steps).sqrt();
        let g: Vec<f64> = expert_mean
            .iter()
            .zip(learner_mean)
            .map(|(e, l)| e - l)
            .collect();
        match self.update {
            RewardUpdate::MirrorDescent => {
                // In log space with log-sum-exp, so a large gap cannot overflow to NaN.
                let mut logs: Vec<f64> = self
                    .plus
                    .iter()
                    .zip(&g)
                    .map(|(p, gj)| p.ln() + eta * self.bound * gj)
                    .chain(
                        self.minus
                            .iter()
                            .zip(&g)
                            .map(|(q, gj)| q.ln() - eta * self.bound * gj),
                    )
                    .collect();
                let top = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                logs.iter_mut().for_each(|l| *l = (*l - top).exp());
                let total: f64 = logs.iter().sum();
                let d = self.plus.len();
                for (j, v) in logs.iter().enumerate() {
                    if j < d {
                        self.plus[j] = v / total;
                    } else {
                        self.minus[j - d] = v / total;
                    }
                }
                self.weights = self
                    .plus
                    .iter()
                    .zip(&self.minus)
                    .map(|(p, q)| self.bound * (p - q))
                    .collect();
            }
            RewardUpdate::GradientDescent => {
                let moved: Vec<f64> = self
                    .weights
                    .iter()
                    .zip(&g)
                    .map(|(w, gj)| w + eta * gj)
                    .collect();
                self.weights = project_l1(&moved, self.bound);
            }
        }
        let expert_value = dot(&self.weights, expert_mean);
        let learner_value = dot(&self.weights, learner_mean);
        StepReport {
            expert_value,
            learner_value,
            ipm_gap: self.bound * g.iter().fold(0.0f64, |m, v| m.max(v.abs())),
            loss: expert_value - learner_value,
            learning_rate: eta,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mirror_descent_step_is_exponentiated_gradient() {
        // d = 2, B = 2, η₀ = 1: g = μ_E − μ_π = [0.5, −0.25].
        let mut r = LinearReward::new(2, RewardUpdate::MirrorDescent, 2.0, 1.0);
        let report = r.step(&[0.75, 0.25], &[0.25, 0.5]);
        let (a, b) = ((2.0f64 * 0.5).exp(), (2.0f64 * -0.25).exp());
        // p ∝ ¼[e¹, e^−½], q ∝ ¼[e⁻¹, e^½], normalised together.
        let z = a + b + 1.0 / a + 1.0 / b;
        let expected = [2.0 * (a - 1.0 / a) / z, 2.0 * (b - 1.0 / b) / z];
        for (w, e) in r.weights.iter().zip(expected) {
            assert!((w - e).abs() < 1e-12, "{w} vs {e}");
        }
        // The numbers: z = e + e^−½ + e⁻¹ + e^½ = 5.34142.
        assert!((r.weights[0] - 0.88007).abs() < 1e-5, "{}", r.weights[0]);
        assert!((r.weights[1] + 0.39023).abs() < 1e-5, "{}", r.weights[1]);
        assert!(
            (report.ipm_gap - 1.0).abs() < 1e-12,
            "B · max |g| = 2 · 0.5"
        );
        assert!((report.loss - (0.5 * r.weights[0] - 0.25 * r.weights[1])).abs() < 1e-12);
        assert!(r.weights.iter().map(|w| w.abs()).sum::<f64>() <= 2.0 + 1e-12);
        // The next step is smaller: η₂ = η₀ / √2.
        let report = r.step(&[0.75, 0.25], &[0.25, 0.5]);
        assert!((report.learning_rate - 1.0 / 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn huge_feature_gaps_do_not_overflow() {
        let mut r = LinearReward::new(2, RewardUpdate::MirrorDescent, 1.0, 1.0);
        let report = r.step(&[1e6, 0.0], &[0.0, 1e6]);
        assert!(r.is_finite(), "{:?}", r.weights);
        assert!(
            (r.weights[0] - 1.0).abs() < 1e-9 || r.weights[0] > 0.49,
            "{:?}",
            r.weights
        );
        assert!(report.loss.is_finite() && report.ipm_gap.is_finite());
    }

    #[test]
    fn projected_gradient_stays_in_the_ball() {
        assert_eq!(project_l1(&[0.2, -0.3], 1.0), vec![0.2, -0.3]);
        let p = project_l1(&[3.0, -1.0, 0.5], 2.0);
        assert!((p.iter().map(|v| v.abs()).sum::<f64>() - 2.0).abs() < 1e-12);
        assert!(
            (p[0] - 2.0).abs() < 1e-12 && p[1] == 0.0 && p[2] == 0.0,
            "{p:?}"
        );
        let mut r = LinearReward::new(3, RewardUpdate::GradientDescent, 1.0, 10.0);
        r.step(&[1.0, 0.0, 0.0], &[0.0, 1.0, 0.0]);
        assert!(r.weights.iter().map(|w| w.abs()).sum::<f64>() <= 1.0 + 1e-12);
        assert!(r.weights[0] > 0.0 && r.weights[1] < 0.0);
    }

    #[test]
    fn the_gap_shrinks_when_the_learner_moves_towards_the_expert() {
        // A realizable toy, the dual game of the paper: three states with one-hot features,
        // an expert that spends [0.7, 0.2, 0.1] of its time in them, and a learner whose
        // iterate πᵢ is the best response to rᵢ (the state rᵢ pays most for). The returned
        // policy is the average of the iterates, whose gap to the expert no-regret bounds.
        let expert = [0.7, 0.2, 0.1];
        let mut r = LinearReward::new(3, RewardUpdate::MirrorDescent, 1.0, 1.0);
        let mut average = [1.0, 0.0, 0.0];
        let mut sum = [0.0; 3];
        let mut gaps = Vec::new();
        for i in 1..=2000 {
            let report = r.step(&expert, &average);
            gaps.push(report.ipm_gap);
            let best = (0..3)
                .max_by(|&a, &b| r.weights[a].total_cmp(&r.weights[b]))
                .unwrap_or(0);
            sum[best] += 1.0;
            average = sum.map(|v| v / f64::from(i));
        }
        let early: f64 = gaps[..20].iter().sum::<f64>() / 20.0;
        let late: f64 = gaps[1980..].iter().sum::<f64>() / 20.0;
        assert!(late < 0.15 * early, "gap {early:.3} early, {late:.3} late");
    }
}
