//! The HTTP API's limits over a real socket, spoken by hand so the test decides what the
//! client sends and when: a body over its route's limit gets 413 before the server reads it
//! (a `Content-Length` that says too much) or as soon as the limit passes (a chunked body); a
//! body that trickles in is cut with 408 after the request timeout; headers must arrive within
//! the header read timeout; and a stuck client holds shutdown no longer than the shutdown grace
//! or the request timeout, whichever ends first.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use apprentice::clock::SystemClock;
use apprentice::server::ServeOptions;
use serde_json::Value;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::common::*;

/// How long the test waits for an answer the server should give at once.
const PROMPT: Duration = Duration::from_secs(5);

/// A response as read off the socket.
#[derive(Debug)]
struct Answer {
    status: u16,
    head: String,
    body: String,
}

impl Answer {
    fn json(&self) -> Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("{e}: {:?}", self.body))
    }
}

async fn spawn(dir: &std::path::Path, configure: impl FnOnce(&mut ServeOptions)) -> TestApp {
    let mut options = test_options(dir);
    configure(&mut options);
    spawn_app_with(options, Arc::new(SystemClock)).await
}

async fn connect(app: &TestApp) -> TcpStream {
    TcpStream::connect(app.server.http_addr)
        .await
        .expect("connect")
}

/// A request head with the admin token; `framing` is the `Content-Length` or
/// `Transfer-Encoding` line.
fn head(method: &str, path: &str, framing: &str) -> String {
    format!(
        "{method} {path} HTTP/1.1\r\nhost: localhost\r\nauthorization: Bearer {ADMIN_TOKEN}\r\n\
         content-type: application/json\r\n{framing}\r\n\r\n"
    )
}

/// Reads one response: its head, then the body its `content-length` gives (or up to the
/// end of the stream). `None` when the server closed the connection without answering.
async fn read_answer(stream: &mut (impl AsyncRead + Unpin)) -> Option<Answer> {
    let mut bytes = Vec::new();
    let mut buf = [0u8; 8192];
    let split = loop {
        if let Some(at) = bytes.windows(4).position(|w| w == b"\r\n\r\n") {
            break at;
        }
        match stream.read(&mut buf).await {
            Ok(0) | Err(_) if bytes.is_empty() => return None,
            Ok(0) | Err(_) => panic!("the stream ended inside a head: {bytes:?}"),
            Ok(n) => bytes.extend_from_slice(&buf[..n]),
        }
    };
    let head = String::from_utf8_lossy(&bytes[..split]).into_owned();
    let mut body = bytes[split + 4..].to_vec();
    let length = head.lines().find_map(|line| {
        let (name, value) = line.split_once(':')?;
        name.eq_ignore_ascii_case("content-length")
            .then(|| value.trim().parse::<usize>().ok())?
    });
    while length.is_none_or(|n| body.len() < n) {
        match stream.read(&mut buf).await {
            Ok(0) | Err(_) => break,
            Ok(n) => body.extend_from_slice(&buf[..n]),
        }
    }
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status in {head:?}"));
    Some(Answer {
        status,
        head,
        body: String::from_utf8_lossy(&body).into_owned(),
    })
}

/// [`read_answer`] within `limit`.
async fn answer_within(stream: &mut (impl AsyncRead + Unpin), limit: Duration) -> Option<Answer> {
    tokio::time::timeout(limit, read_answer(stream))
        .await
        .expect("the server answered (or closed) within the limit")
}

/// Whether the server closes `stream` within `limit` (a read ends or fails).
async fn closed_within(stream: &mut TcpStream, limit: Duration) -> bool {
    let mut buf = [0u8; 1024];
    let read = async {
        loop {
            match stream.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
        }
    };
    tokio::time::timeout(limit, read).await.is_ok()
}

fn assert_json_error(answer: &Answer, status: u16, mentions: &str) {
    assert_eq!(answer.status, status, "{answer:?}");
    assert!(
        answer
            .head
            .to_ascii_lowercase()
            .contains("content-type: application/json"),
        "{answer:?}"
    );
    let error = answer.json();
    assert_eq!(error["field"], Value::Null, "{error}");
    let message = error["error"].as_str().expect("an error message");
    assert!(message.contains(mentions), "{message}");
}

