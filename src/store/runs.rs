//! Runs: creating one with its first policy, loading them all at start, the per-iteration
//! counters that the batch commit (`steps.rs`) and label submissions (`queue.rs`) keep, and a
//! run's lifecycle: failed, cancelled, archived, and deleted with every row keyed by it.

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
    /// Hidden from the lists of runs unless they are asked for.
    pub archived: bool,
    /// The newest time a worker was seen on one of the run's sessions (0: none).
    pub last_worker_seen_ms: i64,
}

/// What [`Store::cancel_run`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cancelled {
    /// The run was running and is cancelled now.
    Now,
    /// The run had finished already, with this status (cancelled included); nothing changed.
    Finished(RunStatus),
    /// No such run (another replica deleted it).
    Missing,
}

/// What [`Store::delete_run`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Deleted {
    /// The run and every row keyed by it are gone; it had this many steps.
    Removed { steps: u64 },
    /// The run is still running (this status) in the store; nothing was removed.
    Running(RunStatus),
    /// No such run.
    Missing,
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
    pub archived: bool,
    /// The newest time a worker was seen on one of the run's sessions (0: none).
    pub last_worker_seen_ms: i64,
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
                archived: false,
                last_worker_seen_ms: 0,
            })
        })
    }

    /// Marks a run failed with its reason; it keeps its iteration, versions and data.
    #[tracing::instrument(skip(self, reason))]
    /// A cancelled run stays cancelled.
    pub async fn fail_run(&self, run_key: i64, reason: &str) -> Result<(), StoreError> {
        writing!(self, |conn| {
            sqlx::query(
                "UPDATE runs SET status = $1, failed_reason = $2 WHERE key = $3 AND status <> $4",
            )
            .bind(RunStatus::Failed.as_str())
            .bind(reason)
            .bind(run_key)
            .bind(RunStatus::Cancelled.as_str())
            .execute(&mut *conn)
            .await?;
        });
        Ok(())
    }

    /// Cancels a run that is still running, in one statement, so that a version published at
    /// the same moment either completes the run first (and the run is not cancelled) or finds
    /// it cancelled and is refused (`publish_version`).
    #[tracing::instrument(skip(self))]
    pub async fn cancel_run(&self, run_key: i64) -> Result<Cancelled, StoreError> {
        writing!(self, result, |conn| {
            let cancelled = sqlx::query(
                "UPDATE runs SET status = $1 WHERE key = $2 AND status NOT IN ($3, $4, $1)",
            )
            .bind(RunStatus::Cancelled.as_str())
            .bind(run_key)
            .bind(RunStatus::Completed.as_str())
            .bind(RunStatus::Failed.as_str())
            .execute(&mut *conn)
            .await?
            .rows_affected();
            if cancelled == 1 {
                return Ok(Cancelled::Now);
            }
            let status: Option<String> =
                sqlx::query_scalar("SELECT status FROM runs WHERE key = $1")
                    .bind(run_key)
                    .fetch_optional(&mut *conn)
                    .await?;
            match status {
                None => Ok(Cancelled::Missing),
                Some(status) => RunStatus::parse(&status)
                    .map(Cancelled::Finished)
                    .ok_or_else(|| StoreError::Corrupt(format!("run status {status:?}"))),
            }
        })
    }

    /// Sets or clears a run's `archived` flag; false when there is no such run.
    pub async fn set_archived(&self, run_key: i64, archived: bool) -> Result<bool, StoreError> {
        let changed = writing!(self, |conn| {
            sqlx::query("UPDATE runs SET archived = $1 WHERE key = $2")
                .bind(archived)
                .bind(run_key)
                .execute(&mut *conn)
                .await?
                .rows_affected()
        });
        Ok(changed == 1)
    }

    /// Deletes a finished run and every row keyed by it, in one transaction: the steps and
    /// their sessions, cursors' digests and counters, the labeling queue with its labels,
    /// leases and frames, the policy versions with their feature maps and the learner's state,
    /// the evaluations, the datasets with their rows, the reward versions, the trainer lease.
    /// A run still running in the store, or missing, is left as it is.
    ///
    /// On PostgreSQL it takes the run's group-commit lock first, so no batch of the run commits
    /// in the middle; a batch of the run's sessions that comes after finds its session gone.
    #[tracing::instrument(skip(self))]
    pub async fn delete_run(&self, run_key: i64) -> Result<Deleted, StoreError> {
        let shared = self.is_shared();
        transaction!(self, bulk result, |tx| {
            if shared {
                sqlx::query("SELECT pg_advisory_xact_lock($1)")
                    .bind(super::backend::RunLock::Steps.key(run_key))
                    .execute(&mut *tx)
                    .await?;
            }
            let select = format!(
                "SELECT status FROM runs WHERE key = $1{}",
                super::backend::for_update(&*tx)
            );
            let status: Option<String> = sqlx::query_scalar(&select)
                .bind(run_key)
                .fetch_optional(&mut *tx)
                .await?;
            let Some(status) = status else {
                return Ok(Deleted::Missing);
            };
            let status = RunStatus::parse(&status)
                .ok_or_else(|| StoreError::Corrupt(format!("run status {status:?}")))?;
            if !status.is_finished() {
                return Ok(Deleted::Running(status));
            }
            let mut steps = 0;
            for statement in DELETE_RUN {
                if statement.contains("trainer_leases") && !shared {
                    continue;
                }
                let removed = sqlx::query(statement)
                    .bind(run_key)
                    .execute(&mut *tx)
                    .await?
                    .rows_affected();
                if statement.starts_with("DELETE FROM steps ") {
                    steps = removed;
                }
            }
            tx.commit().await?;
            Ok(Deleted::Removed { steps })
        })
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
                "SELECT r.key, r.iteration, r.policy_version, r.status, r.best_version, r.archived,
                        CAST(COALESCE((SELECT SUM(s.steps + s.labeled_steps + s.surplus) FROM iteration_stats s WHERE s.run_key = r.key), 0) AS BIGINT) AS counted,
                        CAST(COALESCE((SELECT MAX(d.version) FROM discriminators d WHERE d.run_key = r.key), 0) AS BIGINT) AS reward_version,
                        CAST(COALESCE((SELECT MAX(COALESCE(w.last_seen_ms, w.opened_at_ms)) FROM sessions w WHERE w.run_key = r.key), 0) AS BIGINT) AS last_worker_seen_ms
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
                        archived: row.column("archived")?,
                        last_worker_seen_ms: row.column("last_worker_seen_ms")?,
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
    "key, id, spec, created_at_ms, iteration, policy_version, status, best_version, failed_reason, archived,
     CAST(COALESCE((SELECT MAX(COALESCE(w.last_seen_ms, w.opened_at_ms)) FROM sessions w WHERE w.run_key = runs.key), 0) AS BIGINT) AS last_worker_seen_ms";

/// [`Store::delete_run`]'s statements, each bound to the run's key, in an order the foreign
/// keys allow: what refers to a step, a session or a dataset before it, and the run last.
/// Every table with a run's rows is here (`tests/it/run_lifecycle.rs` checks that a deleted
/// run leaves none in any table).
const DELETE_RUN: &[&str] = &[
    "DELETE FROM frames WHERE run_key = $1",
    "DELETE FROM takeovers WHERE run_key = $1",
    "DELETE FROM live_totals WHERE run_key = $1",
    "DELETE FROM labels WHERE run_key = $1",
    "DELETE FROM label_requests WHERE run_key = $1",
    "DELETE FROM leases WHERE run_key = $1",
    "DELETE FROM evaluation_episodes WHERE run_key = $1",
    "DELETE FROM batch_digests WHERE session_key IN (SELECT key FROM sessions WHERE run_key = $1)",
    "DELETE FROM open_episodes WHERE run_key = $1",
    "DELETE FROM steps WHERE run_key = $1",
    "DELETE FROM sessions WHERE run_key = $1",
    "DELETE FROM iteration_stats WHERE run_key = $1",
    "DELETE FROM dataset_rows WHERE dataset_key IN (SELECT key FROM datasets WHERE run_key = $1)",
    "DELETE FROM datasets WHERE run_key = $1",
    "DELETE FROM discriminators WHERE run_key = $1",
    "DELETE FROM fit_state WHERE run_key = $1",
    "DELETE FROM policies WHERE run_key = $1",
    "DELETE FROM feature_maps WHERE run_key = $1",
    "DELETE FROM trainer_leases WHERE run_key = $1",
    "DELETE FROM runs WHERE key = $1",
];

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
        archived: row.column("archived")?,
        last_worker_seen_ms: row.column("last_worker_seen_ms")?,
    })
}
