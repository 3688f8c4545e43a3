//! The JSON metrics of a run for dashboards that poll, with a `since` cursor.

use crate::common::*;

#[tokio::test]
async fn run_metrics_return_new_iterations_after_the_cursor_and_the_live_state() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(3, 100, 2)).await;
    let session = open_session(&app, &run.id).await;
    let acks = stream(
        &app,
        vec![batch(&session.session_id, 1, steps(1, 0, 100, 3, 1))],
    )
    .await;
    assert!(acks[0].is_ok());
    wait_for_version(&app, &run.id, 1).await;

    let url = |since: u32| {
        format!(
            "{}/v1/runs/{}/metrics?since={since}",
            app.server.http_url(),
            run.id
        )
    };
    let first: serde_json::Value = http()
        .get(url(0))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    let iterations = first["iterations"].as_array().expect("iterations");
    assert_eq!(iterations.len(), 1);
    assert_eq!(iterations[0]["iteration"], 1);
    assert_eq!(iterations[0]["dataset_size"], 100);
    assert_eq!(iterations[0]["policy_version"], 2);
    assert_eq!(first["cursor"], 1);
    assert_eq!(first["live"]["steps"], 100);
    assert!(first["live"]["ingest_steps_per_second"].as_f64() > Some(0.0));
    assert_eq!(first["live"]["queue"]["pending"], 0);

    // Polling from the cursor returns nothing new until the next fit.
    let again: serde_json::Value = http()
        .get(url(1))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    assert_eq!(again["iterations"].as_array().map(Vec::len), Some(0));
    assert_eq!(again["cursor"], 1);

    // Reading needs a token, and a bad cursor names the field.
    let anonymous = reqwest::Client::new()
        .get(url(0))
        .send()
        .await
        .expect("get");
    assert_eq!(anonymous.status(), 401);
    let bad = http()
        .get(format!(
            "{}/v1/runs/{}/metrics?since=soon",
            app.server.http_url(),
            run.id
        ))
        .send()
        .await
        .expect("get");
    assert_eq!(bad.status(), 400);
    let body: serde_json::Value = bad.json().await.expect("json");
    assert_eq!(body["field"], "since");
    app.server.shutdown().await.expect("clean shutdown");
}
