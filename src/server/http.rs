//! The HTTP JSON API (axum): runs, policies, Prometheus metrics and a liveness probe. Bodies are
//! the domain types' serde form; errors are `{"error": ..., "field": ...}` with a 4xx/5xx code.
//!
//! | method | path | what |
//! | --- | --- | --- |
//! | POST | `/v1/runs` | create a run from a RunSpec; 201 with the run |
//! | GET | `/v1/runs?include_archived=true` | every run (archived ones only when asked for) |
//! | GET | `/v1/runs/{id}` | one run with its iterations and scores |
//! | POST | `/v1/runs/{id}/cancel` | admin: stop a running run; its data stays |
//! | POST | `/v1/runs/{id}/archive` | admin: `{"archived": true}` hides a run from the lists, `false` brings it back |
//! | DELETE | `/v1/runs/{id}?force=true` | admin: remove a finished run and all its rows (`force` cancels a running one first) |
//! | GET | `/v1/runs/{id}/policy?version=N` | a policy version with its weights (newest by default) |
//! | GET | `/v1/runs/{id}/policy.onnx?version=N` | the version as an ONNX model (`policy_onnx.rs`) |
//! | POST | `/v1/runs/{id}/queue/lease` | lease up to `max` requests for `ttl_seconds` to `labeler` |
//! | POST | `/v1/runs/{id}/labels` | submit labels, all or none; 409 if a request is leased to someone else |
//! | POST | `/v1/runs/{id}/queue/release` | return a lease's requests to the queue |
//! | POST | `/v1/runs/{id}/queue/skip` | set a lease's requests aside; they are not offered again |
//! | POST | `/v1/runs/{id}/queue/renew` | hold a lease's live requests `ttl_seconds` longer |
//! | GET | `/v1/runs/{id}/queue?state=&after=&limit=` | a page of the queue |
//! | GET | `/v1/runs/{id}/queue/stats` | depth, oldest waiting request, labels per labeler |
//! | GET | `/v1/runs/{id}/dataset.tar?fps=N` | D as a LeRobotDataset folder in one tar stream (`dataset_http.rs`) |
//! | GET | `/v1/runs/{id}/scene` | what a drawing of the run's built-in simulator needs |
//! | GET | `/v1/runs/{id}/frames/{step_id}[/context]` | a step's frame, and its episode's frames before it (`frames_http.rs`) |
//! | GET | `/v1/runs/{id}/labels/disagreements` | states labeled more than once (`frames_http.rs`) |
//! | GET | `/label` | the labeling page (its API calls carry the labeler's token) |
//! | GET | `/live`, `/v1/runs/{id}/live/…` | the live console and its routes: take workers over, drive them, release them (`live_http.rs`) |
//! | GET | `/dashboard` | the dashboard and its vendored charting library (`dashboard.rs`) |
//! | GET | `/metrics` | Prometheus metrics, OpenMetrics text format (no token needed) |
//! | GET | `/healthz` | 200 "ok" while the process serves (also while it starts) |
//! | GET | `/readyz` | 200 "ready" while the database answers; 503 while it does not, and while the server starts (`starting.rs`) |

use std::marker::PhantomData;
use std::time::Duration;

