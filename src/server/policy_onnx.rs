//! A policy version as an ONNX model (`export::onnx`), over both transports: the HTTP route
//! merged into the API of [`super::http`], and the body of `Policies.GetPolicyOnnx`
//! (`policies_grpc.rs`). Both need the token that reads a policy today.
//!
//! | method | path | what |
//! | --- | --- | --- |
//! | GET | `/v1/runs/{id}/policy.onnx?version=N&observation=float32\|uint8` | the version (newest by default) as a `.onnx` file |

use std::sync::Arc;

use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;
use serde::Deserialize;

use super::convert::enum_field;
use super::grpc::INLINE_POLICY_NUMBERS;
use super::http_state::{query_error, Api};
use crate::domain::error::clip;
use crate::domain::{ApiError, FieldError};
use crate::export::onnx::{self, ModelFacts, ObservationInput};
use crate::proto as pb;
use crate::service::auth::Permission;
use crate::service::faults::Work;
use crate::service::{Core, Policies, Runs};

pub fn routes() -> Router<Api> {
    Router::new().route("/v1/runs/{id}/policy.onnx", get(policy_onnx))
}

/// Version `version` (0: the newest) of run `run_id` as the bytes of a `.onnx` file, with
/// its version number; `input` `None` takes the policy's natural input
/// ([`ObservationInput::natural_for`]). A big policy is encoded on the compute pool.
pub(crate) async fn export(
    core: &Core,
    runs: &Runs,
    policies: &Policies,
    run_id: &str,
    version: u32,
    input: Option<ObservationInput>,
) -> Result<(u32, Vec<u8>), ApiError> {
    let run = runs.find_run(run_id).await?;
    let published = policies.policy(&run, version).await?;
    let version = published.meta.version;
    let input = input.unwrap_or_else(|| ObservationInput::natural_for(&published.policy));
    let id = Arc::new(run.id.clone());
    let inline = published.policy.numbers() <= INLINE_POLICY_NUMBERS;
    let encode = {
        let id = id.clone();
        move || {
            let facts = ModelFacts {
                run_id: &id,
                version,
            };
            onnx::policy_to_onnx(&published.policy, input, facts)
        }
    };
    let model = if inline {
        encode()
    } else {
        core.compute(&id, Work::Encoding, move || Ok(encode()))
            .await
            .map_err(ApiError::Internal)?
    };
    Ok((version, model))
}

/// The `observation` query parameter (or field): `float32` or `uint8`.
fn observation_input(word: &str) -> Result<ObservationInput, ApiError> {
    ObservationInput::parse(word).ok_or_else(|| {
        FieldError::new(
            "observation",
            format!("{} is not an input type; use float32 or uint8", clip(word)),
        )
        .into()
    })
}

/// `GetPolicyOnnxRequest.observation`: `None` when unspecified, an error naming the field for
/// a value the enum does not have.
pub(crate) fn observation_from_proto(value: i32) -> Result<Option<ObservationInput>, ApiError> {
    let observation: pb::OnnxObservation = enum_field(value, "observation")?;
    Ok(match observation {
        pb::OnnxObservation::Unspecified => None,
        pb::OnnxObservation::Float32 => Some(ObservationInput::Float32),
        pb::OnnxObservation::Uint8 => Some(ObservationInput::Uint8),
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OnnxQuery {
    #[serde(default)]
    version: u32,
    #[serde(default)]
    observation: Option<String>,
}

/// `GET /v1/runs/{id}/policy.onnx`: `application/octet-stream`, saved as `{id}-v{N}.onnx`.
async fn policy_onnx(
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
    query: Result<Query<OnnxQuery>, QueryRejection>,
) -> Result<impl IntoResponse, ApiError> {
    let header = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    api.core.tokens.role(header, Permission::Read)?;
    let Query(query) = query.map_err(|e| query_error(e, "version"))?;
    let input = query
        .observation
        .as_deref()
        .map(observation_input)
        .transpose()?;
    let (version, model) = export(
        &api.core,
        &api.runs,
        &api.policies,
        &id,
        query.version,
        input,
    )
    .await?;
    let disposition = format!("attachment; filename=\"{id}-v{version}.onnx\"");
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        model,
    ))
}
