//! Prometheus metrics on the `prometheus-client` crate: one [`Registry`] of typed families
//! (label sets are structs, closed label values are enums), rendered in the OpenMetrics text
//! format at `/metrics` (served as [`CONTENT_TYPE`]; Prometheus scrapes it as it scraped the
//! 0.0.4 text format). The encoder appends `_total` to counter samples, so counters are
//! registered without it and the `# TYPE` line of a counter names the family without `_total`;
//! the samples carry the names below. Every family is described (`# HELP`, `# TYPE`) from
//! the start, before its first sample.
//!
//! | name | type | labels | meaning |
//! | --- | --- | --- | --- |
//! | `apprentice_steps_ingested_total` | counter | `run` | steps committed |
//! | `apprentice_labeled_steps_ingested_total` | counter | `run` | committed steps with an expert label |
//! | `apprentice_batches_total` | counter | `run`, `outcome` (`committed`, `duplicate`, `rejected`) | batches received |
//! | `apprentice_labels_submitted_total` | counter | `run` | labels given over the labeling API to unlabeled steps |
//! | `apprentice_webhook_calls_total` | counter | `run`, `outcome` (`answered`, `failed`) | calls to the expert service |
//! | `apprentice_webhook_breaker_open` | gauge | `run` | 1 while the breaker to the expert service is open |
//! | `apprentice_acks_total` | counter | `run` | acks sent (committed and duplicate) |
//! | `apprentice_sessions_connected` | gauge | | open `StreamSteps` streams |
//! | `apprentice_policy_version` | gauge | `run` | newest published version |
//! | `apprentice_iteration` | gauge | `run` | iteration being collected |
//! | `apprentice_trainer_lease` | gauge | `run`, `replica` | 1 while this replica (its name) trains the run, 0 after |
//! | `apprentice_fit_duration_seconds` | histogram | `run` | time to refit the learner |
//! | `apprentice_iteration_score` | gauge | `run`, `measure` (`mean_return`, `falls_per_lap`, `laps`) | evaluation of the newest evaluated version (the one fit after the latest evaluated iteration), the server's or reported by workers |
//! | `apprentice_validation_score` | gauge | `run`, `version` (`newest`, `best`), `bound` (`mean`, `low`, `high`) | the validated score of the newest evaluated version and of the best version: the mean of its episodes' scores and its 95 % interval |
//! | `apprentice_dataset_size` | gauge | `run` | labeled steps in the aggregated dataset at the last fit |
//! | `apprentice_fit_failures_total` | counter | `run`, `cause` (`panic`, `error`) | failed attempts at a fit (its evaluation and reward and RL players included), each retried with backoff |
//! | `apprentice_run_failed` | gauge | `run` | 1 once the run is failed (its fits panicked too many times in a row) |
//!
//! No label is unbounded within a run: `apprentice_iteration_score` has no `iteration` label
//! (one series per run and measure, overwritten after each evaluated fit); the score of every
//! iteration stays in `GET /v1/runs/{id}/metrics`.
//!
//! Its unit tests (`metrics/tests.rs`) render every documented metric with its type and
//! labels and read the exposition text back.

use std::fmt::{self, Write as _};
use std::sync::atomic::AtomicU64;

use prometheus_client::encoding::{
    EncodeLabelSet, EncodeLabelValue, EncodeMetric, LabelValueEncoder, MetricEncoder,
};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::{Metric, Registry};

use crate::domain::FailureCause;

/// The `Content-Type` of [`Metrics::render`]'s output (OpenMetrics text 1.0.0).
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Bucket bounds of the fit-duration histogram, in seconds (`+Inf` is implicit).
const FIT_BUCKETS: [f64; 10] = [0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 60.0];

