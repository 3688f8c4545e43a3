//! What a worker acts with (a version of the learner, its β, the credit the iteration still
//! gives) and the calls that move it: fetching a version, waiting for the next, opening a
//! session; each retried while the server restarts.

use std::time::Duration;

use anyhow::Context;

use super::connect::AuthChannel;
use super::credit::Credit;
use super::uplink;
use crate::learn::model::Policy;
use crate::proto as pb;
use crate::proto::policies_client::PoliciesClient;
use crate::proto::rollouts_client::RolloutsClient;

/// What a worker acts with: a version of the learner and its β.
pub(super) struct Acting {
    pub(super) version: u32,
    pub(super) beta: f32,
    pub(super) policy: Policy,
    pub(super) collecting: bool,
    pub(super) completed: bool,
    /// An admin cancelled the run: the worker stops.
    pub(super) cancelled: bool,
    pub(super) credit: Credit,
}

/// Fetches a version's weights, retrying with backoff while the server is restarting.
pub(super) async fn fetch_policy(
    policies: &mut PoliciesClient<AuthChannel>,
    run_id: &str,
    version: u32,
) -> anyhow::Result<Policy> {
    let mut delay = Duration::from_millis(100);
    let mut attempt = 0;
    loop {
        attempt += 1;
        let request = pb::GetPolicyRequest {
            run_id: run_id.to_string(),
            known_version: 0,
            version,
        };
        match policies.get_policy(request).await {
            Ok(response) => {
                let policy = response
                    .into_inner()
                    .policy
                    .context("the server sent no policy")?;
                return Policy::try_from(policy)
                    .map_err(|e| anyhow::anyhow!("the server's policy is malformed: {e}"));
            }
            Err(status) if uplink::is_retryable(&status) && attempt < 40 => {
                tracing::warn!(%status, "fetching policy version {version} failed; retrying");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => {
                return Err(anyhow::anyhow!(
                    "fetching policy version {version}: {status}"
                ))
            }
        }
    }
}

pub(super) fn observe_acks(acks: &[pb::BatchAck], acting: &mut Acting) {
    if let Some(ack) = acks.last() {
        if ack.policy_version > acting.version {
            acting.version = ack.policy_version;
            acting.beta = ack.beta;
        }
        acting.collecting = ack.collecting;
        acting.completed = ack.run_completed;
        acting.cancelled = ack.run_cancelled;
    }
}

/// Blocks on `WatchPolicy` until a version newer than the one acting is published.
pub(super) async fn wait_for_next_version(
    policies: &mut PoliciesClient<AuthChannel>,
    run_id: &str,
    acting: &mut Acting,
) -> anyhow::Result<()> {
    let mut delay = Duration::from_millis(100);
    loop {
        let watched = policies
            .watch_policy(pb::WatchPolicyRequest {
                run_id: run_id.to_string(),
                after_version: acting.version,
                include_weights: true,
            })
            .await;
        let mut stream = match watched {
            Ok(response) => response.into_inner(),
            Err(status) if uplink::is_retryable(&status) => {
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
                continue;
            }
            Err(status) => return Err(status.into()),
        };
        match stream.message().await {
            Ok(Some(update)) => {
                acting.completed = update.status == pb::RunStatus::Completed as i32;
                acting.collecting = !acting.completed;
                acting.version = update.version;
                acting.beta = update.beta;
                let policy = update.policy.context("the update carried no weights")?;
                acting.policy = Policy::try_from(policy)
                    .map_err(|e| anyhow::anyhow!("the server's policy is malformed: {e}"))?;
                return Ok(());
            }
            Ok(None) => {
                // The stream ends without an update only when the run is complete (or
                // cancelled, which stops the worker alike).
                acting.completed = true;
                return Ok(());
            }
            Err(status) if uplink::is_retryable(&status) => {
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => return Err(status.into()),
        }
    }
}

pub(super) async fn open_with_retry(
    rollouts: &mut RolloutsClient<AuthChannel>,
    run_id: &str,
    worker: &str,
) -> anyhow::Result<pb::OpenSessionResponse> {
    let mut delay = Duration::from_millis(100);
    let mut attempt = 0;
    loop {
        attempt += 1;
        match rollouts
            .open_session(pb::OpenSessionRequest {
                run_id: run_id.to_string(),
                worker: worker.to_string(),
                session_id: String::new(),
            })
            .await
        {
            Ok(response) => return Ok(response.into_inner()),
            // Unavailable, or the connection lost mid-call (a server killed as it answered:
            // Unknown "transport error", or Cancelled): the next try may reach another address.
            Err(status)
                if matches!(
                    status.code(),
                    tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled
                ) && attempt < 30 =>
            {
                tracing::warn!(%status, "server unavailable; retrying");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => {
                return Err(anyhow::anyhow!(
                    "opening a session on run {run_id}: {status}"
                ))
            }
        }
    }
}
