//! Validation: how a policy version drove in β = 0 episodes (the learner alone), where those
//! episodes come from, and which score "return the best π̂ᵢ on validation" ranks versions by.
//!
//! The server scores a version itself on a run's built-in environment. For a simulator of the
//! user's own it cannot, so workers run the episodes and report them
//! (`Rollouts.ReportEvaluation`): per episode its seed, return, steps and named metrics. A
//! version's reported evaluation is the mean over the first `evaluation_episodes` distinct
//! episodes (by seed) that arrived for it; it is ranked once it has all of them. Every
//! evaluation of two episodes or more carries the [`ScoreInterval`] of its validated score,
//! and a race (`algo::race`) may ask for more episodes of the versions it cannot yet tell
//! apart, up to [`Validation::max_episodes`] each.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::error::FieldError;
use super::interval::ScoreInterval;
use super::limits::{MAX_EPISODE_METRICS, MAX_EVALUATION_EPISODES, MAX_METRIC_NAME_CHARS};

/// Who ran a version's evaluation episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum EvaluationSource {
    /// The server, on the run's built-in environment (every evaluation stored before workers
    /// could report one is the server's).
    #[default]
    Server,
    /// Workers, in their own simulator.
    Workers,
}

impl EvaluationSource {
    pub fn as_str(self) -> &'static str {
        match self {
            EvaluationSource::Server => "server",
            EvaluationSource::Workers => "workers",
        }
    }
}

/// How a version drove in evaluation episodes with β = 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Evaluation {
    /// Episodes counted (a reported evaluation may still wait for some).
    pub episodes: u32,
    pub mean_return: f64,
    pub falls_per_lap: f64,
    pub laps: f64,
    pub mean_steps: f64,
    /// Reported evaluations: the mean of each named metric over the episodes that carry it.
    #[serde(default)]
    pub metrics: BTreeMap<String, f64>,
    #[serde(default)]
    pub source: EvaluationSource,
    /// The score under the run's [`Validation`], for readers (ranking recomputes it).
    #[serde(default)]
    pub score: Option<f64>,
    /// The validated score of each episode summarised: count, mean, standard deviation and
    /// its 95 % interval. `None` with fewer than two episodes (and for evaluations stored
    /// before intervals were kept).
    #[serde(default)]
    pub interval: Option<ScoreInterval>,
    /// The server's evaluations: each episode's validated score, episode k's (reset with the
    /// k-th evaluation seed) at k, what a race pairs with the other versions' episodes.
    /// Empty for reported evaluations, whose episodes are stored one per row.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub scores: Vec<f64>,
}

/// Whether the validation score is to be maximised or minimised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ValidationGoal {
    #[default]
    Maximize,
    Minimize,
}

/// The metrics every evaluation has as fields, which a validation may name.
pub const EVALUATION_FIELDS: [&str; 3] = ["falls_per_lap", "laps", "mean_steps"];

/// Where a run's validation scores come from and which score ranks the versions.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Validation {
    /// `None`: the server with a built-in environment, the workers without one.
    #[serde(default)]
    pub source: Option<EvaluationSource>,
    /// `None`: the mean return. Otherwise a reported metric's name, or one of
    /// [`EVALUATION_FIELDS`].
    #[serde(default)]
    pub metric: Option<String>,
    #[serde(default)]
    pub goal: ValidationGoal,
    /// The most episodes a version is evaluated on when the race for the best version asks
    /// for more; `None`: eight times `evaluation_episodes`.
    #[serde(default)]
    pub max_episodes: Option<u32>,
    /// The episodes beyond `evaluation_episodes` the race may ask for over the whole run;
    /// `None`: four times `evaluation_episodes` per iteration (at most five times the plain
    /// evaluation's episodes in all).
    #[serde(default)]
    pub race_episodes: Option<u32>,
}

impl Validation {
    /// The per-version cap of a run that evaluates `wanted` episodes of each version.
    pub fn max_episodes(&self, wanted: u32) -> u32 {
        self.max_episodes
            .unwrap_or(wanted.saturating_mul(8))
            .clamp(wanted, MAX_EVALUATION_EPISODES.max(wanted))
    }