/// Sends `head`, then `chunks` copies of `chunk` as fast as the server takes them, while it
/// reads the answer; returns the answer and how many bytes of the body had been written (to
/// the socket's buffers, at least) when it arrived. The body is never finished: the sender
/// holds the connection open after its last chunk.
async fn answer_during_body(
    app: &TestApp,
    head: String,
    chunk: Vec<u8>,
    chunks: usize,
) -> (Answer, u64) {
    let (mut reader, mut writer) = connect(app).await.into_split();
    let written = Arc::new(AtomicU64::new(0));
    let counter = written.clone();
    let sender = tokio::spawn(async move {
        writer.write_all(head.as_bytes()).await?;
        for _ in 0..chunks {
            writer.write_all(&chunk).await?;
            counter.fetch_add(chunk.len() as u64, Ordering::SeqCst);
        }
        tokio::time::sleep(Duration::from_secs(60)).await;
        Ok::<_, std::io::Error>(writer)
    });
    let answer = answer_within(&mut reader, PROMPT)
        .await
        .expect("an answer while the body was still being sent");
    let sent = written.load(Ordering::SeqCst);
    sender.abort();
    (answer, sent)
}

/// One MiB of body.
const MIB: usize = 1 << 20;

#[tokio::test]
async fn a_content_length_over_the_limit_gets_413_before_the_body_is_sent() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn(dir.path(), |_| {}).await;

    // 300 MiB declared and sent as fast as the server takes it: the answer comes at once,
    // while nearly all of it is unsent (only what the sockets' buffers hold gets written).
    let total = 300 * MIB;
    let request = head(
        "POST",
        "/v1/runs/run-1/datasets",
        &format!("content-length: {total}"),
    );
    let (answer, sent) = answer_during_body(&app, request, vec![b' '; MIB], 300).await;
    eprintln!("413 for a declared {total} bytes after {sent} of them were written");
    assert_json_error(&answer, 413, &(256usize << 20).to_string());
    assert!(sent < (total / 10) as u64, "{sent} bytes written first");

    // Label submissions are held to the small limit, 2 MiB: 3 MB declared, nothing sent.
    let mut stream = connect(&app).await;
    let request = head("POST", "/v1/runs/run-1/labels", "content-length: 3000000");
    stream.write_all(request.as_bytes()).await.expect("write");
    let answer = answer_within(&mut stream, PROMPT).await.expect("an answer");
    assert_json_error(&answer, 413, &(2usize << 20).to_string());

    // The same 3 MB is within the datasets' limit: a dataset padded past 2 MiB is stored.
    let run = create_run(&app, continuous_spec(3, 100, 1)).await;
    let mut upload = serde_json::json!({
        "name": "demos",
        "kind": "expert",
        "transitions": [{"episode": 0, "t": 0, "observation": [0.1, 0.2, 0.3],
                         "action": {"continuous": [0.1, 0.5]}}],
    })
    .to_string();
    upload.push_str(&" ".repeat(3_000_000));
    let created = http()
        .post(format!(
            "{}/v1/runs/{}/datasets",
            app.server.http_url(),
            run.id
        ))
        .header("content-type", "application/json")
        .body(upload)
        .send()
        .await
        .expect("upload");
    assert_eq!(created.status(), 201, "{:?}", created.text().await);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_chunked_body_past_the_limit_gets_413_as_soon_as_it_passes() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn(dir.path(), |_| {}).await;
    // Up to 300 chunks of 1 MiB against a 2 MiB limit, and no last chunk: a server that
    // waited for the end of the body would never answer.
    let request = head(
        "POST",
        "/v1/runs/run-1/labels",
        "transfer-encoding: chunked",
    );
    let mut chunk = format!("{MIB:x}\r\n").into_bytes();
    chunk.extend(std::iter::repeat_n(b' ', MIB));
    chunk.extend_from_slice(b"\r\n");
    let (answer, sent) = answer_during_body(&app, request, chunk, 300).await;
    eprintln!("413 for a chunked body past 2 MiB after {sent} bytes were written");
    assert_json_error(&answer, 413, &(2usize << 20).to_string());
    assert!(sent < 30 * MIB as u64, "{sent} bytes written first");
    app.server.shutdown().await.expect("clean shutdown");
}

