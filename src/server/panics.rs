//! A panic in a transport answers its own call and nothing else: an HTTP handler that panics
//! gets 500 with the API's JSON error, a gRPC handler INTERNAL, and the server goes on serving
//! every other call and connection. The panic's message goes to the log, not to the client.
//!
//! Both transports wrap their services in tower-http's `CatchPanicLayer`, each with the
//! response its clients read. The tasks that feed a gRPC response stream run apart from the
//! call, so they are spawned through [`spawn_stream`], which ends the stream with INTERNAL
//! rather than letting it stop as if it were done. [`InjectFaultsLayer`] gives a test's fault
//! hook its chance at every request, inside the guard.

use std::any::Any;
use std::future::Future;
use std::panic::AssertUnwindSafe;
use std::task::{Context, Poll};

use axum::http::{self, StatusCode};
use axum::response::{IntoResponse, Response};
use futures_util::future::{BoxFuture, Either};
use futures_util::FutureExt;
use tokio::sync::mpsc;
use tonic::Status;
use tower::{Layer, Service};
use tower_http::catch_panic::CatchPanicLayer;

use crate::service::compute::panic_message;
use crate::service::faults::{FaultPoint, Faults};

/// What a client is told of a panic; the message itself is in the server's log.
const PANIC_ANSWER: &str = "internal error; see the server log";

/// The HTTP API's guard: a panicking handler answers 500 `{"error": …, "field": null}`.
pub(crate) fn http_guard() -> CatchPanicLayer<fn(Box<dyn Any + Send>) -> Response> {
    CatchPanicLayer::custom(http_panic_response)
}

fn http_panic_response(payload: Box<dyn Any + Send>) -> Response {
    tracing::error!(panic = %panic_message(payload.as_ref()), "an HTTP handler panicked");
    let body = serde_json::json!({ "error": PANIC_ANSWER, "field": null });
    (StatusCode::INTERNAL_SERVER_ERROR, axum::Json(body)).into_response()
}

/// The gRPC services' guard (see [`grpc_guard`]).
pub(crate) type GrpcGuard =
    CatchPanicLayer<fn(Box<dyn Any + Send>) -> http::Response<tonic::body::Body>>;

/// The gRPC services' guard: a panicking handler answers INTERNAL (a trailers-only response,
/// so the client reads a status, not a reset stream).
pub(crate) fn grpc_guard() -> GrpcGuard {
    CatchPanicLayer::custom(grpc_panic_response)
}

fn grpc_panic_response(payload: Box<dyn Any + Send>) -> http::Response<tonic::body::Body> {
    tracing::error!(panic = %panic_message(payload.as_ref()), "a gRPC handler panicked");
    Status::internal(PANIC_ANSWER).into_http()
}

/// Spawns `task`, which feeds a response stream through (a clone of) `tx`; if it panics, the
/// stream ends with INTERNAL, so the client does not take it for a stream that ended normally.
pub(crate) fn spawn_stream<T: Send + 'static>(
    tx: mpsc::Sender<Result<T, Status>>,
    task: impl Future<Output = ()> + Send + 'static,
) {
    tokio::spawn(async move {
        if let Err(payload) = AssertUnwindSafe(task).catch_unwind().await {
            tracing::error!(panic = %panic_message(payload.as_ref()), "a gRPC stream panicked");
            let _ = tx.send(Err(Status::internal(PANIC_ANSWER))).await;
        }
    });
}

/// Calls the fault hook (`ServeOptions::faults`) at the start of every request, with the
/// request's path; without a hook it only passes the request on.
#[derive(Debug, Clone)]
pub(crate) struct InjectFaultsLayer(pub Faults);

impl<S> Layer<S> for InjectFaultsLayer {
    type Service = InjectFaults<S>;

    fn layer(&self, inner: S) -> InjectFaults<S> {
        InjectFaults {
            inner,
            faults: self.0.clone(),
        }
    }
}

#[derive(Debug, Clone)]
pub(crate) struct InjectFaults<S> {
    inner: S,
    faults: Faults,
}

impl<S, B> Service<http::Request<B>> for InjectFaults<S>
where
    S: Service<http::Request<B>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Either<S::Future, BoxFuture<'static, Result<S::Response, S::Error>>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        if !self.faults.is_set() {
            return Either::Left(self.inner.call(request));
        }
        let (faults, path) = (self.faults.clone(), request.uri().path().to_string());
        let call = self.inner.call(request);
        Either::Right(Box::pin(async move {
            faults.at(FaultPoint::Request { path: &path });
            call.await
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_stream_whose_task_panics_ends_with_internal() {
        let (tx, mut rx) = mpsc::channel::<Result<u32, Status>>(4);
        let feeder = tx.clone();
        spawn_stream(tx.clone(), async move {
            let _ = feeder.send(Ok(1)).await;
            panic!("the watch lost its run");
        });
        drop(tx);
        assert_eq!(rx.recv().await.map(|r| r.ok()), Some(Some(1)));
        let ended = rx.recv().await.expect("a status, not a silent end");
        assert_eq!(ended.expect_err("an error").code(), tonic::Code::Internal);
        assert!(rx.recv().await.is_none(), "then the stream ends");
    }

    #[tokio::test]
    async fn a_stream_whose_task_finishes_ends_without_a_status() {
        let (tx, mut rx) = mpsc::channel::<Result<u32, Status>>(4);
        let feeder = tx.clone();
        spawn_stream(tx.clone(), async move {
            let _ = feeder.send(Ok(1)).await;
        });
        drop(tx);
        assert_eq!(rx.recv().await.map(|r| r.ok()), Some(Some(1)));
        assert!(rx.recv().await.is_none());
    }
}
