//! The batches a group commit takes, on either backend: a session's batch as the service
//! hands it ([`NewBatch`]), encoded for its group ([`EncodedBatch`]), and what committing it
//! did ([`AppendOutcome`]).

use std::borrow::Cow;

use crate::domain::step::BatchDigest;
use crate::domain::{IterationStats, Step};
use crate::store::codec;

/// A session's batch, as the service hands it to the store.
#[derive(Debug)]
pub struct NewBatch {
    pub run_key: i64,
    pub session_key: i64,
    pub sequence: u64,
    pub digest: BatchDigest,
    pub steps: Vec<Step>,
    /// The learner's uncertainty about step i of the batch, where known (may be shorter).
    pub uncertainty: Vec<Option<f64>>,
    /// At most this many labeled steps per iteration: labels past it are taken off.
    pub label_budget: Option<u32>,
    pub now_ms: i64,
}

/// What committing a batch did.
#[derive(Debug, Clone, PartialEq)]
pub enum AppendOutcome {
    /// Stored: the batch's `steps` as stored (labels beyond a budget taken off), which
    /// added `by_iteration` to the per-iteration counters.
    Committed {
        steps: Vec<Step>,
        by_iteration: Vec<IterationStats>,
        /// The id of the batch's last row; its rows have the ids up to it, in order (0 when
        /// the batch had none).
        last_step_id: i64,
    },
    /// The session had committed this sequence before, with the same steps as far as its
    /// digest tells; nothing was written.
    Duplicate,
}

/// A batch ready for its group: the rows of its pixel observations (`observation_bytes`)
/// encoded on the caller's task (e.g. a session's stream) before the batch waits. Every other
/// byte column (f32 observations, actions, simulator states) is bound straight from the
/// step's own values ([`codec::f32_bytes`]), so a batch of f32 steps needs no encoding at all.
pub struct EncodedBatch {
    pub(super) batch: NewBatch,
    /// Step i's u8 observation row, where it has one; empty when no step has.
    pub(super) pixel_rows: Vec<Option<Vec<u8>>>,
}

impl EncodedBatch {
    pub fn new(batch: NewBatch) -> Self {
        let pixel_rows = if batch.steps.iter().any(|s| s.observation_bytes) {
            let row = |s: &Step| {
                s.observation_bytes
                    .then(|| codec::encode_observation(&s.observation, true))
            };
            batch.steps.iter().map(row).collect()
        } else {
            Vec::new()
        };
        EncodedBatch { batch, pixel_rows }
    }

    /// The steps it holds.
    pub fn len(&self) -> usize {
        self.batch.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.batch.steps.is_empty()
    }

    /// Step `k`'s observation column: its u8 row, or its f32 values as bytes.
    pub(super) fn observation(&self, k: usize) -> Cow<'_, [u8]> {
        match self.pixel_rows.get(k).and_then(Option::as_deref) {
            Some(row) => Cow::Borrowed(row),
            None => codec::f32_bytes(&self.batch.steps[k].observation),
        }
    }
}
