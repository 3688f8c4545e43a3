//! A panic never stalls a run, nor the server: panics injected through the server's fault
//! hook (`ServeOptions::faults`) into a fit, an evaluation, an HTTP handler and a gRPC handler.
//! A panicking fit is recorded (GetRun, the HTTP API, the metrics) and retried until the fault
//! stops; K panics in a row fail the run with the reason, which survives a restart; a panicking
//! handler answers its own call with 500 or INTERNAL and the server goes on serving.

use std::path::Path;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use apprentice::clock::SystemClock;
use apprentice::proto as pb;
use apprentice::service::faults::{FaultPoint, Faults, Work};

use crate::common::*;

/// How long a test waits for what it polls for before it fails.
const DEADLINE: Duration = Duration::from_secs(60);

/// A server whose fault hook is `faults`, failing runs after `max_fit_panics` panics in a row.
async fn spawn_with_faults(dir: &Path, max_fit_panics: u32, faults: Faults) -> TestApp {
    let options = apprentice::server::ServeOptions {
        max_fit_panics,
        faults,
        ..test_options(dir)
    };
    spawn_app_with(options, Arc::new(SystemClock)).await
}

/// A hook that panics at the first `times` points of `work`, counting every such point.
fn panic_in(work: Work, times: u32) -> (Faults, Arc<AtomicU32>) {
    let seen = Arc::new(AtomicU32::new(0));
    let counter = seen.clone();
    let faults = Faults::new(move |point| {
        if let FaultPoint::Work { work: at, .. } = point {
            if at == work && counter.fetch_add(1, Ordering::SeqCst) < times {
                panic!("injected fault in the {}", work.as_str());
            }
        }
    });
    (faults, seen)
}

