//! Access control on both transports: no token or a wrong one is UNAUTHENTICATED / 401, a
//! token of the wrong role is PERMISSION_DENIED / 403, and each role can do its work.

use crate::common::*;
use apprentice::proto as pb;
use apprentice::worker::{channel, AuthChannel};
use tonic::Code;

#[tokio::test]
async fn grpc_calls_need_a_token_of_the_right_role() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let url = app.server.grpc_url();
    grpc_roles(&app, |token| channel(&url, token).expect("url")).await;
    app.server.shutdown().await.expect("clean shutdown");
}

/// The gRPC side of the roles on `app`, through channels `channel_as(token)` makes (plaintext,
/// or TLS in `tls.rs`).
pub(crate) async fn grpc_roles(app: &TestApp, channel_as: impl Fn(Option<&str>) -> AuthChannel) {
    let runs_as = |token: Option<&str>| pb::runs_client::RunsClient::new(channel_as(token));
    let rollouts_as =
        |token: Option<&str>| pb::rollouts_client::RolloutsClient::new(channel_as(token));
    let create = || pb::CreateRunRequest {
        spec: Some(continuous_spec(3, 10, 1)),
        if_absent: false,
    };

    let status = runs_as(None)
        .create_run(create())
        .await
        .expect_err("no token");
    assert_eq!(status.code(), Code::Unauthenticated);
    let status = runs_as(Some("not-a-token-of-ours"))
        .list_runs(pb::ListRunsRequest::default())
        .await
        .expect_err("wrong token");
    assert_eq!(status.code(), Code::Unauthenticated);
    let status = runs_as(Some(WORKER_TOKEN))
        .create_run(create())
        .await
        .expect_err("workers don't create runs");
    assert_eq!(status.code(), Code::PermissionDenied);
    assert!(status.message().contains("worker"), "{}", status.message());

    let run = runs_as(Some(ADMIN_TOKEN))
        .create_run(create())
        .await
        .expect("admin creates")
        .into_inner();
    let open = |run_id: String| pb::OpenSessionRequest {
        run_id,
        worker: "auth-test".into(),
        session_id: String::new(),
    };
    let status = rollouts_as(Some(LABELER_TOKEN))
        .open_session(open(run.id.clone()))
        .await
        .expect_err("labelers don't stream rollouts");
    assert_eq!(status.code(), Code::PermissionDenied);
    let session = rollouts_as(Some(WORKER_TOKEN))
        .open_session(open(run.id.clone()))
        .await
        .expect("a worker opens a session")
        .into_inner();
    let batches = vec![batch(&session.session_id, 1, steps(1, 0, 5, 3, 1))];
    let status = rollouts_as(None)
        .stream_steps(tokio_stream::iter(batches.clone()))
        .await
        .expect_err("no token, no stream");
    assert_eq!(status.code(), Code::Unauthenticated);
    let mut acks = rollouts_as(Some(WORKER_TOKEN))
        .stream_steps(tokio_stream::iter(batches))
        .await
        .expect("a worker streams")
        .into_inner();
    assert_eq!(
        acks.message()
            .await
            .expect("healthy")
            .expect("ack")
            .committed_steps,
        5
    );
    assert_eq!(
        get_run(app, &run.id).await.steps,
        5,
        "only the authorised batch is stored"
    );

    // Health and reflection stay open for probes.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel_as(None));
    health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("health needs no token");
}

#[tokio::test]
async fn http_calls_need_a_token_of_the_right_role() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    http_roles(&app, |token| match token {
        Some(token) => http_as(token),
        None => reqwest::Client::new(),
    })
    .await;
    app.server.shutdown().await.expect("clean shutdown");
}