    /// The run's extra episodes of a run of `iterations` that evaluates `wanted` per version.
    pub fn race_episodes(&self, wanted: u32, iterations: u32) -> u32 {
        self.race_episodes
            .unwrap_or(wanted.saturating_mul(4).saturating_mul(iterations))
    }

    /// One reported episode's validated score: its return, or the named metric (a reported
    /// metric of that name first; `mean_steps` is the episode's steps). `None` when the
    /// episode lacks it.
    pub fn episode_score(&self, episode: &EvaluationEpisode) -> Option<f64> {
        match self.metric.as_deref() {
            None => Some(episode.total_return),
            Some(name) => episode
                .metrics
                .get(name)
                .copied()
                .or((name == "mean_steps").then_some(f64::from(episode.steps))),
        }
        .filter(|v| v.is_finite())
    }

    /// The score of `evaluation`: the mean return, or the named metric (a reported metric of
    /// that name first, then the evaluation's field). `None` when the evaluation lacks it or
    /// it is not a finite number.
    pub fn score(&self, evaluation: &Evaluation) -> Option<f64> {
        let value = match self.metric.as_deref() {
            None => Some(evaluation.mean_return),
            Some(name) => evaluation.metrics.get(name).copied().or(match name {
                "falls_per_lap" => Some(evaluation.falls_per_lap),
                "laps" => Some(evaluation.laps),
                "mean_steps" => Some(evaluation.mean_steps),
                _ => None,
            }),
        };
        value.filter(|v| v.is_finite())
    }

    /// Whether score `a` is strictly better than `b`.
    pub fn better(&self, a: f64, b: f64) -> bool {
        match self.goal {
            ValidationGoal::Maximize => a > b,
            ValidationGoal::Minimize => a < b,
        }
    }

    /// The metric's name as reports and dashboards show it.
    pub fn metric_name(&self) -> &str {
        self.metric.as_deref().unwrap_or("mean_return")
    }

    /// The metric's name, if set: a valid metric name.
    pub fn validate(&self) -> Result<(), FieldError> {
        if let Some(metric) = &self.metric {
            check_metric_name("metric", metric)?;
        }
        if let Some(episodes) = self.max_episodes {
            if episodes > MAX_EVALUATION_EPISODES {
                return Err(FieldError::new(
                    "max_episodes",
                    format!("{episodes} is more than {MAX_EVALUATION_EPISODES}"),
                ));
            }
        }
        Ok(())
    }
}

/// A metric's name: 1 to [`MAX_METRIC_NAME_CHARS`] characters of `A-Z a-z 0-9 _ . -`, the
/// first a letter or `_`, so that it is a plain key in JSON, a column in a CSV, a label on a
/// chart.
pub fn check_metric_name(field: &str, name: &str) -> Result<(), FieldError> {
    let valid_start = name
        .chars()
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_');
    let valid_chars = name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'));
    if !valid_start || !valid_chars || name.len() > MAX_METRIC_NAME_CHARS {
        return Err(FieldError::new(
            field,
            format!(
                "{} is not a metric name: 1 to {MAX_METRIC_NAME_CHARS} characters of A-Z a-z 0-9 _ . -, starting with a letter or _",
                super::error::clip(name)
            ),
        ));
    }
    Ok(())
}

/// Episodes of a version the race for the best version asks workers to run and report: the
/// version's contenders all get the same seeds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EvaluationRequest {
    pub version: u32,
    pub seeds: Vec<u64>,
}

/// One evaluation episode as a worker reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluationEpisode {
    /// Names the episode within its version (the seed it was reset with).
    pub seed: u64,
    pub total_return: f64,
    pub steps: u32,
    #[serde(default)]
    pub metrics: BTreeMap<String, f64>,
}

