//! Prometheus metrics, kept by hand in a small registry: counters, gauges and one histogram
//! family, each with a fixed label set, rendered in the text exposition format at `/metrics`.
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
//! | `apprentice_fit_duration_seconds` | histogram | `run` | time to refit the learner |
//! | `apprentice_iteration_score` | gauge | `run`, `iteration`, `measure` (`mean_return`, `falls_per_lap`, `laps`) | evaluation of the version fit after an iteration |
//! | `apprentice_dataset_size` | gauge | `run` | labeled steps in the aggregated dataset at the last fit |

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;

/// Bucket bounds of the fit-duration histogram, in seconds.
const FIT_BUCKETS: [f64; 10] = [0.001, 0.005, 0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 10.0, 60.0];

type Labels = Vec<(&'static str, String)>;

#[derive(Default)]
struct Histogram {
    buckets: [u64; FIT_BUCKETS.len()],
    count: u64,
    sum: f64,
}

#[derive(Default)]
struct Families {
    counters: BTreeMap<(&'static str, Labels), f64>,
    gauges: BTreeMap<(&'static str, Labels), f64>,
    histograms: BTreeMap<(&'static str, Labels), Histogram>,
}

/// The process's metrics. Updates are per batch or per fit, never per step, so one mutex is
/// cheap enough.
#[derive(Default)]
pub struct Metrics {
    families: Mutex<Families>,
}

const HELP: &[(&str, &str, &str)] = &[
    (
        "apprentice_steps_ingested_total",
        "counter",
        "Steps committed to the dataset.",
    ),
    (
        "apprentice_labeled_steps_ingested_total",
        "counter",
        "Committed steps that carried an expert label.",
    ),
    (
        "apprentice_batches_total",
        "counter",
        "Step batches received, by outcome.",
    ),
    (
        "apprentice_acks_total",
        "counter",
        "Batch acknowledgements sent.",
    ),
    (
        "apprentice_labels_submitted_total",
        "counter",
        "Expert labels submitted over the labeling API for steps that had none.",
    ),
    (
        "apprentice_webhook_calls_total",
        "counter",
        "Calls to a run's expert service, by outcome (answered, failed).",
    ),
    (
        "apprentice_webhook_breaker_open",
        "gauge",
        "1 while the circuit breaker to a run's expert service is open.",
    ),
    (
        "apprentice_sessions_connected",
        "gauge",
        "Open StreamSteps streams.",
    ),
    (
        "apprentice_policy_version",
        "gauge",
        "Newest published policy version.",
    ),
    (
        "apprentice_iteration",
        "gauge",
        "Iteration being collected.",
    ),
    (
        "apprentice_fit_duration_seconds",
        "histogram",
        "Time to refit the learner on the aggregated dataset.",
    ),
    (
        "apprentice_iteration_score",
        "gauge",
        "Evaluation (beta = 0) of the version fit after an iteration.",
    ),
    (
        "apprentice_dataset_size",
        "gauge",
        "Labeled steps in the aggregated dataset at the last fit.",
    ),
];

fn run_label(run: &str) -> Labels {
    vec![("run", run.to_string())]
}

impl Metrics {
    fn with<T>(&self, f: impl FnOnce(&mut Families) -> T) -> T {
        let mut families = self
            .families
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        f(&mut families)
    }

    fn add(&self, name: &'static str, labels: Labels, value: f64) {
        self.with(|f| *f.counters.entry((name, labels)).or_default() += value);
    }

    fn set(&self, name: &'static str, labels: Labels, value: f64) {
        self.with(|f| {
            f.gauges.insert((name, labels), value);
        });
    }

    pub fn batch_committed(&self, run: &str, steps: u64, labeled: u64) {
        self.add(
            "apprentice_steps_ingested_total",
            run_label(run),
            steps as f64,
        );
        self.add(
            "apprentice_labeled_steps_ingested_total",
            run_label(run),
            labeled as f64,
        );
        self.batch(run, "committed");
        self.add("apprentice_acks_total", run_label(run), 1.0);
    }

    pub fn labels_submitted(&self, run: &str, labels: u64) {
        self.add(
            "apprentice_labels_submitted_total",
            run_label(run),
            labels as f64,
        );
    }

    pub fn webhook_call(&self, run: &str, outcome: &'static str) {
        let labels = vec![("run", run.to_string()), ("outcome", outcome.to_string())];
        self.add("apprentice_webhook_calls_total", labels, 1.0);
    }

    pub fn webhook_breaker(&self, run: &str, open: bool) {
        self.set(
            "apprentice_webhook_breaker_open",
            run_label(run),
            f64::from(u8::from(open)),
        );
    }

    pub fn batch_duplicate(&self, run: &str) {
        self.batch(run, "duplicate");
        self.add("apprentice_acks_total", run_label(run), 1.0);
    }

    pub fn batch_rejected(&self, run: &str) {
        self.batch(run, "rejected");
    }

    fn batch(&self, run: &str, outcome: &'static str) {
        let labels = vec![("run", run.to_string()), ("outcome", outcome.to_string())];
        self.add("apprentice_batches_total", labels, 1.0);
    }

    pub fn session_connected(&self, delta: f64) {
        self.with(|f| {
            *f.gauges
                .entry(("apprentice_sessions_connected", Vec::new()))
                .or_default() += delta
        });
    }

    pub fn run_progress(&self, run: &str, iteration: u32, version: u32) {
        self.set("apprentice_iteration", run_label(run), f64::from(iteration));
        self.set(
            "apprentice_policy_version",
            run_label(run),
            f64::from(version),
        );
    }

    pub fn fit(&self, run: &str, seconds: f64, dataset_size: u64) {
        self.set(
            "apprentice_dataset_size",
            run_label(run),
            dataset_size as f64,
        );
        self.with(|f| {
            let h = f
                .histograms
                .entry(("apprentice_fit_duration_seconds", run_label(run)))
                .or_default();
            for (bucket, bound) in h.buckets.iter_mut().zip(FIT_BUCKETS) {
                if seconds <= bound {
                    *bucket += 1;
                }
            }
            h.count += 1;
            h.sum += seconds;
        });
    }

    pub fn iteration_score(&self, run: &str, iteration: u32, measure: &'static str, value: f64) {
        let labels = vec![
            ("run", run.to_string()),
            ("iteration", iteration.to_string()),
            ("measure", measure.to_string()),
        ];
        self.set("apprentice_iteration_score", labels, value);
    }

    /// Reads one counter or gauge (for tests and the benchmark).
    pub fn value(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        self.with(|f| {
            f.counters
                .iter()
                .chain(f.gauges.iter())
                .filter(|((n, l), _)| {
                    *n == name
                        && labels
                            .iter()
                            .all(|(k, v)| l.iter().any(|(lk, lv)| lk == k && lv == v))
                })
                .map(|(_, v)| *v)
                .sum()
        })
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut out = String::new();
        self.with(|f| {
            for (name, kind, help) in HELP {
                let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
                for ((n, labels), value) in f.counters.iter().chain(f.gauges.iter()) {
                    if n == name {
                        let _ = writeln!(out, "{name}{} {value}", render_labels(labels, None));
                    }
                }
                for ((n, labels), h) in &f.histograms {
                    if n != name {
                        continue;
                    }
                    for (count, bound) in h.buckets.iter().zip(FIT_BUCKETS) {
                        let le = bound.to_string();
                        let _ = writeln!(
                            out,
                            "{name}_bucket{} {count}",
                            render_labels(labels, Some(&le))
                        );
                    }
                    let _ = writeln!(
                        out,
                        "{name}_bucket{} {}",
                        render_labels(labels, Some("+Inf")),
                        h.count
                    );
                    let _ = writeln!(out, "{name}_sum{} {}", render_labels(labels, None), h.sum);
                    let _ = writeln!(
                        out,
                        "{name}_count{} {}",
                        render_labels(labels, None),
                        h.count
                    );
                }
            }
        });
        out
    }
}

fn render_labels(labels: &Labels, le: Option<&str>) -> String {
    let mut parts: Vec<String> = labels
        .iter()
        .map(|(k, v)| format!("{k}=\"{}\"", v.replace('\\', "\\\\").replace('"', "\\\"")))
        .collect();
    if let Some(le) = le {
        parts.push(format!("le=\"{le}\""));
    }
    if parts.is_empty() {
        String::new()
    } else {
        format!("{{{}}}", parts.join(","))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counters_and_histograms_in_exposition_format() {
        let m = Metrics::default();
        m.batch_committed("r1", 256, 256);
        m.batch_committed("r1", 44, 0);
        m.batch_duplicate("r1");
        m.fit("r1", 0.02, 300);
        let text = m.render();
        assert!(
            text.contains("apprentice_steps_ingested_total{run=\"r1\"} 300"),
            "{text}"
        );
        assert!(text.contains("apprentice_batches_total{run=\"r1\",outcome=\"duplicate\"} 1"));
        assert!(text.contains("apprentice_acks_total{run=\"r1\"} 3"));
        assert!(text.contains("apprentice_fit_duration_seconds_bucket{run=\"r1\",le=\"0.05\"} 1"));
        assert!(text.contains("apprentice_fit_duration_seconds_bucket{run=\"r1\",le=\"0.01\"} 0"));
        assert!(text.contains("apprentice_fit_duration_seconds_count{run=\"r1\"} 1"));
        assert_eq!(
            m.value("apprentice_labeled_steps_ingested_total", &[("run", "r1")]),
            256.0
        );
    }

    #[test]
    fn every_family_the_code_writes_is_rendered() {
        let m = Metrics::default();
        m.batch_committed("r", 1, 1);
        m.batch_rejected("r");
        m.labels_submitted("r", 2);
        m.webhook_call("r", "failed");
        m.webhook_breaker("r", true);
        m.session_connected(1.0);
        m.run_progress("r", 1, 1);
        m.fit("r", 0.1, 1);
        m.iteration_score("r", 1, "laps", 1.0);
        let text = m.render();
        let families = m.with(|f| {
            f.counters
                .keys()
                .chain(f.gauges.keys())
                .chain(f.histograms.keys())
                .map(|(name, _)| *name)
                .collect::<Vec<_>>()
        });
        for name in families {
            assert!(
                text.contains(&format!("# TYPE {name} ")),
                "{name} has no HELP entry"
            );
            assert!(
                text.contains(&format!("\n{name}")),
                "{name} is not rendered"
            );
        }
    }
}
