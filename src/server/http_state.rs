//! What the HTTP routes share: the components their handlers call, a JSON body read strictly
//! ([`JsonBody`]), and how a query string that cannot be read is reported.

use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequest, Request};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::de::DeserializeOwned;

use crate::domain::{strict_json, ApiError, FieldError};
use crate::service::{Core, Labeling, Live, Policies, Rewards, Runs, Service};

/// What the handlers call: the components the HTTP API reaches and nothing else (steps
/// arrive over gRPC, so ingest is not among them).
#[derive(Clone)]
pub(crate) struct Api {
    pub(crate) core: Arc<Core>,
    pub(crate) runs: Arc<Runs>,
    pub(crate) labeling: Arc<Labeling>,
    pub(crate) policies: Arc<Policies>,
    pub(crate) rewards: Arc<Rewards>,
    pub(crate) live: Arc<Live>,
}

impl Api {
    pub(crate) fn of(service: &Service) -> Self {
        Api {
            core: service.core.clone(),
            runs: service.runs.clone(),
            labeling: service.labeling.clone(),
            policies: service.policies.clone(),
            rewards: service.rewards.clone(),
            live: service.live.clone(),
        }
    }
}

/// Admits a request of the routes that sit beside `http.rs` (frames, live) only with a token
/// allowing `permission`, as `http::Auth` does for its own.
pub(crate) fn allow(
    api: &Api,
    headers: &axum::http::HeaderMap,
    permission: crate::service::auth::Permission,
) -> Result<(), ApiError> {
    let header = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    api.core.tokens.role(header, permission)?;
    Ok(())
}

/// A query string that could not be read: an unknown or missing parameter named (with the one
/// meant), any other fault reported against `field`, the parameter whose value it reads.
pub(crate) fn query_error(rejection: QueryRejection, field: &str) -> FieldError {
    let text = rejection.body_text();
    let message = text
        .strip_prefix("Failed to deserialize query string: ")
        .unwrap_or(&text);
    // axum puts the parameter's name first where it knows it: `verison: unknown field …`.
    let (at, what) = match message.split_once(": ") {
        Some((at, what)) if !at.contains(' ') => (at, what),
        _ => ("", message),
    };
    if what.starts_with("unknown field ") || what.starts_with("missing field ") {
        strict_json::from_message(at, what)
    } else {
        FieldError::new(if at.is_empty() { field } else { at }, what)
    }
}

/// A JSON body of type `T`, read strictly ([`strict_json`]), or the error that says why not:
/// 415 without a JSON content type, 413 (as plain status, turned into JSON with the route's
/// limit by [`with_body_limit`]) past the limit, otherwise a 400 naming the field in the body
/// (an unknown one with the field it most likely meant).
pub(crate) struct JsonBody<T>(pub(crate) T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for JsonBody<T> {
    type Rejection = Response;

    async fn from_request(request: Request, state: &S) -> Result<Self, Response> {
        let is_json = request
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .map(|v| {
                v.split(';')
                    .next()
                    .unwrap_or("")
                    .trim()
                    .to_ascii_lowercase()
            })
            .is_some_and(|v| {
                v == "application/json" || (v.starts_with("application/") && v.ends_with("+json"))
            });
        if !is_json {
            let body = serde_json::json!({
                "error": "send the body as JSON, with content-type: application/json",
                "field": null,
            });
            return Err((StatusCode::UNSUPPORTED_MEDIA_TYPE, Json(body)).into_response());
        }
        let bytes = match Bytes::from_request(request, state).await {
            Ok(bytes) => bytes,
            Err(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => {
                return Err(StatusCode::PAYLOAD_TOO_LARGE.into_response())
            }
            Err(e) => {
                return Err(ApiError::from(FieldError::new("body", e.body_text())).into_response())
            }
        };
        strict_json::from_slice(&bytes)
            .map(JsonBody)
            .map_err(|e| ApiError::from(e).into_response())
    }
}
