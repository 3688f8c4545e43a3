//! The demo's experts outside the workers, for `apprentice demo --expert webhook` and
//! `--expert human-sim`: both label a state the way the track's expert would, from the
//! simulator state the worker sent with the step — one as an HTTP expert service the server
//! calls, the other as a simulated person who leases requests over the HTTP API and answers
//! each after a delay.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::post;
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::domain::{Action, EnvSpec};
use crate::envs::Env;

/// A built-in simulator kept only to compute the expert's action in restored states.
type Oracle = Arc<Mutex<Box<dyn Env>>>;

fn label(oracle: &Oracle, simulator_state: &[f32]) -> Option<Action> {
    let mut env = oracle.lock().unwrap_or_else(|p| p.into_inner());
    env.restore(simulator_state).ok()?;
    Some(env.expert_action())
}

#[derive(Deserialize)]
struct Call {
    requests: Vec<CallState>,
}

#[derive(Deserialize)]
struct CallState {
    request_id: i64,
    #[serde(default)]
    simulator_state: Vec<f32>,
}

#[derive(Serialize)]
struct Answer {
    labels: Vec<AnswerLabel>,
}

#[derive(Serialize)]
struct AnswerLabel {
    request_id: i64,
    action: Action,
}

/// Starts the expert service on loopback and returns its URL.
pub async fn start_expert_service(env_spec: &EnvSpec) -> anyhow::Result<String> {
    let oracle: Oracle = Arc::new(Mutex::new(
        crate::envs::make(env_spec).map_err(anyhow::Error::msg)?,
    ));
    async fn answer(
        State(oracle): State<Oracle>,
        Json(call): Json<Call>,
    ) -> Result<Json<Answer>, StatusCode> {
        let labels = call
            .requests
            .iter()
            .map(|r| {
                label(&oracle, &r.simulator_state)
                    .map(|action| AnswerLabel {
                        request_id: r.request_id,
                        action,
                    })
                    .ok_or(StatusCode::UNPROCESSABLE_ENTITY)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Json(Answer { labels }))
    }
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .context("binding the demo expert service")?;
    let url = format!("http://{}/label", listener.local_addr()?);
    let app = Router::new()
        .route("/label", post(answer))
        .with_state(oracle);
    tokio::spawn(async move {
        if let Err(err) = axum::serve(listener, app).await {
            tracing::error!(error = %err, "the demo expert service stopped");
        }
    });
    Ok(url)
}

/// A person at the labeling API: leases requests, thinks `delay` per state, submits, until
/// the run completes. Returns how many labels they gave.
pub async fn simulated_person(
    http_url: String,
    token: String,
    run_id: String,
    env_spec: EnvSpec,
    delay: Duration,
) -> anyhow::Result<u64> {
    let oracle: Oracle = Arc::new(Mutex::new(
        crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?,
    ));
    let client = reqwest::Client::new();
    let bearer = format!("Bearer {token}");
    let mut given = 0;
    loop {
        let run: serde_json::Value = client
            .get(format!("{http_url}/v1/runs/{run_id}"))
            .header("authorization", &bearer)
            .send()
            .await?
            .error_for_status()?
            .json()
            .await?;
        if run["status"] == "completed" {
            return Ok(given);
        }
        let lease: serde_json::Value = client
            .post(format!("{http_url}/v1/runs/{run_id}/queue/lease"))
            .header("authorization", &bearer)
            .json(&json!({"labeler": "simulated-person", "max": 64, "ttl_seconds": 60}))
            .send()
            .await?
            .error_for_status()?
            .json()
            .await?;
        let requests = lease["requests"].as_array().cloned().unwrap_or_default();
        if requests.is_empty() {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        }
        let mut labels = Vec::with_capacity(requests.len());
        for request in &requests {
            tokio::time::sleep(delay).await;
            let state: Vec<f32> = request["simulator_state"]
                .as_array()
                .map(|v| {
                    v.iter()
                        .filter_map(serde_json::Value::as_f64)
                        .map(|x| x as f32)
                        .collect()
                })
                .unwrap_or_default();
            let action =
                label(&oracle, &state).context("a request without a usable simulator state")?;
            labels.push(json!({"request_id": request["request_id"], "action": action}));
        }
        client
            .post(format!("{http_url}/v1/runs/{run_id}/labels"))
            .header("authorization", &bearer)
            .json(&json!({"labeler": "simulated-person", "lease_id": lease["lease_id"], "labels": labels}))
            .send()
            .await?
            .error_for_status()?;
        given += labels.len() as u64;
    }
}
