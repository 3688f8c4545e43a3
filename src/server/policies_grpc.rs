//! The gRPC `Policies` service: a version's weights, a watch of new versions, and `Act`.

use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use super::convert::{action_to_proto, status_to_proto};
use super::grpc::{authorize, encode_policy, failed_status, invalid, BoxStream};
use super::panics::spawn_stream;
use crate::domain::{observation_from_bytes, FieldError};
use crate::proto as pb;
use crate::service::auth::Permission;
use crate::service::faults::Work;
use crate::service::{Core, Policies, RunHandle, RunState, Runs, Service};

/// The most states one `Act` call may ask about.
const MAX_ACT_STATES: usize = 65_536;

/// `Act` calls with at most this many states are evaluated on the calling task: tens of
/// microseconds of work, less than a hand-off to the compute pool.
const INLINE_ACT_STATES: usize = 8;

/// `Policies` over the runs (to find one) and the policies component.
#[derive(Clone)]
pub struct PoliciesApi {
    core: Arc<Core>,
    runs: Arc<Runs>,
    policies: Arc<Policies>,
}

impl PoliciesApi {
    pub fn of(service: &Service) -> Self {
        PoliciesApi {
            core: service.core.clone(),
            runs: service.runs.clone(),
            policies: service.policies.clone(),
        }
    }
}

/// The update `WatchPolicy` sends for the newest version. The version, its β and its weights
/// all come from one published policy, so an update never pairs one version's number with
/// another's weights.
async fn policy_update(
    core: &Core,
    run: &RunHandle,
    state: RunState,
    request: &pb::WatchPolicyRequest,
) -> Result<pb::PolicyUpdate, Status> {
    let published = run.newest_policy();
    let version = published.meta.version;
    let policy = if request.include_weights {
        Some(encode_policy(core, &run.id, published).await?)
    } else {
        None
    };
    Ok(pb::PolicyUpdate {
        version,
        beta: run.spec.beta(version),
        iteration: version.min(run.spec.iterations),
        status: status_to_proto(state.status) as i32,
        policy,
        best_version: state.best_version,
    })
}

#[tonic::async_trait]
impl pb::policies_server::Policies for PoliciesApi {
    async fn get_policy(
        &self,
        request: Request<pb::GetPolicyRequest>,
    ) -> Result<Response<pb::GetPolicyResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        let request = request.into_inner();
        let run = self.runs.find_run(&request.run_id).await?;
        let state = run.state();
        if request.version == 0 && request.known_version == state.policy_version {
            return Ok(Response::new(pb::GetPolicyResponse {
                version: state.policy_version,
                unchanged: true,
                policy: None,
                best_version: state.best_version,
            }));
        }
        let published = self.policies.policy(&run, request.version).await?;
        Ok(Response::new(pb::GetPolicyResponse {
            version: published.meta.version,
            unchanged: false,
            policy: Some(encode_policy(&self.core, &run.id, published).await?),
            best_version: state.best_version,
        }))
    }

    type WatchPolicyStream = BoxStream<pb::PolicyUpdate>;

    /// Sends an update whenever a new version is published (and the current one first when
    /// `after_version` is older); ends after the run completes or is cancelled (OK), fails
    /// (FAILED_PRECONDITION with the reason), or at shutdown.
    async fn watch_policy(
        &self,
        request: Request<pb::WatchPolicyRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        let request = request.into_inner();
        let run = self.runs.find_run(&request.run_id).await?;
        let mut changes = run.subscribe();
        let (tx, rx) = mpsc::channel(8);
        let (core, shutdown) = (self.core.clone(), self.core.shutdown.clone());
        spawn_stream(tx.clone(), async move {
            let mut sent = request.after_version;
            loop {
                let state = *changes.borrow_and_update();
                if state.policy_version > sent {
                    let update = match policy_update(&core, &run, state, &request).await {
                        Ok(update) => update,
                        Err(status) => {
                            let _ = tx.send(Err(status)).await;
                            return;
                        }
                    };
                    let version = update.version;
                    if tx.send(Ok(update)).await.is_err() {
                        return;
                    }
                    sent = version;
                }
                if state.status.is_finished() {
                    if let Some(failed) = failed_status(&run) {
                        let _ = tx.send(Err(failed)).await;
                    }
                    return;
                }
                tokio::select! {
                    changed = changes.changed() => if changed.is_err() { return },
                    _ = shutdown.cancelled() => {
                        let _ = tx.send(Err(Status::unavailable("the server is shutting down"))).await;
                        return;
                    }
                    _ = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn act(
        &self,
        request: Request<pb::ActRequest>,
    ) -> Result<Response<pb::ActResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Rollout)?;
        let mut request = request.into_inner();
        let run = self.runs.find_run(&request.run_id).await?;
        let dim = run.spec.observation_dim as usize;
        let (field, unit) = if request.observation_bytes.is_empty() {
            ("observations", "values")
        } else if request.observations.is_empty() {
            request.observations = observation_from_bytes(&request.observation_bytes);
            ("observation_bytes", "bytes")
        } else {
            return Err(invalid(FieldError::new(
                "observation_bytes",
                "is set together with observations; send the observations one way",
            )));
        };
        if request.observations.len() % dim != 0 {
            return Err(invalid(FieldError::new(
                field,
                format!(
                    "has {} {unit}, not a multiple of observation_dim {dim}{}",
                    request.observations.len(),
                    run.spec.image_hint()
                ),
            )));
        }
        let count = request.observations.len() / dim;
        if count > MAX_ACT_STATES {
            return Err(invalid(FieldError::new(
                field,
                format!("holds {count} states, more than the limit of {MAX_ACT_STATES}"),
            )));
        }
        if let Some(k) = request.observations.iter().position(|v| !v.is_finite()) {
            return Err(invalid(FieldError::new(
                format!("observations[{k}]"),
                "is not a finite number",
            )));
        }
        if !(0.0..1.0).contains(&request.draw) {
            return Err(invalid(FieldError::new(
                "draw",
                format!("{} is not in [0, 1)", request.draw),
            )));
        }
        let context = crate::learn::model::ActContext {
            t: request.t,
            draw: request.draw,
        };
        let published = self.policies.policy(&run, request.version).await?;
        let version = published.meta.version;
        let evaluate = move || {
            request
                .observations
                .chunks_exact(dim)
                .map(|obs| action_to_proto(&published.policy.act(obs, context)))
                .collect::<Vec<_>>()
        };
        // A few states cost less than the hop to another thread; many states are numeric work
        // for the compute pool, off the async threads serving ingest.
        let actions = if count <= INLINE_ACT_STATES {
            evaluate()
        } else {
            self.core
                .compute(&run.id, Work::Act, move || Ok(evaluate()))
                .await
                .map_err(|e| Status::internal(format!("acting failed: {e}")))?
        };
        Ok(Response::new(pb::ActResponse { version, actions }))
    }

    async fn get_policy_onnx(
        &self,
        request: Request<pb::GetPolicyOnnxRequest>,
    ) -> Result<Response<pb::GetPolicyOnnxResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        let request = request.into_inner();
        let input = super::policy_onnx::observation_from_proto(request.observation)?;
        let (version, model) = super::policy_onnx::export(
            &self.core,
            &self.runs,
            &self.policies,
            &request.run_id,
            request.version,
            input,
        )
        .await?;
        Ok(Response::new(pb::GetPolicyOnnxResponse { version, model }))
    }
}
