//! Frames over the real server: a worker's PNG stored beside its label request and served
//! with its episode's earlier frames, checked by size and signature (a bad one refuses the
//! whole batch), the newest `keep_frames` per run kept, a pixel run's own image served as
//! PNG, labels per person in the last hour, and the states two people labeled differently.

use crate::common::*;
use apprentice::domain::frame::{encode_png, MAX_FRAME_BYTES};
use apprentice::proto as pb;
use serde_json::{json, Value};
use tonic::Code;

const DIM: u32 = 3;

fn human_spec(keep_frames: Option<u32>) -> pb::RunSpec {
    let mut spec = continuous_spec(DIM, 1000, 1);
    spec.name = "frames".into();
    spec.beta = Some(learner_acts());
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        keep_frames,
        ..Default::default()
    });
    spec
}

/// A 2 x 2 grey PNG whose pixels say which episode and step it shows.
fn png(episode: u64, t: u32) -> Vec<u8> {
    encode_png(2, 2, 1, &[episode as u8, t as u8, 0, 255]).expect("encodes")
}

/// Unlabeled steps `0..n` of `episode`, each with its frame.
fn framed(episode: u64, n: u32) -> Vec<pb::Step> {
    steps(episode, 0, n, DIM, 1)
        .into_iter()
        .map(|mut s| {
            s.expert_label = None;
            s.frame = Some(pb::Frame {
                data: png(episode, s.t),
                media_type: "image/png".into(),
            });
            s
        })
        .collect()
}

async fn get(base: &str, path: &str) -> reqwest::Response {
    http()
        .get(format!("{base}{path}"))
        .send()
        .await
        .expect("request")
}

async fn lease(base: &str, run: &str, labeler: &str, max: u32) -> Value {
    let response = http()
        .post(format!("{base}/v1/runs/{run}/queue/lease"))
        .json(&json!({"labeler": labeler, "max": max}))
        .send()
        .await
        .expect("lease");
    assert_eq!(response.status(), 200);
    response.json().await.expect("json")
}

