//! Each algorithm's defining property, checked on runs driven to completion by the built-in
//! workers through a real server, with the stored steps read back from its SQLite file.

use crate::common::*;
use apprentice::domain::{
    Action, Algorithm, EnvSpec, Labeling, LearnerSpec, NeuralConfig, RunSpec,
};
use apprentice::learn::model::Policy;
use apprentice::proto as pb;

use apprentice::store::codec::{decode_action, decode_f32s};
use sqlx::Row;

fn track(horizon: u32) -> EnvSpec {
    EnvSpec {
        name: "track".into(),
        seed: 1,
        horizon: Some(horizon),
        image: None,
    }
}

/// A track run of `algorithm` with 2 episodes per iteration and quick evaluations.
fn spec(algorithm: Algorithm, horizon: u32, iterations: u32) -> RunSpec {
    let mut spec =
        apprentice::envs::run_spec(track(horizon), algorithm).expect("a built-in environment");
    spec.learner = LearnerSpec::ridge(0.01);
    spec.quota.episodes = 2;
    spec.iterations = iterations;
    spec.evaluation_episodes = Some(1);
    spec.seed = 5;
    spec
}

/// Creates the run, drives it to completion with one built-in worker, and returns it.
async fn complete(app: &TestApp, spec: RunSpec) -> pb::Run {
    complete_with(app, spec, 1).await
}

async fn complete_with(app: &TestApp, spec: RunSpec, workers: usize) -> pb::Run {
    let run = create_run(app, pb::RunSpec::from(&spec)).await;
    let finished = drive_to_completion(
        app,
        &run.id,
        workers,
        "algorithm-test",
        std::time::Duration::from_secs(300),
    )
    .await;
    assert_eq!(finished.status, pb::RunStatus::Completed as i32);
    finished
}

/// A stored step as the tests read it back.
#[derive(Debug)]
struct Stored {
    id: i64,
    iteration: u32,
    t: u32,
    observation: Vec<f32>,
    executed: Action,
    label: Option<Action>,
    expert_executed: bool,
    aggregated: bool,
    takeover: bool,
}

/// Every step of the run, in the order they were committed, straight from the database.
async fn stored_steps(app: &TestApp, run_id: &str, spec: &RunSpec) -> Vec<Stored> {
    let key = app.server.service.runs.run(run_id).expect("run").key;
    let space = &spec.action_space;
    macro_rules! read {
        ($pool:expr) => {{
            let rows = sqlx::query(
                "SELECT id, iteration, t, observation, executed_action, expert_label, expert_executed,
                        aggregated, takeover FROM steps WHERE run_key = $1 ORDER BY id",
            )
            .bind(key)
            .fetch_all(&$pool)
            .await
            .expect("read steps");
            rows.iter()
                .map(|row| {
                    let label: Option<Vec<u8>> = row.get("expert_label");
                    Stored {
                        id: row.get("id"),
                        iteration: row.get::<i64, _>("iteration") as u32,
                        t: row.get::<i64, _>("t") as u32,
                        observation: decode_f32s(&row.get::<Vec<u8>, _>("observation"))
                            .expect("f32s"),
                        executed: decode_action(&row.get::<Vec<u8>, _>("executed_action"), space)
                            .expect("action"),
                        label: label.map(|l| decode_action(&l, space).expect("label")),
                        expert_executed: row.get("expert_executed"),
                        aggregated: row.get("aggregated"),
                        takeover: row.get("takeover"),
                    }
                })
                .collect()
        }};
    }
    match app.database().await {
        TestDb::Sqlite(pool) => read!(pool),
        TestDb::Postgres(pool) => read!(pool),
    }
}

