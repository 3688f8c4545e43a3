//! The group commit of step batches, through the store on a real SQLite file: many sessions
//! appending at once are committed in shared transactions, and each batch still behaves as if
//! it had been committed alone. Its rows, cursor and counters are all there or none, a label
//! budget holds exactly across the batches of one transaction, and a refused batch takes
//! nothing of the others with it.

use std::collections::HashSet;

use sqlx::Row;

use crate::common::*;
use apprentice::domain::step::BatchDigest;
use apprentice::domain::{Action, RunSpec, Step};
use apprentice::learn::model::Policy;
use apprentice::learn::{FeatureMap, LinearPolicy};
use apprentice::proto as pb;
use apprentice::store::{AppendOutcome, Durability, NewBatch, Store, StoreError};

/// A store in `dir` with one continuous run of `spec` and `sessions` sessions of it.
async fn store_with_sessions(
    dir: &std::path::Path,
    spec: pb::RunSpec,
    sessions: usize,
) -> (Store, i64, Vec<i64>) {
    let store = Store::open(dir, Durability::Normal).await.unwrap();
    let spec = RunSpec::try_from(spec).unwrap();
    let map = FeatureMap::new(&spec.feature_map, spec.observation_dim as usize).unwrap();
    let policy = Policy::linear(LinearPolicy::initial(map, spec.action_space.clone()));
    let run = store.create_run("group", &spec, 0, &policy).await.unwrap();
    let mut keys = Vec::new();
    for s in 0..sessions {
        let session = store
            .open_session(run.key, &format!("session-{s}"), "test", 0)
            .await
            .unwrap();
        keys.push(session.key);
    }
    (store, run.key, keys)
}

/// Steps `from..from + n` of episode 1, labeled unless `unlabeled`; the observation tells the
/// session and the step apart.
fn steps(session: usize, from: u32, n: u32, unlabeled: bool) -> Vec<Step> {
    (from..from + n)
        .map(|t| {
            let observation = vec![session as f32, t as f32, 0.5];
            let label = linear_expert(&observation);
            let action = Action::Continuous(label.to_vec());
            Step {
                episode: 1,
                t,
                observation,
                executed_action: action.clone(),
                learner_action: None,
                expert_label: (!unlabeled).then_some(action),
                reward: 0.0,
                done: false,
                policy_version: 1,
                beta: 1.0,
                expert_executed: true,
                simulator_state: Vec::new(),
                aggregate: true,
                takeover: false,
                observation_bytes: false,
            }
        })
        .collect()
}

fn batch(session_key: i64, run_key: i64, sequence: u64, steps: Vec<Step>) -> NewBatch {
    NewBatch {
        run_key,
        session_key,
        sequence,
        digest: BatchDigest::of(&steps),
        steps,
        uncertainty: Vec::new(),
        label_budget: None,
        now_ms: 0,
    }
}

async fn db(store: &Store) -> sqlx::SqlitePool {
    sqlx::sqlite::SqlitePoolOptions::new()
        .connect_with(sqlx::sqlite::SqliteConnectOptions::new().filename(store.path()))
        .await
        .unwrap()
}

