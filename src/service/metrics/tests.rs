//! Tests of the metrics: every documented metric is rendered with its type and labels and
//! described before its first sample, the exposition text is read back, the fit durations fall
//! into the documented buckets, and the scores keep only what their doc says.

use super::*;
use std::collections::{BTreeMap, BTreeSet};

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
    // prometheus-client writes `le` before the family's labels (the order is not significant).
    assert!(text.contains("apprentice_fit_duration_seconds_bucket{le=\"0.05\",run=\"r1\"} 1"));
    assert!(text.contains("apprentice_fit_duration_seconds_bucket{le=\"0.01\",run=\"r1\"} 0"));
    assert!(text.contains("apprentice_fit_duration_seconds_count{run=\"r1\"} 1"));
    assert!(text.contains("# HELP apprentice_steps_ingested Steps committed to the dataset.\n"));
    assert!(!text.contains(".."), "one full stop per help text: {text}");
    assert!(text.ends_with("# EOF\n"), "{text}");
    assert_eq!(
        m.value("apprentice_labeled_steps_ingested_total", &[("run", "r1")]),
        256.0
    );
    assert_eq!(m.value("apprentice_batches_total", &[("run", "r1")]), 3.0);
}

/// A row of the module doc's table.
struct Documented {
    name: String,
    kind: String,
    /// Label name to its closed set of values (empty where any value goes, e.g. `run`).
    labels: BTreeMap<String, BTreeSet<String>>,
}

fn backticked(text: &str) -> Vec<String> {
    text.split('`')
        .skip(1)
        .step_by(2)
        .map(str::to_string)
        .collect()
}

fn documented() -> Vec<Documented> {
    include_str!("../metrics.rs")
        .lines()
        .filter_map(|line| line.strip_prefix("//! | `apprentice_"))
        .map(|row| {
            let columns: Vec<&str> = row.split('|').collect();
            let mut labels = BTreeMap::new();
            let mut rest = columns[2].trim();
            while let Some(start) = rest.find('`') {
                let after = &rest[start + 1..];
                let end = after.find('`').expect("closing backtick");
                let key = after[..end].to_string();
                rest = after[end + 1..].trim_start();
                let mut values = BTreeSet::new();
                if let Some(list) = rest.strip_prefix('(') {
                    let close = list.find(')').expect("closing parenthesis");
                    values.extend(backticked(&list[..close]));
                    rest = &list[close + 1..];
                }
                labels.insert(key, values);
            }
            Documented {
                name: format!("apprentice_{}", row.split('`').next().expect("name")),
                kind: columns[1].trim().to_string(),
                labels,
            }
        })
        .collect()
}

/// Every method once, with every closed label value.
fn one_of_each() -> Metrics {
    let m = Metrics::default();
    m.batch_committed("r", 1, 1);
    m.batch_duplicate("r");
    m.batch_rejected("r");
    m.labels_submitted("r", 2);
    m.webhook_call("r", "answered");
    m.webhook_call("r", "failed");
    m.webhook_breaker("r", true);
    m.session_connected(1.0);
    m.run_progress("r", 1, 1);
    m.trainer_lease("r", "host/1/abcd", true);
    m.fit("r", 0.1, 1);
    m.iteration_score("r", "mean_return", -13.5);
    m.iteration_score("r", "falls_per_lap", 0.25);
    m.iteration_score("r", "laps", 2.0);
    let scored = crate::domain::Evaluation {
        interval: crate::domain::ScoreInterval::of(&[1.0, 2.0, 4.0]),
        ..Default::default()
    };
    m.validation_scores("r", Some(&scored), Some(&scored));
    m.fit_failed("r", FailureCause::Panic);
    m.fit_failed("r", FailureCause::Error);
    m.run_failed("r");
    m
}

