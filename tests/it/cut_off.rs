//! A replica cut off from its PostgreSQL database by a silent partition (a proxy that
//! forwards nothing either way, sockets left open: no reset, no close) answers its streams
//! within the call deadline, says NOT_SERVING, refuses stale reads, and leaves no lock held
//! for the healthy replicas: PostgreSQL ends the transaction it left open (or the healthy
//! replica ends the backend of a COPY it left waiting for its rows). After the heal
//! every acked step is stored once.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tonic_health::pb::health_check_response::ServingStatus;

use crate::common::*;
use crate::labeling::{human_spec, lease, request_ids, unlabeled};

/// The default call deadline (`store/deadline.rs`), and what an answer may take beyond it on
/// this shared, noisy machine.
const DEADLINE: Duration = Duration::from_secs(5);
const SLACK: Duration = Duration::from_secs(2);

/// A TCP proxy between one replica and PostgreSQL that can be switched to forward nothing:
/// bytes read while cut are dropped and nothing more is read, so the replica's sockets stay
/// open and silent, as in a network partition. Healing resets every connection it carried.
struct BlackHole {
    addr: SocketAddr,
    state: Arc<HoleState>,
}

#[derive(Default)]
struct HoleState {
    cut: AtomicBool,
    /// Bumped by each heal: the connections of an older generation are closed.
    generation: AtomicU64,
    /// Cut as soon as the replica sends these bytes (after forwarding them).
    cut_on: Mutex<Option<Vec<u8>>>,
    cut_at: Mutex<Option<Instant>>,
    /// The proxy's own ports towards PostgreSQL: how the test tells the cut replica's
    /// backends in `pg_stat_activity`.
    upstream_ports: Mutex<Vec<u16>>,
}

impl BlackHole {
    async fn start(upstream: SocketAddr) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("address");
        let state = Arc::new(HoleState::default());
        let accepting = state.clone();
        tokio::spawn(async move {
            while let Ok((client, _)) = listener.accept().await {
                let state = accepting.clone();
                tokio::spawn(async move {
                    let Ok(server) = TcpStream::connect(upstream).await else {
                        return;
                    };
                    if let Ok(local) = server.local_addr() {
                        state
                            .upstream_ports
                            .lock()
                            .expect("ports")
                            .push(local.port());
                    }
                    let generation = state.generation.load(Ordering::SeqCst);
                    let (client_read, client_write) = client.into_split();
                    let (server_read, server_write) = server.into_split();
                    tokio::spawn(pump(
                        client_read,
                        server_write,
                        state.clone(),
                        generation,
                        true,
                    ));
                    tokio::spawn(pump(server_read, client_write, state, generation, false));
                });
            }
        });
        BlackHole { addr, state }
    }

    /// Cuts now: every connection goes silent.
    fn cut(&self) {
        *self.state.cut_at.lock().expect("cut") = Some(Instant::now());
        self.state.cut.store(true, Ordering::SeqCst);
    }

    /// Cuts once the replica sends `pattern` (a statement's text).
    fn cut_on(&self, pattern: &str) {
        *self.state.cut_on.lock().expect("pattern") = Some(pattern.as_bytes().to_vec());
    }

    fn cut_at(&self) -> Option<Instant> {
        *self.state.cut_at.lock().expect("cut")
    }

    /// Ends the partition by resetting every connection it held.
    fn heal(&self) {
        self.state.cut.store(false, Ordering::SeqCst);
        *self.state.cut_on.lock().expect("pattern") = None;
        self.state.generation.fetch_add(1, Ordering::SeqCst);
    }

    fn upstream_ports(&self) -> Vec<i32> {
        let ports = self.state.upstream_ports.lock().expect("ports");
        ports.iter().map(|&p| i32::from(p)).collect()
    }
}

