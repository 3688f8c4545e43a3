//! The uploaded datasets of GUITAR, FILTER, MM and the BC baselines, and the versions of a
//! run's learned reward.

use sqlx::QueryBuilder;

use super::backend::Columns;

use super::codec::{decode_action, decode_f32s, encode_action, encode_f32s};
use super::{Store, StoreError};
use crate::domain::{ActionSpace, DatasetInfo, DatasetKind, Transition};

/// Rows per multi-row INSERT (7 values each, well under SQLite's variable limit).
const ROWS_PER_INSERT: usize = 1000;

/// What a stored discriminator version measured, as JSON, with its version and iteration.
#[derive(Debug, Clone)]
pub struct StoredReport {
    pub version: u32,
    pub iteration: u32,
    pub report: String,
}

/// A stored discriminator version, as JSON.
#[derive(Debug, Clone)]
pub struct StoredDiscriminator {
    pub version: u32,
    pub iteration: u32,
    pub state: String,
    pub report: String,
    pub created_at_ms: i64,
}

/// Some of a run's datasets: their keys in upload order and the transitions they hold.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DatasetSelection {
    pub keys: Vec<i64>,
    pub transitions: u64,
}

impl DatasetSelection {
    /// These datasets, then `other`'s.
    pub fn extend(&mut self, other: DatasetSelection) {
        self.keys.extend(other.keys);
        self.transitions += other.transitions;
    }

    /// A reader of their transitions, `limit` at a time, one dataset after the other.
    pub fn pages(&self, space: &ActionSpace, limit: u32) -> DatasetPages {
        DatasetPages {
            keys: self.keys.clone(),
            next: 0,
            after: 0,
            limit: limit.max(1),
            space: space.clone(),
        }
    }
}

/// The transitions of some datasets read a page at a time, in upload order: how every
/// reader of uploaded data (the reset pools of `SampleResets`, the inverse-RL fits and the
/// BC baselines) goes through them, so that none holds a dataset whole.
#[derive(Debug, Clone)]
pub struct DatasetPages {
    keys: Vec<i64>,
    /// The dataset being read, as an index into `keys`.
    next: usize,
    /// The last row of it read.
    after: i64,
    limit: u32,
    space: ActionSpace,
}

impl DatasetPages {
    /// The next page, each transition with its row id; `None` once every dataset is read. A
    /// dataset deleted meanwhile reads as empty.
    pub async fn next_page(
        &mut self,
        store: &Store,
    ) -> Result<Option<Vec<(i64, Transition)>>, StoreError> {
        while let Some(&dataset) = self.keys.get(self.next) {
            let page = store
                .dataset_page(dataset, &self.space, self.after, self.limit)
                .await?;
            match page.last() {
                Some(&(last, _)) => {
                    self.after = last;
                    return Ok(Some(page));
                }
                None => {
                    self.next += 1;
                    self.after = 0;
                }
            }
        }
        Ok(None)
    }
}

/// A step of the learner's rollouts as the reward and RL players read it: its time step,
/// observation and simulator state (empty when none was sent).
#[derive(Debug, Clone, PartialEq)]
pub struct StateRow {
    pub id: i64,
    pub t: u32,
    pub observation: Vec<f32>,
    pub simulator_state: Vec<f32>,
}

fn info(row: &impl Columns) -> Result<DatasetInfo, StoreError> {
    let kind: String = row.column("kind")?;
    Ok(DatasetInfo {
        name: row.column("name")?,
        kind: DatasetKind::parse(&kind)
            .ok_or_else(|| StoreError::Corrupt(format!("dataset kind {kind:?}")))?,
        transitions: row.count("transitions")?,
        episodes: row.count("episodes")?,
        created_at_ms: row.column("created_at_ms")?,
    })
}

/// A stored transition, decoded.
fn transition(row: &impl Columns, space: &ActionSpace) -> Result<Transition, StoreError> {
    let observation: Vec<u8> = row.column("observation")?;
    let action: Vec<u8> = row.column("action")?;
    let state: Option<Vec<u8>> = row.column("simulator_state")?;
    Ok(Transition {
        episode: row.count("episode")?,
        t: row.small("t")?,
        observation: decode_f32s(&observation)
            .ok_or_else(|| StoreError::Corrupt("a dataset observation".into()))?,
        action: decode_action(&action, space)
            .ok_or_else(|| StoreError::Corrupt("a dataset action".into()))?,
        simulator_state: state.as_deref().and_then(decode_f32s).unwrap_or_default(),
    })
}

