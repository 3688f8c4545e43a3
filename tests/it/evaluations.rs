//! Validation that workers report (`Rollouts.ReportEvaluation`) for simulators of the user's
//! own: reported episodes fill the iterations' evaluations, the best version follows them (an
//! older version that scores better stays the best; a named metric may be minimised), resends
//! are stored once, hostile reports are refused whole, everything survives a restart, the
//! race for the best version asks workers for paired episodes until a lucky version is found
//! out, and the built-in worker reports what the server itself would have measured.

use std::sync::Arc;

use crate::common::*;
use apprentice::algo::evaluate::evaluation_seed;
use apprentice::domain::{Algorithm, EnvSpec};
use apprentice::proto as pb;
use apprentice::worker::{self, WorkerOptions, WorkerStats};
use tonic::Code;

const DIM: u32 = 3;

/// A run of the user's own simulator whose versions are scored on `episodes` reported
/// episodes, ranked by `validation`.
fn reported_spec(
    iterations: u32,
    episodes: u32,
    validation: Option<pb::Validation>,
) -> pb::RunSpec {
    let mut spec = continuous_spec(DIM, 30, iterations);
    spec.name = "reported-validation".into();
    spec.evaluation_episodes = Some(episodes);
    spec.validation = validation;
    spec
}

fn episode(seed: u64, total_return: f64, metrics: &[(&str, f64)]) -> pb::EvaluationEpisode {
    pb::EvaluationEpisode {
        seed,
        total_return,
        steps: 20,
        metrics: metrics.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
    }
}

async fn report(
    app: &TestApp,
    session_id: &str,
    version: u32,
    episodes: Vec<pb::EvaluationEpisode>,
) -> Result<pb::ReportEvaluationResponse, tonic::Status> {
    app.rollouts()
        .report_evaluation(pb::ReportEvaluationRequest {
            session_id: session_id.to_string(),
            policy_version: version,
            episodes,
        })
        .await
        .map(tonic::Response::into_inner)
}

/// Streams iteration `iteration`'s 30 labeled steps (one episode) and waits for the version
/// its fit publishes.
async fn collect_iteration(app: &TestApp, run_id: &str, session_id: &str, iteration: u32) -> u32 {
    let episode = u64::from(iteration);
    let sequence = u64::from(iteration);
    let replies = stream(
        app,
        vec![batch(
            session_id,
            sequence,
            steps(episode, 0, 30, DIM, iteration),
        )],
    )
    .await;
    assert!(replies[0].is_ok(), "{:?}", replies[0]);
    wait_for_version(app, run_id, iteration).await.version
}

fn evaluation_of(run: &pb::Run, version: u32) -> Option<pb::Evaluation> {
    run.iterations
        .iter()
        .find(|s| s.policy_version == version)
        .and_then(|s| s.evaluation.clone())
}