/// An enum of label values that form a closed set, encoded as the given text.
macro_rules! label_values {
    ($(#[$doc:meta])* $name:ident { $($variant:ident => $text:literal),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        enum $name {
            $($variant),+
        }

        impl $name {
            const ALL: &'static [Self] = &[$(Self::$variant),+];

            fn as_str(self) -> &'static str {
                match self {
                    $(Self::$variant => $text),+
                }
            }

            /// The value `text` names; `None` (and a failed debug assertion) for any other
            /// text, so a caller's typo drops the update instead of adding a label value.
            // Not every set is named by callers' text (batch outcomes are set in this module).
            #[cfg_attr(not(test), allow(dead_code))]
            fn parse(text: &str) -> Option<Self> {
                let value = Self::ALL.iter().copied().find(|v| v.as_str() == text);
                if value.is_none() {
                    tracing::error!(
                        label = stringify!($name),
                        value = text,
                        "metric label value outside its documented set; update dropped"
                    );
                }
                debug_assert!(value.is_some(), "{} has no value {text:?}", stringify!($name));
                value
            }
        }

        impl EncodeLabelValue for $name {
            fn encode(&self, encoder: &mut LabelValueEncoder) -> fmt::Result {
                encoder.write_str(self.as_str())
            }
        }
    };
}

label_values!(
    /// How a step batch ended.
    BatchOutcome {
        Committed => "committed",
        Duplicate => "duplicate",
        Rejected => "rejected",
    }
);

label_values!(
    /// How a call to a run's expert service ended.
    WebhookOutcome {
        Answered => "answered",
        Failed => "failed",
    }
);

label_values!(
    /// Why an attempt at a fit failed.
    FailureCauseLabel {
        Panic => "panic",
        Error => "error",
    }
);

label_values!(
    /// Which version's validated score.
    ScoredVersion {
        Newest => "newest",
        Best => "best",
    }
);

label_values!(
    /// A point of a validated score's interval.
    Bound {
        Mean => "mean",
        Low => "low",
        High => "high",
    }
);

label_values!(
    /// What an evaluation measured.
    Measure {
        MeanReturn => "mean_return",
        FallsPerLap => "falls_per_lap",
        Laps => "laps",
    }
);

#[derive(Clone, Debug, PartialEq, Eq, Hash, EncodeLabelSet)]
struct RunLabels {
    run: String,
}

#[derive(Clone, Debug, PartialEq, Eq, Hash, EncodeLabelSet)]
struct TrainerLabels {
    run: String,
    replica: String,
}

#[derive(Clone, Debug, PartialEq, Eq, Hash, EncodeLabelSet)]
struct BatchLabels {
    run: String,
    outcome: BatchOutcome,
}

#[derive(Clone, Debug, PartialEq, Eq, Hash, EncodeLabelSet)]
struct WebhookLabels {
    run: String,
    outcome: WebhookOutcome,
}

#[derive(Clone, Debug, PartialEq, Eq, Hash, EncodeLabelSet)]
struct FailureLabels {
    run: String,
    cause: FailureCauseLabel,
}

#[derive(Clone, Debug, PartialEq, Eq, Hash, EncodeLabelSet)]
struct ScoreLabels {
    run: String,
    measure: Measure,
}

#[derive(Clone, Debug, PartialEq, Eq, Hash, EncodeLabelSet)]
struct ValidationLabels {
    run: String,
    version: ScoredVersion,
    bound: Bound,
}

fn run(run: &str) -> RunLabels {
    RunLabels {
        run: run.to_string(),
    }
}

type PerRun<M> = Family<RunLabels, M>;
type Score = Gauge<f64, AtomicU64>;
type FitHistograms = Family<RunLabels, Histogram, fn() -> Histogram>;

fn fit_histogram() -> Histogram {
    Histogram::new(FIT_BUCKETS)
}

/// A metric whose `# HELP` and `# TYPE` lines are written even before its first sample
/// (`prometheus-client` leaves empty families out), so every scrape describes every
/// documented metric, as the hand-kept registry did.
#[derive(Debug)]
struct Described<M>(M);

impl<M: EncodeMetric> EncodeMetric for Described<M> {
    fn encode(&self, encoder: MetricEncoder) -> fmt::Result {
        self.0.encode(encoder)
    }

    fn metric_type(&self) -> MetricType {
        self.0.metric_type()
    }
}