/// Copies `from` to `to` until either closes, the proxy cuts (then it goes silent until the
/// heal closes it) or a heal ends its generation.
async fn pump(
    mut from: OwnedReadHalf,
    mut to: OwnedWriteHalf,
    state: Arc<HoleState>,
    generation: u64,
    from_replica: bool,
) {
    let healed = || async {
        while state.generation.load(Ordering::SeqCst) == generation {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    };
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        if state.cut.load(Ordering::SeqCst) {
            healed().await;
            return;
        }
        let n = tokio::select! {
            read = from.read(&mut buf) => match read {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            },
            _ = healed() => return,
        };
        if state.cut.load(Ordering::SeqCst) {
            // Read during the cut: lost, as a partition loses it.
            continue;
        }
        let trigger = from_replica
            && state
                .cut_on
                .lock()
                .expect("pattern")
                .as_ref()
                .is_some_and(|p| buf[..n].windows(p.len()).any(|w| w == p.as_slice()));
        if to.write_all(&buf[..n]).await.is_err() {
            return;
        }
        if trigger {
            state.cut.store(true, Ordering::SeqCst);
            *state.cut_at.lock().expect("cut") = Some(Instant::now());
        }
    }
}

/// `host:port` of a `postgres://user@host:port/db` URL, and the URL through `proxy`.
fn through(url: &str, proxy: SocketAddr) -> (SocketAddr, String) {
    let (scheme, rest) = url.split_once("://").expect("a URL");
    let (user, rest) = rest.rsplit_once('@').map_or(("", rest), |(u, r)| (u, r));
    let (authority, path) = rest.split_once('/').expect("a database");
    let upstream = authority
        .replace("localhost", "127.0.0.1")
        .parse()
        .expect("host:port");
    let at = if user.is_empty() { "" } else { "@" };
    (upstream, format!("{scheme}://{user}{at}{proxy}/{path}"))
}

async fn health(app: &TestApp) -> i32 {
    let mut health = tonic_health::pb::health_client::HealthClient::new(app.channel.clone());
    health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("health answers without the database")
        .into_inner()
        .status
}

