//! The trainer's read of what is new since its last fit: labeled steps past its step cursor
//! and labels given since its label cursor to steps it had already folded in, all as of one
//! snapshot (a read transaction held while the pages are read), so each label is seen once.

use sqlx::{Row, SqliteConnection};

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
        let mut tx = self.reader.begin().await?;
        let through_step: Option<i64> =
            sqlx::query_scalar("SELECT MAX(id) FROM steps WHERE run_key = ?")
                .bind(run_key)
                .fetch_one(&mut *tx)
                .await?;
        let through_label: Option<i64> =
            sqlx::query_scalar("SELECT MAX(id) FROM labels WHERE run_key = ?")
                .bind(run_key)
                .fetch_one(&mut *tx)
                .await?;
        let dataset_size: Option<i64> =
            sqlx::query_scalar("SELECT SUM(labeled_steps) FROM iteration_stats WHERE run_key = ?")
                .bind(run_key)
                .fetch_one(&mut *tx)
                .await?;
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

/// New labels as of one snapshot of the database, read page by page: a read transaction held
/// until [`finish`](Self::finish), so that every page sees the same data.
pub struct NewLabelsSnapshot {
    tx: sqlx::Transaction<'static, sqlx::Sqlite>,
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
        let rows = labeled_steps_between(
            &mut self.tx,
            self.run_key,
            (self.cursor, self.through_step),
            limit,
        )
        .await?;
        if let Some(last) = rows.last() {
            self.cursor = last.id;
        }
        self.store.count_rows_read(rows.len());
        Ok(rows)
    }

    /// Labels given since the label cursor to steps at or below the step cursor, in id order
    /// (as many as arrived since the last fit: overrides and late human labels).
    pub async fn late_labels(&mut self) -> Result<Vec<LateLabel>, StoreError> {
        late_labels(
            &mut self.tx,
            self.run_key,
            (self.after_label, self.through_label),
            self.after_step,
        )
        .await
    }

    /// Ends the read transaction.
    pub async fn finish(self) -> Result<(), StoreError> {
        self.tx.commit().await?;
        Ok(())
    }
}

/// The run's labeled steps with id in `(after_step, through_step]`, in id order.
async fn labeled_steps_between(
    conn: &mut SqliteConnection,
    run_key: i64,
    (after_step, through_step): (i64, i64),
    limit: u32,
) -> Result<Vec<super::LabeledRow>, StoreError> {
    Ok(sqlx::query(
        "SELECT id, observation, expert_label FROM steps
         WHERE run_key = ? AND id > ? AND id <= ? AND expert_label IS NOT NULL
         ORDER BY id LIMIT ?",
    )
    .bind(run_key)
    .bind(after_step)
    .bind(through_step)
    .bind(limit)
    .fetch_all(&mut *conn)
    .await?
    .into_iter()
    .map(|row| {
        Ok(super::LabeledRow {
            id: row.try_get("id")?,
            observation: row.try_get("observation")?,
            expert_label: row.try_get("expert_label")?,
        })
    })
    .collect::<Result<Vec<_>, sqlx::Error>>()?)
}

/// The run's labels with id in `(after_label, through_label]` given to steps at or below
/// `after_step`, in id order, with their steps' observations.
async fn late_labels(
    conn: &mut SqliteConnection,
    run_key: i64,
    (after_label, through_label): (i64, i64),
    after_step: i64,
) -> Result<Vec<LateLabel>, StoreError> {
    Ok(sqlx::query(
        "SELECT l.id, l.step_id, s.observation, l.label, l.previous_label
         FROM labels l JOIN steps s ON s.id = l.step_id
         WHERE l.run_key = ? AND l.id > ? AND l.id <= ? AND l.step_id <= ? ORDER BY l.id",
    )
    .bind(run_key)
    .bind(after_label)
    .bind(through_label)
    .bind(after_step)
    .fetch_all(&mut *conn)
    .await?
    .into_iter()
    .map(|row| {
        Ok(LateLabel {
            label_id: row.try_get("id")?,
            step_id: row.try_get("step_id")?,
            observation: row.try_get("observation")?,
            label: row.try_get("label")?,
            previous_label: row.try_get("previous_label")?,
        })
    })
    .collect::<Result<Vec<_>, sqlx::Error>>()?)
}
