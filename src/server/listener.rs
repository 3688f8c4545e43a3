//! Serves the HTTP router on a TCP listener with hyper-util's connection builder, one task per
//! connection. `axum::serve` does the same but cannot set hyper's header read timeout, so a
//! client that opens a connection and sends its headers a byte at a time would hold it forever.
//! With TLS the connection's task first makes the handshake, within the same timeout
//! ([`ServerTls::accept`]); the gRPC listener's connections get theirs in [`tls_incoming`].
//!
//! On shutdown the listener stops accepting and every connection shuts down gracefully: an idle
//! one closes at once, one with a request in flight closes after its response (which the
//! request timeout bounds). The connections are owned by this future, so dropping it — what
//! `serve_then_drain` does when the shutdown grace runs out — closes them all.

use std::time::Duration;

use axum::Router;
use futures_util::{Stream, StreamExt};
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio::task::JoinSet;
use tokio_rustls::server::TlsStream;
use tokio_util::sync::CancellationToken;

use super::tls::{Listener, ServerTls};

/// How long to wait before accepting again after an error that is not one connection's (out
/// of file descriptors, say), so the loop does not spin.
const ACCEPT_BACKOFF: Duration = Duration::from_secs(1);

/// Accepts connections on `listener` and serves `router` on each until `shutdown`, then waits
/// for the open connections to finish their requests and close. With `tls`, every connection
/// speaks TLS.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    tls: Option<ServerTls>,
    header_read_timeout: Duration,
    shutdown: CancellationToken,
) -> std::io::Result<()> {
    let mut connections = JoinSet::new();
    loop {
        tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _peer)) => {
                    connections.spawn(serve_accepted(
                        stream,
                        router.clone(),
                        tls.clone(),
                        header_read_timeout,
                        shutdown.clone(),
                    ));
                }
                Err(err) if is_connection_error(&err) => {}
                Err(err) => {
                    tracing::error!(error = %err, "accepting an HTTP connection failed");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
            },
            // Reaps finished connections so the set holds only open ones.
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
            _ = shutdown.cancelled() => break,
        }
    }
    drop(listener);
    while connections.join_next().await.is_some() {}
    Ok(())
}

/// An error of one connection (the client went away before it was accepted), after which the
/// listener accepts again at once.
pub(super) fn is_connection_error(err: &std::io::Error) -> bool {
    use std::io::ErrorKind::{ConnectionAborted, ConnectionRefused, ConnectionReset};
    matches!(
        err.kind(),
        ConnectionRefused | ConnectionAborted | ConnectionReset
    )
}

/// Serves one accepted connection, after its TLS handshake when `tls` is given (a handshake
/// that fails or outlasts the header timeout closes it).
async fn serve_accepted(
    stream: TcpStream,
    router: Router,
    tls: Option<ServerTls>,
    header_read_timeout: Duration,
    shutdown: CancellationToken,
) {
    let _ = stream.set_nodelay(true);
    let Some(tls) = tls else {
        return serve_connection(stream, router, header_read_timeout, shutdown).await;
    };
    if let Some(stream) = tls
        .accept(Listener::Http, stream, header_read_timeout)
        .await
    {
        serve_connection(stream, router, header_read_timeout, shutdown).await;
    }
}

/// Serves one connection (HTTP/1.1, or HTTP/2 with prior knowledge or by ALPN) until the
/// client closes it, an error ends it, or shutdown lets its last request finish.
async fn serve_connection<IO>(
    stream: IO,
    router: Router,
    header_read_timeout: Duration,
    shutdown: CancellationToken,
) where
    IO: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(header_read_timeout);
    let connection = builder
        .serve_connection_with_upgrades(TokioIo::new(stream), TowerToHyperService::new(router));
    tokio::pin!(connection);
    let result = tokio::select! {
        result = connection.as_mut() => result,
        _ = shutdown.cancelled() => {
            connection.as_mut().graceful_shutdown();
            connection.await
        }
    };
    if let Err(err) = result {
        tracing::debug!(error = %err, "an HTTP connection ended with an error");
    }
}

/// The gRPC listener's connections over TLS, for tonic's `serve_with_incoming`: a task takes
/// each connection `accepted` yields and makes its handshake in a task of its own, given
/// `handshake_timeout`, so a handshake that stalls holds up no other; the connections whose
/// handshake finished come out of the stream. The tasks end with `shutdown`.
pub fn tls_incoming(
    mut accepted: impl Stream<Item = std::io::Result<TcpStream>> + Send + Unpin + 'static,
    tls: ServerTls,
    handshake_timeout: Duration,
    shutdown: CancellationToken,
) -> impl Stream<Item = std::io::Result<TlsStream<TcpStream>>> {
    let (ready, incoming) = mpsc::channel(64);
    tokio::spawn(async move {
        let mut handshakes = JoinSet::new();
        loop {
            tokio::select! {
                next = accepted.next() => match next {
                    Some(Ok(stream)) => {
                        let (tls, ready) = (tls.clone(), ready.clone());
                        handshakes.spawn(async move {
                            let accepted = tls.accept(Listener::Grpc, stream, handshake_timeout);
                            if let Some(stream) = accepted.await {
                                let _ = ready.send(Ok(stream)).await;
                            }
                        });
                    }
                    Some(Err(err)) if is_connection_error(&err) => {}
                    Some(Err(err)) => {
                        tracing::error!(error = %err, "accepting a gRPC connection failed");
                        tokio::time::sleep(ACCEPT_BACKOFF).await;
                    }
                    None => break,
                },
                Some(_) = handshakes.join_next(), if !handshakes.is_empty() => {}
                _ = shutdown.cancelled() => break,
                _ = ready.closed() => break,
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(incoming)
}
