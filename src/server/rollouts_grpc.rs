//! The gRPC `Rollouts` service: sessions, the step stream (each batch acked after its group
//! commit, in order) and the workers' evaluation reports.

use std::sync::Arc;

use futures_util::future::BoxFuture;
use futures_util::stream::FuturesOrdered;
use futures_util::StreamExt;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{
    evaluation_episode_from_proto, evaluation_request_to_proto, evaluation_to_proto, run_to_proto,
    step_from_proto,
};
use super::grpc::{authorize, invalid, BoxStream};
use super::panics::spawn_stream;
use crate::domain::RunStatus;
use crate::proto as pb;
use crate::service::auth::Permission;
use crate::service::{BatchReceipt, Core, Evaluations, Ingest, Live, Service, Wants};

/// `Rollouts` over ingest (sessions and the committer) and evaluations.
#[derive(Clone)]
pub struct RolloutsApi {
    core: Arc<Core>,
    ingest: Arc<Ingest>,
    evaluations: Arc<Evaluations>,
    live: Arc<Live>,
}

impl RolloutsApi {
    pub fn of(service: &Service) -> Self {
        RolloutsApi {
            core: service.core.clone(),
            ingest: service.ingest.clone(),
            evaluations: service.evaluations.clone(),
            live: service.live.clone(),
        }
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
        run_cancelled: receipt.state.status == RunStatus::Cancelled,
        wants: Some(wants_to_proto(receipt.wants)),
        evaluation_requests: receipt
            .evaluation_requests
            .iter()
            .map(evaluation_request_to_proto)
            .collect(),
    }
}

fn wants_to_proto(wants: Wants) -> pb::IterationWants {
    pb::IterationWants {
        steps: wants.steps,
        episodes: wants.episodes,
    }
}

/// Decrements the connected-sessions gauge when a stream ends, however it ends.
struct Connected(Arc<Core>);

impl Drop for Connected {
    fn drop(&mut self) {
        self.0.metrics.session_connected(-1.0);
    }
}

#[tonic::async_trait]
impl pb::rollouts_server::Rollouts for RolloutsApi {
    async fn open_session(
        &self,
        request: Request<pb::OpenSessionRequest>,
    ) -> Result<Response<pb::OpenSessionResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Rollout)?;
        let request = request.into_inner();
        let resume = (!request.session_id.is_empty()).then_some(request.session_id.as_str());
        let worker = if request.worker.is_empty() {
            "anonymous"
        } else {
            &request.worker
        };
        let (session, last_sequence) = self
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
            max_batch_steps: self.ingest.max_batch_steps(),
            wants: Some(wants_to_proto(session.run.wants_in(state))),
            evaluation_requests: session
                .run
                .evaluation_requests()
                .iter()
                .map(evaluation_request_to_proto)
                .collect(),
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
        authorize(&self.core.tokens, &request, Permission::Rollout)?;
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(32);
        let api = self.clone();
        api.core.metrics.session_connected(1.0);
        spawn_stream(tx.clone(), async move {
            let _connected = Connected(api.core.clone());
            serve_step_stream(&api, inbound, &tx).await;
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type LiveStream = BoxStream<pb::LiveControl>;

    /// A live worker's control stream (`live_grpc.rs`).
    async fn live(
        &self,
        request: Request<Streaming<pb::LiveUpdate>>,
    ) -> Result<Response<Self::LiveStream>, Status> {
        authorize(&self.core.tokens, &request, Permission::Rollout)?;
        let stream = super::live_grpc::open(
            self.core.clone(),
            self.ingest.clone(),
            self.live.clone(),
            request.into_inner(),
        )
        .await?;
        Ok(Response::new(stream))
    }

    async fn report_evaluation(
        &self,
        request: Request<pb::ReportEvaluationRequest>,
    ) -> Result<Response<pb::ReportEvaluationResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Rollout)?;
        let request = request.into_inner();
        let session = self.ingest.session(&request.session_id).await?;
        let episodes = request
            .episodes
            .into_iter()
            .map(evaluation_episode_from_proto)
            .collect();
        let receipt = self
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
            evaluation_requests: receipt
                .requests
                .iter()
                .map(evaluation_request_to_proto)
                .collect(),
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
    api: &RolloutsApi,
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
            _ = api.core.shutdown.cancelled(), if closing.is_none() && reading => {
                reading = false;
                closing = Some(Status::unavailable(
                    "the server is shutting down; reconnect and resend unacknowledged batches",
                ));
            }
            next = inbound.message(), if reading && answers.len() < STREAM_PIPELINE => {
                match next {
                    Ok(Some(batch)) => match queue_batch(api, batch).await {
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
async fn queue_batch(api: &RolloutsApi, batch: pb::StepBatch) -> Result<Answer<'_>, Status> {
    let session = api.ingest.session(&batch.session_id).await?;
    let space = &session.run.spec.action_space;
    let live = session.run.spec.live.is_some();
    // A live run's driven steps, (segment, episode, t, reward), and the batch's reward: the
    // segments' ranges and the fleet's totals, recorded after the commit.
    let driven: Vec<(u64, u64, u32, f32)> = batch
        .steps
        .iter()
        .filter(|s| live && s.takeover_segment != 0)
        .map(|s| (s.takeover_segment, s.episode, s.t, s.reward))
        .collect();
    let reward: f64 = batch.steps.iter().map(|s| f64::from(s.reward)).sum();
    let n = batch.steps.len() as u64;
    let mut steps = Vec::with_capacity(batch.steps.len());
    for (i, step) in batch.steps.into_iter().enumerate() {
        match step_from_proto(step, space) {
            Ok(step) => steps.push(step),
            Err(err) => {
                api.core.metrics.batch_rejected(&session.run.id);
                return Err(invalid(err.within(&format!("steps[{i}]"))));
            }
        }
    }
    if session.run.spec.online {
        let receipt = api
            .ingest
            .append_batch(&session, batch.sequence, steps)
            .await?;
        return Ok(Box::pin(std::future::ready(Ok(ack(&receipt)))));
    }
    let queued = api
        .ingest
        .queue_batch(&session, batch.sequence, steps)
        .await?;
    Ok(Box::pin(async move {
        let receipt = api.ingest.batch_committed(queued).await?;
        if live && !receipt.duplicate {
            api.live
                .steps_committed(&session, &driven, n, reward)
                .await?;
        }
        Ok(ack(&receipt))
    }))
}
