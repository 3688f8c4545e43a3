//! The HTTP routes of the live console, merged into the API of [`super::http`]:
//!
//! | method | path | what |
//! | --- | --- | --- |
//! | GET | `/live` | the console page (its API calls carry the labeler's token) |
//! | GET | `/v1/runs/{id}/live/console?labeler=NAME` | labeler: a console, as a stream of JSON lines (below); what it holds is released when the stream's connection closes |
//! | POST | `/v1/runs/{id}/live/takeover` | labeler: `{"console", "worker"}` takes a worker over; 409 naming the holder if someone holds it |
//! | POST | `/v1/runs/{id}/live/act` | labeler: `{"console", "worker", "action", "pressed_at_us"}` the person's newest action, sent down the worker's control stream |
//! | POST | `/v1/runs/{id}/live/release` | labeler: `{"console", "worker"}` lets go |
//! | GET | `/v1/runs/{id}/live/workers` | the live workers now: who holds each, who asks for help |
//! | GET | `/v1/runs/{id}/live/takeovers` | every takeover segment: labeler, worker, start and end, the first and last step driven |
//! | GET | `/v1/runs/{id}/live/stats` | the people's figures: time in control, takeovers, return on human effort |
//!
//! The console's lines: `{"type": "hello", "console", "labeler", "fps"}` first, then
//! `{"type": "workers", …}` whenever who holds or asks changes, `{"type": "frame", …}` with
//! each tile's newest frame (its image as a data URL), and `{"type": "ping"}` at least every
//! 300 ms, so a connection that went away is noticed (and its holds released) within a second.

use std::collections::HashMap;
use std::convert::Infallible;
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap};
use axum::response::IntoResponse;
use axum::routing::{get, post};
use axum::{Json, Router};
use base64::Engine;
use serde::Deserialize;
use serde_json::{json, Value};

use super::http_state::{allow, query_error, Api, JsonBody};
use crate::domain::{Action, ApiError};
use crate::service::auth::Permission;
use crate::service::live::{Console, LiveView, WorkerView};

/// How often the console stream writes when nothing changed.
const PING: Duration = Duration::from_millis(300);

pub fn routes() -> Router<Api> {
    Router::new()
        .route("/live", get(page))
        .route("/v1/runs/{id}/live/console", get(console))
        .route("/v1/runs/{id}/live/takeover", post(take_over))
        .route("/v1/runs/{id}/live/act", post(act))
        .route("/v1/runs/{id}/live/release", post(release))
        .route("/v1/runs/{id}/live/workers", get(workers))
        .route("/v1/runs/{id}/live/takeovers", get(takeovers))
        .route("/v1/runs/{id}/live/stats", get(stats))
}

async fn page() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        include_str!("live.html"),
    )
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ConsoleQuery {
    labeler: String,
}

async fn console(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
    query: Result<Query<ConsoleQuery>, QueryRejection>,
) -> Result<impl IntoResponse, ApiError> {
    allow(&api, &headers, Permission::Label)?;
    let Query(query) = query.map_err(|e| query_error(e, "labeler"))?;
    let console = api.live.open_console(&id, &query.labeler)?;
    let fps = api
        .runs
        .run(&id)?
        .spec
        .live
        .map_or(crate::domain::live::DEFAULT_LIVE_FPS, |l| l.fps());
    let hello =
        json!({"type": "hello", "console": console.id, "labeler": console.labeler, "fps": fps});
    let state = Stream {
        shutdown: api.core.shutdown.clone(),
        console,
        pending: vec![line(&hello)],
        sent_frames: HashMap::new(),
        sent_workers: Value::Null,
    };
    let body = futures_util::stream::unfold(state, |mut state| async move {
        while state.pending.is_empty() {
            if state.shutdown.is_cancelled() {
                // The server shuts down: the console's stream ends (and with it its holds).
                return None;
            }
            let view = state.console.next_view(PING).await;
            state.lines(&view);
            if state.pending.is_empty() {
                state.pending.push(line(
                    &json!({"type": "ping", "at_ms": crate::clock::now_ms()}),
                ));
            }
        }
        let chunk = state.pending.concat();
        state.pending.clear();
        Some((Ok::<Bytes, Infallible>(Bytes::from(chunk)), state))
    });
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-ndjson"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        Body::from_stream(body),
    ))
}

/// A console's stream: the lines waiting to be written, and what it has sent already.
struct Stream {
    shutdown: tokio_util::sync::CancellationToken,
    /// Dropped with the stream when its connection closes: the holds go with it.
    console: Console,
    pending: Vec<String>,
    sent_frames: HashMap<String, u64>,
    sent_workers: Value,
}

