//! The database out of reach: at start-up the server refuses to start, naming it; while
//! serving, calls that need it fail UNAVAILABLE (never a wrong ack), and the server recovers
//! by itself once the database is back.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

const DIM: u32 = 3;

#[test]
fn an_unreachable_database_at_start_up_exits_non_zero_naming_it_without_its_password() {
    // A port nothing listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind")
        .local_addr()
        .expect("address")
        .port();
    let url = format!("postgres://apprentice:s3cret-pass@127.0.0.1:{port}/apprentice");
    let started = Instant::now();
    let output = Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
        ])
        .args(["--database-url", &url])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .output()
        .expect("the binary runs");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "it started: {stderr}");
    assert!(output.stdout.is_empty(), "it announced addresses");
    assert!(
        stderr.contains(&format!(
            "cannot reach the database postgres://apprentice:***@127.0.0.1:{port}/apprentice"
        )),
        "{stderr}"
    );
    assert!(
        !stderr.contains("s3cret-pass"),
        "the password leaked: {stderr}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(60),
        "it gave up in time"
    );

    // A URL of neither kind is refused as such.
    let output = Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args(["serve", "--database-url", "mysql://db/apprentice"])
        .output()
        .expect("the binary runs");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("database_url must start with sqlite:// or postgres://"),
        "{stderr}"
    );
}

/// A PostgreSQL server of the test's own, which it stops and starts again.
struct OwnPostgres {
    dir: String,
    url: String,
}

impl OwnPostgres {
    fn start() -> Self {
        // Directly in /tmp: the server's user must be able to reach it, and its socket path
        // must be short.
        let dir = format!("/tmp/apprentice-pg-faults-{}", std::process::id());
        let output = Command::new(".ci/throwaway-postgres")
            .args(["start", &dir])
            .stderr(Stdio::inherit())
            .output()
            .expect("the script runs");
        assert!(output.status.success(), "a PostgreSQL server starts");
        let url = String::from_utf8(output.stdout)
            .expect("utf-8")
            .trim()
            .to_string();
        OwnPostgres { dir, url }
    }

    fn script(&self, command: &str) {
        let status = Command::new(".ci/throwaway-postgres")
            .args([command, &self.dir])
            .status()
            .expect("the script runs");
        assert!(status.success(), "{command} the PostgreSQL server");
    }
}

impl Drop for OwnPostgres {
    fn drop(&mut self) {
        let _ = Command::new(".ci/throwaway-postgres")
            .args(["stop", &self.dir])
            .status();
    }
}

/// Waits until the server's overall gRPC health is `status` (the follower looks every 0.5 s).
async fn wait_for_health(
    app: &TestApp,
    status: tonic_health::pb::health_check_response::ServingStatus,
) {
    let mut health = tonic_health::pb::health_client::HealthClient::new(app.channel.clone());
    let start = Instant::now();
    loop {
        let reply = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await
            .expect("health answers without the database")
            .into_inner();
        if reply.status == status as i32 {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "health {status:?} within 30 s; it is {}",
            reply.status
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn a_database_lost_while_serving_fails_calls_unavailable_and_the_server_recovers() {
    if test_postgres().is_none() {
        eprintln!(
            "a_database_lost_while_serving: skipped: needs PostgreSQL (APPRENTICE_TEST_POSTGRES)"
        );
        return;
    }
    let postgres = OwnPostgres::start();
    let dir = tempfile::tempdir().expect("temp dir");
    let mut options = test_options(dir.path());
    options.database_url = Some(postgres.url.parse().expect("a URL"));
    let app = spawn_app_with(options, std::sync::Arc::new(apprentice::clock::SystemClock)).await;
    let run = create_run(&app, continuous_spec(DIM, 1_000_000, 1)).await;
    let session = open_session(&app, &run.id).await;
    let first = batch(&session.session_id, 1, steps(1, 0, 50, DIM, 1));
    let acked = stream(&app, vec![first]).await;
    assert_eq!(acked[0].as_ref().expect("acked").committed_steps, 50);

    postgres.script("pause");
    let second = batch(&session.session_id, 2, steps(1, 50, 50, DIM, 1));
    let refused = stream(&app, vec![second.clone()]).await;
    let status = refused[0]
        .as_ref()
        .expect_err("no ack while the database is gone");
    assert_eq!(status.code(), tonic::Code::Unavailable, "{status:?}");
    assert!(status.message().contains("database"), "{status:?}");
    // A labeling lease needs the database too: 503 over HTTP.
    let lease = http()
        .post(format!(
            "{}/v1/runs/{}/queue/lease",
            app.server.http_url(),
            run.id
        ))
        .json(&serde_json::json!({"labeler": "ann", "max": 5, "ttl_seconds": 60}))
        .send()
        .await
        .expect("an answer");
    assert_eq!(lease.status(), reqwest::StatusCode::SERVICE_UNAVAILABLE);

    // The replica says it is not serving, so that a load balancer sends new connections
    // elsewhere, as long as the database is away.
    wait_for_health(
        &app,
        tonic_health::pb::health_check_response::ServingStatus::NotServing,
    )
    .await;

    postgres.script("resume");
    wait_for_health(
        &app,
        tonic_health::pb::health_check_response::ServingStatus::Serving,
    )
    .await;
    // The same batch again: its sequence was never committed, so it is acked now, once.
    let start = Instant::now();
    let ack = loop {
        match stream(&app, vec![second.clone()]).await.remove(0) {
            Ok(ack) => break ack,
            Err(status) if status.code() == tonic::Code::Unavailable => {
                assert!(
                    start.elapsed() < Duration::from_secs(60),
                    "the server recovers within a minute: {status:?}"
                );
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
            Err(status) => panic!("{status:?}"),
        }
    };
    assert_eq!(ack.committed_steps, 50);
    assert!(!ack.duplicate);
    let run = get_run(&app, &run.id).await;
    assert_eq!(run.steps, 100, "every acked step stored, once");
    app.server.shutdown().await.expect("clean shutdown");
}
