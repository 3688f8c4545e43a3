//! Exact budgets, through a real server: the group commit cuts every iteration at its quota.
//! A step quota of N aggregates exactly N labeled steps an iteration (D grows by N), an
//! episode quota of E exactly E whole episodes however many workers roll out, and whatever
//! arrives past the quota is stored as surplus: kept, outside D, never labeled. The sessions
//! hear what the iteration still wants (`wants`), and the built-in workers roll out no more.

use std::time::Duration;

use sqlx::Row;

use crate::common::*;
use apprentice::domain::{Algorithm, EnvSpec, RunSpec};
use apprentice::proto as pb;

fn cartpole(steps: u32, episodes: u32, iterations: u32) -> RunSpec {
    let env = EnvSpec {
        name: "cartpole".into(),
        seed: 1,
        horizon: Some(200),
        image: None,
    };
    let mut spec = apprentice::envs::run_spec(env, Algorithm::Dagger).expect("a built-in env");
    spec.quota.steps = steps;
    spec.quota.episodes = episodes;
    spec.iterations = iterations;
    spec.evaluation_episodes = Some(1);
    spec
}

/// What a run's stored steps hold, counted straight from the database.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
struct Rows {
    steps: i64,
    in_d: i64,
    surplus: i64,
    surplus_labels: i64,
    requests: i64,
}

/// The run's stored steps: all of them, those in D (labeled), the surplus ones (and how many
/// kept a label aside), and its label requests.
async fn stored(app: &TestApp, run_id: &str) -> Rows {
    let key = app.server.service.runs.run(run_id).expect("run").key;
    macro_rules! read {
        ($pool:expr) => {{
            let row = sqlx::query(
                "SELECT COUNT(*) AS steps,
                        COALESCE(SUM(CASE WHEN expert_label IS NOT NULL THEN 1 ELSE 0 END), 0) AS in_d,
                        COALESCE(SUM(CASE WHEN surplus THEN 1 ELSE 0 END), 0) AS surplus,
                        COALESCE(SUM(CASE WHEN surplus_label IS NOT NULL THEN 1 ELSE 0 END), 0) AS surplus_labels,
                        (SELECT COUNT(*) FROM label_requests r WHERE r.run_key = $1) AS requests
                 FROM steps WHERE run_key = $1",
            )
            .bind(key)
            .fetch_one(&$pool)
            .await
            .expect("read steps");
            Rows {
                steps: row.get("steps"),
                in_d: row.get("in_d"),
                surplus: row.get("surplus"),
                surplus_labels: row.get("surplus_labels"),
                requests: row.get("requests"),
            }
        }};
    }
    match app.database().await {
        TestDb::Sqlite(pool) => read!(pool),
        TestDb::Postgres(pool) => read!(pool),
    }
}

/// The episodes of D per iteration, from the stored steps: for each (iteration, session,
/// episode) with a step in D, whether it starts at t = 0 and ends done with every step
/// between in D.
async fn episodes_in_d(app: &TestApp, run_id: &str) -> Vec<(u32, bool)> {
    let key = app.server.service.runs.run(run_id).expect("run").key;
    macro_rules! read {
        ($pool:expr) => {{
            sqlx::query(
                "SELECT iteration, MIN(t) AS first, MAX(t) AS last, COUNT(*) AS n,
                        CAST(MAX(CASE WHEN done THEN 1 ELSE 0 END) AS BIGINT) AS ended
                 FROM steps WHERE run_key = $1 AND expert_label IS NOT NULL
                 GROUP BY iteration, session_key, episode ORDER BY iteration",
            )
            .bind(key)
            .fetch_all(&$pool)
            .await
            .expect("read episodes")
            .iter()
            .map(|row| {
                let (first, last, n): (i64, i64, i64) =
                    (row.get("first"), row.get("last"), row.get("n"));
                let ended: i64 = row.get("ended");
                let whole = first == 0 && ended == 1 && n == last + 1;
                (row.get::<i64, _>("iteration") as u32, whole)
            })
            .collect()
        }};
    }
    match app.database().await {
        TestDb::Sqlite(pool) => read!(pool),
        TestDb::Postgres(pool) => read!(pool),
    }
}

