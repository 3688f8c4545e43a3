//! People labeling a simulator of the project's own in a real browser (headless Chromium, as
//! in `web.rs`): CartPole steps streamed with the frames the simulator draws, labeled by number
//! keys with the episode's frame strip beside each, an undo that overrides, two people sharing
//! one queue, and (with `APPRENTICE_BENCH=1`) how many labels a minute a scripted fast person
//! gives.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use crate::common::*;
use crate::web::{browser_tests_enabled, text, wait_for_text, Driver};
use apprentice::domain::frame::encode_png;
use apprentice::domain::{Action, ActionSpace, Algorithm, EnvSpec};
use apprentice::proto as pb;
use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::Client;
use serde_json::Value;

const PERSON: &str = "keys-person";

/// A CartPole run labeled by people: the built-in simulator's spec, with its action names.
async fn cartpole_run(app: &TestApp, name: &str) -> pb::Run {
    let cartpole = EnvSpec {
        name: "cartpole".into(),
        seed: 3,
        horizon: None,
        image: None,
    };
    let mut spec = apprentice::envs::run_spec(cartpole, Algorithm::Dagger).expect("cartpole");
    spec.name = name.into();
    spec.evaluation_episodes = Some(0);
    spec.labeling.expert = apprentice::domain::ExpertKind::Human;
    assert_eq!(spec.action_names, ["push left", "push right"]);
    create_run(app, pb::RunSpec::from(&spec)).await
}

/// `episodes` CartPole episodes of `steps` steps each (each ended there: the spec's episode
/// quota takes only whole episodes), driven by its expert, every step with the frame the
/// simulator draws and the learner's proposal "push left".
fn cartpole_steps(episodes: u64, steps: u32) -> Vec<pb::Step> {
    let mut env = apprentice::envs::make(&EnvSpec {
        name: "cartpole".into(),
        seed: 3,
        horizon: None,
        image: None,
    })
    .expect("cartpole");
    let push = |index| pb::Action {
        index,
        ..Default::default()
    };
    let mut out = Vec::new();
    for episode in 1..=episodes {
        let mut observation = env.reset(episode);
        for t in 0..steps {
            let (width, height, rgb) = env.render().expect("cartpole draws itself");
            let expert = env.expert_action();
            let Action::Discrete(index) = expert else {
                panic!("cartpole's actions are discrete")
            };
            let next = env.step(&expert).observation;
            out.push(pb::Step {
                episode,
                t,
                observation: std::mem::replace(&mut observation, next),
                executed_action: Some(push(index)),
                learner_action: Some(push(0)),
                policy_version: 1,
                beta: 1.0,
                expert_executed: true,
                done: t + 1 == steps,
                frame: Some(pb::Frame {
                    data: encode_png(width, height, 3, &rgb).expect("encodes"),
                    media_type: "image/png".into(),
                }),
                ..Default::default()
            });
        }
    }
    out
}

async fn type_keys(browser: &Client, keys: &str) {
    let actions = keys
        .chars()
        .fold(KeyActions::new("keyboard".into()), |actions, key| {
            actions
                .then(KeyAction::Down { value: key })
                .then(KeyAction::Up { value: key })
        });
    browser.perform_actions(actions).await.expect("key actions");
}

