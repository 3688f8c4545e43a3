//! Several replicas on one PostgreSQL database: `apprentice serve` processes of the real
//! binary started on one data folder, which the suite maps to one database of its
//! PostgreSQL server (`common::database_url_for`). They run only when the suite runs on
//! PostgreSQL (`APPRENTICE_TEST_POSTGRES`, which `.ci/run` sets for its second pass) and say
//! they are skipped otherwise.
//!
//! Bounds: a replica follows the others every 0.5 s (`service::follow`), and a dead holder's
//! trainer lease is taken over within 12 s (`service::leases`); the tests allow several times
//! that.

use std::collections::HashSet;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use crate::common::*;
use crate::labeling::{human_spec, lease, request_ids, unlabeled};
use crate::lifecycle::track_spec;
use crate::process::{client, serve, signal, wait_exit, Served};
use apprentice::proto as pb;
use apprentice::store::{DatabaseUrl, Durability, NewVersion, Store, StoreError};
use apprentice::worker::{self, WorkerOptions, WorkerStats};

fn replicas_enabled(test: &str) -> bool {
    let on = test_postgres().is_some();
    if !on {
        eprintln!("{test}: skipped: replicas need a PostgreSQL server (APPRENTICE_TEST_POSTGRES)");
    }
    on
}

/// The database the replicas of `dir` share, as a pool of the test's own.
async fn shared_database(dir: &std::path::Path) -> sqlx::PgPool {
    let url = database_url_for(dir).expect("on PostgreSQL");
    sqlx::PgPool::connect(&url).await.expect("connect")
}

async fn create(url: &str, spec: pb::RunSpec) -> pb::Run {
    let (mut runs, _) = client(url).await;
    runs.create_run(pb::CreateRunRequest {
        spec: Some(spec),
        if_absent: false,
    })
    .await
    .expect("create")
    .into_inner()
}

async fn get_run_at(url: &str, run_id: &str) -> pb::Run {
    let (mut runs, _) = client(url).await;
    runs.get_run(pb::GetRunRequest {
        run_id: run_id.to_string(),
    })
    .await
    .expect("get run")
    .into_inner()
}

