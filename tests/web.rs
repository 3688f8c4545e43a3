//! The labeling page in a real browser: Debian's headless Chromium, driven through
//! chromedriver's WebDriver API, labels requests by keyboard and the labels are stored.
//! `.ci/run` installs `chromium` and `chromium-driver`.

mod common;

use std::process::{Child, Command, Stdio};
use std::time::Duration;

use apprentice::domain::EnvSpec;
use apprentice::proto as pb;
use common::*;
use serde_json::{json, Value};

const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
const CHROMIUM: &str = "/usr/bin/chromium";

struct Driver {
    child: Child,
    base: String,
    http: reqwest::Client,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Driver {
    async fn start() -> Driver {
        assert!(
            std::path::Path::new(CHROMEDRIVER).exists() && std::path::Path::new(CHROMIUM).exists(),
            "this test needs Debian's chromium and chromium-driver: apt-get install chromium chromium-driver (.ci/run does)"
        );
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let child = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let driver = Driver {
            child,
            base: format!("http://127.0.0.1:{port}"),
            http: reqwest::Client::new(),
        };
        for _ in 0..200 {
            if let Ok(response) = driver
                .http
                .get(format!("{}/status", driver.base))
                .send()
                .await
            {
                if response.status().is_success() {
                    return driver;
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("chromedriver did not become ready");
    }

    async fn call(&self, method: reqwest::Method, path: &str, body: Option<Value>) -> Value {
        let mut request = self.http.request(method, format!("{}{path}", self.base));
        if let Some(body) = body {
            request = request.json(&body);
        }
        let value: Value = request
            .send()
            .await
            .expect("webdriver call")
            .json()
            .await
            .expect("json");
        value["value"].clone()
    }

    async fn session(&self, profile: &std::path::Path) -> String {
        let capabilities = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": CHROMIUM, "args": [
                "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--window-size=1200,1000",
                format!("--user-data-dir={}", profile.display()),
            ]}
        }}});
        let value = self
            .call(reqwest::Method::POST, "/session", Some(capabilities))
            .await;
        value["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session: {value}"))
            .to_string()
    }
}

/// The text of the element `css`, or empty while it is missing.
async fn text(driver: &Driver, session: &str, css: &str) -> String {
    let found = driver
        .call(
            reqwest::Method::POST,
            &format!("/session/{session}/element"),
            Some(json!({"using": "css selector", "value": css})),
        )
        .await;
    let Some(id) = found
        .as_object()
        .and_then(|o| o.values().next())
        .and_then(Value::as_str)
    else {
        return String::new();
    };
    driver
        .call(
            reqwest::Method::GET,
            &format!("/session/{session}/element/{id}/text"),
            None,
        )
        .await
        .as_str()
        .unwrap_or_default()
        .to_string()
}

async fn press(driver: &Driver, session: &str, keys: &[&str]) {
    let actions: Vec<Value> = keys
        .iter()
        .flat_map(|k| {
            [
                json!({"type": "keyDown", "value": k}),
                json!({"type": "keyUp", "value": k}),
            ]
        })
        .collect();
    driver
        .call(
            reqwest::Method::POST,
            &format!("/session/{session}/actions"),
            Some(json!({"actions": [{"type": "key", "id": "keyboard", "actions": actions}]})),
        )
        .await;
}

/// Waits (for an observable change, with a guard) until `css` shows text other than `not`.
async fn wait_for_text(driver: &Driver, session: &str, css: &str, not: &str) -> String {
    for _ in 0..300 {
        let shown = text(driver, session, css).await;
        if !shown.is_empty() && shown != not && shown != "–" {
            return shown;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{css} never changed from {not:?}");
}

#[tokio::test]
async fn a_person_labels_requests_through_the_page_by_keyboard() {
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
    });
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
    driver
        .call(
            reqwest::Method::POST,
            &format!("/session/{browser}/url"),
            Some(json!({"url": page})),
        )
        .await;

    let mut shown = String::from("–");
    let mut labeled = Vec::new();
    for _ in 0..3 {
        shown = wait_for_text(&driver, &browser, "#request", &shown).await;
        labeled.push(shown.clone());
        // Steer right twice (the learner proposed 0), then submit: all by keyboard.
        press(&driver, &browser, &["\u{E014}", "\u{E014}", "\u{E007}"]).await;
    }
    let done = wait_for_text(&driver, &browser, "#mine", "2").await;
    assert_eq!(done, "3", "the page counted three labels");
    let shot = driver
        .call(
            reqwest::Method::GET,
            &format!("/session/{browser}/screenshot"),
            None,
        )
        .await;
    assert!(
        shot.as_str().is_some_and(|png| png.len() > 1000),
        "the page rendered"
    );
    driver
        .call(
            reqwest::Method::DELETE,
            &format!("/session/{browser}"),
            None,
        )
        .await;

    let stats: Value = http()
        .get(format!(
            "{}/v1/runs/{}/queue/stats",
            app.server.http_url(),
            run.id
        ))
        .send()
        .await
        .expect("stats")
        .json()
        .await
        .expect("json");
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
async fn the_dashboard_draws_a_runs_iterations_and_marks_the_best_version() {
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
    spec.evaluation_episodes = 1;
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
    driver
        .call(
            reqwest::Method::POST,
            &format!("/session/{browser}/url"),
            Some(json!({"url": page})),
        )
        .await;
    assert_eq!(
        wait_for_text(&driver, &browser, "#status", "–").await,
        "completed"
    );
    assert_eq!(
        text(&driver, &browser, "#best").await,
        finished.best_version.to_string()
    );
    // One table row and one chart point per iteration; the best version's row is marked.
    let count = |css: &str| {
        let script = format!("return document.querySelectorAll({css:?}).length");
        let driver = &driver;
        let browser = browser.clone();
        async move {
            driver
                .call(
                    reqwest::Method::POST,
                    &format!("/session/{browser}/execute/sync"),
                    Some(json!({"script": script, "args": []})),
                )
                .await
                .as_u64()
                .unwrap_or(0)
        }
    };
    assert_eq!(count("#versions tr").await, 3);
    assert_eq!(count("#chart-falls circle").await, 3);
    assert_eq!(count("#chart-data circle").await, 3);
    assert_eq!(
        text(&driver, &browser, "#versions tr.best td:nth-child(2)").await,
        finished.best_version.to_string()
    );
    assert_eq!(
        text(&driver, &browser, "#steps").await,
        finished.steps.to_string()
    );
    driver
        .call(
            reqwest::Method::DELETE,
            &format!("/session/{browser}"),
            None,
        )
        .await;
    app.server.shutdown().await.expect("clean shutdown");
}