/// Registers `metric` under the name its samples are exposed with (a counter's `_total` is
/// left to the encoder) and `help` (the encoder adds the final full stop).
fn register<M: Metric + Clone>(registry: &mut Registry, name: &str, help: &str, metric: M) -> M {
    let name = if metric.metric_type() == MetricType::Counter {
        name.strip_suffix("_total")
            .expect("counter names end with _total")
    } else {
        name
    };
    registry.register(name, help.trim_end_matches('.'), Described(metric.clone()));
    metric
}

/// The process's metrics. Updates are per batch or per fit, never per step.
pub struct Metrics {
    steps_ingested: PerRun<Counter>,
    labeled_steps_ingested: PerRun<Counter>,
    batches: Family<BatchLabels, Counter>,
    acks: PerRun<Counter>,
    labels_submitted: PerRun<Counter>,
    webhook_calls: Family<WebhookLabels, Counter>,
    webhook_breaker_open: PerRun<Gauge>,
    sessions_connected: Gauge,
    policy_version: PerRun<Gauge>,
    iteration: PerRun<Gauge>,
    trainer_lease: Family<TrainerLabels, Gauge>,
    fits: FitMetrics,
    registry: Registry,
}

/// The metrics of the trainers' fits, registered after the others.
struct FitMetrics {
    fit_duration: FitHistograms,
    iteration_score: Family<ScoreLabels, Score>,
    validation_score: Family<ValidationLabels, Score>,
    dataset_size: PerRun<Gauge>,
    fit_failures: Family<FailureLabels, Counter>,
    run_failed: PerRun<Gauge>,
}

impl Default for Metrics {
    fn default() -> Self {
        let mut r = Registry::default();
        Self {
            steps_ingested: register(
                &mut r,
                "apprentice_steps_ingested_total",
                "Steps committed to the dataset.",
                Family::default(),
            ),
            labeled_steps_ingested: register(
                &mut r,
                "apprentice_labeled_steps_ingested_total",
                "Committed steps that carried an expert label.",
                Family::default(),
            ),
            batches: register(
                &mut r,
                "apprentice_batches_total",
                "Step batches received, by outcome.",
                Family::default(),
            ),
            acks: register(
                &mut r,
                "apprentice_acks_total",
                "Batch acknowledgements sent.",
                Family::default(),
            ),
            labels_submitted: register(
                &mut r,
                "apprentice_labels_submitted_total",
                "Expert labels submitted over the labeling API for steps that had none.",
                Family::default(),
            ),
            webhook_calls: register(
                &mut r,
                "apprentice_webhook_calls_total",
                "Calls to a run's expert service, by outcome (answered, failed).",
                Family::default(),
            ),
            webhook_breaker_open: register(
                &mut r,
                "apprentice_webhook_breaker_open",
                "1 while the circuit breaker to a run's expert service is open.",
                Family::default(),
            ),
            sessions_connected: register(
                &mut r,
                "apprentice_sessions_connected",
                "Open StreamSteps streams.",
                Gauge::default(),
            ),
            policy_version: register(
                &mut r,
                "apprentice_policy_version",
                "Newest published policy version.",
                Family::default(),
            ),
            iteration: register(
                &mut r,
                "apprentice_iteration",
                "Iteration being collected.",
                Family::default(),
            ),
            trainer_lease: register(
                &mut r,
                "apprentice_trainer_lease",
                "1 while this replica trains the run (holds its trainer lease).",
                Family::default(),
            ),
            fits: FitMetrics::register(&mut r),
            registry: r,
        }
    }
}

impl FitMetrics {
    fn register(r: &mut Registry) -> Self {
        FitMetrics {
            fit_duration: register(
                r,
                "apprentice_fit_duration_seconds",
                "Time to refit the learner on the aggregated dataset.",
                Family::new_with_constructor(fit_histogram as fn() -> Histogram),
            ),
            iteration_score: register(
                r,
                "apprentice_iteration_score",
                "Evaluation (beta = 0) of the newest evaluated policy version.",
                Family::default(),
            ),
            validation_score: register(
                r,
                "apprentice_validation_score",
                "Validated score (mean, 95 % interval) of the newest evaluated and of the best version.",
                Family::default(),
            ),
            dataset_size: register(
                r,
                "apprentice_dataset_size",
                "Labeled steps in the aggregated dataset at the last fit.",
                Family::default(),
            ),
            fit_failures: register(
                r,
                "apprentice_fit_failures_total",
                "Failed attempts at a fit, by cause (panic, error); each is retried with backoff.",
                Family::default(),
            ),
            run_failed: register(
                r,
                "apprentice_run_failed",
                "1 once a run is failed: its fits panicked too many times in a row.",
                Family::default(),
            ),
        }
    }
}

