//! The HTTP routes of what people labeling see besides the numbers, merged into the API of
//! [`super::http`]:
//!
//! | method | path | what |
//! | --- | --- | --- |
//! | GET | `/v1/runs/{id}/frames/{step_id}` | a step's frame: the PNG or JPEG its worker sent, or a pixel run's image observation as PNG |
//! | GET | `/v1/runs/{id}/frames/{step_id}/context?before=4` | the frames of the step's episode up to it (at most `before` earlier ones, 0 to 16) |
//! | GET | `/v1/runs/{id}/labels/disagreements?after=&limit=` | states labeled more than once, every label with who gave it (admin) |

use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::{Json, Router};
use serde::Deserialize;

use super::http_state::{allow, query_error, Api};
use crate::domain::error::clip;
use crate::domain::{ApiError, FieldError};
use crate::service::auth::Permission;
use crate::service::labeling::frames::{DisagreementView, FrameContext};

pub fn routes() -> Router<Api> {
    Router::new()
        .route("/v1/runs/{id}/frames/{step_id}", get(frame))
        .route("/v1/runs/{id}/frames/{step_id}/context", get(context))
        .route("/v1/runs/{id}/labels/disagreements", get(disagreements))
}

fn step_id(raw: &str) -> Result<i64, ApiError> {
    raw.parse::<i64>().map_err(|_| {
        FieldError::new(
            "step_id",
            format!("{} is not a request id (an integer)", clip(raw)),
        )
        .into()
    })
}

async fn frame(
    State(api): State<Api>,
    headers: HeaderMap,
    Path((id, step)): Path<(String, String)>,
) -> Result<impl IntoResponse, ApiError> {
    allow(&api, &headers, Permission::Label)?;
    let (media_type, data) = api.labeling.frame(&id, step_id(&step)?).await?;
    Ok((
        [
            (header::CONTENT_TYPE, media_type.as_str()),
            // A step's frame never changes; it may only be dropped.
            (header::CACHE_CONTROL, "private, max-age=3600"),
        ],
        data,
    ))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ContextQuery {
    before: Option<u32>,
}

async fn context(
    State(api): State<Api>,
    headers: HeaderMap,
    Path((id, step)): Path<(String, String)>,
    query: Result<Query<ContextQuery>, QueryRejection>,
) -> Result<Json<FrameContext>, ApiError> {
    allow(&api, &headers, Permission::Label)?;
    let Query(query) = query.map_err(|e| query_error(e, "before"))?;
    Ok(Json(
        api.labeling
            .frame_context(&id, step_id(&step)?, query.before)
            .await?,
    ))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PageQuery {
    #[serde(default)]
    after: i64,
    #[serde(default = "default_limit")]
    limit: u32,
}

fn default_limit() -> u32 {
    100
}

async fn disagreements(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
    query: Result<Query<PageQuery>, QueryRejection>,
) -> Result<Json<Vec<DisagreementView>>, ApiError> {
    allow(&api, &headers, Permission::Administer)?;
    let Query(query) = query.map_err(|e| query_error(e, "query"))?;
    Ok(Json(
        api.labeling
            .disagreements(&id, query.after, query.limit)
            .await?,
    ))
}
