//! The labeling queue over HTTP against a real server: leases that never overlap, leases that
//! expire by themselves, conflicts, resubmissions, overrides that keep their history, a queue
//! that survives a restart, and training that waits for the labels.

use std::collections::HashSet;
use std::sync::Arc;

use crate::common::*;
use apprentice::clock::ManualClock;
use apprentice::proto as pb;
use serde_json::{json, Value};

const DIM: u32 = 3;

pub(crate) fn human_spec(quota_steps: u32, iterations: u32) -> pb::RunSpec {
    let mut spec = continuous_spec(DIM, quota_steps, iterations);
    spec.name = "human-labels".into();
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        order: pb::QueueOrder::OldestFirst as i32,
        fit_deadline_seconds: None,
        budget_per_iteration: None,
        webhook: None,
        ..Default::default()
    });
    // The learner acts: a person answering through the queue cannot drive.
    spec.beta = Some(learner_acts());
    spec
}

/// Steps as a worker without an expert sends them.
pub(crate) fn unlabeled(episode: u64, t0: u32, n: u32) -> Vec<pb::Step> {
    steps(episode, t0, n, DIM, 1)
        .into_iter()
        .map(|mut s| {
            s.expert_label = None;
            s
        })
        .collect()
}

async fn post(base: &str, path: &str, body: Value) -> (reqwest::StatusCode, Value) {
    let response = http()
        .post(format!("{base}{path}"))
        .json(&body)
        .send()
        .await
        .expect("request");
    let status = response.status();
    (status, response.json().await.unwrap_or(Value::Null))
}

/// POSTs a label submission to the run's `/labels`.
async fn submit(base: &str, run_id: &str, body: Value) -> (reqwest::StatusCode, Value) {
    post(base, &format!("/v1/runs/{run_id}/labels"), body).await
}

async fn get(base: &str, path: &str) -> Value {
    http()
        .get(format!("{base}{path}"))
        .send()
        .await
        .expect("request")
        .json()
        .await
        .expect("json")
}

