//! The real binary: `apprentice serve` exits 0 on SIGTERM after draining, and an acknowledged
//! step survives the process being killed with SIGKILL.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use crate::common::*;
use apprentice::proto as pb;

const DIM: u32 = 3;

pub(crate) struct Served {
    pub child: Child,
    pub grpc_url: String,
    pub http_url: String,
}

/// A test that fails before it stops its server leaves no process behind.
impl Drop for Served {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Starts `apprentice serve` on ports the OS picks and reads the addresses it announces.
pub(crate) fn serve(data_dir: &Path) -> Served {
    serve_with(data_dir, &[], &[])
}

/// [`serve`] with more flags and environment variables.
pub(crate) fn serve_with(data_dir: &Path, flags: &[&str], env: &[(&str, &str)]) -> Served {
    serve_at(data_dir, "127.0.0.1:0", flags, env)
}

/// [`serve_with`] with gRPC on `grpc_addr`.
pub(crate) fn serve_at(
    data_dir: &Path,
    grpc_addr: &str,
    flags: &[&str],
    env: &[(&str, &str)],
) -> Served {
    let mut child = Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args([
            "serve",
            "--grpc-addr",
            grpc_addr,
            "--http-addr",
            "127.0.0.1:0",
            "--data-dir",
        ])
        .arg(data_dir)
        .args(
            crate::common::database_url_for(data_dir)
                .map(|url| vec!["--database-url".to_string(), url])
                .unwrap_or_default(),
        )
        .args(flags)
        .envs(env.iter().copied())
        .env("RUST_LOG", "warn")
        .env(
            "APPRENTICE_TOKENS",
            format!("admin:{ADMIN_TOKEN},worker:{WORKER_TOKEN}"),
        )
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("the binary starts");
    let stdout = child.stdout.take().expect("piped stdout");
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("the server announces its addresses");
    let field = |name: &str| {
        line.split_whitespace()
            .find_map(|part| part.strip_prefix(name))
            .unwrap_or_else(|| panic!("no {name} in {line:?}"))
            .to_string()
    };
    Served {
        grpc_url: format!("http://{}", field("grpc=")),
        http_url: format!("http://{}", field("http=")),
        child,
    }
}

pub(crate) fn signal(child: &Child, name: &str) {
    let status = Command::new("kill")
        .args([format!("-{name}"), child.id().to_string()])
        .status()
        .expect("kill runs");
    assert!(status.success());
}

pub(crate) async fn client(
    url: &str,
) -> (
    pb::runs_client::RunsClient<apprentice::worker::AuthChannel>,
    pb::rollouts_client::RolloutsClient<apprentice::worker::AuthChannel>,
) {
    let channel = apprentice::worker::channel(url, Some(ADMIN_TOKEN)).expect("a valid URL");
    (
        pb::runs_client::RunsClient::new(channel.clone()),
        pb::rollouts_client::RolloutsClient::new(channel),
    )
}

/// Creates a run, opens a session and commits `batches` batches of 50 steps; returns the run id.
async fn commit_batches(url: &str, batches: u64) -> String {
    let (mut runs, mut rollouts) = client(url).await;
    let run = runs
        .create_run(pb::CreateRunRequest {
            spec: Some(continuous_spec(DIM, 1_000_000, 1)),
            if_absent: false,
        })
        .await
        .expect("create")
        .into_inner();
    let session = rollouts
        .open_session(pb::OpenSessionRequest {
            run_id: run.id.clone(),
            worker: "process-test".into(),
            session_id: String::new(),
        })
        .await
        .expect("open")
        .into_inner();
    let outbound: Vec<_> = (0..batches)
        .map(|k| {
            batch(
                &session.session_id,
                k + 1,
                steps(1, (k * 50) as u32, 50, DIM, 1),
            )
        })
        .collect();
    let mut acks = rollouts
        .stream_steps(tokio_stream::iter(outbound))
        .await
        .expect("stream")
        .into_inner();
    for k in 0..batches {
        let ack = acks.message().await.expect("healthy").expect("an ack");
        assert_eq!(ack.sequence, k + 1);
        assert_eq!(ack.committed_steps, 50);
    }
    run.id
}

async fn stored_steps(url: &str, run_id: &str) -> u64 {
    let (mut runs, _) = client(url).await;
    runs.get_run(pb::GetRunRequest {
        run_id: run_id.to_string(),
    })
    .await
    .expect("get run")
    .into_inner()
    .steps
}

/// Polls for the exit without blocking the runtime, whose tasks still drive our client
/// connections (they must see the server's GOAWAY for it to finish draining).
pub(crate) async fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    for _ in 0..600 {
        if let Some(status) = child.try_wait().expect("wait") {
            return status;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let _ = child.kill();
    panic!("the server did not exit within the guard time");
}

#[tokio::test]
async fn sigterm_drains_and_exits_zero_keeping_the_data() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut served = serve(dir.path());
    let health = http()
        .get(format!("{}/healthz", served.http_url))
        .send()
        .await
        .expect("healthz");
    assert_eq!(health.status(), reqwest::StatusCode::OK);
    let run_id = commit_batches(&served.grpc_url, 4).await;
    signal(&served.child, "TERM");
    let status = wait_exit(&mut served.child).await;
    assert!(status.success(), "exit status {status:?}");

    let mut again = serve(dir.path());
    assert_eq!(stored_steps(&again.grpc_url, &run_id).await, 200);
    signal(&again.child, "TERM");
    assert!(wait_exit(&mut again.child).await.success());
}

#[tokio::test]
async fn acknowledged_steps_survive_sigkill() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut served = serve(dir.path());
    let run_id = commit_batches(&served.grpc_url, 6).await;
    signal(&served.child, "KILL");
    let status = wait_exit(&mut served.child).await;
    assert!(!status.success(), "SIGKILL ends the process abruptly");