#[test]
fn every_documented_metric_is_rendered_with_its_type_and_labels() {
    let table = documented();
    assert_eq!(table.len(), 17, "the doc table lists every metric");
    let text = one_of_each().render();
    let rendered = samples(&text);
    for doc in &table {
        let family = match doc.kind.as_str() {
            "counter" => doc
                .name
                .strip_suffix("_total")
                .expect("counters end in _total"),
            _ => doc.name.as_str(),
        };
        assert!(
            text.contains(&format!("\n# TYPE {family} {}\n", doc.kind)),
            "{} is not typed {}: {text}",
            doc.name,
            doc.kind
        );
        assert!(
            text.contains(&format!("# HELP {family} ")),
            "{family} has no help"
        );
        let names: Vec<String> = match doc.kind.as_str() {
            "histogram" => ["_bucket", "_sum", "_count"]
                .iter()
                .map(|suffix| format!("{}{suffix}", doc.name))
                .collect(),
            _ => vec![doc.name.clone()],
        };
        let mut seen: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for name in &names {
            let of_name: Vec<&Sample> = rendered.iter().filter(|s| &s.name == name).collect();
            assert!(!of_name.is_empty(), "no {name} sample: {text}");
            for s in of_name {
                let keys: BTreeSet<&str> = s
                    .labels
                    .iter()
                    .map(|(k, _)| k.as_str())
                    .filter(|k| !(name.ends_with("_bucket") && *k == "le"))
                    .collect();
                let documented: BTreeSet<&str> = doc.labels.keys().map(String::as_str).collect();
                assert_eq!(keys, documented, "labels of {name}");
                for (k, v) in &s.labels {
                    seen.entry(k.clone()).or_default().insert(v.clone());
                }
            }
        }
        for (key, values) in &doc.labels {
            if !values.is_empty() {
                assert_eq!(&seen[key], values, "values of {key} on {}", doc.name);
            }
        }
    }
    // And nothing is exported that the table does not document.
    for line in text.lines().filter_map(|l| l.strip_prefix("# TYPE ")) {
        let (family, kind) = line.split_once(' ').expect("name and type");
        assert!(
            table.iter().any(
                |d| d.kind == kind && (d.name == family || d.name == format!("{family}_total"))
            ),
            "{family} ({kind}) is not documented"
        );
    }
}

#[test]
fn every_documented_metric_is_described_before_its_first_sample() {
    let text = Metrics::default().render();
    for doc in documented() {
        let family = match doc.kind.as_str() {
            "counter" => doc
                .name
                .strip_suffix("_total")
                .expect("counters end in _total"),
            _ => doc.name.as_str(),
        };
        assert!(text.contains(&format!("# HELP {family} ")), "{text}");
        assert!(
            text.contains(&format!("# TYPE {family} {}\n", doc.kind)),
            "{text}"
        );
    }
    assert_eq!(
        samples(&text).len(),
        1,
        "only the unlabelled session gauge has a sample: {text}"
    );
    assert!(
        text.contains("\napprentice_sessions_connected 0\n"),
        "{text}"
    );
}

#[test]
fn sample_values_are_read_back() {
    let m = one_of_each();
    assert_eq!(
        m.value("apprentice_steps_ingested_total", &[("run", "r")]),
        1.0
    );
    assert_eq!(m.value("apprentice_acks_total", &[]), 2.0);
    assert_eq!(
        m.value("apprentice_labels_submitted_total", &[("run", "r")]),
        2.0
    );
    assert_eq!(
        m.value(
            "apprentice_webhook_calls_total",
            &[("run", "r"), ("outcome", "failed")]
        ),
        1.0
    );
    assert_eq!(
        m.value("apprentice_webhook_breaker_open", &[("run", "r")]),
        1.0
    );
    m.webhook_breaker("r", false);
    assert_eq!(
        m.value("apprentice_webhook_breaker_open", &[("run", "r")]),
        0.0
    );
    assert_eq!(m.value("apprentice_sessions_connected", &[]), 1.0);
    m.session_connected(1.0);
    m.session_connected(-1.0);
    m.session_connected(-1.0);
    assert_eq!(m.value("apprentice_sessions_connected", &[]), 0.0);
    assert_eq!(m.value("apprentice_dataset_size", &[("run", "r")]), 1.0);
    assert_eq!(
        m.value(
            "apprentice_iteration_score",
            &[("run", "r"), ("measure", "mean_return")]
        ),
        -13.5
    );
    assert_eq!(
        m.value("apprentice_iteration_score", &[("measure", "laps")]),
        2.0
    );
}

#[test]
fn fit_durations_fall_into_the_documented_buckets() {
    let m = Metrics::default();
    m.fit("r", 0.02, 10);
    m.fit("r", 0.5, 20);
    m.fit("r", 120.0, 30);
    let text = m.render();
    let buckets: Vec<(f64, f64)> = samples(&text)
        .into_iter()
        .filter(|s| s.name == "apprentice_fit_duration_seconds_bucket")
        .map(|s| {
            assert!(s.labels.contains(&("run".to_string(), "r".to_string())));
            assert_eq!(s.labels.len(), 2, "{s:?}");
            let le = &s.labels.iter().find(|(k, _)| k == "le").expect("le").1;
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().expect("a bound")
            };
            (le, s.value)
        })
        .collect();
    let bounds: Vec<f64> = buckets.iter().map(|(le, _)| *le).collect();
    let mut expected = FIT_BUCKETS.to_vec();
    expected.push(f64::INFINITY);
    assert_eq!(bounds, expected);
    for (le, count) in buckets {
        let want = [0.02, 0.5, 120.0].iter().filter(|&&s| s <= le).count();
        assert_eq!(count, want as f64, "bucket le={le}");
    }
    assert!(text.contains("apprentice_fit_duration_seconds_bucket{le=\"0.5\",run=\"r\"} 2"));
    assert!(text.contains("apprentice_fit_duration_seconds_bucket{le=\"+Inf\",run=\"r\"} 3"));
    assert!(text.contains("apprentice_fit_duration_seconds_count{run=\"r\"} 3"));
    let sum = m.value("apprentice_fit_duration_seconds_sum", &[("run", "r")]);
    assert!((sum - 120.52).abs() < 1e-9, "{text}");
    assert_eq!(m.value("apprentice_dataset_size", &[("run", "r")]), 30.0);
}