pub(crate) async fn lease(base: &str, run: &str, labeler: &str, max: u32, ttl: u32) -> Value {
    let (status, body) = post(
        base,
        &format!("/v1/runs/{run}/queue/lease"),
        json!({"labeler": labeler, "max": max, "ttl_seconds": ttl}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK, "{body}");
    body
}

pub(crate) fn request_ids(lease: &Value) -> Vec<i64> {
    lease["requests"]
        .as_array()
        .expect("requests")
        .iter()
        .map(|r| r["request_id"].as_i64().expect("id"))
        .collect()
}

/// Labels every request of a lease with the linear test expert (or `expert`).
fn labels_for(lease: &Value, expert: impl Fn(&[f32]) -> [f32; 2]) -> Value {
    let labels: Vec<Value> = lease["requests"]
        .as_array()
        .expect("requests")
        .iter()
        .map(|r| {
            let observation: Vec<f32> = r["observation"]
                .as_array()
                .expect("observation")
                .iter()
                .map(|v| v.as_f64().expect("number") as f32)
                .collect();
            json!({"request_id": r["request_id"], "action": {"continuous": expert(&observation)}})
        })
        .collect();
    json!(labels)
}

async fn stream_unlabeled(app: &TestApp, run_id: &str, n: u32) {
    let session = open_session(app, run_id).await;
    let replies = stream(app, vec![batch(&session.session_id, 1, unlabeled(1, 0, n))]).await;
    let ack = replies[0].as_ref().expect("acked");
    assert_eq!(ack.committed_steps, n);
}

#[tokio::test]
async fn people_label_over_http_and_training_waits_for_their_labels() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(20, 2)).await;
    let session = open_session(&app, &run.id).await;
    let replies = stream(
        &app,
        vec![batch(&session.session_id, 1, unlabeled(1, 0, 20))],
    )
    .await;
    let ack = replies[0].as_ref().expect("acked");
    assert!(
        !ack.collecting,
        "20 collected steps fill the quota; the labels are awaited"
    );

    let stats = get(&base, &format!("/v1/runs/{}/queue/stats", run.id)).await;
    assert_eq!(
        stats["pending"], 20,
        "every unlabeled step entered the queue: {stats}"
    );
    assert_eq!(
        get_run(&app, &run.id).await.policy_version,
        1,
        "no fit without labels"
    );

    let alice = lease(&base, &run.id, "alice", 10, 300).await;
    let bob = lease(&base, &run.id, "bob", 10, 300).await;
    let carol = lease(&base, &run.id, "carol", 10, 300).await;
    assert_eq!(request_ids(&alice).len(), 10);
    assert_eq!(request_ids(&bob).len(), 10);
    assert!(request_ids(&carol).is_empty(), "everything is leased");
    let first = &alice["requests"][0];
    assert_eq!(
        first["learner_action"],
        json!({"continuous": [0.0, 0.0]}),
        "what the learner proposed"
    );

    // Alice may not answer Bob's requests while Bob holds them: 409, and nothing is stored.
    let labels = labels_for(&bob, linear_expert);
    let (status, body) = submit(
        &base,
        &run.id,
        json!({"labeler": "alice", "lease_id": alice["lease_id"], "labels": labels}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::CONFLICT, "{body}");
    assert!(
        body["error"]
            .as_str()
            .expect("message")
            .contains("leased to bob"),
        "{body}"
    );

    let labels = labels_for(&alice, linear_expert);
    let submission = json!({"labeler": "alice", "lease_id": alice["lease_id"], "labels": labels});
    let (status, body) = submit(&base, &run.id, submission.clone()).await;
    assert_eq!(status, reqwest::StatusCode::OK, "{body}");
    assert_eq!(body, json!({"accepted": 10, "unchanged": 0}));
    let (status, body) = submit(&base, &run.id, submission).await;
    assert_eq!(status, reqwest::StatusCode::OK);
    assert_eq!(
        body,
        json!({"accepted": 0, "unchanged": 10}),
        "a resubmission is harmless"
    );
    assert_eq!(
        get_run(&app, &run.id).await.policy_version,
        1,
        "10 of 20 labels: still waiting"
    );

    let labels = labels_for(&bob, linear_expert);
    let (status, _) = submit(
        &base,
        &run.id,
        json!({"labeler": "bob", "lease_id": bob["lease_id"], "labels": labels}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK);

    let update = wait_for_version(&app, &run.id, 1).await;
    assert_eq!(update.version, 2);
    assert_eq!(update.policy.expect("weights").dataset_size, 20);
    assert_acts_like(
        &app,
        &run.id,
        &[0.2f32, 0.1, -0.3],
        linear_expert,
        "fit on the people's labels",
    )
    .await;
    let stats = get(&base, &format!("/v1/runs/{}/queue/stats", run.id)).await;
    assert_eq!(stats["labeled"], 20);
    assert_eq!(
        stats["labels_by_labeler"],
        json!([["alice", 10], ["bob", 10]])
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn sixteen_concurrent_labelers_never_receive_the_same_request() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(1000, 1)).await;
    stream_unlabeled(&app, &run.id, 400).await;

    let mut labelers = tokio::task::JoinSet::new();
    for k in 0..16 {
        let (base, run_id) = (base.clone(), run.id.clone());
        labelers.spawn(async move {
            let mut mine = Vec::new();
            loop {
                let lease = lease(&base, &run_id, &format!("labeler-{k}"), 7, 300).await;
                let ids = request_ids(&lease);
                if ids.is_empty() {
                    return mine;
                }
                mine.extend(ids);
            }
        });
    }
    let mut seen = HashSet::new();
    let mut total = 0;
    while let Some(joined) = labelers.join_next().await {
        for id in joined.expect("labeler") {
            total += 1;
            assert!(seen.insert(id), "request {id} was handed to two labelers");
        }
    }
    assert_eq!(total, 400, "every request was leased exactly once");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn an_expired_lease_returns_its_requests_to_the_queue() {
    let dir = tempfile::tempdir().expect("temp dir");
    let clock = Arc::new(ManualClock::new(1_000_000));
    let app = spawn_app_with_clock(dir.path(), 4096, "127.0.0.1:0", clock.clone()).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(1000, 1)).await;
    stream_unlabeled(&app, &run.id, 5).await;

    let alice = lease(&base, &run.id, "alice", 5, 60).await;
    assert_eq!(request_ids(&alice).len(), 5);
    assert!(request_ids(&lease(&base, &run.id, "bob", 5, 60).await).is_empty());

    clock.advance(59_000);
    assert!(
        request_ids(&lease(&base, &run.id, "bob", 5, 60).await).is_empty(),
        "not yet expired"
    );
    clock.advance(2_000);
    let stats = get(&base, &format!("/v1/runs/{}/queue/stats", run.id)).await;
    assert_eq!(
        (stats["pending"].as_u64(), stats["leased"].as_u64()),
        (Some(5), Some(0)),
        "{stats}"
    );
    let bob = lease(&base, &run.id, "bob", 5, 60).await;
    assert_eq!(
        request_ids(&bob),
        request_ids(&alice),
        "the expired requests are offered again"
    );

    let (status, _) = submit(&base, &run.id,
        json!({"labeler": "alice", "lease_id": alice["lease_id"], "labels": labels_for(&alice, linear_expert)}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::CONFLICT, "Bob holds them now");
    let queue = get(&base, &format!("/v1/runs/{}/queue?state=leased", run.id)).await;
    assert_eq!(queue.as_array().map(Vec::len), Some(5));
    assert_eq!(queue[0]["leased_by"], "bob");

    // Released requests are offered at once; skipped ones never again.
    let ids = request_ids(&bob);
    let (status, body) = post(
        &base,
        &format!("/v1/runs/{}/queue/release", run.id),
        json!({"lease_id": bob["lease_id"], "request_ids": &ids[..2]}),
    )
    .await;
    assert_eq!(
        (status, body["released"].as_u64()),
        (reqwest::StatusCode::OK, Some(2))
    );
    let (_, body) = post(
        &base,
        &format!("/v1/runs/{}/queue/skip", run.id),
        json!({"lease_id": bob["lease_id"]}),
    )
    .await;
    assert_eq!(body["skipped"], 3);
    let carol = lease(&base, &run.id, "carol", 10, 60).await;
    assert_eq!(request_ids(&carol), ids[..2].to_vec());
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn the_queue_and_its_leases_survive_a_restart() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(30, 2)).await;
    stream_unlabeled(&app, &run.id, 30).await;
    let alice = lease(&base, &run.id, "alice", 12, 3600).await;
    app.server.shutdown().await.expect("clean shutdown");

    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let stats = get(&base, &format!("/v1/runs/{}/queue/stats", run.id)).await;
    assert_eq!(
        (stats["pending"].as_u64(), stats["leased"].as_u64()),
        (Some(18), Some(12)),
        "{stats}"
    );
    // Alice's lease still holds after the restart and her labels are taken.
    let (status, body) = submit(&base, &run.id,
        json!({"labeler": "alice", "lease_id": alice["lease_id"], "labels": labels_for(&alice, linear_expert)}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK, "{body}");
    let rest = lease(&base, &run.id, "bob", 100, 300).await;
    assert_eq!(request_ids(&rest).len(), 18);
    let (status, _) = submit(&base, &run.id,
        json!({"labeler": "bob", "lease_id": rest["lease_id"], "labels": labels_for(&rest, linear_expert)}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK);
    assert_eq!(wait_for_version(&app, &run.id, 1).await.version, 2);
    app.server.shutdown().await.expect("clean shutdown");
}

/// A second expert, to tell overridden labels from the originals.
fn other_expert(observation: &[f32]) -> [f32; 2] {
    [(-0.3 * observation[1]).clamp(-1.0, 1.0), 0.7]
}

#[tokio::test]
async fn an_override_replaces_the_label_in_the_fit_and_keeps_the_history() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(20, 3)).await;
    stream_unlabeled(&app, &run.id, 20).await;
    let first = lease(&base, &run.id, "alice", 20, 300).await;
    let (status, _) = submit(&base, &run.id,
        json!({"labeler": "alice", "lease_id": first["lease_id"], "labels": labels_for(&first, linear_expert)}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK);
    assert_eq!(wait_for_version(&app, &run.id, 1).await.version, 2);

    // Without `override`, a different label for a labeled request is refused.
    let (status, _) = submit(
        &base,
        &run.id,
        json!({"labeler": "bob", "labels": labels_for(&first, other_expert)}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::CONFLICT);
    let mut overrides = labels_for(&first, other_expert);
    for label in overrides.as_array_mut().expect("array") {
        label["override"] = json!(true);
    }
    let (status, body) = submit(
        &base,
        &run.id,
        json!({"labeler": "bob", "labels": overrides}),
    )
    .await;
    assert_eq!(
        (status, body["accepted"].as_u64()),
        (reqwest::StatusCode::OK, Some(20))
    );

    // Iteration 2's data, labeled by the second expert, triggers the next fit. The ridge
    // statistics must have traded the 20 old labels for the new ones: the fit is the second
    // expert exactly, not a blend.
    let session = open_session(&app, &run.id).await;
    let mut next = unlabeled(1, 0, 20);
    for s in &mut next {
        s.policy_version = 2;
    }
    let replies = stream(&app, vec![batch(&session.session_id, 1, next)]).await;
    assert!(replies[0].is_ok());
    let second = lease(&base, &run.id, "bob", 20, 300).await;
    let (status, _) = submit(&base, &run.id,
        json!({"labeler": "bob", "lease_id": second["lease_id"], "labels": labels_for(&second, other_expert)}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK);
    let update = wait_for_version(&app, &run.id, 2).await;
    assert_eq!(update.version, 3);
    assert_eq!(
        update.policy.expect("weights").dataset_size,
        40,
        "overrides add no samples"
    );
    assert_acts_like(
        &app,
        &run.id,
        &[0.4f32, -0.5, 0.1],
        other_expert,
        "the overridden labels left the fit",
    )
    .await;
    let stats = get(&base, &format!("/v1/runs/{}/queue/stats", run.id)).await;
    assert_eq!(
        stats["labels_by_labeler"],
        json!([["alice", 20], ["bob", 40]]),
        "history kept"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn bad_label_requests_name_the_field() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(100, 1)).await;
    stream_unlabeled(&app, &run.id, 4).await;
    let held = lease(&base, &run.id, "alice", 3, 300).await;
    let id = request_ids(&held)[0];

    // Under a lease, only that lease's requests: the fourth is pending, in no lease.
    let pending = get(&base, &format!("/v1/runs/{}/queue?state=pending", run.id)).await;
    let outside = pending[0]["request_id"]
        .as_i64()
        .expect("a pending request");
    assert!(!request_ids(&held).contains(&outside));
    let (status, body) = submit(
        &base,
        &run.id,
        json!({"labeler": "alice", "lease_id": held["lease_id"],
               "labels": [{"request_id": id, "action": {"continuous": [0.0, 0.5]}},
                          {"request_id": outside, "action": {"continuous": [0.0, 0.5]}}]}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::CONFLICT, "{body}");
    assert_eq!(body["field"], "labels[1].request_id", "{body}");
    assert!(
        body["error"]
            .as_str()
            .is_some_and(|e| e.contains("is not in lease")),
        "{body}"
    );

    let (status, body) = submit(
        &base,
        &run.id,
        json!({"labeler": "alice", "lease_id": held["lease_id"],
               "labels": [{"request_id": id, "action": {"continuous": [0.0, 0.5]}},
                          {"request_id": id, "action": {"continuous": [3.0, 0.5]}}]}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::BAD_REQUEST);
    assert_eq!(body["field"], "labels[1].action", "{body}");
    let (status, body) = submit(&base, &run.id,
        json!({"labeler": "alice", "labels": [{"request_id": 999_999, "action": {"continuous": [0.0, 0.5]}}]}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::NOT_FOUND);
    assert!(body["error"]
        .as_str()
        .expect("message")
        .contains("labels[0].request_id"));
    // A bare number where the action's object belongs, and a typo of a key, name their place.
    let (status, body) = submit(
        &base,
        &run.id,
        json!({"labeler": "alice", "lease_id": held["lease_id"],
               "labels": [{"request_id": id, "action": 2}]}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::BAD_REQUEST);
    assert_eq!(body["field"], "labels[0].action", "{body}");
    assert!(
        body["error"]
            .as_str()
            .is_some_and(|e| e.contains("invalid type: integer `2`")),
        "{body}"
    );
    let (status, body) = submit(
        &base,
        &run.id,
        json!({"labeler": "alice", "lease": held["lease_id"],
               "labels": [{"request_id": id, "action": {"continuous": [0.0, 0.5]}}]}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::BAD_REQUEST);
    assert_eq!(body["field"], "lease", "{body}");
    assert!(
        body["error"]
            .as_str()
            .is_some_and(|e| e.ends_with("did you mean lease_id?")),
        "{body}"
    );
    let (status, body) = post(
        &base,
        &format!("/v1/runs/{}/queue/lease", run.id),
        json!({"labeler": "alice", "max": 0}),
    )
    .await;
    assert_eq!(
        (status, body["field"].as_str()),
        (reqwest::StatusCode::BAD_REQUEST, Some("max"))
    );
    let (status, body) = post(
        &base,
        "/v1/runs/run-nope/queue/lease",
        json!({"labeler": "alice"}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::NOT_FOUND, "{body}");
    let (status, body) = post(
        &base,
        &format!("/v1/runs/{}/queue/lease", run.id),
        json!({"labeler": ""}),
    )
    .await;
    assert_eq!(
        (status, body["field"].as_str()),
        (reqwest::StatusCode::BAD_REQUEST, Some("labeler"))
    );
    // Nothing of the refused submission was stored.
    let stats = get(&base, &format!("/v1/runs/{}/queue/stats", run.id)).await;
    assert_eq!(stats["labeled"], 0);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_submission_names_a_lease_the_caller_holds_or_comes_from_an_admin() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(100, 1)).await;
    stream_unlabeled(&app, &run.id, 4).await;
    let held = lease(&base, &run.id, "alice", 2, 300).await;
    let pending: Vec<i64> = get(&base, &format!("/v1/runs/{}/queue?state=pending", run.id))
        .await
        .as_array()
        .expect("a list")
        .iter()
        .filter_map(|r| r["request_id"].as_i64())
        .collect();
    assert_eq!(pending.len(), 2, "two requests are not leased");
    let label = |id: i64| json!([{"request_id": id, "action": {"continuous": [0.0, 0.5]}}]);
    let as_labeler = |body: Value| {
        let url = format!("{base}/v1/runs/{}/labels", run.id);
        async move {
            let response = http_as(LABELER_TOKEN)
                .post(url)
                .json(&body)
                .send()
                .await
                .expect("request");
            let status = response.status();
            (
                status,
                response.json::<Value>().await.unwrap_or(Value::Null),
            )
        }
    };

    // A made-up lease id, on a pending request: refused, and nothing stored.
    let (status, body) = as_labeler(
        json!({"labeler": "alice", "lease_id": "lease-nope", "labels": label(pending[0])}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::NOT_FOUND, "{body}");
    assert!(
        body["error"]
            .as_str()
            .expect("a message")
            .starts_with("lease_id:"),
        "{body}"
    );
    // Alice's lease named by bob: refused.
    let (status, body) = as_labeler(
        json!({"labeler": "bob", "lease_id": held["lease_id"], "labels": label(pending[0])}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::CONFLICT, "{body}");
    // A labeler without a lease: refused; an admin without one: the documented exception.
    let (status, body) = as_labeler(json!({"labeler": "bob", "labels": label(pending[0])})).await;
    assert_eq!(status, reqwest::StatusCode::FORBIDDEN, "{body}");
    let stats = get(&base, &format!("/v1/runs/{}/queue/stats", run.id)).await;
    assert_eq!(
        stats["labeled"], 0,
        "nothing of the refused submissions was stored"
    );
    let (status, body) = submit(
        &base,
        &run.id,
        json!({"labeler": "carol", "labels": label(pending[0])}),
    )
    .await;
    assert_eq!(
        (status, body["accepted"].as_u64()),
        (reqwest::StatusCode::OK, Some(1)),
        "{body}"
    );
    // Alice's own lease labels her requests.
    let (status, body) = as_labeler(json!({"labeler": "alice", "lease_id": held["lease_id"],
        "labels": label(request_ids(&held)[0])}))
    .await;
    assert_eq!(
        (status, body["accepted"].as_u64()),
        (reqwest::StatusCode::OK, Some(1)),
        "{body}"
    );
    let stats = get(&base, &format!("/v1/runs/{}/queue/stats", run.id)).await;
    assert_eq!(stats["labeled"], 2);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn with_a_deadline_the_fit_uses_what_is_labeled_when_it_passes() {
    let dir = tempfile::tempdir().expect("temp dir");
    let clock = Arc::new(ManualClock::new(apprentice::clock::now_ms()));
    let app = spawn_app_with_clock(dir.path(), 4096, "127.0.0.1:0", clock.clone()).await;
    let base = app.server.http_url();
    let mut spec = human_spec(20, 2);
    if let Some(labeling) = spec.labeling.as_mut() {
        labeling.fit_deadline_seconds = Some(600);
    }
    let run = create_run(&app, spec).await;
    stream_unlabeled(&app, &run.id, 20).await;
    let held = lease(&base, &run.id, "alice", 6, 3600).await;
    let all = labels_for(&held, linear_expert);
    let labels = all.as_array().expect("array").clone();
    let path = format!("/v1/runs/{}/labels", run.id);
    let submit = |labels: &[Value]| json!({"labeler": "alice", "lease_id": held["lease_id"], "labels": labels});
    let (status, _) = post(&base, &path, submit(&labels[..5])).await;
    assert_eq!(status, reqwest::StatusCode::OK);
    assert_eq!(
        get_run(&app, &run.id).await.policy_version,
        1,
        "before the deadline: waiting"
    );
    clock.advance(601_000);
    // The next label wakes the trainer, which now finds the deadline passed.
    let (status, _) = post(&base, &path, submit(&labels[5..6])).await;
    assert_eq!(status, reqwest::StatusCode::OK);
    let update = wait_for_version(&app, &run.id, 1).await;
    assert_eq!(update.version, 2);
    // The deadline passed with 5 labels in and the 6th on its way: a trainer woken late by
    // the 5th label's commit finds the deadline passed and fits on 5, one woken by the 6th
    // fits on 6. Either is what was labeled when it passed; the 20 asked for are not waited for.
    let fitted_on = update.policy.expect("weights").dataset_size;
    assert!(
        (5..=6).contains(&fitted_on),
        "fit on the labels in at the deadline (5 or 6 of the 20 asked), not {fitted_on}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_label_budget_caps_the_requests_asked_per_iteration() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let mut spec = human_spec(30, 2);
    if let Some(labeling) = spec.labeling.as_mut() {
        labeling.budget_per_iteration = Some(10);
    }
    let run = create_run(&app, spec).await;
    stream_unlabeled(&app, &run.id, 30).await;
    let first = lease(&base, &run.id, "alice", 100, 300).await;
    assert_eq!(
        request_ids(&first).len(),
        10,
        "the budget, not the 30 waiting"
    );
    assert!(request_ids(&lease(&base, &run.id, "bob", 100, 300).await).is_empty());
    let (status, _) = submit(&base, &run.id,
        json!({"labeler": "alice", "lease_id": first["lease_id"], "labels": labels_for(&first, linear_expert)}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK);
    let update = wait_for_version(&app, &run.id, 1).await;
    assert_eq!(
        update.policy.expect("weights").dataset_size,
        10,
        "the iteration fits on its budget"
    );
    assert!(
        request_ids(&lease(&base, &run.id, "bob", 100, 300).await).is_empty(),
        "iteration 1's budget is spent"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn most_uncertain_first_offers_the_states_nearest_the_learners_decision_boundary() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let mut spec = discrete_spec(DIM, 2);
    spec.quota = Some(pb::Quota {
        episodes: 0,
        steps: 40,
    });
    spec.iterations = 2;
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        order: pb::QueueOrder::MostUncertainFirst as i32,
        fit_deadline_seconds: None,
        webhook: None,
        budget_per_iteration: None,
        ..Default::default()
    });
    spec.beta = Some(learner_acts());
    let run = create_run(&app, spec).await;
    let discrete = |index| pb::Action {
        values: vec![],
        index,
        ..Default::default()
    };
    let step_at = |t: u32, x: f32, version: u32| pb::Step {
        episode: 1,
        t,
        observation: vec![x, 0.0, 0.0],
        executed_action: Some(discrete(0)),
        learner_action: Some(discrete(0)),
        expert_label: None,
        reward: 0.0,
        done: false,
        policy_version: version,
        beta: 1.0,
        expert_executed: true,
        simulator_state: vec![],
        ..Default::default()
    };
    // Iteration 1: 40 states spread over [-1, 1]; the expert's class is the sign of x.
    let session = open_session(&app, &run.id).await;
    let first: Vec<pb::Step> = (0..40)
        .map(|t| step_at(t, t as f32 / 19.5 - 1.0, 1))
        .collect();
    assert!(stream(&app, vec![batch(&session.session_id, 1, first)]).await[0].is_ok());
    let held = lease(&base, &run.id, "alice", 40, 300).await;
    let labels: Vec<Value> = held["requests"]
        .as_array()
        .expect("requests")
        .iter()
        .map(|r| {
            let x = r["observation"][0].as_f64().expect("x");
            json!({"request_id": r["request_id"], "action": {"discrete": u32::from(x > 0.0)}})
        })
        .collect();
    let (status, _) = submit(
        &base,
        &run.id,
        json!({"labeler": "alice", "lease_id": held["lease_id"], "labels": labels}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK);
    assert_eq!(wait_for_version(&app, &run.id, 1).await.version, 2);

    // Iteration 2: states far from the boundary first, two near it last; the near ones are
    // offered first.
    let xs = [0.95f32, -0.9, 0.8, -0.85, 0.02, -0.03];
    let second: Vec<pb::Step> = xs
        .iter()
        .enumerate()
        .map(|(k, &x)| step_at(100 + k as u32, x, 2))
        .collect();
    assert!(stream(&app, vec![batch(&session.session_id, 2, second)]).await[0].is_ok());
    let offered = lease(&base, &run.id, "bob", 2, 300).await;
    let near: Vec<f64> = offered["requests"]
        .as_array()
        .expect("requests")
        .iter()
        .map(|r| r["observation"][0].as_f64().expect("x").abs())
        .collect();
    assert_eq!(near.len(), 2);
    assert!(
        near.iter().all(|x| *x < 0.05),
        "the two most uncertain states come first: {near:?}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_renewed_lease_keeps_its_requests_past_its_first_ttl() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(100, 1)).await;
    stream_unlabeled(&app, &run.id, 3).await;
    let held = lease(&base, &run.id, "alice", 2, 1).await;
    let renew = |ttl: u32| {
        let (base, run, lease) = (base.clone(), run.id.clone(), held["lease_id"].clone());
        async move {
            post(
                &base,
                &format!("/v1/runs/{run}/queue/renew"),
                json!({"lease_id": lease, "ttl_seconds": ttl}),
            )
            .await
        }
    };
    let (status, body) = renew(300).await;
    assert_eq!(status, reqwest::StatusCode::OK, "{body}");
    assert_eq!(body["renewed"], 2, "{body}");
    // Past the first TTL of 1 s the requests are still Alice's: Bob gets only the third.
    tokio::time::sleep(std::time::Duration::from_millis(1200)).await;
    let bob = lease(&base, &run.id, "bob", 10, 300).await;
    assert_eq!(request_ids(&bob).len(), 1, "{bob}");
    let (status, body) = post(
        &base,
        &format!("/v1/runs/{}/queue/renew", run.id),
        json!({"lease_id": held["lease_id"], "ttl_seconds": 0}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::BAD_REQUEST, "{body}");
    assert_eq!(body["field"], "ttl_seconds", "{body}");
    app.server.shutdown().await.expect("clean shutdown");
}
