//! Policy versions on disk: a run whose versions were written as JSON (the format before
//! migration 0009) restores with the same policies and keeps training, and a run with random
//! Fourier features stores its frequency matrix once, not once per version and member.

use std::path::Path;

use sqlx::sqlite::{SqliteConnectOptions, SqlitePool, SqlitePoolOptions};
use sqlx::Row;

use crate::common::*;
use apprentice::learn::model::Policy;
use apprentice::proto as pb;
use apprentice::store::{Durability, Store, DATABASE_FILE};

/// A discrete run of the logistic learner on random Fourier features, fitting a bootstrapped
/// ensemble of `members` after every `quota` labeled steps.
fn rff_spec(observation_dim: u32, features: u32, members: u32, quota: u32) -> pb::RunSpec {
    let mut spec = discrete_spec(observation_dim, 4);
    spec.name = "stored-policies".into();
    spec.learner = Some(pb::Learner {
        kind: Some(pb::learner::Kind::Logistic(pb::LogisticLearner {
            l2: Some(1e-2),
            epochs: 20,
            ..Default::default()
        })),
    });
    spec.feature_map = Some(pb::FeatureMapSpec {
        kind: Some(pb::feature_map_spec::Kind::RandomFourier(
            pb::RandomFourierSpec {
                features,
                bandwidth: 1.0,
                seed: 11,
            },
        )),
    });
    spec.quota = Some(pb::Quota {
        episodes: 0,
        steps: quota,
    });
    spec.iterations = 5;
    spec.ensemble = members;
    spec
}

/// `n` labeled steps of one episode from `t0`: the expert picks the action from the sign of
/// the first two values.
fn discrete_steps(episode: u64, t0: u32, n: u32, dim: u32, version: u32) -> Vec<pb::Step> {
    (t0..t0 + n)
        .map(|t| {
            let observation: Vec<f32> = (0..dim)
                .map(|j| (((t * 7 + j * 13) % 17) as f32 / 8.5 - 1.0) * 0.8)
                .collect();
            let label = u32::from(observation[0] > 0.0) * 2 + u32::from(observation[1] > 0.0);
            let action = pb::Action {
                values: Vec::new(),
                index: label,
                ..Default::default()
            };
            pb::Step {
                episode,
                t,
                observation,
                executed_action: Some(action.clone()),
                learner_action: Some(action.clone()),
                expert_label: Some(action),
                reward: 1.0,
                policy_version: version,
                beta: 1.0,
                expert_executed: true,
                ..Default::default()
            }
        })
        .collect()
}

/// Streams `n` steps for the current iteration and waits for the version they fit.
async fn fit_once(app: &TestApp, run_id: &str, session: &str, sequence: u64, dim: u32) -> u32 {
    let version = get_run(app, run_id).await.policy_version;
    let steps = discrete_steps(1, (sequence as u32 - 1) * 20, 20, dim, version);
    let replies = stream(app, vec![batch(session, sequence, steps)]).await;
    assert!(replies[0].is_ok(), "{:?}", replies[0]);
    wait_for_version(app, run_id, version).await.version
}

async fn get_version(app: &TestApp, run_id: &str, version: u32) -> pb::Policy {
    app.policies()
        .get_policy(pb::GetPolicyRequest {
            run_id: run_id.to_string(),
            known_version: 0,
            version,
        })
        .await
        .expect("get policy")
        .into_inner()
        .policy
        .expect("weights")
}

async fn act(app: &TestApp, run_id: &str, version: u32, observations: &[f32]) -> Vec<u32> {
    let response = app
        .policies()
        .act(pb::ActRequest {
            run_id: run_id.to_string(),
            version,
            observations: observations.to_vec(),
            ..Default::default()
        })
        .await
        .expect("act")
        .into_inner();
    response.actions.iter().map(|a| a.index).collect()
}

/// A connection of the test's own to the server's database file.
async fn database(dir: &Path) -> SqlitePool {
    let options = SqliteConnectOptions::new().filename(dir.join(DATABASE_FILE));
    SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(options)
        .await
        .expect("the database opens")
}