/// Waits (for an observable change, with a guard) until `css` shows exactly `expected`.
async fn wait_until(browser: &Client, css: &str, expected: &str) {
    for _ in 0..600 {
        if text(browser, css).await == expected {
            return;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!(
        "{css} never showed {expected:?}; it shows {:?}",
        text(browser, css).await
    );
}

async fn script(browser: &Client, js: &str) -> Value {
    browser
        .execute(js, Vec::new())
        .await
        .expect("the script runs")
}

/// The strip's frames once it shows `count`: (step id, t, shown as the current one).
async fn strip(browser: &Client, count: usize) -> Vec<(i64, u64, bool)> {
    for _ in 0..300 {
        let shown = script(
            browser,
            "return [...document.querySelectorAll('#strip img')].map(i => [Number(i.dataset.step), Number(i.dataset.t), i.className === 'current'])",
        )
        .await;
        let frames: Vec<(i64, u64, bool)> = serde_json::from_value(shown).unwrap_or_default();
        if frames.len() == count {
            return frames;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("the strip never showed {count} frames");
}

async fn open(
    driver: &Driver,
    profile: &std::path::Path,
    app: &TestApp,
    run: &str,
    who: &str,
) -> Client {
    let browser = driver.session(profile).await;
    let page = format!(
        "{}/label#run={run}&token={LABELER_TOKEN}&labeler={who}",
        app.server.http_url()
    );
    browser.goto(&page).await.expect("the labeling page opens");
    browser
}

async fn database(app: &TestApp) -> sqlx::SqlitePool {
    let url = format!(
        "sqlite://{}?mode=ro",
        app.server
            .service
            .runs
            .database_path()
            .expect("a SQLite store")
            .display()
    );
    sqlx::SqlitePool::connect(&url)
        .await
        .expect("open read-only")
}

#[tokio::test]
async fn a_person_labels_twenty_cartpole_frames_by_number_keys_and_corrects_one() {
    if !browser_tests_enabled(
        "a_person_labels_twenty_cartpole_frames_by_number_keys_and_corrects_one",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = cartpole_run(&app, "cartpole-people").await;
    let session = open_session(&app, &run.id).await;
    assert!(stream(
        &app,
        vec![batch(&session.session_id, 1, cartpole_steps(2, 12))]
    )
    .await[0]
        .is_ok());

    let driver = Driver::start().await;
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = open(&driver, profile.path(), &app, &run.id, PERSON).await;
    let mut shown = String::from("–");
    let mut given = Vec::new();
    for k in 0..20 {
        shown = wait_for_text(&browser, "#request", &shown).await;
        if k == 0 {
            let buttons = text(&browser, "#action .choices").await;
            assert!(
                buttons.contains("0 · push left") && buttons.contains("1 · push right"),
                "{buttons}"
            );
        }
        let request: i64 = shown.parse().expect("a request id");
        let t: u64 = text(&browser, "#t").await.parse().expect("t");
        // The strip: the frames of this request's episode up to it, the newest 4 before it.
        let frames = strip(&browser, t.min(4) as usize + 1).await;
        let ts: Vec<u64> = frames.iter().map(|f| f.1).collect();
        assert_eq!(
            ts,
            (t.saturating_sub(4)..=t).collect::<Vec<_>>(),
            "request {request}"
        );
        assert_eq!(frames.last().map(|f| (f.0, f.2)), Some((request, true)));
        if let (6, Ok(path)) = (k, std::env::var("APPRENTICE_SCREENSHOT")) {
            // The README's picture of the page: `APPRENTICE_SCREENSHOT=docs/labeling-page.png`.
            let shot = browser.screenshot().await.expect("a screenshot");
            std::fs::write(&path, shot).expect("the screenshot is written");
        }
        let key = if k % 3 == 0 { '1' } else { '0' };
        given.push((request, u32::from(key == '1')));
        type_keys(&browser, &key.to_string()).await;
    }
    wait_until(&browser, "#mine", "20").await;

    // z shows the last request again; its new label replaces the one given.
    type_keys(&browser, "z").await;
    let (last, label) = *given.last().expect("labels");
    for _ in 0..300 {
        if text(&browser, "#request").await == last.to_string()
            && text(&browser, "#override").await.contains("correcting")
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(text(&browser, "#request").await, last.to_string());
    type_keys(&browser, if label == 1 { "0" } else { "1" }).await;

    let pool = database(&app).await;
    let key = app.server.service.runs.run(&run.id).expect("run").key;
    let mut corrected = 0;
    for _ in 0..300 {
        corrected = sqlx::query_scalar::<_, i64>("SELECT COUNT(*) FROM labels WHERE step_id = ?")
            .bind(last)
            .fetch_one(&pool)
            .await
            .expect("count");
        if corrected == 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(
        corrected, 2,
        "the correction is an override kept in the history"
    );
    let space = ActionSpace::Discrete { n: 2 };
    for (request, label) in &given {
        let (who, stored): (String, Vec<u8>) = sqlx::query_as(
            "SELECT l.labeler, s.expert_label FROM labels l JOIN steps s ON s.id = l.step_id
             WHERE l.step_id = ? AND l.run_key = ? ORDER BY l.id LIMIT 1",
        )
        .bind(request)
        .bind(key)
        .fetch_one(&pool)
        .await
        .expect("the label");
        assert_eq!(who, PERSON);
        let expected = if *request == last { 1 - label } else { *label };
        assert_eq!(
            apprentice::store::codec::decode_action(&stored, &space),
            Some(Action::Discrete(expected)),
            "request {request}"
        );
    }
    pool.close().await;
    browser.close().await.expect("the session ends");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn two_people_in_two_browsers_share_one_queue_without_overlap() {
    if !browser_tests_enabled("two_people_in_two_browsers_share_one_queue_without_overlap") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = cartpole_run(&app, "cartpole-two-people").await;
    let session = open_session(&app, &run.id).await;
    assert!(stream(
        &app,
        vec![batch(&session.session_id, 1, cartpole_steps(1, 16))]
    )
    .await[0]
        .is_ok());

    let driver = Driver::start().await;
    let (one, two) = (
        tempfile::tempdir().expect("dir"),
        tempfile::tempdir().expect("dir"),
    );
    let people = [
        ("ann", open(&driver, one.path(), &app, &run.id, "ann").await),
        ("bob", open(&driver, two.path(), &app, &run.id, "bob").await),
    ];
    let mut seen: [HashSet<String>; 2] = Default::default();
    for _ in 0..3000 {
        if seen[0].len() + seen[1].len() == 16 {
            break;
        }
        for (k, (_, browser)) in people.iter().enumerate() {
            let shown = text(browser, "#request").await;
            let visible = script(browser, "return !document.getElementById('main').hidden").await;
            if visible == Value::Bool(true)
                && !shown.is_empty()
                && shown != "–"
                && seen[k].insert(shown)
            {
                type_keys(browser, "1").await;
            }
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(seen[0].is_disjoint(&seen[1]), "{seen:?}");
    assert_eq!(seen[0].len() + seen[1].len(), 16, "{seen:?}");
    let stats: Value = loop {
        let stats = queue_stats(&app, &run.id).await;
        if stats["labeled"] == 16 {
            break stats;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let by: Vec<(String, u64)> =
        serde_json::from_value(stats["labels_by_labeler"].clone()).expect("pairs");
    assert_eq!(
        by,
        [
            ("ann".to_string(), seen[0].len() as u64),
            ("bob".to_string(), seen[1].len() as u64)
        ]
    );
    for (_, browser) in people {
        browser.close().await.expect("the session ends");
    }
    app.server.shutdown().await.expect("clean shutdown");
}

/// `APPRENTICE_BROWSER_TESTS=1 APPRENTICE_BENCH=1 cargo test --test it
/// web_people::labels_per_minute -- --nocapture`: a scripted person who presses a number key as
/// soon as a request shows, over 120 CartPole requests with frames; prints labels per minute.
/// A benchmark: it asserts only that every label was stored.
#[tokio::test]
async fn labels_per_minute_of_a_fast_person() {
    if std::env::var("APPRENTICE_BENCH").as_deref() != Ok("1")
        || !browser_tests_enabled("labels_per_minute_of_a_fast_person")
    {
        return;
    }
    const N: usize = 120;
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = cartpole_run(&app, "cartpole-bench").await;
    let session = open_session(&app, &run.id).await;
    assert!(stream(
        &app,
        vec![batch(
            &session.session_id,
            1,
            cartpole_steps(4, N as u32 / 4)
        )]
    )
    .await[0]
        .is_ok());
    let driver = Driver::start().await;
    let profile = tempfile::tempdir().expect("profile dir");
    let browser = open(&driver, profile.path(), &app, &run.id, "fast").await;
    let mut shown = wait_for_text(&browser, "#request", "–").await;
    let started = Instant::now();
    type_keys(&browser, "1").await;
    for _ in 1..N {
        shown = wait_for_text(&browser, "#request", &shown).await;
        type_keys(&browser, "1").await;
    }
    wait_until(&browser, "#mine", &N.to_string()).await;
    let elapsed = started.elapsed();
    println!(
        "labels per minute: {:.0} ({N} labels in {:.2} s, frames prefetched, loopback)",
        N as f64 * 60.0 / elapsed.as_secs_f64(),
        elapsed.as_secs_f64()
    );
    browser.close().await.expect("the session ends");
    app.server.shutdown().await.expect("clean shutdown");
}
