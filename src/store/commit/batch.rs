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
    /// At most this many labeled steps per iteration: steps labeled past it are surplus.
    pub label_budget: Option<u32>,
    /// Where the run's iterations are cut; `None`: never (the steps all join D).
    pub cut: Option<Cut>,
    pub now_ms: i64,
}

/// An iteration's quota as the group commit cuts it: the steps that still arrive for an
/// iteration that has what its quota asks are surplus (stored, marked, outside D, with no
/// label request).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Cut {
    /// Steps of D per iteration that count toward the quota (0: no step bound): exactly this
    /// many when the run has no episode bound.
    pub steps: u32,
    /// Whole episodes per iteration (0: no episode bound). An episode joins D whole or not at
    /// all: one still under way when the iteration closes, or one its session leaves
    /// unfinished, is set aside as surplus.
    pub episodes: u32,
    /// What counts toward `steps`: labeled steps (the workers label), or steps of D waiting
    /// for a label (labels come later, from people or an expert service).
    pub counts_labels: bool,
}

impl Cut {
    /// Whether `step`, if it joins D, counts toward the step bound.
    pub(super) fn counts(&self, step: &Step) -> bool {
        if self.counts_labels {
            step.expert_label.is_some()
        } else {
            step.aggregate
        }
    }
}

/// What committing a batch did.
#[derive(Debug, Clone, PartialEq)]
pub enum AppendOutcome {
    /// Stored: the batch's `steps` as stored (a surplus step without its label and outside
    /// D), which added `by_iteration` to the per-iteration counters and took `set_aside` off
    /// them (the labeled and aggregated steps of rows committed before that this batch set
    /// aside: an episode left unfinished, or under way elsewhere when it closed its
    /// iteration).
    Committed {
        steps: Vec<Step>,
        by_iteration: Vec<IterationStats>,
        set_aside: Vec<IterationStats>,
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