impl Stream {
    fn lines(&mut self, view: &LiveView) {
        let workers = workers_json(view, Some(self.console.id));
        if workers != self.sent_workers {
            self.pending.push(line(&workers));
            self.sent_workers = workers;
        }
        for worker in &view.workers {
            let sent = self.sent_frames.get(&worker.session_id).copied();
            if worker.frames > 0 && sent != Some(worker.frames) {
                if let Some(frame) = frame_json(worker) {
                    self.pending.push(line(&frame));
                }
                self.sent_frames
                    .insert(worker.session_id.clone(), worker.frames);
            }
        }
    }
}

fn line(value: &Value) -> String {
    let mut text = value.to_string();
    text.push('\n');
    text
}

/// Who holds which worker and who asks for help; `console` marks its own holds and offer.
fn workers_json(view: &LiveView, console: Option<u64>) -> Value {
    let workers: Vec<Value> = view
        .workers
        .iter()
        .map(|w| {
            json!({
                "worker": w.session_id,
                "name": w.name,
                "holder": w.holder.as_ref().map(|h| h.labeler.clone()),
                "mine": w.holder.as_ref().is_some_and(|h| Some(h.console) == console),
                "segment": w.holder.as_ref().map(|h| h.segment),
                "held_since_ms": w.holder.as_ref().map(|h| h.since_ms),
                "help_since_ms": w.help_since_ms,
            })
        })
        .collect();
    let offer = console.and_then(|c| {
        view.offers
            .iter()
            .find(|(id, _)| *id == c)
            .map(|(_, w)| w.clone())
    });
    json!({
        "type": "workers",
        "workers": workers,
        "help_queue": view.help_queue,
        "offer": offer,
        "consoles": view.consoles.iter().map(|(_, l)| l.clone()).collect::<Vec<_>>(),
    })
}

fn frame_json(worker: &WorkerView) -> Option<Value> {
    let frame = worker.frame.as_ref()?;
    let image = frame.frame.as_ref().map(|f| {
        format!(
            "data:{};base64,{}",
            f.media_type.as_str(),
            base64::engine::general_purpose::STANDARD.encode(&f.data)
        )
    });
    Some(json!({
        "type": "frame",
        "worker": worker.session_id,
        "episode": frame.episode,
        "t": frame.t,
        "image": image,
        "observation": frame.observation.iter().take(64).collect::<Vec<_>>(),
        "learner_action": frame.learner_action,
        "uncertainty": frame.uncertainty,
        "captured_at_ms": frame.captured_at_ms,
        "help": frame.help,
        "executed_sequence": frame.executed_sequence,
        "executed_at_us": frame.executed_at_us,
        "episode_return": frame.episode_return,
    }))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Hold {
    console: u64,
    worker: String,
}

async fn take_over(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
    JsonBody(hold): JsonBody<Hold>,
) -> Result<Json<Value>, ApiError> {
    allow(&api, &headers, Permission::Label)?;
    let segment = api.live.take_over(&id, hold.console, &hold.worker).await?;
    Ok(Json(json!({"worker": hold.worker, "segment": segment})))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Act {
    console: u64,
    worker: String,
    action: Action,
    #[serde(default)]
    pressed_at_us: i64,
}

async fn act(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
    JsonBody(act): JsonBody<Act>,
) -> Result<Json<Value>, ApiError> {
    allow(&api, &headers, Permission::Label)?;
    let sequence = api
        .live
        .act(&id, act.console, &act.worker, act.action, act.pressed_at_us)?;
    Ok(Json(json!({"sequence": sequence})))
}

async fn release(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
    JsonBody(hold): JsonBody<Hold>,
) -> Result<Json<Value>, ApiError> {
    allow(&api, &headers, Permission::Label)?;
    let segment = api.live.release(&id, hold.console, &hold.worker)?;
    Ok(Json(json!({"worker": hold.worker, "segment": segment})))
}

async fn workers(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    allow(&api, &headers, Permission::Read)?;
    api.runs.run(&id)?;
    let view = api.live.view(&id);
    let mut value = workers_json(&view, None);
    if let Some(object) = value.as_object_mut() {
        object.remove("type");
        object.remove("offer");
    }
    Ok(Json(value))
}

async fn takeovers(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    allow(&api, &headers, Permission::Read)?;
    let rows = api.live.takeovers(&id).await?;
    let at = |p: Option<(u64, u32)>| p.map(|(episode, t)| json!({"episode": episode, "t": t}));
    Ok(Json(Value::Array(
        rows.into_iter()
            .map(|r| {
                json!({
                    "segment": r.id,
                    "worker": r.worker,
                    "session_id": r.session_id,
                    "labeler": r.labeler,
                    "started_at_ms": r.started_at_ms,
                    "ended_at_ms": r.ended_at_ms,
                    "end_reason": r.end_reason,
                    "first_step": at(r.first),
                    "last_step": at(r.last),
                    "steps": r.steps,
                    "reward": r.reward,
                    "help_wait_ms": r.help_wait_ms,
                })
            })
            .collect(),
    )))
}

async fn stats(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<impl IntoResponse, ApiError> {
    allow(&api, &headers, Permission::Read)?;
    Ok(Json(api.live.stats(&id).await?))
}