impl EvaluationEpisode {
    /// A finite return, at least one step, and at most [`MAX_EPISODE_METRICS`] metrics with
    /// valid names and finite values. Errors name the field within the episode.
    pub fn validate(&self) -> Result<(), FieldError> {
        if !self.total_return.is_finite() {
            return Err(FieldError::new(
                "total_return",
                format!("is {}, not a finite number", self.total_return),
            ));
        }
        if self.steps == 0 {
            return Err(FieldError::new(
                "steps",
                "is 0; an episode takes at least one step",
            ));
        }
        if self.metrics.len() > MAX_EPISODE_METRICS {
            return Err(FieldError::new(
                "metrics",
                format!(
                    "has {} entries, more than {MAX_EPISODE_METRICS}",
                    self.metrics.len()
                ),
            ));
        }
        for (name, value) in &self.metrics {
            check_metric_name("metrics", name)?;
            if !value.is_finite() {
                return Err(FieldError::new(
                    format!("metrics[{name}]"),
                    format!("is {value}, not a finite number"),
                ));
            }
        }
        Ok(())
    }
}

/// Checks a report's episodes as a whole: 1 to [`MAX_EVALUATION_EPISODES`] of them, each
/// valid, their seeds distinct, and each carrying the metric the validation ranks by (when it
/// names one that is not an evaluation's own field). Errors name `episodes[k]...`.
pub fn validate_report(
    episodes: &[EvaluationEpisode],
    validation: &Validation,
) -> Result<(), FieldError> {
    if episodes.is_empty() || episodes.len() > MAX_EVALUATION_EPISODES as usize {
        return Err(FieldError::new(
            "episodes",
            format!(
                "has {} episodes; report 1 to {MAX_EVALUATION_EPISODES}",
                episodes.len()
            ),
        ));
    }
    let required = validation
        .metric
        .as_deref()
        .filter(|m| !EVALUATION_FIELDS.contains(m));
    let mut seen = std::collections::HashMap::with_capacity(episodes.len());
    for (k, episode) in episodes.iter().enumerate() {
        let within = |e: FieldError| e.within(&format!("episodes[{k}]"));
        episode.validate().map_err(within)?;
        if let Some(first) = seen.insert(episode.seed, k) {
            return Err(within(FieldError::new(
                "seed",
                format!(
                    "{} is episodes[{first}]'s seed too; a version's episodes are named by their seeds",
                    episode.seed
                ),
            )));
        }
        if let Some(metric) = required {
            if !episode.metrics.contains_key(metric) {
                return Err(within(FieldError::new(
                    "metrics",
                    format!("lacks {metric:?}, the metric the run's validation ranks versions by"),
                )));
            }
        }
    }
    Ok(())
}

