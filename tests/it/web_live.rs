//! The live console in a real browser (headless Chromium over chromedriver): scripted people
//! take over live CartPole workers with keys and with a gamepad (through the page's input
//! layer: Chromium has no real gamepad here), drive them, and let go; two pages never hold
//! one worker; closing the page lets go of what it held. The stored steps show the person's
//! actions as labels for exactly each driven segment.

use std::time::{Duration, Instant};

use fantoccini::actions::{InputSource, KeyAction, KeyActions};
use fantoccini::key::Key;
use fantoccini::Client;
use serde_json::Value;

use crate::common::*;
use crate::live::{
    labels_by_segment, live_cartpole, live_steps, live_workers, start_workers, takeovers_when,
};
use crate::web::{browser_tests_enabled, count, press, text, Driver};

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

/// Waits (for an observable change, with a guard) until `css`'s text satisfies `ok`.
async fn wait_for(browser: &Client, css: &str, ok: impl Fn(&str) -> bool) -> String {
    let mut shown = String::new();
    for _ in 0..400 {
        shown = text(browser, css).await;
        if ok(&shown) {
            return shown;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("{css} never got there; it shows {shown:?}");
}

/// Opens the console for `labeler` and waits until it shows `workers` tiles.
async fn console(driver: &Driver, profile: &std::path::Path, page: &str, workers: u64) -> Client {
    let browser = driver.session(profile).await;
    browser.goto(page).await.expect("the console opens");
    wait_for(&browser, "#console", |s| s.parse::<u64>().is_ok()).await;
    for _ in 0..400 {
        if count(&browser, ".tile img[src^='data:image/png']").await >= workers {
            return browser;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    panic!("the console never showed {workers} workers' frames");
}

/// Sets what the page's gamepad reads: `pressed` buttons down, the others up.
async fn gamepad(browser: &Client, pressed: &[usize]) {
    let buttons: Vec<Value> = (0..4)
        .map(|i| serde_json::json!({"pressed": pressed.contains(&i), "value": if pressed.contains(&i) { 1.0 } else { 0.0 }}))
        .collect();
    let pad = serde_json::json!({"axes": [0.0, 0.0], "buttons": buttons});
    browser
        .execute(
            "window.apprenticeLive.testGamepad = arguments[0];",
            vec![pad],
        )
        .await
        .expect("the hook takes the gamepad");
}

#[tokio::test]
async fn people_take_over_live_workers_in_the_browser_with_keys_and_a_gamepad() {
    if !browser_tests_enabled(
        "people_take_over_live_workers_in_the_browser_with_keys_and_a_gamepad",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, live_cartpole("web-live", 30, None)).await;
    let stop = start_workers(&app, &run.id, 2);
    live_workers(&app, &run.id, 2).await;
    let page = |who: &str| {
        format!(
            "{}/live#run={}&token={LABELER_TOKEN}&labeler={who}",
            app.server.http_url(),
            run.id
        )
    };
    let driver = Driver::start().await;
    let (first, second) = (
        tempfile::tempdir().expect("profile"),
        tempfile::tempdir().expect("profile"),
    );
    let alice = console(&driver, first.path(), &page("alice"), 2).await;
    let bob = console(&driver, second.path(), &page("bob"), 2).await;

    // Alice takes the first tile (selected at start) with t; bob, trying the same, is refused.
    type_keys(&alice, "t").await;
    let held = wait_for(&alice, "#holding", |s| s != "none").await;
    type_keys(&bob, "t").await;
    let refused = wait_for(&bob, "#status", |s| s.contains("alice")).await;
    assert!(
        refused.contains("two people never drive one worker"),
        "{refused}"
    );
    assert_eq!(text(&bob, "#holding").await, "none");
    // Bob's tile says who drives it.
    let shown = wait_for(&bob, ".tile.held .holder", |s| !s.is_empty()).await;
    assert_eq!(shown, "held by alice");

    // Keys: push right (1), then left (0), as the buttons name them, then let go.
    assert_eq!(count(&alice, "#buttons button").await, 2);
    assert!(text(&alice, "#buttons").await.contains("push right"));
    type_keys(&alice, "1").await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    type_keys(&alice, "0").await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    // The page shows the worker executing her actions.
    wait_for(&alice, "#executed", |s| s.parse::<u64>().unwrap_or(0) >= 2).await;
    if let Ok(path) = std::env::var("APPRENTICE_SCREENSHOT") {
        // The README's picture of the console: `APPRENTICE_SCREENSHOT=docs/live-console.png`.
        let shot = alice.screenshot().await.expect("a screenshot");
        std::fs::write(&path, shot).expect("the screenshot is written");
    }
    press(&alice, &[Key::Escape]).await;
    wait_for(&alice, "#holding", |s| s == "none").await;

    // The gamepad, through the page's input layer: button 1 (push right), then button 0.
    type_keys(&alice, "t").await;
    wait_for(&alice, "#holding", |s| s == held).await;
    gamepad(&alice, &[1]).await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    gamepad(&alice, &[0]).await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    gamepad(&alice, &[]).await;
    press(&alice, &[Key::Escape]).await;
    wait_for(&alice, "#holding", |s| s == "none").await;

    takeovers_when(&app, &run.id, |rows| {
        rows.len() == 2
            && rows
                .iter()
                .all(|r| r["end_reason"] == "released" && r["last_step"].is_object())
    })
    .await;
    // The last driven steps commit within a second.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let rows = takeovers_when(&app, &run.id, |_| true).await;
    let steps = live_steps(&app, &run.id).await;
    // Only the segments' steps are labeled, with what alice pressed: right first, then left.
    for (row, labels) in rows.iter().zip(labels_by_segment(&steps, &rows)) {
        assert_eq!(row["labeler"], "alice");
        let switch = labels
            .iter()
            .position(|&a| a == 0)
            .unwrap_or_else(|| panic!("no left push: {labels:?}"));
        assert!(switch >= 3, "{labels:?}");
        assert!(labels[..switch].iter().all(|&a| a == 1), "{labels:?}");
        assert!(labels[switch..].iter().all(|&a| a == 0), "{labels:?}");
    }

    // Bob takes it now, and closes his page: the worker is free within 2 s.
    type_keys(&bob, "t").await;
    wait_for(&bob, "#holding", |s| s == held).await;
    let closed = Instant::now();
    bob.close().await.expect("the session ends");
    loop {
        let view = live_workers(&app, &run.id, 2).await;
        let holders: Vec<&Value> = view["workers"]
            .as_array()
            .expect("workers")
            .iter()
            .map(|w| &w["holder"])
            .collect();
        if holders.iter().all(|h| h.is_null()) {
            break;
        }
        assert!(
            closed.elapsed() < Duration::from_secs(2),
            "still held 2 s after the page closed: {view}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let rows = takeovers_when(&app, &run.id, |rows| {
        rows.len() == 3 && !rows[2]["ended_at_ms"].is_null()
    })
    .await;
    assert_eq!(rows[2]["labeler"], "bob");
    alice.close().await.expect("the session ends");
    stop.cancel();
}
