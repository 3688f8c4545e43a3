//! The worker's end of `StreamSteps`: numbered batches, a window of batches in flight, and
//! reconnects that lose nothing and send nothing twice.
//!
//! Every batch stays in `unacked` until its ack arrives (an ack means committed). When the
//! stream breaks, the uplink waits with exponential backoff, resumes the session with
//! `OpenSession(session_id)` — whose `last_sequence` says which batches did commit — drops
//! those, and resends the rest in order on a new stream. The server treats a sequence at or
//! below the session's last as a resend, so a batch whose ack was lost is not stored twice.
//! The batches a resume drops get no ack (theirs were lost with the old stream), so whatever
//! waits for acks looks again after each reconnect at what is still unacked.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use futures_util::FutureExt;
use prost::bytes::{Buf, BufMut};
use prost::encoding::{DecodeContext, WireType};
use prost::DecodeError;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::codegen::http::uri::PathAndQuery;
use tonic::{Code, Status, Streaming};

use super::AuthChannel;
use crate::proto as pb;
use crate::proto::codec::WireCodec;
use crate::proto::rollouts_client::RolloutsClient;
use crate::server::MAX_MESSAGE_BYTES;

/// Batches sent ahead of their acks (the server's stream takes as many into its pipeline,
/// `STREAM_PIPELINE` in `server/rollouts_grpc.rs`).
pub const WINDOW: usize = 8;
const BACKOFF_START: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(5);
/// Reconnect attempts before giving up on a dead server.
const MAX_RECONNECTS: u32 = 40;

/// Errors that end the worker: the server refused the data itself.
pub fn is_retryable(status: &Status) -> bool {
    matches!(
        status.code(),
        Code::Unavailable
            | Code::Unknown
            | Code::Cancelled
            | Code::DeadlineExceeded
            | Code::Aborted
            | Code::Internal
    )
}

/// A batch as `unacked` keeps it and the stream sends it: one copy, shared. It encodes as the
/// `StepBatch` it holds (the server reads a `StepBatch`); it is never decoded.
#[derive(Debug, Clone, Default)]
struct Shared(Arc<pb::StepBatch>);

impl prost::Message for Shared {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        self.0.encode_raw(buf)
    }

    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        Arc::make_mut(&mut self.0).merge_field(tag, wire_type, buf, ctx)
    }

    fn encoded_len(&self) -> usize {
        self.0.encoded_len()
    }

    fn clear(&mut self) {
        Arc::make_mut(&mut self.0).clear()
    }
}

/// The generated client's `StreamSteps`.
const STREAM_STEPS: &str = "/apprentice.v1.Rollouts/StreamSteps";

pub struct Uplink {
    client: RolloutsClient<AuthChannel>,
    /// `StreamSteps` with [`Shared`] batches.
    streaming: tonic::client::Grpc<AuthChannel>,
    run_id: String,
    pub session_id: String,
    next_sequence: u64,
    unacked: VecDeque<Shared>,
    stream: Option<(mpsc::Sender<Shared>, Streaming<pb::BatchAck>)>,
    /// Batches resent after reconnects (for reports and tests).
    pub resent: u64,
    pub reconnects: u64,
}

