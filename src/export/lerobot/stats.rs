//! The statistics lerobot keeps of each feature (its compute_stats.py), which its policies
//! normalise by: per component, `min`, `max`, `mean`, `std` (the population's), `count` and
//! the quantiles q01, q10, q50, q90, q99.
//!
//! An episode's are computed from all its frames (`meta/episodes`' `stats/…` columns); the
//! dataset's (`meta/stats.json`) are aggregated from the episodes' as lerobot's
//! `aggregate_feature_stats` does:
//!
//! ```text
//! mean = Σᵢ nᵢ meanᵢ / Σᵢ nᵢ
//! var  = Σᵢ nᵢ (stdᵢ² + (meanᵢ − mean)²) / Σᵢ nᵢ  =  Σᵢ nᵢ (stdᵢ² + meanᵢ²) / Σᵢ nᵢ − mean²
//! min, max = the envelope of the episodes'; q ≤ 50: the least of the episodes', q > 50: the greatest
//! ```
//!
//! (global quantiles cannot be recovered from the episodes' quantiles; lerobot keeps this
//! envelope, and so do we). An episode's quantiles are exact, with numpy's linear
//! interpolation between order statistics; lerobot estimates them from a 5000-bin histogram.
//! Image features are per channel over every pixel of every frame, in [0, 1] (b / 255).

use serde_json::{json, Value};

/// The quantiles lerobot keeps (`DEFAULT_QUANTILES`), with their keys.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// One feature's statistics, a value per component (per channel of an image).
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: u64,
    /// In the order of [`QUANTILES`].
    pub quantiles: [Vec<f64>; 5],
}

/// The `q`-quantile of `sorted` (ascending, not empty) as numpy's default computes it:
/// the order statistics around rank q (n − 1), linearly interpolated.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let rank = q * (sorted.len() - 1) as f64;
    let (below, above) = (rank.floor() as usize, rank.ceil() as usize);
    sorted[below] + (sorted[above] - sorted[below]) * (rank - below as f64)
}

/// The value of rank `rank` (0-based) among the pixels a 256-bin `histogram` counts, as b / 255.
fn ranked_pixel(histogram: &[u64; 256], rank: u64) -> f64 {
    let mut seen = 0;
    for (value, &n) in histogram.iter().enumerate() {
        seen += n;
        if seen > rank {
            return value as f64 / 255.0;
        }
    }
    1.0
}

impl FeatureStats {
    /// The statistics of `components`, each the values one component takes over the frames
    /// (all of the same length, at least one). Sorts them in place.
    pub fn of_components(components: &mut [Vec<f64>]) -> FeatureStats {
        let count = components.first().map_or(0, |c| c.len()) as u64;
        let mut stats = FeatureStats::empty(components.len(), count);
        for (k, values) in components.iter_mut().enumerate() {
            values.sort_by(f64::total_cmp);
            let n = values.len() as f64;
            let mean = values.iter().sum::<f64>() / n;
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            stats.min[k] = values[0];
            stats.max[k] = values[values.len() - 1];
            stats.mean[k] = mean;
            stats.std[k] = var.sqrt();
            for (q, (_, at)) in QUANTILES.iter().enumerate() {
                stats.quantiles[q][k] = quantile(values, *at);
            }
        }
        stats
    }

