//! Runs: creating one with its first policy, loading them all at start, and the
//! per-iteration counters that the batch commit (`steps.rs`) and label submissions
//! (`queue.rs`) keep.

use super::backend::Columns;
use super::versions::{VersionRow, VersionWrites};
use super::{Store, StoreError};
use crate::domain::{IterationStats, PolicyMeta, RunSpec, RunStatus};
use crate::learn::model::Policy;

/// A run's row.
#[derive(Debug, Clone)]
pub struct RunRow {
    pub key: i64,
    pub id: String,
    pub spec: RunSpec,
    pub created_at_ms: i64,
    pub iteration: u32,
    pub policy_version: u32,
    pub status: RunStatus,
    pub best_version: u32,
    /// Why the run failed, if it did.
    pub failed_reason: Option<String>,
}

/// What changes of a run as it goes, read often by replicas that share a database.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunHead {
    pub key: i64,
    pub iteration: u32,
    pub policy_version: u32,
    pub status: RunStatus,
    pub best_version: u32,
    /// Steps and labels the run's counters hold: it moves whenever a batch or a label is
    /// committed, on any replica.
    pub counted: u64,
    /// The newest version of the learned reward (0: none stored).
    pub reward_version: u32,
}

impl Store {
    /// Inserts a run with its initial policy (version 1, π̂₁) in one transaction.
    #[tracing::instrument(skip(self, spec, initial_policy))]
    pub async fn create_run(
        &self,
        id: &str,
        spec: &RunSpec,
        created_at_ms: i64,
        initial_policy: &Policy,
    ) -> Result<RunRow, StoreError> {
        let spec_json =
            serde_json::to_string(spec).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        transaction!(self, |tx| {
            let key: i64 = sqlx::query_scalar(
            "INSERT INTO runs (id, name, spec, created_at_ms) VALUES ($1, $2, $3, $4) RETURNING key",
        )
        .bind(id)
        .bind(&spec.name)
        .bind(spec_json)
        .bind(created_at_ms)
        .fetch_one(&mut *tx)
        .await?;
            tx.insert_version(VersionRow {
                run_key: key,
                meta: &PolicyMeta::initial(spec.beta(1), created_at_ms),
                policy: initial_policy,
            })
            .await?;
            tx.commit().await?;
            Ok(RunRow {
                key,
                id: id.to_string(),
                spec: spec.clone(),
                created_at_ms,
                iteration: 1,
                policy_version: 1,
                status: RunStatus::Collecting,
                best_version: 0,
                failed_reason: None,
            })
        })
    }

    /// Marks a run failed with its reason; it keeps its iteration, versions and data.
    #[tracing::instrument(skip(self, reason))]
    pub async fn fail_run(&self, run_key: i64, reason: &str) -> Result<(), StoreError> {
        writing!(self, |conn| {
            sqlx::query("UPDATE runs SET status = $1, failed_reason = $2 WHERE key = $3")
                .bind(RunStatus::Failed.as_str())
                .bind(reason)
                .bind(run_key)
                .execute(&mut *conn)
                .await?;
        });
        Ok(())
    }

    /// Every run, oldest first.
    pub async fn load_runs(&self) -> Result<Vec<RunRow>, StoreError> {
        read!(self, |db| {
            let rows = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs ORDER BY key"))
                .fetch_all(db)
                .await?;
            rows.iter().map(run_row).collect()
        })
    }

    /// One run, by key.
    pub async fn load_run(&self, run_key: i64) -> Result<Option<RunRow>, StoreError> {
        read!(self, |db| {
            let row = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE key = $1"))
                .bind(run_key)
                .fetch_optional(db)
                .await?;
            row.as_ref().map(run_row).transpose()
        })
    }

    /// One run, by id.
    pub async fn load_run_by_id(&self, id: &str) -> Result<Option<RunRow>, StoreError> {
        read!(self, |db| {
            let row = sqlx::query(&format!("SELECT {RUN_COLUMNS} FROM runs WHERE id = $1"))
                .bind(id)
                .fetch_optional(db)
                .await?;
            row.as_ref().map(run_row).transpose()
        })
    }

    /// What changes of every run, without its spec: how replicas sharing a database follow
    /// the runs others create and move on (`service::follow`).
    pub async fn run_heads(&self) -> Result<Vec<RunHead>, StoreError> {
        read!(self, |db| {
            let rows = sqlx::query(
                "SELECT r.key, r.iteration, r.policy_version, r.status, r.best_version,
                        CAST(COALESCE((SELECT SUM(s.steps + s.labeled_steps + s.surplus) FROM iteration_stats s WHERE s.run_key = r.key), 0) AS BIGINT) AS counted,
                        CAST(COALESCE((SELECT MAX(d.version) FROM discriminators d WHERE d.run_key = r.key), 0) AS BIGINT) AS reward_version
                 FROM runs r ORDER BY r.key",
            )
            .fetch_all(db)
            .await?;
            rows.iter()
                .map(|row| {
                    let status: String = row.column("status")?;
                    Ok(RunHead {
                        key: row.column("key")?,
                        iteration: row.small("iteration")?,
                        policy_version: row.small("policy_version")?,
                        status: RunStatus::parse(&status)
                            .ok_or_else(|| StoreError::Corrupt(format!("run status {status:?}")))?,
                        best_version: row.small("best_version")?,
                        counted: row.count("counted")?,
                        reward_version: row.small("reward_version")?,
                    })
                })
                .collect()
        })
    }

    /// Per-iteration counters of a run, by iteration.
    pub async fn iteration_stats(&self, run_key: i64) -> Result<Vec<IterationStats>, StoreError> {
        read!(self, |db| {
            let rows = sqlx::query(
                "SELECT iteration, steps, labeled_steps, episodes, aggregated, takeovers, surplus,
                        episodes_started, episodes_ended, closed
                 FROM iteration_stats WHERE run_key = $1 ORDER BY iteration",
            )
            .bind(run_key)
            .fetch_all(db)
            .await?;
            rows.iter()
                .map(|row| {
                    Ok(IterationStats {
                        iteration: row.small("iteration")?,
                        steps: row.count("steps")?,
                        labeled_steps: row.count("labeled_steps")?,
                        episodes: row.count("episodes")?,
                        aggregated: row.count("aggregated")?,
                        takeovers: row.count("takeovers")?,
                        surplus: row.count("surplus")?,
                        episodes_started: row.count("episodes_started")?,
                        episodes_ended: row.count("episodes_ended")?,
                        closed: row.column("closed")?,
                    })
                })
                .collect()
        })
    }
}

/// The columns [`run_row`] reads.
const RUN_COLUMNS: &str =
    "key, id, spec, created_at_ms, iteration, policy_version, status, best_version, failed_reason";

fn run_row(row: &impl Columns) -> Result<RunRow, StoreError> {
    let spec_json: String = row.column("spec")?;
    let status: String = row.column("status")?;
    Ok(RunRow {
        key: row.column("key")?,
        id: row.column("id")?,
        spec: serde_json::from_str(&spec_json)
            .map_err(|e| StoreError::Corrupt(format!("run spec: {e}")))?,
        created_at_ms: row.column("created_at_ms")?,
        iteration: row.small("iteration")?,
        policy_version: row.small("policy_version")?,
        status: RunStatus::parse(&status)
            .ok_or_else(|| StoreError::Corrupt(format!("run status {status:?}")))?,
        best_version: row.small("best_version")?,
        failed_reason: row.column("failed_reason")?,
    })
}