impl Uplink {
    /// The uplink of session `session_id` of `run_id`, over `channel`.
    pub fn new(channel: AuthChannel, run_id: String, session_id: String) -> Self {
        let client = RolloutsClient::new(channel.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let streaming = tonic::client::Grpc::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        Uplink {
            client,
            streaming,
            run_id,
            session_id,
            next_sequence: 1,
            unacked: VecDeque::new(),
            stream: None,
            resent: 0,
            reconnects: 0,
        }
    }

    /// Queues a batch, sends it, and returns the acks that arrived while keeping at most
    /// `WINDOW` batches in flight.
    pub async fn send(&mut self, steps: Vec<pb::Step>) -> Result<Vec<pb::BatchAck>, Status> {
        let batch = Shared(Arc::new(pb::StepBatch {
            session_id: self.session_id.clone(),
            sequence: self.next_sequence,
            steps,
        }));
        self.next_sequence += 1;
        self.unacked.push_back(batch.clone());
        let mut acks = Vec::new();
        if self.transmit(batch).await.is_err() {
            self.reconnect().await?;
        }
        while self.unacked.len() > WINDOW {
            acks.extend(self.next_ack().await?);
        }
        // Acks that have already arrived are taken now, so the worker hears promptly that a
        // new version is out or that the iteration's quota is met.
        while !self.unacked.is_empty() {
            let ready = match &mut self.stream {
                Some((_, inbound)) => inbound.message().now_or_never(),
                None => None,
            };
            match ready {
                Some(Ok(Some(ack))) => {
                    self.settle(&ack);
                    acks.push(ack);
                }
                Some(Ok(None)) => self.reconnect().await?,
                Some(Err(status)) if is_retryable(&status) => self.reconnect().await?,
                Some(Err(status)) => return Err(status),
                None => break,
            }
        }
        Ok(acks)
    }

    /// Forgets every batch up to the acknowledged one: they are committed.
    fn settle(&mut self, ack: &pb::BatchAck) {
        while self
            .unacked
            .front()
            .is_some_and(|b| b.0.sequence <= ack.sequence)
        {
            self.unacked.pop_front();
        }
    }

    /// The steps of the batches still unacknowledged that `counts` picks: those the server
    /// has not (as far as this uplink knows) committed yet.
    pub fn unacked_steps(&self, counts: impl Fn(&pb::Step) -> bool) -> u64 {
        self.unacked
            .iter()
            .flat_map(|b| &b.0.steps)
            .filter(|s| counts(s))
            .count() as u64
    }

    /// Waits until every sent batch is acknowledged.
    pub async fn flush(&mut self) -> Result<Vec<pb::BatchAck>, Status> {
        let mut acks = Vec::new();
        while !self.unacked.is_empty() {
            acks.extend(self.next_ack().await?);
        }
        Ok(acks)
    }

    async fn transmit(&mut self, batch: Shared) -> Result<(), ()> {
        let Some((tx, _)) = &self.stream else {
            return Err(());
        };
        tx.send(batch).await.map_err(|_| ())
    }

    /// Waits for the next ack; `None` when the stream broke instead and the uplink
    /// reconnected. The resume may have settled every batch in flight (the server committed
    /// them, and their acks went down with the old stream), and then no ack is coming at all:
    /// the caller looks again at what is unacked rather than wait on the new stream.
    async fn next_ack(&mut self) -> Result<Option<pb::BatchAck>, Status> {
        let received = match &mut self.stream {
            Some((_, acks)) => acks.message().await,
            None => Err(Status::unavailable("not connected")),
        };
        match received {
            Ok(Some(ack)) => {
                self.settle(&ack);
                return Ok(Some(ack));
            }
            Ok(None) => {
                tracing::warn!(session = %self.session_id, "step stream closed by the server; reconnecting");
            }
            Err(status) if is_retryable(&status) => {
                tracing::warn!(session = %self.session_id, %status, "step stream broke; reconnecting");
            }
            Err(status) => return Err(status),
        }
        self.reconnect().await?;
        Ok(None)
    }

    /// Opens the stream for the first time. A server that is gone by now (killed after it
    /// opened the session) is failed over like a broken stream: the session is in the
    /// database, and the next server resumes it.
    pub async fn connect(&mut self) -> Result<(), Status> {
        match self.open_stream().await {
            Err(status) if is_retryable(&status) => {
                tracing::warn!(session = %self.session_id, %status, "the step stream did not open; reconnecting");
                self.reconnect().await
            }
            opened => opened,
        }
    }

    /// A new `StreamSteps` stream, with nothing sent on it yet.
    async fn open_stream(&mut self) -> Result<(), Status> {
        let (tx, rx) = mpsc::channel(WINDOW * 2);
        self.streaming
            .ready()
            .await
            .map_err(|e| Status::unavailable(format!("the channel is not ready: {e}")))?;
        let codec: WireCodec<Shared, pb::BatchAck> = WireCodec::default();
        let response = self
            .streaming
            .streaming(
                tonic::Request::new(ReceiverStream::new(rx)),
                PathAndQuery::from_static(STREAM_STEPS),
                codec,
            )
            .await?;
        self.stream = Some((tx, response.into_inner()));
        Ok(())
    }

    /// Backs off, resumes the session, and resends every batch the server has not committed.
    async fn reconnect(&mut self) -> Result<(), Status> {
        self.stream = None;
        let mut delay = BACKOFF_START;
        let mut last_error = Status::unavailable("no reconnect attempted");
        for _ in 0..MAX_RECONNECTS {
            tokio::time::sleep(delay).await;
            delay = (delay * 2).min(BACKOFF_MAX);
            match self.resume().await {
                Ok(()) => {
                    self.reconnects += 1;
                    return Ok(());
                }
                Err(status) if is_retryable(&status) => last_error = status,
                Err(status) => return Err(status),
            }
        }
        Err(last_error)
    }

    async fn resume(&mut self) -> Result<(), Status> {
        let opened = self
            .client
            .open_session(pb::OpenSessionRequest {
                run_id: self.run_id.clone(),
                worker: String::new(),
                session_id: self.session_id.clone(),
            })
            .await?
            .into_inner();
        while self
            .unacked
            .front()
            .is_some_and(|b| b.0.sequence <= opened.last_sequence)
        {
            self.unacked.pop_front();
        }
        self.open_stream().await?;
        for batch in self.unacked.clone() {
            self.resent += 1;
            if self.transmit(batch).await.is_err() {
                return Err(Status::unavailable("the new stream closed while resending"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stream_is_the_services_stream_steps() {
        let service = crate::proto::rollouts_server::SERVICE_NAME;
        assert_eq!(STREAM_STEPS, format!("/{service}/StreamSteps"));
    }

    #[test]
    fn a_shared_batch_encodes_as_the_batch_it_holds() {
        let batch = pb::StepBatch {
            session_id: "s".into(),
            sequence: 7,
            steps: vec![pb::Step {
                t: 3,
                observation: vec![0.5, -1.0],
                ..Default::default()
            }],
        };
        let shared = Shared(Arc::new(batch.clone()));
        assert_eq!(
            prost::Message::encode_to_vec(&shared),
            prost::Message::encode_to_vec(&batch)
        );
    }
}
