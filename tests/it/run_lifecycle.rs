//! A run's lifecycle as an admin drives it through the real server: cancelled (its trainer,
//! its workers and its watchers stop, its data stays, a restart keeps it cancelled), archived
//! (hidden from the lists unless asked for), deleted with every row keyed by it in every
//! table; the last time a worker was seen; the same seen from another replica (PostgreSQL);
//! `apprentice runs list|cancel|delete|archive`; and bad input named by its field.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use crate::common::*;
use apprentice::proto as pb;
use apprentice::worker::{self, WorkerOptions, WorkerStats};
use serde_json::{json, Value};
use tokio_util::sync::CancellationToken;
use tonic::Code;

const DIM: u32 = 3;

async fn cancel(app: &TestApp, run_id: &str) -> Result<pb::Run, tonic::Status> {
    app.runs()
        .cancel_run(pb::CancelRunRequest {
            run_id: run_id.into(),
        })
        .await
        .map(tonic::Response::into_inner)
}

async fn delete(app: &TestApp, run_id: &str, force: bool) -> Result<u64, tonic::Status> {
    app.runs()
        .delete_run(pb::DeleteRunRequest {
            run_id: run_id.into(),
            force,
        })
        .await
        .map(|r| r.into_inner().steps)
}

async fn archive(app: &TestApp, run_id: &str, archived: bool) -> pb::Run {
    app.runs()
        .archive_run(pb::ArchiveRunRequest {
            run_id: run_id.into(),
            archived,
        })
        .await
        .expect("archive")
        .into_inner()
}

async fn listed(app: &TestApp, include_archived: bool) -> Vec<String> {
    app.runs()
        .list_runs(pb::ListRunsRequest { include_archived })
        .await
        .expect("list")
        .into_inner()
        .runs
        .into_iter()
        .map(|r| r.id)
        .collect()
}

/// `request` sent with the admin token; the status and the JSON body.
async fn send(request: reqwest::RequestBuilder) -> (u16, Value) {
    let response = request.send().await.expect("request");
    let status = response.status().as_u16();
    (status, response.json().await.unwrap_or(Value::Null))
}

/// Polls `what` every 50 ms until it holds, for at most 10 s.
async fn eventually<F, Fut>(what: &str, mut check: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    for _ in 0..200 {
        if check().await {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{what}: not within 10 s");
}

#[tokio::test]
async fn a_cancelled_run_stops_its_trainer_and_watchers_tells_its_workers_and_keeps_its_data() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 40, 5)).await;
    let session = open_session(&app, &run.id).await;
    let acks = stream(
        &app,
        vec![batch(&session.session_id, 1, steps(1, 0, 20, DIM, 1))],
    )
    .await;
    assert!(acks[0]
        .as_ref()
        .is_ok_and(|a| a.collecting && !a.run_cancelled));
    let mut watch = app
        .policies()
        .watch_policy(pb::WatchPolicyRequest {
            run_id: run.id.clone(),
            after_version: 1,
            include_weights: false,
        })
        .await
        .expect("watch")
        .into_inner();

    let cancelled = cancel(&app, &run.id).await.expect("cancel");
    assert_eq!(cancelled.status, pb::RunStatus::Cancelled as i32);
    let ended = tokio::time::timeout(Duration::from_secs(5), watch.message())
        .await
        .expect("the watch ends at once");
    assert!(matches!(ended, Ok(None)), "ends OK: {ended:?}");
    // A batch in flight is still stored, and its ack tells the worker to stop. It meets the
    // iteration's quota, but no version follows: the trainer stopped.
    let acks = stream(
        &app,
        vec![batch(&session.session_id, 2, steps(1, 20, 30, DIM, 1))],
    )
    .await;
    let ack = acks[0].as_ref().expect("committed");
    assert!(
        ack.run_cancelled && !ack.collecting && !ack.run_completed,
        "{ack:?}"
    );
    assert_eq!(ack.committed_steps, 30);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let now = get_run(&app, &run.id).await;
    assert_eq!(
        (now.policy_version, now.steps),
        (1, 50),
        "no fit; the data stays"
    );
    // Again: the same answer. Over HTTP, the status reads "cancelled".
    assert_eq!(
        cancel(&app, &run.id).await.expect("again").status,
        cancelled.status
    );
    let base = app.server.http_url();
    let (code, body) = send(http().post(format!("{base}/v1/runs/{}/cancel", run.id))).await;
    assert_eq!(
        (code, body["status"].as_str()),
        (200, Some("cancelled")),
        "{body}"
    );

    // A restart leaves it cancelled, with its trainer stopped.
    app.server.shutdown().await.expect("clean shutdown");
    let app = spawn_app_in(dir.path(), 4096).await;
    let again = get_run(&app, &run.id).await;
    assert_eq!(
        (again.status, again.steps),
        (pb::RunStatus::Cancelled as i32, 50)
    );

    // A completed run cannot be cancelled.
    let done = create_run(&app, continuous_spec(DIM, 10, 1)).await;
    let session = open_session(&app, &done.id).await;
    stream(
        &app,
        vec![batch(&session.session_id, 1, steps(1, 0, 10, DIM, 1))],
    )
    .await;
    wait_for_version(&app, &done.id, 1).await;
    let status = cancel(&app, &done.id).await.expect_err("completed");
    assert_eq!(status.code(), Code::FailedPrecondition);
    assert!(
        status.message().contains("completed"),
        "{}",
        status.message()
    );
    let base = app.server.http_url();
    let (code, body) = send(http().post(format!("{base}/v1/runs/{}/cancel", done.id))).await;
    assert_eq!(code, 412, "{body}");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn built_in_workers_return_when_their_run_is_cancelled() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(
        &app,
        crate::lifecycle::track_spec(pb::Algorithm::Dagger, 50),
    )
    .await;
    let options = WorkerOptions {
        server: app.server.grpc_url(),
        run_id: run.id.clone(),
        env: None,
        workers: 2,
        batch_steps: 20,
        name: "cancelled".into(),
        token: Some(WORKER_TOKEN.into()),
        tls: Default::default(),
    };
    let stats = Arc::new(WorkerStats::default());
    let workers = tokio::spawn(worker::run_workers(
        options,
        CancellationToken::new(),
        stats.clone(),
    ));
    wait_for_version(&app, &run.id, 1).await;
    cancel(&app, &run.id).await.expect("cancel");
    tokio::time::timeout(Duration::from_secs(30), workers)
        .await
        .expect("the workers return once the run is cancelled")
        .expect("joined")
        .expect("they return cleanly");
    let after = get_run(&app, &run.id).await;
    assert_eq!(after.status, pb::RunStatus::Cancelled as i32);
    assert!(after.policy_version < 51, "{after:?}");
    app.server.shutdown().await.expect("clean shutdown");
}

