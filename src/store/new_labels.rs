//! The trainer's read of what is new since its last fit: labeled steps past its step cursor
//! and labels given since its label cursor to steps it had already folded in, all as of one
//! snapshot (a read transaction held while the pages are read), so each label is seen once.

use sqlx::{Postgres, Sqlite, Transaction};

use super::backend::{CallKind, Columns, Db};

use super::queue::LateLabel;
use super::{Store, StoreError};

impl Store {
    /// The trainer's read: labeled steps above `after_step` and labels above `after_label`
    /// given to steps at or below it, in one snapshot (one read transaction), so each label is
    /// seen exactly once. The steps are read in pages ([`NewLabelsSnapshot::next_steps`]).
    pub async fn new_labels(
        &self,
        run_key: i64,
        after_step: i64,
        after_label: i64,
    ) -> Result<NewLabelsSnapshot, StoreError> {
        let (tx, (through_step, through_label, dataset_size)) = match &*self.db {
            Db::Sqlite(sqlite) => {
                let mut tx = sqlite.reader.begin().await?;
                let cursors = tx.snapshot_cursors(run_key).await?;
                (SnapshotTx::Sqlite(tx), cursors)
            }
            Db::Postgres(pool) => {
                self.bounded(CallKind::Bulk, async {
                    let mut tx = pool.begin().await?;
                    // Every page of the read sees the data as of its first statement.
                    sqlx::query("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY")
                        .execute(&mut *tx)
                        .await?;
                    // The fit folds each page in before it reads the next, waiting for a
                    // compute thread meanwhile, so the transaction may idle longer than a
                    // connection's idle_in_transaction_session_timeout: it is read only and
                    // locks nothing a writer needs, and a replica lost while holding it is
                    // found by the backend's TCP keepalives (`deadline.rs`).
                    sqlx::query("SET LOCAL idle_in_transaction_session_timeout = 0")
                        .execute(&mut *tx)
                        .await?;
                    let cursors = tx.snapshot_cursors(run_key).await?;
                    Ok((SnapshotTx::Postgres(tx), cursors))
                })
                .await?
            }
        };
        Ok(NewLabelsSnapshot {
            tx,
            store: self.clone(),
            run_key,
            after_step,
            after_label,
            cursor: after_step,
            through_step: through_step.unwrap_or(0).max(after_step),
            through_label: through_label.unwrap_or(0).max(after_label),
            dataset_size: dataset_size.unwrap_or(0) as u64,
        })
    }
}