/// 16 sessions append 12 batches each, all at once: every row is stored once, a batch's rows
/// have consecutive ids ending at the id its answer names, and each session's cursor and
/// the run's counters add up.
#[tokio::test]
async fn concurrent_sessions_store_every_batch_once_with_its_ids_and_counters() {
    let dir = tempfile::tempdir().unwrap();
    let (store, run_key, sessions) =
        store_with_sessions(dir.path(), continuous_spec(3, 10_000, 1), 16).await;
    let mut tasks = tokio::task::JoinSet::new();
    for (s, &session_key) in sessions.iter().enumerate() {
        let store = store.clone();
        tasks.spawn(async move {
            let mut answers = Vec::new();
            for k in 0..12u32 {
                let n = 1 + (k * 7 + s as u32) % 40;
                let from = (0..k).map(|j| 1 + (j * 7 + s as u32) % 40).sum();
                let outcome = store
                    .append_batch(batch(
                        session_key,
                        run_key,
                        u64::from(k) + 1,
                        steps(s, from, n, k % 3 == 0),
                    ))
                    .await
                    .unwrap();
                answers.push((n, outcome));
            }
            (s, answers)
        });
    }
    let pool = db(&store).await;
    let mut total = 0u64;
    let mut ids_seen = HashSet::new();
    while let Some(joined) = tasks.join_next().await {
        let (s, answers) = joined.unwrap();
        for (n, outcome) in answers {
            let AppendOutcome::Committed {
                steps,
                last_step_id,
                ..
            } = outcome
            else {
                panic!("session {s}: a first send was answered as a duplicate");
            };
            assert_eq!(steps.len() as u32, n);
            total += u64::from(n);
            for (k, step) in steps.iter().enumerate() {
                let id = last_step_id - n as i64 + 1 + k as i64;
                assert!(ids_seen.insert(id), "id {id} answered twice");
                let row = sqlx::query("SELECT t, observation, session_key FROM steps WHERE id = ?")
                    .bind(id)
                    .fetch_one(&pool)
                    .await
                    .unwrap();
                assert_eq!(row.get::<i64, _>("t"), i64::from(step.t), "row {id}");
                assert_eq!(row.get::<i64, _>("session_key"), sessions[s], "row {id}");
                let observation: Vec<u8> = row.get("observation");
                assert_eq!(&observation[..4], &(s as f32).to_le_bytes(), "row {id}");
            }
        }
    }
    assert_eq!(store.count_steps(run_key).await.unwrap(), total);
    let stats = store.iteration_stats(run_key).await.unwrap();
    assert_eq!(stats.iter().map(|s| s.steps).sum::<u64>(), total);
    let requests: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM label_requests")
        .fetch_one(&pool)
        .await
        .unwrap();
    let unlabeled: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE expert_label IS NULL")
            .fetch_one(&pool)
            .await
            .unwrap();
    assert!(unlabeled > 0);
    assert_eq!(requests, unlabeled, "every unlabeled step has its request");
    let orphans: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM label_requests r JOIN steps s ON s.id = r.step_id
         WHERE s.expert_label IS NOT NULL",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(orphans, 0, "requests point at the unlabeled steps");
    for &session_key in &sessions {
        let row = store.session_by_key(session_key).await.unwrap().unwrap();
        assert_eq!(row.last_sequence, 12);
    }
    let per_session: Vec<i64> = sqlx::query_scalar("SELECT steps FROM sessions ORDER BY key")
        .fetch_all(&pool)
        .await
        .unwrap();
    assert_eq!(per_session.iter().sum::<i64>() as u64, total);
}

/// A budget of 100 labels an iteration, and 8 sessions sending 60 labeled steps each at once:
/// exactly 100 labels are aggregated, whichever batches shared a transaction, and the steps
/// past the budget are stored without their label and outside the dataset.
#[tokio::test]
async fn a_label_budget_holds_exactly_across_the_batches_of_a_group() {
    let dir = tempfile::tempdir().unwrap();
    let (store, run_key, sessions) =
        store_with_sessions(dir.path(), continuous_spec(3, 10_000, 1), 8).await;
    let mut tasks = tokio::task::JoinSet::new();
    for (s, &session_key) in sessions.iter().enumerate() {
        let store = store.clone();
        tasks.spawn(async move {
            let mut kept = 0;
            for k in 0..6u32 {
                let mut next = batch(
                    session_key,
                    run_key,
                    u64::from(k) + 1,
                    steps(s, k * 10, 10, false),
                );
                next.label_budget = Some(100);
                match store.append_batch(next).await.unwrap() {
                    AppendOutcome::Committed { steps, .. } => {
                        kept += steps.iter().filter(|s| s.expert_label.is_some()).count();
                        assert!(steps
                            .iter()
                            .all(|s| s.expert_label.is_some() == s.aggregate));
                    }
                    AppendOutcome::Duplicate => panic!("a first send answered as a duplicate"),
                }
            }
            kept
        });
    }
    let mut kept = 0;
    while let Some(joined) = tasks.join_next().await {
        kept += joined.unwrap();
    }
    assert_eq!(kept, 100, "the answers keep exactly the budget's labels");
    let stats = store.iteration_stats(run_key).await.unwrap();
    let labeled: u64 = stats.iter().map(|s| s.labeled_steps).sum();
    let aggregated: u64 = stats.iter().map(|s| s.aggregated).sum();
    assert_eq!((labeled, aggregated), (100, 100));
    let pool = db(&store).await;
    let stored: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE expert_label IS NOT NULL")
            .fetch_one(&pool)
            .await
            .unwrap();
    assert_eq!(stored, 100);
    assert_eq!(store.count_steps(run_key).await.unwrap(), 480);
}