/// The rows of every table of the server's SQLite file.
async fn table_counts(app: &TestApp) -> BTreeMap<String, i64> {
    let TestDb::Sqlite(db) = app.database().await else {
        unreachable!("the caller checked for SQLite")
    };
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' AND name <> '_sqlx_migrations'",
    )
    .fetch_all(&db)
    .await
    .expect("tables");
    let mut counts = BTreeMap::new();
    for table in tables {
        let n: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM \"{table}\""))
            .fetch_one(&db)
            .await
            .expect("count");
        counts.insert(table, n);
    }
    counts
}

/// A human run with framed, unlabeled steps, a lease and a label: rows in the queue's tables.
async fn labeled_by_people(app: &TestApp) -> pb::Run {
    let mut spec = crate::labeling::human_spec(1000, 1);
    spec.name = "to-delete-human".into();
    // An episode quota, so that the episode under way has its `open_episodes` row.
    spec.quota = Some(pb::Quota {
        episodes: 5,
        steps: 0,
    });
    let run = create_run(app, spec).await;
    let session = open_session(app, &run.id).await;
    let framed: Vec<pb::Step> = crate::labeling::unlabeled(1, 0, 4)
        .into_iter()
        .map(|mut s| {
            s.frame = Some(pb::Frame {
                data: apprentice::domain::frame::encode_png(2, 2, 1, &[1, 2, 3, 4]).expect("png"),
                media_type: "image/png".into(),
            });
            s
        })
        .collect();
    assert!(stream(app, vec![batch(&session.session_id, 1, framed)]).await[0].is_ok());
    let base = app.server.http_url();
    let lease = crate::labeling::lease(&base, &run.id, "ann", 2, 60).await;
    let ids = crate::labeling::request_ids(&lease);
    let (code, body) = send(
        http()
            .post(format!("{base}/v1/runs/{}/labels", run.id))
            .json(&json!({
                "labeler": "ann", "lease_id": lease["lease_id"],
                "labels": [{"request_id": ids[0], "action": {"continuous": [0.1, 0.2]}}],
            })),
    )
    .await;
    assert_eq!(code, 200, "{body}");
    run
}