/// The snapshot's read transaction, on either backend.
enum SnapshotTx {
    Sqlite(Transaction<'static, Sqlite>),
    Postgres(Transaction<'static, Postgres>),
}

/// New labels as of one snapshot of the database, read page by page: a read transaction held
/// until [`finish`](Self::finish), so that every page sees the same data.
pub struct NewLabelsSnapshot {
    tx: SnapshotTx,
    store: Store,
    run_key: i64,
    after_step: i64,
    after_label: i64,
    /// The highest step id handed out so far.
    cursor: i64,
    /// The new cursors: the run's highest step id and label id in the snapshot.
    pub through_step: i64,
    pub through_label: i64,
    /// Labeled steps of the run in the snapshot: |D|.
    pub dataset_size: u64,
}

impl NewLabelsSnapshot {
    /// The next at most `limit` labeled steps above the step cursor, in id order; empty when
    /// all have been read.
    pub async fn next_steps(&mut self, limit: u32) -> Result<Vec<super::LabeledRow>, StoreError> {
        let between = (self.cursor, self.through_step);
        let rows = match &mut self.tx {
            SnapshotTx::Sqlite(tx) => {
                tx.labeled_steps_between(self.run_key, between, limit)
                    .await?
            }
            SnapshotTx::Postgres(tx) => {
                self.store
                    .bounded(
                        CallKind::Bulk,
                        tx.labeled_steps_between(self.run_key, between, limit),
                    )
                    .await?
            }
        };
        if let Some(last) = rows.last() {
            self.cursor = last.id;
        }
        self.store.count_rows_read(rows.len());
        Ok(rows)
    }

    /// Labels given since the label cursor to steps at or below the step cursor, in id order
    /// (as many as arrived since the last fit: overrides and late human labels).
    pub async fn late_labels(&mut self) -> Result<Vec<LateLabel>, StoreError> {
        let between = (self.after_label, self.through_label);
        match &mut self.tx {
            SnapshotTx::Sqlite(tx) => tx.late_labels(self.run_key, between, self.after_step).await,
            SnapshotTx::Postgres(tx) => {
                self.store
                    .bounded(
                        CallKind::Bulk,
                        tx.late_labels(self.run_key, between, self.after_step),
                    )
                    .await
            }
        }
    }

    /// Ends the read transaction.
    pub async fn finish(self) -> Result<(), StoreError> {
        match self.tx {
            SnapshotTx::Sqlite(tx) => tx.commit().await?,
            SnapshotTx::Postgres(tx) => {
                self.store
                    .bounded(CallKind::Call, async { Ok(tx.commit().await?) })
                    .await?
            }
        }
        Ok(())
    }
}

/// The snapshot's reads, on its transaction.
trait NewLabelReads {
    /// The run's highest step id and label id, and |D|.
    async fn snapshot_cursors(
        &mut self,
        run_key: i64,
    ) -> Result<(Option<i64>, Option<i64>, Option<i64>), StoreError>;
    async fn labeled_steps_between(
        &mut self,
        run_key: i64,
        between: (i64, i64),
        limit: u32,
    ) -> Result<Vec<super::LabeledRow>, StoreError>;
    async fn late_labels(
        &mut self,
        run_key: i64,
        between: (i64, i64),
        after_step: i64,
    ) -> Result<Vec<LateLabel>, StoreError>;
}

macro_rules! new_label_reads {
    ($conn:ty) => {
impl NewLabelReads for $conn {
async fn snapshot_cursors(
    &mut self,
    run_key: i64,
) -> Result<(Option<i64>, Option<i64>, Option<i64>), StoreError> {
    let through_step: Option<i64> =
        sqlx::query_scalar("SELECT MAX(id) FROM steps WHERE run_key = $1")
            .bind(run_key)
            .fetch_one(&mut *self)
            .await?;
    let through_label: Option<i64> =
        sqlx::query_scalar("SELECT MAX(id) FROM labels WHERE run_key = $1")
            .bind(run_key)
            .fetch_one(&mut *self)
            .await?;
    let dataset_size: Option<i64> = sqlx::query_scalar(
        "SELECT CAST(SUM(labeled_steps) AS BIGINT) FROM iteration_stats WHERE run_key = $1",
    )
    .bind(run_key)
    .fetch_one(&mut *self)
    .await?;
    Ok((through_step, through_label, dataset_size))
}

/// The run's labeled steps with id in `(after_step, through_step]`, in id order.
async fn labeled_steps_between(
    &mut self,
    run_key: i64,
    (after_step, through_step): (i64, i64),
    limit: u32,
) -> Result<Vec<super::LabeledRow>, StoreError> {
    let conn = self;
    Ok(sqlx::query(
        "SELECT id, observation, expert_label FROM steps
         WHERE run_key = $1 AND id > $2 AND id <= $3 AND expert_label IS NOT NULL
         ORDER BY id LIMIT $4",
    )
    .bind(run_key)
    .bind(after_step)
    .bind(through_step)
    .bind(i64::from(limit))
    .fetch_all(&mut *conn)
    .await?
    .iter()
    .map(|row| {
        Ok(super::LabeledRow {
            id: row.column("id")?,
            observation: row.column("observation")?,
            expert_label: row.column("expert_label")?,
        })
    })
    .collect::<Result<Vec<_>, sqlx::Error>>()?)
}

/// The run's labels with id in `(after_label, through_label]` given to steps at or below
/// `after_step`, in id order, with their steps' observations.
async fn late_labels(
    &mut self,
    run_key: i64,
    (after_label, through_label): (i64, i64),
    after_step: i64,
) -> Result<Vec<LateLabel>, StoreError> {
    let conn = self;
    Ok(sqlx::query(
        "SELECT l.id, l.step_id, s.observation, l.label, l.previous_label
         FROM labels l JOIN steps s ON s.id = l.step_id
         WHERE l.run_key = $1 AND l.id > $2 AND l.id <= $3 AND l.step_id <= $4 ORDER BY l.id",
    )
    .bind(run_key)
    .bind(after_label)
    .bind(through_label)
    .bind(after_step)
    .fetch_all(&mut *conn)
    .await?
    .iter()
    .map(|row| {
        Ok(LateLabel {
            label_id: row.column("id")?,
            step_id: row.column("step_id")?,
            observation: row.column("observation")?,
            label: row.column("label")?,
            previous_label: row.column("previous_label")?,
        })
    })
    .collect::<Result<Vec<_>, sqlx::Error>>()?)
}
}
    };
}

new_label_reads!(sqlx::SqliteConnection);
new_label_reads!(sqlx::PgConnection);
