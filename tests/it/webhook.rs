//! The webhook expert against a real HTTP expert service started by the test: it labels the
//! queue, and while it is down nothing is lost — the queue grows, the metrics say so, and it
//! drains when the service returns.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::common::*;
use apprentice::proto as pb;
use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::post;
use axum::{Json, Router};
use serde_json::{json, Value};

const DIM: u32 = 3;

#[derive(Default)]
pub(crate) struct Expert {
    pub(crate) up: AtomicBool,
    pub(crate) calls: AtomicU64,
}

/// The expert service's routes: `POST /label` answers with the linear test expert while `up`,
/// 503 otherwise.
pub(crate) fn expert_routes(expert: Arc<Expert>) -> Router {
    async fn label(
        State(expert): State<Arc<Expert>>,
        Json(body): Json<Value>,
    ) -> Result<Json<Value>, StatusCode> {
        expert.calls.fetch_add(1, Ordering::SeqCst);
        if !expert.up.load(Ordering::SeqCst) {
            return Err(StatusCode::SERVICE_UNAVAILABLE);
        }
        let labels: Vec<Value> = body["requests"]
            .as_array()
            .ok_or(StatusCode::BAD_REQUEST)?
            .iter()
            .map(|r| {
                let observation: Vec<f32> = r["observation"]
                    .as_array()
                    .map(|o| o.iter().filter_map(Value::as_f64).map(|v| v as f32).collect())
                    .unwrap_or_default();
                json!({"request_id": r["request_id"], "action": {"continuous": linear_expert(&observation)}})
            })
            .collect();
        Ok(Json(json!({ "labels": labels })))
    }
    Router::new()
        .route("/label", post(label))
        .with_state(expert)
}

/// The expert service over plain HTTP; returns its URL.
async fn expert_service(expert: Arc<Expert>) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("address");
    tokio::spawn(async move { axum::serve(listener, expert_routes(expert)).await });
    format!("http://{addr}/label")
}

pub(crate) fn webhook_spec(url: &str, quota: u32) -> pb::RunSpec {
    let mut spec = continuous_spec(DIM, quota, 2);
    spec.name = "webhook-expert".into();
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Webhook as i32,
        order: pb::QueueOrder::OldestFirst as i32,
        fit_deadline_seconds: None,
        budget_per_iteration: None,
        webhook: Some(pb::Webhook {
            url: url.to_string(),
            batch: 16,
            timeout_ms: 2000,
        }),
        ..Default::default()
    });
    spec
}

pub(crate) fn unlabeled(n: u32) -> Vec<pb::Step> {
    steps(1, 0, n, DIM, 1)
        .into_iter()
        .map(|mut s| {
            s.expert_label = None;
            s
        })
        .collect()
}

pub(crate) async fn queue_stats(base: &str, run_id: &str) -> Value {
    http()
        .get(format!("{base}/v1/runs/{run_id}/queue/stats"))
        .send()
        .await
        .expect("stats")
        .json()
        .await
        .expect("json")
}

#[tokio::test]
async fn a_webhook_outage_loses_nothing_and_the_queue_drains_when_it_returns() {
    let expert = Arc::new(Expert::default());
    let url = expert_service(expert.clone()).await;
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let run = create_run(&app, webhook_spec(&url, 40)).await;

    let session = open_session(&app, &run.id).await;
    let replies = stream(&app, vec![batch(&session.session_id, 1, unlabeled(40))]).await;
    assert_eq!(replies[0].as_ref().expect("acked").committed_steps, 40);

    // The service is down: calls fail, the queue keeps every request, metrics count failures.
    // (The guard loop waits for an observable condition, not for an amount of time.)
    for _ in 0..600 {
        if expert.calls.load(Ordering::SeqCst) >= 3 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        expert.calls.load(Ordering::SeqCst) >= 3,
        "the server kept trying"
    );
    let stats = queue_stats(&base, &run.id).await;
    assert_eq!(stats["labeled"], 0);
    assert_eq!(
        stats["pending"].as_u64().unwrap_or(0) + stats["leased"].as_u64().unwrap_or(0),
        40,
        "every request is still queued: {stats}"
    );
    let metrics = http()
        .get(format!("{base}/metrics"))
        .send()
        .await
        .expect("metrics")
        .text()
        .await
        .expect("text");
    assert!(
        metrics.contains(&format!(
            "apprentice_webhook_calls_total{{run=\"{}\",outcome=\"failed\"}}",
            run.id
        )),
        "{metrics}"
    );
    assert_eq!(get_run(&app, &run.id).await.policy_version, 1);

    // The service returns: the queue drains and the iteration is fit on all 40 labels.
    expert.up.store(true, Ordering::SeqCst);
    let update = wait_for_version(&app, &run.id, 1).await;
    assert_eq!(update.version, 2);
    assert_eq!(
        update.policy.expect("weights").dataset_size,
        40,
        "nothing was lost"
    );
    let stats = queue_stats(&base, &run.id).await;
    assert_eq!(stats["labeled"], 40);
    assert_eq!(stats["labels_by_labeler"], json!([["webhook", 40]]));
    assert_acts_like(
        &app,
        &run.id,
        &[0.3f32, -0.1, 0.2],
        linear_expert,
        "fit on the service's labels",
    )
    .await;
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_webhook_run_needs_a_valid_url() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let status = app
        .runs()
        .create_run(pb::CreateRunRequest {
            spec: Some(webhook_spec("ftp://nowhere", 10)),
            if_absent: false,
        })
        .await
        .expect_err("not an http URL");
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(
        status.message().contains("spec.labeling.webhook.url"),
        "{}",
        status.message()
    );
    app.server.shutdown().await.expect("clean shutdown");
}
