//! People take over live workers, as a console does it over HTTP: a built-in CartPole worker
//! streams live over a real server, a person takes it over, drives it, lets go; the stored
//! steps carry the person's actions as labels for exactly the driven segment. Two people
//! never hold one worker, and a console whose connection drops lets go within 2 s.

use std::sync::Arc;
use std::time::{Duration, Instant};

use apprentice::domain::{Action, ActionSpace};
use apprentice::proto as pb;
use apprentice::store::codec::decode_action;
use serde_json::{json, Value};
use sqlx::Row;
use tokio_util::sync::CancellationToken;

use crate::common::*;

/// A live HG-DAgger run on the built-in CartPole, at `fps` steps a second, that wants more
/// labels than a test gives it (so it stays collecting).
pub(crate) fn live_cartpole(name: &str, fps: u32, help_uncertainty: Option<f32>) -> pb::RunSpec {
    pb::RunSpec {
        name: name.into(),
        observation_dim: 4,
        action_space: Some(pb::ActionSpace {
            kind: Some(pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: 2 })),
        }),
        algorithm: pb::Algorithm::HgDagger as i32,
        quota: Some(pb::Quota {
            episodes: 0,
            steps: 100_000,
        }),
        iterations: 1,
        seed: 3,
        environment: Some(pb::Environment {
            name: "cartpole".into(),
            seed: 1,
            horizon: 0,
            image: 0,
        }),
        evaluation_episodes: Some(0),
        action_names: vec!["push left".into(), "push right".into()],
        live: Some(pb::LiveSpec {
            frames_per_second: Some(fps),
            help_uncertainty,
            help_timeout_seconds: Some(600),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// `workers` built-in workers on the run, until the token is cancelled.
pub(crate) fn start_workers(app: &TestApp, run_id: &str, workers: usize) -> CancellationToken {
    let stop = CancellationToken::new();
    let options = apprentice::worker::WorkerOptions {
        server: app.server.grpc_url(),
        run_id: run_id.to_string(),
        env: None,
        workers,
        batch_steps: 64,
        name: "live".into(),
        token: Some(WORKER_TOKEN.into()),
        tls: Default::default(),
    };
    let token = stop.clone();
    tokio::spawn(async move {
        let stats = Arc::new(apprentice::worker::WorkerStats::default());
        if let Err(err) = apprentice::worker::run_workers(options, token, stats).await {
            panic!("the live workers failed: {err:#}");
        }
    });
    stop
}

/// The run's live workers as `/live/workers` says, once `want` of them stream frames.
pub(crate) async fn live_workers(app: &TestApp, run_id: &str, want: usize) -> Value {
    let url = format!("{}/v1/runs/{run_id}/live/workers", app.server.http_url());
    for _ in 0..400 {
        let view: Value = http()
            .get(&url)
            .send()
            .await
            .expect("workers")
            .json()
            .await
            .expect("json");
        if view["workers"].as_array().map_or(0, |w| w.len()) >= want {
            return view;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("{want} live workers never connected");
}

/// The run's takeover segments, once `done(segments)` holds.
pub(crate) async fn takeovers_when(
    app: &TestApp,
    run_id: &str,
    done: impl Fn(&[Value]) -> bool,
) -> Vec<Value> {
    let url = format!("{}/v1/runs/{run_id}/live/takeovers", app.server.http_url());
    let mut seen = Vec::new();
    for _ in 0..400 {
        let rows: Value = http()
            .get(&url)
            .send()
            .await
            .expect("takeovers")
            .json()
            .await
            .expect("json");
        seen = rows.as_array().cloned().unwrap_or_default();
        if done(&seen) {
            return seen;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("the takeovers never got there: {seen:?}");
}

/// A stored step of a live run: where it is, its label and what executed.
#[derive(Debug)]
pub(crate) struct LiveStep {
    pub session: String,
    pub episode: u64,
    pub t: u32,
    pub label: Option<Action>,
    pub executed: Action,
}

/// Every step of the run in commit order, straight from the database.
pub(crate) async fn live_steps(app: &TestApp, run_id: &str) -> Vec<LiveStep> {
    let key = app.server.service.runs.run(run_id).expect("run").key;
    let space = ActionSpace::Discrete { n: 2 };
    macro_rules! read {
        ($pool:expr) => {{
            let rows = sqlx::query(
                "SELECT se.id AS session, s.episode, s.t, s.expert_label, s.executed_action
                 FROM steps s JOIN sessions se ON se.key = s.session_key
                 WHERE s.run_key = $1 ORDER BY s.id",
            )
            .bind(key)
            .fetch_all(&$pool)
            .await
            .expect("read steps");
            rows.iter()
                .map(|row| LiveStep {
                    session: row.get("session"),
                    episode: row.get::<i64, _>("episode") as u64,
                    t: row.get::<i64, _>("t") as u32,
                    label: row
                        .get::<Option<Vec<u8>>, _>("expert_label")
                        .map(|l| decode_action(&l, &space).expect("label")),
                    executed: decode_action(&row.get::<Vec<u8>, _>("executed_action"), &space)
                        .expect("action"),
                })
                .collect::<Vec<_>>()
        }};
    }
    match app.database().await {
        TestDb::Sqlite(pool) => read!(pool),
        TestDb::Postgres(pool) => read!(pool),
    }
}

/// A step's place: (episode, t).
type At = (u64, u32);

/// Checks that the labeled steps are exactly the segments': every step of a segment's session
/// from its first to its last step (episode, t) is labeled with what executed, and no other
/// step of the run is labeled. Returns each segment's labels in order.
pub(crate) fn labels_by_segment(steps: &[LiveStep], rows: &[Value]) -> Vec<Vec<u32>> {
    let at = |v: &Value| {
        (
            v["episode"].as_u64().expect("episode"),
            v["t"].as_u64().expect("t") as u32,
        )
    };
    let ranges: Vec<(&str, At, At)> = rows
        .iter()
        .map(|r| {
            (
                r["session_id"].as_str().expect("session"),
                at(&r["first_step"]),
                at(&r["last_step"]),
            )
        })
        .collect();
    let mut labels = vec![Vec::new(); rows.len()];
    for step in steps {
        let here = (step.episode, step.t);
        let inside = ranges.iter().position(|(session, first, last)| {
            step.session == *session && here >= *first && here <= *last
        });
        match (&step.label, inside) {
            (Some(label), Some(k)) => {
                assert_eq!(
                    label, &step.executed,
                    "a driven step executes its label: {step:?}"
                );
                let Action::Discrete(i) = label else {
                    panic!("discrete")
                };
                labels[k].push(*i);
            }
            (None, Some(k)) => panic!(
                "a step inside segment {:?} is unlabeled: {step:?}",
                ranges[k]
            ),
            (Some(_), None) => {
                panic!("a step outside every segment {ranges:?} is labeled: {step:?}")
            }
            (None, None) => {}
        }
    }
    for (row, labels) in rows.iter().zip(&labels) {
        assert_eq!(
            labels.len() as u64,
            row["steps"].as_u64().expect("steps"),
            "{row}"
        );
    }
    labels
}

/// A console over HTTP: its id, and the stream that holds it open.
struct Console {
    id: u64,
    _stream: reqwest::Response,
}

async fn open_console(app: &TestApp, run_id: &str, labeler: &str) -> Console {
    let response = http_as(LABELER_TOKEN)
        .get(format!(
            "{}/v1/runs/{run_id}/live/console?labeler={labeler}",
            app.server.http_url()
        ))
        .send()
        .await
        .expect("the console opens");
    assert_eq!(response.status(), 200);
    let mut response = response;
    let first = response.chunk().await.expect("bytes").expect("a line");
    let hello: Value =
        serde_json::from_slice(first.split(|&b| b == b'\n').next().expect("a line")).expect("json");
    assert_eq!(hello["type"], "hello", "{hello}");
    Console {
        id: hello["console"].as_u64().expect("console id"),
        _stream: response,
    }
}

async fn post(app: &TestApp, run_id: &str, path: &str, body: Value) -> (u16, Value) {
    let response = http_as(LABELER_TOKEN)
        .post(format!(
            "{}/v1/runs/{run_id}/live/{path}",
            app.server.http_url()
        ))
        .json(&body)
        .send()
        .await
        .expect("answered");
    let status = response.status().as_u16();
    (status, response.json().await.unwrap_or(Value::Null))
}

#[tokio::test]
async fn a_person_takes_over_a_live_worker_and_drives_exactly_the_segment_stored() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, live_cartpole("live-http", 30, None)).await;
    let stop = start_workers(&app, &run.id, 1);
    let view = live_workers(&app, &run.id, 1).await;
    let worker = view["workers"][0]["worker"]
        .as_str()
        .expect("a worker")
        .to_string();

    let alice = open_console(&app, &run.id, "alice").await;
    let bob = open_console(&app, &run.id, "bob").await;
    let (status, taken) = post(
        &app,
        &run.id,
        "takeover",
        json!({"console": alice.id, "worker": worker}),
    )
    .await;
    assert_eq!(status, 200, "{taken}");
    // Two people never hold one worker: bob is refused, told who holds it.
    let (status, refused) = post(
        &app,
        &run.id,
        "takeover",
        json!({"console": bob.id, "worker": worker}),
    )
    .await;
    assert_eq!(status, 409, "{refused}");
    assert!(
        refused["error"].as_str().unwrap_or("").contains("alice"),
        "{refused}"
    );
    // Bob cannot drive what alice holds either.
    let (status, _) = post(
        &app,
        &run.id,
        "act",
        json!({"console": bob.id, "worker": worker, "action": {"discrete": 0}}),
    )
    .await;
    assert_eq!(status, 409);
    // An action outside the space is refused, naming the field.
    let (status, bad) = post(
        &app,
        &run.id,
        "act",
        json!({"console": alice.id, "worker": worker, "action": {"discrete": 7}}),
    )
    .await;
    assert_eq!(
        (status, bad["field"].as_str()),
        (400, Some("action")),
        "{bad}"
    );

    // Alice pushes right for a while, then left, then lets go.
    for (action, hold_ms) in [(1, 400), (0, 400)] {
        let (status, _) = post(
            &app,
            &run.id,
            "act",
            json!({"console": alice.id, "worker": worker, "action": {"discrete": action}}),
        )
        .await;
        assert_eq!(status, 200);
        tokio::time::sleep(Duration::from_millis(hold_ms)).await;
    }
    let (status, _) = post(
        &app,
        &run.id,
        "release",
        json!({"console": alice.id, "worker": worker}),
    )
    .await;
    assert_eq!(status, 200);
    tokio::time::sleep(Duration::from_millis(300)).await;

    // The segment is closed, and its driven steps are in (they commit a second at a time).
    let segment = taken["segment"].as_u64().expect("segment");
    takeovers_when(&app, &run.id, |rows| {
        rows.len() == 1 && rows[0]["end_reason"] == "released" && rows[0]["last_step"].is_object()
    })
    .await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let rows = takeovers_when(&app, &run.id, |_| true).await;
    assert_eq!(rows[0]["segment"].as_u64(), Some(segment));
    assert_eq!(rows[0]["labeler"], "alice");
    let steps = live_steps(&app, &run.id).await;
    let labels = labels_by_segment(&steps, &rows[..1]).remove(0);
    // 0.8 s at 30 steps a second: some two dozen driven steps, right then left.
    assert!(
        (12..=40).contains(&labels.len()),
        "{} driven steps: {labels:?}",
        labels.len()
    );
    let switch = labels
        .iter()
        .position(|&a| a == 0)
        .expect("some left pushes");
    assert!(
        switch >= 4
            && labels[..switch].iter().all(|&a| a == 1)
            && labels[switch..].iter().all(|&a| a == 0),
        "{labels:?}"
    );
    // The learner's own steps were stored too, unlabeled, before and after.
    assert!(steps.len() > labels.len(), "{} steps", steps.len());

    // They count toward the iteration's labels.
    let progress = get_run(&app, &run.id).await;
    assert_eq!(progress.labeled_steps, labels.len() as u64, "{progress:?}");

    // Bob takes it now; his console's connection drops, and the worker is free within 2 s.
    let (status, _) = post(
        &app,
        &run.id,
        "takeover",
        json!({"console": bob.id, "worker": worker}),
    )
    .await;
    assert_eq!(status, 200);
    let dropped = Instant::now();
    drop(bob);
    loop {
        let view = live_workers(&app, &run.id, 1).await;
        if view["workers"][0]["holder"].is_null() {
            break;
        }
        assert!(
            dropped.elapsed() < Duration::from_secs(2),
            "still held after 2 s: {view}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let rows = takeovers_when(&app, &run.id, |rows| {
        rows.len() == 2 && !rows[1]["ended_at_ms"].is_null()
    })
    .await;
    assert_eq!(
        (rows[1]["labeler"].as_str(), rows[1]["end_reason"].as_str()),
        (Some("bob"), Some("console closed"))
    );
    drop(alice);
    stop.cancel();
}

#[tokio::test]
async fn an_unsure_worker_asks_for_help_and_waits_until_a_person_takes_it_over() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    // Every state is above a threshold of 0: the worker asks at once.
    let run = create_run(&app, live_cartpole("live-help", 30, Some(0.0))).await;
    let stop = start_workers(&app, &run.id, 1);
    let mut view = live_workers(&app, &run.id, 1).await;
    for _ in 0..200 {
        if !view["help_queue"].as_array().is_none_or(|q| q.is_empty()) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
        view = live_workers(&app, &run.id, 1).await;
    }
    let worker = view["workers"][0]["worker"]
        .as_str()
        .expect("a worker")
        .to_string();
    assert_eq!(view["help_queue"], json!([worker]), "{view}");
    // It pauses: no step is taken while it waits.
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(live_steps(&app, &run.id).await.is_empty());
    let carol = open_console(&app, &run.id, "carol").await;
    let (status, _) = post(
        &app,
        &run.id,
        "takeover",
        json!({"console": carol.id, "worker": worker}),
    )
    .await;
    assert_eq!(status, 200);
    let (status, _) = post(
        &app,
        &run.id,
        "act",
        json!({"console": carol.id, "worker": worker, "action": {"discrete": 1}}),
    )
    .await;
    assert_eq!(status, 200);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (status, _) = post(
        &app,
        &run.id,
        "release",
        json!({"console": carol.id, "worker": worker}),
    )
    .await;
    assert_eq!(status, 200);
    let rows = takeovers_when(&app, &run.id, |rows| {
        rows.len() == 1 && rows[0]["steps"].as_u64() > Some(0)
    })
    .await;
    // The segment says how long the worker waited for help (at least the half second above).
    assert!(
        rows[0]["help_wait_ms"].as_i64().unwrap_or(0) >= 500,
        "{:?}",
        rows[0]
    );
    let stats: Value = http()
        .get(format!(
            "{}/v1/runs/{}/live/stats",
            app.server.http_url(),
            run.id
        ))
        .send()
        .await
        .expect("stats")
        .json()
        .await
        .expect("json");
    assert_eq!(
        (
            stats["takeovers"].as_u64(),
            stats["people"][0]["labeler"].as_str()
        ),
        (Some(1), Some("carol")),
        "{stats}"
    );
    assert!(
        stats["human_seconds"].as_f64().unwrap_or(0.0) > 0.2,
        "{stats}"
    );
    drop(carol);
    stop.cancel();
}