/// A completed run with a reported evaluation and an uploaded dataset.
async fn completed_with_everything(app: &TestApp) -> pb::Run {
    let mut spec = continuous_spec(DIM, 10, 1);
    spec.name = "to-delete-completed".into();
    spec.evaluation_episodes = Some(1);
    let run = create_run(app, spec).await;
    let session = open_session(app, &run.id).await;
    stream(
        app,
        vec![batch(&session.session_id, 1, steps(1, 0, 10, DIM, 1))],
    )
    .await;
    wait_for_version(app, &run.id, 1).await;
    app.rollouts()
        .report_evaluation(pb::ReportEvaluationRequest {
            session_id: session.session_id.clone(),
            policy_version: 2,
            episodes: vec![pb::EvaluationEpisode {
                seed: 1,
                total_return: 3.0,
                steps: 5,
                metrics: Default::default(),
            }],
        })
        .await
        .expect("reported");
    let (code, body) = send(
        http()
            .post(format!("{}/v1/runs/{}/datasets", app.server.http_url(), run.id))
            .json(&json!({"name": "demos", "kind": "expert", "transitions": [
                {"episode": 0, "t": 0, "observation": [0.1, 0.2, 0.3], "action": {"continuous": [0.0, 0.5]}},
            ]})),
    )
    .await;
    assert_eq!(code, 201, "{body}");
    run
}

