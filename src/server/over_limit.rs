//! The status of a call whose request tonic refused before any handler saw it: a message over
//! the size limit is RESOURCE_EXHAUSTED, gRPC's code for it, rather than tonic's OUT_OF_RANGE.
//! A stream's handlers map what their own reads refuse (`proto::codec::over_limit`); this
//! wrapper maps the trailers-only responses tonic sends when a unary request, or the request
//! of a server-streaming call, is over the limit.

use std::convert::Infallible;
use std::task::{Context, Poll};

use tonic::body::Body;
use tonic::codegen::{http, BoxFuture, Service};
use tonic::server::NamedService;
use tonic::{Code, Status};

use crate::proto as pb;

/// A generated gRPC server whose refusals of oversized requests say RESOURCE_EXHAUSTED.
#[derive(Debug, Clone)]
pub(crate) struct OverLimitStatus<S>(pub S);

impl<S: NamedService> NamedService for OverLimitStatus<S> {
    const NAME: &'static str = S::NAME;
}

impl<S> Service<http::Request<Body>> for OverLimitStatus<S>
where
    S: Service<http::Request<Body>, Response = http::Response<Body>, Error = Infallible>,
    S::Future: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Infallible>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<Body>) -> Self::Future {
        let call = self.0.call(request);
        Box::pin(async move {
            let mut response = call.await?;
            // Only a trailers-only response carries its status in the headers; the handlers
            // never answer OUT_OF_RANGE, so here it is always tonic's size limit.
            if let Some(status) = Status::from_header_map(response.headers()) {
                if status.code() == Code::OutOfRange {
                    let mapped = pb::codec::over_limit(status);
                    if mapped.add_header(response.headers_mut()).is_err() {
                        tracing::warn!("could not write the status of an oversized request");
                    }
                }
            }
            Ok(response)
        })
    }
}
