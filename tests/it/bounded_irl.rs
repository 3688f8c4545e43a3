//! The inverse-RL fits and the BC baselines on uploaded datasets larger than what a fit holds
//! in memory. The server's bounds are lowered (`ServeOptions::bounds`) so that datasets of a
//! few thousand transitions reach the paths that a million-transition dataset takes with the
//! defaults: the BC baselines stream minibatch Adam over the datasets' pages, and the reward
//! and RL players draw from seeded samples of the data. Below the bounds a fit is the same
//! as on the data read whole.

use std::sync::Arc;

use crate::common::*;
use apprentice::algo::bc::behaviour_cloning;
use apprentice::clock::SystemClock;
use apprentice::domain::{
    Algorithm, DatasetKind, EnvSpec, RewardClass, RlSolver, RunSpec, Transition,
};
use apprentice::experiment::{finite_data_datasets, maze_datasets, upload};
use apprentice::learn::model::{ActContext, Policy};
use apprentice::proto as pb;
use apprentice::server::ServeOptions;
use apprentice::service::MemoryBounds;

/// Datasets to upload: name, kind and transitions.
type Datasets = Vec<(String, DatasetKind, Vec<Transition>)>;

/// A server whose fits hold at most `bounds`.
async fn spawn_bounded(dir: &std::path::Path, bounds: MemoryBounds) -> TestApp {
    let options = ServeOptions {
        bounds,
        ..test_options(dir)
    };
    spawn_app_with(options, Arc::new(SystemClock)).await
}

fn spec_on(env: &str, algorithm: Algorithm, iterations: u32) -> RunSpec {
    let env = EnvSpec {
        name: env.into(),
        seed: 1,
        horizon: None,
        image: None,
    };
    let mut spec = apprentice::envs::run_spec(env, algorithm).expect("built in");
    spec.iterations = iterations;
    spec.quota.episodes = 2;
    spec.evaluation_episodes = Some(1);
    spec.seed = 1;
    spec
}

/// Creates a run of `spec` with `datasets` uploaded to it.
async fn with_datasets(app: &TestApp, spec: &RunSpec, datasets: &Datasets) -> pb::Run {
    let run = create_run(app, pb::RunSpec::from(spec)).await;
    let mut client = pb::rewards_client::RewardsClient::new(app.channel.clone());
    for (name, kind, transitions) in datasets {
        upload(&mut client, &run.id, name, *kind, transitions)
            .await
            .expect("the dataset uploads");
    }
    run
}

/// Drives a run to completion; returns the finished run and its newest policy as the server
/// holds it.
async fn drive(app: &TestApp, run_id: &str) -> (pb::Run, Policy) {
    let finished = drive_to_completion(
        app,
        run_id,
        1,
        "bounded-irl",
        std::time::Duration::from_secs(300),
    )
    .await;
    let policy = app
        .server
        .service
        .runs
        .run(run_id)
        .expect("the run")
        .newest_policy()
        .policy
        .clone();
    (finished, policy)
}

/// Creates a run of `spec`, uploads `datasets` to it and drives it to completion.
async fn fit_on(app: &TestApp, spec: &RunSpec, datasets: &Datasets) -> (pb::Run, Policy) {
    let run = with_datasets(app, spec, datasets).await;
    drive(app, &run.id).await
}

fn final_return(run: &pb::Run) -> f64 {
    run.iterations
        .last()
        .and_then(|s| s.evaluation.as_ref())
        .map_or(f64::NAN, |e| e.mean_return)
}

/// The share of the datasets' transitions whose action `policy` takes.
fn agreement(policy: &Policy, datasets: &Datasets) -> f64 {
    let (mut same, mut all) = (0usize, 0usize);
    for (_, _, transitions) in datasets {
        for t in transitions {
            let context = ActContext { t: t.t, draw: 0.5 };
            same += usize::from(policy.act(&t.observation, context) == t.action);
            all += 1;
        }
    }
    same as f64 / all as f64
}

