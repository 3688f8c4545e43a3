//! The labeling page and the dashboard in a real browser: Debian's headless Chromium, driven
//! through chromedriver with `fantoccini`, labels requests by keyboard and the labels are stored.
//! They run when `APPRENTICE_BROWSER_TESTS=1` (`.ci/run` sets it, and installs `chromium` and
//! `chromium-driver`); otherwise they say they were skipped and pass.

use std::process::Stdio;
use std::time::Duration;

use crate::common::*;
use apprentice::domain::EnvSpec;
use apprentice::proto as pb;
use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::error::CmdError;
use fantoccini::key::Key;
use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};

const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
const CHROMIUM: &str = "/usr/bin/chromium";
const ENABLE: &str = "APPRENTICE_BROWSER_TESTS";
/// What chromedriver prints on stdout once it listens, before the port it chose.
const STARTED: &str = "ChromeDriver was started successfully on port ";

/// Whether the browser tests run: only with `APPRENTICE_BROWSER_TESTS=1`, and then Chromium and
/// chromedriver must be installed (the test fails at once if not). Otherwise the test says so on
/// stderr (past the test harness's capture, so `cargo test` shows it) and passes.
pub(crate) fn browser_tests_enabled(test: &str) -> bool {
    if std::env::var(ENABLE).as_deref() == Ok("1") {
        assert!(
            std::path::Path::new(CHROMEDRIVER).exists() && std::path::Path::new(CHROMIUM).exists(),
            "{ENABLE}=1, but the browser tests need Debian's chromium and chromium-driver \
             ({CHROMIUM}, {CHROMEDRIVER}): apt-get install chromium chromium-driver (.ci/run does)"
        );
        return true;
    }
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "web::{test}: skipped: set {ENABLE}=1 (needs chromium and chromium-driver)"
    );
    false
}

/// A TCP port nothing listens on now (the OS's pick, let go at once).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|listener| listener.local_addr())
        .map(|address| address.port())
        .expect("a free port")
}

/// chromedriver on a free port, which it reports on stdout once it listens; killed on drop.
pub(crate) struct Driver {
    _child: Child,
    url: String,
}

impl Driver {
    /// Starts chromedriver on a port found free, and on another if it cannot take that one
    /// (another process took it meanwhile; `--port=0` is no better: chromedriver then
    /// sometimes reports "IPv4 port not available" and exits).
    pub(crate) async fn start() -> Driver {
        let mut printed = Vec::new();
        for _ in 0..5 {
            match Self::start_on(free_port()).await {
                Ok(driver) => return driver,
                Err(seen) => printed.push(seen),
            }
        }
        panic!("chromedriver did not report its port (\"{STARTED}N.\") in 5 tries; it printed {printed:?}")
    }

    async fn start_on(port: u16) -> Result<Driver, Vec<String>> {
        let mut child = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .unwrap_or_else(|e| panic!("{CHROMEDRIVER} does not start: {e}"));
        let mut lines = BufReader::new(child.stdout.take().expect("piped stdout")).lines();
        let mut seen = Vec::new();
        let reported = tokio::time::timeout(Duration::from_secs(30), async {
            while let Ok(Some(line)) = lines.next_line().await {
                if let Some(rest) = line.strip_prefix(STARTED) {
                    return rest.trim_end_matches('.').parse::<u16>().ok();
                }
                seen.push(line);
            }
            None
        })
        .await
        .ok()
        .flatten();
        let Some(port) = reported else {
            return Err(seen);
        };
        // chromedriver keeps logging to stdout: drain it so it never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        Ok(Driver {
            _child: child,
            url: format!("http://127.0.0.1:{port}"),
        })
    }

    /// A new headless Chromium session with its own profile in `profile`.
    pub(crate) async fn session(&self, profile: &std::path::Path) -> Client {
        let capabilities = json!({
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": CHROMIUM, "args": [
                "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--window-size=1200,1000",
                format!("--user-data-dir={}", profile.display()),
            ]}
        });
        let Value::Object(capabilities) = capabilities else {
            unreachable!("an object")
        };
        ClientBuilder::new(hyper_util::client::legacy::connect::HttpConnector::new())
            .capabilities(capabilities)
            .connect(&self.url)
            .await
            .unwrap_or_else(|e| panic!("no session: {e}"))
    }
}