    let mut again = serve(dir.path());
    assert_eq!(
        stored_steps(&again.grpc_url, &run_id).await,
        300,
        "every acked step is there"
    );
    signal(&again.child, "TERM");
    assert!(wait_exit(&mut again.child).await.success());
}

#[tokio::test]
async fn sigterm_with_a_stuck_client_exits_after_the_shutdown_grace() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = tempfile::tempdir().expect("temp dir");
    // The grace from the environment, the request timeout from a flag (long enough not to end
    // the stuck request first).
    let mut served = serve_with(
        dir.path(),
        &["--request-timeout-seconds", "600"],
        &[("APPRENTICE_SHUTDOWN_GRACE_SECONDS", "1")],
    );
    // A POST that declares 5,000 bytes and sends 9, and no more. It asks to be told when the
    // server reads its body (`expect: 100-continue`): the `100 Continue` is the event that the
    // request is in flight, in the handler, so the signal below cannot come before the server
    // has the connection (a fixed wait could, on a loaded machine).
    let addr = served.http_url.trim_start_matches("http://").to_string();
    let mut stuck = tokio::net::TcpStream::connect(&addr)
        .await
        .expect("connect");
    let head = format!(
        "POST /v1/runs HTTP/1.1\r\nhost: localhost\r\nauthorization: Bearer {ADMIN_TOKEN}\r\n\
         content-type: application/json\r\ncontent-length: 5000\r\nexpect: 100-continue\r\n\r\n"
    );
    stuck.write_all(head.as_bytes()).await.expect("write");
    let mut interim = Vec::new();
    tokio::time::timeout(Duration::from_secs(30), async {
        let mut buf = [0u8; 64];
        while !interim.ends_with(b"\r\n\r\n") {
            let read = stuck.read(&mut buf).await.expect("read");
            assert!(read > 0, "closed before 100 Continue: {interim:?}");
            interim.extend_from_slice(&buf[..read]);
        }
    })
    .await
    .expect("the server reads the request's body within 30 s");
    assert!(
        interim.starts_with(b"HTTP/1.1 100 Continue"),
        "{:?}",
        String::from_utf8_lossy(&interim)
    );
    stuck.write_all(b"{\"name\": ").await.expect("write");
    let started = std::time::Instant::now();
    signal(&served.child, "TERM");
    let status = wait_exit(&mut served.child).await;
    let took = started.elapsed();
    assert!(status.success(), "exit status {status:?}");
    eprintln!("SIGTERM to exit with a stuck client and a 1 s grace: {took:?}");
    assert!(
        took >= Duration::from_millis(900),
        "the grace was given: {took:?}"
    );
    assert!(took < Duration::from_secs(6), "held for {took:?}");
    let mut buf = [0u8; 64];
    let read = tokio::time::timeout(Duration::from_secs(5), stuck.read(&mut buf)).await;
    assert!(
        matches!(read, Ok(Ok(0) | Err(_))),
        "the stuck connection is closed: {read:?}"
    );
}

