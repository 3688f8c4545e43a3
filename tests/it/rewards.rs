//! GUITAR, FILTER and MM through a real server: datasets over gRPC and HTTP, the learned
//! reward, reset sampling, the server's own RL player, and a client that runs its own RL.

use crate::common::*;
use apprentice::domain::{Action, Algorithm, DatasetKind, EnvSpec, RunSpec, Transition};
use apprentice::envs::maze::{Maze, CELLS};
use apprentice::envs::tabular::Tabular;
use apprentice::envs::Env;
use apprentice::experiment::{maze_datasets, upload};
use apprentice::proto as pb;
use apprentice::server::convert::action_to_proto;
use apprentice::worker::AuthChannel;
use tonic::Code;

fn maze_spec(algorithm: Algorithm, iterations: u32) -> RunSpec {
    let maze = EnvSpec {
        name: "maze".into(),
        seed: 1,
        horizon: None,
        image: None,
    };
    let mut spec = apprentice::envs::run_spec(maze, algorithm).expect("the maze is built in");
    spec.iterations = iterations;
    spec.quota.episodes = 2;
    spec.evaluation_episodes = Some(1);
    spec.seed = 1;
    spec
}

fn rewards(app: &TestApp) -> pb::rewards_client::RewardsClient<AuthChannel> {
    pb::rewards_client::RewardsClient::new(app.channel.clone())
}

/// The names of a run's datasets, as `ListDatasets` gives them.
async fn dataset_names(app: &TestApp, run_id: &str) -> Vec<String> {
    rewards(app)
        .list_datasets(pb::ListDatasetsRequest {
            run_id: run_id.to_string(),
        })
        .await
        .expect("list")
        .into_inner()
        .datasets
        .into_iter()
        .map(|d| d.name)
        .collect()
}

async fn with_datasets(app: &TestApp, spec: RunSpec) -> pb::Run {
    let run = create_run(app, pb::RunSpec::from(&spec)).await;
    let mut client = rewards(app);
    for (name, kind, transitions) in maze_datasets(1) {
        upload(&mut client, &run.id, &name, kind, &transitions)
            .await
            .expect("the dataset uploads");
    }
    run
}

/// The newest discriminator's rewards of `observations` (row-major states), from `Reward`.
async fn newest_reward(app: &TestApp, run_id: &str, observations: Vec<f32>) -> pb::RewardResponse {
    rewards(app)
        .reward(pb::RewardRequest {
            run_id: run_id.to_string(),
            observations,
            actions: vec![],
            version: 0,
        })
        .await
        .expect("reward")
        .into_inner()
}

async fn drive(app: &TestApp, run_id: &str) -> pb::Run {
    drive_to_completion(
        app,
        run_id,
        1,
        "irl-test",
        std::time::Duration::from_secs(120),
    )
    .await
}

fn final_return(run: &pb::Run) -> f64 {
    run.iterations
        .last()
        .and_then(|s| s.evaluation.as_ref())
        .map_or(f64::NAN, |e| e.mean_return)
}