/// The text of the element `css`, or empty while it is missing (or replaced under the lookup).
pub(crate) async fn text(browser: &Client, css: &str) -> String {
    let found = match browser.find(Locator::Css(css)).await {
        Ok(element) => element.text().await,
        Err(e) => Err(e),
    };
    match found {
        Ok(text) => text,
        Err(CmdError::Standard(_)) => String::new(),
        Err(e) => panic!("webdriver call: {e}"),
    }
}

/// Presses and releases each key in turn on the keyboard.
pub(crate) async fn press(browser: &Client, keys: &[Key]) {
    let actions = keys
        .iter()
        .fold(KeyActions::new("keyboard".into()), |actions, &key| {
            actions
                .then(KeyAction::Down { value: key.into() })
                .then(KeyAction::Up { value: key.into() })
        });
    browser.perform_actions(actions).await.expect("key actions");
}

/// Waits (for an observable change, with a guard) until `css` shows text other than `not`.
pub(crate) async fn wait_for_text(browser: &Client, css: &str, not: &str) -> String {
    for _ in 0..300 {
        let shown = text(browser, css).await;
        if !shown.is_empty() && shown != not && shown != "–" {
            return shown;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{css} never changed from {not:?}");
}

/// How many elements `css` matches.
pub(crate) async fn count(browser: &Client, css: &str) -> u64 {
    let script = format!("return document.querySelectorAll({css:?}).length");
    browser
        .execute(&script, Vec::new())
        .await
        .expect("the script runs")
        .as_u64()
        .unwrap_or(0)
}

/// What the dashboard handed uPlot for the chart `id` (`window.apprenticeCharts[id]`:
/// `{title, labels, data, log}`), null while it draws none.
async fn chart_data(browser: &Client, id: &str) -> Value {
    let script = format!("return (window.apprenticeCharts || {{}})[{id:?}] || null");
    browser
        .execute(&script, Vec::new())
        .await
        .expect("the script runs")
}

/// A JSON array of numbers as f64 (a null is NaN, so it equals nothing).
fn numbers(values: &Value) -> Vec<f64> {
    values
        .as_array()
        .unwrap_or_else(|| panic!("an array: {values}"))
        .iter()
        .map(|v| v.as_f64().unwrap_or(f64::NAN))
        .collect()
}

/// The points (non-null values) of `chart["data"][series]`.
fn points(chart: &Value, series: usize) -> usize {
    chart["data"][series]
        .as_array()
        .map_or(0, |values| values.iter().filter(|v| !v.is_null()).count())
}

/// Waits (for the page's next polls, with a guard) until the chart `id`'s series `series` has
/// `want` points.
async fn wait_for_points(browser: &Client, id: &str, series: usize, want: usize) -> Value {
    let mut seen = Value::Null;
    for _ in 0..300 {
        seen = chart_data(browser, id).await;
        if points(&seen, series) == want {
            return seen;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("chart {id} never had {want} points in series {series}: {seen}");
}

#[tokio::test]
async fn a_person_labels_requests_through_the_page_by_keyboard() {
    if !browser_tests_enabled("a_person_labels_requests_through_the_page_by_keyboard") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(10, 1000, 1);
    spec.name = "web-labels".into();
    spec.environment = Some(pb::Environment {
        name: "track".into(),
        seed: 1,
        horizon: 0,
        image: 0,
    });
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        order: pb::QueueOrder::OldestFirst as i32,
        fit_deadline_seconds: None,
        webhook: None,
        budget_per_iteration: None,
        ..Default::default()
    });
    spec.observation_names = (0..9)
        .map(|k| format!("ray {k}"))
        .chain(["speed".to_string()])
        .collect();
    let run = create_run(&app, spec).await;

    // Three real states of the track, with the car's pose for the drawing.
    let mut env = apprentice::envs::make(&EnvSpec {
        name: "track".into(),
        seed: 1,
        horizon: None,
        image: None,
    })
    .expect("track");
    let mut observation = env.reset(3);
    let mut states = Vec::new();
    for t in 0..3 {
        let expert = env.expert_action();
        let simulator_state = env.simulator_state();
        let next = env.step(&expert).observation;
        states.push(pb::Step {
            episode: 1,
            t,
            observation: std::mem::replace(&mut observation, next),
            executed_action: Some(continuous(&[0.0, 0.5])),
            learner_action: Some(continuous(&[0.0, 0.0])),
            expert_label: None,
            reward: 0.0,
            done: false,
            policy_version: 1,
            beta: 1.0,
            expert_executed: true,
            simulator_state,
            ..Default::default()
        });
    }
    let session = open_session(&app, &run.id).await;
    assert!(stream(&app, vec![batch(&session.session_id, 1, states)]).await[0].is_ok());

    let driver = Driver::start().await;
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = driver.session(profile.path()).await;
    let page = format!(
        "{}/label#run={}&token={LABELER_TOKEN}&labeler=web-person",
        app.server.http_url(),
        run.id
    );
    browser.goto(&page).await.expect("the labeling page opens");

    let mut shown = String::from("–");
    let mut labeled = Vec::new();
    for k in 0..3 {
        shown = wait_for_text(&browser, "#request", &shown).await;
        if k == 0 {
            // The values are named as the spec names them, and the page's lease is short.
            let names = browser
                .execute(
                    "return [...document.querySelectorAll('#observation th')].map(th => th.textContent)",
                    Vec::new(),
                )
                .await
                .expect("the observation table");
            assert_eq!(names[0], "ray 0", "{names}");
            assert_eq!(names[9], "speed", "{names}");
            let leased = http_as(LABELER_TOKEN)
                .get(format!(
                    "{}/v1/runs/{}/queue?state=leased",
                    app.server.http_url(),
                    run.id
                ))
                .send()
                .await
                .expect("the queue")
                .json::<serde_json::Value>()
                .await
                .expect("json");
            let expires = leased[0]["lease_expires_at_ms"].as_i64().expect("a lease");
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .expect("after 1970")
                .as_millis() as i64;
            assert!(
                expires - now <= 61_000,
                "the page leases for a minute: {leased}"
            );
        }
        labeled.push(shown.clone());
        // Steer right twice (the learner proposed 0), then submit: all by keyboard.
        press(&browser, &[Key::Right, Key::Right, Key::Enter]).await;
    }
    let done = wait_for_text(&browser, "#mine", "2").await;
    assert_eq!(done, "3", "the page counted three labels");
    let shot = browser.screenshot().await.expect("a screenshot");
    assert!(
        shot.starts_with(b"\x89PNG") && shot.len() > 1000,
        "the page rendered"
    );
    browser.close().await.expect("the session ends");

    let stats = queue_stats(&app, &run.id).await;
    assert_eq!(stats["labeled"], 3, "{stats}");
    assert_eq!(stats["labels_by_labeler"], json!([["web-person", 3]]));
    let distinct: std::collections::HashSet<&String> = labeled.iter().collect();
    assert_eq!(
        distinct.len(),
        3,
        "three different requests were shown: {labeled:?}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_person_labels_a_multi_discrete_request_with_one_choice_per_component() {
    if !browser_tests_enabled(
        "a_person_labels_a_multi_discrete_request_with_one_choice_per_component",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(2, 1000, 1);
    spec.name = "web-multi-discrete".into();
    spec.action_space = Some(pb::ActionSpace {
        kind: Some(pb::action_space::Kind::MultiDiscrete(
            pb::MultiDiscreteSpace { nvec: vec![3, 2] },
        )),
    });
    spec.learner = None;
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        ..Default::default()
    });
    spec.beta = Some(learner_acts());
    let run = create_run(&app, spec).await;
    let proposed = pb::Action {
        indices: vec![0, 0],
        ..Default::default()
    };
    let step = pb::Step {
        episode: 1,
        observation: vec![0.25, -0.5],
        executed_action: Some(proposed.clone()),
        learner_action: Some(proposed),
        policy_version: 1,
        beta: 1.0,
        expert_executed: true,
        ..Default::default()
    };
    let session = open_session(&app, &run.id).await;
    assert!(stream(&app, vec![batch(&session.session_id, 1, vec![step])]).await[0].is_ok());

    let driver = Driver::start().await;
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = driver.session(profile.path()).await;
    let page = format!(
        "{}/label#run={}&token={LABELER_TOKEN}&labeler=web-person",
        app.server.http_url(),
        run.id
    );
    browser.goto(&page).await.expect("the labeling page opens");
    wait_for_text(&browser, "#request", "–").await;
    assert_eq!(text(&browser, "#proposal").await, "action 0, action 0");
    for (component, value) in [("action-0", "2"), ("action-1", "1")] {
        browser
            .find(Locator::Id(component))
            .await
            .expect("one choice per component")
            .select_by_value(value)
            .await
            .expect("the choice is made");
    }
    browser
        .find(Locator::Id("submit"))
        .await
        .expect("the submit button")
        .click()
        .await
        .expect("submitted");
    let done = wait_for_text(&browser, "#mine", "0").await;
    assert_eq!(done, "1", "the page counted the label");
    browser.close().await.expect("the session ends");

    let key = app.server.service.runs.run(&run.id).expect("run").key;
    let url = format!(
        "sqlite://{}?mode=ro",
        app.server
            .service
            .runs
            .database_path()
            .expect("a SQLite store")
            .display()
    );
    let pool = sqlx::SqlitePool::connect(&url)
        .await
        .expect("open read-only");
    let label: Vec<u8> = sqlx::query_scalar(
        "SELECT expert_label FROM steps WHERE run_key = ? AND expert_label IS NOT NULL",
    )
    .bind(key)
    .fetch_one(&pool)
    .await
    .expect("the stored label");
    let space = apprentice::domain::ActionSpace::MultiDiscrete { nvec: vec![3, 2] };
    assert_eq!(
        apprentice::store::codec::decode_action(&label, &space),
        Some(apprentice::domain::Action::MultiDiscrete(vec![2, 1]))
    );
    pool.close().await;
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn the_dashboard_draws_a_runs_iterations_and_marks_the_best_version() {
    if !browser_tests_enabled("the_dashboard_draws_a_runs_iterations_and_marks_the_best_version") {
        return;
    }
    use apprentice::domain::Algorithm;
    use apprentice::worker::{self, WorkerOptions, WorkerStats};

    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let track = EnvSpec {
        name: "track".into(),
        seed: 1,
        horizon: Some(100),
        image: None,
    };
    let mut spec = apprentice::envs::run_spec(track, Algorithm::Dagger).expect("the track");
    spec.iterations = 3;
    spec.quota.episodes = 2;
    spec.evaluation_episodes = Some(1);
    let run = create_run(&app, pb::RunSpec::from(&spec)).await;
    worker::run_workers(
        WorkerOptions {
            server: app.server.grpc_url(),
            run_id: run.id.clone(),
            env: None,
            workers: 1,
            batch_steps: 64,
            name: "dashboard-test".into(),
            token: Some(WORKER_TOKEN.into()),
            tls: Default::default(),
        },
        tokio_util::sync::CancellationToken::new(),
        std::sync::Arc::new(WorkerStats::default()),
    )
    .await
    .expect("the run completes");
    let finished = get_run(&app, &run.id).await;

    let driver = Driver::start().await;
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = driver.session(profile.path()).await;
    let page = format!(
        "{}/dashboard#run={}&token={ADMIN_TOKEN}",
        app.server.http_url(),
        run.id
    );
    browser.goto(&page).await.expect("the dashboard opens");
    assert_eq!(wait_for_text(&browser, "#status", "–").await, "completed");
    assert_eq!(
        text(&browser, "#best").await,
        finished.best_version.to_string()
    );
    // One table row and one chart point per iteration; the best version's row is marked.
    // The status is drawn before the versions table: wait for the table's best row.
    assert_eq!(
        wait_for_text(&browser, "#versions tr.best td:nth-child(2)", "").await,
        finished.best_version.to_string()
    );
    assert_eq!(count(&browser, "#versions tr").await, 3);
    // The track counts laps: its falls-per-lap panel is drawn, one point per iteration.
    let falls = wait_for_points(&browser, "chart-falls", 1, 3).await;
    assert_eq!(numbers(&falls["data"][0]), [1.0, 2.0, 3.0], "{falls}");
    let data = wait_for_points(&browser, "chart-data", 1, 3).await;
    let sizes: Vec<f64> = finished
        .iterations
        .iter()
        .map(|s| s.dataset_size as f64)
        .collect();
    assert_eq!(numbers(&data["data"][1]), sizes, "{data}");
    assert_eq!(text(&browser, "#steps").await, finished.steps.to_string());
    browser.close().await.expect("the session ends");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn the_dashboard_shows_evaluations_workers_report_after_the_iteration_is_drawn() {
    if !browser_tests_enabled(
        "the_dashboard_shows_evaluations_workers_report_after_the_iteration_is_drawn",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(3, 30, 2);
    spec.evaluation_episodes = Some(2);
    spec.validation = Some(pb::Validation {
        metric: "crashes".into(),
        goal: pb::ValidationGoal::Minimize as i32,
        ..Default::default()
    });
    let run = create_run(&app, spec).await;
    let session = open_session(&app, &run.id).await;
    let acks = stream(
        &app,
        vec![batch(&session.session_id, 1, steps(1, 0, 30, 3, 1))],
    )
    .await;
    assert!(acks[0].is_ok());
    wait_for_version(&app, &run.id, 1).await;

    let driver = Driver::start().await;
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = driver.session(profile.path()).await;
    let page = format!(
        "{}/dashboard#run={}&token={ADMIN_TOKEN}",
        app.server.http_url(),
        run.id
    );
    browser.goto(&page).await.expect("the dashboard opens");
    let evaluated = "#versions tr td:nth-child(10)";
    assert_eq!(wait_for_text(&browser, evaluated, "").await, "0/2");
    assert_eq!(
        text(&browser, "#validation").await,
        "crashes (min), 2 ep. by workers"
    );

    // The worker's report arrives after the row was drawn; the next poll brings it.
    let episode = |seed, crashes| pb::EvaluationEpisode {
        seed,
        total_return: 3.0,
        steps: 30,
        metrics: [("crashes".to_string(), crashes)].into(),
    };
    app.rollouts()
        .report_evaluation(pb::ReportEvaluationRequest {
            session_id: session.session_id.clone(),
            policy_version: 2,
            episodes: vec![episode(1, 1.0), episode(2, 2.0)],
        })
        .await
        .expect("the report is taken");
    assert_eq!(
        wait_for_text(&browser, evaluated, "0/2").await,
        "2/2 workers"
    );
    assert_eq!(
        text(&browser, "#versions tr td:nth-child(9)").await,
        "1.500"
    );
    assert_eq!(
        text(&browser, "#versions tr td:nth-child(11)").await,
        "crashes 1.50"
    );
    let score = wait_for_points(&browser, "chart-score", 1, 1).await;
    assert_eq!(numbers(&score["data"][1]), [1.5], "{score}");
    assert_eq!(
        text(&browser, "#versions tr.best td:nth-child(2)").await,
        "2"
    );
    browser.close().await.expect("the session ends");
    app.server.shutdown().await.expect("clean shutdown");
}

/// The dashboard's lifecycle: a collecting run no worker was seen on for over five minutes
/// (by the server's clock, moved by hand) is flagged, in the list and on its card; the
/// buttons cancel, archive and delete it, each after a confirmation.
#[tokio::test]
async fn the_dashboard_flags_a_run_without_workers_and_cancels_archives_and_deletes_it() {
    if !browser_tests_enabled(
        "the_dashboard_flags_a_run_without_workers_and_cancels_archives_and_deletes_it",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let clock = std::sync::Arc::new(apprentice::clock::ManualClock::new(
        apprentice::clock::now_ms(),
    ));
    let app = spawn_app_with_clock(dir.path(), 4096, "127.0.0.1:0", clock.clone()).await;
    let run = create_run(&app, continuous_spec(3, 100, 2)).await;
    open_session(&app, &run.id).await;
    clock.advance(6 * 60 * 1000);

    let driver = Driver::start().await;
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = driver.session(profile.path()).await;
    let page = format!(
        "{}/dashboard#run={}&token={ADMIN_TOKEN}",
        app.server.http_url(),
        run.id
    );
    browser.goto(&page).await.expect("the dashboard opens");
    assert_eq!(wait_for_text(&browser, "#status", "–").await, "collecting");
    let seen = wait_for_text(&browser, "#last-worker", "–").await;
    assert!(seen.contains("no worker for 5 min"), "{seen}");
    assert!(text(&browser, "#runs").await.contains("no worker"));
    let listed = format!("#runs tr[data-run={:?}]", run.id);
    assert_eq!(count(&browser, &listed).await, 1, "the run is listed");

    // Each button asks first; accepted, it acts.
    let click = |id: &'static str| {
        let browser = &browser;
        async move {
            browser
                .find(Locator::Id(id))
                .await
                .expect("the button")
                .click()
                .await
                .expect("click");
            browser
                .accept_alert()
                .await
                .expect("the confirmation is asked and accepted");
        }
    };
    click("cancel-run").await;
    assert_eq!(
        wait_for_text(&browser, "#status", "collecting").await,
        "cancelled"
    );
    assert!(
        !text(&browser, "#runs").await.contains("no worker"),
        "a cancelled run is not stale"
    );
    assert_eq!(
        get_run(&app, &run.id).await.status,
        pb::RunStatus::Cancelled as i32
    );

    click("archive-run").await;
    assert_eq!(
        wait_for_text(&browser, "#status", "cancelled").await,
        "cancelled (archived)"
    );
    assert!(get_run(&app, &run.id).await.archived);
    assert_eq!(
        count(&browser, &listed).await,
        0,
        "hidden from the list: {}",
        text(&browser, "#runs").await
    );

    click("delete-run").await;
    let said = wait_for_text(&browser, "#action-result", "").await;
    let said = if said.contains("archived") {
        wait_for_text(&browser, "#action-result", &said).await
    } else {
        said
    };
    assert!(said.starts_with(&format!("deleted {}", run.id)), "{said}");
    let status = app
        .runs()
        .get_run(pb::GetRunRequest {
            run_id: run.id.clone(),
        })
        .await
        .expect_err("deleted");
    assert_eq!(status.code(), tonic::Code::NotFound);
    browser.close().await.expect("the session ends");
    app.server.shutdown().await.expect("clean shutdown");
}

/// Two runs of the user's own simulator with negative returns, reported by workers on two
/// episodes each: the run view plots each validated score with its 95 % interval as a band and
/// no falls-per-lap or IPM-gap panel (the runs have neither); the runs table filters by status
/// and shows the best version's interval; ticking both runs and comparing puts them in the URL
/// and plots their scores against the labels used (|D|) and against iterations, as the
/// metrics API has them, to the last bit.
#[tokio::test]
async fn the_dashboard_plots_negative_scores_with_bands_and_compares_two_runs() {
    if !browser_tests_enabled(
        "the_dashboard_plots_negative_scores_with_bands_and_compares_two_runs",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let episode = |seed, total_return| pb::EvaluationEpisode {
        seed,
        total_return,
        steps: 20,
        metrics: Default::default(),
    };
    // Run a: 30 steps an iteration, 3 iterations (still collecting after two);
    // run b: 20 steps an iteration, 2 iterations (completed), so |D| differs between them.
    let plans = [
        ("compare-a", 30, 3, [[-3.0, -5.0], [-1.0, -2.0]]),
        ("compare-b", 20, 2, [[-10.0, -6.0], [-4.0, 0.5]]),
    ];
    let mut ids = Vec::new();
    for (name, quota, iterations, returns) in plans {
        let mut spec = continuous_spec(3, quota, iterations);
        spec.name = name.into();
        spec.evaluation_episodes = Some(2);
        let run = create_run(&app, spec).await;
        let session = open_session(&app, &run.id).await;
        for (k, [first, second]) in returns.into_iter().enumerate() {
            let iteration = k as u32 + 1;
            let sent = steps(u64::from(iteration), 0, quota, 3, iteration);
            let acks = stream(
                &app,
                vec![batch(&session.session_id, u64::from(iteration), sent)],
            )
            .await;
            assert!(acks[0].is_ok(), "{:?}", acks[0]);
            let version = wait_for_version(&app, &run.id, iteration).await.version;
            app.rollouts()
                .report_evaluation(pb::ReportEvaluationRequest {
                    session_id: session.session_id.clone(),
                    policy_version: version,
                    episodes: vec![episode(1, first), episode(2, second)],
                })
                .await
                .expect("the report is taken");
        }
        ids.push(run.id);
    }
    // The runs as the metrics API has them: (|D|, iteration, score, low, high) per iteration.
    let mut expected = Vec::new();
    for id in &ids {
        let run: Value = http_as(ADMIN_TOKEN)
            .get(format!("{}/v1/runs/{id}", app.server.http_url()))
            .send()
            .await
            .expect("the run")
            .json()
            .await
            .expect("json");
        let rows: Vec<[f64; 5]> = run["iterations"]
            .as_array()
            .expect("iterations")
            .iter()
            .map(|s| {
                let e = &s["evaluation"];
                let number = |v: &Value| v.as_f64().unwrap_or_else(|| panic!("a number: {run}"));
                [
                    number(&s["dataset_size"]),
                    number(&s["iteration"]),
                    number(&e["score"]),
                    number(&e["interval"]["low"]),
                    number(&e["interval"]["high"]),
                ]
            })
            .collect();
        assert_eq!(rows.len(), 2, "{run}");
        assert!(rows.iter().all(|r| r[2] < 0.0), "negative scores: {rows:?}");
        expected.push(rows);
    }
    assert_eq!(expected[0][1][2], -1.5);
    assert_eq!(expected[1][0][2], -8.0);

    let driver = Driver::start().await;
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = driver.session(profile.path()).await;
    let page = format!(
        "{}/dashboard#run={}&token={ADMIN_TOKEN}",
        app.server.http_url(),
        ids[0]
    );
    browser.goto(&page).await.expect("the dashboard opens");

    // The run view: the validated score, its band's low and high edges, by iteration.
    let score = wait_for_points(&browser, "chart-score", 1, 2).await;
    for (series, k) in [(0, 1), (1, 2), (2, 3), (3, 4)] {
        let want: Vec<f64> = expected[0].iter().map(|r| r[k]).collect();
        assert_eq!(numbers(&score["data"][series]), want, "{score}");
    }
    for absent in ["chart-falls", "chart-ipm"] {
        assert_eq!(chart_data(&browser, absent).await, Value::Null, "{absent}");
        assert_eq!(
            count(&browser, &format!("#{absent}:not([hidden])")).await,
            0
        );
    }
    assert_eq!(count(&browser, "#ipm-card[hidden]").await, 1);

    // The runs table: one completed run under the filter, its best version with its interval.
    assert_eq!(count(&browser, "#runs tr").await, 2);
    browser
        .find(Locator::Id("status-filter"))
        .await
        .expect("the filter")
        .select_by_label("completed")
        .await
        .expect("filtered");
    assert_eq!(count(&browser, "#runs tr").await, 1);
    let row = format!("#runs tr[data-run={:?}]", ids[1]);
    let b = get_run(&app, &ids[1]).await;
    assert_eq!(
        text(&browser, &format!("{row} td:nth-child(6)")).await,
        b.best_version.to_string()
    );
    let best = text(&browser, &format!("{row} td:nth-child(7)")).await;
    let mean = if b.best_version == 3 {
        "-1.75 [-"
    } else {
        "-8 [-"
    };
    assert!(best.starts_with(mean), "{best}");
    browser
        .find(Locator::Id("status-filter"))
        .await
        .expect("the filter")
        .select_by_label("all")
        .await
        .expect("unfiltered");

    // Tick both runs and compare: the URL carries them, and both curves are drawn.
    for id in &ids {
        let css = format!("#runs tr[data-run={id:?}] input.pick");
        // The table is drawn again on every poll: a box replaced under the click is found again.
        for attempt in 0.. {
            let clicked = match browser.find(Locator::Css(&css)).await {
                Ok(element) => element.click().await.map(|_| ()),
                Err(e) => Err(e),
            };
            match clicked {
                Ok(()) => break,
                Err(e) if attempt < 5 => eprintln!("ticking {id} again: {e}"),
                Err(e) => panic!("{id}'s box: {e}"),
            }
        }
    }
    browser
        .find(Locator::Id("compare-button"))
        .await
        .expect("the compare button")
        .click()
        .await
        .expect("compared");
    let hash = browser
        .execute("return location.hash", Vec::new())
        .await
        .expect("the script runs");
    let hash = hash.as_str().expect("a string");
    assert!(
        hash.contains(&format!("compare={},{}", ids[0], ids[1])) && hash.contains("token="),
        "{hash}"
    );
    for (chart, x) in [("chart-compare-labels", 0), ("chart-compare-iterations", 1)] {
        let mut drawn = wait_for_points(&browser, chart, 1, 2).await;
        for _ in 0..100 {
            if drawn["labels"].as_array().map_or(0, Vec::len) == 7 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
            drawn = chart_data(&browser, chart).await;
        }
        let labels = drawn["labels"].as_array().expect("labels");
        let xs = drawn["data"][0].as_array().expect("x values");
        for (id, rows) in ids.iter().zip(&expected) {
            let at = labels
                .iter()
                .position(|l| l.as_str() == Some(id))
                .unwrap_or_else(|| panic!("{id} is in the legend: {drawn}"));
            // Each point of the run: its x, its score and its band, where its x is.
            let mut plotted = Vec::new();
            for (j, xv) in xs.iter().enumerate() {
                if !drawn["data"][at][j].is_null() {
                    plotted.push([
                        xv.as_f64().expect("x"),
                        drawn["data"][at][j].as_f64().expect("score"),
                        drawn["data"][at + 1][j].as_f64().expect("low"),
                        drawn["data"][at + 2][j].as_f64().expect("high"),
                    ]);
                }
            }
            let want: Vec<[f64; 4]> = rows.iter().map(|r| [r[x], r[2], r[3], r[4]]).collect();
            assert_eq!(plotted, want, "{chart}, run {id}: {drawn}");
        }
    }
    // Against the labels used, the runs' |D| (30, 60 and 20, 40) make one x axis of four.
    let labels = chart_data(&browser, "chart-compare-labels").await;
    assert_eq!(
        numbers(&labels["data"][0]),
        [20.0, 30.0, 40.0, 60.0],
        "{labels}"
    );
    browser.close().await.expect("the session ends");
    app.server.shutdown().await.expect("clean shutdown");
}