use axum::extract::rejection::QueryRejection;
use axum::extract::{DefaultBodyLimit, FromRequestParts, Path, Query, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware;
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use axum::{Json, Router};
use serde::Deserialize;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::timeout::TimeoutLayer;

use super::http_state::{query_error, Api, JsonBody};
use crate::artifact::{json, WirePolicy};
use crate::domain::{ApiError, QueueEntry, QueueStats, Run, RunSpec};
use crate::server::grpc::INLINE_POLICY_NUMBERS;
use crate::server::panics::{http_guard, InjectFaultsLayer};
use crate::service::auth::{Permission, Role};
use crate::service::faults::Work;
use crate::service::labeling::{
    EndLease, Lease, LeaseRequest, RenewLease, Renewed, Submission, SubmissionReceipt,
};
use crate::service::{PublishedPolicy, Service};

/// The largest body of any route but dataset uploads: a run spec, a lease request, a label
/// submission (1000 labels of a 100-dimensional action fit in well under a MiB).
pub const MAX_BODY_BYTES: usize = 2 << 20;

/// The largest dataset upload (gRPC streams bigger ones in chunks).
pub const MAX_DATASET_BYTES: usize = 256 << 20;

/// The HTTP API. A body over its route's limit gets 413 before it is read (when its
/// `Content-Length` says so) or as soon as the bytes read pass the limit (a chunked body); a
/// request not answered within `request_timeout`, its body included, gets 408; a handler that
/// panics answers 500, and the server goes on serving.
pub fn router(service: &Service, request_timeout: Duration) -> Router {
    let state = Api::of(service);
    let faults = InjectFaultsLayer(state.core.faults.clone());
    let reachable = service.core.database_reachable.clone();
    let api = Router::new()
        .route("/v1/runs", get(list_runs).post(create_run))
        .route("/v1/runs/{id}", get(get_run).delete(delete_run))
        .route("/v1/runs/{id}/cancel", post(cancel_run))
        .route("/v1/runs/{id}/archive", post(archive_run))
        .route("/v1/runs/{id}/policy", get(get_policy))
        .route("/v1/runs/{id}/queue", get(list_queue))
        .route("/v1/runs/{id}/queue/stats", get(queue_stats))
        .route("/v1/runs/{id}/queue/lease", post(lease))
        .route("/v1/runs/{id}/queue/release", post(release))
        .route("/v1/runs/{id}/queue/skip", post(skip))
        .route("/v1/runs/{id}/queue/renew", post(renew))
        .route("/v1/runs/{id}/labels", post(submit_labels))
        .route("/v1/runs/{id}/scene", get(scene))
        .route("/v1/runs/{id}/datasets/{name}", delete(delete_dataset))
        .route("/v1/runs/{id}/discriminator", get(get_discriminator))
        .route("/v1/runs/{id}/metrics", get(run_metrics))
        .route("/label", get(label_page))
        .route("/metrics", get(metrics))
        .route("/healthz", get(|| async { "ok" }))
        .route("/readyz", get(move || ready(reachable.clone())))
        .merge(crate::server::frames_http::routes())
        .merge(crate::server::live_http::routes())
        .merge(crate::server::dashboard::routes())
        .merge(crate::server::dataset_http::routes(service))
        .merge(crate::server::policy_onnx::routes());
    let datasets = Router::new().route(
        "/v1/runs/{id}/datasets",
        get(list_datasets).post(upload_dataset),
    );
    with_body_limit(api, MAX_BODY_BYTES)
        .merge(with_body_limit(datasets, MAX_DATASET_BYTES))
        .fallback(|| async {
            ApiError::NotFound("no such path; see the API table in docs/api.md".into())
        })
        .layer(TimeoutLayer::with_status_code(
            StatusCode::REQUEST_TIMEOUT,
            request_timeout,
        ))
        .layer(middleware::map_response(
            move |response: Response| async move {
                plain_error_as_json(
                    response,
                    StatusCode::REQUEST_TIMEOUT,
                    format!("the request took longer than {request_timeout:?}; it was cut"),
                )
            },
        ))
        // The last layer is the outermost: the guard holds everything inside it.
        .layer(faults)
        .layer(http_guard())
        .with_state(state)
}

/// `routes` with bodies of at most `limit` bytes: tower-http refuses a `Content-Length` over it
/// before a byte of the body is read and cuts a longer body as it streams in; axum's own limit
/// for extractors is raised to the same (it would otherwise hold every body to 2 MiB).
fn with_body_limit(routes: Router<Api>, limit: usize) -> Router<Api> {
    routes
        .layer(DefaultBodyLimit::max(limit))
        .layer(RequestBodyLimitLayer::new(limit))
        .layer(middleware::map_response(
            move |response: Response| async move {
                plain_error_as_json(
                    response,
                    StatusCode::PAYLOAD_TOO_LARGE,
                    format!("the request body is larger than this route's limit of {limit} bytes"),
                )
            },
        ))
}

/// A `status` response of the layers (which send plain text or nothing) as the API's JSON
/// error, `{"error": message, "field": null}`; any other response as it is.
fn plain_error_as_json(response: Response, status: StatusCode, message: String) -> Response {
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/json"));
    if response.status() != status || is_json {
        return response;
    }
    let mut json = (
        status,
        Json(serde_json::json!({ "error": message, "field": null })),
    )
        .into_response();
    // The client may still be sending the body nobody will read; tell it the connection ends.
    json.headers_mut()
        .insert(header::CONNECTION, HeaderValue::from_static("close"));
    json
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateRunQuery {
    /// `?if_absent=true`: the run of that name if there is one (200), else a new one (201).
    #[serde(default)]
    if_absent: bool,
}

async fn create_run(
    State(api): State<Api>,
    _auth: Auth<AdministerNeed>,
    query: Result<Query<CreateRunQuery>, QueryRejection>,
    JsonBody(spec): JsonBody<serde_json::Value>,
) -> Result<(StatusCode, Json<Run>), ApiError> {
    let Query(query) = query.map_err(|e| query_error(e, "if_absent"))?;
    let spec = RunSpec::from_json(spec)?;
    if query.if_absent {
        let (run, created) = api.runs.create_run_if_absent(spec).await?;
        let status = if created {
            StatusCode::CREATED
        } else {
            StatusCode::OK
        };
        return Ok((status, Json(run)));
    }
    let run = api.runs.create_run(spec).await?;
    Ok((StatusCode::CREATED, Json(run)))
}

/// `{"name": …, "kind": "expert" | "offline", "transitions": [{"episode", "t", "observation",
/// "action": {"discrete": 2} | {"continuous": […]} | {"multi_discrete": [1, 0]}, "simulator_state"}]}`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DatasetUpload {
    name: String,
    kind: crate::domain::DatasetKind,
    transitions: Vec<crate::domain::Transition>,
}

async fn upload_dataset(
    State(api): State<Api>,
    _auth: Auth<AdministerNeed>,
    Path(id): Path<String>,
    JsonBody(upload): JsonBody<DatasetUpload>,
) -> Result<(StatusCode, Json<crate::domain::DatasetInfo>), ApiError> {
    let run = api.runs.find_run(&id).await?;
    let info = api
        .rewards
        .upload_dataset(&run, &upload.name, upload.kind, upload.transitions)
        .await?;
    Ok((StatusCode::CREATED, Json(info)))
}

async fn list_datasets(
    State(api): State<Api>,
    _auth: Auth<ReadNeed>,
    Path(id): Path<String>,
) -> Result<Json<Vec<crate::domain::DatasetInfo>>, ApiError> {
    let run = api.runs.find_run(&id).await?;
    Ok(Json(api.rewards.list_datasets(&run).await?))
}

async fn delete_dataset(
    State(api): State<Api>,
    _auth: Auth<AdministerNeed>,
    Path((id, name)): Path<(String, String)>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let run = api.runs.find_run(&id).await?;
    let transitions = api.rewards.delete_dataset(&run, &name).await?;
    Ok(Json(
        serde_json::json!({ "deleted": name, "transitions": transitions }),
    ))
}

async fn get_discriminator(
    State(api): State<Api>,
    _auth: Auth<ReadNeed>,
    Path(id): Path<String>,
    query: Result<Query<PolicyQuery>, QueryRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let Query(query) = query.map_err(|e| query_error(e, "version"))?;
    let run = api.runs.find_run(&id).await?;
    let d = api.rewards.discriminator(&run, query.version).await?;
    Ok(Json(serde_json::json!({
        "run_id": run.id,
        "version": d.version,
        "iteration": d.iteration,
        "update": d.reward.update,
        "bound": d.reward.bound,
        "reward_class": if d.mlp.is_some() { "mlp" } else { "linear" },
        "weights": if d.mlp.is_some() { Vec::new() } else { d.reward.weights.clone() },
        "mlp": d.mlp.as_ref().map(|net| serde_json::json!({
            "hidden": net.config.hidden,
            "parameters": net.parameters(),
            "gradient_penalty": d.penalty,
            "penalty_weight": net.config.penalty_weight,
            "target_gradient_norm": net.config.target_gradient_norm,
        })),
        "report": d.report,
        "created_at_ms": d.created_at_ms,
    })))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SinceQuery {
    /// Iterations above this one (the previous response's `cursor`).
    #[serde(default)]
    since: u32,
}

/// Iterations at or before a poll's `since` sent again where workers report the evaluations,
/// which may arrive after the iteration: the newest this many.
const RECENT_EVALUATIONS_RESENT: usize = 16;

/// A run's numbers for dashboards that poll: the iterations finished after `since` (their
/// scores, data, fits and versions), and the live state — counts, ingest rate, the labeling
/// queue and the learned reward. Pass the returned `cursor` as the next `since`. Where the
/// workers report the evaluations, an iteration's evaluation may come after the iteration: the
/// newest [`RECENT_EVALUATIONS_RESENT`] iterations at or before `since` are sent again, so a
/// poller replaces its rows by iteration.
/// Readiness: 200 while the database answers, 503 while it does not (gRPC health says
/// NOT_SERVING then too).
async fn ready(reachable: tokio::sync::watch::Receiver<bool>) -> (StatusCode, &'static str) {
    if *reachable.borrow() {
        (StatusCode::OK, "ready")
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            "the database does not answer",
        )
    }
}

async fn run_metrics(
    State(api): State<Api>,
    _auth: Auth<ReadNeed>,
    Path(id): Path<String>,
    query: Result<Query<SinceQuery>, QueryRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let Query(query) = query.map_err(|e| query_error(e, "since"))?;
    api.runs.ensure_current()?;
    let handle = api.runs.find_run(&id).await?;
    let run = handle.snapshot();
    let reports = handle.reward_reports();
    let reported = run.spec.evaluation_source() == crate::domain::EvaluationSource::Workers
        && run.spec.evaluation_episodes() > 0;
    let mut resent: Vec<&crate::domain::IterationSummary> = run
        .iterations
        .iter()
        .filter(|s| reported && s.iteration <= query.since)
        .rev()
        .take(RECENT_EVALUATIONS_RESENT)
        .collect();
    resent.reverse();
    let iterations: Vec<serde_json::Value> = resent
        .into_iter()
        .chain(run.iterations.iter().filter(|s| s.iteration > query.since))
        .map(|s| {
            let gap = reports
                .iter()
                .find(|d| d.iteration == s.iteration)
                .and_then(|d| d.report.map(|r| r.ipm_gap));
            serde_json::json!({
                "iteration": s.iteration,
                "beta": s.beta,
                "steps": s.steps,
                "labeled_steps": s.labeled_steps,
                "takeovers": s.takeovers,
                "episodes": s.episodes,
                "surplus_steps": s.surplus_steps,
                "dataset_size": s.dataset_size,
                "policy_version": s.policy_version,
                "fit_seconds": s.fit_seconds,
                "evaluation": s.evaluation,
                "best": s.policy_version == run.best_version,
                "ipm_gap": gap,
            })
        })
        .collect();
    let cursor = run
        .iterations
        .iter()
        .map(|s| s.iteration)
        .max()
        .unwrap_or(0)
        .max(query.since);
    let queue = api.labeling.queue_stats(&id).await?;
    let trained_by = api.runs.trainer_of(&handle).await;
    let newest = handle.newest_discriminator();
    Ok(Json(serde_json::json!({
        "run_id": run.id,
        "status": run.status,
        "iteration": run.iteration,
        "policy_version": run.policy_version,
        "best_version": run.best_version,
        "validation": {
            "source": run.spec.evaluation_source(),
            "metric": run.spec.validation.metric_name(),
            "goal": run.spec.validation.goal,
            "episodes": run.spec.evaluation_episodes(),
            // The race for the best version: episodes per version at most, and beyond
            // `episodes` over the run.
            "max_episodes": run.spec.validation.max_episodes(run.spec.evaluation_episodes()),
            "race_episodes": run
                .spec
                .validation
                .race_episodes(run.spec.evaluation_episodes(), run.spec.iterations),
        },
        "failures": run.failures,
        "failed_reason": run.failed_reason,
        "archived": run.archived,
        "created_at_ms": run.created_at_ms,
        "last_worker_seen_ms": run.last_worker_seen_ms,
        // The replica that holds the run's trainer lease (null while none does).
        "trained_by": trained_by,
        // The server's clock, which `last_worker_seen_ms` is measured by.
        "now_ms": api.core.clock.now_ms(),
        "cursor": cursor,
        "iterations": iterations,
        "live": {
            "steps": run.steps,
            "labeled_steps": run.labeled_steps,
            "episodes": run.episodes,
            "ingest_steps_per_second": handle.ingest_rate(crate::clock::now_ms(), 10_000),
            "queue": queue,
            "discriminator": (newest.version > 0).then(|| serde_json::json!({
                "version": newest.version,
                "ipm_gap": newest.report.map(|r| r.ipm_gap),
            })),
        },
    })))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ListRunsQuery {
    /// `?include_archived=true`: the archived runs too.
    #[serde(default)]
    include_archived: bool,
}

async fn list_runs(
    State(api): State<Api>,
    _auth: Auth<ReadNeed>,
    query: Result<Query<ListRunsQuery>, QueryRejection>,
) -> Result<Json<Vec<Run>>, ApiError> {
    let Query(query) = query.map_err(|e| query_error(e, "include_archived"))?;
    api.runs.ensure_current()?;
    Ok(Json(
        api.runs
            .listed(query.include_archived)
            .iter()
            .map(|r| r.snapshot())
            .collect(),
    ))
}

/// Stops a running run (`Runs.CancelRun`); 200 with the run, 412 when it finished already.
async fn cancel_run(
    State(api): State<Api>,
    _auth: Auth<AdministerNeed>,
    Path(id): Path<String>,
) -> Result<Json<Run>, ApiError> {
    Ok(Json(api.runs.cancel_run(&id).await?))
}

/// `{"archived": true | false}`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ArchiveBody {
    archived: bool,
}

async fn archive_run(
    State(api): State<Api>,
    _auth: Auth<AdministerNeed>,
    Path(id): Path<String>,
    JsonBody(body): JsonBody<ArchiveBody>,
) -> Result<Json<Run>, ApiError> {
    Ok(Json(api.runs.archive_run(&id, body.archived).await?))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DeleteRunQuery {
    /// `?force=true`: cancel a running run first instead of refusing.
    #[serde(default)]
    force: bool,
}

/// Removes a finished run and every row keyed by it (`Runs.DeleteRun`): 200 with
/// `{"deleted": id, "steps": n}`, 412 for a running run without `force`.
async fn delete_run(
    State(api): State<Api>,
    _auth: Auth<AdministerNeed>,
    Path(id): Path<String>,
    query: Result<Query<DeleteRunQuery>, QueryRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let Query(query) = query.map_err(|e| query_error(e, "force"))?;
    let steps = api.runs.delete_run(&id, query.force).await?;
    Ok(Json(serde_json::json!({ "deleted": id, "steps": steps })))
}

async fn get_run(
    State(api): State<Api>,
    _auth: Auth<ReadNeed>,
    Path(id): Path<String>,
) -> Result<Json<Run>, ApiError> {
    api.runs.ensure_current()?;
    Ok(Json(api.runs.find_run(&id).await?.snapshot()))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PolicyQuery {
    #[serde(default)]
    version: u32,
}

async fn get_policy(
    State(api): State<Api>,
    _auth: Auth<ReadNeed>,
    Path(id): Path<String>,
    query: Result<Query<PolicyQuery>, QueryRejection>,
) -> Result<impl IntoResponse, ApiError> {
    let Query(query) = query.map_err(|e| query_error(e, "version"))?;
    let run = api.runs.find_run(&id).await?;
    let published = api.policies.policy(&run, query.version).await?;
    let inline = published.policy.numbers() <= INLINE_POLICY_NUMBERS;
    let encode = move || policy_json_bytes(&id, &published);
    // A big policy's JSON is built on the compute pool, off the threads serving requests.
    let body = if inline {
        encode().map_err(|e| ApiError::Internal(e.into()))?
    } else {
        api.core
            .compute(&run.id, Work::Encoding, move || Ok(encode()?))
            .await
            .map_err(ApiError::Internal)?
    };
    Ok(([(header::CONTENT_TYPE, "application/json")], body))
}

/// The `Policy` message of `types.proto` as JSON (`artifact::json`): the same row-major weights
/// and concrete feature maps, so an HTTP client evaluates it exactly as a gRPC one does.
fn policy_json_bytes(run_id: &str, published: &PublishedPolicy) -> serde_json::Result<Vec<u8>> {
    let meta = &published.meta;
    let facts = json::VersionFacts {
        run_id,
        version: meta.version,
        trained_after_iteration: meta.trained_after_iteration,
        dataset_size: meta.dataset_size,
        created_at_ms: meta.created_at_ms,
        evaluation: meta.evaluation.as_ref(),
    };
    json::to_vec(facts, &WirePolicy::from(&published.policy))
}

async fn metrics(State(api): State<Api>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, crate::service::metrics::CONTENT_TYPE)],
        api.core.metrics.render(),
    )
}

