//! Policy versions and the learner's fit state: the versions' facts and weights, the state a
//! fit resumes from, and publishing a fitted version together with the run's move to the next
//! iteration.
//!
//! A version's weights are stored in the binary form of [`artifact::stored`], and each random
//! Fourier map once per run in `feature_maps`, named by key from the versions that use it. Versions written before migration 0009 hold the policy as JSON in
//! `policy_json` instead, and are read from it: a row holds exactly one of `policy` and
//! `policy_json`, and an old row is never rewritten (it stays readable as it was written).

use super::backend::{for_update, Columns};

use super::codec::{decode_f64s, encode_f64s};
use super::{Store, StoreError};
use crate::artifact::stored;
use crate::domain::{Evaluation, PolicyMeta, RunStatus};
use crate::learn::model::Policy;
use crate::learn::FeatureMap;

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
    /// The version's facts: its number, when, after which iteration, on how much data, its
    /// evaluation.
    pub meta: &'a PolicyMeta,
    pub policy: &'a Policy,
    /// The learner's running state and the cursors folded into it.
    pub fit_state: Option<FitState>,
    pub next_iteration: u32,
    pub status: RunStatus,
    pub best_version: u32,
    /// Earlier versions evaluated on more episodes for the race to the best version: their
    /// new evaluations, written with the version.
    pub reevaluated: &'a [(u32, Evaluation)],
}

impl Store {
    /// The versions of a run without their weights, oldest first.
    pub async fn policy_metas(&self, run_key: i64) -> Result<Vec<PolicyMeta>, StoreError> {
        read!(self, |db| {
            let rows = sqlx::query(
                "SELECT version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, evaluation
                 FROM policies WHERE run_key = $1 ORDER BY version",
            )
            .bind(run_key)
            .fetch_all(db)
            .await?;
            rows.iter().map(policy_meta).collect()
        })
    }

    /// One version with its weights.
    pub async fn policy(
        &self,
        run_key: i64,
        version: u32,
    ) -> Result<Option<(PolicyMeta, Policy)>, StoreError> {
        let row = read!(self, |db| {
            let row = sqlx::query(
                "SELECT version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, evaluation, policy, policy_json
                 FROM policies WHERE run_key = $1 AND version = $2",
            )
            .bind(run_key)
            .bind(i64::from(version))
            .fetch_optional(db)
            .await?;
            row.map(|row| -> Result<_, StoreError> {
                Ok((
                    policy_meta(&row)?,
                    row.column::<Option<Vec<u8>>>("policy")?,
                    row.column::<Option<String>>("policy_json")?,
                ))
            })
            .transpose()?
        });
        let Some((meta, bytes, json)) = row else {
            return Ok(None);
        };
        let corrupt = |e: String| StoreError::Corrupt(format!("policy version {version}: {e}"));
        let unreadable = |source| StoreError::CorruptPolicy { version, source };
        let policy = match bytes {
            Some(bytes) => {
                let keys = stored::map_keys(&bytes).map_err(unreadable)?;
                let maps = self.feature_maps(run_key, &keys).await?;
                stored::decode(&bytes, &maps).map_err(unreadable)?
            }
            // Written before migration 0009.
            None => {
                let json = json.ok_or_else(|| corrupt("has no policy".into()))?;
                serde_json::from_str(&json).map_err(|e| corrupt(e.to_string()))?
            }
        };
        Ok(Some((meta, policy)))
    }