/// Opens a connection, proves it is being served (a `GET /healthz` on it), then starts a
/// `POST /v1/runs` that declares 5,000 bytes and sends 9.
async fn stuck_request(app: &TestApp) -> TcpStream {
    let mut stream = connect(app).await;
    let probe = "GET /healthz HTTP/1.1\r\nhost: localhost\r\n\r\n";
    stream.write_all(probe.as_bytes()).await.expect("write");
    let answer = answer_within(&mut stream, PROMPT).await.expect("an answer");
    assert_eq!(answer.status, 200, "{answer:?}");
    let request = head("POST", "/v1/runs", "content-length: 5000");
    stream.write_all(request.as_bytes()).await.expect("write");
    stream.write_all(b"{\"name\": ").await.expect("write");
    // Lets the server read the head and start waiting for the body.
    tokio::time::sleep(Duration::from_millis(200)).await;
    stream
}

#[tokio::test]
async fn a_trickling_body_is_cut_with_408_after_the_request_timeout() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn(dir.path(), |o| o.request_timeout = Duration::from_secs(1)).await;
    let started = Instant::now();
    let mut stream = stuck_request(&app).await;
    let answer = answer_within(&mut stream, PROMPT).await.expect("an answer");
    assert!(started.elapsed() >= Duration::from_secs(1), "{answer:?}");
    assert_json_error(&answer, 408, "1s");
    assert!(
        closed_within(&mut stream, PROMPT).await,
        "the connection is closed"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn headers_must_arrive_within_the_header_read_timeout() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn(dir.path(), |o| {
        o.header_read_timeout = Duration::from_millis(500)
    })
    .await;
    let mut stream = connect(&app).await;
    stream
        .write_all(b"GET /healthz HTTP/1.1\r\nhost: loc")
        .await
        .expect("write");
    let started = Instant::now();
    assert!(
        closed_within(&mut stream, PROMPT).await,
        "a client that stops inside its headers is cut off"
    );
    assert!(started.elapsed() >= Duration::from_millis(400));
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_stuck_client_holds_shutdown_no_longer_than_the_grace() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn(dir.path(), |o| {
        o.shutdown_grace = Duration::from_secs(1);
        o.request_timeout = Duration::from_secs(600);
    })
    .await;
    let mut stream = stuck_request(&app).await;
    let started = Instant::now();
    tokio::time::timeout(Duration::from_secs(8), app.server.shutdown())
        .await
        .expect("shutdown ends soon after the grace")
        .expect("clean shutdown");
    let took = started.elapsed();
    eprintln!("shutdown with a stuck client and a 1 s grace took {took:?}");
    assert!(
        took >= Duration::from_millis(900),
        "the grace was given: {took:?}"
    );
    assert!(took < Duration::from_secs(5), "{took:?}");
    // The stuck request got no answer: its connection was closed.
    let mut buf = [0u8; 64];
    let read = tokio::time::timeout(PROMPT, stream.read(&mut buf))
        .await
        .expect("the connection is closed");
    assert!(matches!(read, Ok(0) | Err(_)), "{read:?}");
}

#[tokio::test]
async fn a_stuck_client_holds_shutdown_no_longer_than_the_request_timeout() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn(dir.path(), |o| {
        o.shutdown_grace = Duration::from_secs(600);
        o.request_timeout = Duration::from_secs(1);
    })
    .await;
    let mut stream = stuck_request(&app).await;
    let started = Instant::now();
    let server = tokio::spawn(app.server.shutdown());
    let answer = answer_within(&mut stream, PROMPT).await.expect("an answer");
    assert_json_error(&answer, 408, "1s");
    tokio::time::timeout(Duration::from_secs(8), server)
        .await
        .expect("shutdown ends once the request is cut")
        .expect("the shutdown task")
        .expect("clean shutdown");
    let took = started.elapsed();
    eprintln!("shutdown with a stuck client and a 1 s request timeout took {took:?}");
    assert!(took < Duration::from_secs(5), "{took:?}");
}
