//! The aggregated dataset D read for export (`apprentice export dataset`): its episodes, each
//! whole and in order, a page at a time.
//!
//! Workers' episodes interleave in id order, and a LeRobotDataset wants each episode's frames
//! together, so D is read episode by episode: first every episode's span of ids (one row per
//! episode), then each episode's steps in pages, the id range narrowing every read to the
//! span. Surplus steps (outside D, set aside by an exact quota) are left out.

use super::backend::Columns;
use super::codec::{decode_action, decode_observation};
use super::{Store, StoreError};
use crate::domain::ActionSpace;
use crate::export::lerobot::ExportStep;

/// One episode of a run: its session's episode number and the ids its steps span.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeSpan {
    pub session_key: i64,
    pub episode: i64,
    pub first_id: i64,
    pub last_id: i64,
    pub steps: u64,
}

impl Store {
    /// The episodes of a run's D, in the order their first steps were stored.
    pub async fn episode_spans(&self, run_key: i64) -> Result<Vec<EpisodeSpan>, StoreError> {
        read!(self, |db| {
            sqlx::query(
                "SELECT session_key, episode, MIN(id) AS first_id, MAX(id) AS last_id,
                        COUNT(*) AS steps
                 FROM steps WHERE run_key = $1 AND NOT surplus
                 GROUP BY session_key, episode ORDER BY first_id",
            )
            .bind(run_key)
            .fetch_all(db)
            .await?
            .iter()
            .map(|row| {
                Ok(EpisodeSpan {
                    session_key: row.column("session_key")?,
                    episode: row.column("episode")?,
                    first_id: row.column("first_id")?,
                    last_id: row.column("last_id")?,
                    steps: row.count("steps")?,
                })
            })
            .collect()
        })
    }

    /// The steps of episode `span` with id above `after_id`, in id order, at most `limit`,
    /// as they are exported: the action is the expert's label where there is one, else
    /// the executed action.
    pub async fn episode_steps(
        &self,
        run_key: i64,
        span: &EpisodeSpan,
        space: &ActionSpace,
        after_id: i64,
        limit: u32,
    ) -> Result<Vec<(i64, ExportStep)>, StoreError> {
        let steps = read!(self, |db| {
            sqlx::query(
                "SELECT id, iteration, observation, executed_action, expert_label, reward, done,
                        policy_version, beta
                 FROM steps
                 WHERE run_key = $1 AND session_key = $2 AND episode = $3
                   AND id > $4 AND id <= $5 AND NOT surplus
                 ORDER BY id LIMIT $6",
            )
            .bind(run_key)
            .bind(span.session_key)
            .bind(span.episode)
            .bind(after_id.max(span.first_id - 1))
            .bind(span.last_id)
            .bind(i64::from(limit))
            .fetch_all(db)
            .await?
            .iter()
            .map(|row| {
                let corrupt = |what: &str| StoreError::Corrupt(format!("a step's {what}"));
                let observation: Vec<u8> = row.column("observation")?;
                let executed: Vec<u8> = row.column("executed_action")?;
                let label: Option<Vec<u8>> = row.column("expert_label")?;
                let executed_action =
                    decode_action(&executed, space).ok_or_else(|| corrupt("executed action"))?;
                let action = match &label {
                    Some(label) => {
                        decode_action(label, space).ok_or_else(|| corrupt("expert label"))?
                    }
                    None => executed_action.clone(),
                };
                let reward: f64 = row.column("reward")?;
                let beta: f64 = row.column("beta")?;
                Ok((
                    row.column("id")?,
                    ExportStep {
                        observation: decode_observation(&observation)
                            .ok_or_else(|| corrupt("observation"))?,
                        action,
                        executed_action,
                        labeled: label.is_some(),
                        reward: reward as f32,
                        done: row.column("done")?,
                        beta: beta as f32,
                        policy_version: row.small("policy_version")?,
                        iteration: row.small("iteration")?,
                    },
                ))
            })
            .collect::<Result<Vec<_>, StoreError>>()?
        });
        self.count_rows_read(steps.len());
        Ok(steps)
    }
}