#[test]
fn iteration_scores_have_no_iteration_label_and_keep_the_newest() {
    let m = Metrics::default();
    for iteration in 0..50u32 {
        m.run_progress("r", iteration + 1, iteration + 1);
        m.iteration_score("r", "falls_per_lap", f64::from(iteration));
        m.iteration_score("r", "mean_return", -f64::from(iteration));
    }
    let text = m.render();
    let rendered = samples(&text);
    assert!(
        rendered
            .iter()
            .all(|s| s.labels.iter().all(|(k, _)| k != "iteration")),
        "{text}"
    );
    let scores: Vec<&Sample> = rendered
        .iter()
        .filter(|s| s.name == "apprentice_iteration_score")
        .collect();
    assert_eq!(scores.len(), 2, "one series per run and measure: {text}");
    assert!(text.contains("apprentice_iteration_score{run=\"r\",measure=\"falls_per_lap\"} 49.0"));
    assert!(text.contains("apprentice_iteration_score{run=\"r\",measure=\"mean_return\"} -49.0"));
    assert!(text.contains("apprentice_iteration{run=\"r\"} 50\n"));
    assert!(text.contains("apprentice_policy_version{run=\"r\"} 50\n"));
}

#[test]
fn label_values_are_escaped_and_read_back() {
    let m = Metrics::default();
    m.batch_rejected("a\"b\\c");
    let text = m.render();
    assert!(
        text.contains(r#"apprentice_batches_total{run="a\"b\\c",outcome="rejected"} 1"#),
        "{text}"
    );
    assert_eq!(
        m.value("apprentice_batches_total", &[("run", "a\"b\\c")]),
        1.0
    );
}

#[test]
fn validation_scores_show_the_newest_and_the_best_versions_intervals() {
    let m = Metrics::default();
    let evaluated = |scores: &[f64]| crate::domain::Evaluation {
        interval: crate::domain::ScoreInterval::of(scores),
        ..Default::default()
    };
    // Newest: 11 ± 4.3027 / √3; best: 20 exactly.
    m.validation_scores(
        "r",
        Some(&evaluated(&[10.0, 12.0, 11.0])),
        Some(&evaluated(&[20.0, 20.0])),
    );
    let read = |version: &str, bound: &str| {
        m.value(
            "apprentice_validation_score",
            &[("run", "r"), ("version", version), ("bound", bound)],
        )
    };
    assert_eq!(read("newest", "mean"), 11.0);
    assert!((read("newest", "low") - (11.0 - 2.484_166)).abs() < 1e-5);
    assert!((read("newest", "high") - (11.0 + 2.484_166)).abs() < 1e-5);
    assert_eq!((read("best", "low"), read("best", "high")), (20.0, 20.0));
    // One episode: the score alone moves, the bounds stay.
    let single = crate::domain::Evaluation {
        score: Some(30.0),
        ..Default::default()
    };
    m.validation_scores("r", None, Some(&single));
    assert_eq!((read("best", "mean"), read("best", "high")), (30.0, 20.0));
    assert_eq!(read("newest", "mean"), 11.0);
}

#[test]
fn closed_label_values_round_trip() {
    for v in BatchOutcome::ALL {
        assert_eq!(BatchOutcome::parse(v.as_str()), Some(*v));
    }
    for v in WebhookOutcome::ALL {
        assert_eq!(WebhookOutcome::parse(v.as_str()), Some(*v));
    }
    for v in Measure::ALL {
        assert_eq!(Measure::parse(v.as_str()), Some(*v));
    }
    for v in FailureCauseLabel::ALL {
        assert_eq!(FailureCauseLabel::parse(v.as_str()), Some(*v));
    }
    for v in ScoredVersion::ALL {
        assert_eq!(ScoredVersion::parse(v.as_str()), Some(*v));
    }
    for v in Bound::ALL {
        assert_eq!(Bound::parse(v.as_str()), Some(*v));
    }
    // The label says what the domain's cause says.
    for cause in [FailureCause::Panic, FailureCause::Error] {
        assert!(FailureCauseLabel::parse(cause.as_str()).is_some());
    }
}

#[test]
fn metrics_are_shared_across_threads() {
    fn shared<T: Send + Sync + Default>() {}
    shared::<Metrics>();
}
