//! The gRPC services: `Runs`, `Rollouts` and `Policies`. Each handler decodes, calls the
//! service core and encodes; errors become statuses through `From<ApiError> for Status`.

use std::pin::Pin;
use std::sync::Arc;

use futures_util::future::BoxFuture;
use futures_util::stream::FuturesOrdered;
use futures_util::{Stream, StreamExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{
    action_to_proto, evaluation_episode_from_proto, evaluation_to_proto, policy_to_proto,
    run_to_proto, status_to_proto, step_from_proto,
};
use super::panics::spawn_stream;
use crate::domain::{observation_from_bytes, ApiError, FieldError, RunSpec, RunStatus};
use crate::proto as pb;
use crate::service::auth::Permission;
use crate::service::faults::Work;
use crate::service::{BatchReceipt, PublishedPolicy, RunHandle, RunState, Service};

/// The most states one `Act` call may ask about.
const MAX_ACT_STATES: usize = 65_536;

/// `Act` calls with at most this many states are evaluated on the calling task: tens of
/// microseconds of work, less than a hand-off to the compute pool.
const INLINE_ACT_STATES: usize = 8;

/// Policies of at most this many numbers are encoded on the calling task; bigger ones (a
/// wide ensemble, a network) on the compute pool.
pub(crate) const INLINE_POLICY_NUMBERS: usize = 16_384;

/// A published policy as its wire message, encoded on the compute pool when it is big.
pub(crate) async fn encode_policy(
    service: &Service,
    run_id: &str,
    published: Arc<PublishedPolicy>,
) -> Result<pb::Policy, Status> {
    if published.policy.numbers() <= INLINE_POLICY_NUMBERS {
        return Ok(policy_to_proto(run_id, &published));
    }
    let id = run_id.to_string();
    service
        .core
        .compute(run_id, Work::Encoding, move || {
            Ok(policy_to_proto(&id, &published))
        })
        .await
        .map_err(|e| Status::internal(format!("encoding the policy failed: {e}")))
}

pub(crate) type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

#[derive(Clone)]
pub struct Grpc {
    pub(crate) service: Arc<Service>,
}

impl Grpc {
    pub fn new(service: Arc<Service>) -> Self {
        Grpc { service }
    }

    /// Checks the call's bearer token against what it needs.
    pub(crate) fn authorize<T>(
        &self,
        request: &Request<T>,
        needed: Permission,
    ) -> Result<(), Status> {
        let header = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        Ok(self.service.core.tokens.authorize(header, needed)?)
    }
}

fn invalid(err: FieldError) -> Status {
    ApiError::InvalidArgument(err).into()
}

#[tonic::async_trait]
impl pb::runs_server::Runs for Grpc {
    async fn create_run(
        &self,
        request: Request<pb::CreateRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        self.authorize(&request, Permission::Administer)?;
        let request = request.into_inner();
        let spec = request
            .spec
            .ok_or_else(|| invalid(FieldError::new("spec", "is required")))?;
        let spec = RunSpec::try_from(spec).map_err(|e| invalid(e.within("spec")))?;
        let created = if request.if_absent {
            self.service
                .runs
                .create_run_if_absent(spec)
                .await
                .map(|(run, _)| run)
        } else {
            self.service.runs.create_run(spec).await
        };
        // Field paths name the spec inside the request, as the message nests it.
        let run = created.map_err(|err| match err {
            ApiError::InvalidArgument(field) => ApiError::InvalidArgument(field.within("spec")),
            other => other,
        })?;
        Ok(Response::new(run_to_proto(&run)))
    }

    async fn get_run(
        &self,
        request: Request<pb::GetRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        self.authorize(&request, Permission::Read)?;
        let run = self
            .service
            .runs
            .find_run(&request.into_inner().run_id)
            .await?;
        Ok(Response::new(run_to_proto(&run.snapshot())))
    }

    async fn list_runs(
        &self,
        request: Request<pb::ListRunsRequest>,
    ) -> Result<Response<pb::ListRunsResponse>, Status> {
        self.authorize(&request, Permission::Read)?;
        let runs = self
            .service
            .runs
            .runs()
            .iter()
            .map(|r| run_to_proto(&r.snapshot()))
            .collect();
        Ok(Response::new(pb::ListRunsResponse { runs }))
    }
}

fn ack(receipt: &BatchReceipt) -> pb::BatchAck {
    pb::BatchAck {
        sequence: receipt.sequence,
        committed_steps: receipt.committed_steps,
        duplicate: receipt.duplicate,
        policy_version: receipt.state.policy_version,
        beta: receipt.state.beta,
        iteration: receipt.state.iteration,
        collecting: receipt.collecting,
        run_completed: receipt.state.status == RunStatus::Completed,
    }
}

/// The status a watch of `run` ends with when the run has failed: FAILED_PRECONDITION with
/// the reason, so a worker waiting for the next version stops and says why.
pub(crate) fn failed_status(run: &RunHandle) -> Option<Status> {
    let reason = run.failed_reason()?;
    Some(ApiError::FailedPrecondition(format!("run {} failed: {reason}", run.id)).into())
}

/// Decrements the connected-sessions gauge when a stream ends, however it ends.
struct Connected(Arc<Service>);

impl Drop for Connected {
    fn drop(&mut self) {
        self.0.core.metrics.session_connected(-1.0);
    }
}

#[tonic::async_trait]
impl pb::rollouts_server::Rollouts for Grpc {
    async fn open_session(
        &self,
        request: Request<pb::OpenSessionRequest>,
    ) -> Result<Response<pb::OpenSessionResponse>, Status> {
        self.authorize(&request, Permission::Rollout)?;
        let request = request.into_inner();
        let resume = (!request.session_id.is_empty()).then_some(request.session_id.as_str());
        let worker = if request.worker.is_empty() {
            "anonymous"
        } else {
            &request.worker
        };
        let (session, last_sequence) = self
            .service
            .ingest
            .open_session(&request.run_id, worker, resume)
            .await?;
        let state = session.run.state();
        tracing::info!(run = %session.run.id, session = %session.id, worker, resumed = resume.is_some(), "session opened");
        Ok(Response::new(pb::OpenSessionResponse {
            session_id: session.id.clone(),
            run: Some(run_to_proto(&session.run.snapshot())),
            policy_version: state.policy_version,
            beta: state.beta,
            iteration: state.iteration,
            last_sequence,
            max_batch_steps: self.service.ingest.max_batch_steps(),
        }))
    }

    type StreamStepsStream = BoxStream<pb::BatchAck>;

    /// Commits batches in the order they arrive and acks each after its commit, in order.
    /// Up to [`STREAM_PIPELINE`] batches of a stream are in the group commit at once: the
    /// next is read and validated while the ones before commit. The first bad batch, or a
    /// message that is not one, ends the stream with its status once the batches before it
    /// are answered; nothing of that batch is stored.
    async fn stream_steps(
        &self,
        request: Request<Streaming<pb::StepBatch>>,
    ) -> Result<Response<Self::StreamStepsStream>, Status> {
        self.authorize(&request, Permission::Rollout)?;
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(32);
        let service = self.service.clone();
        service.core.metrics.session_connected(1.0);
        spawn_stream(tx.clone(), async move {
            let _connected = Connected(service.clone());
            serve_step_stream(&service, inbound, &tx).await;
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn report_evaluation(
        &self,
        request: Request<pb::ReportEvaluationRequest>,
    ) -> Result<Response<pb::ReportEvaluationResponse>, Status> {
        self.authorize(&request, Permission::Rollout)?;
        let request = request.into_inner();
        let session = self.service.ingest.session(&request.session_id).await?;
        let episodes = request
            .episodes
            .into_iter()
            .map(evaluation_episode_from_proto)
            .collect();
        let receipt = self
            .service
            .evaluations
            .report_evaluation(&session, request.policy_version, episodes)
            .await?;
        Ok(Response::new(pb::ReportEvaluationResponse {
            stored: receipt.stored,
            duplicates: receipt.duplicates,
            surplus: receipt.surplus,
            evaluation: receipt.evaluation.as_ref().map(evaluation_to_proto),
            episodes_wanted: receipt.wanted,
            best_version: receipt.best_version,
        }))
    }
}

/// A stream's batches in the group commit at once, at most: the uplink's window
/// (`worker/uplink.rs`), so that while one group commits, a worker's next batches are read,
/// checked and queued for the group after it, and the writer never waits for them.
const STREAM_PIPELINE: usize = 8;

type Answer<'a> = BoxFuture<'a, Result<pb::BatchAck, Status>>;

/// Reads batches, queues each for the group commit, and sends the answers in order; returns
/// when the stream ends (the client's end, a bad batch, shutdown) with every queued batch
/// answered.
async fn serve_step_stream(
    service: &Service,
    mut inbound: Streaming<pb::StepBatch>,
    tx: &mpsc::Sender<Result<pb::BatchAck, Status>>,
) {
    let mut answers: FuturesOrdered<Answer<'_>> = FuturesOrdered::new();
    let mut reading = true;
    // Set at shutdown: sent after the answers of the batches already queued.
    let mut closing: Option<Status> = None;
    while reading || !answers.is_empty() {
        tokio::select! {
            biased;
            Some(answer) = answers.next(), if !answers.is_empty() => {
                let failed = answer.is_err();
                if tx.send(answer).await.is_err() || failed {
                    return;
                }
            }
            _ = service.core.shutdown.cancelled(), if closing.is_none() && reading => {
                reading = false;
                closing = Some(Status::unavailable(
                    "the server is shutting down; reconnect and resend unacknowledged batches",
                ));
            }
            next = inbound.message(), if reading && answers.len() < STREAM_PIPELINE => {
                match next {
                    Ok(Some(batch)) => match queue_batch(service, batch).await {
                        Ok(answer) => answers.push_back(answer),
                        Err(status) => {
                            // After a bad batch nothing more is read: its status ends the
                            // stream, after the answers of the batches before it.
                            reading = false;
                            answers.push_back(Box::pin(std::future::ready(Err(status))));
                        }
                    },
                    Ok(None) => reading = false,
                    Err(status) => {
                        // A message that could not be read (over the size limit, or not a
                        // StepBatch) ends the stream with its status, so the client knows the
                        // batch was not stored. A client that went away never reads it;
                        // the send then fails, harmlessly.
                        let status = pb::codec::over_limit(status);
                        tracing::debug!(%status, "step stream ended by a message that could not be read");
                        reading = false;
                        answers.push_back(Box::pin(std::future::ready(Err(status))));
                    }
                }
            }
        }
    }
    if let Some(status) = closing {
        let _ = tx.send(Err(status)).await;
    }
}

/// Decodes a batch and queues it for the group commit; the answer is the future of its ack
/// (an online run's batch is committed on its own, in order, and answered at once). A batch
/// refused before it was queued is the stream's last.
async fn queue_batch(service: &Service, batch: pb::StepBatch) -> Result<Answer<'_>, Status> {
    let session = service.ingest.session(&batch.session_id).await?;
    let space = &session.run.spec.action_space;
    let mut steps = Vec::with_capacity(batch.steps.len());
    for (i, step) in batch.steps.into_iter().enumerate() {
        match step_from_proto(step, space) {
            Ok(step) => steps.push(step),
            Err(err) => {
                service.core.metrics.batch_rejected(&session.run.id);
                return Err(invalid(err.within(&format!("steps[{i}]"))));
            }
        }
    }
    if session.run.spec.online {
        let receipt = service
            .ingest
            .append_batch(&session, batch.sequence, steps)
            .await?;
        return Ok(Box::pin(std::future::ready(Ok(ack(&receipt)))));
    }
    let queued = service
        .ingest
        .queue_batch(&session, batch.sequence, steps)
        .await?;
    Ok(Box::pin(async move {
        let receipt = service.ingest.batch_committed(queued).await?;
        Ok(ack(&receipt))
    }))
}

/// The update `WatchPolicy` sends for the newest version. The version, its β and its weights
/// all come from one published policy, so an update never pairs one version's number with
/// another's weights.
async fn policy_update(
    service: &Service,
    run: &RunHandle,
    state: RunState,
    request: &pb::WatchPolicyRequest,
) -> Result<pb::PolicyUpdate, Status> {
    let published = run.newest_policy();
    let version = published.meta.version;
    let policy = if request.include_weights {
        Some(encode_policy(service, &run.id, published).await?)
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
impl pb::policies_server::Policies for Grpc {
    async fn get_policy(
        &self,
        request: Request<pb::GetPolicyRequest>,
    ) -> Result<Response<pb::GetPolicyResponse>, Status> {
        self.authorize(&request, Permission::Read)?;
        let request = request.into_inner();
        let run = self.service.runs.find_run(&request.run_id).await?;
        let state = run.state();
        if request.version == 0 && request.known_version == state.policy_version {
            return Ok(Response::new(pb::GetPolicyResponse {
                version: state.policy_version,
                unchanged: true,
                policy: None,
                best_version: state.best_version,
            }));
        }
        let published = self.service.policies.policy(&run, request.version).await?;
        Ok(Response::new(pb::GetPolicyResponse {
            version: published.meta.version,
            unchanged: false,
            policy: Some(encode_policy(&self.service, &run.id, published).await?),
            best_version: state.best_version,
        }))
    }

    type WatchPolicyStream = BoxStream<pb::PolicyUpdate>;

    /// Sends an update whenever a new version is published (and the current one first when
    /// `after_version` is older); ends after the run completes or at shutdown.
    async fn watch_policy(
        &self,
        request: Request<pb::WatchPolicyRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        self.authorize(&request, Permission::Read)?;
        let request = request.into_inner();
        let run = self.service.runs.find_run(&request.run_id).await?;
        let mut changes = run.subscribe();
        let (tx, rx) = mpsc::channel(8);
        let (service, shutdown) = (self.service.clone(), self.service.core.shutdown.clone());
        spawn_stream(tx.clone(), async move {
            let mut sent = request.after_version;
            loop {
                let state = *changes.borrow_and_update();
                if state.policy_version > sent {
                    let update = match policy_update(&service, &run, state, &request).await {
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
        self.authorize(&request, Permission::Rollout)?;
        let mut request = request.into_inner();
        let run = self.service.runs.find_run(&request.run_id).await?;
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
        let published = self.service.policies.policy(&run, request.version).await?;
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
            self.service
                .core
                .compute(&run.id, Work::Act, move || Ok(evaluate()))
                .await
                .map_err(|e| Status::internal(format!("acting failed: {e}")))?
        };
        Ok(Response::new(pb::ActResponse { version, actions }))
    }
}