async fn lease(
    State(api): State<Api>,
    _auth: Auth<LabelNeed>,
    Path(id): Path<String>,
    JsonBody(request): JsonBody<LeaseRequest>,
) -> Result<Json<Lease>, ApiError> {
    Ok(Json(api.labeling.lease_labels(&id, request).await?))
}

async fn submit_labels(
    State(api): State<Api>,
    auth: Auth<LabelNeed>,
    Path(id): Path<String>,
    JsonBody(submission): JsonBody<Submission>,
) -> Result<Json<SubmissionReceipt>, ApiError> {
    Ok(Json(
        api.labeling
            .submit_labels(&id, submission, auth.role)
            .await?,
    ))
}

async fn release(
    State(api): State<Api>,
    _auth: Auth<LabelNeed>,
    Path(id): Path<String>,
    JsonBody(end): JsonBody<EndLease>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let released = api.labeling.end_lease(&id, end, false).await?;
    Ok(Json(serde_json::json!({ "released": released })))
}

async fn skip(
    State(api): State<Api>,
    _auth: Auth<LabelNeed>,
    Path(id): Path<String>,
    JsonBody(end): JsonBody<EndLease>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let skipped = api.labeling.end_lease(&id, end, true).await?;
    Ok(Json(serde_json::json!({ "skipped": skipped })))
}