/// One built-in worker, a quota of 100 labeled steps, batches of 64 (cartpole's episodes
/// run to 200 steps): each iteration aggregates exactly 100, D grows by 100 a fit, and the
/// worker, told what the iteration still wants, sends nothing past it.
#[tokio::test]
async fn a_step_quota_aggregates_exactly_its_steps_and_the_worker_sends_no_more() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, pb::RunSpec::from(&cartpole(100, 0, 3))).await;
    let finished = drive_to_completion(&app, &run.id, 1, "budget", Duration::from_secs(120)).await;
    let per_iteration: Vec<(u64, u64, u64)> = finished
        .iterations
        .iter()
        .map(|s| (s.labeled_steps, s.dataset_size, s.surplus_steps))
        .collect();
    assert_eq!(
        per_iteration,
        [(100, 100, 0), (100, 200, 0), (100, 300, 0)],
        "(labeled steps, |D| at the fit, surplus) per iteration"
    );
    let rows = stored(&app, &run.id).await;
    assert_eq!((rows.in_d, rows.surplus), (300, 0), "{rows:?}");
}

/// Steps past a quota of 100, sent by a client that ignores `wants` (three batches of 64 in
/// one stream): the acks count the steps still wanted down (36, then 0) and stop
/// `collecting`; D holds exactly 100, the other 92 are stored as surplus with their labels
/// kept aside. A batch of the old version sent after the fit is all surplus too.
#[tokio::test]
async fn steps_past_the_quota_are_stored_as_surplus_outside_d() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(3, 100, 2)).await;
    let session = open_session(&app, &run.id).await;
    assert_eq!(session.wants.and_then(|w| w.steps), Some(100));
    assert_eq!(session.wants.and_then(|w| w.episodes), None);
    let batches = (0..3)
        .map(|k| {
            batch(
                &session.session_id,
                k + 1,
                steps(1, k as u32 * 64, 64, 3, 1),
            )
        })
        .collect();
    let acks: Vec<pb::BatchAck> = stream(&app, batches)
        .await
        .into_iter()
        .map(|a| a.expect("acked"))
        .collect();
    let wanted: Vec<Option<u64>> = acks.iter().map(|a| a.wants.and_then(|w| w.steps)).collect();
    // The second and third batches may commit in one group: either way none is wanted after.
    assert!(matches!(wanted[0], Some(36) | Some(0)), "{wanted:?}");
    assert_eq!(&wanted[1..], [Some(0), Some(0)], "{wanted:?}");
    assert!(!acks[2].collecting);
    assert!(
        acks.iter().all(|a| a.committed_steps == 64),
        "every step is stored"
    );
    wait_for_version(&app, &run.id, 1).await;
    let late = stream(
        &app,
        vec![batch(&session.session_id, 4, steps(2, 0, 10, 3, 1))],
    )
    .await;
    assert_eq!(late[0].as_ref().expect("acked").committed_steps, 10);
    let summary = get_run(&app, &run.id).await.iterations.remove(0);
    assert_eq!(
        (
            summary.labeled_steps,
            summary.dataset_size,
            summary.surplus_steps
        ),
        (100, 100, 102),
        "{summary:?}"
    );
    let rows = stored(&app, &run.id).await;
    assert_eq!(
        rows,
        Rows {
            steps: 202,
            in_d: 100,
            surplus: 102,
            surplus_labels: 102,
            requests: 0,
        }
    );
}

/// A run whose labels come from people: the quota counts the steps of D, so exactly 50 of a
/// batch of 64 get label requests and the other 14 are surplus, never queued.
#[tokio::test]
async fn past_the_quota_no_label_is_asked_for() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(3, 50, 1);
    spec.beta = Some(learner_acts());
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        ..Default::default()
    });
    let run = create_run(&app, spec).await;
    let session = open_session(&app, &run.id).await;
    let mut unlabeled = steps(1, 0, 64, 3, 1);
    for step in &mut unlabeled {
        step.expert_label = None;
        step.beta = 0.0;
        step.expert_executed = false;
    }
    let acks = stream(&app, vec![batch(&session.session_id, 1, unlabeled)]).await;
    let ack = acks[0].as_ref().expect("acked");
    assert_eq!((ack.committed_steps, ack.collecting), (64, false));
    assert_eq!(ack.wants.and_then(|w| w.steps), Some(0));
    let rows = stored(&app, &run.id).await;
    assert_eq!(
        (rows.steps, rows.surplus, rows.requests),
        (64, 14, 50),
        "{rows:?}"
    );
}

