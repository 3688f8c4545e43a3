//! Hostile and malformed input over the real server: each request is refused with a status
//! that names the field, and nothing of it is stored.

use std::collections::BTreeSet;

use crate::common::*;
use apprentice::proto as pb;
use prost::Message;
use tonic::Code;

/// The paths of every enum field reachable from `apprentice.v1.RunSpec`, read from the
/// descriptor set the server serves for reflection.
fn enum_fields_of_run_spec() -> BTreeSet<String> {
    let set = prost_types::FileDescriptorSet::decode(pb::FILE_DESCRIPTOR_SET)
        .expect("the descriptor set decodes");
    let messages: Vec<(String, &prost_types::DescriptorProto)> = set
        .file
        .iter()
        .flat_map(|file| {
            let package = file.package().to_string();
            file.message_type
                .iter()
                .map(move |m| (format!(".{package}.{}", m.name()), m))
        })
        .collect();
    fn walk(
        messages: &[(String, &prost_types::DescriptorProto)],
        name: &str,
        prefix: &str,
        depth: usize,
        out: &mut BTreeSet<String>,
    ) {
        let Some((_, message)) = messages.iter().find(|(n, _)| n == name) else {
            return;
        };
        for field in &message.field {
            let path = format!("{prefix}{}", field.name());
            match field.r#type() {
                prost_types::field_descriptor_proto::Type::Enum => {
                    out.insert(path);
                }
                prost_types::field_descriptor_proto::Type::Message if depth < 6 => walk(
                    messages,
                    field.type_name(),
                    &format!("{path}."),
                    depth + 1,
                    out,
                ),
                _ => {}
            }
        }
    }
    let mut out = BTreeSet::new();
    walk(&messages, ".apprentice.v1.RunSpec", "", 0, &mut out);
    out
}

