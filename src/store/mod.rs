//! The SQLite store: the only module that writes SQL.
//!
//! One file in the data folder, in WAL mode. All writes go through a pool of exactly one
//! connection, so writers queue in the pool instead of fighting over SQLite's lock; reads use a
//! separate pool and see committed data only. A batch of steps is one transaction: its
//! duplicate check, its order check against the session's last step, the rows, the session
//! cursor and the iteration counters commit together or not at all.

pub mod codec;
pub mod datasets;
mod error;
pub mod queue;

pub use error::StoreError;

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{QueryBuilder, Row, SqlitePool};

use crate::domain::step::check_order;
use crate::domain::{ActionSpace, Evaluation, FieldError, RunSpec, RunStatus, Step};
use crate::learn::linear::Sample;
use crate::learn::model::Policy;

/// Rows per INSERT statement: 15 parameters a row stays far below SQLite's 32766 limit.
const ROWS_PER_INSERT: usize = 1000;

/// The database file inside the data folder.
pub const DATABASE_FILE: &str = "apprentice.sqlite";

/// Deletes the database in `data_dir` with its WAL and shared-memory files, for commands that
/// start from an empty store each time (the demo, the experiments).
pub fn remove_database(data_dir: &Path) -> anyhow::Result<()> {
    for suffix in ["", "-wal", "-shm"] {
        let path = data_dir.join(format!("{DATABASE_FILE}{suffix}"));
        if path.exists() {
            std::fs::remove_file(&path)
                .with_context(|| format!("removing the old database {}", path.display()))?;
        }
    }
    Ok(())
}

/// How durable a commit is. `Normal` (WAL) survives a crash of the process; `Full` also
/// survives losing power, at the price of an fsync per transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Durability {
    #[default]
    Normal,
    Full,
}

impl FromStr for Durability {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "normal" => Ok(Durability::Normal),
            "full" => Ok(Durability::Full),
            other => Err(format!("durability must be normal or full, not {other:?}")),
        }
    }
}

#[derive(Clone)]
pub struct Store {
    writer: SqlitePool,
    reader: SqlitePool,
    path: PathBuf,
    /// Labeled rows read back for fits since the store was opened (online mode reads none).
    dataset_rows_read: Arc<AtomicU64>,
}

/// Which labeled steps a fit reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// All of the aggregated dataset D.
    All,
    /// The steps collected under one iteration's policy (SMILe, Forward Training, DART's
    /// noise estimate).
    Iteration(u32),
}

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

#[derive(Debug, Clone)]
pub struct SessionRow {
    pub key: i64,
    pub id: String,
    pub run_key: i64,
    pub last_sequence: u64,
}