async fn renew(
    State(api): State<Api>,
    _auth: Auth<LabelNeed>,
    Path(id): Path<String>,
    JsonBody(renew): JsonBody<RenewLease>,
) -> Result<Json<Renewed>, ApiError> {
    Ok(Json(api.labeling.renew_lease(&id, renew).await?))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct QueueQuery {
    state: Option<String>,
    #[serde(default)]
    after: i64,
    #[serde(default = "default_page")]
    limit: u32,
}

fn default_page() -> u32 {
    100
}

async fn list_queue(
    State(api): State<Api>,
    _auth: Auth<LabelNeed>,
    Path(id): Path<String>,
    query: Result<Query<QueueQuery>, QueryRejection>,
) -> Result<Json<Vec<QueueEntry>>, ApiError> {
    let Query(query) = query.map_err(|e| query_error(e, "query"))?;
    let page = api
        .labeling
        .queue(&id, query.state.as_deref(), query.after, query.limit)
        .await?;
    Ok(Json(page))
}

async fn queue_stats(
    State(api): State<Api>,
    _auth: Auth<LabelNeed>,
    Path(id): Path<String>,
) -> Result<Json<QueueStats>, ApiError> {
    Ok(Json(api.labeling.queue_stats(&id).await?))
}

/// A handler argument that admits the request only with a token allowing `P`.
pub struct Auth<P> {
    /// The caller's role, for the routes whose answer depends on it.
    pub role: Role,
    need: PhantomData<P>,
}

/// What a route needs, as a type.
pub trait Need {
    const PERMISSION: Permission;
}

pub struct ReadNeed;
pub struct LabelNeed;
pub struct AdministerNeed;

impl Need for ReadNeed {
    const PERMISSION: Permission = Permission::Read;
}

impl Need for LabelNeed {
    const PERMISSION: Permission = Permission::Label;
}

impl Need for AdministerNeed {
    const PERMISSION: Permission = Permission::Administer;
}

impl<P: Need + Send> FromRequestParts<Api> for Auth<P> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, api: &Api) -> Result<Self, ApiError> {
        let header = parts
            .headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok());
        let role = api.core.tokens.role(header, P::PERMISSION)?;
        Ok(Auth {
            role,
            need: PhantomData,
        })
    }
}

/// The run's built-in simulator's scene, for drawings (404 when it has none).
async fn scene(
    State(api): State<Api>,
    _auth: Auth<ReadNeed>,
    Path(id): Path<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let run = api.runs.find_run(&id).await?;
    Ok(Json(api.runs.scene(&run).await?))
}

/// The labeling page: one file with its script and styles, embedded in the binary. It asks
/// for its run, token and name (or reads them from the URL fragment) and talks to the same
/// HTTP API as any other labeler.
async fn label_page() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        include_str!("label.html"),
    )
}
