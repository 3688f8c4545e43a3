//! A server restarted on the same database continues where it stopped; the built-in workers
//! drive a whole run, surviving a server restart in the middle; the HTTP API and gRPC health
//! answer as documented.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use crate::common::*;
use apprentice::proto as pb;
use apprentice::worker::{self, WorkerOptions, WorkerStats};
use tokio_util::sync::CancellationToken;

const DIM: u32 = 3;

#[tokio::test]
async fn a_restarted_server_continues_the_run_where_it_stopped() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 40, 3)).await;
    let session = open_session(&app, &run.id).await;
    let replies = stream(
        &app,
        vec![batch(&session.session_id, 1, steps(1, 0, 40, DIM, 1))],
    )
    .await;
    assert!(replies[0].is_ok());
    let v2 = wait_for_version(&app, &run.id, 1).await;
    assert_eq!(v2.version, 2);
    // Some data of iteration 2 before the stop: not enough to fit.
    let replies = stream(
        &app,
        vec![batch(&session.session_id, 2, steps(1, 40, 25, DIM, 2))],
    )
    .await;
    assert_eq!(replies[0].as_ref().expect("acked").committed_steps, 25);
    app.server.shutdown().await.expect("clean shutdown");

    let app = spawn_app_in(dir.path(), 4096).await;
    let restored = get_run(&app, &run.id).await;
    assert_eq!(restored.iteration, 2);
    assert_eq!(restored.policy_version, 2);
    assert_eq!(restored.steps, 65);
    assert_eq!(restored.labeled_steps, 65);
    assert_eq!(restored.iterations.len(), 1);

    // The old session resumes: batch 2 is known, so resending it stores nothing.
    let resumed = app
        .rollouts()
        .open_session(pb::OpenSessionRequest {
            run_id: run.id.clone(),
            worker: "test".into(),
            session_id: session.session_id.clone(),
        })
        .await
        .expect("resume after restart")
        .into_inner();
    assert_eq!(resumed.last_sequence, 2);
    assert_eq!(resumed.policy_version, 2);
    let replies = stream(
        &app,
        vec![
            batch(&session.session_id, 2, steps(1, 40, 25, DIM, 2)),
            batch(&session.session_id, 3, steps(1, 65, 15, DIM, 2)),
        ],
    )
    .await;
    assert!(replies[0].as_ref().expect("acked").duplicate);
    assert!(
        !replies[1].as_ref().expect("acked").collecting,
        "40 labels of iteration 2 are in"
    );
    let v3 = wait_for_version(&app, &run.id, 2).await;
    assert_eq!(v3.version, 3);
    assert_eq!(v3.policy.expect("weights").dataset_size, 80);
    // The ridge statistics were saved with version 2 and resumed from there: the 40 steps
    // folded before the restart are in them once, not twice.
    let handle = app.server.service.runs.run(&run.id).expect("run");
    let saved = app
        .server
        .service
        .policies
        .fit_state(&handle)
        .await
        .expect("read")
        .expect("saved with version 3");
    let stats = apprentice::learn::RidgeStats::from_bytes(&saved.state).expect("valid bytes");
    assert_eq!(stats.count(), 80, "every labeled step folded exactly once");
    let run = get_run(&app, &run.id).await;
    assert_eq!(run.steps, 80);
    assert_eq!(run.status, pb::RunStatus::Collecting as i32);
    app.server.shutdown().await.expect("clean shutdown");

    // Restarted with a smaller batch limit, a resend of a committed batch is still a resend,
    // not a refusal.
    let app = spawn_app_in(dir.path(), 10).await;
    let replies = stream(
        &app,
        vec![batch(&session.session_id, 3, steps(1, 65, 15, DIM, 2))],
    )
    .await;
    assert!(replies[0].as_ref().expect("acked, not refused").duplicate);
    let replies = stream(
        &app,
        vec![batch(&session.session_id, 4, steps(1, 80, 15, DIM, 3))],
    )
    .await;
    let status = replies[0]
        .as_ref()
        .expect_err("a new batch over the limit is refused");
    assert!(
        status.message().contains("limit of 10"),
        "{}",
        status.message()
    );
    app.server.shutdown().await.expect("clean shutdown");
}

