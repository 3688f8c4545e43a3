//! The rollout path against a real server: a DAgger iteration from steps to a new policy
//! version, resends, and every kind of bad input.

use crate::common::*;
use apprentice::proto as pb;
use tonic::Code;

const DIM: u32 = 3;

#[tokio::test]
async fn a_dagger_iteration_turns_committed_labels_into_a_new_policy_version() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 60, 2)).await;
    assert_eq!((run.iteration, run.policy_version), (1, 1));
    assert_eq!(
        run.beta, 1.0,
        "beta_1 = 1 under the first-then-zero schedule"
    );

    let session = open_session(&app, &run.id).await;
    assert_eq!(session.policy_version, 1);
    assert_eq!(session.beta, 1.0);
    let replies = stream(
        &app,
        vec![
            batch(&session.session_id, 1, steps(1, 0, 30, DIM, 1)),
            batch(&session.session_id, 2, steps(1, 30, 30, DIM, 1)),
        ],
    )
    .await;
    let acks: Vec<pb::BatchAck> = replies.into_iter().map(|r| r.expect("acked")).collect();
    assert_eq!(acks[0].sequence, 1);
    assert_eq!(acks[0].committed_steps, 30);
    assert!(acks[0].collecting, "30 of 60 labels: still collecting");
    assert_eq!(acks[1].committed_steps, 30);
    assert!(!acks[1].collecting, "the quota of 60 labels is met");

    let update = wait_for_version(&app, &run.id, 1).await;
    assert_eq!(update.version, 2);
    assert_eq!(update.iteration, 2);
    assert_eq!(
        update.beta, 0.0,
        "beta_2 = 0 under the first-then-zero schedule"
    );
    let policy = update.policy.expect("weights were asked for");
    assert_eq!(policy.dataset_size, 60);
    assert_eq!((policy.outputs, policy.features), (2, DIM + 1));

    // The refit policy reproduces the (linear) expert on a state it never saw.
    let probe = vec![0.1f32, -0.2, 0.3];
    let acted = act_newest(&app, &run.id, &probe).await;
    assert_eq!(acted.version, 2);
    let expected = linear_expert(&probe);
    assert_eq!(
        acted.actions[0].values.len(),
        expected.len(),
        "act gave {:?}, the expert {expected:?}",
        acted.actions[0].values
    );
    for (got, want) in acted.actions[0].values.iter().zip(expected) {
        assert!(
            (got - want).abs() < 1e-3,
            "act gave {got}, the expert {want}"
        );
    }

    // A client holding the newest version gets nothing heavy.
    let unchanged = app
        .policies()
        .get_policy(pb::GetPolicyRequest {
            run_id: run.id.clone(),
            known_version: 2,
            version: 0,
        })
        .await
        .expect("get policy")
        .into_inner();
    assert!(unchanged.unchanged);
    assert!(unchanged.policy.is_none());

    let run = get_run(&app, &run.id).await;
    assert_eq!(run.steps, 60);
    assert_eq!(run.iterations.len(), 1);
    assert_eq!(run.iterations[0].dataset_size, 60);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_resent_batch_is_acknowledged_and_stored_once() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 1000, 1)).await;
    let session = open_session(&app, &run.id).await;
    let first = batch(&session.session_id, 1, steps(1, 0, 20, DIM, 1));

    let replies = stream(&app, vec![first.clone(), first.clone()]).await;
    let acks: Vec<_> = replies.into_iter().map(|r| r.expect("acked")).collect();
    assert!(!acks[0].duplicate);
    assert_eq!(acks[0].committed_steps, 20);
    assert!(acks[1].duplicate, "the same sequence again is a resend");
    assert_eq!(acks[1].committed_steps, 0);

    // After a "reconnect": a new stream resends batch 1 (its ack was lost) and then batch 2.
    let resumed = app
        .rollouts()
        .open_session(pb::OpenSessionRequest {
            run_id: run.id.clone(),
            worker: "test".into(),
            session_id: session.session_id.clone(),
        })
        .await
        .expect("resume")
        .into_inner();
    assert_eq!(resumed.session_id, session.session_id);
    assert_eq!(
        resumed.last_sequence, 1,
        "the server says batch 1 is committed"
    );
    let second = batch(&session.session_id, 2, steps(1, 20, 20, DIM, 1));
    let replies = stream(&app, vec![first, second]).await;
    let acks: Vec<_> = replies.into_iter().map(|r| r.expect("acked")).collect();
    assert!(acks[0].duplicate);
    assert_eq!(acks[1].committed_steps, 20);

    assert_eq!(get_run(&app, &run.id).await.steps, 40);
    let handle = app.server.service.runs.run(&run.id).expect("run");
    assert_eq!(
        app.server
            .service
            .aggregate
            .count_steps(&handle)
            .await
            .expect("count"),
        40
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_sequence_resent_with_other_steps_is_refused_not_acked() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 1000, 1)).await;
    let session = open_session(&app, &run.id).await;
    let first = batch(&session.session_id, 1, steps(1, 0, 20, DIM, 1));
    let second = batch(&session.session_id, 2, steps(1, 20, 20, DIM, 1));
    let acks = stream(&app, vec![first.clone(), second.clone()]).await;
    assert!(acks.iter().all(|a| a.as_ref().is_ok_and(|a| !a.duplicate)));

    // Batch 1 again, one observation changed; then batch 2 again with a step less: both are
    // sequences reused for other steps, the older one and the last one.
    let mut altered = first.clone();
    altered.steps[7].observation[0] += 1.0;
    let mut shorter = second.clone();
    shorter.steps.pop();
    for changed in [altered, shorter] {
        let replies = stream(&app, vec![changed]).await;
        let status = replies[0]
            .as_ref()
            .expect_err("a changed resend is refused");
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
        assert!(status.message().starts_with("sequence:"), "{status:?}");
        assert!(status.message().contains("other steps"), "{status:?}");
    }
    // The true resends are still acked as duplicates, and nothing was stored twice.
    let replies = stream(&app, vec![first, second]).await;
    assert!(
        replies
            .iter()
            .all(|a| a.as_ref().is_ok_and(|a| a.duplicate)),
        "{replies:?}"
    );
    assert_eq!(get_run(&app, &run.id).await.steps, 40);
    app.server.shutdown().await.expect("clean shutdown");
}

