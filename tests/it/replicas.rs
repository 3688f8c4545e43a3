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
    assert_eq!(stored as u64, stats.steps.load(Ordering::Relaxed));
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