    /// The statistics of an image feature from each channel's histogram of pixel bytes over
    /// `frames` frames, in [0, 1].
    pub fn of_pixels(histograms: &[[u64; 256]], frames: u64) -> FeatureStats {
        let mut stats = FeatureStats::empty(histograms.len(), frames);
        for (c, histogram) in histograms.iter().enumerate() {
            let n: u64 = histogram.iter().sum();
            if n == 0 {
                continue;
            }
            let level = |b: usize| b as f64 / 255.0;
            let mean = histogram
                .iter()
                .enumerate()
                .map(|(b, &k)| k as f64 * level(b))
                .sum::<f64>()
                / n as f64;
            let var = histogram
                .iter()
                .enumerate()
                .map(|(b, &k)| k as f64 * (level(b) - mean).powi(2))
                .sum::<f64>()
                / n as f64;
            stats.min[c] = ranked_pixel(histogram, 0);
            stats.max[c] = ranked_pixel(histogram, n - 1);
            stats.mean[c] = mean;
            stats.std[c] = var.sqrt();
            for (q, (_, at)) in QUANTILES.iter().enumerate() {
                let rank = at * (n - 1) as f64;
                let (below, above) = (rank.floor() as u64, rank.ceil() as u64);
                let (low, high) = (
                    ranked_pixel(histogram, below),
                    ranked_pixel(histogram, above),
                );
                stats.quantiles[q][c] = low + (high - low) * (rank - below as f64);
            }
        }
        stats
    }

    fn empty(components: usize, count: u64) -> FeatureStats {
        let zeros = vec![0.0; components];
        FeatureStats {
            min: zeros.clone(),
            max: zeros.clone(),
            mean: zeros.clone(),
            std: zeros.clone(),
            count,
            quantiles: std::array::from_fn(|_| zeros.clone()),
        }
    }

    /// The statistic named `key` (`min`, …, `q99`; not `count`).
    pub fn values(&self, key: &str) -> Option<&[f64]> {
        match key {
            "min" => Some(&self.min),
            "max" => Some(&self.max),
            "mean" => Some(&self.mean),
            "std" => Some(&self.std),
            _ => QUANTILES
                .iter()
                .position(|(name, _)| *name == key)
                .map(|q| self.quantiles[q].as_slice()),
        }
    }

    /// As lerobot's stats.json writes a feature: lists per component, an image's shaped
    /// (channels, 1, 1), the count as `[n]`.
    pub fn to_json(&self, image: bool) -> Value {
        let shape = |values: &[f64]| -> Value {
            if image {
                values.iter().map(|v| json!([[v]])).collect()
            } else {
                json!(values)
            }
        };
        let mut object = serde_json::Map::new();
        for key in STAT_KEYS {
            if let Some(values) = self.values(key) {
                object.insert(key.to_string(), shape(values));
            }
        }
        object.insert("count".into(), json!([self.count]));
        Value::Object(object)
    }
}

/// The statistics' keys, as lerobot orders them (the count aside).
pub const STAT_KEYS: [&str; 9] = [
    "min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99",
];

/// The dataset's statistics of one feature, folded from its episodes' (see the module's
/// formulas); holds a few numbers per component, whatever the number of episodes.
#[derive(Debug, Clone, Default)]
pub struct AggregatedStats {
    count: u64,
    /// Σᵢ nᵢ meanᵢ and Σᵢ nᵢ (stdᵢ² + meanᵢ²), per component.
    weighted_mean: Vec<f64>,
    weighted_square: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
    quantiles: [Vec<f64>; 5],
}

impl AggregatedStats {
    pub fn add(&mut self, episode: &FeatureStats) {
        let n = episode.count as f64;
        if self.count == 0 {
            *self = AggregatedStats {
                count: 0,
                weighted_mean: vec![0.0; episode.mean.len()],
                weighted_square: vec![0.0; episode.mean.len()],
                min: episode.min.clone(),
                max: episode.max.clone(),
                quantiles: episode.quantiles.clone(),
            };
        }
        self.count += episode.count;
        for k in 0..episode.mean.len() {
            let (mean, std) = (episode.mean[k], episode.std[k]);
            self.weighted_mean[k] += n * mean;
            self.weighted_square[k] += n * (std * std + mean * mean);
            self.min[k] = self.min[k].min(episode.min[k]);
            self.max[k] = self.max[k].max(episode.max[k]);
            for (q, (_, at)) in QUANTILES.iter().enumerate() {
                let value = episode.quantiles[q][k];
                let kept = &mut self.quantiles[q][k];
                *kept = if *at <= 0.5 {
                    kept.min(value)
                } else {
                    kept.max(value)
                };
            }
        }
    }

