//! The plain-SQLite baseline of `bench ingest`: the same rows into the same schema (the
//! project's migrations), through rusqlite with one prepared single-row INSERT executed per
//! row, one transaction per batch. That is what Python's `sqlite3.executemany` does, without
//! the interpreter: the most a program that only stores the rows could do.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;

use super::setup::bench_spec;
use crate::domain::Step;
use crate::learn::{FeatureMap, LinearPolicy};
use crate::store::codec::{encode_action, encode_f32s, encode_observation};
use crate::store::{Durability, Store};

/// The seconds the plain inserts of `data` (one worker's steps per entry, of `obs_dim`
/// observations, in transactions of `batch` steps) took, into a fresh database in `dir`.
pub(super) async fn plain_sqlite(
    durability: Durability,
    obs_dim: u32,
    batch: usize,
    data: Vec<Vec<Step>>,
    total: f64,
    dir: &Path,
) -> anyhow::Result<f64> {
    // The schema, a run and its sessions, made by the store; then the store lets go of the file.
    let store = Store::open(dir, durability).await?;
    let spec = bench_spec(obs_dim);
    let map = FeatureMap::new(&spec.feature_map, obs_dim as usize)?;
    let policy =
        crate::learn::model::Policy::linear(LinearPolicy::initial(map, spec.action_space.clone()));
    let run = store.create_run("bench-plain", &spec, 0, &policy).await?;
    let mut sessions = Vec::new();
    for w in 0..data.len() {
        let session = store
            .open_session(run.key, &format!("plain-{w}"), "bench", 0, 0)
            .await?;
        sessions.push(session.key);
    }
    let path = store
        .path()
        .context("the plain-SQLite baseline needs the SQLite store")?
        .to_path_buf();
    store.close().await;
    let run_key = run.key;
    let seconds = tokio::task::spawn_blocking(move || {
        insert_rows(&path, durability, run_key, &sessions, &data, batch)
    })
    .await??;
    let stored = Store::open(dir, durability).await?;
    let count = stored.count_steps(run_key).await?;
    stored.close().await;
    anyhow::ensure!(
        count as f64 == total,
        "the plain insert stored {count} of {total} rows"
    );
    Ok(seconds)
}

fn insert_rows(
    path: &Path,
    durability: Durability,
    run_key: i64,
    sessions: &[i64],
    data: &[Vec<Step>],
    batch: usize,
) -> anyhow::Result<f64> {
    let mut conn =
        rusqlite::Connection::open(path).with_context(|| format!("opening {}", path.display()))?;
    let synchronous = match durability {
        Durability::Normal => "NORMAL",
        Durability::Full => "FULL",
    };
    conn.execute_batch(&format!(
        "PRAGMA journal_mode = WAL; PRAGMA synchronous = {synchronous}; PRAGMA foreign_keys = ON;"
    ))?;
    let started = Instant::now();
    for (&session_key, steps) in sessions.iter().zip(data) {
        for chunk in steps.chunks(batch) {
            let tx = conn.transaction()?;
            {
                let mut insert = tx.prepare_cached(
                    "INSERT INTO steps (run_key, session_key, iteration, episode, t, observation, \
                     executed_action, learner_action, expert_label, reward, done, policy_version, \
                     beta, expert_executed, simulator_state, aggregated, takeover) \
                     VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                )?;
                for step in chunk {
                    insert.execute(rusqlite::params![
                        run_key,
                        session_key,
                        step.policy_version,
                        step.episode as i64,
                        step.t,
                        encode_observation(&step.observation, step.observation_bytes),
                        encode_action(&step.executed_action),
                        step.learner_action.as_ref().map(encode_action),
                        step.expert_label.as_ref().map(encode_action),
                        step.reward,
                        step.done,
                        step.policy_version,
                        step.beta,
                        step.expert_executed,
                        (!step.simulator_state.is_empty())
                            .then(|| encode_f32s(&step.simulator_state)),
                        step.aggregate,
                        step.takeover,
                    ])?;
                }
            }
            tx.commit()?;
        }
    }
    Ok(started.elapsed().as_secs_f64())
}
