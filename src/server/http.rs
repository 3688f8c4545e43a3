//! The HTTP JSON API (axum): runs, policies, Prometheus metrics and a liveness probe. Bodies are
//! the domain types' serde form; errors are `{"error": ..., "field": ...}` with a 4xx/5xx code.
//!
//! | method | path | what |
//! | --- | --- | --- |
//! | POST | `/v1/runs` | create a run from a RunSpec; 201 with the run |
//! | GET | `/v1/runs` | every run |
//! | GET | `/v1/runs/{id}` | one run with its iterations and scores |
//! | GET | `/v1/runs/{id}/policy?version=N` | a policy version with its weights (newest by default) |
//! | GET | `/metrics` | Prometheus text format |
//! | GET | `/healthz` | 200 "ok" while serving |

use std::sync::Arc;

use axum::extract::rejection::JsonRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;

use crate::domain::{ApiError, FieldError, Run, RunSpec};
use crate::service::Service;

pub fn router(service: Arc<Service>) -> Router {
    Router::new()
        .route("/v1/runs", get(list_runs).post(create_run))
        .route("/v1/runs/{id}", get(get_run))
        .route("/v1/runs/{id}/policy", get(get_policy))
        .route("/metrics", get(metrics))
        .route("/healthz", get(|| async { "ok" }))
        .with_state(service)
}

async fn create_run(
    State(service): State<Arc<Service>>,
    body: Result<Json<RunSpec>, JsonRejection>,
) -> Result<(StatusCode, Json<Run>), ApiError> {
    let Json(spec) = body.map_err(|e| FieldError::new("body", e.body_text()))?;
    let run = service.create_run(spec).await?;
    Ok((StatusCode::CREATED, Json(run)))
}

async fn list_runs(State(service): State<Arc<Service>>) -> Json<Vec<Run>> {
    Json(service.runs().iter().map(|r| r.snapshot()).collect())
}

async fn get_run(
    State(service): State<Arc<Service>>,
    Path(id): Path<String>,
) -> Result<Json<Run>, ApiError> {
    Ok(Json(service.run(&id)?.snapshot()))
}

#[derive(Deserialize)]
struct PolicyQuery {
    #[serde(default)]
    version: u32,
}

async fn get_policy(
    State(service): State<Arc<Service>>,
    Path(id): Path<String>,
    Query(query): Query<PolicyQuery>,
) -> Result<impl IntoResponse, ApiError> {
    let run = service.run(&id)?;
    let published = service.policy(&run, query.version).await?;
    Ok(Json(serde_json::json!({
        "run_id": run.id,
        "version": published.meta.version,
        "trained_after_iteration": published.meta.trained_after_iteration,
        "dataset_size": published.meta.dataset_size,
        "evaluation": published.meta.evaluation,
        "policy": published.policy,
    })))
}

async fn metrics(State(service): State<Arc<Service>>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        service.metrics.render(),
    )
}