#[tokio::test]
async fn a_deleted_run_leaves_no_row_in_any_table_and_others_keep_theirs() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let sqlite = test_postgres().is_none();
    // A run that stays, with rows of its own in the same tables.
    let kept = completed_with_everything(&app).await;
    let before = if sqlite {
        table_counts(&app).await
    } else {
        BTreeMap::new()
    };

    let done = completed_with_everything(&app).await;
    let human = labeled_by_people(&app).await;
    if sqlite {
        let grown = table_counts(&app).await;
        let empty: Vec<&String> = grown
            .iter()
            .filter(|(_, n)| **n == 0)
            .map(|(t, _)| t)
            .collect();
        // Every table gets rows from these runs but the trainer leases and the replicas'
        // heartbeats (PostgreSQL's), feature maps (random Fourier features), reward
        // versions (inverse RL) and live takeovers (a live run's people).
        assert_eq!(
            empty,
            [
                "discriminators",
                "feature_maps",
                "live_totals",
                "replicas",
                "takeovers"
            ],
            "{grown:?}"
        );
    }
    // A running run is refused without force, and nothing of it goes.
    let status = delete(&app, &human.id, false).await.expect_err("running");
    assert_eq!(status.code(), Code::FailedPrecondition);
    assert!(status.message().contains("force"), "{}", status.message());
    assert_eq!(get_run(&app, &human.id).await.steps, 4);

    assert_eq!(delete(&app, &done.id, false).await.expect("finished"), 10);
    let base = app.server.http_url();
    let (code, body) = send(http().delete(format!("{base}/v1/runs/{}?force=true", human.id))).await;
    assert_eq!((code, body["steps"].as_u64()), (200, Some(4)), "{body}");
    for id in [&done.id, &human.id] {
        let status = app
            .runs()
            .get_run(pb::GetRunRequest { run_id: id.clone() })
            .await
            .expect_err("gone");
        assert_eq!(status.code(), Code::NotFound);
        let (code, _) = send(http().get(format!("{base}/v1/runs/{id}"))).await;
        assert_eq!(code, 404);
    }
    assert_eq!(listed(&app, true).await, vec![kept.id.clone()]);
    if sqlite {
        assert_eq!(
            table_counts(&app).await,
            before,
            "only the kept run's rows are left"
        );
    }
    // Deleted twice: not found.
    assert_eq!(
        delete(&app, &done.id, false)
            .await
            .expect_err("again")
            .code(),
        Code::NotFound
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn archived_runs_are_hidden_from_the_lists_unless_asked_for_and_bad_input_is_named() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let a = create_run(&app, continuous_spec(DIM, 10, 1)).await;
    let b = create_run(&app, continuous_spec(DIM, 10, 1)).await;
    assert!(archive(&app, &a.id, true).await.archived);
    assert_eq!(listed(&app, false).await, vec![b.id.clone()]);
    assert_eq!(listed(&app, true).await, [a.id.clone(), b.id.clone()]);
    let base = app.server.http_url();
    let ids = |body: &Value| -> Vec<String> {
        body.as_array()
            .expect("a list")
            .iter()
            .map(|r| r["id"].as_str().expect("id").to_string())
            .collect()
    };
    let (_, body) = send(http().get(format!("{base}/v1/runs"))).await;
    assert_eq!(ids(&body), vec![b.id.clone()]);
    let (_, body) = send(http().get(format!("{base}/v1/runs?include_archived=true"))).await;
    assert_eq!(ids(&body), [a.id.clone(), b.id.clone()]);
    assert_eq!(body[0]["archived"], true);
    let (code, body) = send(
        http()
            .post(format!("{base}/v1/runs/{}/archive", a.id))
            .json(&json!({"archived": false})),
    )
    .await;
    assert_eq!(
        (code, body["archived"].as_bool()),
        (200, Some(false)),
        "{body}"
    );
    assert_eq!(listed(&app, false).await.len(), 2);
    // A restart keeps the flag.
    archive(&app, &b.id, true).await;
    app.server.shutdown().await.expect("clean shutdown");
    let app = spawn_app_in(dir.path(), 4096).await;
    assert_eq!(listed(&app, false).await, vec![a.id.clone()]);

    // Bad input, named by its field.
    let base = app.server.http_url();
    let archive_url = format!("{base}/v1/runs/{}/archive", a.id);
    let (code, body) = send(http().post(&archive_url).json(&json!({"archivd": true}))).await;
    assert_eq!(code, 400, "{body}");
    assert!(
        body["error"]
            .as_str()
            .is_some_and(|e| e.contains("archivd") && e.contains("archived")),
        "{body}"
    );
    let (code, body) = send(http().post(&archive_url).json(&json!({}))).await;
    assert_eq!(
        (code, body["field"].as_str()),
        (400, Some("archived")),
        "{body}"
    );
    let (code, body) = send(http().post(&archive_url).json(&json!({"archived": "yes"}))).await;
    assert_eq!(
        (code, body["field"].as_str()),
        (400, Some("archived")),
        "{body}"
    );
    let (code, body) = send(http().get(format!("{base}/v1/runs?include_archive=true"))).await;
    assert_eq!(code, 400, "{body}");
    assert!(
        body["error"]
            .as_str()
            .is_some_and(|e| e.contains("include_archived")),
        "{body}"
    );
    let (code, body) = send(http().delete(format!("{base}/v1/runs/{}?force=maybe", a.id))).await;
    assert_eq!(
        (code, body["field"].as_str()),
        (400, Some("force")),
        "{body}"
    );
    for (method, path) in [
        (reqwest::Method::POST, "/v1/runs/run-nope/cancel"),
        (reqwest::Method::DELETE, "/v1/runs/run-nope"),
    ] {
        let (code, body) = send(http().request(method, format!("{base}{path}"))).await;
        assert_eq!(
            (code, body["field"].as_str()),
            (404, Some("run_id")),
            "{path}: {body}"
        );
    }
    let status = cancel(&app, "run-nope").await.expect_err("unknown");
    assert_eq!(status.code(), Code::NotFound);
    assert!(
        status.message().starts_with("run_id: "),
        "{}",
        status.message()
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn the_last_worker_seen_moves_with_sessions_and_batches_and_survives_a_restart() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 100, 1)).await;
    assert_eq!(run.last_worker_seen_ms, 0, "no worker yet");
    let session = open_session(&app, &run.id).await;
    let opened = get_run(&app, &run.id).await.last_worker_seen_ms;
    assert!(opened > 0);
    tokio::time::sleep(Duration::from_millis(20)).await;
    stream(
        &app,
        vec![batch(&session.session_id, 1, steps(1, 0, 5, DIM, 1))],
    )
    .await;
    let committed = get_run(&app, &run.id).await.last_worker_seen_ms;
    assert!(committed > opened, "{committed} after {opened}");
    let (_, body) = send(http().get(format!("{}/v1/runs/{}", app.server.http_url(), run.id))).await;
    assert_eq!(body["last_worker_seen_ms"].as_i64(), Some(committed));
    let (_, metrics) = send(http().get(format!(
        "{}/v1/runs/{}/metrics",
        app.server.http_url(),
        run.id
    )))
    .await;
    assert_eq!(metrics["last_worker_seen_ms"].as_i64(), Some(committed));
    assert!(
        metrics["now_ms"]
            .as_i64()
            .is_some_and(|now| now >= committed),
        "{metrics}"
    );
    app.server.shutdown().await.expect("clean shutdown");
    let app = spawn_app_in(dir.path(), 4096).await;
    let restored = get_run(&app, &run.id).await.last_worker_seen_ms;
    assert_eq!(restored, committed, "written with the batch's cursor");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn another_replica_sees_a_run_cancelled_archived_and_deleted() {
    if test_postgres().is_none() {
        eprintln!("another_replica_sees_a_run_cancelled_archived_and_deleted: skipped: needs PostgreSQL (APPRENTICE_TEST_POSTGRES)");
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let one = spawn_app_in(dir.path(), 4096).await;
    let two = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&one, continuous_spec(DIM, 100, 3)).await;
    let session = open_session(&one, &run.id).await;
    stream(
        &one,
        vec![batch(&session.session_id, 1, steps(1, 0, 5, DIM, 1))],
    )
    .await;
    let seen = get_run(&one, &run.id).await.last_worker_seen_ms;
    eventually("the other replica sees the worker", || async {
        get_run(&two, &run.id).await.last_worker_seen_ms == seen
    })
    .await;
    let mut watch = two
        .policies()
        .watch_policy(pb::WatchPolicyRequest {
            run_id: run.id.clone(),
            after_version: 1,
            include_weights: false,
        })
        .await
        .expect("watch")
        .into_inner();
    cancel(&one, &run.id).await.expect("cancel");
    let ended = tokio::time::timeout(Duration::from_secs(10), watch.message())
        .await
        .expect("the other replica's watch ends");
    assert!(matches!(ended, Ok(None)), "{ended:?}");
    assert_eq!(
        get_run(&two, &run.id).await.status,
        pb::RunStatus::Cancelled as i32
    );
    archive(&two, &run.id, true).await;
    eventually(
        "the archived run leaves the other replica's list",
        || async { listed(&one, false).await.is_empty() },
    )
    .await;
    delete(&two, &run.id, false).await.expect("delete");
    eventually("the deleted run is gone from the other replica", || async {
        one.runs()
            .get_run(pb::GetRunRequest {
                run_id: run.id.clone(),
            })
            .await
            .is_err_and(|s| s.code() == Code::NotFound)
    })
    .await;
    one.server.shutdown().await.expect("clean shutdown");
    two.server.shutdown().await.expect("clean shutdown");
}