#[tokio::test]
async fn bc_on_datasets_past_the_exact_fits_bound_streams_and_clones_as_well_as_the_exact_fit() {
    // 2 expert demonstrations and 400 episodes of the trembling expert in the open maze:
    // 8,040 transitions.
    let datasets = finite_data_datasets(1, 0.1, 400);
    let total: usize = datasets.iter().map(|(_, _, t)| t.len()).sum();
    let spec = spec_on("maze-open", Algorithm::BcMixed, 1);

    // With the server's bounds the fit is exact, and the very fit of the whole datasets held
    // in memory.
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let (finished, exact) = fit_on(&app, &spec, &datasets).await;
    assert_eq!(finished.status, pb::RunStatus::Completed as i32);
    let whole: Vec<_> = datasets.iter().flat_map(|(_, _, t)| t.clone()).collect();
    let in_memory = behaviour_cloning(&spec, &whole, &vec![1.0; whole.len()]).expect("fits");
    assert_eq!(
        exact.parts, in_memory.parts,
        "the paged exact fit is the whole fit"
    );
    app.server.shutdown().await.expect("clean shutdown");

    // With a bound of 10,000 feature values (the defaults stream past 8 M) the same fit
    // streams: two epochs of minibatch Adam over pages of the datasets.
    let dir = tempfile::tempdir().expect("temp dir");
    let d = spec.observation_dim as u64 + 1;
    assert!(total as u64 * d > 10_000, "the datasets are past the bound");
    let app = spawn_bounded(
        dir.path(),
        MemoryBounds {
            in_memory_feature_values: 10_000,
            ..MemoryBounds::default()
        },
    )
    .await;
    let (finished, streamed) = fit_on(&app, &spec, &datasets).await;
    assert_eq!(finished.status, pb::RunStatus::Completed as i32);
    assert_ne!(
        streamed.parts, exact.parts,
        "the streamed fit is another fit"
    );
    let (exact_share, streamed_share) = (
        agreement(&exact, &datasets),
        agreement(&streamed, &datasets),
    );
    assert!(exact_share > 0.8, "the exact clone: {exact_share}");
    assert!(
        streamed_share > exact_share - 0.02,
        "streamed {streamed_share} against exact {exact_share}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn guitar_on_datasets_larger_than_the_players_sample_still_finds_the_way_round() {
    // The maze's 400 expert and 400 offline transitions, with the players' samples capped at
    // 300: the MLP discriminator draws from 300 of the expert's states, Monte-Carlo PSDP
    // resets to 300 of the 800 states of ρ_mix.
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_bounded(
        dir.path(),
        MemoryBounds {
            dataset_sample: 300,
            ..MemoryBounds::default()
        },
    )
    .await;
    let datasets = maze_datasets(1);
    for (_, kind, transitions) in &datasets {
        assert!(transitions.len() > 300, "{kind:?} is past the cap");
    }
    assert!(datasets
        .iter()
        .any(|(_, kind, _)| *kind == DatasetKind::Offline));

    let mut mlp = spec_on("maze", Algorithm::Guitar, 2);
    mlp.irl.reward_class = RewardClass::Mlp;
    mlp.irl.mlp_hidden = 32;
    let (finished, _) = fit_on(&app, &mlp, &datasets).await;
    assert!(final_return(&finished) > 9.0, "{:?}", finished.iterations);

    let mut monte_carlo = spec_on("maze", Algorithm::Guitar, 2);
    monte_carlo.irl.rl = RlSolver::MonteCarlo;
    monte_carlo.irl.psdp_steps_per_part = 1;
    let (finished, policy) = fit_on(&app, &monte_carlo, &datasets).await;
    assert_eq!(policy.parts.len(), 20, "one linear part per step");
    assert!(final_return(&finished) > 9.0, "{:?}", finished.iterations);

    // The samples are seeded: the same run again fits the same policy.
    let (_, again) = fit_on(&app, &monte_carlo, &datasets).await;
    assert_eq!(again.parts, policy.parts);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_run_holds_a_few_reward_versions_and_reads_the_others_back_from_the_store() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = with_datasets(
        &app,
        &spec_on("maze", Algorithm::Guitar, 8),
        &maze_datasets(1),
    )
    .await;
    let mut watch = pb::rewards_client::RewardsClient::new(app.channel.clone())
        .watch_discriminator(pb::WatchDiscriminatorRequest {
            run_id: run.id.clone(),
            after_version: 0,
        })
        .await
        .expect("watch")
        .into_inner();
    drive(&app, &run.id).await;
    // The watcher gets every version in order, those it fell behind on read from the store.
    let mut watched = Vec::new();
    while let Some(d) = watch.message().await.expect("stream") {
        watched.push(d);
    }
    assert_eq!(
        watched.iter().map(|d| d.version).collect::<Vec<_>>(),
        (0..=8).collect::<Vec<_>>()
    );
    let gaps: serde_json::Value = http()
        .get(format!(
            "{}/v1/runs/{}/metrics",
            app.server.http_url(),
            run.id
        ))
        .send()
        .await
        .expect("metrics")
        .json()
        .await
        .expect("json");
    let handle = app.server.service.runs.run(&run.id).expect("the run");
    for version in (1..=8u32).rev() {
        let d = pb::rewards_client::RewardsClient::new(app.channel.clone())
            .get_discriminator(pb::GetDiscriminatorRequest {
                run_id: run.id.clone(),
                version,
            })
            .await
            .expect("a stored version")
            .into_inner();
        assert_eq!((d.version, d.iteration), (version, version));
        assert_eq!(d, watched[version as usize]);
        assert!((d.loss - (d.expert_value - d.learner_value)).abs() < 1e-9);
        // What the run holds of each version (its report) agrees with the stored reward.
        let gap = gaps["iterations"]
            .as_array()
            .expect("iterations")
            .iter()
            .find(|s| s["iteration"] == version)
            .and_then(|s| s["ipm_gap"].as_f64());
        assert_eq!(gap, Some(d.ipm_gap), "iteration {version}");
        assert_ne!(d.weights, watched[version as usize - 1].weights);
    }
    // Of the eight, the run holds the newest and the few read last.
    let held = (1..=8)
        .filter(|&v| handle.held_discriminator(v).is_some())
        .count();
    assert!(held <= 5, "{held} versions held");
    assert!(handle.held_discriminator(8).is_some() && handle.held_discriminator(1).is_some());
    let status = pb::rewards_client::RewardsClient::new(app.channel.clone())
        .get_discriminator(pb::GetDiscriminatorRequest {
            run_id: run.id.clone(),
            version: 9,
        })
        .await
        .expect_err("no version 9");
    assert_eq!(status.code(), tonic::Code::NotFound);
    assert!(
        status.message().contains("(newest is 8)"),
        "{}",
        status.message()
    );
    app.server.shutdown().await.expect("clean shutdown");
}