/// Polls GetRun until `until` holds, failing the test past [`DEADLINE`].
async fn poll_run(
    app: &TestApp,
    run_id: &str,
    what: &str,
    until: impl Fn(&pb::Run) -> bool,
) -> pb::Run {
    let started = Instant::now();
    loop {
        let run = get_run(app, run_id).await;
        if until(&run) {
            return run;
        }
        assert!(
            started.elapsed() < DEADLINE,
            "{what} within {DEADLINE:?}; the run is {run:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Streams one iteration's quota of `n` labeled steps of dimension `dim` to `run_id`.
async fn fill_quota(app: &TestApp, run_id: &str, n: u32, dim: u32) {
    let session = open_session(app, run_id).await;
    let acks = stream(
        app,
        vec![batch(&session.session_id, 1, steps(1, 0, n, dim, 1))],
    )
    .await;
    assert!(acks[0].is_ok(), "{acks:?}");
}

async fn http_json(url: String) -> serde_json::Value {
    http()
        .get(url)
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json")
}

#[tokio::test]
async fn a_panicking_fit_is_recorded_and_retried_with_backoff_until_the_run_recovers() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (faults, fits) = panic_in(Work::Fit, 2);
    let app = spawn_with_faults(dir.path(), 5, faults).await;
    let run = create_run(&app, continuous_spec(3, 100, 2)).await;
    fill_quota(&app, &run.id, 100, 3).await;

    // The first attempt panics: GetRun shows it, with the retry it waits for.
    let failing = poll_run(&app, &run.id, "the first failure", |r| {
        r.failures.as_ref().is_some_and(|f| f.total >= 1)
    })
    .await;
    assert_ne!(failing.status, pb::RunStatus::Failed as i32);
    let failures = failing.failures.expect("failures");
    assert_eq!(
        (failures.total, failures.in_a_row, failures.panics_in_a_row),
        (1, 1, 1),
        "polled within the first backoff"
    );
    let last = failures.last.expect("the failure");
    let first_at = last.at_ms;
    assert_eq!(last.cause, pb::FailureCause::Panic as i32);
    assert_eq!(last.iteration, 1);
    assert_eq!(last.message, "the fit panicked: injected fault in the fit");
    assert_eq!(
        last.retry_at_ms,
        last.at_ms + 1000,
        "the first backoff is a second"
    );

    // The third attempt is not faulted; it publishes version 2 and the streak is over.
    let update = wait_for_version(&app, &run.id, 1).await;
    assert_eq!(update.version, 2);
    let recovered = get_run(&app, &run.id).await;
    assert_eq!(recovered.status, pb::RunStatus::Collecting as i32);
    // Two panicked attempts, then the fit, whose pieces (one per page of D and the solve)
    // each pass the fault point.
    assert!(fits.load(Ordering::SeqCst) >= 3, "two panics, then the fit");
    let failures = recovered.failures.expect("failures");
    assert_eq!(
        (failures.total, failures.in_a_row, failures.panics_in_a_row),
        (2, 0, 0)
    );
    let last = failures.last.expect("the newest failure stays on record");
    assert_eq!(last.retry_at_ms, 0, "no retry is pending");
    // The second attempt came after the first backoff.
    assert!(
        last.at_ms >= first_at + 1000,
        "{last:?}, first at {first_at}"
    );

    // The HTTP API, the run's metrics and Prometheus say the same.
    let base = app.server.http_url();
    let json = http_json(format!("{base}/v1/runs/{}", run.id)).await;
    assert_eq!(json["failures"]["total"], 2);
    assert_eq!(json["failures"]["last"]["cause"], "panic");
    assert_eq!(json["failed_reason"], serde_json::Value::Null);
    let metrics = http_json(format!("{base}/v1/runs/{}/metrics", run.id)).await;
    assert_eq!(
        metrics["failures"]["last"]["message"],
        "the fit panicked: injected fault in the fit"
    );
    let text = http()
        .get(format!("{base}/metrics"))
        .send()
        .await
        .expect("get");
    let text = text.text().await.expect("text");
    let series = format!(
        "apprentice_fit_failures_total{{run=\"{}\",cause=\"panic\"}} 2",
        run.id
    );
    assert!(text.contains(&series), "{text}");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_run_whose_evaluation_keeps_panicking_is_failed_with_the_reason_for_good() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (faults, _) = panic_in(Work::Evaluation, u32::MAX);
    let app = spawn_with_faults(dir.path(), 2, faults).await;
    let mut spec = continuous_spec(10, 100, 2);
    spec.environment = Some(pb::Environment {
        name: "track".into(),
        seed: 1,
        horizon: 50,
        image: 0,
    });
    spec.evaluation_episodes = Some(1);
    let run = create_run(&app, spec).await;
    fill_quota(&app, &run.id, 100, 10).await;

    let failed = poll_run(&app, &run.id, "the run failed", |r| {
        r.status == pb::RunStatus::Failed as i32
    })
    .await;
    assert!(
        failed.failed_reason.starts_with("2 panics in a row (the limit is 2); the last, in iteration 1: the evaluation panicked: injected fault in the evaluation"),
        "{}",
        failed.failed_reason
    );
    let failures = failed.failures.expect("failures");
    assert_eq!((failures.total, failures.panics_in_a_row), (2, 2));
    assert_eq!(
        failures.last.expect("the failure").retry_at_ms,
        0,
        "no retry after the last"
    );
    assert_eq!(failed.policy_version, 1, "nothing was published");
    assert_eq!(
        app.server
            .service
            .core
            .metrics
            .value("apprentice_run_failed", &[("run", &run.id)]),
        1.0
    );

    // A worker waiting for the next version is told, not left waiting.
    let mut watch = app
        .policies()
        .watch_policy(pb::WatchPolicyRequest {
            run_id: run.id.clone(),
            after_version: 1,
            include_weights: false,
        })
        .await
        .expect("watch starts")
        .into_inner();
    let ended = tokio::time::timeout(DEADLINE, watch.message())
        .await
        .expect("the watch ends")
        .expect_err("with a status");
    assert_eq!(ended.code(), tonic::Code::FailedPrecondition);
    assert!(
        ended.message().contains("2 panics in a row"),
        "{}",
        ended.message()
    );

    // A restart (without the fault) leaves it failed, with its reason, and tries nothing.
    app.server.shutdown().await.expect("clean shutdown");
    let app = spawn_app_in(dir.path(), 4096).await;
    let reloaded = get_run(&app, &run.id).await;
    assert_eq!(reloaded.status, pb::RunStatus::Failed as i32);
    assert_eq!(reloaded.failed_reason, failed.failed_reason);
    let json = http_json(format!("{}/v1/runs/{}", app.server.http_url(), run.id)).await;
    assert_eq!(json["status"], "failed");
    assert_eq!(json["failed_reason"], failed.failed_reason.as_str());
    app.server.shutdown().await.expect("clean shutdown");
}

/// A hook that panics once at each request whose path ends with `suffix`, the first time.
fn panic_at_request(suffix: &'static str) -> (Faults, Arc<AtomicU32>) {
    let seen = Arc::new(AtomicU32::new(0));
    let counter = seen.clone();
    let faults = Faults::new(move |point| {
        if let FaultPoint::Request { path } = point {
            if path.ends_with(suffix) && counter.fetch_add(1, Ordering::SeqCst) == 0 {
                panic!("injected fault in {path}");
            }
        }
    });
    (faults, seen)
}

#[tokio::test]
async fn a_panicking_http_handler_answers_500_and_the_server_keeps_serving() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (faults, seen) = panic_at_request("/v1/runs");
    let app = spawn_with_faults(dir.path(), 5, faults).await;
    let base = app.server.http_url();
    // One client, so the requests after the panic go over the same kept-alive connection.
    let client = http();
    let response = client
        .get(format!("{base}/v1/runs"))
        .send()
        .await
        .expect("an answer");
    assert_eq!(
        response.status(),
        reqwest::StatusCode::INTERNAL_SERVER_ERROR
    );
    let body: serde_json::Value = response.json().await.expect("a JSON error");
    assert_eq!(body["error"], "internal error; see the server log");
    assert_eq!(body["field"], serde_json::Value::Null);

    let again = client
        .get(format!("{base}/v1/runs"))
        .send()
        .await
        .expect("an answer");
    assert_eq!(again.status(), reqwest::StatusCode::OK);
    assert_eq!(seen.load(Ordering::SeqCst), 2);
    let health = client
        .get(format!("{base}/healthz"))
        .send()
        .await
        .expect("an answer");
    assert_eq!(health.status(), reqwest::StatusCode::OK);
    // gRPC, on its own listener, never noticed.
    assert!(app
        .runs()
        .list_runs(pb::ListRunsRequest::default())
        .await
        .is_ok());
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_panicking_grpc_handler_answers_internal_and_the_server_keeps_serving() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (faults, _) = panic_at_request("/apprentice.v1.Runs/GetRun");
    let app = spawn_with_faults(dir.path(), 5, faults).await;
    let run = create_run(&app, continuous_spec(3, 100, 2)).await;
    let request = || pb::GetRunRequest {
        run_id: run.id.clone(),
    };
    let status = app
        .runs()
        .get_run(request())
        .await
        .expect_err("the handler panicked");
    assert_eq!(status.code(), tonic::Code::Internal, "{status:?}");
    assert_eq!(status.message(), "internal error; see the server log");

    // The same channel (one HTTP/2 connection) serves the next calls.
    let fetched = app
        .runs()
        .get_run(request())
        .await
        .expect("served")
        .into_inner();
    assert_eq!(fetched.id, run.id);
    let mut health = tonic_health::pb::health_client::HealthClient::new(app.channel.clone());
    let serving = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("health answers")
        .into_inner();
    assert_eq!(
        serving.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    app.server.shutdown().await.expect("clean shutdown");
}