    /// The random Fourier maps of `run_key` with the given keys, in their order.
    async fn feature_maps(
        &self,
        run_key: i64,
        keys: &[i64],
    ) -> Result<Vec<FeatureMap>, StoreError> {
        let mut maps = Vec::with_capacity(keys.len());
        for &key in keys {
            let (input_dim, scale, omega, phase): (i64, f64, Vec<u8>, Vec<u8>) = read!(self, |db| {
                sqlx::query_as(
                    "SELECT input_dim, scale, omega, phase FROM feature_maps WHERE run_key = $1 AND key = $2",
                )
                .bind(run_key)
                .bind(key)
                .fetch_optional(db)
                .await?
            })
            .ok_or_else(|| StoreError::Corrupt(format!("run {run_key} has no feature map {key}")))?;
            let corrupt = |what: &str| StoreError::Corrupt(format!("feature map {key}: {what}"));
            let omega = decode_f64s(&omega).ok_or_else(|| corrupt("omega is not f64 values"))?;
            let phase = decode_f64s(&phase).ok_or_else(|| corrupt("phase is not f64 values"))?;
            let map = FeatureMap::from_random_fourier_parts(
                usize::try_from(input_dim).map_err(|_| corrupt("negative input_dim"))?,
                omega,
                phase,
                scale,
            )
            .map_err(|e| corrupt(&e.to_string()))?;
            maps.push(map);
        }
        Ok(maps)
    }

    /// The learner state saved with the newest version: the last step id folded in, and the
    /// state's bytes.
    pub async fn fit_state(&self, run_key: i64) -> Result<Option<FitState>, StoreError> {
        let row: Option<(i64, i64, Vec<u8>)> = read!(self, |db| {
            sqlx::query_as(
                "SELECT through_step_id, through_label_id, state FROM fit_state WHERE run_key = $1",
            )
            .bind(run_key)
            .fetch_optional(db)
            .await?
        });
        Ok(row.map(|(through_step, through_label, state)| FitState {
            through_step,
            through_label,
            state,
        }))
    }