fn gauge_value(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

impl Metrics {
    pub fn batch_committed(&self, run_id: &str, steps: u64, labeled: u64) {
        self.steps_ingested
            .get_or_create(&run(run_id))
            .inc_by(steps);
        self.labeled_steps_ingested
            .get_or_create(&run(run_id))
            .inc_by(labeled);
        self.batch(run_id, BatchOutcome::Committed);
        self.acks.get_or_create(&run(run_id)).inc();
    }

    pub fn labels_submitted(&self, run_id: &str, labels: u64) {
        self.labels_submitted
            .get_or_create(&run(run_id))
            .inc_by(labels);
    }

    /// `outcome` is `"answered"` or `"failed"`.
    pub fn webhook_call(&self, run_id: &str, outcome: &'static str) {
        if let Some(outcome) = WebhookOutcome::parse(outcome) {
            let labels = WebhookLabels {
                run: run_id.to_string(),
                outcome,
            };
            self.webhook_calls.get_or_create(&labels).inc();
        }
    }

    pub fn webhook_breaker(&self, run_id: &str, open: bool) {
        self.webhook_breaker_open
            .get_or_create(&run(run_id))
            .set(i64::from(open));
    }

    pub fn batch_duplicate(&self, run_id: &str) {
        self.batch(run_id, BatchOutcome::Duplicate);
        self.acks.get_or_create(&run(run_id)).inc();
    }

    pub fn batch_rejected(&self, run_id: &str) {
        self.batch(run_id, BatchOutcome::Rejected);
    }

    fn batch(&self, run_id: &str, outcome: BatchOutcome) {
        let labels = BatchLabels {
            run: run_id.to_string(),
            outcome,
        };
        self.batches.get_or_create(&labels).inc();
    }

    /// `delta` is a whole number of streams (+1 opened, -1 closed).
    pub fn session_connected(&self, delta: f64) {
        self.sessions_connected.inc_by(delta.round() as i64);
    }

    pub fn run_progress(&self, run_id: &str, iteration: u32, version: u32) {
        self.iteration
            .get_or_create(&run(run_id))
            .set(i64::from(iteration));
        self.policy_version
            .get_or_create(&run(run_id))
            .set(i64::from(version));
    }

    /// Whether `replica` (this one) trains the run now.
    pub fn trainer_lease(&self, run_id: &str, replica: &str, held: bool) {
        let labels = TrainerLabels {
            run: run_id.to_string(),
            replica: replica.to_string(),
        };
        self.trainer_lease
            .get_or_create(&labels)
            .set(i64::from(held));
    }

    pub fn fit(&self, run_id: &str, seconds: f64, dataset_size: u64) {
        self.fits
            .dataset_size
            .get_or_create(&run(run_id))
            .set(gauge_value(dataset_size));
        self.fits
            .fit_duration
            .get_or_create(&run(run_id))
            .observe(seconds);
    }

    /// A failed attempt at one of the run's fits.
    pub fn fit_failed(&self, run_id: &str, cause: FailureCause) {
        let cause = match cause {
            FailureCause::Panic => FailureCauseLabel::Panic,
            FailureCause::Error => FailureCauseLabel::Error,
        };
        let labels = FailureLabels {
            run: run_id.to_string(),
            cause,
        };
        self.fits.fit_failures.get_or_create(&labels).inc();
    }

    /// The run is failed.
    pub fn run_failed(&self, run_id: &str) {
        self.fits.run_failed.get_or_create(&run(run_id)).set(1);
    }

    /// The scores of `evaluation`, the run's newest evaluated version's (the server's or
    /// reported by workers).
    pub fn evaluation_scores(&self, run_id: &str, evaluation: &crate::domain::Evaluation) {
        self.iteration_score(run_id, "mean_return", evaluation.mean_return);
        self.iteration_score(run_id, "falls_per_lap", evaluation.falls_per_lap);
        self.iteration_score(run_id, "laps", evaluation.laps);
    }

    /// The validated scores of the run's newest evaluated version and of its best version
    /// (each left as it was when `None`): the mean and the 95 % interval's bounds, or the
    /// score alone for an evaluation of one episode.
    pub fn validation_scores(
        &self,
        run_id: &str,
        newest: Option<&crate::domain::Evaluation>,
        best: Option<&crate::domain::Evaluation>,
    ) {
        for (version, evaluation) in [(ScoredVersion::Newest, newest), (ScoredVersion::Best, best)]
        {
            let Some(evaluation) = evaluation else {
                continue;
            };
            let bounds = match &evaluation.interval {
                Some(i) => vec![
                    (Bound::Mean, i.mean),
                    (Bound::Low, i.low),
                    (Bound::High, i.high),
                ],
                None => evaluation
                    .score
                    .map(|s| (Bound::Mean, s))
                    .into_iter()
                    .collect(),
            };
            for (bound, value) in bounds {
                let labels = ValidationLabels {
                    run: run_id.to_string(),
                    version,
                    bound,
                };
                self.fits.validation_score.get_or_create(&labels).set(value);
            }
        }
    }

    /// The evaluation of the run's newest evaluated version; `measure` is `"mean_return"`,
    /// `"falls_per_lap"` or `"laps"`.
    pub fn iteration_score(&self, run_id: &str, measure: &'static str, value: f64) {
        if let Some(measure) = Measure::parse(measure) {
            let labels = ScoreLabels {
                run: run_id.to_string(),
                measure,
            };
            self.fits.iteration_score.get_or_create(&labels).set(value);
        }
    }

    /// Reads one counter or gauge (for tests and the benchmark): the sum over the samples
    /// named `name` whose labels include `labels`.
    pub fn value(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        samples(&self.render())
            .into_iter()
            .filter(|s| {
                s.name == name
                    && labels
                        .iter()
                        .all(|(k, v)| s.labels.iter().any(|(lk, lv)| lk == k && lv == v))
            })
            .map(|s| s.value)
            .sum()
    }

    /// The OpenMetrics text format (see [`CONTENT_TYPE`]), ending in `# EOF`.
    pub fn render(&self) -> String {
        let mut out = String::new();
        if let Err(error) = prometheus_client::encoding::text::encode(&mut out, &self.registry) {
            tracing::error!(%error, "encoding the metrics failed");
        }
        out
    }
}

/// One sample line of the text format.
#[derive(Debug)]
struct Sample {
    name: String,
    labels: Vec<(String, String)>,
    value: f64,
}

/// The sample lines of `text` (comments skipped); a line it cannot read is skipped.
fn samples(text: &str) -> Vec<Sample> {
    text.lines()
        .filter(|line| !line.starts_with('#') && !line.is_empty())
        .filter_map(sample)
        .collect()
}

fn sample(line: &str) -> Option<Sample> {
    let name_end = line.find(['{', ' '])?;
    let name = line[..name_end].to_string();
    let mut rest = &line[name_end..];
    let mut labels = Vec::new();
    if let Some(inner) = rest.strip_prefix('{') {
        rest = inner;
        while !rest.starts_with('}') {
            let (key, after) = rest.split_once("=\"")?;
            let mut value = String::new();
            let mut chars = after.char_indices();
            let end = loop {
                match chars.next()? {
                    (i, '"') => break i,
                    (_, '\\') => match chars.next()?.1 {
                        'n' => value.push('\n'),
                        c => value.push(c),
                    },
                    (_, c) => value.push(c),
                }
            };
            labels.push((key.to_string(), value));
            rest = &after[end + 1..];
            rest = rest.strip_prefix(',').unwrap_or(rest);
        }
        rest = &rest[1..];
    }
    let value = rest.split_whitespace().next()?;
    let value = match value {
        "+Inf" => f64::INFINITY,
        "-Inf" => f64::NEG_INFINITY,
        v => v.parse().ok()?,
    };
    Some(Sample {
        name,
        labels,
        value,
    })
}

#[cfg(test)]
mod tests;