pub(crate) fn track_spec(algorithm: pb::Algorithm, iterations: u32) -> pb::RunSpec {
    pb::RunSpec {
        name: "track-test".into(),
        observation_dim: 10,
        action_space: Some(pb::ActionSpace {
            kind: Some(pb::action_space::Kind::Continuous(pb::ContinuousSpace {
                low: vec![-1.0, 0.0],
                high: vec![1.0, 1.0],
            })),
        }),
        algorithm: algorithm as i32,
        beta: None,
        learner: Some(pb::Learner {
            kind: Some(pb::learner::Kind::Ridge(pb::RidgeLearner {
                lambda: Some(0.01),
                standardize: None,
            })),
        }),
        feature_map: None,
        quota: Some(pb::Quota {
            episodes: 2,
            steps: 0,
        }),
        iterations,
        seed: 3,
        environment: Some(pb::Environment {
            name: "track".into(),
            seed: 1,
            horizon: 120,
            image: 0,
        }),
        evaluation_episodes: Some(2),
        labeling: None,
        ..Default::default()
    }
}

#[tokio::test]
async fn built_in_workers_drive_a_run_to_completion_through_a_server_restart() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let grpc_addr = app.server.grpc_addr;
    let run = create_run(&app, track_spec(pb::Algorithm::Dagger, 3)).await;

    let stats = Arc::new(WorkerStats::default());
    let options = WorkerOptions {
        server: app.server.grpc_url(),
        run_id: run.id.clone(),
        env: None,
        workers: 2,
        batch_steps: 50,
        name: "test".into(),
        token: Some(WORKER_TOKEN.into()),
        tls: Default::default(),
    };
    let workers = tokio::spawn(worker::run_workers(
        options,
        CancellationToken::new(),
        stats.clone(),
    ));

    // Once iteration 1 is fit, stop the server under the workers and start it again on the
    // same address and database: the workers reconnect and finish the run.
    wait_for_version(&app, &run.id, 1).await;
    app.server.shutdown().await.expect("clean shutdown");
    let app = spawn_app_at(dir.path(), 4096, &grpc_addr.to_string()).await;
    workers
        .await
        .expect("workers joined")
        .expect("workers finished the run");

    let finished = get_run(&app, &run.id).await;
    assert_eq!(finished.status, pb::RunStatus::Completed as i32);
    assert_eq!(
        finished.policy_version, 4,
        "versions 2..4 fit after iterations 1..3"
    );
    assert_eq!(finished.iterations.len(), 3);
    for summary in &finished.iterations {
        assert!(
            summary.labeled_steps >= 240,
            "2 episodes of 120 steps each: {summary:?}"
        );
        assert!(
            summary.evaluation.is_some(),
            "each version is scored on the track"
        );
    }
    assert!(finished.best_version >= 2);
    // Every step the workers sent was committed exactly once.
    let handle = app.server.service.runs.run(&run.id).expect("run");
    let stored = app
        .server
        .service
        .aggregate
        .count_steps(&handle)
        .await
        .expect("count");
    assert_eq!(stored, stats.steps.load(Ordering::Relaxed));
    assert_eq!(finished.steps, stored);
    assert!(
        stats.reconnects.load(Ordering::Relaxed) >= 1,
        "the workers did reconnect"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn the_http_api_creates_lists_and_reports_runs() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let http = http();
    let base = app.server.http_url();

    let spec = serde_json::json!({
        "name": "http-run",
        "observation_dim": 4,
        "action_space": {"discrete": {"n": 3}},
        "algorithm": "dagger",
        "beta": {"kind": "exponential", "p": 0.5},
        "learner": {"kind": "logistic"},
        "quota": {"steps": 100},
        "iterations": 5,
        "seed": 11
    });
    let created = http
        .post(format!("{base}/v1/runs"))
        .json(&spec)
        .send()
        .await
        .expect("post");
    assert_eq!(created.status(), reqwest::StatusCode::CREATED);
    let run: serde_json::Value = created.json().await.expect("json");
    let id = run["id"].as_str().expect("an id").to_string();
    assert_eq!(run["iteration"], 1);
    assert_eq!(run["status"], "collecting");

    let one: serde_json::Value = http
        .get(format!("{base}/v1/runs/{id}"))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    assert_eq!(one["spec"]["name"], "http-run");
    let all: Vec<serde_json::Value> = http
        .get(format!("{base}/v1/runs"))
        .send()
        .await
        .expect("list")
        .json()
        .await
        .expect("json");
    assert_eq!(all.len(), 1);
    // The same run over gRPC.
    assert_eq!(
        get_run(&app, &id).await.spec.expect("spec").name,
        "http-run"
    );

    let policy: serde_json::Value = http
        .get(format!("{base}/v1/runs/{id}/policy"))
        .send()
        .await
        .expect("policy")
        .json()
        .await
        .expect("json");
    assert_eq!(policy["version"], 1);
    assert_eq!(
        policy["outputs"], 3,
        "one row of scores per discrete action"
    );
    assert_eq!(policy["features"], 5, "4 observations and the bias");
    assert_eq!(policy["weights"].as_array().map(Vec::len), Some(15));
    assert_eq!(policy["feature_map"]["kind"], "identity");
    let unknown = http
        .get(format!("{base}/v1/runs/{id}/policy?version=7"))
        .send()
        .await
        .expect("policy");
    assert_eq!(unknown.status(), reqwest::StatusCode::NOT_FOUND);
    let garbled = http
        .get(format!("{base}/v1/runs/{id}/policy?version=abc"))
        .send()
        .await
        .expect("policy");
    assert_eq!(garbled.status(), reqwest::StatusCode::BAD_REQUEST);
    let body: serde_json::Value = garbled.json().await.expect("a JSON error");
    assert_eq!(body["field"], "version");

    let mut bad = spec.clone();
    bad["beta"] = serde_json::json!({"kind": "exponential", "p": 2.0});
    let refused = http
        .post(format!("{base}/v1/runs"))
        .json(&bad)
        .send()
        .await
        .expect("post");
    assert_eq!(refused.status(), reqwest::StatusCode::BAD_REQUEST);
    let body: serde_json::Value = refused.json().await.expect("json");
    assert_eq!(body["field"], "beta.p", "named as in the JSON body");

    let malformed = http
        .post(format!("{base}/v1/runs"))
        .header("content-type", "application/json")
        .body("{\"name\": 3}")
        .send()
        .await
        .expect("post");
    assert_eq!(malformed.status(), reqwest::StatusCode::BAD_REQUEST);
    let body: serde_json::Value = malformed.json().await.expect("a JSON error");
    assert!(
        body["error"].as_str().is_some_and(|e| e.contains("name")),
        "the error says what is wrong: {body}"
    );
    let nowhere = http
        .get(format!("{base}/v2/nothing"))
        .send()
        .await
        .expect("get");
    assert_eq!(nowhere.status(), reqwest::StatusCode::NOT_FOUND);

    let missing = http
        .get(format!("{base}/v1/runs/run-nope"))
        .send()
        .await
        .expect("get");
    assert_eq!(missing.status(), reqwest::StatusCode::NOT_FOUND);

    let health = http
        .get(format!("{base}/healthz"))
        .send()
        .await
        .expect("healthz");
    assert_eq!(health.status(), reqwest::StatusCode::OK);

    // Steps show up in /metrics.
    let session = open_session(&app, &id).await;
    let mut discrete_steps = steps(1, 0, 5, 4, 1);
    for s in &mut discrete_steps {
        let action = pb::Action {
            values: vec![],
            index: 1,
            ..Default::default()
        };
        s.executed_action = Some(action.clone());
        s.learner_action = Some(action.clone());
        s.expert_label = Some(action);
    }
    let replies = stream(&app, vec![batch(&session.session_id, 1, discrete_steps)]).await;
    assert_eq!(replies[0].as_ref().expect("acked").committed_steps, 5);
    let metrics = http
        .get(format!("{base}/metrics"))
        .send()
        .await
        .expect("metrics")
        .text()
        .await
        .expect("text");
    assert!(
        metrics.contains(&format!(
            "apprentice_steps_ingested_total{{run=\"{id}\"}} 5"
        )),
        "{metrics}"
    );
    assert!(metrics.contains("# TYPE apprentice_fit_duration_seconds histogram"));
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn grpc_health_reports_serving() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut health = tonic_health::pb::health_client::HealthClient::new(app.channel.clone());
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "apprentice.v1.Rollouts".into(),
        })
        .await
        .expect("health check")
        .into_inner();
    assert_eq!(
        reply.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn dagger_with_logistic_regression_learns_to_balance_cartpole() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let spec = pb::RunSpec {
        name: "cartpole-test".into(),
        observation_dim: 4,
        action_space: Some(pb::ActionSpace {
            kind: Some(pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: 2 })),
        }),
        algorithm: pb::Algorithm::Dagger as i32,
        beta: None,
        learner: None,
        feature_map: None,
        quota: Some(pb::Quota {
            episodes: 2,
            steps: 0,
        }),
        iterations: 3,
        seed: 5,
        environment: Some(pb::Environment {
            name: "cartpole".into(),
            seed: 0,
            horizon: 0,
            image: 0,
        }),
        evaluation_episodes: Some(3),
        labeling: None,
        ..Default::default()
    };
    let run = create_run(&app, spec).await;
    let options = WorkerOptions {
        server: app.server.grpc_url(),
        run_id: run.id.clone(),
        env: None,
        workers: 1,
        batch_steps: 128,
        name: "cartpole".into(),
        token: Some(WORKER_TOKEN.into()),
        tls: Default::default(),
    };
    let stats = Arc::new(WorkerStats::default());
    worker::run_workers(options, CancellationToken::new(), stats)
        .await
        .expect("the run completes");
    let finished = get_run(&app, &run.id).await;
    assert_eq!(finished.status, pb::RunStatus::Completed as i32);
    let best = finished
        .iterations
        .iter()
        .find(|s| s.policy_version == finished.best_version)
        .and_then(|s| s.evaluation.clone())
        .expect("the best version was evaluated");
    assert!(
        best.mean_return >= 195.0,
        "the learner should balance like the expert (500 steps), got {}",
        best.mean_return
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_run_created_if_absent_is_created_once_and_found_by_the_newest_of_its_name() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let spec = continuous_spec(2, 10, 2);
    let if_absent = |spec: pb::RunSpec| pb::CreateRunRequest {
        spec: Some(spec),
        if_absent: true,
    };
    // Eight deployments starting at once, each with `create-run --if-absent`.
    let calls = (0..8).map(|_| {
        let mut runs = app.runs();
        let request = if_absent(spec.clone());
        async move { runs.create_run(request).await.map(|r| r.into_inner().id) }
    });
    let ids: Vec<String> = futures_util::future::join_all(calls)
        .await
        .into_iter()
        .map(|r| r.expect("created or found"))
        .collect();
    assert!(ids.iter().all(|id| *id == ids[0]), "{ids:?}");
    let listed = |app: &TestApp| {
        let mut runs = app.runs();
        async move {
            runs.list_runs(pb::ListRunsRequest::default())
                .await
                .expect("list")
                .into_inner()
                .runs
        }
    };
    assert_eq!(listed(&app).await.len(), 1);

    // Another spec under the name is a mistake to report, not the old run to hand back.
    let mut changed = spec.clone();
    changed.iterations = 3;
    let status = app
        .runs()
        .create_run(if_absent(changed))
        .await
        .expect_err("another spec under the name");
    assert_eq!(status.code(), tonic::Code::AlreadyExists, "{status:?}");
    assert!(status.message().contains(&ids[0]), "{status:?}");

    // Without if_absent a second run of the name is created, and is the one found after.
    let second = create_run(&app, spec.clone()).await;
    assert_ne!(second.id, ids[0]);
    let found = app
        .runs()
        .create_run(if_absent(spec.clone()))
        .await
        .expect("found")
        .into_inner();
    assert_eq!(found.id, second.id, "the newest run of the name");
    let response = http()
        .post(format!("{}/v1/runs?if_absent=true", app.server.http_url()))
        .json(&apprentice::domain::RunSpec::try_from(spec).expect("a valid spec"))
        .send()
        .await
        .expect("request");
    assert_eq!(
        response.status(),
        reqwest::StatusCode::OK,
        "found, not created"
    );
    let body: serde_json::Value = response.json().await.expect("json");
    assert_eq!(body["id"], second.id.as_str());
    assert_eq!(listed(&app).await.len(), 2);
    app.server.shutdown().await.expect("clean shutdown");
}
