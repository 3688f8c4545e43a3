//! Evaluation episodes reported by workers, and the version's summary kept with them: the rows,
//! the version's `evaluation` and the run's best version are written in one transaction.

use std::collections::{BTreeMap, HashSet};

use super::backend::{for_update, Columns};

use super::{Store, StoreError};
use crate::domain::{Evaluation, EvaluationEpisode};

/// A report to store: the episodes of one version, from one session.
pub struct NewEvaluationReport<'a> {
    pub run_key: i64,
    pub version: u32,
    pub session_key: i64,
    pub episodes: &'a [EvaluationEpisode],
    /// The run's evaluation_episodes: any seeds are stored per version up to these.
    pub wanted: u32,
    /// Beyond `wanted`, only these seeds (those a race may ask for) are stored, up to
    /// `max_episodes` per version.
    pub race_seeds: &'a HashSet<u64>,
    pub max_episodes: u32,
    pub reported_at_ms: i64,
}

/// What a report did, and the version's evaluation and the run's best version after it.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredEvaluation {
    pub stored: u32,
    pub duplicates: u32,
    pub surplus: u32,
    /// Over the version's stored episodes; `None` while it has none.
    pub evaluation: Option<Evaluation>,
    pub best_version: u32,
}

impl Store {
    /// Stores a version's reported episodes: each new seed while the version has fewer than
    /// `wanted`, then each new race seed while it has fewer than `max_episodes`; a stored
    /// seed is a duplicate, any other surplus. When anything was stored, `summarize` makes the
    /// version's evaluation from all of its stored episodes and `rank` says the run's best
    /// version from every version's stored episodes; both are written in the same transaction.
    pub async fn record_evaluation(
        &self,
        report: NewEvaluationReport<'_>,
        summarize: impl FnOnce(&[EvaluationEpisode]) -> Evaluation,
        rank: impl FnOnce(&BTreeMap<u32, Vec<EvaluationEpisode>>) -> u32,
    ) -> Result<StoredEvaluation, StoreError> {
        let run_key = report.run_key;
        transaction!(self, |tx| {
            // One report of a run at a time, on any replica: the count and the best version are
            // decided on what the others stored.
            let lock = format!("SELECT key FROM runs WHERE key = $1{}", for_update(&*tx));
            sqlx::query(&lock).bind(run_key).execute(&mut *tx).await?;
            let mut count: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM evaluation_episodes WHERE run_key = $1 AND version = $2",
            )
            .bind(run_key)
            .bind(i64::from(report.version))
            .fetch_one(&mut *tx)
            .await?;
            let (mut stored, mut duplicates, mut surplus) = (0, 0, 0);
            for episode in report.episodes {
                let seed = episode.seed as i64;
                let known: Option<i64> = sqlx::query_scalar(
                "SELECT seed FROM evaluation_episodes WHERE run_key = $1 AND version = $2 AND seed = $3",
            )
            .bind(run_key)
            .bind(i64::from(report.version))
            .bind(seed)
            .fetch_optional(&mut *tx)
            .await?;
                if known.is_some() {
                    duplicates += 1;
                    continue;
                }
                let counted = count < i64::from(report.wanted);
                let raced = count < i64::from(report.max_episodes)
                    && report.race_seeds.contains(&episode.seed);
                if !counted && !raced {
                    surplus += 1;
                    continue;
                }
                let metrics = serde_json::to_string(&episode.metrics)
                    .map_err(|e| StoreError::Corrupt(e.to_string()))?;
                sqlx::query(
                "INSERT INTO evaluation_episodes (run_key, version, seed, session_key, total_return, steps, metrics, reported_at_ms)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
            )
            .bind(run_key)
            .bind(i64::from(report.version))
            .bind(seed)
            .bind(report.session_key)
            .bind(episode.total_return)
            .bind(i64::from(episode.steps))
            .bind(metrics)
            .bind(report.reported_at_ms)
            .execute(&mut *tx)
            .await?;
                count += 1;
                stored += 1;
            }
            let episodes = tx.version_episodes(run_key, report.version).await?;
            let evaluation = (!episodes.is_empty()).then(|| summarize(&episodes));
            let best_version = if stored > 0 {
                let evaluation = evaluation
                    .as_ref()
                    .ok_or_else(|| StoreError::Corrupt("stored episodes vanished".into()))?;
                let all = tx.run_episodes(run_key).await?;
                let best = rank(&all);
                let json = serde_json::to_string(evaluation)
                    .map_err(|e| StoreError::Corrupt(e.to_string()))?;
                sqlx::query(
                    "UPDATE policies SET evaluation = $1 WHERE run_key = $2 AND version = $3",
                )
                .bind(json)
                .bind(run_key)
                .bind(i64::from(report.version))
                .execute(&mut *tx)
                .await?;
                sqlx::query("UPDATE runs SET best_version = $1 WHERE key = $2")
                    .bind(i64::from(best))
                    .bind(run_key)
                    .execute(&mut *tx)
                    .await?;
                best
            } else {
                let best: i64 = sqlx::query_scalar("SELECT best_version FROM runs WHERE key = $1")
                    .bind(run_key)
                    .fetch_one(&mut *tx)
                    .await?;
                u32::try_from(best)
                    .map_err(|_| StoreError::Corrupt(format!("best version {best}")))?
            };
            tx.commit().await?;
            Ok(StoredEvaluation {
                stored,
                duplicates,
                surplus,
                evaluation,
                best_version,
            })
        })
    }

    /// The episodes stored for a version, in seed order.
    pub async fn evaluation_episodes(
        &self,
        run_key: i64,
        version: u32,
    ) -> Result<Vec<EvaluationEpisode>, StoreError> {
        read!(self, |db| {
            let mut conn = db.acquire().await?;
            conn.version_episodes(run_key, version).await
        })
    }
}