#[tokio::test]
async fn every_enum_of_a_run_spec_refuses_a_value_it_does_not_know() {
    type Set = fn(&mut pb::RunSpec, i32);
    let setters: [(&str, Set); 9] = [
        ("algorithm", |s, v| s.algorithm = v),
        ("irl.reward_update", |s, v| {
            s.irl.get_or_insert_with(Default::default).reward_update = v
        }),
        ("irl.reward_class", |s, v| {
            s.irl.get_or_insert_with(Default::default).reward_class = v
        }),
        ("labeling.expert", |s, v| {
            s.labeling.get_or_insert_with(Default::default).expert = v
        }),
        ("labeling.order", |s, v| {
            s.labeling.get_or_insert_with(Default::default).order = v
        }),
        ("validation.source", |s, v| {
            s.validation.get_or_insert_with(Default::default).source = v
        }),
        ("validation.goal", |s, v| {
            s.validation.get_or_insert_with(Default::default).goal = v
        }),
        ("live.late_action", |s, v| {
            s.live.get_or_insert_with(Default::default).late_action = v
        }),
        ("live.control_lost", |s, v| {
            s.live.get_or_insert_with(Default::default).control_lost = v
        }),
    ];
    // A new enum field in the spec must join this test.
    let covered: BTreeSet<String> = setters.iter().map(|(path, _)| path.to_string()).collect();
    assert_eq!(covered, enum_fields_of_run_spec());

    let dir = tempfile::tempdir().expect("a temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut runs = app.runs();
    for (path, set) in setters {
        for value in [99, -1] {
            let mut spec = continuous_spec(2, 10, 2);
            set(&mut spec, value);
            let status = runs
                .create_run(pb::CreateRunRequest {
                    spec: Some(spec),
                    if_absent: false,
                })
                .await
                .expect_err("an unknown enum value is refused");
            assert_eq!(status.code(), Code::InvalidArgument, "{path}: {status:?}");
            assert!(
                status.message().starts_with(&format!("spec.{path}:")),
                "{path}: {}",
                status.message()
            );
        }
    }
    let listed = runs
        .list_runs(pb::ListRunsRequest::default())
        .await
        .expect("listing works")
        .into_inner();
    assert!(listed.runs.is_empty(), "nothing was created: {listed:?}");
    app.server.shutdown().await.expect("clean shutdown");
}

/// Bytes under `dir`, so a test can tell that a refused value was not written anywhere.
fn bytes_under(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .expect("the data dir lists")
        .filter_map(Result::ok)
        .map(|entry| match entry.metadata() {
            Ok(meta) if meta.is_dir() => bytes_under(&entry.path()),
            Ok(meta) => meta.len(),
            Err(_) => 0,
        })
        .sum()
}

#[tokio::test]
async fn names_that_are_stored_or_logged_are_short_and_printable() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut runs = app.runs();
    for name in [
        "\u{1b}[31mred\u{1b}[0m".to_string(),
        "forged\r\nINFO line".to_string(),
        "nul\u{0}byte".to_string(),
        "x".repeat(10_000),
        "   ".to_string(),
    ] {
        let mut spec = continuous_spec(2, 10, 2);
        spec.name = name;
        let status = runs
            .create_run(pb::CreateRunRequest {
                spec: Some(spec),
                if_absent: false,
            })
            .await
            .expect_err("the name is refused");
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(status.message().starts_with("spec.name:"), "{status:?}");
        assert!(status.message().len() < 200, "{}", status.message());
    }
    let run = create_run(&app, continuous_spec(2, 10, 2)).await;

    let before = bytes_under(dir.path());
    let mut rollouts = app.rollouts();
    for worker in [
        "w".repeat(5_000_000),
        "tab\there".into(),
        "\u{1b}]0;x".into(),
    ] {
        let status = rollouts
            .open_session(pb::OpenSessionRequest {
                run_id: run.id.clone(),
                worker,
                session_id: String::new(),
            })
            .await
            .expect_err("the worker name is refused");
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(status.message().starts_with("worker:"), "{status:?}");
        assert!(status.message().len() < 200, "{}", status.message());
    }
    let grown = bytes_under(dir.path()).saturating_sub(before);
    assert!(
        grown < 1 << 20,
        "refused names grew the data dir by {grown} bytes"
    );

    let base = app.server.http_url();
    for labeler in ["l".repeat(101), "two\nlines".into(), String::new()] {
        let response = http()
            .post(format!("{base}/v1/runs/{}/queue/lease", run.id))
            .json(&serde_json::json!({"labeler": labeler, "max": 1}))
            .send()
            .await
            .expect("request");
        assert_eq!(response.status(), reqwest::StatusCode::BAD_REQUEST);
        let body: serde_json::Value = response.json().await.expect("json");
        assert_eq!(body["field"], "labeler", "{body}");
    }
    let response = http()
        .post(format!("{base}/v1/runs/{}/queue/release", run.id))
        .json(&serde_json::json!({"lease_id": "z".repeat(10_000), "request_ids": []}))
        .send()
        .await
        .expect("request");
    assert_eq!(response.status(), reqwest::StatusCode::BAD_REQUEST);
    let body: serde_json::Value = response.json().await.expect("json");
    assert_eq!(body["field"], "lease_id", "{body}");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn an_error_repeats_at_most_a_short_prefix_of_what_it_was_sent() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    // A megabyte of run id: the answer is NOT_FOUND, and small enough for a client's default
    // 16 KiB metadata limit.
    let status = app
        .runs()
        .get_run(pb::GetRunRequest {
            run_id: "r".repeat(1 << 20),
        })
        .await
        .expect_err("no such run");
    assert_eq!(status.code(), Code::NotFound, "{status:?}");
    assert!(status.message().len() < 200, "{}", status.message());
    assert!(
        status.message().contains("1048576 bytes"),
        "{}",
        status.message()
    );

    let response = http()
        .get(format!(
            "{}/v1/runs/{}/policy",
            app.server.http_url(),
            "p".repeat(10_000)
        ))
        .send()
        .await
        .expect("request");
    assert_eq!(response.status(), reqwest::StatusCode::NOT_FOUND);
    let body = response.text().await.expect("body");
    assert!(body.len() < 300, "{body}");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn quotas_and_evaluations_a_run_could_never_meet_are_refused() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut runs = app.runs();
    type Set = fn(&mut pb::RunSpec);
    let cases: [(&str, Set); 9] = [
        // What a client that writes −1 into the unsigned field sends.
        ("spec.quota.steps:", |s| {
            s.quota.get_or_insert_with(Default::default).steps = u32::MAX
        }),
        ("spec.quota.episodes:", |s| {
            s.quota.get_or_insert_with(Default::default).episodes = u32::MAX
        }),
        ("spec.labeling.budget_per_iteration:", |s| {
            s.labeling
                .get_or_insert_with(Default::default)
                .budget_per_iteration = Some(u32::MAX)
        }),
        ("spec.evaluation_episodes:", |s| {
            s.evaluation_episodes = Some(1001)
        }),
        // The server cannot roll a policy out in a simulator it does not have.
        ("spec.validation.source:", |s| {
            s.environment = None;
            s.evaluation_episodes = Some(5);
            s.validation = Some(pb::Validation {
                source: pb::ValidationSource::Server as i32,
                ..Default::default()
            });
        }),
        ("spec.validation.metric:", |s| {
            s.validation = Some(pb::Validation {
                metric: "crashes; DROP TABLE".into(),
                ..Default::default()
            });
        }),
        // The race's cap is below what every version gets anyway.
        ("spec.validation.max_episodes:", |s| {
            s.evaluation_episodes = Some(5);
            s.validation = Some(pb::Validation {
                max_episodes: Some(4),
                ..Default::default()
            });
        }),
        ("spec.validation.max_episodes:", |s| {
            s.evaluation_episodes = Some(5);
            s.validation = Some(pb::Validation {
                max_episodes: Some(1001),
                ..Default::default()
            });
        }),
        // The server's own evaluation has no metrics of the user's.
        ("spec.validation.metric:", |s| {
            s.environment = Some(pb::Environment {
                name: "reach".into(),
                ..Default::default()
            });
            s.observation_dim = 2;
            s.validation = Some(pb::Validation {
                metric: "crashes".into(),
                ..Default::default()
            });
        }),
    ];
    for (field, set) in cases {
        let mut spec = continuous_spec(2, 10, 2);
        set(&mut spec);
        let status = runs
            .create_run(pb::CreateRunRequest {
                spec: Some(spec),
                if_absent: false,
            })
            .await
            .expect_err("refused");
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(status.message().starts_with(field), "{field}: {status:?}");
    }
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_json_body_error_repeats_a_short_prefix_of_the_wrong_value() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    // serde's message quotes the wrong value; a megabyte of it is not sent back.
    let response = http()
        .post(format!("{}/v1/runs", app.server.http_url()))
        .json(&serde_json::json!({"name": "n", "observation_dim": "x".repeat(1 << 20)}))
        .send()
        .await
        .expect("request");
    assert_eq!(response.status(), reqwest::StatusCode::BAD_REQUEST);
    let body: serde_json::Value = response.json().await.expect("json");
    let error = body["error"].as_str().expect("an error");
    assert!(error.len() < 300, "{error}");
    assert!(
        error.contains(&format!("\"{}… (1048576 bytes)\"", "x".repeat(64))),
        "{error}"
    );
    assert!(error.contains("expected u32"), "{error}");
    assert_eq!(body["field"], "observation_dim", "{body}");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_release_or_skip_names_at_most_the_requests_a_lease_holds() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(2, 10, 2)).await;
    let base = app.server.http_url();
    // 40,000 ids were past SQLite's limit on bound values: the query failed with a 500.
    for (route, ids, status) in [
        ("release", 1000, reqwest::StatusCode::OK),
        ("release", 1001, reqwest::StatusCode::BAD_REQUEST),
        ("skip", 40_000, reqwest::StatusCode::BAD_REQUEST),
    ] {
        let request_ids: Vec<i64> = (1..=ids).collect();
        let response = http()
            .post(format!("{base}/v1/runs/{}/queue/{route}", run.id))
            .json(&serde_json::json!({"lease_id": "lease-none", "request_ids": request_ids}))
            .send()
            .await
            .expect("request");
        assert_eq!(response.status(), status, "{route} of {ids} ids");
        let body: serde_json::Value = response.json().await.expect("json");
        if status == reqwest::StatusCode::OK {
            assert_eq!(body["released"], 0, "{body}");
        } else {
            assert_eq!(body["field"], "request_ids", "{body}");
        }
    }
    app.server.shutdown().await.expect("clean shutdown");
}