/// `apprentice ARGS` against `app` with `token`: success, stdout, stderr.
async fn cli(app: &TestApp, args: &[&str], token: &str) -> (bool, String, String) {
    let output = tokio::process::Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args(args)
        .env("APPRENTICE_SERVER", app.server.grpc_url())
        .env("APPRENTICE_TOKEN", token)
        .env("RUST_LOG", "warn")
        .output()
        .await
        .expect("the binary runs");
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stdout).into_owned(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

#[tokio::test]
async fn the_runs_command_lists_cancels_archives_and_deletes() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 10, 2)).await;
    let (ok, table, _) = cli(&app, &["runs", "list"], LABELER_TOKEN).await;
    assert!(ok, "{table}");
    let lines: Vec<&str> = table.lines().collect();
    assert!(
        lines[0].starts_with("ID") && lines[0].contains("LAST WORKER"),
        "{table}"
    );
    assert!(
        lines[1].starts_with(&run.id)
            && lines[1].contains("collecting")
            && lines[1].contains("never"),
        "{table}"
    );

    let (ok, _, said) = cli(&app, &["runs", "cancel", &run.id], WORKER_TOKEN).await;
    assert!(!ok && said.contains("may not"), "{said}");
    let (ok, said, _) = cli(&app, &["runs", "cancel", &run.id], ADMIN_TOKEN).await;
    assert!(ok && said.contains("cancelled"), "{said}");
    let (ok, said, _) = cli(&app, &["runs", "archive", &run.id], ADMIN_TOKEN).await;
    assert!(ok, "{said}");
    let (_, table, _) = cli(&app, &["runs", "list"], ADMIN_TOKEN).await;
    assert_eq!(
        table.lines().count(),
        1,
        "archived runs are hidden: {table}"
    );
    let (_, table, _) = cli(&app, &["runs", "list", "--all"], ADMIN_TOKEN).await;
    assert!(
        table.contains("cancelled") && table.contains("yes"),
        "{table}"
    );
    let (ok, said, _) = cli(&app, &["runs", "delete", &run.id], ADMIN_TOKEN).await;
    assert!(ok && said.contains("deleted"), "{said}");
    let (ok, _, said) = cli(&app, &["runs", "delete", &run.id], ADMIN_TOKEN).await;
    assert!(!ok && said.contains("no run"), "{said}");

    let (ok, help, _) = cli(&app, &["runs", "delete", "--help"], "").await;
    assert!(
        ok && help.contains("--force") && help.contains("cannot be undone"),
        "{help}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}
