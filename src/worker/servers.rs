//! Several server addresses behind one channel: pick-first with failover.
//!
//! `--server` (and [`channel`](super::channel)) take one address or several: a comma list of
//! URLs (`http://10.0.0.5:50051,http://10.0.0.6:50051`, the scheme optional), or gRPC's own
//! form of a static list (`ipv4:10.0.0.5:50051,10.0.0.6:50051`, `ipv6:[::1]:50051,…`;
//! `dns:host:port` names one address that DNS may resolve to several).
//!
//! Every call goes to the current address. When a call fails below gRPC (the connection is
//! refused, reset or times out: the server is gone), the next address becomes the current one,
//! round the list, and the call fails with UNAVAILABLE. The caller's own retry then reaches the
//! next server: the worker retries every call it makes with backoff, and its uplink resumes the
//! session there (the session's cursor is in the database, so batches that committed are not
//! sent again and no acked step is lost). A call that reached a server and got a gRPC status
//! back, an error or not, leaves the current address as it is.
//!
//! An `https://` address is dialled over TLS ([`ClientTls`]); a handshake that fails fails the
//! call with UNAVAILABLE and a message that says why ([`super::tls::explain`]).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context as TaskContext, Poll};
use std::time::Duration;

use anyhow::Context;
use futures_util::future::BoxFuture;
use tonic::body::Body;
use tonic::codegen::http;
use tonic::transport::{Channel, Endpoint};
use tower::{Service, ServiceExt};

use super::tls::{explain, ClientTls};

/// The addresses of `servers`, each as a URL (`http://` added where no scheme is given), in
/// the order given; an error naming the address that is not one.
pub fn parse_servers(servers: &str) -> anyhow::Result<Vec<String>> {
    let servers = servers.trim();
    let (list, scheme_given) = match servers.split_once(':') {
        Some(("ipv4" | "ipv6", rest)) if !rest.starts_with("//") => (rest, false),
        Some(("dns", rest)) if !rest.starts_with("//") || rest.starts_with("///") => {
            (rest.trim_start_matches('/'), false)
        }
        _ => (servers, true),
    };
    let mut addresses = Vec::new();
    for address in list.split(',').map(str::trim) {
        anyhow::ensure!(
            !address.is_empty(),
            "the server list {servers:?} has an empty address"
        );
        let url = if scheme_given && address.contains("://") {
            address.to_string()
        } else {
            format!("http://{address}")
        };
        Endpoint::from_shared(url.clone())
            .with_context(|| format!("{address:?} in --server is not a valid server address"))?;
        addresses.push(url);
    }
    Ok(addresses)
}

/// Lazily connected channels to each of several servers, used one at a time (see the module
/// docs). Cloning shares the channels and the choice of the current one.
#[derive(Clone)]
pub struct Failover {
    servers: Arc<[(String, Channel)]>,
    current: Arc<AtomicUsize>,
}

impl Failover {
    /// A channel per address of `servers` (see [`parse_servers`]), the `https://` ones over
    /// TLS with `tls`; none dials before its first call.
    pub fn connect_lazy(servers: &str, tls: &ClientTls) -> anyhow::Result<Self> {
        let servers = parse_servers(servers)?
            .into_iter()
            .map(|url| {
                let endpoint = Endpoint::from_shared(url.clone())?
                    .connect_timeout(Duration::from_secs(5))
                    .tcp_nodelay(true);
                let endpoint = if url.starts_with("https://") {
                    endpoint
                        .tls_config(tls.config()?)
                        .with_context(|| format!("TLS for {url}"))?
                } else {
                    endpoint
                };
                Ok((url, endpoint.connect_lazy()))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Failover {
            servers: servers.into(),
            current: Arc::new(AtomicUsize::new(0)),
        })
    }
}

impl Service<http::Request<Body>> for Failover {
    type Response = http::Response<Body>;
    /// A transport error, or the UNAVAILABLE status that says why a TLS handshake failed.
    type Error = tower::BoxError;
    type Future = BoxFuture<'static, Result<Self::Response, Self::Error>>;

    /// Always ready: the chosen channel's own readiness is awaited in the call, since which
    /// channel that is may change before the call comes.
    fn poll_ready(&mut self, _cx: &mut TaskContext<'_>) -> Poll<Result<(), Self::Error>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        let n = self.servers.len();
        let at = self.current.load(Ordering::Relaxed) % n;
        let (url, mut channel) = self.servers[at].clone();
        let current = self.current.clone();
        Box::pin(async move {
            let answered = match channel.ready().await {
                Ok(ready) => ready.call(request).await,
                Err(err) => Err(err),
            };
            if let Err(err) = &answered {
                if n > 1 {
                    // Several calls may fail on the same dead server at once: the first moves
                    // on, the others find it moved.
                    let next = (at + 1) % n;
                    if current
                        .compare_exchange(at, next, Ordering::Relaxed, Ordering::Relaxed)
                        .is_ok()
                    {
                        tracing::warn!(server = %url, error = %err, "the server did not answer; failing over to the next address");
                    }
                }
            }
            answered.map_err(|err| match explain(&err) {
                Some(reason) => {
                    tonic::Status::unavailable(format!("connecting to {url}: {reason}")).into()
                }
                None => err.into(),
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_address_with_or_without_a_scheme() {
        assert_eq!(
            parse_servers("http://127.0.0.1:50051").unwrap(),
            ["http://127.0.0.1:50051"]
        );
        assert_eq!(
            parse_servers("localhost:50051").unwrap(),
            ["http://localhost:50051"]
        );
        assert_eq!(
            parse_servers("https://apprentice.example:443").unwrap(),
            ["https://apprentice.example:443"]
        );
    }

    #[test]
    fn comma_lists_and_the_grpc_forms() {
        let two = ["http://127.0.0.1:50051", "http://127.0.0.1:50052"];
        assert_eq!(
            parse_servers("http://127.0.0.1:50051, 127.0.0.1:50052").unwrap(),
            two
        );
        assert_eq!(
            parse_servers("ipv4:127.0.0.1:50051,127.0.0.1:50052").unwrap(),
            two
        );
        assert_eq!(
            parse_servers("ipv6:[::1]:50051,[::1]:50052").unwrap(),
            ["http://[::1]:50051", "http://[::1]:50052"]
        );
        assert_eq!(
            parse_servers("dns:///apprentice.svc:50051").unwrap(),
            ["http://apprentice.svc:50051"]
        );
        assert_eq!(
            parse_servers("dns:apprentice.svc:50051").unwrap(),
            ["http://apprentice.svc:50051"]
        );
    }

    #[test]
    fn an_empty_or_malformed_address_is_named() {
        let err = parse_servers("127.0.0.1:50051,,127.0.0.1:50052").unwrap_err();
        assert!(err.to_string().contains("empty address"), "{err}");
        let err = parse_servers("http://bad host:1").unwrap_err();
        assert!(format!("{err:#}").contains("bad host"), "{err:#}");
    }
}