impl Store {
    /// Stores a dataset and all its transitions in one transaction; a name the run already
    /// uses is refused.
    pub async fn create_dataset(
        &self,
        run_key: i64,
        name: &str,
        kind: DatasetKind,
        transitions: &[Transition],
        now_ms: i64,
    ) -> Result<DatasetInfo, StoreError> {
        transaction!(self, bulk, |tx| {
            let taken: Option<i64> =
                sqlx::query_scalar("SELECT key FROM datasets WHERE run_key = $1 AND name = $2")
                    .bind(run_key)
                    .bind(name)
                    .fetch_optional(&mut *tx)
                    .await?;
            if taken.is_some() {
                return Err(StoreError::Exists(format!(
                "name: the run already has a dataset {name:?}; delete it first or pick another name"
            )));
            }
            let mut episodes: Vec<u64> = transitions.iter().map(|t| t.episode).collect();
            episodes.sort_unstable();
            episodes.dedup();
            let key: i64 = sqlx::query_scalar(
                "INSERT INTO datasets (run_key, name, kind, transitions, episodes, created_at_ms)
             VALUES ($1, $2, $3, $4, $5, $6) RETURNING key",
            )
            .bind(run_key)
            .bind(name)
            .bind(kind.as_str())
            .bind(transitions.len() as i64)
            .bind(episodes.len() as i64)
            .bind(now_ms)
            .fetch_one(&mut *tx)
            .await
            .map_err(|err| match &err {
                // Another replica stored a dataset of that name since the check above.
                sqlx::Error::Database(db) if db.is_unique_violation() => {
                    StoreError::Exists(format!(
                        "name: the run already has a dataset {name:?}; delete it first or pick another name"
                    ))
                }
                _ => err.into(),
            })?;
            for chunk in transitions.chunks(ROWS_PER_INSERT) {
                let mut insert = QueryBuilder::new(
                "INSERT INTO dataset_rows (dataset_key, episode, t, observation, action, simulator_state) ",
            );
                insert.push_values(chunk, |mut row, t| {
                    row.push_bind(key)
                        .push_bind(t.episode as i64)
                        .push_bind(i64::from(t.t))
                        .push_bind(encode_f32s(&t.observation))
                        .push_bind(encode_action(&t.action))
                        .push_bind(
                            (!t.simulator_state.is_empty())
                                .then(|| encode_f32s(&t.simulator_state)),
                        );
                });
                insert.build().execute(&mut *tx).await?;
            }
            tx.commit().await?;
            Ok(DatasetInfo {
                name: name.to_string(),
                kind,
                transitions: transitions.len() as u64,
                episodes: episodes.len() as u64,
                created_at_ms: now_ms,
            })
        })
    }

    pub async fn list_datasets(&self, run_key: i64) -> Result<Vec<DatasetInfo>, StoreError> {
        read!(self, |db| {
            let rows = sqlx::query(
                "SELECT name, kind, transitions, episodes, created_at_ms FROM datasets
             WHERE run_key = $1 ORDER BY key",
            )
            .bind(run_key)
            .fetch_all(db)
            .await?;
            rows.iter().map(info).collect()
        })
    }

    /// Removes a dataset and its transitions; `None` when the run has no such dataset.
    pub async fn delete_dataset(
        &self,
        run_key: i64,
        name: &str,
    ) -> Result<Option<u64>, StoreError> {
        transaction!(self, bulk result, |tx| {
            let found: Option<(i64, i64)> = sqlx::query_as(
                "SELECT key, transitions FROM datasets WHERE run_key = $1 AND name = $2",
            )
            .bind(run_key)
            .bind(name)
            .fetch_optional(&mut *tx)
            .await?;
            let Some((key, transitions)) = found else {
                return Ok(None);
            };
            sqlx::query("DELETE FROM dataset_rows WHERE dataset_key = $1")
                .bind(key)
                .execute(&mut *tx)
                .await?;
            sqlx::query("DELETE FROM datasets WHERE key = $1")
                .bind(key)
                .execute(&mut *tx)
                .await?;
            tx.commit().await?;
            Ok(Some(transitions as u64))
        })
    }

    /// The run's datasets of `kind`, in upload order, and how many transitions they hold:
    /// what a reader then goes through page by page ([`DatasetSelection::pages`]).
    pub async fn select_datasets(
        &self,
        run_key: i64,
        kind: DatasetKind,
    ) -> Result<DatasetSelection, StoreError> {
        let rows: Vec<(i64, i64)> = read!(self, |db| {
            sqlx::query_as(
                "SELECT key, transitions FROM datasets WHERE run_key = $1 AND kind = $2 ORDER BY key",
            )
            .bind(run_key)
            .bind(kind.as_str())
            .fetch_all(db)
            .await?
        });
        Ok(DatasetSelection {
            keys: rows.iter().map(|&(key, _)| key).collect(),
            transitions: rows.iter().map(|&(_, n)| n.max(0) as u64).sum(),
        })
    }