#[tokio::test]
async fn reported_evaluations_choose_the_best_version_even_an_older_one() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, reported_spec(3, 3, None)).await;
    let session = open_session(&app, &run.id).await;
    let sid = session.session_id.as_str();

    assert_eq!(collect_iteration(&app, &run.id, sid, 1).await, 2);
    // Nothing reported yet: the newest version stands in as the best, unscored.
    let unscored = get_run(&app, &run.id).await;
    assert_eq!(unscored.best_version, 2);
    assert_eq!(evaluation_of(&unscored, 2), None);

    let answer = report(
        &app,
        sid,
        2,
        vec![
            episode(100, 10.0, &[("crashes", 1.0)]),
            episode(101, 12.0, &[("crashes", 0.0)]),
            episode(102, 11.0, &[("crashes", 2.0)]),
        ],
    )
    .await
    .expect("the report is taken");
    assert_eq!(
        (answer.stored, answer.duplicates, answer.surplus),
        (3, 0, 0)
    );
    assert_eq!(answer.episodes_wanted, 3);
    assert_eq!(answer.best_version, 2);
    let e = answer.evaluation.expect("an evaluation");
    assert_eq!(e.episodes, 3);
    assert!((e.mean_return - 11.0).abs() < 1e-12);
    assert!((e.metrics["crashes"] - 1.0).abs() < 1e-12);
    assert_eq!(e.source, pb::EvaluationSource::Workers as i32);
    assert_eq!(e.score, Some(e.mean_return));

    assert_eq!(collect_iteration(&app, &run.id, sid, 2).await, 3);
    assert_eq!(
        get_run(&app, &run.id).await.best_version,
        2,
        "version 3 is not evaluated yet: the evaluated version 2 is the best"
    );
    // Version 3, trained on more data, scores worse: version 2 stays the best.
    let answer = report(
        &app,
        sid,
        3,
        vec![
            episode(100, 1.0, &[]),
            episode(101, 2.0, &[]),
            episode(102, 3.0, &[]),
        ],
    )
    .await
    .expect("the report is taken");
    assert_eq!(answer.best_version, 2);

    // The last fit completes the run; its version is reported after, and is the best.
    assert_eq!(collect_iteration(&app, &run.id, sid, 3).await, 4);
    let completed = get_run(&app, &run.id).await;
    assert_eq!(completed.status, pb::RunStatus::Completed as i32);
    assert_eq!(completed.best_version, 2);
    let answer = report(
        &app,
        sid,
        4,
        vec![
            episode(100, 20.0, &[]),
            episode(101, 20.0, &[]),
            episode(102, 20.0, &[]),
        ],
    )
    .await
    .expect("a completed run's last version is reported too");
    assert_eq!(answer.best_version, 4);

    let finished = get_run(&app, &run.id).await;
    assert_eq!(finished.best_version, 4);
    let means: Vec<f64> = finished
        .iterations
        .iter()
        .map(|s| s.evaluation.as_ref().expect("evaluated").mean_return)
        .collect();
    assert_eq!(means, vec![11.0, 2.0, 20.0]);

    // GetPolicy of an older version carries its reported evaluation.
    let policy = app
        .policies()
        .get_policy(pb::GetPolicyRequest {
            run_id: run.id.clone(),
            known_version: 0,
            version: 2,
        })
        .await
        .expect("get policy")
        .into_inner();
    let stored = policy.policy.and_then(|p| p.evaluation).expect("evaluated");
    assert_eq!(stored.episodes, 3);
    assert_eq!(stored.source, pb::EvaluationSource::Workers as i32);

    // The metrics API shows them like the server's own, and marks the best version.
    let metrics: serde_json::Value = http()
        .get(format!(
            "{}/v1/runs/{}/metrics",
            app.server.http_url(),
            run.id
        ))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    let rows = metrics["iterations"].as_array().expect("iterations");
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[0]["evaluation"]["source"], "workers");
    assert_eq!(rows[0]["evaluation"]["metrics"]["crashes"], 1.0);
    assert_eq!(rows[2]["best"], true);
    assert_eq!(metrics["validation"]["source"], "workers");
    assert_eq!(metrics["validation"]["metric"], "mean_return");
    assert_eq!(metrics["validation"]["episodes"], 3);
    // A poller past every iteration still gets the recent ones again: their evaluations may
    // be reported after them.
    let again: serde_json::Value = http()
        .get(format!(
            "{}/v1/runs/{}/metrics?since=3",
            app.server.http_url(),
            run.id
        ))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    assert_eq!(again["iterations"].as_array().map(Vec::len), Some(3));
    assert_eq!(again["cursor"], 3);
    let prometheus = http()
        .get(format!("{}/metrics", app.server.http_url()))
        .send()
        .await
        .expect("get")
        .text()
        .await
        .expect("text");
    assert!(
        prometheus.contains(&format!(
            "apprentice_iteration_score{{run=\"{}\",measure=\"mean_return\"}} 20",
            run.id
        )),
        "{prometheus}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_named_metric_to_minimise_ranks_versions_and_every_episode_must_carry_it() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let fewest_crashes = pb::Validation {
        source: pb::ValidationSource::Workers as i32,
        metric: "crashes".into(),
        goal: pb::ValidationGoal::Minimize as i32,
        ..Default::default()
    };
    let run = create_run(&app, reported_spec(2, 2, Some(fewest_crashes))).await;
    let session = open_session(&app, &run.id).await;
    let sid = session.session_id.as_str();
    collect_iteration(&app, &run.id, sid, 1).await;
    let refused = report(&app, sid, 2, vec![episode(1, 5.0, &[("success", 1.0)])])
        .await
        .expect_err("the ranked metric is missing");
    assert_eq!(refused.code(), Code::InvalidArgument);
    assert!(
        refused.message().starts_with("episodes[0].metrics:"),
        "{refused:?}"
    );
    // Version 2: a high return, many crashes.
    report(
        &app,
        sid,
        2,
        vec![
            episode(1, 50.0, &[("crashes", 3.0)]),
            episode(2, 50.0, &[("crashes", 5.0)]),
        ],
    )
    .await
    .expect("taken");
    collect_iteration(&app, &run.id, sid, 2).await;
    // Version 3: a lower return, fewer crashes: the best by the run's measure.
    let answer = report(
        &app,
        sid,
        3,
        vec![
            episode(1, 10.0, &[("crashes", 1.0)]),
            episode(2, 10.0, &[("crashes", 0.0)]),
        ],
    )
    .await
    .expect("taken");
    assert_eq!(answer.best_version, 3);
    assert_eq!(answer.evaluation.and_then(|e| e.score), Some(0.5));
    let finished = get_run(&app, &run.id).await;
    assert_eq!(finished.best_version, 3);
    assert_eq!(evaluation_of(&finished, 2).and_then(|e| e.score), Some(4.0));
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn resent_episodes_are_stored_once_and_episodes_past_the_count_are_surplus() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, reported_spec(3, 3, None)).await;
    let session = open_session(&app, &run.id).await;
    let sid = session.session_id.as_str();
    collect_iteration(&app, &run.id, sid, 1).await;
    collect_iteration(&app, &run.id, sid, 2).await;
    // Version 2 is fully evaluated and scores 5; version 3 has 2 of its 3 episodes, higher.
    report(
        &app,
        sid,
        2,
        vec![
            episode(1, 5.0, &[]),
            episode(2, 5.0, &[]),
            episode(3, 5.0, &[]),
        ],
    )
    .await
    .expect("taken");
    let partial = report(
        &app,
        sid,
        3,
        vec![episode(1, 9.0, &[]), episode(2, 9.0, &[])],
    )
    .await
    .expect("taken");
    assert_eq!(partial.evaluation.as_ref().map(|e| e.episodes), Some(2));
    assert_eq!(
        partial.best_version, 2,
        "a version is ranked once it has all its episodes"
    );

    // The same report again, as after a reconnect, and from another session: duplicates.
    let again = report(
        &app,
        sid,
        3,
        vec![episode(1, 9.0, &[]), episode(2, 9.0, &[])],
    )
    .await
    .expect("taken");
    assert_eq!((again.stored, again.duplicates, again.surplus), (0, 2, 0));
    let other = open_session(&app, &run.id).await;
    let mixed = report(
        &app,
        &other.session_id,
        3,
        vec![
            episode(2, 9.0, &[]),
            episode(3, 7.0, &[]),
            episode(4, 0.0, &[]),
            episode(5, 0.0, &[]),
        ],
    )
    .await
    .expect("taken");
    assert_eq!((mixed.stored, mixed.duplicates, mixed.surplus), (1, 1, 2));
    let e = mixed.evaluation.expect("evaluated");
    assert_eq!(e.episodes, 3);
    assert!((e.mean_return - 25.0 / 3.0).abs() < 1e-12);
    assert_eq!(mixed.best_version, 3);

    // A restart keeps the episodes, the evaluations and the best version; a resend after it
    // is still a duplicate.
    app.server.shutdown().await.expect("clean shutdown");
    let app = spawn_app_in(dir.path(), 4096).await;
    let restored = get_run(&app, &run.id).await;
    assert_eq!(restored.best_version, 3);
    assert_eq!(evaluation_of(&restored, 3).map(|e| e.episodes), Some(3));
    assert_eq!(evaluation_of(&restored, 2).and_then(|e| e.score), Some(5.0));
    let after = report(&app, sid, 3, vec![episode(3, 7.0, &[])])
        .await
        .expect("taken");
    assert_eq!((after.stored, after.duplicates), (0, 1));
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn hostile_reports_are_refused_naming_the_field_and_store_nothing() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, reported_spec(3, 3, None)).await;
    let session = open_session(&app, &run.id).await;
    let sid = session.session_id.as_str();
    collect_iteration(&app, &run.id, sid, 1).await;

    let good = episode(1, 1.0, &[("success", 1.0)]);
    let many_metrics: Vec<(String, f64)> = (0..33).map(|k| (format!("m{k}"), 0.0)).collect();
    let crowded = pb::EvaluationEpisode {
        metrics: many_metrics.into_iter().collect(),
        ..good.clone()
    };
    let cases: Vec<(u32, Vec<pb::EvaluationEpisode>, &str)> = vec![
        (2, vec![], "episodes:"),
        (
            2,
            (0..1001).map(|k| episode(k, 0.0, &[])).collect(),
            "episodes:",
        ),
        (
            2,
            vec![good.clone(), episode(2, f64::NAN, &[])],
            "episodes[1].total_return:",
        ),
        (
            2,
            vec![episode(2, f64::NEG_INFINITY, &[])],
            "episodes[0].total_return:",
        ),
        (
            2,
            vec![pb::EvaluationEpisode {
                steps: 0,
                ..good.clone()
            }],
            "episodes[0].steps:",
        ),
        (
            2,
            vec![good.clone(), episode(7, 1.0, &[("<script>", 1.0)])],
            "episodes[1].metrics:",
        ),
        (
            2,
            vec![episode(7, 1.0, &[("x", f64::INFINITY)])],
            "episodes[0].metrics[x]:",
        ),
        (2, vec![crowded], "episodes[0].metrics:"),
        (2, vec![good.clone(), good.clone()], "episodes[1].seed:"),
        (1, vec![good.clone()], "policy_version:"),
        (0, vec![good.clone()], "policy_version:"),
        (9, vec![good.clone()], "policy_version:"),
    ];
    for (version, episodes, field) in cases {
        let status = report(&app, sid, version, episodes).await.expect_err(field);
        assert_eq!(status.code(), Code::InvalidArgument, "{field}: {status:?}");
        assert!(status.message().starts_with(field), "{field}: {status:?}");
        assert!(status.message().len() < 600, "{status:?}");
    }
    let unknown = report(&app, "ses-nobody", 2, vec![good.clone()])
        .await
        .expect_err("no such session");
    assert_eq!(unknown.code(), Code::NotFound);
    // Nothing of the refused reports was stored: a first good report stores all of its own.
    assert_eq!(evaluation_of(&get_run(&app, &run.id).await, 2), None);
    let first = report(&app, sid, 2, vec![good]).await.expect("taken");
    assert_eq!(first.stored, 1);

    // Runs the server evaluates itself, or that ask for no evaluation, refuse reports.
    let mut none = reported_spec(2, 0, None);
    none.name = "no-evaluation".into();
    let quiet = create_run(&app, none).await;
    let quiet_session = open_session(&app, &quiet.id).await;
    let status = report(
        &app,
        &quiet_session.session_id,
        2,
        vec![episode(1, 0.0, &[])],
    )
    .await
    .expect_err("no evaluation episodes");
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    let track = EnvSpec {
        name: "track".into(),
        seed: 1,
        horizon: Some(50),
        image: None,
    };
    let spec = apprentice::envs::run_spec(track, Algorithm::Dagger).expect("the track");
    let builtin = create_run(&app, pb::RunSpec::from(&spec)).await;
    let builtin_session = open_session(&app, &builtin.id).await;
    let status = report(
        &app,
        &builtin_session.session_id,
        2,
        vec![episode(1, 0.0, &[])],
    )
    .await
    .expect_err("the server evaluates it");
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    app.server.shutdown().await.expect("clean shutdown");
}

