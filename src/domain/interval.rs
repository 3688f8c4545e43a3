//! How sure a version's validation score is: the mean of its episodes' scores with their
//! sample standard deviation and a 95 % confidence interval for the mean (Student's t), so
//! that "the best π̂ᵢ on validation" is chosen knowing which differences are noise.

use serde::{Deserialize, Serialize};

/// The validated score of a version's evaluation episodes: their count, mean, sample
/// standard deviation and the 95 % confidence interval of the mean,
///
/// ```text
/// x̄ = (1/n) Σ xₖ,   s = √( Σ (xₖ − x̄)² / (n − 1) ),   x̄ ± t₀.₉₇₅,ₙ₋₁ · s / √n
/// ```
///
/// where t₀.₉₇₅,ₙ₋₁ is Student's t quantile with n − 1 degrees of freedom (12.71 for two
/// episodes, 4.30 for three, 2.26 for ten, 1.96 in the limit). Only for n ≥ 2: one episode
/// says nothing of the noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScoreInterval {
    /// The episodes that carry the score.
    pub episodes: u32,
    pub mean: f64,
    /// The sample standard deviation (n − 1 in the denominator).
    pub std: f64,
    /// The 95 % confidence interval of the mean, `low ≤ mean ≤ high`.
    pub low: f64,
    pub high: f64,
}

impl ScoreInterval {
    /// The interval of `scores`; `None` for fewer than two of them or any that is not finite.
    pub fn of(scores: &[f64]) -> Option<ScoreInterval> {
        if scores.len() < 2 || scores.iter().any(|s| !s.is_finite()) {
            return None;
        }
        let n = scores.len() as f64;
        let mean = scores.iter().sum::<f64>() / n;
        let variance = scores.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let std = variance.sqrt();
        let half_width = student_t_975(scores.len() as u32 - 1) * std / n.sqrt();
        Some(ScoreInterval {
            episodes: scores.len() as u32,
            mean,
            std,
            low: mean - half_width,
            high: mean + half_width,
        })
    }

    /// Whether the two intervals share a point (touching counts): the data cannot tell their
    /// means apart at 95 %.
    pub fn overlaps(&self, other: &ScoreInterval) -> bool {
        self.low <= other.high && other.low <= self.high
    }
}

/// t₀.₉₇₅ with 1 to 30 degrees of freedom, to four decimals.
const T_975: [f64; 30] = [
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010,
    2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739, 2.0687,
    2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
];

/// Student's t quantile t₀.₉₇₅,ν: the table to ν = 30, then the Cornish–Fisher expansion
/// around z = 1.959964,
///
/// ```text
/// t ≈ z + (z³ + z)/(4ν) + (5z⁵ + 16z³ + 3z)/(96ν²) + (3z⁷ + 19z⁵ + 17z³ − 15z)/(384ν³)
/// ```
///
/// within 10⁻⁴ of the exact quantile there. ν = 0 has no quantile: infinity.
pub fn student_t_975(degrees_of_freedom: u32) -> f64 {
    match degrees_of_freedom {
        0 => f64::INFINITY,
        1..=30 => T_975[degrees_of_freedom as usize - 1],
        _ => {
            let (z, nu): (f64, f64) = (1.959_963_985, f64::from(degrees_of_freedom));
            let (z3, z5, z7) = (z.powi(3), z.powi(5), z.powi(7));
            z + (z3 + z) / (4.0 * nu)
                + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * nu * nu)
                + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * nu.powi(3))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interval_is_the_t_interval_of_the_mean() {
        let i = ScoreInterval::of(&[10.0, 12.0, 11.0]).expect("three scores");
        assert_eq!((i.episodes, i.mean, i.std), (3, 11.0, 1.0));
        // 11 ± 4.3027 · 1 / √3
        assert!((i.low - (11.0 - 2.484_166)).abs() < 1e-5, "{i:?}");
        assert!((i.high - (11.0 + 2.484_166)).abs() < 1e-5, "{i:?}");
        assert_eq!(ScoreInterval::of(&[5.0]), None);
        assert_eq!(ScoreInterval::of(&[5.0, f64::NAN]), None);
        let flat = ScoreInterval::of(&[20.0, 20.0, 20.0]).expect("flat");
        assert_eq!((flat.low, flat.high), (20.0, 20.0));
        assert!(flat.overlaps(&i) == (i.high >= 20.0));
    }

    #[test]
    fn the_quantile_joins_the_table_and_tends_to_the_normal() {
        // Exact values: t(31) = 2.0395, t(60) = 2.0003, t(120) = 1.9799.
        for (nu, exact) in [(31, 2.0395), (60, 2.0003), (120, 1.9799)] {
            assert!((student_t_975(nu) - exact).abs() < 2e-4, "t({nu})");
        }
        assert!(student_t_975(30) > student_t_975(31));
        assert!((student_t_975(1_000_000) - 1.96).abs() < 1e-3);
        assert_eq!(student_t_975(0), f64::INFINITY);
    }
}