/// While other sessions stream, one session skips a sequence, one resends a committed batch
/// with other steps, and one resends the same batch twice at once. The refused batches store
/// nothing and say why; the resend is answered as a duplicate; everyone else's steps are in.
#[tokio::test]
async fn a_refused_batch_takes_nothing_of_the_others_in_its_group() {
    let dir = tempfile::tempdir().unwrap();
    let (store, run_key, sessions) =
        store_with_sessions(dir.path(), continuous_spec(3, 10_000, 1), 6).await;
    let (gap, changed, twice) = (sessions[0], sessions[1], sessions[2]);
    for &key in &[gap, changed, twice] {
        let first = batch(key, run_key, 1, steps(0, 0, 5, false));
        store.append_batch(first).await.unwrap();
    }
    let mut tasks = tokio::task::JoinSet::new();
    for (s, &session_key) in sessions.iter().enumerate().skip(3) {
        let store = store.clone();
        tasks.spawn(async move {
            for k in 0..10u32 {
                let next = batch(
                    session_key,
                    run_key,
                    u64::from(k) + 1,
                    steps(s, k * 20, 20, false),
                );
                store.append_batch(next).await.unwrap();
            }
            Ok::<_, StoreError>(None)
        });
    }
    let spawn_one = |tasks: &mut tokio::task::JoinSet<_>, next: NewBatch| {
        let store = store.clone();
        tasks.spawn(async move { store.append_batch(next).await.map(Some) });
    };
    spawn_one(&mut tasks, batch(gap, run_key, 3, steps(0, 5, 5, false)));
    spawn_one(
        &mut tasks,
        batch(changed, run_key, 1, steps(9, 0, 5, false)),
    );
    spawn_one(&mut tasks, batch(twice, run_key, 1, steps(0, 0, 5, false)));
    spawn_one(&mut tasks, batch(twice, run_key, 1, steps(0, 0, 5, false)));
    let mut refused = Vec::new();
    let mut duplicates = 0;
    while let Some(joined) = tasks.join_next().await {
        match joined.unwrap() {
            Err(StoreError::Order(field)) => refused.push(field.to_string()),
            Err(other) => panic!("unexpected error {other}"),
            Ok(Some(AppendOutcome::Duplicate)) => duplicates += 1,
            Ok(Some(AppendOutcome::Committed { .. })) => panic!("a bad batch was committed"),
            Ok(None) => {}
        }
    }
    refused.sort();
    assert_eq!(refused.len(), 2, "{refused:?}");
    assert!(
        refused
            .iter()
            .any(|e| e.contains("sequence") && e.contains("expected 2")),
        "{refused:?}"
    );
    assert!(
        refused
            .iter()
            .any(|e| e.contains("committed before with other steps")),
        "{refused:?}"
    );
    assert_eq!(duplicates, 2);
    assert_eq!(store.count_steps(run_key).await.unwrap(), 3 * 5 + 3 * 200);
    for &key in &[gap, changed, twice] {
        assert_eq!(
            store
                .session_by_key(key)
                .await
                .unwrap()
                .unwrap()
                .last_sequence,
            1
        );
    }
    let stats = store.iteration_stats(run_key).await.unwrap();
    assert_eq!(stats.iter().map(|s| s.steps).sum::<u64>(), 615);
}
