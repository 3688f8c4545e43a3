//! Policy versions and the learner's fit state: the versions' facts and weights, the state a
//! fit resumes from, and publishing a fitted version together with the run's move to the next
//! iteration.
//!
//! A version's weights are stored in the binary form of [`policy_bytes`](super::policy_bytes),
//! and each random Fourier map once per run in `feature_maps`, named by key from the versions
//! that use it. Versions written before migration 0009 hold the policy as JSON in
//! `policy_json` instead, and are read from it: a row holds exactly one of `policy` and
//! `policy_json`, and an old row is never rewritten (it stays readable as it was written).

use sqlx::{Row, SqliteConnection};

use super::codec::{decode_f64s, encode_f64s};
use super::{policy_bytes, Store, StoreError};
use crate::domain::{Evaluation, RunStatus};
use crate::learn::model::Policy;
use crate::learn::FeatureMap;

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
            "SELECT version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, evaluation, policy, policy_json
             FROM policies WHERE run_key = ? AND version = ?",
        )
        .bind(run_key)
        .bind(version)
        .fetch_optional(&self.reader)
        .await?;
        let Some(row) = row else { return Ok(None) };
        let meta = policy_meta(&row)?;
        let corrupt = |e: String| StoreError::Corrupt(format!("policy version {version}: {e}"));
        let bytes: Option<Vec<u8>> = row.try_get("policy")?;
        let policy = match bytes {
            Some(bytes) => {
                let keys = policy_bytes::map_keys(&bytes).map_err(corrupt)?;
                let maps = self.feature_maps(run_key, &keys).await?;
                policy_bytes::decode(&bytes, &maps).map_err(corrupt)?
            }
            // Written before migration 0009.
            None => {
                let json: Option<String> = row.try_get("policy_json")?;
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
            let row = sqlx::query(
                "SELECT input_dim, scale, omega, phase FROM feature_maps WHERE run_key = ? AND key = ?",
            )
            .bind(run_key)
            .bind(key)
            .fetch_optional(&self.reader)
            .await?
            .ok_or_else(|| StoreError::Corrupt(format!("run {run_key} has no feature map {key}")))?;
            let corrupt = |what: &str| StoreError::Corrupt(format!("feature map {key}: {what}"));
            let input_dim: i64 = row.try_get("input_dim")?;
            let omega = decode_f64s(&row.try_get::<Vec<u8>, _>("omega")?)
                .ok_or_else(|| corrupt("omega is not f64 values"))?;
            let phase = decode_f64s(&row.try_get::<Vec<u8>, _>("phase")?)
                .ok_or_else(|| corrupt("phase is not f64 values"))?;
            let map = FeatureMap::from_random_fourier_parts(
                usize::try_from(input_dim).map_err(|_| corrupt("negative input_dim"))?,
                omega,
                phase,
                row.try_get("scale")?,
            )
            .map_err(|e| corrupt(&e.to_string()))?;
            maps.push(map);
        }
        Ok(maps)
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
        let mut tx = self.writer.begin().await?;
        insert_version(
            &mut tx,
            VersionRow {
                run_key: new.run_key,
                version: new.version,
                created_at_ms: new.created_at_ms,
                trained_after_iteration: new.trained_after_iteration,
                beta: new.beta,
                dataset_size: new.dataset_size,
                fit_seconds: new.fit_seconds,
                policy: new.policy,
                evaluation: new.evaluation.as_ref(),
            },
        )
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

/// A version's row, as creating a run (version 1) and publishing a fit write it.
pub(super) struct VersionRow<'a> {
    pub run_key: i64,
    pub version: u32,
    pub created_at_ms: i64,
    pub trained_after_iteration: u32,
    pub beta: f32,
    pub dataset_size: u64,
    pub fit_seconds: f64,
    pub policy: &'a Policy,
    pub evaluation: Option<&'a Evaluation>,
}

/// Writes a version inside the caller's transaction: first the random Fourier maps its
/// linear parts use (each stored once per run), then its row with the policy's bytes.
pub(super) async fn insert_version(
    conn: &mut SqliteConnection,
    row: VersionRow<'_>,
) -> Result<(), StoreError> {
    let mut keys = Vec::new();
    for map in policy_bytes::shared_maps(row.policy) {
        keys.push(feature_map_key(conn, row.run_key, map).await?);
    }
    let bytes = policy_bytes::encode(row.policy, &keys);
    let evaluation_json = row
        .evaluation
        .map(serde_json::to_string)
        .transpose()
        .map_err(|e| StoreError::Corrupt(e.to_string()))?;
    sqlx::query(
        "INSERT INTO policies (run_key, version, created_at_ms, trained_after_iteration, beta, dataset_size, fit_seconds, policy, evaluation)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(row.run_key)
    .bind(row.version)
    .bind(row.created_at_ms)
    .bind(row.trained_after_iteration)
    .bind(row.beta)
    .bind(row.dataset_size as i64)
    .bind(row.fit_seconds)
    .bind(bytes)
    .bind(evaluation_json)
    .execute(&mut *conn)
    .await?;
    Ok(())
}

/// The key of `map` among the run's feature maps, stored now if the run has no map with the
/// same numbers (the same SHA-256 digest) yet.
async fn feature_map_key(
    conn: &mut SqliteConnection,
    run_key: i64,
    map: &FeatureMap,
) -> Result<i64, StoreError> {
    let (omega, phase, scale) = map
        .random_fourier_parts()
        .ok_or_else(|| StoreError::Corrupt("only random Fourier maps are shared".into()))?;
    let (omega, phase) = (encode_f64s(omega), encode_f64s(phase));
    let digest = policy_bytes::map_digest(map.input_dim(), scale, &omega, &phase);
    let known: Option<i64> =
        sqlx::query_scalar("SELECT key FROM feature_maps WHERE run_key = ? AND digest = ?")
            .bind(run_key)
            .bind(&digest)
            .fetch_optional(&mut *conn)
            .await?;
    if let Some(key) = known {
        return Ok(key);
    }
    let key = sqlx::query_scalar(
        "INSERT INTO feature_maps (run_key, digest, input_dim, features, scale, omega, phase)
         VALUES (?, ?, ?, ?, ?, ?, ?) RETURNING key",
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
