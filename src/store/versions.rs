//! Policy versions and the learner's fit state: the versions' facts and weights, the state a
//! fit resumes from, and publishing a fitted version together with the run's move to the next
//! iteration.

use sqlx::Row;

use super::{Store, StoreError};
use crate::domain::{Evaluation, RunStatus};
use crate::learn::model::Policy;

/// A version's facts without its weights.
#[derive(Debug, Clone)]
pub struct PolicyMeta {
    pub version: u32,
    pub created_at_ms: i64,
    pub trained_after_iteration: u32,
    pub beta: f32,
    pub dataset_size: u64,
    pub fit_seconds: f64,
    pub evaluation: Option<Evaluation>,
}

/// The learner's saved state: its bytes and the step and label ids folded into it.
#[derive(Debug, Clone)]
pub struct FitState {
    pub through_step: i64,
    pub through_label: i64,
    pub state: Vec<u8>,
}

/// A new version with everything that is written with it.
pub struct NewVersion<'a> {
    pub run_key: i64,
    pub version: u32,
    pub created_at_ms: i64,
    pub trained_after_iteration: u32,
    pub beta: f32,
    pub dataset_size: u64,
    pub fit_seconds: f64,
    pub policy: &'a Policy,
    pub evaluation: Option<Evaluation>,
    /// The learner's running state and the cursors folded into it.
    pub fit_state: Option<FitState>,
    pub next_iteration: u32,
    pub status: RunStatus,
    pub best_version: u32,
}

impl Store {
    /// The versions of a run without their weights, oldest first.
    pub async fn policy_metas(&self, run_key: i64) -> Result<Vec<PolicyMeta>, StoreError> {
        let rows = sqlx::query(
            "SELECT version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, evaluation
             FROM policies WHERE run_key = ? ORDER BY version",
        )
        .bind(run_key)
        .fetch_all(&self.reader)
        .await?;
        rows.into_iter().map(|row| policy_meta(&row)).collect()
    }

    /// One version with its weights.
    pub async fn policy(
        &self,
        run_key: i64,
        version: u32,
    ) -> Result<Option<(PolicyMeta, Policy)>, StoreError> {
        let row = sqlx::query(
            "SELECT version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, evaluation, policy
             FROM policies WHERE run_key = ? AND version = ?",
        )
        .bind(run_key)
        .bind(version)
        .fetch_optional(&self.reader)
        .await?;
        let Some(row) = row else { return Ok(None) };
        let meta = policy_meta(&row)?;
        let json: String = row.try_get("policy")?;
        let policy = serde_json::from_str(&json)
            .map_err(|e| StoreError::Corrupt(format!("policy version {version}: {e}")))?;
        Ok(Some((meta, policy)))
    }

    /// The learner state saved with the newest version: the last step id folded in, and the
    /// state's bytes.
    pub async fn fit_state(&self, run_key: i64) -> Result<Option<FitState>, StoreError> {
        let row = sqlx::query(
            "SELECT through_step_id, through_label_id, state FROM fit_state WHERE run_key = ?",
        )
        .bind(run_key)
        .fetch_optional(&self.reader)
        .await?;
        row.map(|row| {
            Ok(FitState {
                through_step: row.try_get("through_step_id")?,
                through_label: row.try_get("through_label_id")?,
                state: row.try_get("state")?,
            })
        })
        .transpose()
    }

    /// Publishes a fitted version: the policy, the learner state, and the run's move to the
    /// next iteration, in one transaction.
    pub async fn publish_version(&self, new: NewVersion<'_>) -> Result<(), StoreError> {
        let policy_json =
            serde_json::to_string(new.policy).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let evaluation_json = new
            .evaluation
            .map(|e| serde_json::to_string(&e))
            .transpose()
            .map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let mut tx = self.writer.begin().await?;
        sqlx::query(
            "INSERT INTO policies (run_key, version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, policy, evaluation)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(new.run_key)
        .bind(new.version)
        .bind(new.created_at_ms)
        .bind(new.trained_after_iteration)
        .bind(new.beta)
        .bind(new.dataset_size as i64)
        .bind(new.fit_seconds)
        .bind(policy_json)
        .bind(evaluation_json)
        .execute(&mut *tx)
        .await?;
        if let Some(fit) = &new.fit_state {
            sqlx::query(
                "INSERT INTO fit_state (run_key, through_step_id, through_label_id, state) VALUES (?, ?, ?, ?)
                 ON CONFLICT (run_key) DO UPDATE SET through_step_id = excluded.through_step_id,
                   through_label_id = excluded.through_label_id, state = excluded.state",
            )
            .bind(new.run_key)
            .bind(fit.through_step)
            .bind(fit.through_label)
            .bind(&fit.state)
            .execute(&mut *tx)
            .await?;
        }
        sqlx::query(
            "UPDATE runs SET iteration = ?, policy_version = ?, status = ?, best_version = ? WHERE key = ?",
        )
        .bind(new.next_iteration)
        .bind(new.version)
        .bind(new.status.as_str())
        .bind(new.best_version)
        .bind(new.run_key)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }
}

fn policy_meta(row: &sqlx::sqlite::SqliteRow) -> Result<PolicyMeta, StoreError> {
    let evaluation: Option<String> = row.try_get("evaluation")?;
    Ok(PolicyMeta {
        version: row.try_get("version")?,
        created_at_ms: row.try_get("created_at_ms")?,
        trained_after_iteration: row.try_get("trained_after_iteration")?,
        beta: row.try_get("beta")?,
        dataset_size: row.try_get::<i64, _>("dataset_size")? as u64,
        fit_seconds: row.try_get("fit_seconds")?,
        evaluation: evaluation
            .map(|json| serde_json::from_str(&json))
            .transpose()
            .map_err(|e| StoreError::Corrupt(format!("evaluation: {e}")))?,
    })
}
