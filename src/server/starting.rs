//! What a server answers while it starts: its ports are bound first, and until the core is up
//! (the database reached, the schema migrated — or another replica's migration waited for —
//! the runs loaded) they answer probes: gRPC health NOT_SERVING (the server and each
//! service) and every other method UNAVAILABLE (clients retry it), HTTP `/healthz` 200 (the process is alive) and `/readyz` and every other path
//! 503. A load balancer sends nothing to a replica that is starting, and a probe gets an
//! answer rather than a connection that hangs. Both listeners are twins of the ones the full
//! server serves on (one socket), so nothing is refused at the hand-over.

use std::time::Duration;

use axum::http::StatusCode;
use axum::routing::get;
use axum::Router;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic::transport::server::TcpIncoming;
use tonic_health::pb::health_server::{Health, HealthServer};

use super::listener;
use super::tls::ServerTls;

/// What a starting server answers on every path but `/healthz`.
const STARTING: (StatusCode, &str) = (
    StatusCode::SERVICE_UNAVAILABLE,
    "starting: the database schema is being brought up to date or the runs loaded",
);

/// `listener` and a twin on the same socket: what one accepts, the other could have.
pub(super) fn twin(listener: TcpListener) -> std::io::Result<(TcpListener, TcpListener)> {
    let socket = listener.into_std()?;
    let other = socket.try_clone()?;
    Ok((
        TcpListener::from_std(socket)?,
        TcpListener::from_std(other)?,
    ))
}

/// Answers probes on `grpc` (with `health`, which says NOT_SERVING) and `http` as a server
/// that is starting, until the token it returns is cancelled.
pub(super) fn answer_while_starting(
    grpc: TcpListener,
    http: TcpListener,
    health: HealthServer<impl Health>,
    tls: Option<ServerTls>,
    header_read_timeout: Duration,
) -> CancellationToken {
    let started = CancellationToken::new();
    let incoming = TcpIncoming::from(grpc).with_nodelay(Some(true));
    // Every other method answers UNAVAILABLE, which clients retry (a worker reconnecting to a
    // restarted server resends), where tonic's own fallback would say UNIMPLEMENTED.
    let starting = axum::Router::new().fallback(|| async {
        let (parts, ()) = tonic::Status::unavailable(STARTING.1)
            .into_http::<()>()
            .into_parts();
        axum::http::Response::from_parts(parts, axum::body::Body::empty())
    });
    let routes = tonic::transport::Server::builder()
        .add_routes(tonic::service::Routes::from(starting).add_service(health));
    let stop = started.clone().cancelled_owned();
    let grpc_server = match &tls {
        None => tokio::spawn(routes.serve_with_incoming_shutdown(incoming, stop)),
        Some(tls) => {
            let incoming = listener::tls_incoming(
                Box::pin(incoming),
                tls.clone(),
                header_read_timeout,
                started.clone(),
            );
            tokio::spawn(routes.serve_with_incoming_shutdown(incoming, stop))
        }
    };
    tokio::spawn(async move {
        if let Ok(Err(err)) = grpc_server.await {
            tracing::warn!(error = %err, "the gRPC health service of a starting server failed");
        }
    });
    let router = Router::new()
        .route("/healthz", get(|| async { "ok" }))
        .route("/readyz", get(|| async { STARTING }))
        .fallback(|| async { STARTING });
    tokio::spawn(listener::serve(
        http,
        router,
        tls,
        header_read_timeout,
        started.clone(),
    ));
    started
}