/// Runs `apprentice serve` with `flags` and `env`, which must stop it from starting; returns
/// what it wrote on stderr.
pub(crate) fn serve_refused(data_dir: &Path, flags: &[&str], env: &[(&str, &str)]) -> String {
    let output = Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
        ])
        .arg("--data-dir")
        .arg(data_dir)
        .args(
            crate::common::database_url_for(data_dir)
                .map(|url| vec!["--database-url".to_string(), url])
                .unwrap_or_default(),
        )
        .args(flags)
        .envs(env.iter().copied())
        .env("RUST_LOG", "warn")
        .env("APPRENTICE_TOKENS", format!("admin:{ADMIN_TOKEN}"))
        .stdin(Stdio::null())
        .output()
        .expect("the binary runs");
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(!output.status.success(), "it started: {stderr}");
    assert!(
        output.stdout.is_empty(),
        "it announced addresses: {:?}",
        String::from_utf8_lossy(&output.stdout)
    );
    stderr
}

#[test]
fn serve_takes_the_webhook_ca_file_and_the_timeouts_from_flags_and_the_environment() {
    let dir = tempfile::tempdir().expect("temp dir");
    let data = dir.path().join("data");
    // `serve --help` documents the flags and their variables.
    let help = Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args(["serve", "--help"])
        .output()
        .expect("the binary runs");
    let help = String::from_utf8_lossy(&help.stdout);
    for flag in [
        "--shutdown-grace-seconds",
        "APPRENTICE_SHUTDOWN_GRACE_SECONDS",
        "--request-timeout-seconds",
        "APPRENTICE_REQUEST_TIMEOUT_SECONDS",
        "--webhook-ca-file",
        "APPRENTICE_WEBHOOK_CA_FILE",
    ] {
        assert!(
            help.contains(flag),
            "{flag} is not in serve --help:\n{help}"
        );
    }

    // A CA file that is not there, from the flag and from the environment: the server does
    // not start, and says which file.
    let missing = dir.path().join("missing-ca.pem");
    let missing = missing.to_str().expect("a UTF-8 path");
    let said = serve_refused(&data, &["--webhook-ca-file", missing], &[]);
    assert!(
        said.contains(missing) && said.contains("webhook CA file"),
        "{said}"
    );
    let said = serve_refused(&data, &[], &[("APPRENTICE_WEBHOOK_CA_FILE", missing)]);
    assert!(said.contains(missing), "{said}");
    // One without a certificate in it.
    let empty = dir.path().join("empty-ca.pem");
    std::fs::write(&empty, "no certificate here\n").expect("write");
    let empty = empty.to_str().expect("a UTF-8 path");
    let said = serve_refused(&data, &["--webhook-ca-file", empty], &[]);
    assert!(said.contains("holds no PEM certificate"), "{said}");

    // Timeouts out of range, from the environment and from a flag.
    let said = serve_refused(&data, &[], &[("APPRENTICE_SHUTDOWN_GRACE_SECONDS", "7200")]);
    assert!(said.contains("shutdown_grace_seconds"), "{said}");
    let said = serve_refused(&data, &["--request-timeout-seconds", "0"], &[]);
    assert!(said.contains("request_timeout_seconds"), "{said}");
    let said = serve_refused(&data, &["--shutdown-grace-seconds", "soon"], &[]);
    assert!(said.contains("--shutdown-grace-seconds"), "{said}");
}

