//! Workers given several server addresses: when the server they stream to is killed, they
//! move to the next address and resume their sessions there. Here the next address is a
//! standby `apprentice serve` started on the same database after the first one died (a pod
//! rescheduled with another address); every acked step is stored once.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;

use crate::common::*;
use crate::lifecycle::track_spec;
use crate::process::{client, serve, serve_at, signal, wait_exit};
use apprentice::proto as pb;
use apprentice::worker::{self, WorkerOptions, WorkerStats};

/// An address nothing listens on now (the OS's pick, let go at once).
fn free_address() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    listener.local_addr().expect("address").to_string()
}

async fn run_status(url: &str, run_id: &str) -> pb::Run {
    let (mut runs, _) = client(url).await;
    runs.get_run(pb::GetRunRequest {
        run_id: run_id.to_string(),
    })
    .await
    .expect("get run")
    .into_inner()
}

#[tokio::test]
async fn workers_fail_over_to_the_next_address_when_their_server_is_killed() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut first = serve(dir.path());
    let standby = free_address();
    let (mut runs, _) = client(&first.grpc_url).await;
    let run = runs
        .create_run(pb::CreateRunRequest {
            spec: Some(track_spec(pb::Algorithm::Dagger, 3)),
            if_absent: false,
        })
        .await
        .expect("create")
        .into_inner();

    let stats = Arc::new(WorkerStats::default());
    let options = WorkerOptions {
        server: format!("{},{standby}", first.grpc_url),
        run_id: run.id.clone(),
        env: None,
        workers: 2,
        batch_steps: 20,
        name: "failover".into(),
        token: Some(WORKER_TOKEN.into()),
        tls: Default::default(),
    };
    let workers = tokio::spawn(worker::run_workers(
        options,
        CancellationToken::new(),
        stats.clone(),
    ));

    // Kill the first server in the middle of iteration 1, once some steps are acked.
    let mut polls = 0;
    while stats.steps.load(Ordering::Relaxed) < 100 {
        polls += 1;
        assert!(
            polls < 1200,
            "the workers committed nothing within a minute"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    signal(&first.child, "KILL");
    assert!(!wait_exit(&mut first.child).await.success());
    let acked_before = stats.steps.load(Ordering::Relaxed);
    let mut second = serve_at(dir.path(), &standby, &[], &[]);

    tokio::time::timeout(Duration::from_secs(300), workers)
        .await
        .expect("the workers finish within the guard time")
        .expect("workers joined")
        .expect("the workers finished the run on the standby");

    let finished = run_status(&second.grpc_url, &run.id).await;
    assert_eq!(finished.status, pb::RunStatus::Completed as i32);
    assert_eq!(finished.iterations.len(), 3);
    assert!(
        stats.reconnects.load(Ordering::Relaxed) >= 1,
        "the workers reconnected"
    );
    assert!(
        stats.steps.load(Ordering::Relaxed) > acked_before,
        "steps were committed after the failover"
    );
    // Every acked step is stored, and none twice: the acked steps are exactly the stored ones.
    assert_eq!(finished.steps, stats.steps.load(Ordering::Relaxed));
    signal(&second.child, "TERM");
    assert!(wait_exit(&mut second.child).await.success());
}
