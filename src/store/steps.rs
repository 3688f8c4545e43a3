//! Steps: the fits' reads of labeled steps (the batch commit that writes them is in
//! [`super::commit`]).

use super::backend::Columns;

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

    /// The observation's bytes when it was sent as bytes (pixels), each to be read as b/255.
    pub fn observation_bytes(&self) -> Option<&[u8]> {
        codec::observation_bytes(&self.observation)
    }

    /// The expert label alone, read as `space` says.
    pub fn decode_label(&self, space: &ActionSpace) -> anyhow::Result<crate::domain::Action> {
        codec::decode_action(&self.expert_label, space)
            .ok_or_else(|| anyhow::anyhow!("step {} has a malformed expert label", self.id))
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
        let rows = read!(self, bulk, |db| {
            let rows = match scope {
                Scope::All => {
                    sqlx::query(
                        "SELECT id, observation, expert_label FROM steps
                         WHERE run_key = $1 AND id > $2 AND expert_label IS NOT NULL ORDER BY id LIMIT $3",
                    )
                    .bind(run_key)
                    .bind(after_id)
                    .bind(i64::from(limit))
                    .fetch_all(db)
                    .await?
                }
                Scope::Iteration(iteration) => {
                    sqlx::query(
                        "SELECT id, observation, expert_label FROM steps
                         WHERE run_key = $1 AND id > $2 AND iteration = $3 AND expert_label IS NOT NULL
                         ORDER BY id LIMIT $4",
                    )
                    .bind(run_key)
                    .bind(after_id)
                    .bind(i64::from(iteration))
                    .bind(i64::from(limit))
                    .fetch_all(db)
                    .await?
                }
            };
            rows.iter()
                .map(|row| {
                    Ok(LabeledRow {
                        id: row.column("id")?,
                        observation: row.column("observation")?,
                        expert_label: row.column("expert_label")?,
                    })
                })
                .collect::<Result<Vec<_>, StoreError>>()?
        });
        self.count_rows_read(rows.len());
        Ok(rows)
    }

    /// The first step id of a run whose place in D is not settled yet: the first row of the
    /// earliest episode under way under an episode quota (the commit may still set it aside),
    /// else one past the newest step. Rows below it stay where they are.
    pub async fn settled_before(&self, run_key: i64) -> Result<i64, StoreError> {
        Ok(read!(self, |db| {
            sqlx::query_scalar(
                "SELECT COALESCE((SELECT MIN(first_step_id) FROM open_episodes WHERE run_key = $1),
                                 (SELECT MAX(id) FROM steps WHERE run_key = $1) + 1, 1)",
            )
            .bind(run_key)
            .fetch_one(db)
            .await?
        }))
    }

    /// Labeled steps of a run with id in `(after_id, before_id)`, in id order, at most
    /// `limit`.
    pub async fn labeled_steps_between(
        &self,
        run_key: i64,
        after_id: i64,
        before_id: i64,
        limit: u32,
    ) -> Result<Vec<LabeledRow>, StoreError> {
        let rows = read!(self, bulk, |db| {
            sqlx::query(
                "SELECT id, observation, expert_label FROM steps
                 WHERE run_key = $1 AND id > $2 AND id < $3 AND expert_label IS NOT NULL
                 ORDER BY id LIMIT $4",
            )
            .bind(run_key)
            .bind(after_id)
            .bind(before_id)
            .bind(i64::from(limit))
            .fetch_all(db)
            .await?
            .iter()
            .map(|row| {
                Ok(LabeledRow {
                    id: row.column("id")?,
                    observation: row.column("observation")?,
                    expert_label: row.column("expert_label")?,
                })
            })
            .collect::<Result<Vec<_>, StoreError>>()?
        });
        self.count_rows_read(rows.len());
        Ok(rows)
    }

    /// Counts the labeled steps of a run in `scope`: the N of a fit, known before it reads.
    pub async fn count_labeled(&self, run_key: i64, scope: Scope) -> Result<u64, StoreError> {
        let n: i64 = read!(self, |db| match scope {
            Scope::All => {
                sqlx::query_scalar(
                    "SELECT COUNT(*) FROM steps WHERE run_key = $1 AND expert_label IS NOT NULL",
                )
                .bind(run_key)
                .fetch_one(db)
                .await?
            }
            Scope::Iteration(iteration) => {
                sqlx::query_scalar(
                    "SELECT COUNT(*) FROM steps
                 WHERE run_key = $1 AND iteration = $2 AND expert_label IS NOT NULL",
                )
                .bind(run_key)
                .bind(i64::from(iteration))
                .fetch_one(db)
                .await?
            }
        });
        Ok(n as u64)
    }

    /// Counts a run's stored steps (for tests and reports; the hot path keeps counters).
    pub async fn count_steps(&self, run_key: i64) -> Result<u64, StoreError> {
        let n: i64 = read!(self, |db| {
            sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE run_key = $1")
                .bind(run_key)
                .fetch_one(db)
                .await?
        });
        Ok(n as u64)
    }
}