/// The built-in worker, on a run whose validation comes from the workers, reports the same
/// episodes the server would have run itself: the same seeds, the same policy, the same
/// numbers, and so the same best version.
/// Episodes of `scores` on the run's evaluation seeds `first`, `first + 1`, ...
fn on_seeds(run_seed: u64, first: u32, scores: &[f64]) -> Vec<pb::EvaluationEpisode> {
    (first..)
        .zip(scores)
        .map(|(k, &r)| episode(evaluation_seed(run_seed, k), r, &[]))
        .collect()
}

fn requested(answer: &pb::ReportEvaluationResponse) -> Vec<(u32, Vec<u64>)> {
    answer
        .evaluation_requests
        .iter()
        .map(|r| (r.policy_version, r.seeds.clone()))
        .collect()
}

#[tokio::test]
async fn the_race_asks_for_paired_episodes_until_the_lucky_version_is_found_out() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, reported_spec(2, 3, None)).await;
    let seed = run.spec.as_ref().expect("spec").seed;
    let seeds = |range: std::ops::Range<u32>| -> Vec<u64> {
        range.map(|k| evaluation_seed(seed, k)).collect()
    };
    let session = open_session(&app, &run.id).await;
    let sid = session.session_id.as_str();
    collect_iteration(&app, &run.id, sid, 1).await;
    // Version 2 draws three good starts: 12.5 on average.
    let answer = report(&app, sid, 2, on_seeds(seed, 0, &[12.0, 13.0, 12.5]))
        .await
        .expect("taken");
    assert_eq!(answer.best_version, 2);
    assert!(answer.evaluation_requests.is_empty(), "no one to race");
    let interval = answer
        .evaluation
        .and_then(|e| e.interval)
        .expect("an interval");
    // 12.5 ± 4.3027 · 0.5 / √3
    assert_eq!(
        (interval.episodes, interval.mean, interval.std),
        (3, 12.5, 0.5)
    );
    assert!(
        (interval.low - (12.5 - 1.242_083)).abs() < 1e-5,
        "{interval:?}"
    );

    collect_iteration(&app, &run.id, sid, 2).await;
    // Version 3: 12.1, less than version 2 by noise only (the differences straddle 0).
    let answer = report(&app, sid, 3, on_seeds(seed, 0, &[11.0, 13.2, 12.1]))
        .await
        .expect("taken");
    assert_eq!(
        answer.best_version, 2,
        "the leader stands while the race runs"
    );
    assert_eq!(requested(&answer), vec![(2, seeds(3..6)), (3, seeds(3..6))]);
    // Every worker reads the requests in its session and its acks too.
    let reopened = open_session(&app, &run.id).await;
    assert_eq!(reopened.evaluation_requests.len(), 2);

    // A seed nobody asked for, past the 3 counted, is surplus; the asked ones are stored.
    let answer = report(&app, sid, 2, vec![episode(999, 50.0, &[])])
        .await
        .expect("taken");
    assert_eq!((answer.stored, answer.surplus), (0, 1));
    let answer = report(&app, sid, 2, on_seeds(seed, 3, &[9.0, 10.0, 9.5]))
        .await
        .expect("taken");
    assert_eq!(answer.stored, 3);
    assert_eq!(
        answer.best_version, 3,
        "version 3 leads on the common seeds"
    );
    assert_eq!(requested(&answer), vec![(3, seeds(3..6))]);
    let answer = report(&app, sid, 3, on_seeds(seed, 3, &[12.0, 13.0, 12.5]))
        .await
        .expect("taken");
    // Six paired differences, mean 1.3: still within noise; three more seeds each.
    assert_eq!(requested(&answer), vec![(3, seeds(6..9)), (2, seeds(6..9))]);
    report(&app, sid, 2, on_seeds(seed, 6, &[9.0, 9.5, 10.0]))
        .await
        .expect("taken");
    let answer = report(&app, sid, 3, on_seeds(seed, 6, &[12.5, 12.0, 13.0]))
        .await
        .expect("taken");
    // Nine differences, mean 1.87 ± 1.28: version 3 is better, and the race is settled.
    assert!(answer.evaluation_requests.is_empty(), "{answer:?}");
    assert_eq!(answer.best_version, 3);

    let finished = get_run(&app, &run.id).await;
    assert_eq!(finished.best_version, 3);
    let lucky = evaluation_of(&finished, 2).expect("evaluated");
    assert_eq!(lucky.episodes, 9);
    let interval = lucky.interval.expect("an interval");
    assert!((interval.mean - 94.5 / 9.0).abs() < 1e-9, "{interval:?}");
    assert!(interval.low < interval.mean && interval.mean < interval.high);
    // The HTTP JSON and the metrics API carry the same interval.
    let url = format!("{}/v1/runs/{}", app.server.http_url(), run.id);
    let json: serde_json::Value = http()
        .get(&url)
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    let first = &json["iterations"][0]["evaluation"]["interval"];
    assert_eq!(first["episodes"], 9);
    assert_eq!(first["high"], interval.high);
    let metrics: serde_json::Value = http()
        .get(format!("{url}/metrics"))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    assert_eq!(
        metrics["iterations"][1]["evaluation"]["interval"]["episodes"],
        9
    );
    let prometheus = http()
        .get(format!("{}/metrics", app.server.http_url()))
        .send()
        .await
        .expect("get")
        .text()
        .await
        .expect("text");
    let best = evaluation_of(&finished, 3)
        .and_then(|e| e.interval)
        .expect("best");
    assert!(
        prometheus.contains(&format!(
            "apprentice_validation_score{{run=\"{}\",version=\"best\",bound=\"low\"}} {}",
            run.id, best.low
        )),
        "{prometheus}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn the_built_in_worker_reports_what_the_server_would_have_measured() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let track = EnvSpec {
        name: "track".into(),
        seed: 3,
        horizon: Some(120),
        image: None,
    };
    let mut spec = apprentice::envs::run_spec(track, Algorithm::Dagger).expect("the track");
    spec.iterations = 3;
    spec.quota.episodes = 2;
    spec.evaluation_episodes = Some(2);
    spec.seed = 5;
    let mut by_workers = spec.clone();
    by_workers.name = "track-reported".into();
    by_workers.validation.source = Some(apprentice::domain::EvaluationSource::Workers);
    let mut results = Vec::new();
    for spec in [spec, by_workers] {
        let run = create_run(&app, pb::RunSpec::from(&spec)).await;
        worker::run_workers(
            WorkerOptions {
                server: app.server.grpc_url(),
                run_id: run.id.clone(),
                env: None,
                workers: 1,
                batch_steps: 64,
                name: "evaluations-test".into(),
                token: Some(WORKER_TOKEN.into()),
                tls: Default::default(),
            },
            tokio_util::sync::CancellationToken::new(),
            Arc::new(WorkerStats::default()),
        )
        .await
        .expect("the run completes");
        results.push(get_run(&app, &run.id).await);
    }
    let (server, workers) = (&results[0], &results[1]);
    assert_eq!(workers.status, pb::RunStatus::Completed as i32);
    assert_eq!(workers.iterations.len(), 3);
    for (s, w) in server.iterations.iter().zip(&workers.iterations) {
        let (s, w) = (
            s.evaluation.as_ref().expect("the server evaluated"),
            w.evaluation.as_ref().expect("the worker reported"),
        );
        assert_eq!(s.source, pb::EvaluationSource::Server as i32);
        assert_eq!(w.source, pb::EvaluationSource::Workers as i32);
        // The race for the best version asked both for the same further episodes.
        assert!(w.episodes >= 2);
        assert_eq!(w.episodes, s.episodes, "server {s:?}, worker {w:?}");
        let (si, wi) = (
            s.interval.expect("the server's interval"),
            w.interval.expect("the worker's interval"),
        );
        assert_eq!(si.episodes, wi.episodes);
        assert!((si.low - wi.low).abs() < 1e-9 && (si.high - wi.high).abs() < 1e-9);
        assert!(
            (s.mean_return - w.mean_return).abs() < 1e-9,
            "server {s:?}, worker {w:?}"
        );
        assert!((s.mean_steps - w.mean_steps).abs() < 1e-9);
        assert!(w.metrics.contains_key("falls_per_lap") && w.metrics.contains_key("laps"));
        assert!((s.laps - w.laps).abs() < 1e-9, "server {s:?}, worker {w:?}");
    }
    assert_eq!(server.best_version, workers.best_version);
    app.server.shutdown().await.expect("clean shutdown");
}