/// Sends `spec` to `POST /v1/runs`; the status and the JSON answer.
async fn post_spec(
    app: &TestApp,
    spec: &serde_json::Value,
) -> (reqwest::StatusCode, serde_json::Value) {
    let response = http()
        .post(format!("{}/v1/runs", app.server.http_url()))
        .json(spec)
        .send()
        .await
        .expect("request");
    let status = response.status();
    (status, response.json().await.expect("a JSON answer"))
}

#[tokio::test]
async fn the_http_api_refuses_what_it_does_not_understand_and_names_the_field_meant() {
    let dir = tempfile::tempdir().expect("a temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let spec = serde_json::json!({
        "name": "strict",
        "observation_dim": 2,
        "action_space": {"discrete": {"n": 3}},
        "algorithm": "dagger",
        "quota": {"steps": 10},
        "iterations": 2,
    });
    let with = |key: &str, value: serde_json::Value| {
        let mut spec = spec.clone();
        spec[key] = value;
        spec
    };
    let without = |key: &str| {
        let mut spec = spec.clone();
        spec.as_object_mut().expect("an object").remove(key);
        spec
    };
    let mut renamed = without("iterations");
    renamed["iteratons"] = serde_json::json!(2);
    let cases = [
        (
            with("bta", serde_json::json!({"kind": "constant", "beta": 0.5})),
            "bta",
            "unknown field; did you mean beta?",
        ),
        (
            with("evaluation_episode", serde_json::json!(5)),
            "evaluation_episode",
            "unknown field; did you mean evaluation_episodes?",
        ),
        (
            with(
                "learner",
                serde_json::json!({"kind": "ridge", "lamda": 3.0}),
            ),
            "learner.lamda",
            "unknown field; did you mean lambda?",
        ),
        (
            with("quota", serde_json::json!({"step": 10})),
            "quota.step",
            "unknown field; did you mean steps?",
        ),
        (
            with(
                "labeling",
                serde_json::json!({"order": "oldest_first", "expirt": "people"}),
            ),
            "labeling.expirt",
            "unknown field; did you mean expert?",
        ),
        (
            with("validation", serde_json::json!({"source": "workrs"})),
            "validation.source",
            "`workrs`: unknown variant; did you mean workers?",
        ),
        (
            renamed,
            "iteratons",
            "unknown field; did you mean iterations?",
        ),
        (without("observation_dim"), "observation_dim", "is missing"),
        (without("quota"), "quota", "is missing"),
    ];
    for (body, field, message) in cases {
        let (status, answer) = post_spec(&app, &body).await;
        assert_eq!(status, reqwest::StatusCode::BAD_REQUEST, "{body}: {answer}");
        assert_eq!(answer["field"], field, "{body}: {answer}");
        assert_eq!(
            answer["error"],
            format!("{field}: {message}"),
            "{body}: {answer}"
        );
    }
    let runs = http()
        .get(format!("{}/v1/runs", app.server.http_url()))
        .send()
        .await
        .expect("request");
    let runs: serde_json::Value = runs.json().await.expect("json");
    assert_eq!(runs, serde_json::json!([]), "nothing refused was created");

    // Left out, the learner is the one gRPC and Python give: logistic for discrete actions.
    let (status, run) = post_spec(&app, &spec).await;
    assert_eq!(status, reqwest::StatusCode::CREATED, "{run}");
    assert_eq!(run["spec"]["learner"]["kind"], "logistic", "{run}");

    // Query strings too, and a syntax error names the field being read.
    let id = run["id"].as_str().expect("an id");
    let response = http()
        .get(format!(
            "{}/v1/runs/{id}/policy?verison=1",
            app.server.http_url()
        ))
        .send()
        .await
        .expect("request");
    assert_eq!(response.status(), reqwest::StatusCode::BAD_REQUEST);
    let answer: serde_json::Value = response.json().await.expect("json");
    assert_eq!(answer["field"], "verison", "{answer}");
    assert!(
        answer["error"]
            .as_str()
            .is_some_and(|e| e.contains("did you mean version?")),
        "{answer}"
    );
    let response = http()
        .post(format!("{}/v1/runs", app.server.http_url()))
        .header("content-type", "application/json")
        .body(r#"{"name": "n", "quota": {"steps": }}"#)
        .send()
        .await
        .expect("request");
    assert_eq!(response.status(), reqwest::StatusCode::BAD_REQUEST);
    let answer: serde_json::Value = response.json().await.expect("json");
    assert_eq!(answer["field"], "quota.steps", "{answer}");
    assert!(
        answer["error"]
            .as_str()
            .is_some_and(|e| e.contains("not well formed") && e.contains("column 34")),
        "{answer}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}
