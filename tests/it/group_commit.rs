//! The group commit of step batches, through the store on a real SQLite file: a group of many
//! sessions' batches is committed in one transaction, and each batch still behaves as if it
//! had been committed alone. Its rows, cursor and counters are all there or none, a label
//! budget holds exactly across the batches of one transaction, and a refused batch takes
//! nothing of the others with it.

use std::collections::HashSet;

use sqlx::Row;

use crate::common::*;
use apprentice::domain::step::BatchDigest;
use apprentice::domain::QueueOrder;
use apprentice::domain::{Action, RunSpec, Step};
use apprentice::learn::model::Policy;
use apprentice::learn::{FeatureMap, LinearPolicy};
use apprentice::proto as pb;
use apprentice::store::queue::{LabelItem, NewLease};
use apprentice::store::{AppendOutcome, Durability, EncodedBatch, NewBatch, Store, StoreError};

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
            .open_session(run.key, &format!("session-{s}"), "test", 0, 0)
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
                frame: None,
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
        cut: None,
        now_ms: 0,
    }
}

async fn db(store: &Store) -> sqlx::SqlitePool {
    sqlx::sqlite::SqlitePoolOptions::new()
        .connect_with(
            sqlx::sqlite::SqliteConnectOptions::new()
                .filename(store.path().expect("a SQLite store")),
        )
        .await
        .unwrap()
}

fn encoded(batches: Vec<NewBatch>) -> Vec<EncodedBatch> {
    batches.into_iter().map(EncodedBatch::new).collect()
}

/// The batch's steps and its last id, from a committed answer.
fn committed(answer: Result<AppendOutcome, StoreError>) -> (Vec<Step>, i64) {
    match answer {
        Ok(AppendOutcome::Committed {
            steps,
            last_step_id,
            ..
        }) => (steps, last_step_id),
        other => panic!("expected a commit, got {other:?}"),
    }
}