    /// Publishes a fitted version: the policy, the learner state, and the run's move to the
    /// next iteration, in one transaction.
    pub async fn publish_version(&self, new: NewVersion<'_>) -> Result<(), StoreError> {
        transaction!(self, |tx| {
            // Exactly one version per number, whoever fits: a replica whose trainer lease
            // lapsed while it was fitting finds its version taken, and nothing of it is written.
            // A run cancelled while it was fitting takes no version either.
            let select = format!(
                "SELECT policy_version, status FROM runs WHERE key = $1{}",
                for_update(&*tx)
            );
            let found: Option<(i64, String)> = sqlx::query_as(&select)
                .bind(new.run_key)
                .fetch_optional(&mut *tx)
                .await?;
            if let Some((_, status)) = found
                .as_ref()
                .filter(|(_, s)| s == RunStatus::Cancelled.as_str())
            {
                return Err(StoreError::Exists(format!(
                    "run {} is {status}: version {} is not published",
                    new.run_key, new.meta.version
                )));
            }
            let current = found.map(|(version, _)| version);
            if current != Some(i64::from(new.meta.version) - 1) {
                return Err(StoreError::Exists(format!(
                    "version {} of run {} was published already (the run is at version {})",
                    new.meta.version,
                    new.run_key,
                    current.unwrap_or_default()
                )));
            }
            tx.insert_version(VersionRow {
                run_key: new.run_key,
                meta: new.meta,
                policy: new.policy,
            })
            .await?;
            if let Some(fit) = &new.fit_state {
                sqlx::query(
                    "INSERT INTO fit_state (run_key, through_step_id, through_label_id, state) VALUES ($1, $2, $3, $4)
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
            for (version, evaluation) in new.reevaluated {
                let json = serde_json::to_string(evaluation)
                    .map_err(|e| StoreError::Corrupt(e.to_string()))?;
                sqlx::query(
                    "UPDATE policies SET evaluation = $1 WHERE run_key = $2 AND version = $3",
                )
                .bind(json)
                .bind(new.run_key)
                .bind(i64::from(*version))
                .execute(&mut *tx)
                .await?;
            }
            sqlx::query(
                "UPDATE runs SET iteration = $1, policy_version = $2, status = $3, best_version = $4 WHERE key = $5",
            )
            .bind(i64::from(new.next_iteration))
            .bind(i64::from(new.meta.version))
            .bind(new.status.as_str())
            .bind(i64::from(new.best_version))
            .bind(new.run_key)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
        });
        Ok(())
    }
}

/// A version's row, as creating a run (version 1) and publishing a fit write it.
pub(super) struct VersionRow<'a> {
    pub run_key: i64,
    pub meta: &'a PolicyMeta,
    pub policy: &'a Policy,
}

/// The statements that write a version, inside the caller's transaction.
pub(super) trait VersionWrites {
    /// Writes a version: first the random Fourier maps its linear parts use (each stored once
    /// per run), then its row with the policy's bytes.
    async fn insert_version(&mut self, row: VersionRow<'_>) -> Result<(), StoreError>;
    /// The key of `map` among the run's feature maps, stored now if the run has no map with
    /// the same numbers (the same SHA-256 digest) yet.
    async fn feature_map_key(&mut self, run_key: i64, map: &FeatureMap) -> Result<i64, StoreError>;
}

macro_rules! version_writes {
    ($conn:ty) => {
impl VersionWrites for $conn {
async fn insert_version(&mut self, row: VersionRow<'_>) -> Result<(), StoreError> {
    let conn = self;
    let mut keys = Vec::new();
    for map in stored::shared_maps(row.policy) {
        keys.push(conn.feature_map_key(row.run_key, map).await?);
    }
    let bytes = stored::encode(row.policy, &keys);
    let evaluation_json = row
        .meta
        .evaluation
        .as_ref()
        .map(serde_json::to_string)
        .transpose()
        .map_err(|e| StoreError::Corrupt(e.to_string()))?;
    sqlx::query(
        "INSERT INTO policies (run_key, version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, policy, evaluation)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)",
    )
    .bind(row.run_key)
    .bind(i64::from(row.meta.version))
    .bind(row.meta.created_at_ms)
    .bind(i64::from(row.meta.trained_after_iteration))
    .bind(f64::from(row.meta.beta))
    .bind(row.meta.dataset_size as i64)
    .bind(row.meta.fit_seconds)
    .bind(bytes)
    .bind(evaluation_json)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

async fn feature_map_key(&mut self, run_key: i64, map: &FeatureMap) -> Result<i64, StoreError> {
    let conn = self;
    let (omega, phase, scale) = map
        .random_fourier_parts()
        .ok_or_else(|| StoreError::Corrupt("only random Fourier maps are shared".into()))?;
    let (omega, phase) = (encode_f64s(omega), encode_f64s(phase));
    let digest = stored::map_digest(map.input_dim(), scale, &omega, &phase);
    let known: Option<i64> =
        sqlx::query_scalar("SELECT key FROM feature_maps WHERE run_key = $1 AND digest = $2")
            .bind(run_key)
            .bind(&digest)
            .fetch_optional(&mut *conn)
            .await?;
    if let Some(key) = known {
        return Ok(key);
    }
    let key = sqlx::query_scalar(
        "INSERT INTO feature_maps (run_key, digest, input_dim, features, scale, omega, phase)
         VALUES ($1, $2, $3, $4, $5, $6, $7) RETURNING key",
    )
    .bind(run_key)
    .bind(&digest)
    .bind(map.input_dim() as i64)
    .bind((phase.len() / 8) as i64)
    .bind(scale)
    .bind(omega)
    .bind(phase)
    .fetch_one(&mut *conn)
    .await?;
    Ok(key)
}

}
    };
}

version_writes!(sqlx::SqliteConnection);
version_writes!(sqlx::PgConnection);

fn policy_meta(row: &impl Columns) -> Result<PolicyMeta, StoreError> {
    let evaluation: Option<String> = row.column("evaluation")?;
    Ok(PolicyMeta {
        version: row.small("version")?,
        created_at_ms: row.column("created_at_ms")?,
        trained_after_iteration: row.small("trained_after_iteration")?,
        beta: row.column::<f64>("beta")? as f32,
        dataset_size: row.count("dataset_size")?,
        fit_seconds: row.column("fit_seconds")?,
        evaluation: evaluation
            .map(|json| serde_json::from_str(&json))
            .transpose()
            .map_err(|e| StoreError::Corrupt(format!("evaluation: {e}")))?,
    })
}