#[tokio::test]
async fn datasets_upload_list_and_delete_over_grpc_and_http_and_bad_ones_leave_nothing() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, pb::RunSpec::from(&maze_spec(Algorithm::Guitar, 1))).await;
    let mut client = rewards(&app);
    let data = maze_datasets(1);
    let (_, _, expert) = &data[0];
    let info = upload(&mut client, &run.id, "demos", DatasetKind::Expert, expert)
        .await
        .expect("uploads");
    assert_eq!(info.transitions, expert.len() as u64);
    assert_eq!(info.episodes, 20);

    // The same name again is a conflict; a bad transition names its field; neither stores.
    let status = upload(&mut client, &run.id, "demos", DatasetKind::Expert, expert)
        .await
        .expect_err("the name is taken");
    assert!(
        format!("{status:#}").contains("already has a dataset"),
        "{status:#}"
    );
    let mut bad = expert.clone();
    bad[3].observation.pop();
    let status = upload(&mut client, &run.id, "broken", DatasetKind::Offline, &bad)
        .await
        .expect_err("a short observation");
    let message = format!("{status:#}");
    assert!(message.contains("transitions[3].observation"), "{message}");
    bad[3].observation.push(0.0);
    bad[5].action = Action::Discrete(9);
    let status = upload(&mut client, &run.id, "broken", DatasetKind::Offline, &bad)
        .await
        .expect_err("an action outside the space");
    assert!(format!("{status:#}").contains("transitions[5].action"));

    // HTTP sees the same datasets and can add and remove one.
    let http = http();
    let base = format!("{}/v1/runs/{}/datasets", app.server.http_url(), run.id);
    let listed: serde_json::Value = http
        .get(&base)
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    assert_eq!(listed.as_array().map(Vec::len), Some(1));
    let (_, _, offline) = &data[1];
    let created = http
        .post(&base)
        .json(&serde_json::json!({"name": "wander", "kind": "offline", "transitions": offline}))
        .send()
        .await
        .expect("post");
    assert_eq!(created.status(), 201);
    assert_eq!(dataset_names(&app, &run.id).await, ["demos", "wander"]);
    // Resets draw from the offline data while it is there, and no longer once it is gone.
    let mixture = |app: &TestApp| {
        let mut client = rewards(app);
        let run_id = run.id.clone();
        async move {
            client
                .sample_resets(pb::SampleResetsRequest {
                    run_id,
                    n: 100,
                    distribution: pb::ResetDistribution::Mixture as i32,
                    expert_weight: Some(0.0),
                    ..Default::default()
                })
                .await
        }
    };
    let drawn = mixture(&app).await.expect("offline states").into_inner();
    assert!(drawn
        .states
        .iter()
        .all(|s| s.source == pb::DatasetKind::Offline as i32));
    let deleted = http
        .delete(format!("{base}/wander"))
        .send()
        .await
        .expect("delete");
    assert_eq!(deleted.status(), 200);
    let status = mixture(&app).await.expect_err("no offline data left");
    assert!(
        status.message().starts_with("distribution:"),
        "{}",
        status.message()
    );
    let missing = http
        .delete(format!("{base}/wander"))
        .send()
        .await
        .expect("delete");
    assert_eq!(missing.status(), 404);
    assert_eq!(dataset_names(&app, &run.id).await, ["demos"]);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn sample_resets_draws_from_the_right_pools_in_the_right_proportions() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = with_datasets(&app, maze_spec(Algorithm::Guitar, 1)).await;
    let sample = |distribution: pb::ResetDistribution, weight: Option<f64>, roll_in: bool| {
        let mut client = rewards(&app);
        let run_id = run.id.clone();
        async move {
            client
                .sample_resets(pb::SampleResetsRequest {
                    run_id,
                    n: 4000,
                    distribution: distribution as i32,
                    expert_weight: weight,
                    seed: 3,
                    roll_in,
                })
                .await
        }
    };
    let share = |states: &[pb::ResetState]| {
        states
            .iter()
            .filter(|s| s.source == pb::DatasetKind::Expert as i32)
            .count() as f64
            / states.len() as f64
    };

    // 20 expert and 20 offline episodes of 20 steps: the pooled share is one half.
    let pooled = sample(pb::ResetDistribution::Mixture, None, false)
        .await
        .expect("mixture")
        .into_inner();
    assert_eq!(pooled.expert_weight, 0.5);
    assert!(
        (share(&pooled.states) - 0.5).abs() < 0.03,
        "{}",
        share(&pooled.states)
    );
    let quarter = sample(pb::ResetDistribution::Mixture, Some(0.25), false)
        .await
        .expect("mixture")
        .into_inner();
    assert!(
        (share(&quarter.states) - 0.25).abs() < 0.03,
        "{}",
        share(&quarter.states)
    );
    let expert = sample(pb::ResetDistribution::Expert, None, false)
        .await
        .expect("expert")
        .into_inner();
    assert_eq!(share(&expert.states), 1.0);
    // Expert states lie on the expert's route: the top corridor and the goal.
    let maze = Maze::new(1, None);
    for state in &expert.states {
        let cell = maze.state_of(&state.observation).expect("a maze cell");
        assert!(cell < 7, "cell {cell} is off the expert's top-row route");
    }
    let starts = sample(pb::ResetDistribution::Start, None, false)
        .await
        .expect("start")
        .into_inner();
    assert!(starts
        .states
        .iter()
        .all(|s| s.t == 0 && maze.state_of(&s.observation) == Some(maze.start())));
    // The BC roll-in reaches states of the learner's world at random steps.
    let rolled = sample(pb::ResetDistribution::Mixture, None, true)
        .await
        .expect("roll-in")
        .into_inner();
    assert!(rolled
        .states
        .iter()
        .all(|s| maze.state_of(&s.observation).is_some() && s.t < 20));
    // Rolled in for t steps, the cloned policy has left S, and the state it reports is where
    // its simulator is.
    let moved: Vec<&pb::ResetState> = rolled.states.iter().filter(|s| s.t > 2).collect();
    assert!(!moved.is_empty());
    assert!(moved
        .iter()
        .all(|s| maze.state_of(&s.observation) != Some(maze.start())));
    for s in &rolled.states {
        assert_eq!(
            maze.state_of(&s.observation).map(|c| c as f32),
            s.simulator_state.first().copied()
        );
    }

    // The roll-in clones the distribution it is asked for: all expert, it follows the top
    // corridor (to the closed door); all offline, the behaviour policy's way round below.
    let share_on_top = |states: &[pb::ResetState]| {
        let moved: Vec<&pb::ResetState> = states.iter().filter(|s| s.t > 2).collect();
        // Cells 1 to 5 are the top corridor between S and G.
        let top = moved
            .iter()
            .filter(|s| {
                maze.state_of(&s.observation)
                    .is_some_and(|c| (1..=5).contains(&c))
            })
            .count();
        top as f64 / moved.len().max(1) as f64
    };
    let expert_roll = sample(pb::ResetDistribution::Mixture, Some(1.0), true)
        .await
        .expect("roll-in")
        .into_inner();
    let offline_roll = sample(pb::ResetDistribution::Mixture, Some(0.0), true)
        .await
        .expect("roll-in")
        .into_inner();
    assert_eq!(share_on_top(&expert_roll.states), 1.0);
    assert!(
        share_on_top(&offline_roll.states) < 0.2,
        "{}",
        share_on_top(&offline_roll.states)
    );

    // Bad requests name their field.
    let status = rewards(&app)
        .sample_resets(pb::SampleResetsRequest {
            run_id: run.id.clone(),
            n: 0,
            distribution: pb::ResetDistribution::Expert as i32,
            ..Default::default()
        })
        .await
        .expect_err("n = 0");
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().starts_with("n:"), "{}", status.message());
    let lonely = create_run(&app, pb::RunSpec::from(&maze_spec(Algorithm::Guitar, 1))).await;
    let status = rewards(&app)
        .sample_resets(pb::SampleResetsRequest {
            run_id: lonely.id.clone(),
            n: 10,
            distribution: pb::ResetDistribution::Mixture as i32,
            ..Default::default()
        })
        .await
        .expect_err("no datasets");
    assert!(
        status.message().starts_with("distribution:"),
        "{}",
        status.message()
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn guitar_finds_the_way_round_that_filter_and_mm_miss() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut returns = Vec::new();
    for algorithm in [Algorithm::Mm, Algorithm::Filter, Algorithm::Guitar] {
        let run = with_datasets(&app, maze_spec(algorithm, 2)).await;
        let finished = drive(&app, &run.id).await;
        returns.push((algorithm, final_return(&finished)));

        // The reward after two outer iterations, as GetDiscriminator reports it.
        let d = rewards(&app)
            .get_discriminator(pb::GetDiscriminatorRequest {
                run_id: run.id.clone(),
                version: 0,
            })
            .await
            .expect("discriminator")
            .into_inner();
        assert_eq!((d.version, d.iteration), (2, 2));
        assert_eq!(d.weights.len(), CELLS);
        assert!(d.weights.iter().map(|w| w.abs()).sum::<f64>() <= d.bound + 1e-9);
        assert!(
            d.loss <= d.ipm_gap + 1e-9,
            "no reward in the class beats the IPM"
        );
        assert!((d.loss - (d.expert_value - d.learner_value)).abs() < 1e-9);
        // The goal, where the expert spends most of its time, pays the most.
        let goal = 6;
        let best = (0..CELLS)
            .max_by(|&a, &b| d.weights[a].total_cmp(&d.weights[b]))
            .expect("cells");
        assert_eq!(best, goal, "{:?}", d.weights);
        // Reward answers with the same weights.
        let maze = Maze::new(1, None);
        let probe: Vec<f32> = [goal, maze.start()]
            .iter()
            .flat_map(|&s| maze.observation_of(s))
            .collect();
        let answer = newest_reward(&app, &run.id, probe).await;
        assert_eq!(answer.version, 2);
        assert_eq!(answer.rewards, [d.weights[goal], d.weights[maze.start()]]);
    }
    // Bad reward requests name their field; unknown versions are not found.
    let run_id = app.server.service.runs.runs()[0].id.clone();
    let ask = |observations: Vec<f32>, actions: Vec<pb::Action>, version: u32| {
        let mut client = rewards(&app);
        let run_id = run_id.clone();
        async move {
            client
                .reward(pb::RewardRequest {
                    run_id,
                    observations,
                    actions,
                    version,
                })
                .await
        }
    };
    let short = ask(vec![0.0; CELLS - 1], vec![], 0)
        .await
        .expect_err("short");
    assert_eq!(short.code(), Code::InvalidArgument);
    assert!(
        short.message().starts_with("observations:"),
        "{}",
        short.message()
    );
    let mut nan = vec![0.0; CELLS];
    nan[4] = f32::NAN;
    let status = ask(nan, vec![], 0).await.expect_err("NaN");
    assert!(
        status.message().starts_with("observations[4]"),
        "{}",
        status.message()
    );
    let status = ask(
        vec![0.0; CELLS],
        vec![action_to_proto(&Action::Discrete(0)); 2],
        0,
    )
    .await
    .expect_err("two actions for one state");
    assert!(
        status.message().starts_with("actions:"),
        "{}",
        status.message()
    );
    let status = ask(vec![0.0; CELLS], vec![], 99)
        .await
        .expect_err("no version 99");
    assert_eq!(status.code(), Code::NotFound);
    let status = rewards(&app)
        .get_discriminator(pb::GetDiscriminatorRequest {
            run_id: run_id.clone(),
            version: 99,
        })
        .await
        .expect_err("no version 99");
    assert_eq!(status.code(), Code::NotFound);
    let over_http: serde_json::Value = http()
        .get(format!(
            "{}/v1/runs/{run_id}/discriminator?version=1",
            app.server.http_url()
        ))
        .send()
        .await
        .expect("get")
        .json()
        .await
        .expect("json");
    assert_eq!(over_http["version"], 1);
    assert_eq!(over_http["reward_class"], "linear");
    assert_eq!(over_http["weights"].as_array().map(Vec::len), Some(CELLS));

    let by = |a: Algorithm| returns.iter().find(|(b, _)| *b == a).map(|(_, r)| *r);
    assert!(by(Algorithm::Guitar) > Some(9.0), "{returns:?}");
    assert_eq!(by(Algorithm::Filter), Some(0.0), "{returns:?}");
    assert_eq!(by(Algorithm::Mm), Some(0.0), "{returns:?}");
    app.server.shutdown().await.expect("clean shutdown");
}