/// The HTTP side of the roles on `app`, through clients `client_as(token)` makes.
pub(crate) async fn http_roles(app: &TestApp, client_as: impl Fn(Option<&str>) -> reqwest::Client) {
    let base = app.server.http_url();
    let http_as = |token: &str| client_as(Some(token));
    let spec = serde_json::json!({
        "name": "auth", "observation_dim": 3,
        "action_space": {"continuous": {"low": [-1, 0], "high": [1, 1]}},
        "algorithm": "dagger", "learner": {"kind": "ridge", "lambda": 1.0},
        "quota": {"steps": 10}, "iterations": 1
    });
    let anonymous = client_as(None);
    let response = anonymous
        .post(format!("{base}/v1/runs"))
        .json(&spec)
        .send()
        .await
        .expect("post");
    assert_eq!(response.status(), reqwest::StatusCode::UNAUTHORIZED);
    let body: serde_json::Value = response.json().await.expect("json");
    assert!(
        body["error"]
            .as_str()
            .is_some_and(|e| e.contains("bearer token")),
        "{body}"
    );
    let response = http_as("wrong-token-wrong-token")
        .get(format!("{base}/v1/runs"))
        .send()
        .await
        .expect("get");
    assert_eq!(response.status(), reqwest::StatusCode::UNAUTHORIZED);
    let response = http_as(WORKER_TOKEN)
        .post(format!("{base}/v1/runs"))
        .json(&spec)
        .send()
        .await
        .expect("post");
    assert_eq!(response.status(), reqwest::StatusCode::FORBIDDEN);

    let run: serde_json::Value = http_as(ADMIN_TOKEN)
        .post(format!("{base}/v1/runs"))
        .json(&spec)
        .send()
        .await
        .expect("post")
        .json()
        .await
        .expect("json");
    let id = run["id"].as_str().expect("id");
    let lease = serde_json::json!({"labeler": "alice"});
    let response = http_as(WORKER_TOKEN)
        .post(format!("{base}/v1/runs/{id}/queue/lease"))
        .json(&lease)
        .send()
        .await
        .expect("post");
    assert_eq!(
        response.status(),
        reqwest::StatusCode::FORBIDDEN,
        "workers don't label"
    );
    let response = http_as(LABELER_TOKEN)
        .post(format!("{base}/v1/runs/{id}/queue/lease"))
        .json(&lease)
        .send()
        .await
        .expect("post");
    assert_eq!(response.status(), reqwest::StatusCode::OK, "labelers lease");
    let response = http_as(LABELER_TOKEN)
        .get(format!("{base}/v1/runs/{id}"))
        .send()
        .await
        .expect("get");
    assert_eq!(
        response.status(),
        reqwest::StatusCode::OK,
        "every role reads runs"
    );

    for open in ["/metrics", "/healthz"] {
        let response = anonymous
            .get(format!("{base}{open}"))
            .send()
            .await
            .expect("get");
        assert_eq!(
            response.status(),
            reqwest::StatusCode::OK,
            "{open} needs no token"
        );
    }
}

/// The lifecycle calls on both transports under each credential: none and a wrong token are
/// UNAUTHENTICATED / 401, a worker's or a labeler's PERMISSION_DENIED / 403, and only the
/// admin cancels, archives and deletes; every role lists, archived runs included.
#[tokio::test]
async fn cancelling_archiving_and_deleting_runs_need_an_admin_token() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let url = app.server.grpc_url();
    let base = app.server.http_url();
    let run = create_run(&app, continuous_spec(3, 10, 1)).await;
    let id = run.id.as_str();
    let runs_as =
        |token: Option<&str>| pb::runs_client::RunsClient::new(channel(&url, token).expect("url"));
    let refused = [
        (None, Code::Unauthenticated, 401),
        (Some("wrong-token-wrong-token"), Code::Unauthenticated, 401),
        (Some(WORKER_TOKEN), Code::PermissionDenied, 403),
        (Some(LABELER_TOKEN), Code::PermissionDenied, 403),
    ];
    for (token, code, http_code) in refused {
        let mut runs = runs_as(token);
        let cancel = pb::CancelRunRequest { run_id: id.into() };
        let archive = pb::ArchiveRunRequest {
            run_id: id.into(),
            archived: true,
        };
        let delete = pb::DeleteRunRequest {
            run_id: id.into(),
            force: true,
        };
        let codes = [
            runs.cancel_run(cancel).await.map(drop),
            runs.archive_run(archive).await.map(drop),
            runs.delete_run(delete).await.map(drop),
        ]
        .map(|r| r.expect_err("refused").code());
        assert_eq!(codes, [code; 3], "{token:?}");
        let client = match token {
            Some(token) => http_as(token),
            None => reqwest::Client::new(),
        };
        let requests = [
            client.post(format!("{base}/v1/runs/{id}/cancel")),
            client
                .post(format!("{base}/v1/runs/{id}/archive"))
                .json(&serde_json::json!({"archived": true})),
            client.delete(format!("{base}/v1/runs/{id}?force=true")),
        ];
        for request in requests {
            let response = request.send().await.expect("request");
            assert_eq!(response.status().as_u16(), http_code, "{token:?}");
        }
    }
    // Nothing of it happened.
    let now = get_run(&app, id).await;
    assert_eq!(
        (now.status, now.archived),
        (pb::RunStatus::Collecting as i32, false)
    );
    // Every role reads the lists, archived runs included when asked.
    for token in [WORKER_TOKEN, LABELER_TOKEN, ADMIN_TOKEN] {
        runs_as(Some(token))
            .list_runs(pb::ListRunsRequest {
                include_archived: true,
            })
            .await
            .expect("lists");
        let response = http_as(token)
            .get(format!("{base}/v1/runs?include_archived=true"))
            .send()
            .await
            .expect("get");
        assert_eq!(response.status().as_u16(), 200);
    }
    // The admin does all three.
    let mut admin = runs_as(Some(ADMIN_TOKEN));
    let archived = admin
        .archive_run(pb::ArchiveRunRequest {
            run_id: id.into(),
            archived: true,
        })
        .await
        .expect("archives")
        .into_inner();
    assert!(archived.archived);
    let response = http()
        .post(format!("{base}/v1/runs/{id}/cancel"))
        .send()
        .await
        .expect("cancel");
    assert_eq!(response.status().as_u16(), 200);
    admin
        .delete_run(pb::DeleteRunRequest {
            run_id: id.into(),
            force: false,
        })
        .await
        .expect("deletes a cancelled run");
    app.server.shutdown().await.expect("clean shutdown");
}