/// Rewrites the versions of a stopped server's database the way servers before migration 0009
/// stored them: `policies` in its old shape with every policy as JSON, no `feature_maps`, and
/// migration 0009 not applied, so the next start runs it on this data.
async fn write_in_the_json_format(dir: &Path, run_key: i64, versions: u32) {
    let store = Store::open(dir, Durability::Normal)
        .await
        .expect("the store opens");
    let mut json = Vec::new();
    for version in 1..=versions {
        let (_, policy) = store
            .policy(run_key, version)
            .await
            .expect("readable")
            .expect("stored");
        json.push(serde_json::to_string(&policy).expect("serializable"));
    }
    store.close().await;
    let pool = database(dir).await;
    let mut tx = pool.begin().await.expect("a transaction");
    // The table exactly as migration 0001 made it.
    sqlx::raw_sql(
        "CREATE TABLE policies_old (
            run_key                 INTEGER NOT NULL REFERENCES runs(key),
            version                 INTEGER NOT NULL,
            created_at_ms           INTEGER NOT NULL,
            trained_after_iteration INTEGER NOT NULL,
            beta                    REAL    NOT NULL,
            dataset_size            INTEGER NOT NULL,
            fit_seconds             REAL    NOT NULL,
            policy                  TEXT    NOT NULL,
            evaluation              TEXT,
            PRIMARY KEY (run_key, version)
        ) WITHOUT ROWID",
    )
    .execute(&mut *tx)
    .await
    .expect("the old table");
    for (version, json) in (1..).zip(json) {
        sqlx::query(
            "INSERT INTO policies_old SELECT run_key, version, created_at_ms, trained_after_iteration,
                    beta, dataset_size, fit_seconds, ?, evaluation
             FROM policies WHERE run_key = ? AND version = ?",
        )
        .bind(json)
        .bind(run_key)
        .bind(version)
        .execute(&mut *tx)
        .await
        .expect("an old row");
    }
    sqlx::raw_sql(
        "DROP TABLE policies;
         ALTER TABLE policies_old RENAME TO policies;
         DROP TABLE feature_maps;
         DELETE FROM _sqlx_migrations WHERE version = 9;",
    )
    .execute(&mut *tx)
    .await
    .expect("back to the old schema");
    tx.commit().await.expect("committed");
    let kinds: Vec<String> = sqlx::query_scalar("SELECT DISTINCT typeof(policy) FROM policies")
        .fetch_all(&pool)
        .await
        .expect("the kinds");
    assert_eq!(kinds, ["text"], "every version is JSON text now");
    pool.close().await;
}

#[tokio::test]
async fn a_run_stored_in_the_json_format_restores_with_the_same_policies() {
    if crate::common::on_postgres("a_run_stored_in_the_json_format_restores_with_the_same_policies")
    {
        return;
    }
    const DIM: u32 = 6;
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, rff_spec(DIM, 24, 3, 20)).await;
    let session = open_session(&app, &run.id).await;
    assert_eq!(
        fit_once(&app, &run.id, &session.session_id, 1, DIM).await,
        2
    );
    assert_eq!(
        fit_once(&app, &run.id, &session.session_id, 2, DIM).await,
        3
    );
    let probe: Vec<f32> = (0..4 * DIM).map(|k| (k as f32 * 0.37).sin()).collect();
    let before_run = get_run(&app, &run.id).await;
    let mut before = Vec::new();
    for version in 1..=3 {
        let policy = get_version(&app, &run.id, version).await;
        before.push((policy, act(&app, &run.id, version, &probe).await));
    }
    let run_key = app.server.service.runs.run(&run.id).expect("run").key;
    app.server.shutdown().await.expect("clean shutdown");

    write_in_the_json_format(dir.path(), run_key, 3).await;
    let app = spawn_app_in(dir.path(), 4096).await;
    let resumed = app
        .rollouts()
        .open_session(pb::OpenSessionRequest {
            run_id: run.id.clone(),
            worker: "test".into(),
            session_id: session.session_id.clone(),
        })
        .await
        .expect("the session resumes")
        .into_inner();
    assert_eq!(resumed.policy_version, 3);
    let mut after_run = get_run(&app, &run.id).await;
    assert!(after_run.last_worker_seen_ms >= before_run.last_worker_seen_ms);
    // The resumed session is a worker seen just now.
    after_run.last_worker_seen_ms = before_run.last_worker_seen_ms;
    assert_eq!(after_run, before_run);
    for (version, (policy, actions)) in (1..).zip(&before) {
        assert_eq!(&get_version(&app, &run.id, version).await, policy);
        assert_eq!(&act(&app, &run.id, version, &probe).await, actions);
    }
    // The migration kept the JSON rows as they were.
    let pool = database(dir.path()).await;
    let legacy: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM policies WHERE policy IS NULL AND policy_json IS NOT NULL",
    )
    .fetch_one(&pool)
    .await
    .expect("count");
    assert_eq!(legacy, 3);

    // The run goes on: its next version is stored in the binary form, next to the JSON ones.
    assert_eq!(
        fit_once(&app, &run.id, &session.session_id, 3, DIM).await,
        4
    );
    let row = sqlx::query(
        "SELECT typeof(policy) AS kind, policy_json IS NULL AS no_json FROM policies
         WHERE run_key = ? AND version = 4",
    )
    .bind(run_key)
    .fetch_one(&pool)
    .await
    .expect("version 4");
    assert_eq!(row.get::<String, _>("kind"), "blob");
    assert!(row.get::<bool, _>("no_json"));
    let v4 = Policy::try_from(get_version(&app, &run.id, 4).await).expect("a valid policy");
    let v3 = Policy::try_from(before[2].0.clone()).expect("a valid policy");
    assert_eq!(v4.parts.len(), 3);
    assert_eq!(
        linear_map(&v4),
        linear_map(&v3),
        "the same random Fourier map"
    );
    assert_eq!(&get_version(&app, &run.id, 2).await, &before[1].0);
    pool.close().await;
    app.server.shutdown().await.expect("clean shutdown");
}

