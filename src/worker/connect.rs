//! The channel a worker calls the servers on: dialled lazily, failed over between several
//! addresses ([`Failover`]), presenting the caller's token on every call ([`BearerToken`]),
//! over TLS to `https://` addresses ([`ClientTls`]).

use anyhow::Context;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;

use super::servers::Failover;
use super::tls::ClientTls;

/// Adds `authorization: Bearer <token>` to every call when a token is set.
#[derive(Clone)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for BearerToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// A channel that presents the caller's token.
pub type AuthChannel = InterceptedService<Failover, BearerToken>;

/// Connects lazily (the channel dials on first use and redials after a drop), presenting
/// `token` as a bearer token when one is given. `servers` is one address or several, tried
/// one at a time and failed over (see [`servers`](super::servers)).
pub fn channel(servers: &str, token: Option<&str>) -> anyhow::Result<AuthChannel> {
    tls_channel(servers, token, &ClientTls::default())
}

/// [`channel`], with `tls` for the `https://` addresses (a CA file, a client certificate).
pub fn tls_channel(
    servers: &str,
    token: Option<&str>,
    tls: &ClientTls,
) -> anyhow::Result<AuthChannel> {
    let inner = Failover::connect_lazy(servers, tls)?;
    let header = token
        .map(|t| {
            format!("Bearer {t}")
                .parse::<MetadataValue<Ascii>>()
                .context("the token has characters a header cannot carry")
        })
        .transpose()?;
    Ok(InterceptedService::new(inner, BearerToken(header)))
}