#[tokio::test]
async fn frames_are_served_with_their_episode_and_bad_ones_refuse_the_batch() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(None)).await;
    let session = open_session(&app, &run.id).await;

    // A frame that is not what it says, and one past the limit: the batch is refused whole.
    let mut wrong = framed(1, 3);
    wrong[2].frame = Some(pb::Frame {
        data: b"GIF89a....".to_vec(),
        media_type: "image/png".into(),
    });
    let status = stream(&app, vec![batch(&session.session_id, 1, wrong)]).await[0]
        .clone()
        .expect_err("refused");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status
            .message()
            .starts_with("steps[2].frame.data: does not start with the image/png signature"),
        "{status:?}"
    );
    let mut big = framed(1, 1);
    let mut data = png(1, 0);
    data.resize(MAX_FRAME_BYTES + 1, 0);
    big[0].frame = Some(pb::Frame {
        data,
        media_type: String::new(),
    });
    let status = stream(&app, vec![batch(&session.session_id, 1, big)]).await[0]
        .clone()
        .expect_err("refused");
    assert!(
        status
            .message()
            .starts_with("steps[0].frame.data: has 1048577 bytes, more than the limit of 1048576"),
        "{status:?}"
    );
    let stats: Value = get(&base, &format!("/v1/runs/{}/queue/stats", run.id))
        .await
        .json()
        .await
        .expect("json");
    assert_eq!(stats["pending"], 0, "nothing of a refused batch is stored");

    // Two episodes, interleaved in one session's batches.
    let (one, two) = (framed(1, 6), framed(2, 3));
    let acks = stream(
        &app,
        vec![
            batch(&session.session_id, 1, one[..3].to_vec()),
            batch(&session.session_id, 2, one[3..].to_vec()),
            batch(&session.session_id, 3, two),
        ],
    )
    .await;
    assert!(acks.iter().all(|a| a.is_ok()), "{acks:?}");

    let leased = lease(&base, &run.id, "ann", 9).await;
    let requests = leased["requests"].as_array().expect("requests");
    assert_eq!(requests.len(), 9);
    let ts = |r: &Value| -> Vec<u64> {
        r["frames"]
            .as_array()
            .expect("frames")
            .iter()
            .map(|f| f["t"].as_u64().expect("t"))
            .collect()
    };
    // Episode 1, t = 5: the four frames before it and its own; episode 2, t = 1: its own
    // episode only.
    assert_eq!(ts(&requests[5]), [1, 2, 3, 4, 5]);
    assert_eq!(ts(&requests[7]), [0, 1]);
    for request in requests {
        let id = request["request_id"].as_i64().expect("id");
        let response = get(&base, &format!("/v1/runs/{}/frames/{id}", run.id)).await;
        assert_eq!(response.status(), 200);
        assert_eq!(response.headers()["content-type"], "image/png");
        let body = response.bytes().await.expect("bytes");
        let episode = request["episode"].as_u64().expect("episode");
        let t = request["t"].as_u64().expect("t") as u32;
        assert_eq!(
            body.as_ref(),
            png(episode, t),
            "the frame sent with the step"
        );
    }
    let id = requests[5]["request_id"].as_i64().expect("id");
    let context: Value = get(
        &base,
        &format!("/v1/runs/{}/frames/{id}/context?before=2", run.id),
    )
    .await
    .json()
    .await
    .expect("json");
    assert_eq!(context["episode"], 1);
    assert_eq!(
        context["frames"]
            .as_array()
            .expect("frames")
            .iter()
            .map(|f| f["t"].as_u64().expect("t"))
            .collect::<Vec<_>>(),
        [3, 4, 5]
    );
    let response = get(
        &base,
        &format!("/v1/runs/{}/frames/{id}/context?before=99", run.id),
    )
    .await;
    assert_eq!(response.status(), 400);
    let body: Value = response.json().await.expect("json");
    assert_eq!(body["field"], "before", "{body}");
    let response = get(&base, &format!("/v1/runs/{}/frames/abc", run.id)).await;
    assert_eq!(response.status(), 400);
    let response = get(&base, &format!("/v1/runs/{}/frames/999999", run.id)).await;
    assert_eq!(response.status(), 404);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_run_keeps_its_newest_frames_and_refuses_frames_its_workers_label() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(Some(4))).await;
    let session = open_session(&app, &run.id).await;
    let all = framed(1, 10);
    let acks = stream(
        &app,
        vec![
            batch(&session.session_id, 1, all[..5].to_vec()),
            batch(&session.session_id, 2, all[5..].to_vec()),
        ],
    )
    .await;
    assert!(acks.iter().all(|a| a.is_ok()), "{acks:?}");
    let handle = app.server.service.runs.run(&run.id).expect("run");
    assert_eq!(
        app.server
            .service
            .labeling
            .frame_count(&handle)
            .await
            .expect("count"),
        4
    );
    let leased = lease(&base, &run.id, "ann", 10).await;
    let requests = leased["requests"].as_array().expect("requests");
    let status = |k: usize| {
        let id = requests[k]["request_id"].as_i64().expect("id");
        let run = run.id.clone();
        let base = base.clone();
        async move {
            get(&base, &format!("/v1/runs/{run}/frames/{id}"))
                .await
                .status()
        }
    };
    assert_eq!(status(5).await, 404, "older than the newest 4");
    assert_eq!(status(6).await, 200);
    assert_eq!(status(9).await, 200);

    let mut labeled = continuous_spec(DIM, 100, 1);
    labeled.name = "worker-labels".into();
    let worker_run = create_run(&app, labeled).await;
    let session = open_session(&app, &worker_run.id).await;
    let mut step = steps(1, 0, 1, DIM, 1);
    step[0].frame = Some(pb::Frame {
        data: png(1, 0),
        media_type: String::new(),
    });
    let status = stream(&app, vec![batch(&session.session_id, 1, step)]).await[0]
        .clone()
        .expect_err("refused");
    assert!(
        status.message().starts_with("steps[0].frame:"),
        "{status:?}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_pixel_run_serves_its_image_observations_as_frames() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    // Two stacked 2 x 2 RGB frames: 24 bytes.
    let mut spec = discrete_spec(24, 2);
    spec.name = "pixels-people".into();
    spec.beta = Some(learner_acts());
    spec.learner = Some(pb::Learner {
        kind: Some(pb::learner::Kind::Cnn(pb::NeuralLearner {
            image_height: 2,
            image_width: 2,
            image_channels: 3,
            frame_stack: 2,
            conv: vec![pb::ConvLayer {
                filters: 2,
                kernel: 1,
                stride: 1,
            }],
            dense: vec![4],
            ..Default::default()
        })),
    });
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        ..Default::default()
    });
    let run = create_run(&app, spec).await;
    let session = open_session(&app, &run.id).await;
    let pixel_steps: Vec<pb::Step> = (0..3u8)
        .map(|t| pb::Step {
            episode: 1,
            t: u32::from(t),
            observation_bytes: (0..24u8)
                .map(|b| b.wrapping_mul(10).wrapping_add(t))
                .collect(),
            executed_action: Some(pb::Action {
                index: 0,
                ..Default::default()
            }),
            policy_version: 1,
            ..Default::default()
        })
        .collect();
    let acks = stream(&app, vec![batch(&session.session_id, 1, pixel_steps)]).await;
    assert!(acks[0].is_ok(), "{acks:?}");
    let leased = lease(&base, &run.id, "ann", 3).await;
    let last = &leased["requests"][2];
    assert_eq!(last["frames"].as_array().map(Vec::len), Some(3));
    let id = last["request_id"].as_i64().expect("id");
    let response = get(&base, &format!("/v1/runs/{}/frames/{id}", run.id)).await;
    assert_eq!(response.headers()["content-type"], "image/png");
    let png = response.bytes().await.expect("bytes");
    let newest: Vec<u8> = (12..24u8)
        .map(|b| b.wrapping_mul(10).wrapping_add(2))
        .collect();
    assert_eq!(
        png.as_ref(),
        encode_png(2, 2, 3, &newest).expect("encodes"),
        "the newest image of the stack"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn labels_per_hour_and_disagreements_between_people() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, human_spec(None)).await;
    let session = open_session(&app, &run.id).await;
    assert!(stream(&app, vec![batch(&session.session_id, 1, framed(1, 3))]).await[0].is_ok());
    let leased = lease(&base, &run.id, "ann", 3).await;
    let ids: Vec<i64> = leased["requests"]
        .as_array()
        .expect("requests")
        .iter()
        .map(|r| r["request_id"].as_i64().expect("id"))
        .collect();
    let labels: Vec<Value> = ids
        .iter()
        .map(|id| json!({"request_id": id, "action": {"continuous": [0.5, 0.5]}}))
        .collect();
    let response = http()
        .post(format!("{base}/v1/runs/{}/labels", run.id))
        .json(&json!({"labeler": "ann", "lease_id": leased["lease_id"], "labels": labels}))
        .send()
        .await
        .expect("submit");
    assert_eq!(response.status(), 200);
    // Bob, an admin, overrides Ann's label of the first state.
    let response = http()
        .post(format!("{base}/v1/runs/{}/labels", run.id))
        .json(&json!({"labeler": "bob", "labels": [
            {"request_id": ids[0], "action": {"continuous": [-0.5, 0.5]}, "override": true}]}))
        .send()
        .await
        .expect("override");
    assert_eq!(response.status(), 200);
    let stats: Value = get(&base, &format!("/v1/runs/{}/queue/stats", run.id))
        .await
        .json()
        .await
        .expect("json");
    assert_eq!(
        stats["labels_last_hour_by_labeler"],
        json!([["ann", 3], ["bob", 1]])
    );
    let seen: Value = get(&base, &format!("/v1/runs/{}/labels/disagreements", run.id))
        .await
        .json()
        .await
        .expect("json");
    let seen = seen.as_array().expect("a list");
    assert_eq!(seen.len(), 1, "{seen:?}");
    assert_eq!(seen[0]["request_id"], ids[0]);
    assert_eq!(seen[0]["between_people"], true);
    let who: Vec<&str> = seen[0]["labels"]
        .as_array()
        .expect("labels")
        .iter()
        .map(|l| l["labeler"].as_str().expect("labeler"))
        .collect();
    assert_eq!(who, ["ann", "bob"]);
    assert_eq!(
        seen[0]["labels"][1]["action"],
        json!({"continuous": [-0.5, 0.5]})
    );
    let labeler = http_as(LABELER_TOKEN)
        .get(format!("{base}/v1/runs/{}/labels/disagreements", run.id))
        .send()
        .await
        .expect("request");
    assert_eq!(labeler.status(), 403, "an admin's view");
    app.server.shutdown().await.expect("clean shutdown");
}