/// Polls `what` every 100 ms until it gives a value, for at most `bound`.
async fn within<T, F, Fut>(bound: Duration, what: &str, mut probe: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let start = Instant::now();
    loop {
        if let Some(value) = probe().await {
            return value;
        }
        assert!(start.elapsed() < bound, "{what} within {bound:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Which replica holds the run's trainer lease, by its process id.
async fn lease_holder(db: &sqlx::PgPool, run_key: i64) -> Option<u32> {
    let holder: Option<String> = sqlx::query_scalar(
        "SELECT holder FROM trainer_leases WHERE run_key = $1 AND expires_at > now()",
    )
    .bind(run_key)
    .fetch_optional(db)
    .await
    .expect("read the leases");
    holder.and_then(|h| h.split('/').nth(1).and_then(|pid| pid.parse().ok()))
}

async fn run_key(db: &sqlx::PgPool, run_id: &str) -> i64 {
    sqlx::query_scalar("SELECT key FROM runs WHERE id = $1")
        .bind(run_id)
        .fetch_one(db)
        .await
        .expect("the run is stored")
}

fn workers_at(servers: String, run_id: &str, workers: usize) -> WorkerOptions {
    WorkerOptions {
        server: servers,
        run_id: run_id.to_string(),
        env: None,
        workers,
        batch_steps: 20,
        name: "replicas".into(),
        token: Some(WORKER_TOKEN.into()),
        tls: Default::default(),
    }
}

/// What the database and the replicas' batch counters say of a run's sessions, for a failure
/// message: each session's last sequence, the digests and steps it holds.
async fn stored_per_session(db: &sqlx::PgPool, run_id: &str, replicas: &[&Served]) -> String {
    let rows: Vec<(i64, i64, i64, i64)> = sqlx::query_as(
        "SELECT s.key, s.last_sequence,
                (SELECT COUNT(*) FROM batch_digests d WHERE d.session_key = s.key),
                (SELECT COUNT(*) FROM steps t WHERE t.session_key = s.key)
         FROM sessions s JOIN runs r ON r.key = s.run_key WHERE r.id = $1 ORDER BY s.key",
    )
    .bind(run_id)
    .fetch_all(db)
    .await
    .expect("read the sessions");
    let mut why = format!("sessions (key, last_sequence, digests, steps): {rows:?}");
    for replica in replicas {
        let text = metrics_text(replica).await;
        let batches: Vec<&str> = text
            .lines()
            .filter(|line| line.starts_with("apprentice_batches_total{"))
            .collect();
        why.push_str(&format!("; replica {}: {batches:?}", replica.child.id()));
    }
    why
}

async fn stop(mut served: Served) {
    signal(&served.child, "TERM");
    assert!(wait_exit(&mut served.child).await.success());
}

#[tokio::test]
async fn a_worker_fails_over_to_a_live_replica_and_every_acked_step_is_stored_once() {
    if !replicas_enabled("a_worker_fails_over_to_a_live_replica") {
        return;
    }
    init_logs();
    let dir = tempfile::tempdir().expect("temp dir");
    let mut first = serve(dir.path());
    let second = serve(dir.path());
    let third = serve(dir.path());
    let run = create(&first.grpc_url, track_spec(pb::Algorithm::Dagger, 3)).await;

    let stats = Arc::new(WorkerStats::default());
    let servers = format!("{},{},{}", first.grpc_url, second.grpc_url, third.grpc_url);
    let workers = tokio::spawn(worker::run_workers(
        workers_at(servers, &run.id, 2),
        CancellationToken::new(),
        stats.clone(),
    ));
    // The workers pick the first address; kill that replica mid-iteration 1.
    within(Duration::from_secs(60), "steps acked", || {
        let n = stats.steps.load(Ordering::Relaxed);
        async move { (n >= 100).then_some(()) }
    })
    .await;
    signal(&first.child, "KILL");
    assert!(!wait_exit(&mut first.child).await.success());
    let acked_before = stats.steps.load(Ordering::Relaxed);

    tokio::time::timeout(Duration::from_secs(300), workers)
        .await
        .expect("the workers finish within the guard time")
        .expect("workers joined")
        .expect("the workers finished the run on the other replicas");
    // The last replica standing serves the finished run as the trainer left it in the
    // database (at most a follow interval later).
    let finished = within(
        Duration::from_secs(10),
        "the finished run on the last replica",
        || {
            let url = third.grpc_url.clone();
            let id = run.id.clone();
            async move {
                let run = get_run_at(&url, &id).await;
                (run.status == pb::RunStatus::Completed as i32 && run.policy_version == 4)
                    .then_some(run)
            }
        },
    )
    .await;
    assert_eq!(finished.iterations.len(), 3);
    assert!(stats.reconnects.load(Ordering::Relaxed) >= 1);
    assert!(stats.steps.load(Ordering::Relaxed) > acked_before);
    // Every acked step is stored, none twice.
    let db = shared_database(dir.path()).await;
    let stored: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE run_key = $1")
        .bind(run_key(&db, &run.id).await)
        .fetch_one(&db)
        .await
        .expect("count");
    if stored as u64 != stats.steps.load(Ordering::Relaxed) {
        let why = stored_per_session(&db, &run.id, &[&second, &third]).await;
        panic!(
            "{stored} steps stored, {} acked ({} batches resent): {why}",
            stats.steps.load(Ordering::Relaxed),
            stats.resent_batches.load(Ordering::Relaxed)
        );
    }
    assert_eq!(finished.steps, stats.steps.load(Ordering::Relaxed));
    stop(second).await;
    stop(third).await;
}

#[tokio::test]
async fn the_trainer_lease_moves_when_its_replica_dies_and_the_run_goes_on() {
    if !replicas_enabled("the_trainer_lease_moves") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let mut replicas = vec![serve(dir.path()), serve(dir.path())];
    let run = create(&replicas[0].grpc_url, track_spec(pb::Algorithm::Dagger, 3)).await;
    let db = shared_database(dir.path()).await;
    let key = run_key(&db, &run.id).await;
    let holder = within(Duration::from_secs(30), "a replica takes the lease", || {
        let db = db.clone();
        async move { lease_holder(&db, key).await }
    })
    .await;
    let dead = replicas
        .iter()
        .position(|r| r.child.id() == holder)
        .expect("the holder is one of the replicas");
    let mut killed = replicas.remove(dead);
    signal(&killed.child, "KILL");
    let killed_at = Instant::now();
    assert!(!wait_exit(&mut killed.child).await.success());
    let survivor = replicas.pop().expect("one left");

    let taker = within(
        Duration::from_secs(45),
        "the other replica takes the lease over",
        || {
            let db = db.clone();
            async move { lease_holder(&db, key).await.filter(|&h| h != holder) }
        },
    )
    .await;
    assert_eq!(taker, survivor.child.id());
    eprintln!(
        "the trainer lease moved {:.1} s after its holder was killed",
        killed_at.elapsed().as_secs_f64()
    );

    // The survivor trains the run to the end.
    let stats = Arc::new(WorkerStats::default());
    tokio::time::timeout(
        Duration::from_secs(300),
        worker::run_workers(
            workers_at(survivor.grpc_url.clone(), &run.id, 2),
            CancellationToken::new(),
            stats,
        ),
    )
    .await
    .expect("the workers finish within the guard time")
    .expect("the run completes on the survivor");
    let finished = get_run_at(&survivor.grpc_url, &run.id).await;
    assert_eq!(finished.status, pb::RunStatus::Completed as i32);
    assert_eq!(finished.policy_version, 4);
    stop(survivor).await;
}

#[tokio::test]
async fn labelers_on_two_replicas_never_get_the_same_request() {
    if !replicas_enabled("labelers_on_two_replicas") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let replicas = [serve(dir.path()), serve(dir.path())];
    let run = create(&replicas[0].grpc_url, human_spec(1000, 1)).await;
    let (_, mut rollouts) = client(&replicas[0].grpc_url).await;
    let session = rollouts
        .open_session(pb::OpenSessionRequest {
            run_id: run.id.clone(),
            worker: "replicas".into(),
            session_id: String::new(),
        })
        .await
        .expect("open")
        .into_inner();
    let batches: Vec<_> = (0..4)
        .map(|k| {
            batch(
                &session.session_id,
                k + 1,
                unlabeled(1, k as u32 * 100, 100),
            )
        })
        .collect();
    let mut acks = rollouts
        .stream_steps(tokio_stream::iter(batches))
        .await
        .expect("stream")
        .into_inner();
    for _ in 0..4 {
        assert_eq!(
            acks.message()
                .await
                .expect("healthy")
                .expect("ack")
                .committed_steps,
            100
        );
    }

    let mut labelers = tokio::task::JoinSet::new();
    for k in 0..8 {
        let base = replicas[k % 2].http_url.clone();
        let run_id = run.id.clone();
        labelers.spawn(async move {
            let mut mine = Vec::new();
            loop {
                let ids =
                    request_ids(&lease(&base, &run_id, &format!("labeler-{k}"), 7, 300).await);
                if ids.is_empty() {
                    return mine;
                }
                mine.extend(ids);
            }
        });
    }
    let mut seen = HashSet::new();
    while let Some(joined) = labelers.join_next().await {
        for id in joined.expect("labeler") {
            assert!(seen.insert(id), "request {id} was handed out twice");
        }
    }
    assert_eq!(seen.len(), 400, "every request was leased exactly once");
    for replica in replicas {
        stop(replica).await;
    }
}

#[tokio::test]
async fn watchers_on_another_replica_see_each_new_version() {
    if !replicas_enabled("watchers_on_another_replica") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let first = serve(dir.path());
    let second = serve(dir.path());
    let run = create(&first.grpc_url, track_spec(pb::Algorithm::Dagger, 3)).await;
    // The second replica learns of the run from the database.
    within(
        Duration::from_secs(10),
        "the run on the other replica",
        || {
            let url = second.grpc_url.clone();
            let id = run.id.clone();
            async move {
                let (mut runs, _) = client(&url).await;
                runs.get_run(pb::GetRunRequest { run_id: id }).await.ok()
            }
        },
    )
    .await;
    let channel =
        apprentice::worker::channel(&second.grpc_url, Some(ADMIN_TOKEN)).expect("a valid URL");
    let mut policies = pb::policies_client::PoliciesClient::new(channel);
    let mut updates = policies
        .watch_policy(pb::WatchPolicyRequest {
            run_id: run.id.clone(),
            after_version: 1,
            include_weights: true,
        })
        .await
        .expect("watch starts")
        .into_inner();

    // Workers stream to the first replica only.
    let stats = Arc::new(WorkerStats::default());
    let workers = tokio::spawn(worker::run_workers(
        workers_at(first.grpc_url.clone(), &run.id, 2),
        CancellationToken::new(),
        stats,
    ));
    // A watcher is told the newest version: one published while it was being told of the
    // one before may come in its place. Each comes within the follow bound of its
    // publication, in order.
    let mut seen = 1;
    while seen < 4 {
        let update = tokio::time::timeout(Duration::from_secs(120), updates.message())
            .await
            .expect("a new version within the guard time")
            .expect("the watch is healthy")
            .expect("an update");
        let policy = update.policy.expect("with weights");
        assert!(
            policy.version > seen,
            "versions in order: {} after {seen}",
            policy.version
        );
        assert!(!policy.weights.is_empty());
        let late_ms = apprentice::clock::now_ms() - policy.created_at_ms;
        assert!(
            late_ms < 5_000,
            "version {} reached the other replica's watcher {late_ms} ms after it was published",
            policy.version
        );
        eprintln!(
            "version {} reached the other replica's watcher {late_ms} ms after it was published",
            policy.version
        );
        seen = policy.version;
    }
    workers
        .await
        .expect("workers joined")
        .expect("the run completes");
    // The second replica serves the newest version and acts with it.
    let newest = policies
        .get_policy(pb::GetPolicyRequest {
            run_id: run.id.clone(),
            known_version: 0,
            version: 0,
        })
        .await
        .expect("get policy")
        .into_inner();
    assert_eq!(newest.policy.expect("a policy").version, 4);
    stop(first).await;
    stop(second).await;
}

#[tokio::test]
async fn two_replicas_racing_to_publish_one_version_publish_it_once() {
    if !replicas_enabled("two_replicas_racing_to_publish") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(3, 1_000_000, 100)).await;
    let handle = app.server.service.runs.run(&run.id).expect("run");
    let policy = app
        .server
        .service
        .policies
        .policy(&handle, 1)
        .await
        .expect("version 1")
        .policy
        .clone();
    let url: DatabaseUrl = database_url_for(dir.path())
        .expect("on PostgreSQL")
        .parse()
        .expect("a URL");
    let (one, other) = (
        Store::connect(&url, Durability::Normal)
            .await
            .expect("replica one"),
        Store::connect(&url, Durability::Normal)
            .await
            .expect("replica two"),
    );
    let run_key = handle.key;
    for version in 2..=21u32 {
        let new = |store: &Store| {
            let store = store.clone();
            let policy = policy.clone();
            async move {
                store
                    .publish_version(NewVersion {
                        run_key,
                        meta: &apprentice::domain::PolicyMeta {
                            version,
                            created_at_ms: 0,
                            trained_after_iteration: version - 1,
                            beta: 0.0,
                            dataset_size: 0,
                            fit_seconds: 0.0,
                            evaluation: None,
                        },
                        policy: &policy,
                        fit_state: None,
                        next_iteration: version,
                        status: apprentice::domain::RunStatus::Collecting,
                        best_version: 0,
                        reevaluated: &[],
                    })
                    .await
            }
        };
        let (a, b) = tokio::join!(new(&one), new(&other));
        let published = [&a, &b].iter().filter(|r| r.is_ok()).count();
        assert_eq!(published, 1, "version {version}: {a:?} / {b:?}");
        let refused = if a.is_ok() { b } else { a };
        assert!(
            matches!(refused, Err(StoreError::Exists(_))),
            "the loser is told the version exists: {refused:?}"
        );
    }
    let metas = one.policy_metas(run_key).await.expect("versions");
    let versions: Vec<u32> = metas.iter().map(|m| m.version).collect();
    assert_eq!(versions, (1..=21).collect::<Vec<_>>());
    one.close().await;
    other.close().await;
    app.server.shutdown().await.expect("clean shutdown");
}

/// How many live trainer leases each replica holds, by its process id.
async fn leases_held(db: &sqlx::PgPool) -> std::collections::BTreeMap<u32, usize> {
    let holders: Vec<String> =
        sqlx::query_scalar("SELECT holder FROM trainer_leases WHERE expires_at > now()")
            .fetch_all(db)
            .await
            .expect("read the leases");
    let mut held = std::collections::BTreeMap::new();
    for holder in holders {
        let pid = holder
            .split('/')
            .nth(1)
            .and_then(|pid| pid.parse().ok())
            .expect("a replica name has its process id");
        *held.entry(pid).or_default() += 1;
    }
    held
}

/// A replica's `/metrics`.
async fn metrics_text(replica: &Served) -> String {
    http()
        .get(format!("{}/metrics", replica.http_url))
        .send()
        .await
        .expect("metrics answer")
        .text()
        .await
        .expect("metrics text")
}

/// The runs a replica's `/metrics` says it trains (`apprentice_trainer_lease … 1`).
async fn trained_per_metrics(replica: &Served) -> usize {
    metrics_text(replica)
        .await
        .lines()
        .filter(|line| line.starts_with("apprentice_trainer_lease{") && line.ends_with(" 1"))
        .count()
}

#[tokio::test]
async fn four_runs_spread_two_and_two_over_two_replicas_and_follow_them_as_one_leaves_and_comes_back(
) {
    if !replicas_enabled("four_runs_spread_two_and_two") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let first = serve(dir.path());
    let mut second = serve(dir.path());
    let mut runs = Vec::new();
    for k in 0..4 {
        let mut spec = track_spec(pb::Algorithm::Dagger, 3);
        spec.name = format!("spread-{k}");
        runs.push(create(&first.grpc_url, spec).await);
    }
    let db = shared_database(dir.path()).await;
    let two_and_two = |a: u32, b: u32| {
        let db = db.clone();
        move || {
            let db = db.clone();
            async move {
                let held = leases_held(&db).await;
                (held.get(&a) == Some(&2) && held.get(&b) == Some(&2)).then_some(())
            }
        }
    };
    let created = Instant::now();
    within(
        Duration::from_secs(30),
        "two runs trained on each replica",
        two_and_two(first.child.id(), second.child.id()),
    )
    .await;
    eprintln!(
        "4 runs spread 2 and 2 over 2 replicas {:.1} s after they were created",
        created.elapsed().as_secs_f64()
    );
    // Each replica's metrics name the runs it trains, and the run's view names the replica.
    for replica in [&first, &second] {
        within(Duration::from_secs(5), "2 runs in the metrics", || async {
            (trained_per_metrics(replica).await == 2).then_some(())
        })
        .await;
    }
    let key = run_key(&db, &runs[0].id).await;
    let holder = lease_holder(&db, key).await.expect("a holder");
    let view: serde_json::Value = http()
        .get(format!(
            "{}/v1/runs/{}/metrics",
            second.http_url, runs[0].id
        ))
        .send()
        .await
        .expect("run metrics answer")
        .json()
        .await
        .expect("JSON");
    let trained_by = view["trained_by"]
        .as_str()
        .expect("trained_by names a replica");
    assert_eq!(
        trained_by.split('/').nth(1),
        Some(holder.to_string().as_str()),
        "{trained_by}"
    );

    // One replica dies: the survivor takes its runs within TTL + claim interval (12 s) of its
    // last renewal, which was at most a renewal interval before the kill.
    signal(&second.child, "KILL");
    let killed_at = Instant::now();
    assert!(!wait_exit(&mut second.child).await.success());
    within(
        Duration::from_secs(30),
        "the survivor trains the four runs",
        || {
            let db = db.clone();
            let survivor = first.child.id();
            async move { (leases_held(&db).await.get(&survivor) == Some(&4)).then_some(()) }
        },
    )
    .await;
    let took = killed_at.elapsed();
    eprintln!(
        "the survivor trained all 4 runs {:.1} s after the other replica was killed",
        took.as_secs_f64()
    );
    assert!(
        took < Duration::from_secs(15),
        "takeover within 12 s of the last renewal (and some slack): {took:?}"
    );
    within(Duration::from_secs(5), "4 runs in the metrics", || async {
        (trained_per_metrics(&first).await == 4).then_some(())
    })
    .await;

    // It comes back: the survivor hands two runs over between fits.
    let back = serve(dir.path());
    let restarted = Instant::now();
    within(
        Duration::from_secs(30),
        "two and two again after the restart",
        two_and_two(first.child.id(), back.child.id()),
    )
    .await;
    eprintln!(
        "the spread was 2 and 2 again {:.1} s after the replica restarted",
        restarted.elapsed().as_secs_f64()
    );
    stop(first).await;
    stop(back).await;
}

/// The advisory lock sqlx's migrator takes on a PostgreSQL database (sqlx-postgres's
/// `generate_lock_id`: CRC-32 of the database's name, times a constant).
fn migration_lock_id(database: &str) -> i64 {
    let mut crc = !0u32;
    for byte in database.bytes() {
        crc ^= u32::from(byte);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    0x3d32_ad9e * i64::from(!crc)
}

/// The overall gRPC health of the server at `addr`, or `None` while it does not answer.
async fn health_at(addr: &str) -> Option<i32> {
    let channel = apprentice::worker::channel(&format!("http://{addr}"), None).ok()?;
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let reply = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .ok()?;
    Some(reply.into_inner().status)
}

#[tokio::test]
async fn three_replicas_started_at_once_on_an_empty_database_say_not_serving_until_it_is_migrated()
{
    if !replicas_enabled("three_replicas_started_at_once") {
        return;
    }
    use tonic_health::pb::health_check_response::ServingStatus;
    let dir = tempfile::tempdir().expect("temp dir");
    // The test plays the replica that migrates: it holds the migrator's lock on the empty
    // database while the three start.
    let db = shared_database(dir.path()).await;
    let name: String = sqlx::query_scalar("SELECT current_database()")
        .fetch_one(&db)
        .await
        .expect("the database's name");
    let mut migrator = db.acquire().await.expect("a connection");
    sqlx::query("SELECT pg_advisory_lock($1)")
        .bind(migration_lock_id(&name))
        .execute(&mut *migrator)
        .await
        .expect("the migration lock");
    let addrs: Vec<String> = (0..3)
        .map(|_| {
            let socket = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
            socket.local_addr().expect("its address").to_string()
        })
        .collect();
    let starting: Vec<_> = addrs
        .iter()
        .map(|addr| {
            let (dir, addr) = (dir.path().to_path_buf(), addr.clone());
            std::thread::spawn(move || crate::process::serve_at(&dir, &addr, &[], &[]))
        })
        .collect();
    // Each answers, NOT_SERVING, while the schema is being migrated; and stays so.
    for addr in &addrs {
        within(
            Duration::from_secs(30),
            "NOT_SERVING while migrating",
            || {
                let addr = addr.clone();
                async move {
                    (health_at(&addr).await == Some(ServingStatus::NotServing as i32)).then_some(())
                }
            },
        )
        .await;
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    for addr in &addrs {
        assert_eq!(
            health_at(addr).await,
            Some(ServingStatus::NotServing as i32),
            "{addr} waits for the migration"
        );
        // A worker reconnecting meanwhile is told to retry, not that the method is missing.
        let (mut runs, _) = client(&format!("http://{addr}")).await;
        let starting = runs
            .get_run(pb::GetRunRequest {
                run_id: "run-any".into(),
            })
            .await
            .expect_err("no run is served while starting");
        assert_eq!(starting.code(), tonic::Code::Unavailable, "{starting:?}");
        assert!(starting.message().contains("starting"), "{starting:?}");
    }
    let tables: Option<String> = sqlx::query_scalar("SELECT to_regclass('runs')::text")
        .fetch_one(&db)
        .await
        .expect("read the catalog");
    assert_eq!(tables, None, "no replica migrated under the lock");

    // The migration done (here: the lock given back, one of the three migrates), all serve.
    sqlx::query("SELECT pg_advisory_unlock($1)")
        .bind(migration_lock_id(&name))
        .execute(&mut *migrator)
        .await
        .expect("unlock");
    drop(migrator);
    let released = Instant::now();
    let replicas: Vec<Served> = starting
        .into_iter()
        .map(|thread| thread.join().expect("the replica started"))
        .collect();
    for addr in &addrs {
        within(Duration::from_secs(30), "SERVING once migrated", || {
            let addr = addr.clone();
            async move {
                (health_at(&addr).await == Some(ServingStatus::Serving as i32)).then_some(())
            }
        })
        .await;
    }
    eprintln!(
        "3 replicas serving {:.1} s after the migration lock was given back",
        released.elapsed().as_secs_f64()
    );
    // The schema migrated once, and the replicas share it.
    let migrations: Vec<(i64, bool)> =
        sqlx::query_as("SELECT version, success FROM _sqlx_migrations ORDER BY version")
            .fetch_all(&db)
            .await
            .expect("the migrations");
    let files = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/migrations/postgres"))
        .expect("the migrations folder")
        .count();
    assert_eq!(migrations.len(), files, "{migrations:?}");
    assert!(migrations.iter().all(|(_, ok)| *ok), "{migrations:?}");
    let run = create(&replicas[0].grpc_url, track_spec(pb::Algorithm::Dagger, 3)).await;
    for replica in &replicas[1..] {
        within(Duration::from_secs(10), "the run on every replica", || {
            let url = replica.grpc_url.clone();
            let id = run.id.clone();
            async move {
                let (mut runs, _) = client(&url).await;
                runs.get_run(pb::GetRunRequest { run_id: id }).await.ok()
            }
        })
        .await;
    }
    for replica in replicas {
        stop(replica).await;
    }
}