fn linear_map(policy: &Policy) -> apprentice::learn::FeatureMap {
    match &policy.parts[0] {
        apprentice::learn::model::Part::Linear(p) => p.feature_map.clone(),
        other => panic!("a linear part, not {other:?}"),
    }
}

/// Bytes in each table for one run: (versions, Σ policy bytes, maps, Σ Ω bytes).
async fn stored_sizes(pool: &SqlitePool, run_key: i64) -> (i64, i64, i64, i64) {
    let (versions, policy_bytes): (i64, i64) =
        sqlx::query_as("SELECT COUNT(*), SUM(length(policy)) FROM policies WHERE run_key = ?")
            .bind(run_key)
            .fetch_one(pool)
            .await
            .expect("policy sizes");
    let (maps, omega_bytes): (i64, i64) = sqlx::query_as(
        "SELECT COUNT(*), COALESCE(SUM(length(omega)), 0) FROM feature_maps WHERE run_key = ?",
    )
    .bind(run_key)
    .fetch_one(pool)
    .await
    .expect("map sizes");
    (versions, policy_bytes, maps, omega_bytes)
}

#[tokio::test]
async fn a_random_fourier_matrix_is_stored_once_per_run() {
    if crate::common::on_postgres("a_random_fourier_matrix_is_stored_once_per_run") {
        return;
    }
    // Logistic regression on 32 inputs, D = 512 (545 features), 4 classes, 5 members.
    const DIM: u32 = 32;
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, rff_spec(DIM, 512, 5, 20)).await;
    let session = open_session(&app, &run.id).await;
    for sequence in 1..=3 {
        fit_once(&app, &run.id, &session.session_id, sequence, DIM).await;
    }
    let run_key = app.server.service.runs.run(&run.id).expect("run").key;
    let pool = database(dir.path()).await;
    let (versions, policy_bytes, maps, omega_bytes) = stored_sizes(&pool, run_key).await;
    assert_eq!(versions, 4);
    assert_eq!(maps, 1, "one random Fourier map for the whole run");
    assert_eq!(omega_bytes, 512 * 32 * 8, "Ω once: 128 KiB");
    let newest = Policy::try_from(get_version(&app, &run.id, 4).await).expect("valid");
    let members = newest.parts.len() as i64;
    assert_eq!(members, 5);
    // Every version reads back whole, each part with the full Ω; it stores only its weights
    // (4 × 545 f64 per part), its input standardisation (a mean and a scale per input, from
    // the first fit on) and a few bytes of framing.
    let mut weights = 0;
    for version in 1..=4 {
        let policy = Policy::try_from(get_version(&app, &run.id, version).await).expect("valid");
        assert!(linear_map(&policy).same_basis(&linear_map(&newest)));
        let standardised = linear_map(&policy).standardization().is_some();
        assert_eq!(standardised, version > 1, "version {version}");
        weights += policy.parts.len() as i64
            * (4 * 545 + 2 * i64::from(DIM) * i64::from(standardised))
            * 8;
    }
    assert!(
        policy_bytes <= weights + versions * 256,
        "{policy_bytes} bytes for {versions} versions of {weights} bytes of weights in all"
    );
    let json = serde_json::to_string(&newest).expect("serializable").len() as i64;
    let newest_bytes: i64 =
        sqlx::query_scalar("SELECT length(policy) FROM policies WHERE run_key = ? AND version = 4")
            .bind(run_key)
            .fetch_one(&pool)
            .await
            .expect("the newest version's size");
    eprintln!(
        "RFF 512 x 32, {members} members: the newest version is {newest_bytes} bytes \
         (as JSON: {json}); the run's {versions} versions take {policy_bytes} bytes, and Ω \
         {omega_bytes} bytes once"
    );
    pool.close().await;
    app.server.shutdown().await.expect("clean shutdown");
}