/// An episode quota of 2 and three sessions, interleaved by hand: A and B begin episodes, C
/// finishes one, A finishes its own and so closes the iteration with B's still under way. B's
/// episode is set aside whole (its steps committed before leave D, and so do those it sends
/// after), and D holds exactly A's and C's two episodes.
#[tokio::test]
async fn an_episode_quota_takes_exactly_its_whole_episodes_from_several_sessions() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(3, 0, 2);
    spec.quota = Some(pb::Quota {
        episodes: 2,
        steps: 0,
    });
    let run = create_run(&app, spec).await;
    let (a, b, c) = (
        open_session(&app, &run.id).await,
        open_session(&app, &run.id).await,
        open_session(&app, &run.id).await,
    );
    assert_eq!(a.wants.and_then(|w| w.episodes), Some(2));
    let ack = send(&app, &a, 1, steps(1, 0, 10, 3, 1)).await;
    assert_eq!(
        ack.wants.and_then(|w| w.episodes),
        Some(1),
        "A's is under way"
    );
    let ack = send(&app, &b, 1, steps(1, 0, 5, 3, 1)).await;
    assert_eq!(ack.wants.and_then(|w| w.episodes), Some(0), "A's and B's");
    send(&app, &c, 1, ended(steps(1, 0, 7, 3, 1))).await;
    let ack = send(&app, &a, 2, ended(steps(1, 10, 10, 3, 1))).await;
    assert!(!ack.collecting, "two whole episodes close the iteration");
    wait_for_version(&app, &run.id, 1).await;
    let late = send(&app, &b, 2, ended(steps(1, 5, 5, 3, 1))).await;
    assert_eq!(late.committed_steps, 5);
    let summary = get_run(&app, &run.id).await.iterations.remove(0);
    assert_eq!(
        (
            summary.episodes,
            summary.labeled_steps,
            summary.dataset_size,
            summary.surplus_steps
        ),
        (2, 27, 27, 10),
        "{summary:?}"
    );
    let rows = stored(&app, &run.id).await;
    assert_eq!((rows.in_d, rows.surplus, rows.surplus_labels), (27, 10, 10));
    assert_eq!(
        episodes_in_d(&app, &run.id).await,
        [(1, true), (1, true)],
        "D holds A's and C's whole episodes"
    );
}

/// `steps` with the last one ending its episode.
fn ended(mut steps: Vec<pb::Step>) -> Vec<pb::Step> {
    steps.last_mut().expect("a step").done = true;
    steps
}

/// One batch on a stream of its own, acked.
async fn send(
    app: &TestApp,
    session: &pb::OpenSessionResponse,
    sequence: u64,
    steps: Vec<pb::Step>,
) -> pb::BatchAck {
    let sent = batch(&session.session_id, sequence, steps);
    stream(app, vec![sent]).await.remove(0).expect("acked")
}

/// Three built-in workers and a quota of 2 episodes: every iteration aggregates exactly two
/// episodes, each whole (from t = 0 to its done step), and D grows by their steps.
#[tokio::test]
async fn several_workers_aggregate_exactly_the_episodes_of_the_quota() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, pb::RunSpec::from(&cartpole(0, 2, 3))).await;
    let finished =
        drive_to_completion(&app, &run.id, 3, "episodes", Duration::from_secs(120)).await;
    let mut dataset = 0;
    for s in &finished.iterations {
        dataset += s.labeled_steps;
        assert_eq!(s.episodes, 2, "{s:?}");
        assert_eq!(s.dataset_size, dataset, "{s:?}");
    }
    let episodes = episodes_in_d(&app, &run.id).await;
    assert_eq!(episodes.len(), 6, "{episodes:?}");
    assert!(episodes.iter().all(|&(_, whole)| whole), "{episodes:?}");
    for i in 1..=3 {
        assert_eq!(episodes.iter().filter(|e| e.0 == i).count(), 2);
    }
}
