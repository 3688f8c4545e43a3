//! Reads of the label history (`labels`): how fast each person labels, and the states that
//! were labeled more than once (an override, by the same person or another): where people
//! disagree, for an admin to look at.

use super::backend::Columns;

use super::{Store, StoreError};

/// A state labeled more than once, with every label it was given, oldest first.
#[derive(Debug, Clone)]
pub struct Disagreement {
    pub step_id: i64,
    pub learner_action: Option<Vec<u8>>,
    pub labels: Vec<GivenLabel>,
}

/// One label of the history.
#[derive(Debug, Clone)]
pub struct GivenLabel {
    pub labeler: String,
    pub given_at_ms: i64,
    pub label: Vec<u8>,
}

impl Store {
    /// Labels given at or after `since_ms`, by labeler (by name).
    pub async fn labels_since(
        &self,
        run_key: i64,
        since_ms: i64,
    ) -> Result<Vec<(String, u64)>, StoreError> {
        let rows: Vec<(String, i64)> = read!(self, |db| {
            sqlx::query_as(
                "SELECT labeler, COUNT(*) AS n FROM labels WHERE run_key = $1 AND given_at_ms >= $2
                 GROUP BY labeler ORDER BY labeler",
            )
            .bind(run_key)
            .bind(since_ms)
            .fetch_all(db)
            .await?
        });
        Ok(rows
            .into_iter()
            .map(|(labeler, n)| (labeler, n as u64))
            .collect())
    }

    /// The run's states labeled more than once, in step order after `after`, at most
    /// `limit`.
    pub async fn disagreements(
        &self,
        run_key: i64,
        after: i64,
        limit: u32,
    ) -> Result<Vec<Disagreement>, StoreError> {
        read!(self, |db| {
            let mut conn = db.acquire().await?;
            let steps: Vec<i64> = sqlx::query_scalar(
                "SELECT step_id FROM labels WHERE run_key = $1 AND step_id > $2
             GROUP BY step_id HAVING COUNT(*) > 1 ORDER BY step_id LIMIT $3",
            )
            .bind(run_key)
            .bind(after)
            .bind(i64::from(limit))
            .fetch_all(&mut *conn)
            .await?;
            let mut out = Vec::with_capacity(steps.len());
            for step_id in steps {
                let rows = sqlx::query(
                    "SELECT labeler, given_at_ms, label, learner_action FROM labels
                 WHERE step_id = $1 ORDER BY id",
                )
                .bind(step_id)
                .fetch_all(&mut *conn)
                .await?;
                let learner_action = match rows.first() {
                    Some(r) => r.column("learner_action")?,
                    None => None,
                };
                let labels = rows
                    .iter()
                    .map(|r| {
                        Ok(GivenLabel {
                            labeler: r.column("labeler")?,
                            given_at_ms: r.column("given_at_ms")?,
                            label: r.column("label")?,
                        })
                    })
                    .collect::<Result<_, sqlx::Error>>()?;
                out.push(Disagreement {
                    step_id,
                    learner_action,
                    labels,
                });
            }
            Ok(out)
        })
    }
}