/// What committing a batch did.
#[derive(Debug, Clone, PartialEq)]
pub enum AppendOutcome {
    /// Stored: `steps` rows, which added `by_iteration` to the per-iteration counters.
    Committed {
        steps: u32,
        by_iteration: Vec<IterationStats>,
        /// The id of the batch's last row; its rows have the ids up to it, in order.
        last_step_id: i64,
        /// The steps as stored (labels beyond a budget taken off), when any were changed.
        capped: Option<Vec<Step>>,
    },
    /// The session had committed this sequence before; nothing was written.
    Duplicate,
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
    /// Opens (creating if needed) `data_dir/apprentice.sqlite` and runs the migrations.
    pub async fn open(data_dir: &Path, durability: Durability) -> anyhow::Result<Self> {
        std::fs::create_dir_all(data_dir)
            .with_context(|| format!("creating the data folder {}", data_dir.display()))?;
        let path = data_dir.join(DATABASE_FILE);
        let options = SqliteConnectOptions::new()
            .filename(&path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(match durability {
                Durability::Normal => SqliteSynchronous::Normal,
                Durability::Full => SqliteSynchronous::Full,
            })
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true)
            .pragma("cache_size", "-65536")
            .pragma("temp_store", "memory");
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .acquire_timeout(Duration::from_secs(60))
            .connect_with(options.clone())
            .await
            .with_context(|| format!("opening {}", path.display()))?;
        sqlx::migrate!("./migrations")
            .run(&writer)
            .await
            .context("running the database migrations")?;
        let reader = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options.read_only(true))
            .await
            .with_context(|| format!("opening {} for reading", path.display()))?;
        Ok(Store {
            writer,
            reader,
            path,
            dataset_rows_read: Arc::new(AtomicU64::new(0)),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Labeled rows read back for fits since the store was opened.
    pub fn dataset_rows_read(&self) -> u64 {
        self.dataset_rows_read.load(Ordering::Relaxed)
    }

    pub(crate) fn count_rows_read(&self, n: usize) {
        self.dataset_rows_read
            .fetch_add(n as u64, Ordering::Relaxed);
    }

    /// Flushes the WAL into the main file and closes every connection.
    pub async fn close(&self) {
        if let Err(err) = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
            .execute(&self.writer)
            .await
        {
            tracing::warn!(error = %err, "checkpoint at shutdown failed");
        }
        self.reader.close().await;
        self.writer.close().await;
    }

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
        let policy_json = serde_json::to_string(initial_policy)
            .map_err(|e| StoreError::Corrupt(e.to_string()))?;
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
        sqlx::query(
            "INSERT INTO policies (run_key, version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, policy)
             VALUES (?, 1, ?, 0, ?, 0, 0, ?)",
        )
        .bind(key)
        .bind(created_at_ms)
        .bind(spec.beta(1))
        .bind(policy_json)
        .execute(&mut *tx)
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
        })
    }

    /// Every run, oldest first.
    pub async fn load_runs(&self) -> Result<Vec<RunRow>, StoreError> {
        let rows = sqlx::query(
            "SELECT key, id, spec, created_at_ms, iteration, policy_version, status, best_version FROM runs ORDER BY key",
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

    pub async fn open_session(
        &self,
        run_key: i64,
        id: &str,
        worker: &str,
        opened_at_ms: i64,
    ) -> Result<SessionRow, StoreError> {
        let key: i64 = sqlx::query_scalar(
            "INSERT INTO sessions (id, run_key, worker, opened_at_ms) VALUES (?, ?, ?, ?) RETURNING key",
        )
        .bind(id)
        .bind(run_key)
        .bind(worker)
        .bind(opened_at_ms)
        .fetch_one(&self.writer)
        .await?;
        Ok(SessionRow {
            key,
            id: id.to_string(),
            run_key,
            last_sequence: 0,
        })
    }

    /// A session by its key (read from the writer, so it sees the latest commit).
    pub async fn session_by_key(&self, key: i64) -> Result<Option<SessionRow>, StoreError> {
        let row = sqlx::query(SESSION_BY_KEY)
            .bind(key)
            .fetch_optional(&self.writer)
            .await?;
        row.as_ref().map(session_row).transpose()
    }

    pub async fn session(&self, id: &str) -> Result<Option<SessionRow>, StoreError> {
        let row = sqlx::query(SESSION_BY_ID)
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        row.as_ref().map(session_row).transpose()
    }

    /// Commits one batch of a session in one transaction, or nothing of it.
    ///
    /// A `sequence` at or below the session's last committed one is a resend: nothing is
    /// written and [`AppendOutcome::Duplicate`] says so. Otherwise the steps must move forward
    /// from the session's last step ([`check_order`]); the rows, the session's cursor and the
    /// per-iteration counters (iteration = the policy version a step acted under) are written
    /// together.
    ///
    /// Steps of the dataset without an expert label also get a labeling request, with the
    /// learner's `uncertainty[i]` about step i when known (the slice may be shorter than the
    /// batch).
    ///
    /// With a `label_budget`, an iteration aggregates at most that many labeled steps: a
    /// labeled step beyond it is stored without its label and outside the dataset.
    #[allow(clippy::too_many_arguments)]
    pub async fn append_batch(
        &self,
        run_key: i64,
        session_key: i64,
        sequence: u64,
        steps: &[Step],
        uncertainty: &[Option<f64>],
        label_budget: Option<u32>,
        now_ms: i64,
    ) -> Result<AppendOutcome, StoreError> {
        let mut tx = self.writer.begin().await?;
        let cursor =
            sqlx::query("SELECT last_sequence, last_episode, last_t FROM sessions WHERE key = ?")
                .bind(session_key)
                .fetch_optional(&mut *tx)
                .await?
                .ok_or(StoreError::UnknownSession(session_key))?;
        let last_sequence: i64 = cursor.try_get("last_sequence")?;
        if sequence <= last_sequence as u64 {
            return Ok(AppendOutcome::Duplicate);
        }
        let expected = last_sequence as u64 + 1;
        if sequence != expected {
            return Err(StoreError::Order(FieldError::new(
                "sequence",
                format!(
                    "is {sequence}, expected {expected}: a session numbers its batches 1, 2, 3, ... without gaps"
                ),
            )));
        }
        let last_episode: Option<i64> = cursor.try_get("last_episode")?;
        let last_t: Option<i64> = cursor.try_get("last_t")?;
        let last = last_episode.zip(last_t).map(|(e, t)| (e as u64, t as u32));
        check_order(steps, last)?;
        let capped = match label_budget {
            Some(budget) if steps.iter().any(|s| s.expert_label.is_some()) => {
                Some(cap_labels(&mut tx, run_key, steps, budget).await?)
            }
            _ => None,
        };
        let steps = capped.as_deref().unwrap_or(steps);

        let mut offset = 0;
        let mut last_step_id = 0;
        for chunk in steps.chunks(ROWS_PER_INSERT) {
            let unlabeled = chunk
                .iter()
                .any(|s| s.expert_label.is_none() && s.aggregate);
            let mut insert = QueryBuilder::new(
                "INSERT INTO steps (run_key, session_key, iteration, episode, t, observation, executed_action, \
                 learner_action, expert_label, reward, done, policy_version, beta, expert_executed, simulator_state, aggregated, takeover) ",
            );
            insert.push_values(chunk, |mut row, step| {
                row.push_bind(run_key)
                    .push_bind(session_key)
                    .push_bind(step.policy_version)
                    .push_bind(step.episode as i64)
                    .push_bind(step.t)
                    .push_bind(codec::encode_f32s(&step.observation))
                    .push_bind(codec::encode_action(&step.executed_action))
                    .push_bind(step.learner_action.as_ref().map(codec::encode_action))
                    .push_bind(step.expert_label.as_ref().map(codec::encode_action))
                    .push_bind(step.reward)
                    .push_bind(step.done)
                    .push_bind(step.policy_version)
                    .push_bind(step.beta)
                    .push_bind(step.expert_executed)
                    .push_bind(
                        (!step.simulator_state.is_empty())
                            .then(|| codec::encode_f32s(&step.simulator_state)),
                    )
                    .push_bind(step.aggregate)
                    .push_bind(step.takeover);
            });
            if unlabeled {
                // Every step stored without a label enters the queue in this transaction.
                insert.push(" RETURNING id");
                let ids: Vec<i64> = insert
                    .build_query_scalar()
                    .persistent(true)
                    .fetch_all(&mut *tx)
                    .await?;
                // RETURNING promises no order; the chunk's ids are contiguous, its last the largest.
                last_step_id = ids.iter().copied().max().unwrap_or(last_step_id);
                let requests: Vec<(i64, &Step, Option<f64>)> = ids
                    .iter()
                    .zip(chunk)
                    .enumerate()
                    .filter(|(_, (_, step))| step.expert_label.is_none() && step.aggregate)
                    .map(|(k, (&id, step))| {
                        (id, step, uncertainty.get(offset + k).copied().flatten())
                    })
                    .collect();
                let mut enqueue = QueryBuilder::new(
                    "INSERT INTO label_requests (step_id, run_key, iteration, created_at_ms, uncertainty) ",
                );
                enqueue.push_values(requests, |mut row, (id, step, score)| {
                    row.push_bind(id)
                        .push_bind(run_key)
                        .push_bind(step.policy_version)
                        .push_bind(now_ms)
                        .push_bind(score);
                });
                enqueue.build().persistent(true).execute(&mut *tx).await?;
            } else {
                let done = insert.build().persistent(true).execute(&mut *tx).await?;
                last_step_id = done.last_insert_rowid();
            }
            offset += chunk.len();
        }

        let (episode, t) = steps
            .last()
            .map(|s| (Some(s.episode as i64), Some(s.t)))
            .unwrap_or((last_episode, last_t.map(|t| t as u32)));
        sqlx::query(
            "UPDATE sessions SET last_sequence = ?, last_episode = ?, last_t = ?, steps = steps + ? WHERE key = ?",
        )
        .bind(sequence as i64)
        .bind(episode)
        .bind(t)
        .bind(steps.len() as i64)
        .bind(session_key)
        .execute(&mut *tx)
        .await?;

        let by_iteration = count_by_iteration(steps);
        for stats in &by_iteration {
            sqlx::query(
                "INSERT INTO iteration_stats (run_key, iteration, steps, labeled_steps, episodes, aggregated, takeovers)
                 VALUES (?, ?, ?, ?, ?, ?, ?)
                 ON CONFLICT (run_key, iteration) DO UPDATE SET
                   steps = steps + excluded.steps,
                   labeled_steps = labeled_steps + excluded.labeled_steps,
                   episodes = episodes + excluded.episodes,
                   aggregated = aggregated + excluded.aggregated,
                   takeovers = takeovers + excluded.takeovers",
            )
            .bind(run_key)
            .bind(stats.iteration)
            .bind(stats.steps as i64)
            .bind(stats.labeled_steps as i64)
            .bind(stats.episodes as i64)
            .bind(stats.aggregated as i64)
            .bind(stats.takeovers as i64)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(AppendOutcome::Committed {
            steps: steps.len() as u32,
            by_iteration,
            last_step_id,
            capped,
        })
    }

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

    /// Counts a run's stored steps (for tests and reports; the hot path keeps counters).
    pub async fn count_steps(&self, run_key: i64) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE run_key = ?")
            .bind(run_key)
            .fetch_one(&self.reader)
            .await?;
        Ok(n as u64)
    }
}

const SESSION_BY_KEY: &str = "SELECT key, id, run_key, last_sequence FROM sessions WHERE key = ?";
const SESSION_BY_ID: &str = "SELECT key, id, run_key, last_sequence FROM sessions WHERE id = ?";

fn session_row(row: &sqlx::sqlite::SqliteRow) -> Result<SessionRow, StoreError> {
    Ok(SessionRow {
        key: row.try_get("key")?,
        id: row.try_get("id")?,
        run_key: row.try_get("run_key")?,
        last_sequence: row.try_get::<i64, _>("last_sequence")? as u64,
    })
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

/// Per-iteration counters of a batch.
fn count_by_iteration(steps: &[Step]) -> Vec<IterationStats> {
    let mut counts: Vec<IterationStats> = Vec::new();
    for step in steps {
        let entry = match counts
            .iter_mut()
            .find(|c| c.iteration == step.policy_version)
        {
            Some(entry) => entry,
            None => {
                counts.push(IterationStats {
                    iteration: step.policy_version,
                    ..Default::default()
                });
                counts.last_mut().expect("just pushed")
            }
        };
        entry.steps += 1;
        entry.labeled_steps += u64::from(step.expert_label.is_some());
        entry.episodes += u64::from(step.done);
        entry.aggregated += u64::from(step.aggregate);
        entry.takeovers += u64::from(step.takeover);
    }
    counts
}

/// The batch with every label beyond its iteration's `budget` taken off (those steps leave
/// the dataset), counting the labels the iterations already hold.
async fn cap_labels(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    run_key: i64,
    steps: &[Step],
    budget: u32,
) -> Result<Vec<Step>, StoreError> {
    let mut used: Vec<(u32, u64)> = Vec::new();
    let mut capped = Vec::with_capacity(steps.len());
    for step in steps {
        let mut step = step.clone();
        if step.expert_label.is_some() {
            let index = match used.iter().position(|(i, _)| *i == step.policy_version) {
                Some(index) => index,
                None => {
                    let held: Option<i64> = sqlx::query_scalar(
                        "SELECT labeled_steps FROM iteration_stats WHERE run_key = ? AND iteration = ?",
                    )
                    .bind(run_key)
                    .bind(step.policy_version)
                    .fetch_optional(&mut **tx)
                    .await?;
                    used.push((step.policy_version, held.unwrap_or(0) as u64));
                    used.len() - 1
                }
            };
            if used[index].1 >= u64::from(budget) {
                step.expert_label = None;
                step.aggregate = false;
            } else {
                used[index].1 += 1;
            }
        }
        capped.push(step);
    }
    Ok(capped)
}
