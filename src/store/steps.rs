//! Steps: the fits' reads of labeled steps (the batch commit that writes them is in
//! [`super::commit`]).

use sqlx::Row;

use super::{codec, Store, StoreError};
use crate::domain::ActionSpace;
use crate::learn::linear::Sample;

/// Which labeled steps a fit reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// All of the aggregated dataset D.
    All,
    /// The steps collected under one iteration's policy (SMILe, Forward Training, DART's
    /// noise estimate).
    Iteration(u32),
}

/// A labeled step as the trainer reads it.
#[derive(Debug, Clone)]
pub struct LabeledRow {
    pub id: i64,
    pub observation: Vec<u8>,
    pub expert_label: Vec<u8>,
}

impl LabeledRow {
    /// The step as a learner's sample, read as the run's observation dimension and action
    /// space say.
    pub fn decode(&self, input_dim: usize, space: &ActionSpace) -> anyhow::Result<Sample> {
        codec::decode_sample(
            self.id,
            &self.observation,
            &self.expert_label,
            input_dim,
            space,
        )
    }
}

impl Store {
    /// Labeled steps of a run in `scope` with id above `after_id`, in id order, at most
    /// `limit`.
    pub async fn labeled_steps_after(
        &self,
        run_key: i64,
        scope: Scope,
        after_id: i64,
        limit: u32,
    ) -> Result<Vec<LabeledRow>, StoreError> {
        let rows = match scope {
            Scope::All => {
                sqlx::query(
                    "SELECT id, observation, expert_label FROM steps
                     WHERE run_key = ? AND id > ? AND expert_label IS NOT NULL ORDER BY id LIMIT ?",
                )
                .bind(run_key)
                .bind(after_id)
                .bind(limit)
                .fetch_all(&self.reader)
                .await?
            }
            Scope::Iteration(iteration) => {
                sqlx::query(
                    "SELECT id, observation, expert_label FROM steps
                     WHERE run_key = ? AND id > ? AND iteration = ? AND expert_label IS NOT NULL
                     ORDER BY id LIMIT ?",
                )
                .bind(run_key)
                .bind(after_id)
                .bind(iteration)
                .bind(limit)
                .fetch_all(&self.reader)
                .await?
            }
        };
        self.count_rows_read(rows.len());
        rows.into_iter()
            .map(|row| {
                Ok(LabeledRow {
                    id: row.try_get("id")?,
                    observation: row.try_get("observation")?,
                    expert_label: row.try_get("expert_label")?,
                })
            })
            .collect()
    }

    /// Counts the labeled steps of a run in `scope`: the N of a fit, known before it reads.
    pub async fn count_labeled(&self, run_key: i64, scope: Scope) -> Result<u64, StoreError> {
        let n: i64 = match scope {
            Scope::All => {
                sqlx::query_scalar(
                    "SELECT COUNT(*) FROM steps WHERE run_key = ? AND expert_label IS NOT NULL",
                )
                .bind(run_key)
                .fetch_one(&self.reader)
                .await?
            }
            Scope::Iteration(iteration) => {
                sqlx::query_scalar(
                    "SELECT COUNT(*) FROM steps
                 WHERE run_key = ? AND iteration = ? AND expert_label IS NOT NULL",
                )
                .bind(run_key)
                .bind(iteration)
                .fetch_one(&self.reader)
                .await?
            }
        };
        Ok(n as u64)
    }

    /// Counts a run's stored steps (for tests and reports; the hot path keeps counters).
    pub async fn count_steps(&self, run_key: i64) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE run_key = ?")
            .bind(run_key)
            .fetch_one(&self.reader)
            .await?;
        Ok(n as u64)
    }
}
