//! The aggregated dataset D as the fits read it: "train π̂ᵢ₊₁ on D" page by page, never the
//! whole of it at once. Ingest writes D (`steps`, `iteration_stats`) and the labeling queue
//! its late labels (`labels`); this component owns no table and only reads them, in the
//! orders the learners need: labeled steps of a scope in id order, the labels that arrived
//! since a learner's state (one snapshot), and the states an iteration's policy visited.

use crate::export::lerobot::ExportStep;
use crate::store::{Store, StoreError};

use super::run::RunHandle;

pub use crate::store::datasets::StateRow;
pub use crate::store::export::EpisodeSpan;
pub use crate::store::new_labels::NewLabelsSnapshot;
pub use crate::store::queue::LateLabel;
pub use crate::store::{LabeledRow, Scope};

pub struct Aggregate {
    store: Store,
}

impl Aggregate {
    pub(super) fn new(store: Store) -> Self {
        Aggregate { store }
    }

    /// Labeled steps of `run` in `scope` with id above `after_id`, in id order, at most
    /// `limit`.
    pub async fn labeled_steps_after(
        &self,
        run: &RunHandle,
        scope: Scope,
        after_id: i64,
        limit: u32,
    ) -> Result<Vec<LabeledRow>, StoreError> {
        self.store
            .labeled_steps_after(run.key, scope, after_id, limit)
            .await
    }

    /// The first step id whose place in D may still change: under an episode quota, the
    /// first row of the earliest episode under way (it may yet be set aside).
    pub async fn settled_before(&self, run: &RunHandle) -> Result<i64, StoreError> {
        self.store.settled_before(run.key).await
    }

    /// Labeled steps of `run` with id in `(after_id, before_id)`, in id order, at most
    /// `limit`.
    pub async fn labeled_steps_between(
        &self,
        run: &RunHandle,
        after_id: i64,
        before_id: i64,
        limit: u32,
    ) -> Result<Vec<LabeledRow>, StoreError> {
        self.store
            .labeled_steps_between(run.key, after_id, before_id, limit)
            .await
    }

    /// How many labeled steps `scope` of D holds.
    pub async fn count_labeled(&self, run: &RunHandle, scope: Scope) -> Result<u64, StoreError> {
        self.store.count_labeled(run.key, scope).await
    }

    /// Rows of D and of uploaded datasets that fits have read back since the server started:
    /// what shows that a fit streamed its data, or read none of it again.
    pub fn rows_read(&self) -> u64 {
        self.store.dataset_rows_read()
    }

    /// How many steps `run` has stored, labeled or not.
    pub async fn count_steps(&self, run: &RunHandle) -> Result<u64, StoreError> {
        self.store.count_steps(run.key).await
    }

    /// Labeled steps above `after_step` and labels above `after_label` given to steps at or
    /// below it, in one snapshot, so that each label is folded in exactly once.
    pub async fn new_labels(
        &self,
        run: &RunHandle,
        after_step: i64,
        after_label: i64,
    ) -> Result<NewLabelsSnapshot, StoreError> {
        self.store
            .new_labels(run.key, after_step, after_label)
            .await
    }

    /// The states iteration `iteration`'s policy visited (every step it collected, labeled
    /// or not) with id above `after`, at most `limit`.
    pub async fn visits_after(
        &self,
        run: &RunHandle,
        iteration: u32,
        after: i64,
        limit: u32,
    ) -> Result<Vec<StateRow>, StoreError> {
        self.store
            .iteration_states_after(run.key, iteration, after, limit)
            .await
    }

    /// The episodes of `run`'s D (surplus steps left out), in the order they began: what an
    /// export reads them by, one episode whole after the other.
    pub async fn episode_spans(&self, run: &RunHandle) -> Result<Vec<EpisodeSpan>, StoreError> {
        self.store.episode_spans(run.key).await
    }

    /// The steps of episode `span` of `run` with id above `after_id`, in id order, at most
    /// `limit`, as an export writes them.
    pub async fn episode_steps(
        &self,
        run: &RunHandle,
        span: &EpisodeSpan,
        after_id: i64,
        limit: u32,
    ) -> Result<Vec<(i64, ExportStep)>, StoreError> {
        self.store
            .episode_steps(run.key, span, &run.spec.action_space, after_id, limit)
            .await
    }
}
