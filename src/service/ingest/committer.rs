//! The group committer: one task takes the step batch that waits first and every batch that
//! queued behind it while the previous group was committing, up to [`GROUP_ROWS`] rows, and
//! has the store commit them in one transaction ([`Store::commit_batches`]). Under load the
//! groups grow by themselves; a lone batch commits at once, with no wait added.

use std::sync::Arc;

use futures_util::FutureExt;
use tokio::sync::{mpsc, oneshot};

use crate::store::{AppendOutcome, EncodedBatch, NewBatch, Store, StoreError};

/// A group takes batches until it holds this many rows (a batch is never split).
const GROUP_ROWS: usize = 8192;

/// Batches waiting for the committer; a sender waits while the queue is full.
const QUEUE_DEPTH: usize = 1024;

struct Pending {
    batch: EncodedBatch,
    answer: oneshot::Sender<Result<AppendOutcome, StoreError>>,
}

/// Where ingest's batches queue for the group commit.
pub(super) struct GroupCommitter {
    queue: mpsc::Sender<Pending>,
}

impl GroupCommitter {
    /// Starts the committer task, committing through `store`. It ends once the committer is
    /// dropped and the batches queued before are answered.
    pub(super) fn start(store: Store) -> Self {
        let (queue, waiting) = mpsc::channel(QUEUE_DEPTH);
        tokio::spawn(run(store, waiting));
        GroupCommitter { queue }
    }

    /// Encodes `batch` on the calling task and queues it for the next group; the answer
    /// comes from [`Committing::outcome`]. Batches one caller queues one after the other are
    /// committed in that order.
    pub(super) async fn queue(&self, batch: NewBatch) -> Result<Committing, StoreError> {
        let (answer, answered) = oneshot::channel();
        let batch = EncodedBatch::new(batch);
        self.queue
            .send(Pending { batch, answer })
            .await
            .map_err(|_| StoreError::Closed)?;
        Ok(Committing(answered))
    }
}

/// A batch waiting for its group's commit.
pub(super) struct Committing(oneshot::Receiver<Result<AppendOutcome, StoreError>>);

impl Committing {
    /// What committing the batch did, once its group committed.
    pub(super) async fn outcome(self) -> Result<AppendOutcome, StoreError> {
        // A committer that stopped before answering (a panic) may or may not have committed
        // the batch: the worker resends it, and a resend of a committed batch is acked as one.
        self.0.await.map_err(|_| StoreError::Closed)?
    }
}

/// The error a group's batches were all refused with when it was the database not answering.
fn database_away(outcomes: &[Result<AppendOutcome, StoreError>]) -> Option<Arc<StoreError>> {
    let mut away = None;
    for outcome in outcomes {
        match outcome {
            Err(StoreError::Shared(err)) if err.is_database_away() => away = Some(err.clone()),
            _ => return None,
        }
    }
    away
}

async fn run(store: Store, mut waiting: mpsc::Receiver<Pending>) {
    while let Some(first) = waiting.recv().await {
        let mut rows = first.batch.len();
        let mut group = vec![first];
        while rows < GROUP_ROWS {
            match waiting.try_recv() {
                Ok(next) => {
                    rows += next.batch.len();
                    group.push(next);
                }
                Err(_) => break,
            }
        }
        let (batches, answers): (Vec<_>, Vec<_>) =
            group.into_iter().map(|p| (p.batch, p.answer)).unzip();
        // A panic loses this group's answers (their senders are dropped: the callers get
        // `Closed` and resend), not the committer.
        let committed = std::panic::AssertUnwindSafe(store.commit_batches(batches))
            .catch_unwind()
            .await;
        match committed {
            Ok(outcomes) => {
                let away = database_away(&outcomes);
                for (answer, outcome) in answers.into_iter().zip(outcomes) {
                    let _ = answer.send(outcome);
                }
                // The batches that queued while this group waited for a database that did
                // not answer are answered the same at once, rather than each waiting its turn
                // for as long again: their workers resend them.
                if let Some(away) = away {
                    let mut answered = 0;
                    while let Ok(queued) = waiting.try_recv() {
                        let _ = queued.answer.send(Err(StoreError::Shared(away.clone())));
                        answered += 1;
                    }
                    if answered > 0 {
                        tracing::warn!(batches = answered, "the batches queued behind a group the database did not answer were answered UNAVAILABLE");
                    }
                }
            }
            Err(_) => {
                tracing::error!("a group commit panicked; its batches were answered with an error")
            }
        }
    }
}