/// The advisory and row locks held by the cut replica's backends, and their states.
async fn held_by(pool: &sqlx::PgPool, ports: &[i32]) -> (i64, Vec<String>) {
    let locks: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid
         WHERE l.granted AND l.locktype IN ('advisory', 'transactionid')
           AND a.client_port = ANY($1)",
    )
    .bind(ports)
    .fetch_one(pool)
    .await
    .expect("pg_locks");
    let states: Vec<String> = sqlx::query_scalar(
        "SELECT COALESCE(state, '') FROM pg_stat_activity WHERE client_port = ANY($1)",
    )
    .bind(ports)
    .fetch_all(pool)
    .await
    .expect("pg_stat_activity");
    (locks, states)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_replica_cut_off_from_its_database_answers_within_the_deadline_and_holds_no_lock() {
    let dir = tempfile::tempdir().expect("temp dir");
    let Some(url) = database_url_for(dir.path()) else {
        eprintln!("a_replica_cut_off: skipped: needs PostgreSQL (APPRENTICE_TEST_POSTGRES)");
        return;
    };
    // B reaches the database directly; A through the proxy.
    let mut options = test_options(&dir.path().join("b"));
    options.database_url = Some(url.parse().expect("a URL"));
    let healthy = spawn_app_with(options, Arc::new(apprentice::clock::SystemClock)).await;
    let (upstream, _) = through(&url, "127.0.0.1:1".parse().expect("addr"));
    let hole = BlackHole::start(upstream).await;
    let mut options = test_options(&dir.path().join("a"));
    options.database_url = Some(through(&url, hole.addr).1.parse().expect("a URL"));
    let cut = spawn_app_with(options, Arc::new(apprentice::clock::SystemClock)).await;
    let observer = sqlx::PgPool::connect(&url)
        .await
        .expect("the test reaches PostgreSQL");

    let run = create_run(&healthy, human_spec(1_000_000, 1)).await;
    let on_healthy = open_session(&healthy, &run.id).await;
    let acked = stream(
        &healthy,
        vec![batch(&on_healthy.session_id, 1, unlabeled(1, 0, 200))],
    )
    .await;
    assert!(acked[0].is_ok(), "{acked:?}");
    let mut acked_steps = 200u64;

    // A's first group commit: the proxy forwards its COPY of the steps, then goes silent, so
    // A's backend waits for the COPY's rows holding the run's advisory lock (neither idle in
    // transaction nor a statement PostgreSQL's timeouts end).
    let on_cut = open_session(&cut, &run.id).await;
    let others: Vec<_> = [
        open_session(&cut, &run.id).await,
        open_session(&cut, &run.id).await,
    ]
    .into_iter()
    .map(|s| s.session_id)
    .collect();
    hole.cut_on("COPY steps");
    let sent = Instant::now();
    let first = {
        let app_channel = cut.channel.clone();
        let session = on_cut.session_id.clone();
        tokio::spawn(async move {
            let mut rollouts = apprentice::proto::rollouts_client::RolloutsClient::new(app_channel);
            let outbound = tokio_stream::iter(vec![batch(&session, 1, unlabeled(2, 0, 4000))]);
            let reply = match rollouts.stream_steps(outbound).await {
                Ok(response) => response.into_inner().message().await,
                Err(status) => Err(status),
            };
            (reply, sent.elapsed())
        })
    };
    let cut_at = loop {
        if let Some(at) = hole.cut_at() {
            break at;
        }
        assert!(
            sent.elapsed() < Duration::from_secs(10),
            "A's commit reached the proxy"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    // Batches that queue behind the stalled group are answered too, not left waiting.
    let queued: Vec<_> = others
        .iter()
        .enumerate()
        .map(|(k, session)| {
            let app_channel = cut.channel.clone();
            let steps = unlabeled(3 + k as u64, 0, 50);
            let session = session.clone();
            tokio::spawn(async move {
                let mut rollouts =
                    apprentice::proto::rollouts_client::RolloutsClient::new(app_channel);
                let started = Instant::now();
                let outbound = tokio_stream::iter(vec![batch(&session, 1, steps)]);
                let reply = match rollouts.stream_steps(outbound).await {
                    Ok(response) => response.into_inner().message().await,
                    Err(status) => Err(status),
                };
                (reply, started.elapsed())
            })
        })
        .collect();

    // A's lock is held until the healthy replica's group, waiting for it, finds A's COPY
    // stalled on its client and ends A's backend: about a second.
    let ports = hole.upstream_ports();
    let (locks_at_cut, states) = held_by(&observer, &ports).await;
    assert!(
        locks_at_cut > 0,
        "the cut caught A inside its transaction (locks held: {locks_at_cut}, states {states:?})"
    );
    // Meanwhile the healthy replica ingests: its batch waits for the lock at most until then.
    let started = Instant::now();
    let replies = stream(
        &healthy,
        vec![batch(&on_healthy.session_id, 2, unlabeled(1, 200, 100))],
    )
    .await;
    let healthy_wait = started.elapsed();
    let ack = replies[0].as_ref().expect("the healthy replica acks");
    assert_eq!(ack.committed_steps, 100);
    acked_steps += 100;
    assert!(
        healthy_wait < DEADLINE,
        "the healthy replica's batch waited {healthy_wait:?} for the lost replica's lock"
    );
    let released = loop {
        let (locks, states) = held_by(&observer, &ports).await;
        if locks == 0 {
            break cut_at.elapsed();
        }
        assert!(
            cut_at.elapsed() < DEADLINE + SLACK,
            "A's locks ({locks}) held {:?} after the cut (states {states:?})",
            cut_at.elapsed()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    // And labels: a lease and a submission through the healthy replica.
    let base = healthy.server.http_url();
    let leased = lease(&base, &run.id, "ann", 20, 60).await;
    let ids = request_ids(&leased);
    assert!(!ids.is_empty(), "{leased}");
    let labels: Vec<serde_json::Value> = ids
        .iter()
        .map(|id| serde_json::json!({"request_id": id, "action": {"continuous": [0.0, 0.5]}}))
        .collect();
    let submitted = http()
        .post(format!("{base}/v1/runs/{}/labels", run.id))
        .json(&serde_json::json!({"lease_id": leased["lease_id"], "labeler": "ann", "labels": labels}))
        .send()
        .await
        .expect("an answer");
    assert_eq!(submitted.status(), reqwest::StatusCode::OK);

    // The cut replica: its stream answered UNAVAILABLE within the deadline, the queued ones
    // too, and it says NOT_SERVING and refuses to answer GetRun from memory.
    let (reply, waited) = first.await.expect("the stream task");
    let status = reply.expect_err("no ack while cut off");
    assert_eq!(status.code(), tonic::Code::Unavailable, "{status:?}");
    assert!(waited < DEADLINE + SLACK, "the stream waited {waited:?}");
    for task in queued {
        let (reply, waited) = task.await.expect("the stream task");
        let status = reply.expect_err("no ack while cut off");
        assert_eq!(status.code(), tonic::Code::Unavailable, "{status:?}");
        assert!(
            waited < DEADLINE + SLACK,
            "a queued batch waited {waited:?}"
        );
    }
    let not_serving = loop {
        if health(&cut).await == ServingStatus::NotServing as i32 {
            break cut_at.elapsed();
        }
        assert!(
            cut_at.elapsed() < DEADLINE + SLACK,
            "NOT_SERVING within the deadline"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let stale = cut
        .runs()
        .get_run(apprentice::proto::GetRunRequest {
            run_id: run.id.clone(),
        })
        .await
        .expect_err("no answer from memory while cut off");
    assert_eq!(stale.code(), tonic::Code::Unavailable, "{stale:?}");
    assert!(stale.message().contains("stale"), "{stale:?}");
    eprintln!(
        "cut off: stream answered in {waited:?}, NOT_SERVING {not_serving:?} and locks released {released:?} after the cut; the healthy replica's batch waited {healthy_wait:?}"
    );

    // Healed (the proxy resets what it held): A serves again, and the batch it refused is
    // acked once when resent.
    hole.heal();
    let healed = Instant::now();
    while health(&cut).await != ServingStatus::Serving as i32 {
        assert!(
            healed.elapsed() < Duration::from_secs(30),
            "A recovers by itself"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let resent = loop {
        match stream(
            &cut,
            vec![batch(&on_cut.session_id, 1, unlabeled(2, 0, 4000))],
        )
        .await
        .remove(0)
        {
            Ok(ack) => break ack,
            Err(status) if status.code() == tonic::Code::Unavailable => {
                assert!(healed.elapsed() < Duration::from_secs(30), "{status:?}");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(status) => panic!("{status:?}"),
        }
    };
    assert_eq!(resent.committed_steps, 4000);
    assert!(!resent.duplicate, "the cut batch was never committed");
    acked_steps += 4000;
    let stored: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM steps WHERE run_key = (SELECT key FROM runs WHERE id = $1)",
    )
    .bind(&run.id)
    .fetch_one(&observer)
    .await
    .expect("count");
    assert_eq!(stored as u64, acked_steps, "every acked step stored, once");
    observer.close().await;
    cut.server.shutdown().await.expect("clean shutdown");
    healthy.server.shutdown().await.expect("clean shutdown");
}

/// Whether `app`'s `/metrics` says it trains `run_id` (`apprentice_trainer_lease{run=…} 1`),
/// and under which replica name.
async fn trains(app: &TestApp, run_id: &str) -> Option<String> {
    let answer = http()
        .get(format!("{}/metrics", app.server.http_url()))
        .send()
        .await
        .expect("/metrics answers, also cut off from the database");
    assert_eq!(answer.status(), reqwest::StatusCode::OK);
    let text = answer.text().await.expect("the metrics' text");
    let run = format!("run=\"{run_id}\"");
    text.lines()
        .filter(|line| line.starts_with("apprentice_trainer_lease{") && line.contains(&run))
        .find(|line| line.ends_with(" 1"))
        .and_then(|line| line.split("replica=\"").nth(1))
        .and_then(|rest| rest.split('"').next())
        .map(str::to_string)
}

/// The live holder of the run's trainer lease, as the database has it.
async fn holder(pool: &sqlx::PgPool, run_id: &str) -> Option<String> {
    sqlx::query_scalar(
        "SELECT holder FROM trainer_leases
         WHERE run_key = (SELECT key FROM runs WHERE id = $1) AND expires_at > now()",
    )
    .bind(run_id)
    .fetch_optional(pool)
    .await
    .expect("read the lease")
}

/// The takeover bound of README's "Sizing" and leases.rs: a holder that loses its database
/// stops before its lease (10 s) can run out, and another replica trains the run within the
/// lease and one claim interval (2 s) of the holder's last renewal.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_lease_holder_cut_off_from_its_database_stops_within_its_lease_and_another_replica_takes_the_run(
) {
    const TTL: Duration = Duration::from_secs(10);
    const CLAIM_INTERVAL: Duration = Duration::from_secs(2);
    let dir = tempfile::tempdir().expect("temp dir");
    let Some(url) = database_url_for(dir.path()) else {
        eprintln!("a_lease_holder_cut_off: skipped: needs PostgreSQL (APPRENTICE_TEST_POSTGRES)");
        return;
    };
    let observer = sqlx::PgPool::connect(&url)
        .await
        .expect("the test reaches PostgreSQL");
    // A, through the proxy, starts alone and takes the run's lease.
    let (upstream, _) = through(&url, "127.0.0.1:1".parse().expect("addr"));
    let hole = BlackHole::start(upstream).await;
    let mut options = test_options(&dir.path().join("a"));
    options.database_url = Some(through(&url, hole.addr).1.parse().expect("a URL"));
    let cut = spawn_app_with(options, Arc::new(apprentice::clock::SystemClock)).await;
    let run = create_run(&cut, human_spec(1_000_000, 1)).await;
    let started = Instant::now();
    let name_of_a = loop {
        if let Some(name) = trains(&cut, &run.id).await {
            break name;
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "A takes the lease"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(
        holder(&observer, &run.id).await.as_deref(),
        Some(&*name_of_a)
    );
    // B, on the database directly, joins: one run for two replicas, so A keeps it.
    let mut options = test_options(&dir.path().join("b"));
    options.database_url = Some(url.parse().expect("a URL"));
    let other = spawn_app_with(options, Arc::new(apprentice::clock::SystemClock)).await;
    tokio::time::sleep(CLAIM_INTERVAL * 2).await;
    assert_eq!(
        holder(&observer, &run.id).await.as_deref(),
        Some(&*name_of_a)
    );

    hole.cut();
    let cut_at = Instant::now();
    let (mut stopped, mut taken) = (None, None);
    while stopped.is_none() || taken.is_none() {
        if stopped.is_none() && trains(&cut, &run.id).await.is_none() {
            stopped = Some(cut_at.elapsed());
        }
        if taken.is_none() {
            if let Some(name) = trains(&other, &run.id).await {
                assert_ne!(name, name_of_a);
                assert!(
                    stopped.is_some(),
                    "B trains the run only after A stopped ({:?} after the cut)",
                    cut_at.elapsed()
                );
                taken = Some(cut_at.elapsed());
            }
        }
        assert!(
            cut_at.elapsed() < TTL + CLAIM_INTERVAL + Duration::from_secs(3),
            "A stopped {stopped:?}, B took the run {taken:?} after the cut"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (stopped, taken) = (stopped.unwrap_or_default(), taken.unwrap_or_default());
    assert!(
        stopped < TTL,
        "A stopped {stopped:?} after the cut, within its lease"
    );
    eprintln!("lease holder cut off: it stopped {stopped:?} after the cut, the other replica trained the run {taken:?} after it");
    let held_by_b = holder(&observer, &run.id).await;
    assert!(
        held_by_b.as_deref().is_some_and(|h| h != name_of_a),
        "{held_by_b:?}"
    );
    hole.heal();
    observer.close().await;
    other.server.shutdown().await.expect("clean shutdown");
    cut.server.shutdown().await.expect("clean shutdown");
}