/// Runs the binary with `args` against `served` and returns its exit status and stdout.
fn cli(served: &Served, args: &[&str], token: &str) -> (bool, String) {
    let output = Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args(args)
        .env("APPRENTICE_SERVER", &served.grpc_url)
        .env("APPRENTICE_TOKEN", token)
        .env("RUST_LOG", "warn")
        .output()
        .expect("the binary runs");
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stdout).trim().to_string(),
    )
}

#[test]
fn the_deployment_commands_check_health_create_a_run_once_and_find_it_by_name() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut served = serve(dir.path());
    let (ok, said) = cli(&served, &["health"], "");
    assert!(ok && said == "serving", "{said}");

    let spec = concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/runs/track-dagger.json");
    let (ok, first) = cli(&served, &["create-run", "--if-absent", spec], ADMIN_TOKEN);
    assert!(ok && first.starts_with("run-"), "{first}");
    let (ok, again) = cli(&served, &["create-run", "--if-absent", spec], ADMIN_TOKEN);
    assert!(ok);
    assert_eq!(again, first, "--if-absent finds the run by name");
    // A worker token may not create runs.
    let (ok, _) = cli(&served, &["create-run", spec], WORKER_TOKEN);
    assert!(!ok);

    signal(&served.child, "TERM");
    let status = served.child.wait().expect("the server exits");
    assert!(status.success());
    // A server that is gone is not healthy.
    let (ok, _) = cli(&served, &["health"], "");
    assert!(!ok);
}

/// Runs `apprentice bench ARGS` as a user would, returning what it printed; the test fails if
/// the benchmark fails.
fn bench(args: &[&str]) -> String {
    let output = Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .arg("bench")
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("the binary runs");
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(
        output.status.success(),
        "bench {args:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    stdout
}

#[test]
fn the_benchmarks_run_end_to_end_at_a_small_size() {
    // The figures are the benchmarks' business; this checks that each still runs and reports.
    let ingest = bench(&["ingest", "--workers", "2", "--steps", "2000"]);
    assert!(ingest.contains("gRPC / direct"), "{ingest}");
    if let Some(url) = test_postgres() {
        // On scratch databases of the test's server: one replica, then two on a run each.
        let ingest = bench(&[
            "ingest",
            "--workers",
            "2",
            "--steps",
            "2000",
            "--database-url",
            &url,
        ]);
        assert!(
            ingest.contains("PostgreSQL, 2 replicas on 2 runs")
                && ingest.contains("database size per million steps"),
            "{ingest}"
        );
    }
    let act = bench(&["act", "--calls", "5"]);
    assert!(act.contains("Act(1024)"), "{act}");
    let scale = bench(&[
        "scale",
        "--steps",
        "20000",
        "--iterations",
        "2",
        "--features",
        "64",
    ]);
    assert!(
        scale.contains("bench-scale-logistic") && scale.contains("bench-scale-ridge"),
        "{scale}"
    );
    let iterations = scale
        .lines()
        .filter(|l| l.trim_start().starts_with("2 ") && l.contains("20000"))
        .count();
    assert_eq!(iterations, 2, "both runs reach |D| = 20000:\n{scale}");
}

#[tokio::test]
async fn a_database_from_a_newer_release_is_refused_and_left_untouched() {
    if crate::common::on_postgres("a_database_from_a_newer_release_is_refused_and_left_untouched") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let mut served = serve(dir.path());
    signal(&served.child, "TERM");
    assert!(wait_exit(&mut served.child).await.success());
    // A newer release's migration, as sqlx records it.
    let path = dir.path().join("apprentice.sqlite");
    let db = rusqlite::Connection::open(&path).expect("open");
    db.execute(
        "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time)
         VALUES (99990101000000, 'from the future', 1, x'00', 0)",
        [],
    )
    .expect("insert");
    drop(db);
    let before = std::fs::read(&path).expect("read");

    let stderr = serve_refused(dir.path(), &[], &[]);
    assert!(
        stderr.contains("schema version 99990101000000")
            && stderr.contains("newer than this apprentice knows"),
        "{stderr}"
    );
    assert_eq!(
        std::fs::read(&path).expect("read"),
        before,
        "nothing was changed"
    );
}