#[tokio::test]
async fn smile_returns_a_mixture_of_its_parts_with_no_weight_on_the_expert() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let spec = spec(Algorithm::Smile, 120, 3);
    let alpha = spec.options.smile_alpha;
    let run = complete(&app, spec.clone()).await;

    // Rollouts executed the expert with probability (1 − α)ⁱ⁻¹: 1, 0.7, 0.49.
    let betas: Vec<f32> = run.iterations.iter().map(|s| s.beta).collect();
    assert_eq!(betas, [1.0, 0.7, 0.49]);
    let steps = stored_steps(&app, &run.id, &spec).await;
    let third: Vec<&Stored> = steps.iter().filter(|s| s.iteration == 3).collect();
    let share = third.iter().filter(|s| s.expert_executed).count() as f64 / third.len() as f64;
    assert!(
        (share - 0.49).abs() < 0.06,
        "expert share {share} in iteration 3"
    );
    // Each part learned from its own iteration's data only.
    for summary in &run.iterations {
        assert_eq!(summary.dataset_size, summary.labeled_steps, "{summary:?}");
    }

    // The returned policy: π̂₁..π̂₃ weighted α(1 − α)³⁻ʲ / (1 − (1 − α)³), the expert removed.
    let policy = newest_policy(&app, &run.id).await;
    assert_eq!(policy.structure, pb::PolicyStructure::Mixture as i32);
    assert_eq!(policy.parts.len(), 3);
    let kept = 1.0 - (1.0 - alpha).powi(3);
    for (j, w) in policy.mixture_weights.iter().enumerate() {
        let expected = alpha * (1.0 - alpha).powi(2 - j as i32) / kept;
        assert!((w - expected).abs() < 1e-9, "part {j}: {w} vs {expected}");
    }
    let total: f64 = policy.mixture_weights.iter().sum();
    assert!(
        (total - 1.0).abs() < 1e-12,
        "the learned parts hold all the weight"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn forward_training_learns_one_part_per_timestep_on_the_states_its_parts_reach() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let horizon = 8;
    let mut spec = spec(Algorithm::Forward, horizon, horizon);
    spec.options.forward_steps_per_part = 1;
    spec.quota.episodes = 4;
    let run = complete(&app, spec.clone()).await;
    assert_eq!(run.iterations.len(), horizon as usize);

    let steps = stored_steps(&app, &run.id, &spec).await;
    for step in &steps {
        let i = step.iteration;
        // Iteration i rolls out the parts for t < i − 1, the expert at its own timestep, and
        // stops there: only that timestep is labeled and aggregated.
        assert!(step.t < i, "{step:?} went past its block");
        assert_eq!(step.aggregated, step.t == i - 1, "{step:?}");
        assert_eq!(step.label.is_some(), step.t == i - 1, "{step:?}");
        assert_eq!(step.expert_executed, step.t == i - 1, "{step:?}");
    }
    assert!(steps
        .iter()
        .any(|s| s.iteration == horizon && s.t == horizon - 1));

    // T parts, and the policy at t is part t: the same state gets a different action at each t.
    let policy = newest_policy(&app, &run.id).await;
    assert_eq!(policy.structure, pb::PolicyStructure::PerTimestep as i32);
    assert_eq!(policy.parts.len(), horizon as usize);
    assert_eq!(policy.steps_per_part, 1);
    let policy = Policy::try_from(policy).expect("a valid policy");
    let probe = &steps[0].observation;
    let actions: Vec<Action> = (0..horizon)
        .map(|t| policy.act(probe, apprentice::learn::model::ActContext { t, draw: 0.0 }))
        .collect();
    for t in 1..horizon as usize {
        assert_ne!(
            actions[t],
            actions[t - 1],
            "parts {t} and {} act alike",
            t - 1
        );
    }
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn hg_dagger_aggregates_only_the_steps_the_expert_took_over() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let spec = spec(Algorithm::HgDagger, 200, 3);
    let run = complete(&app, spec.clone()).await;
    let steps = stored_steps(&app, &run.id, &spec).await;

    // Iteration 1 is the expert's own data; afterwards only takeover stretches are in D.
    assert!(steps
        .iter()
        .filter(|s| s.iteration == 1)
        .all(|s| s.expert_executed && s.aggregated && s.label.is_some()));
    let later: Vec<&Stored> = steps.iter().filter(|s| s.iteration > 1).collect();
    assert!(!later.is_empty());
    for step in &later {
        assert_eq!(step.aggregated, step.expert_executed, "{step:?}");
        assert_eq!(step.label.is_some(), step.expert_executed, "{step:?}");
        if step.takeover {
            assert!(step.expert_executed, "a takeover step is the expert's");
        }
    }
    let takeovers: u64 = run.iterations.iter().map(|s| s.takeovers).sum();
    let counted = later.iter().filter(|s| s.takeover).count() as u64;
    assert!(
        takeovers >= 1,
        "the BC learner needed rescuing at least once"
    );
    assert_eq!(
        takeovers, counted,
        "the summary counts the stored takeovers"
    );
    for summary in &run.iterations[1..] {
        let expert_steps = later
            .iter()
            .filter(|s| s.iteration == summary.iteration && s.expert_executed)
            .count() as u64;
        assert_eq!(summary.labeled_steps, expert_steps, "{summary:?}");
        assert!(summary.labeled_steps < summary.steps, "{summary:?}");
    }
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn query_efficient_dagger_asks_where_its_ensemble_disagrees_within_its_budget() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let budget = 40;
    let mut spec = spec(Algorithm::QueryEfficient, 150, 3);
    spec.ensemble = 3;
    spec.options.query_fraction = 0.1;
    spec.labeling = Labeling {
        budget_per_iteration: Some(budget),
        ..Labeling::default()
    };
    let run = complete(&app, spec.clone()).await;
    for summary in &run.iterations {
        assert!(
            summary.labeled_steps <= u64::from(budget),
            "iteration {} asked {} labels, over its budget of {budget}",
            summary.iteration,
            summary.labeled_steps
        );
    }
    // Beyond iteration 1 (expert data, capped at the budget too) it asked about a fraction.
    for summary in &run.iterations[1..] {
        assert!(summary.labeled_steps >= 1, "{summary:?}");
        assert!(summary.takeovers >= 1, "{summary:?}");
        assert!(
            (summary.labeled_steps as f64) < 0.5 * summary.steps as f64,
            "{summary:?}"
        );
    }
    let steps = stored_steps(&app, &run.id, &spec).await;
    for step in steps.iter().filter(|s| s.iteration > 1) {
        assert_eq!(step.aggregated, step.label.is_some(), "{step:?}");
    }
    // The first iteration rolled out more expert steps than the budget: the rest stayed out.
    assert!(steps.iter().any(|s| s.iteration == 1 && !s.aggregated));

    let policy = newest_policy(&app, &run.id).await;
    assert_eq!(policy.structure, pb::PolicyStructure::Ensemble as i32);
    assert_eq!(policy.parts.len(), 3);
    assert_ne!(
        policy.parts[0], policy.parts[1],
        "bootstrap resamples give different members"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn online_ridge_never_reads_the_dataset_back_and_equals_the_batch_fit() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = spec(Algorithm::Dagger, 120, 3);
    spec.online = true;
    spec.quota.episodes = 8;
    // Four workers commit concurrently: every labeled step must still be folded in once.
    let run = complete_with(&app, spec.clone(), 4).await;
    let rows_read = app.server.service.aggregate.rows_read();

    // The online statistics give exactly the ridge fit on every stored step they include
    // (workers may commit a few more after the last fit; the saved state says up to where).
    let handle = app.server.service.runs.run(&run.id).expect("run");
    let through = app
        .server
        .service
        .policies
        .fit_state(&handle)
        .await
        .expect("fit state")
        .expect("saved with the last version")
        .through_step;
    let steps = stored_steps(&app, &run.id, &spec).await;
    let labeled: Vec<&Stored> = steps
        .iter()
        .filter(|s| s.label.is_some() && s.id <= through)
        .collect();
    assert_eq!(labeled.len() as u64, run.iterations[2].dataset_size);
    if app.postgres.is_some() {
        // Replicas share the steps, and the inbox of one holds only its own: the learner
        // reads each labeled step once from the store, after its state, and D never again.
        let all_labeled = steps.iter().filter(|s| s.label.is_some()).count() as u64;
        assert!(
            rows_read <= all_labeled,
            "each labeled step read at most once: {rows_read} read, {all_labeled} labeled"
        );
    } else {
        assert_eq!(rows_read, 0, "the fits read no stored step");
    }
    let mut stats = apprentice::learn::RidgeStats::new(11, 2);
    for step in &labeled {
        let mut phi: Vec<f64> = step.observation.iter().map(|&v| f64::from(v)).collect();
        phi.push(1.0);
        let Some(Action::Continuous(y)) = &step.label else {
            panic!("continuous labels")
        };
        let y: Vec<f64> = y.iter().map(|&v| f64::from(v)).collect();
        stats.add(&phi, &y);
    }
    let batch = stats.solve(0.01).expect("solvable");
    let policy = newest_policy(&app, &run.id).await;
    for (k, w) in policy.weights.iter().enumerate() {
        let (r, c) = (k / 11, k % 11);
        assert!((w - batch[(r, c)]).abs() < 1e-9, "weight ({r}, {c})");
    }
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn online_logistic_learns_from_steps_as_they_arrive() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let cartpole = EnvSpec {
        name: "cartpole".into(),
        seed: 1,
        horizon: Some(200),
        image: None,
    };
    let mut spec = apprentice::envs::run_spec(cartpole, Algorithm::Dagger).expect("cartpole");
    spec.online = true;
    spec.iterations = 3;
    spec.quota.episodes = 3;
    spec.evaluation_episodes = Some(3);
    let run = complete(&app, spec).await;
    // No fit reads D back: at most the trainer's start replays, once, steps committed before
    // it was running (a refit would read D at every one of the 3 fits).
    let labeled: u64 = run.iterations.iter().map(|s| s.labeled_steps).sum();
    let read = app.server.service.aggregate.rows_read();
    assert!(read <= labeled, "{read} rows read back, D has {labeled}");
    let returns: Vec<f64> = run
        .iterations
        .iter()
        .map(|s| s.evaluation.as_ref().expect("scored").mean_return)
        .collect();
    // Action 0 forever drops the pole in a few steps; the learned policy balances longer.
    assert!(
        returns.iter().any(|&r| r > 30.0),
        "returns per version: {returns:?}"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn dart_drives_the_expert_with_noise_fitted_to_the_learners_error() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let spec = spec(Algorithm::Dart, 120, 2);
    let run = complete(&app, spec.clone()).await;
    assert!(run.iterations.iter().all(|s| s.beta == 1.0));

    let after_first = app
        .policies()
        .get_policy(pb::GetPolicyRequest {
            run_id: run.id.clone(),
            known_version: 0,
            version: 2,
        })
        .await
        .expect("version 2")
        .into_inner()
        .policy
        .expect("weights");
    let sigma = &after_first.expert_noise;
    assert_eq!(sigma.len(), 4, "a 2 x 2 covariance");
    assert!(
        sigma[0] > 1e-6 && sigma[3] > 1e-6,
        "positive variances: {sigma:?}"
    );
    assert!((sigma[1] - sigma[2]).abs() < 1e-12, "symmetric: {sigma:?}");

    let steps = stored_steps(&app, &run.id, &spec).await;
    // Iteration 1: the initial version has no noise, the expert drives as it labels.
    assert!(steps
        .iter()
        .filter(|s| s.iteration == 1)
        .all(|s| s.label.as_ref() == Some(&s.executed)));
    // Iteration 2: every step executes the expert's action plus noise, labeled clean.
    let second: Vec<&Stored> = steps.iter().filter(|s| s.iteration == 2).collect();
    let perturbed = second
        .iter()
        .filter(|s| s.label.as_ref() != Some(&s.executed))
        .count();
    assert!(
        perturbed * 10 > second.len() * 9,
        "{perturbed} of {}",
        second.len()
    );
    assert!(second
        .iter()
        .all(|s| s.expert_executed && s.label.is_some()));
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn an_mlp_ensemble_is_fit_on_streamed_minibatches_and_served_as_weights() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = spec(Algorithm::Dagger, 100, 2);
    spec.learner = LearnerSpec::Mlp(NeuralConfig {
        hidden: vec![32, 32],
        epochs: 3,
        ..NeuralConfig::default()
    });
    spec.ensemble = 2;
    let run = complete(&app, spec).await;
    assert_eq!(run.iterations.len(), 2);
    assert!(app.server.service.aggregate.rows_read() > 0);

    let first = app
        .policies()
        .get_policy(pb::GetPolicyRequest {
            run_id: run.id.clone(),
            known_version: 0,
            version: 2,
        })
        .await
        .expect("version 2")
        .into_inner()
        .policy
        .expect("weights");
    let newest = newest_policy(&app, &run.id).await;
    assert_eq!(newest.structure, pb::PolicyStructure::Ensemble as i32);
    assert_eq!(newest.parts.len(), 2);
    assert!(matches!(
        newest.parts[0].kind,
        Some(pb::policy_part::Kind::Mlp(_))
    ));
    assert_ne!(first.parts, newest.parts, "the second fit trained further");

    // A client evaluating the exported weights acts as the server does.
    let policy = Policy::try_from(newest).expect("valid weights");
    let probe: Vec<f32> = (0..10).map(|k| 0.1 * k as f32).collect();
    let acted = act_newest(&app, &run.id, &probe).await;
    let Action::Continuous(local) = policy.act(&probe, Default::default()) else {
        panic!("continuous")
    };
    assert_eq!(acted.actions[0].values, local);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_cnn_learns_from_the_tracks_egocentric_image() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let env = EnvSpec {
        image: Some(32),
        ..track(60)
    };
    let mut spec = apprentice::envs::run_spec(env, Algorithm::Dagger).expect("track with images");
    assert_eq!(spec.observation_dim, 32 * 32 + 1);
    spec.learner = LearnerSpec::Cnn(NeuralConfig {
        epochs: 2,
        image_height: 32,
        image_width: 32,
        ..NeuralConfig::default()
    });
    spec.iterations = 2;
    spec.quota.episodes = 2;
    spec.evaluation_episodes = Some(1);
    let run = complete(&app, spec).await;
    assert!(run.iterations.iter().all(|s| s.evaluation.is_some()));
    let newest = newest_policy(&app, &run.id).await;
    assert!(matches!(
        newest.parts[0].kind,
        Some(pb::policy_part::Kind::Cnn(_))
    ));
    Policy::try_from(newest).expect("the CNN's weights round-trip");
    app.server.shutdown().await.expect("clean shutdown");
}