/// Sends one batch on a fresh session and returns the status it failed with, checking that
/// nothing of the run was stored.
async fn rejected(app: &TestApp, run_id: &str, steps: Vec<pb::Step>) -> tonic::Status {
    let session = open_session(app, run_id).await;
    let before = get_run(app, run_id).await.steps;
    let mut replies = stream(app, vec![batch(&session.session_id, 1, steps)]).await;
    let status = replies.remove(0).expect_err("the batch is rejected");
    assert_eq!(
        get_run(app, run_id).await.steps,
        before,
        "nothing of a rejected batch is stored"
    );
    let handle = app.server.service.runs.run(run_id).expect("run");
    assert_eq!(
        app.server
            .service
            .aggregate
            .count_steps(&handle)
            .await
            .expect("count"),
        before,
        "the database holds no row of the rejected batch"
    );
    status
}

fn assert_status(status: &tonic::Status, code: Code, field: &str) {
    assert_eq!(status.code(), code, "{status:?}");
    assert!(
        status.message().contains(field),
        "the message {:?} should name {field}",
        status.message()
    );
}

#[tokio::test]
async fn bad_steps_are_refused_with_the_field_named_and_nothing_stored() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 64).await;
    let run = create_run(&app, continuous_spec(DIM, 1000, 1)).await;

    let mut wrong_dim = steps(1, 0, 3, DIM, 1);
    wrong_dim[1].observation.push(0.5);
    let status = rejected(&app, &run.id, wrong_dim).await;
    assert_status(&status, Code::InvalidArgument, "steps[1].observation");
    assert!(
        status.message().contains("observation_dim is 3"),
        "{}",
        status.message()
    );

    let mut nan = steps(1, 0, 3, DIM, 1);
    nan[0].observation[2] = f32::NAN;
    assert_status(
        &rejected(&app, &run.id, nan).await,
        Code::InvalidArgument,
        "steps[0].observation[2]",
    );

    let mut infinite = steps(1, 0, 3, DIM, 1);
    infinite[2].reward = f32::INFINITY;
    assert_status(
        &rejected(&app, &run.id, infinite).await,
        Code::InvalidArgument,
        "steps[2].reward",
    );

    let mut out_of_bounds = steps(1, 0, 3, DIM, 1);
    out_of_bounds[1].executed_action = Some(continuous(&[1.5, 0.5]));
    let status = rejected(&app, &run.id, out_of_bounds).await;
    assert_status(&status, Code::InvalidArgument, "steps[1].executed_action");
    assert!(
        status.message().contains("outside the bounds"),
        "{}",
        status.message()
    );

    let mut wrong_len = steps(1, 0, 3, DIM, 1);
    wrong_len[0].expert_label = Some(continuous(&[0.5]));
    assert_status(
        &rejected(&app, &run.id, wrong_len).await,
        Code::InvalidArgument,
        "steps[0].expert_label",
    );

    let mut future_version = steps(1, 0, 3, DIM, 1);
    future_version[0].policy_version = 9;
    assert_status(
        &rejected(&app, &run.id, future_version).await,
        Code::InvalidArgument,
        "steps[0].policy_version",
    );

    let status = rejected(&app, &run.id, steps(1, 0, 65, DIM, 1)).await;
    assert_status(&status, Code::InvalidArgument, "steps");
    assert!(
        status.message().contains("limit of 64"),
        "{}",
        status.message()
    );

    let mut backwards = steps(1, 0, 4, DIM, 1);
    backwards[2].t = 0;
    let status = rejected(&app, &run.id, backwards).await;
    assert_status(&status, Code::InvalidArgument, "steps[2].t");
    assert!(
        status.message().contains("goes backwards"),
        "{}",
        status.message()
    );

    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_t_going_backwards_across_batches_rejects_only_the_later_batch() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 1000, 1)).await;
    let session = open_session(&app, &run.id).await;
    let replies = stream(
        &app,
        vec![
            batch(&session.session_id, 1, steps(4, 10, 10, DIM, 1)),
            batch(&session.session_id, 2, steps(4, 15, 10, DIM, 1)),
        ],
    )
    .await;
    assert_eq!(
        replies[0]
            .as_ref()
            .expect("first batch acked")
            .committed_steps,
        10
    );
    assert_status(
        replies[1].as_ref().expect_err("rejected"),
        Code::InvalidArgument,
        "steps[0].t",
    );
    let mut earlier_episode = steps(3, 0, 5, DIM, 1);
    earlier_episode[0].done = false;
    let replies = stream(&app, vec![batch(&session.session_id, 2, earlier_episode)]).await;
    assert_status(
        replies[0].as_ref().expect_err("rejected"),
        Code::InvalidArgument,
        "steps[0].episode",
    );
    assert_eq!(get_run(&app, &run.id).await.steps, 10);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn discrete_indices_unknown_runs_and_unknown_sessions_are_refused() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, discrete_spec(DIM, 3)).await;
    let discrete = |index| pb::Action {
        values: vec![],
        index,
        ..Default::default()
    };
    let mut bad_index = steps(1, 0, 2, DIM, 1);
    for s in &mut bad_index {
        s.executed_action = Some(discrete(1));
        s.learner_action = Some(discrete(0));
        s.expert_label = Some(discrete(2));
    }
    bad_index[1].expert_label = Some(discrete(3));
    let status = rejected(&app, &run.id, bad_index).await;
    assert_status(&status, Code::InvalidArgument, "steps[1].expert_label");
    assert!(status.message().contains("index 3"), "{}", status.message());

    let unknown_run = app
        .rollouts()
        .open_session(pb::OpenSessionRequest {
            run_id: "run-missing".into(),
            worker: "test".into(),
            session_id: String::new(),
        })
        .await
        .expect_err("no such run");
    assert_status(&unknown_run, Code::NotFound, "run_id");

    let replies = stream(&app, vec![batch("ses-missing", 1, steps(1, 0, 2, DIM, 1))]).await;
    assert_status(
        replies[0].as_ref().expect_err("no such session"),
        Code::NotFound,
        "session_id",
    );

    let missing_run = app
        .runs()
        .get_run(pb::GetRunRequest {
            run_id: "run-missing".into(),
        })
        .await
        .expect_err("no such run");
    assert_status(&missing_run, Code::NotFound, "run_id");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn bad_run_specs_and_act_requests_name_the_field() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(DIM, 10, 1);
    spec.quota = Some(pb::Quota {
        episodes: 0,
        steps: 0,
    });
    let status = app
        .runs()
        .create_run(pb::CreateRunRequest {
            spec: Some(spec),
            if_absent: false,
        })
        .await
        .expect_err("no quota");
    assert_status(&status, Code::InvalidArgument, "spec.quota");

    let mut spec = continuous_spec(DIM, 10, 1);
    spec.environment = Some(pb::Environment {
        name: "track".into(),
        seed: 1,
        horizon: 0,
        image: 0,
    });
    let status = app
        .runs()
        .create_run(pb::CreateRunRequest {
            spec: Some(spec),
            if_absent: false,
        })
        .await
        .expect_err("the track observes more than 3 values");
    assert_status(&status, Code::InvalidArgument, "spec.observation_dim");

    let run = create_run(&app, continuous_spec(DIM, 10, 1)).await;
    let status = app
        .policies()
        .act(pb::ActRequest {
            run_id: run.id.clone(),
            version: 0,
            observations: vec![0.0; 4],
            ..Default::default()
        })
        .await
        .expect_err("4 is not a multiple of 3");
    assert_status(&status, Code::InvalidArgument, "observations");
    let acted = app
        .policies()
        .act(pb::ActRequest {
            run_id: run.id.clone(),
            version: 0,
            observations: vec![0.5; 6],
            ..Default::default()
        })
        .await
        .expect("two states")
        .into_inner();
    assert_eq!(acted.actions.len(), 2);
    assert_eq!(
        acted.actions[0].values,
        vec![0.0, 0.0],
        "the initial policy acts clip(0)"
    );
    let runs = app
        .runs()
        .list_runs(pb::ListRunsRequest::default())
        .await
        .expect("list")
        .into_inner()
        .runs;
    assert_eq!(runs.len(), 1, "rejected specs created nothing");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_skipped_sequence_number_is_refused() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 100_000, 1)).await;
    let session = open_session(&app, &run.id).await;
    let replies = stream(
        &app,
        vec![
            batch(&session.session_id, 1, steps(1, 0, 5, DIM, 1)),
            batch(&session.session_id, 3, steps(1, 5, 5, DIM, 1)),
        ],
    )
    .await;
    assert!(replies[0].is_ok());
    let status = replies[1].as_ref().expect_err("3 after 1 skips 2");
    assert_status(status, Code::InvalidArgument, "sequence");
    assert!(
        status.message().contains("expected 2"),
        "{}",
        status.message()
    );
    assert_eq!(get_run(&app, &run.id).await.steps, 5);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn batches_larger_than_one_insert_statement_commit_whole_or_not_at_all() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 100_000, 1)).await;
    // 2500 steps span three multi-row INSERTs; a bad step in the second one rejects them all.
    let mut bad = steps(1, 0, 2500, DIM, 1);
    bad[1500].observation[0] = f32::INFINITY;
    let status = rejected(&app, &run.id, bad).await;
    assert_status(&status, Code::InvalidArgument, "steps[1500].observation[0]");

    let session = open_session(&app, &run.id).await;
    let replies = stream(
        &app,
        vec![batch(&session.session_id, 1, steps(1, 0, 2500, DIM, 1))],
    )
    .await;
    assert_eq!(replies[0].as_ref().expect("acked").committed_steps, 2500);
    let handle = app.server.service.runs.run(&run.id).expect("run");
    assert_eq!(
        app.server
            .service
            .aggregate
            .count_steps(&handle)
            .await
            .expect("count"),
        2500
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn watching_from_version_zero_sends_the_current_version_and_act_serves_discrete_runs() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, discrete_spec(DIM, 3)).await;
    let first = wait_for_version(&app, &run.id, 0).await;
    assert_eq!(
        first.version, 1,
        "after_version = 0 sends the current version first"
    );
    let policy = first.policy.expect("weights were asked for");
    assert_eq!((policy.outputs, policy.features), (3, DIM + 1));

    let acted = app
        .policies()
        .act(pb::ActRequest {
            run_id: run.id.clone(),
            version: 1,
            observations: vec![0.1, 0.2, 0.3, -0.5, 0.0, 0.5],
            ..Default::default()
        })
        .await
        .expect("act")
        .into_inner();
    assert_eq!(acted.actions.len(), 2);
    for action in &acted.actions {
        assert!(
            action.values.is_empty(),
            "a discrete action travels as an index"
        );
        assert_eq!(
            action.index, 0,
            "the initial policy's scores tie; the lowest index wins"
        );
    }
    let status = app
        .policies()
        .get_policy(pb::GetPolicyRequest {
            run_id: run.id.clone(),
            known_version: 0,
            version: 9,
        })
        .await
        .expect_err("no version 9");
    assert_status(&status, Code::NotFound, "version");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn replies_are_not_held_back_waiting_for_the_clients_delayed_ack() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(DIM, 1000, 1)).await;
    // A reply is several writes (headers, message, trailers). Without TCP_NODELAY on the
    // server's socket, each waited for the client's delayed ACK: 40 ms or more per call, on
    // every ack of a step batch.
    let mut took = Vec::new();
    for _ in 0..21 {
        let started = std::time::Instant::now();
        get_run(&app, &run.id).await;
        took.push(started.elapsed());
    }
    took.sort();
    let median = took[took.len() / 2];
    assert!(
        median < std::time::Duration::from_millis(30),
        "a GetRun took {median:?} (median of {})",
        took.len()
    );
    app.server.shutdown().await.expect("clean shutdown");
}