/// A version's stored episodes, in seed order, and every version's, read on the caller's
/// connection.
trait EpisodeReads {
    async fn version_episodes(
        &mut self,
        run_key: i64,
        version: u32,
    ) -> Result<Vec<EvaluationEpisode>, StoreError>;

    async fn run_episodes(
        &mut self,
        run_key: i64,
    ) -> Result<BTreeMap<u32, Vec<EvaluationEpisode>>, StoreError>;
}

/// An `evaluation_episodes` row as an episode.
fn episode_row(row: &impl Columns) -> Result<EvaluationEpisode, StoreError> {
    let metrics: String = row.column("metrics")?;
    let metrics: BTreeMap<String, f64> = serde_json::from_str(&metrics)
        .map_err(|e| StoreError::Corrupt(format!("evaluation metrics: {e}")))?;
    Ok(EvaluationEpisode {
        seed: row.column::<i64>("seed")? as u64,
        total_return: row.column("total_return")?,
        steps: row.small("steps")?,
        metrics,
    })
}

macro_rules! episode_reads {
    ($conn:ty) => {
        impl EpisodeReads for $conn {
            async fn version_episodes(
                &mut self,
                run_key: i64,
                version: u32,
            ) -> Result<Vec<EvaluationEpisode>, StoreError> {
                let conn = self;
                let rows = sqlx::query(
                    "SELECT seed, total_return, steps, metrics FROM evaluation_episodes
         WHERE run_key = $1 AND version = $2 ORDER BY seed",
                )
                .bind(run_key)
                .bind(i64::from(version))
                .fetch_all(&mut *conn)
                .await?;
                rows.iter().map(episode_row).collect()
            }

            async fn run_episodes(
                &mut self,
                run_key: i64,
            ) -> Result<BTreeMap<u32, Vec<EvaluationEpisode>>, StoreError> {
                let conn = self;
                let rows = sqlx::query(
                    "SELECT version, seed, total_return, steps, metrics FROM evaluation_episodes
         WHERE run_key = $1 ORDER BY version, seed",
                )
                .bind(run_key)
                .fetch_all(&mut *conn)
                .await?;
                let mut episodes: BTreeMap<u32, Vec<EvaluationEpisode>> = BTreeMap::new();
                for row in &rows {
                    let version: u32 = row.small("version")?;
                    episodes.entry(version).or_default().push(episode_row(row)?);
                }
                Ok(episodes)
            }
        }
    };
}

episode_reads!(sqlx::SqliteConnection);
episode_reads!(sqlx::PgConnection);