/// The evaluation of a version from its reported episodes: mean return and steps over all of
/// them, each metric's mean over the episodes that carry it, and `falls_per_lap` and `laps`
/// from the metrics of those names when there are such.
pub fn summarize_reported(episodes: &[EvaluationEpisode], validation: &Validation) -> Evaluation {
    let n = episodes.len().max(1) as f64;
    let mut sums: BTreeMap<String, (f64, u32)> = BTreeMap::new();
    for episode in episodes {
        for (name, value) in &episode.metrics {
            let entry = sums.entry(name.clone()).or_insert((0.0, 0));
            entry.0 += value;
            entry.1 += 1;
        }
    }
    let metrics: BTreeMap<String, f64> = sums
        .into_iter()
        .map(|(name, (sum, count))| (name, sum / f64::from(count)))
        .collect();
    let mut evaluation = Evaluation {
        episodes: episodes.len() as u32,
        mean_return: episodes.iter().map(|e| e.total_return).sum::<f64>() / n,
        falls_per_lap: metrics.get("falls_per_lap").copied().unwrap_or(0.0),
        laps: metrics.get("laps").copied().unwrap_or(0.0),
        mean_steps: episodes.iter().map(|e| f64::from(e.steps)).sum::<f64>() / n,
        metrics,
        source: EvaluationSource::Workers,
        score: None,
        interval: None,
        scores: Vec::new(),
    };
    evaluation.score = validation.score(&evaluation);
    let scores: Vec<f64> = episodes
        .iter()
        .filter_map(|e| validation.episode_score(e))
        .collect();
    evaluation.interval = ScoreInterval::of(&scores);
    evaluation
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(seed: u64, total_return: f64, metrics: &[(&str, f64)]) -> EvaluationEpisode {
        EvaluationEpisode {
            seed,
            total_return,
            steps: 10,
            metrics: metrics.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
        }
    }

    #[test]
    fn reported_episodes_average_into_an_evaluation() {
        let validation = Validation {
            metric: Some("crashes".into()),
            goal: ValidationGoal::Minimize,
            ..Default::default()
        };
        let e = summarize_reported(
            &[
                episode(1, 2.0, &[("crashes", 1.0), ("laps", 2.0)]),
                episode(2, 4.0, &[("crashes", 3.0)]),
            ],
            &validation,
        );
        assert_eq!(e.episodes, 2);
        assert_eq!(e.mean_return, 3.0);
        assert_eq!(e.mean_steps, 10.0);
        assert_eq!(e.metrics["crashes"], 2.0);
        assert_eq!(e.laps, 2.0, "a laps metric fills the field");
        assert_eq!(e.score, Some(2.0));
        // Crashes 1 and 3: s = √2, and 2 ± 12.7062 · √2 / √2.
        let interval = e.interval.expect("two episodes");
        assert_eq!((interval.episodes, interval.mean), (2, 2.0));
        assert!((interval.std - 2f64.sqrt()).abs() < 1e-12);
        assert!(
            (interval.low - (2.0 - 12.7062)).abs() < 1e-9,
            "{interval:?}"
        );
        assert_eq!(e.source, EvaluationSource::Workers);
        assert!(validation.better(1.0, 2.0));
    }

    #[test]
    fn reports_are_checked_field_by_field() {
        let validation = Validation {
            metric: Some("success".into()),
            ..Default::default()
        };
        let ok = episode(1, 1.0, &[("success", 1.0)]);
        assert!(validate_report(std::slice::from_ref(&ok), &validation).is_ok());
        let cases: Vec<(Vec<EvaluationEpisode>, &str)> = vec![
            (vec![], "episodes"),
            (
                vec![ok.clone(), episode(2, f64::NAN, &[("success", 1.0)])],
                "episodes[1].total_return",
            ),
            (vec![ok.clone(), ok.clone()], "episodes[1].seed"),
            (vec![episode(3, 1.0, &[])], "episodes[0].metrics"),
            (
                vec![episode(3, 1.0, &[("success", f64::INFINITY)])],
                "episodes[0].metrics[success]",
            ),
            (
                vec![episode(3, 1.0, &[("success", 1.0), ("bad name", 1.0)])],
                "episodes[0].metrics",
            ),
            (
                vec![EvaluationEpisode {
                    steps: 0,
                    ..ok.clone()
                }],
                "episodes[0].steps",
            ),
        ];
        for (episodes, field) in cases {
            let err = validate_report(&episodes, &validation).expect_err(field);
            assert_eq!(err.field, field, "{err}");
        }
        let many: BTreeMap<String, f64> = (0..=MAX_EPISODE_METRICS)
            .map(|k| (format!("m{k}"), 0.0))
            .collect();
        let crowded = EvaluationEpisode {
            metrics: many,
            ..ok
        };
        assert_eq!(crowded.validate().unwrap_err().field, "metrics");
    }

    #[test]
    fn metric_names_are_plain() {
        for good in ["crashes", "_x", "success.rate", "lap-time", "a1"] {
            assert!(check_metric_name("m", good).is_ok(), "{good}");
        }
        let long = "a".repeat(MAX_METRIC_NAME_CHARS + 1);
        for bad in ["", "1a", "a b", "é", "a\n", long.as_str()] {
            assert!(check_metric_name("m", bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_score_is_the_named_metric_or_the_field() {
        let e = Evaluation {
            mean_return: 5.0,
            falls_per_lap: 0.5,
            metrics: [("success".to_string(), 0.75)].into(),
            ..Default::default()
        };
        let by = |metric: Option<&str>| Validation {
            metric: metric.map(String::from),
            ..Default::default()
        };
        assert_eq!(by(None).score(&e), Some(5.0));
        assert_eq!(by(Some("success")).score(&e), Some(0.75));
        assert_eq!(by(Some("falls_per_lap")).score(&e), Some(0.5));
        assert_eq!(by(Some("crashes")).score(&e), None);
    }
}
