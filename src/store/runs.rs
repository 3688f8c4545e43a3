//! Runs: creating one with its first policy, loading them all at start, and the
//! per-iteration counters that the batch commit (`steps.rs`) and label submissions
//! (`queue.rs`) keep.

use sqlx::Row;

use super::versions::{insert_version, VersionRow};
use super::{Store, StoreError};
use crate::domain::{RunSpec, RunStatus};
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

/// Steps, labels and episodes collected under one iteration's policy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IterationStats {
    pub iteration: u32,
    pub steps: u64,
    pub labeled_steps: u64,
    pub episodes: u64,
    /// Steps that belong in the aggregated dataset (labeled, or waiting for a label).
    pub aggregated: u64,
    /// Times control passed from the learner to the expert.
    pub takeovers: u64,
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
        let mut tx = self.writer.begin().await?;
        let key: i64 = sqlx::query_scalar(
            "INSERT INTO runs (id, name, spec, created_at_ms) VALUES (?, ?, ?, ?) RETURNING key",
        )
        .bind(id)
        .bind(&spec.name)
        .bind(spec_json)
        .bind(created_at_ms)
        .fetch_one(&mut *tx)
        .await?;
        insert_version(
            &mut tx,
            VersionRow {
                run_key: key,
                version: 1,
                created_at_ms,
                trained_after_iteration: 0,
                beta: spec.beta(1),
                dataset_size: 0,
                fit_seconds: 0.0,
                policy: initial_policy,
                evaluation: None,
            },
        )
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
    }

    /// Marks a run failed with its reason; it keeps its iteration, versions and data.
    #[tracing::instrument(skip(self, reason))]
    pub async fn fail_run(&self, run_key: i64, reason: &str) -> Result<(), StoreError> {
        sqlx::query("UPDATE runs SET status = ?, failed_reason = ? WHERE key = ?")
            .bind(RunStatus::Failed.as_str())
            .bind(reason)
            .bind(run_key)
            .execute(&mut *self.writer.acquire().await?)
            .await?;
        Ok(())
    }

    /// Every run, oldest first.
    pub async fn load_runs(&self) -> Result<Vec<RunRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT key, id, spec, created_at_ms, iteration, policy_version, status, best_version, failed_reason FROM runs ORDER BY key",
        )
        .fetch_all(&self.reader)
        .await?;
        rows.into_iter()
            .map(|row| {
                let spec_json: String = row.try_get("spec")?;
                let status: String = row.try_get("status")?;
                Ok(RunRow {
                    key: row.try_get("key")?,
                    id: row.try_get("id")?,
                    spec: serde_json::from_str(&spec_json)
                        .map_err(|e| StoreError::Corrupt(format!("run spec: {e}")))?,
                    created_at_ms: row.try_get("created_at_ms")?,
                    iteration: row.try_get("iteration")?,
                    policy_version: row.try_get("policy_version")?,
                    status: RunStatus::parse(&status)
                        .ok_or_else(|| StoreError::Corrupt(format!("run status {status:?}")))?,
                    best_version: row.try_get("best_version")?,
                    failed_reason: row.try_get("failed_reason")?,
                })
            })
            .collect()
    }

    /// Per-iteration counters of a run, by iteration.
    pub async fn iteration_stats(&self, run_key: i64) -> Result<Vec<IterationStats>, StoreError> {
        let rows = sqlx::query(
            "SELECT iteration, steps, labeled_steps, episodes, aggregated, takeovers FROM iteration_stats WHERE run_key = ? ORDER BY iteration",
        )
        .bind(run_key)
        .fetch_all(&self.reader)
        .await?;
        rows.into_iter()
            .map(|row| {
                Ok(IterationStats {
                    iteration: row.try_get("iteration")?,
                    steps: row.try_get::<i64, _>("steps")? as u64,
                    labeled_steps: row.try_get::<i64, _>("labeled_steps")? as u64,
                    episodes: row.try_get::<i64, _>("episodes")? as u64,
                    aggregated: row.try_get::<i64, _>("aggregated")? as u64,
                    takeovers: row.try_get::<i64, _>("takeovers")? as u64,
                })
            })
            .collect()
    }
}