    /// Up to `limit` transitions of dataset `dataset_key` after its row `after` (0: from the
    /// first), in upload order, each with its row id: one page of a dataset read in pages.
    pub async fn dataset_page(
        &self,
        dataset_key: i64,
        space: &ActionSpace,
        after: i64,
        limit: u32,
    ) -> Result<Vec<(i64, Transition)>, StoreError> {
        read!(self, bulk, |db| {
            let rows = sqlx::query(
                "SELECT id, episode, t, observation, action, simulator_state FROM dataset_rows
             WHERE dataset_key = $1 AND id > $2 ORDER BY id LIMIT $3",
            )
            .bind(dataset_key)
            .bind(after)
            .bind(i64::from(limit))
            .fetch_all(db)
            .await?;
            rows.iter()
                .map(|row| Ok((row.column("id")?, transition(row, space)?)))
                .collect()
        })
    }

    /// Up to `limit` of the steps collected under `iteration`'s policy (labeled or not) after
    /// step `after` (0: from the first), in id order: the learner's side of the reward's loss,
    /// and MM's resets, read in pages.
    pub async fn iteration_states_after(
        &self,
        run_key: i64,
        iteration: u32,
        after: i64,
        limit: u32,
    ) -> Result<Vec<StateRow>, StoreError> {
        read!(self, |db| {
            let rows = sqlx::query(
                "SELECT id, t, observation, simulator_state FROM steps
             WHERE run_key = $1 AND id > $2 AND iteration = $3 ORDER BY id LIMIT $4",
            )
            .bind(run_key)
            .bind(after)
            .bind(i64::from(iteration))
            .bind(i64::from(limit))
            .fetch_all(db)
            .await?;
            rows.iter()
                .map(|row| {
                    let observation: Vec<u8> = row.column("observation")?;
                    let state: Option<Vec<u8>> = row.column("simulator_state")?;
                    Ok(StateRow {
                        id: row.column("id")?,
                        t: row.small("t")?,
                        observation: super::codec::decode_observation(&observation)
                            .ok_or_else(|| StoreError::Corrupt("a step observation".into()))?,
                        simulator_state: state.as_deref().and_then(decode_f32s).unwrap_or_default(),
                    })
                })
                .collect()
        })
    }

    pub async fn save_discriminator(
        &self,
        run_key: i64,
        stored: &StoredDiscriminator,
    ) -> Result<(), StoreError> {
        writing!(self, |conn| {
            sqlx::query(
                "INSERT INTO discriminators (run_key, version, iteration, state, report, created_at_ms)
                 VALUES ($1, $2, $3, $4, $5, $6)",
            )
            .bind(run_key)
            .bind(i64::from(stored.version))
            .bind(i64::from(stored.iteration))
            .bind(&stored.state)
            .bind(&stored.report)
            .bind(stored.created_at_ms)
            .execute(&mut *conn)
            .await?;
        });
        Ok(())
    }

    /// What every stored discriminator version of a run measured, oldest first: its version,
    /// iteration and report, without the reward itself.
    pub async fn discriminator_reports(
        &self,
        run_key: i64,
    ) -> Result<Vec<StoredReport>, StoreError> {
        read!(self, |db| {
            let rows = sqlx::query(
                "SELECT version, iteration, report FROM discriminators
             WHERE run_key = $1 ORDER BY version",
            )
            .bind(run_key)
            .fetch_all(db)
            .await?;
            rows.iter()
                .map(|row| {
                    Ok(StoredReport {
                        version: row.small("version")?,
                        iteration: row.small("iteration")?,
                        report: row.column("report")?,
                    })
                })
                .collect()
        })
    }

    /// One stored discriminator version of a run; `None` when it has none of that number.
    pub async fn discriminator(
        &self,
        run_key: i64,
        version: u32,
    ) -> Result<Option<StoredDiscriminator>, StoreError> {
        read!(self, |db| {
            let row = sqlx::query(
                "SELECT version, iteration, state, report, created_at_ms FROM discriminators
                 WHERE run_key = $1 AND version = $2",
            )
            .bind(run_key)
            .bind(i64::from(version))
            .fetch_optional(db)
            .await?;
            row.as_ref().map(stored_discriminator).transpose()
        })
    }
}

fn stored_discriminator(row: &impl Columns) -> Result<StoredDiscriminator, StoreError> {
    Ok(StoredDiscriminator {
        version: row.small("version")?,
        iteration: row.small("iteration")?,
        state: row.column("state")?,
        report: row.column("report")?,
        created_at_ms: row.column("created_at_ms")?,
    })
}