    /// The dataset's statistics; `None` before any episode.
    pub fn finish(&self) -> Option<FeatureStats> {
        if self.count == 0 {
            return None;
        }
        let n = self.count as f64;
        let mean: Vec<f64> = self.weighted_mean.iter().map(|m| m / n).collect();
        let std = self
            .weighted_square
            .iter()
            .zip(&mean)
            .map(|(s, m)| (s / n - m * m).max(0.0).sqrt())
            .collect();
        Some(FeatureStats {
            min: self.min.clone(),
            max: self.max.clone(),
            mean,
            std,
            count: self.count,
            quantiles: self.quantiles.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_episodes_stats_are_numpys() {
        // np.quantile([1, 2, 3, 4, 10], [.01, .1, .5, .9, .99]) = 1.04, 1.4, 3, 7.6, 9.76
        let stats = FeatureStats::of_components(&mut [vec![4.0, 1.0, 10.0, 3.0, 2.0]]);
        assert_eq!((stats.min[0], stats.max[0], stats.count), (1.0, 10.0, 5));
        assert!((stats.mean[0] - 4.0).abs() < 1e-12);
        // np.std: sqrt(((0 + 9 + 36 + 1 + 4) / 5)) = sqrt(10)
        assert!((stats.std[0] - 10f64.sqrt()).abs() < 1e-12);
        let expected = [1.04, 1.4, 3.0, 7.6, 9.76];
        for (q, want) in expected.iter().enumerate() {
            assert!((stats.quantiles[q][0] - want).abs() < 1e-9, "q{q}");
        }
    }

    #[test]
    fn the_datasets_stats_pool_the_episodes() {
        let mut a = vec![vec![1.0, 2.0, 3.0]];
        let mut b = vec![vec![10.0, 20.0]];
        let mut all = vec![vec![1.0, 2.0, 3.0, 10.0, 20.0]];
        let mut pooled = AggregatedStats::default();
        pooled.add(&FeatureStats::of_components(&mut a));
        pooled.add(&FeatureStats::of_components(&mut b));
        let pooled = pooled.finish().expect("two episodes");
        let whole = FeatureStats::of_components(&mut all);
        assert_eq!(pooled.count, 5);
        assert!((pooled.mean[0] - whole.mean[0]).abs() < 1e-12);
        assert!((pooled.std[0] - whole.std[0]).abs() < 1e-9);
        assert_eq!((pooled.min[0], pooled.max[0]), (1.0, 20.0));
        // q01 is the least of the episodes' q01, q99 the greatest of their q99.
        assert!((pooled.quantiles[0][0] - 1.02).abs() < 1e-9);
        assert!((pooled.quantiles[4][0] - 19.9).abs() < 1e-9);
    }

    #[test]
    fn pixel_stats_match_the_values_they_count() {
        let pixels: Vec<u8> = vec![0, 51, 51, 255, 102];
        let mut histogram = [0u64; 256];
        for &b in &pixels {
            histogram[b as usize] += 1;
        }
        let from_histogram = FeatureStats::of_pixels(&[histogram], 1);
        let mut values = vec![pixels.iter().map(|&b| b as f64 / 255.0).collect()];
        let direct = FeatureStats::of_components(&mut values);
        for key in STAT_KEYS {
            let (a, b) = (from_histogram.values(key), direct.values(key));
            let (a, b) = (a.expect("a stat")[0], b.expect("a stat")[0]);
            assert!((a - b).abs() < 1e-12, "{key}: {a} vs {b}");
        }
        let json = from_histogram.to_json(true);
        assert_eq!(json["max"], json!([[[1.0]]]));
        assert_eq!(json["count"], json!([1]));
    }
}