/// Two groups of 16 sessions' batches, three batches a session in each, interleaved (a
/// session's second batch of a group follows its first within the same transaction): every
/// row is stored once, a batch's rows have consecutive ids ending at the id its answer names,
/// unlabeled steps get their requests, and each session's cursor and the counters add up.
#[tokio::test]
async fn a_group_of_many_sessions_batches_stores_each_once_with_its_ids_and_counters() {
    if crate::common::on_postgres(
        "a_group_of_many_sessions_batches_stores_each_once_with_its_ids_and_counters",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (store, run_key, sessions) =
        store_with_sessions(dir.path(), continuous_spec(3, 10_000, 1), 16).await;
    let pool = db(&store).await;
    let mut next_t = vec![0u32; sessions.len()];
    let mut total = 0u64;
    let mut ids_seen = HashSet::new();
    for group in 0..2u64 {
        let mut batches = Vec::new();
        let mut made = Vec::new();
        for k in 0..3u64 {
            for (s, &session_key) in sessions.iter().enumerate() {
                let n = 1 + ((group * 3 + k) as u32 * 7 + s as u32) % 40;
                let sequence = group * 3 + k + 1;
                let unlabeled = (s + k as usize) % 3 == 0;
                batches.push(batch(
                    session_key,
                    run_key,
                    sequence,
                    steps(s, next_t[s], n, unlabeled),
                ));
                made.push((s, n));
                next_t[s] += n;
            }
        }
        let answers = store.commit_batches(encoded(batches)).await;
        assert_eq!(answers.len(), made.len());
        for ((s, n), answer) in made.into_iter().zip(answers) {
            let (steps, last_step_id) = committed(answer);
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
    let misplaced: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM label_requests r JOIN steps s ON s.id = r.step_id
         WHERE s.expert_label IS NOT NULL",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(misplaced, 0, "requests point at the unlabeled steps");
    for (s, &session_key) in sessions.iter().enumerate() {
        let row = store.session_by_key(session_key).await.unwrap().unwrap();
        assert_eq!(row.last_sequence, 6);
        let steps: i64 = sqlx::query_scalar("SELECT steps FROM sessions WHERE key = ?")
            .bind(session_key)
            .fetch_one(&pool)
            .await
            .unwrap();
        assert_eq!(steps as u32, next_t[s], "session {s}'s step count");
    }
    // A session's next batch after the groups continues from where its last one ended.
    let gap = store
        .append_batch(batch(
            sessions[0],
            run_key,
            7,
            steps(0, next_t[0] - 1, 1, false),
        ))
        .await;
    assert!(matches!(gap, Err(StoreError::Order(_))), "{gap:?}");
}

/// A budget of 100 labels an iteration, and 8 sessions sending 60 labeled steps each in two
/// groups: exactly 100 labels are aggregated, counted across the batches of one transaction
/// and across groups, and the steps past the budget are stored without their label and
/// outside the dataset.
#[tokio::test]
async fn a_label_budget_holds_exactly_across_the_batches_of_a_group() {
    if crate::common::on_postgres("a_label_budget_holds_exactly_across_the_batches_of_a_group") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (store, run_key, sessions) =
        store_with_sessions(dir.path(), continuous_spec(3, 10_000, 1), 8).await;
    let mut kept = 0;
    for group in 0..2u32 {
        let mut batches = Vec::new();
        for k in 0..3u32 {
            for (s, &session_key) in sessions.iter().enumerate() {
                let index = group * 3 + k;
                let mut next = batch(
                    session_key,
                    run_key,
                    u64::from(index) + 1,
                    steps(s, index * 10, 10, false),
                );
                next.label_budget = Some(100);
                batches.push(next);
            }
        }
        for answer in store.commit_batches(encoded(batches)).await {
            let (steps, _) = committed(answer);
            kept += steps.iter().filter(|s| s.expert_label.is_some()).count();
            assert!(steps
                .iter()
                .all(|s| s.expert_label.is_some() == s.aggregate));
        }
        if group == 0 {
            assert_eq!(
                kept, 100,
                "the first group of 240 labeled steps fills the budget"
            );
        }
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

/// One group holds good batches and bad ones: a skipped sequence, a resend of a committed
/// batch with other steps, the same new batch twice, a batch of a session that does not
/// exist. Each bad one is answered on its own (refused, or the second copy as a duplicate),
/// stores nothing, and takes nothing of the good ones with it.
#[tokio::test]
async fn a_refused_batch_takes_nothing_of_the_others_in_its_group() {
    if crate::common::on_postgres("a_refused_batch_takes_nothing_of_the_others_in_its_group") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (store, run_key, sessions) =
        store_with_sessions(dir.path(), continuous_spec(3, 10_000, 1), 5).await;
    for &key in &sessions[..3] {
        store
            .append_batch(batch(key, run_key, 1, steps(0, 0, 5, false)))
            .await
            .unwrap();
    }
    let group = vec![
        batch(sessions[3], run_key, 1, steps(3, 0, 20, false)),
        batch(sessions[0], run_key, 3, steps(0, 5, 5, false)),
        batch(sessions[1], run_key, 1, steps(9, 0, 5, false)),
        batch(sessions[2], run_key, 2, steps(0, 5, 5, false)),
        batch(sessions[2], run_key, 2, steps(0, 5, 5, false)),
        batch(sessions[2], run_key, 2, steps(7, 5, 5, false)),
        batch(987_654, run_key, 1, steps(0, 0, 5, false)),
        batch(sessions[4], run_key, 1, steps(4, 0, 20, false)),
        batch(sessions[3], run_key, 2, steps(3, 20, 20, false)),
    ];
    let answers = store.commit_batches(encoded(group)).await;
    let order_error = |answer: &Result<AppendOutcome, StoreError>| match answer {
        Err(StoreError::Order(field)) => field.to_string(),
        other => panic!("expected an order error, got {other:?}"),
    };
    assert_eq!(committed(answers[0].clone_ok()).0.len(), 20);
    assert!(
        order_error(&answers[1]).contains("expected 2"),
        "{:?}",
        answers[1]
    );
    assert!(order_error(&answers[2]).contains("committed before with other steps"));
    assert_eq!(committed(answers[3].clone_ok()).0.len(), 5);
    assert!(
        matches!(answers[4], Ok(AppendOutcome::Duplicate)),
        "{:?}",
        answers[4]
    );
    assert!(order_error(&answers[5]).contains("committed before with other steps"));
    assert!(
        matches!(answers[6], Err(StoreError::UnknownSession(987_654))),
        "{:?}",
        answers[6]
    );
    assert_eq!(committed(answers[7].clone_ok()).0.len(), 20);
    assert_eq!(committed(answers[8].clone_ok()).0.len(), 20);
    assert_eq!(store.count_steps(run_key).await.unwrap(), 3 * 5 + 5 + 60);
    let sequences: Vec<u64> = {
        let mut v = Vec::new();
        for &key in &sessions {
            v.push(
                store
                    .session_by_key(key)
                    .await
                    .unwrap()
                    .unwrap()
                    .last_sequence,
            );
        }
        v
    };
    assert_eq!(sequences, vec![1, 1, 2, 2, 1]);
    let stats = store.iteration_stats(run_key).await.unwrap();
    assert_eq!(stats.iter().map(|s| s.steps).sum::<u64>(), 80);
}

/// A batch that passes the checks but cannot be stored (here: it names a run that does not
/// exist, which the rows' foreign key refuses) fails the group's transaction. The group is
/// then committed batch by batch: that batch fails alone, and the others are stored.
#[tokio::test]
async fn a_batch_the_database_refuses_fails_alone_and_the_rest_of_its_group_commits() {
    if crate::common::on_postgres(
        "a_batch_the_database_refuses_fails_alone_and_the_rest_of_its_group_commits",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (store, run_key, sessions) =
        store_with_sessions(dir.path(), continuous_spec(3, 10_000, 1), 3).await;
    let group = vec![
        batch(sessions[0], run_key, 1, steps(0, 0, 30, true)),
        batch(sessions[1], run_key + 1_000, 1, steps(1, 0, 30, false)),
        batch(sessions[2], run_key, 1, steps(2, 0, 30, false)),
    ];
    let answers = store.commit_batches(encoded(group)).await;
    assert_eq!(committed(answers[0].clone_ok()).0.len(), 30);
    assert!(
        matches!(answers[1], Err(StoreError::Sql(_))),
        "{:?}",
        answers[1]
    );
    assert_eq!(committed(answers[2].clone_ok()).0.len(), 30);
    assert_eq!(store.count_steps(run_key).await.unwrap(), 60);
    let pool = db(&store).await;
    let requests: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM label_requests")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(
        requests, 30,
        "the unlabeled batch's requests were stored with it"
    );
    let cursor = store.session_by_key(sessions[1]).await.unwrap().unwrap();
    assert_eq!(cursor.last_sequence, 0, "the refused batch moved nothing");
}

/// Labels leased and submitted through the store's other writer (sqlx, whose submission
/// reads the lease before it writes) while groups of unlabeled batches commit on the writer
/// thread: every lease and every submission goes through, none turned away with a busy
/// database, and every label lands on its step.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn labels_submitted_while_groups_commit_are_never_turned_away_busy() {
    if crate::common::on_postgres("labels_submitted_while_groups_commit_are_never_turned_away_busy")
    {
        return;
    }
    const GROUPS: u64 = 40;
    const STEPS: u32 = 50;
    let dir = tempfile::tempdir().unwrap();
    let (store, run_key, sessions) =
        store_with_sessions(dir.path(), continuous_spec(3, 1_000_000, 1), 4).await;
    let ingest = {
        let (store, sessions) = (store.clone(), sessions.clone());
        tokio::spawn(async move {
            for g in 0..GROUPS {
                let batches = sessions
                    .iter()
                    .enumerate()
                    .map(|(s, &key)| {
                        batch(key, run_key, g + 1, steps(s, g as u32 * STEPS, STEPS, true))
                    })
                    .collect();
                for answer in store.commit_batches(encoded(batches)).await {
                    committed(answer);
                }
            }
        })
    };
    let label = apprentice::store::codec::encode_action(&Action::Continuous(vec![0.5, 0.5]));
    let (mut labeled, mut submissions) = (0u64, 0u32);
    for round in 0.. {
        let ingest_done = ingest.is_finished();
        let lease_id = format!("lease-{round}");
        let lease = NewLease {
            lease_id: &lease_id,
            labeler: "labeler",
            max: 64,
            now_ms: 0,
            expires_at_ms: i64::MAX,
            order: QueueOrder::OldestFirst,
            budget_per_iteration: None,
        };
        let leased = store
            .lease(run_key, &lease)
            .await
            .expect("a lease while groups commit");
        if leased.is_empty() {
            if ingest_done {
                break;
            }
            tokio::task::yield_now().await;
            continue;
        }
        let items: Vec<LabelItem> = leased
            .iter()
            .map(|r| LabelItem {
                step_id: r.step_id,
                label: label.clone(),
                allow_override: false,
            })
            .collect();
        let outcome = store
            .submit_labels(run_key, Some(&lease_id), "labeler", &items, 0)
            .await
            .expect("a submission while groups commit");
        labeled += u64::from(outcome.accepted);
        submissions += 1;
    }
    ingest.await.unwrap();
    let total = GROUPS * sessions.len() as u64 * u64::from(STEPS);
    assert_eq!(labeled, total, "every step was leased and labeled once");
    assert!(submissions > 1, "the labels came in several submissions");
    let pool = db(&store).await;
    let stored: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM steps WHERE expert_label IS NOT NULL")
            .fetch_one(&pool)
            .await
            .unwrap();
    assert_eq!(stored as u64, total);
}

/// Answers are not `Clone` (a database error is not); tests look at the committed ones.
trait CloneOk {
    fn clone_ok(&self) -> Result<AppendOutcome, StoreError>;
}

impl CloneOk for Result<AppendOutcome, StoreError> {
    fn clone_ok(&self) -> Result<AppendOutcome, StoreError> {
        match self {
            Ok(outcome) => Ok(outcome.clone()),
            Err(err) => Err(StoreError::Corrupt(err.to_string())),
        }
    }
}