/// Streams `episodes` episodes of the maze under `actions[t][s]` as a worker would.
async fn stream_rollouts(app: &TestApp, run_id: &str, actions: &[Vec<usize>], episodes: u64) {
    let session = app
        .rollouts()
        .open_session(pb::OpenSessionRequest {
            run_id: run_id.to_string(),
            worker: "client-rl".into(),
            session_id: String::new(),
        })
        .await
        .expect("session")
        .into_inner();
    let mut maze = Maze::new(1, None);
    let mut steps = Vec::new();
    for episode in 1..=episodes {
        let mut observation = maze.reset(episode);
        for t in 0..maze.horizon() {
            let action = Action::Discrete(actions[t as usize][maze.cell()] as u32);
            let transition = maze.step(&action);
            steps.push(pb::Step {
                episode,
                t,
                observation: std::mem::replace(&mut observation, transition.observation),
                executed_action: Some(action_to_proto(&action)),
                reward: transition.reward,
                done: transition.done,
                policy_version: session.policy_version,
                aggregate: Some(false),
                ..Default::default()
            });
        }
    }
    let acks = stream(app, vec![batch(&session.session_id, 1, steps)]).await;
    assert!(acks[0].is_ok(), "{:?}", acks[0]);
}

#[tokio::test]
async fn a_client_running_its_own_rl_with_reward_and_sample_resets_improves_the_true_return() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = with_datasets(&app, maze_spec(Algorithm::Guitar, 3)).await;
    let maze = Maze::new(1, None);
    let horizon = maze.horizon() as usize;
    let true_return = |actions: &[Vec<usize>]| {
        let mut s = maze.start();
        let mut total = 0.0;
        for row in actions {
            s = maze.next(s, row[s]);
            total += maze.reward(s);
        }
        total
    };
    // The client's own policy, "up" everywhere: it never leaves S.
    let mut policy = vec![vec![0usize; CELLS]; horizon];
    assert_eq!(true_return(&policy), 0.0);

    // Its rollouts drive the reward player: one outer iteration.
    stream_rollouts(&app, &run.id, &policy, 2).await;
    wait_for_version(&app, &run.id, 1).await;

    // Its RL: the reward of every cell from Reward, reset states from GUITAR's mixture, and a
    // backward sweep over the sampled (t, state) pairs with the client's own simulator.
    let cells: Vec<f32> = (0..CELLS).flat_map(|s| maze.observation_of(s)).collect();
    let reward = newest_reward(&app, &run.id, cells).await;
    assert_eq!(reward.version, 1);
    let resets = rewards(&app)
        .sample_resets(pb::SampleResetsRequest {
            run_id: run.id.clone(),
            n: 2000,
            distribution: pb::ResetDistribution::Mixture as i32,
            seed: 11,
            ..Default::default()
        })
        .await
        .expect("resets")
        .into_inner();
    let mut support = vec![vec![false; CELLS]; horizon];
    let mut sim = Maze::new(1, None);
    for state in &resets.states {
        sim.restore(&state.simulator_state).expect("a maze state");
        support[state.t as usize][sim.cell()] = true;
    }
    let mut next_value = vec![0.0; CELLS];
    for t in (0..horizon).rev() {
        let q = |s: usize, a: usize| {
            let n = maze.next(s, a);
            reward.rewards[n] + next_value[n]
        };
        for s in 0..CELLS {
            if support[t][s] {
                policy[t][s] = (0..4)
                    .max_by(|&a, &b| q(s, a).total_cmp(&q(s, b)))
                    .unwrap_or(0);
            }
        }
        next_value = (0..CELLS).map(|s| q(s, policy[t][s])).collect();
    }
    let improved = true_return(&policy);
    assert!(
        improved > 9.0,
        "the client's policy reaches the goal the way round: {improved}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn watch_discriminator_streams_new_versions_and_a_restart_keeps_them() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = with_datasets(&app, maze_spec(Algorithm::Guitar, 2)).await;
    let mut watch = rewards(&app)
        .watch_discriminator(pb::WatchDiscriminatorRequest {
            run_id: run.id.clone(),
            after_version: 0,
        })
        .await
        .expect("watch")
        .into_inner();
    let first = watch.message().await.expect("stream").expect("version 0");
    assert_eq!(first.version, 0);
    assert!(first.weights.iter().all(|&w| w == 0.0));
    drive(&app, &run.id).await;
    let second = watch.message().await.expect("stream").expect("version 1");
    assert_eq!(second.version, 1);
    assert!(second.ipm_gap > 0.0);
    app.server.shutdown().await.expect("clean shutdown");

    let app = spawn_app_in(dir.path(), 4096).await;
    let again = rewards(&app)
        .get_discriminator(pb::GetDiscriminatorRequest {
            run_id: run.id.clone(),
            version: 1,
        })
        .await
        .expect("stored")
        .into_inner();
    assert_eq!(again.weights, second.weights);
    let newest = rewards(&app)
        .get_discriminator(pb::GetDiscriminatorRequest {
            run_id: run.id.clone(),
            version: 0,
        })
        .await
        .expect("stored")
        .into_inner();
    assert_eq!(newest.version, 2);
    // Watching after version 1 of the completed run sends version 2 and ends.
    let mut watch = rewards(&app)
        .watch_discriminator(pb::WatchDiscriminatorRequest {
            run_id: run.id.clone(),
            after_version: 1,
        })
        .await
        .expect("watch")
        .into_inner();
    let next = watch.message().await.expect("stream").expect("version 2");
    assert_eq!(next.version, 2);
    assert!(
        watch.message().await.expect("stream").is_none(),
        "the run is complete"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn guitar_with_the_mlp_discriminator_also_finds_the_way_round() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = maze_spec(Algorithm::Guitar, 2);
    spec.irl.reward_class = apprentice::domain::RewardClass::Mlp;
    spec.irl.mlp_hidden = 32;
    let run = with_datasets(&app, spec).await;
    let finished = drive(&app, &run.id).await;
    let d = rewards(&app)
        .get_discriminator(pb::GetDiscriminatorRequest {
            run_id: run.id.clone(),
            version: 0,
        })
        .await
        .expect("discriminator")
        .into_inner();
    let summary = d.mlp.expect("an MLP summary");
    assert_eq!(summary.hidden, 32);
    assert_eq!(summary.penalty_weight, 10.0);
    assert!((summary.target_gradient_norm - 0.4).abs() < 1e-6);
    assert!(d.weights.is_empty());
    assert!(
        d.expert_value > d.learner_value,
        "r = -f pays the expert more: {d:?}"
    );
    assert!(
        (d.loss - (d.expert_value - d.learner_value)).abs() < 1e-9,
        "{d:?}"
    );
    assert!(final_return(&finished) > 9.0, "{:?}", finished.iterations);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn monte_carlo_psdp_on_the_server_also_separates_guitar_from_filter() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut returns = Vec::new();
    for algorithm in [Algorithm::Filter, Algorithm::Guitar] {
        let mut spec = maze_spec(algorithm, 2);
        spec.irl.rl = apprentice::domain::RlSolver::MonteCarlo;
        spec.irl.psdp_steps_per_part = 1;
        let run = with_datasets(&app, spec).await;
        let finished = drive(&app, &run.id).await;
        let policy = newest_policy(&app, &run.id).await;
        assert_eq!(policy.structure, pb::PolicyStructure::PerTimestep as i32);
        assert_eq!(policy.parts.len(), 20, "one linear part per step");
        returns.push(final_return(&finished));
    }
    assert_eq!(returns[0], 0.0, "FILTER: {returns:?}");
    assert!(returns[1] > 9.0, "GUITAR: {returns:?}");
    app.server.shutdown().await.expect("clean shutdown");
}

/// A GUITAR run on a continuous built-in, from 10 expert episodes and 10 of the expert with
/// action noise (σ = 0.3 of the range), driven to completion: the finished run and its newest
/// policy.
async fn continuous_guitar(
    app: &TestApp,
    env: &str,
    iterations: u32,
    tweak: impl FnOnce(&mut RunSpec),
) -> (pb::Run, pb::Policy) {
    let env = EnvSpec {
        name: env.into(),
        seed: 1,
        horizon: None,
        image: None,
    };
    let mut spec = apprentice::envs::run_spec(env.clone(), Algorithm::Guitar).expect("built in");
    spec.iterations = iterations;
    spec.quota.episodes = 2;
    spec.evaluation_episodes = Some(3);
    spec.seed = 1;
    tweak(&mut spec);
    let run = create_run(app, pb::RunSpec::from(&spec)).await;
    let mut client = rewards(app);
    for (name, kind, noise, seed) in [
        ("expert", DatasetKind::Expert, 0.0, 1),
        ("offline", DatasetKind::Offline, 0.3, 2),
    ] {
        let transitions =
            apprentice::experiment::record_expert(&env, 10, noise, seed).expect("records");
        upload(&mut client, &run.id, name, kind, &transitions)
            .await
            .expect("uploads");
    }
    let finished = drive(app, &run.id).await;
    let policy = newest_policy(app, &run.id).await;
    (finished, policy)
}

/// (return, falls per lap) of each version the run's iterations fit.
fn evaluations(run: &pb::Run) -> Vec<(f64, f64)> {
    run.iterations
        .iter()
        .filter_map(|s| {
            s.evaluation
                .as_ref()
                .map(|e| (e.mean_return, e.falls_per_lap))
        })
        .collect()
}

#[tokio::test]
async fn ppo_on_the_server_learns_a_continuous_task_from_the_learned_reward() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let (finished, policy) = continuous_guitar(&app, "reach", 2, |spec| {
        spec.irl.ppo.updates = 16;
        spec.irl.ppo.steps_per_update = 1024;
    })
    .await;
    assert!(
        matches!(
            policy.parts.first().and_then(|p| p.kind.as_ref()),
            Some(pb::policy_part::Kind::Beta(_))
        ),
        "PPO publishes its Beta policy"
    );
    // The initial policy stands still at about 2 from the goal (a return near −79); the
    // expert's is about −13.
    let scores = evaluations(&finished);
    assert!(
        scores.last().map_or(f64::NAN, |s| s.0) > -40.0,
        "{scores:?}"
    );
    // Acting from the start corner, the served policy (evaluated as a worker would, from the
    // message) heads up and right, towards the goal at (0.8, 0.8).
    let local = apprentice::learn::model::Policy::try_from(policy).expect("reads back");
    match local.act(&[-0.6, -0.6], Default::default()) {
        Action::Continuous(a) => assert!(a[0] > 0.3 && a[1] > 0.3, "{a:?}"),
        other => panic!("{other:?}"),
    }
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn guitar_with_ppo_learns_to_drive_the_track_from_the_learned_reward() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let (finished, _) = continuous_guitar(&app, "track", 3, |_| {}).await;
    let scores = evaluations(&finished);
    // From ten expert laps and the learned reward alone, PPO learns to drive without falling
    // (behaviour cloning on the same laps falls about 1.7 times a lap; `experiment ppo`).
    let (first, last) = (scores[0], scores[scores.len() - 1]);
    assert!(last.0 > 350.0 && last.0 > first.0, "{scores:?}");
    assert!(last.1 < 0.5, "falls per lap: {scores:?}");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn reset_pools_over_datasets_larger_than_their_cap_hold_the_cap_and_sample_all_of_them() {
    use apprentice::service::rewards::MAX_POOL_TRANSITIONS;
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, continuous_spec(2, 10, 1)).await;
    // Transition i of the expert's 100,000 (in two datasets) is at observation (i, 0), step
    // t = i mod 100 of its episode; the 1,000 offline ones are at (−1 − i, 0).
    let n = 100_000u32;
    let transition = |i: u32, x: f32| Transition {
        episode: u64::from(i / 100),
        t: i % 100,
        observation: vec![x, 0.0],
        action: Action::Continuous(vec![0.0, 0.5]),
        simulator_state: Vec::new(),
    };
    let expert: Vec<Transition> = (0..n).map(|i| transition(i, i as f32)).collect();
    let offline: Vec<Transition> = (0..1000).map(|i| transition(i, -1.0 - i as f32)).collect();
    let mut client = rewards(&app);
    let (first, second) = expert.split_at(60_000);
    for (name, kind, part) in [
        ("expert-a", DatasetKind::Expert, first),
        ("expert-b", DatasetKind::Expert, second),
        ("offline", DatasetKind::Offline, &offline[..]),
    ] {
        upload(&mut client, &run.id, name, kind, part)
            .await
            .expect("the dataset uploads");
    }
    let sample = |distribution: pb::ResetDistribution, seed: u64| {
        let mut client = rewards(&app);
        let run_id = run.id.clone();
        async move {
            client
                .sample_resets(pb::SampleResetsRequest {
                    run_id,
                    n: 10_000,
                    distribution: distribution as i32,
                    expert_weight: None,
                    seed,
                    roll_in: false,
                })
                .await
                .expect("sampled")
                .into_inner()
        }
    };

    let drawn = sample(pb::ResetDistribution::Expert, 5).await;
    let indices: Vec<u32> = drawn
        .states
        .iter()
        .map(|s| {
            let i = s.observation[0] as u32;
            assert_eq!(s.observation[0], i as f32, "a state of the dataset");
            assert_eq!(s.t, i % 100, "with its own time step");
            i
        })
        .collect();
    // The draws come from all of both datasets, evenly: each tenth of the 100,000 gives
    // about a tenth of them.
    let mut per_tenth = [0u32; 10];
    indices
        .iter()
        .for_each(|&i| per_tenth[(i / 10_000) as usize] += 1);
    assert!(
        per_tenth.iter().all(|&k| (850..=1150).contains(&k)),
        "{per_tenth:?}"
    );
    // 10,000 draws from a pool of 65,536 repeat a state some 700 times.
    let mut distinct = indices.clone();
    distinct.sort_unstable();
    distinct.dedup();
    assert!(distinct.len() > 9_000, "{}", distinct.len());
    // Seeded: the same seed draws the same states.
    assert_eq!(
        sample(pb::ResetDistribution::Expert, 5).await.states,
        drawn.states
    );

    // The pooled share counts every transition stored, not only those held.
    let mixture = sample(pb::ResetDistribution::Mixture, 6).await;
    assert_eq!(mixture.expert_weight, f64::from(n) / f64::from(n + 1000));
    // The 1,010 start states (t = 0: 1,000 of the expert, 10 offline) are all held.
    let starts = sample(pb::ResetDistribution::Start, 7).await;
    assert!(starts
        .states
        .iter()
        .all(|s| s.t == 0 && (s.observation[0] < 0.0 || s.observation[0] as u32 % 100 == 0)));

    let handle = app.server.service.runs.run(&run.id).expect("the run");
    let pools = handle.cached_reset_pools().expect("the pools are held");
    assert_eq!(pools.expert.len(), MAX_POOL_TRANSITIONS);
    assert_eq!(pools.expert_total, u64::from(n));
    assert_eq!((pools.offline.len(), pools.starts.len()), (1000, 1010));
    assert!(pools.held() <= 3 * MAX_POOL_TRANSITIONS);
    // A new dataset drops the pools; the next call reads them again.
    upload(
        &mut client,
        &run.id,
        "expert-c",
        DatasetKind::Expert,
        &expert[..10],
    )
    .await
    .expect("the dataset uploads");
    assert!(handle.cached_reset_pools().is_none());
    app.server.shutdown().await.expect("clean shutdown");
}
