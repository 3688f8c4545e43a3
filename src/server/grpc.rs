//! What the gRPC services share: the bearer-token check, the error of a bad field, the
//! stream type, a policy's encoding and the status of a failed run. Each service is its own
//! struct holding only the components it calls: `Runs` (`runs_grpc.rs`), `Rollouts`
//! (`rollouts_grpc.rs`), `Policies` (`policies_grpc.rs`) and `Rewards` (`rewards_grpc.rs`).
//! Each handler decodes, calls its components and encodes; errors become statuses through
//! `From<ApiError> for Status`.

use std::pin::Pin;
use std::sync::Arc;

use futures_util::Stream;
use tonic::{Request, Status};

use super::convert::policy_to_proto;
use crate::domain::{ApiError, FieldError};
use crate::proto as pb;
use crate::service::auth::{Permission, Tokens};
use crate::service::faults::Work;
use crate::service::{Core, PublishedPolicy, RunHandle};

/// Policies of at most this many numbers are encoded on the calling task; bigger ones (a
/// wide ensemble, a network) on the compute pool.
pub(crate) const INLINE_POLICY_NUMBERS: usize = 16_384;

/// A published policy as its wire message, encoded on the compute pool when it is big.
pub(crate) async fn encode_policy(
    core: &Core,
    run_id: &str,
    published: Arc<PublishedPolicy>,
) -> Result<pb::Policy, Status> {
    if published.policy.numbers() <= INLINE_POLICY_NUMBERS {
        return Ok(policy_to_proto(run_id, &published));
    }
    let id = run_id.to_string();
    core.compute(run_id, Work::Encoding, move || {
        Ok(policy_to_proto(&id, &published))
    })
    .await
    .map_err(|e| Status::internal(format!("encoding the policy failed: {e}")))
}

pub(crate) type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// Checks the call's bearer token against what it needs.
pub(crate) fn authorize<T>(
    tokens: &Tokens,
    request: &Request<T>,
    needed: Permission,
) -> Result<(), Status> {
    let header = request
        .metadata()
        .get("authorization")
        .and_then(|v| v.to_str().ok());
    Ok(tokens.authorize(header, needed)?)
}

/// INVALID_ARGUMENT naming the field.
pub(crate) fn invalid(err: FieldError) -> Status {
    ApiError::InvalidArgument(err).into()
}

/// The status a watch of `run` ends with when the run has failed: FAILED_PRECONDITION with
/// the reason, so a worker waiting for the next version stops and says why.
pub(crate) fn failed_status(run: &RunHandle) -> Option<Status> {
    let reason = run.failed_reason()?;
    Some(ApiError::FailedPrecondition(format!("run {} failed: {reason}", run.id)).into())
}
