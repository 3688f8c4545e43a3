//! Runs people label start right: a `human` run whose rollouts would hand the expert control
//! is refused at `CreateRun` unless its workers have an expert that can drive, and the action
//! names the labeling page shows must fit the action space.

use crate::common::*;
use apprentice::proto as pb;
use tonic::Code;

fn human(mut spec: pb::RunSpec) -> pb::RunSpec {
    spec.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        ..Default::default()
    });
    spec
}

async fn refused(app: &TestApp, spec: pb::RunSpec) -> tonic::Status {
    app.runs()
        .create_run(pb::CreateRunRequest {
            spec: Some(spec),
            if_absent: false,
        })
        .await
        .expect_err("the spec is refused")
}

#[tokio::test]
async fn a_human_run_whose_expert_would_drive_is_refused_naming_beta() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;

    // The default schedule, β₁ = 1 then 0: iteration 1 would need the expert at the wheel.
    let status = refused(&app, human(continuous_spec(3, 10, 2))).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().starts_with("spec.beta:"), "{status:?}");
    assert!(status.message().contains("beta_1 = 1"), "{status:?}");
    assert!(status.message().contains("local_expert"), "{status:?}");

    // Behaviour cloning lets the expert act whatever β says.
    let mut bc = human(continuous_spec(3, 10, 2));
    bc.algorithm = pb::Algorithm::Bc as i32;
    bc.beta = Some(learner_acts());
    let status = refused(&app, bc).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("spec.algorithm:"),
        "{status:?}"
    );

    // An exponential schedule has β₁ = p⁰ = 1 too.
    let mut exponential = human(continuous_spec(3, 10, 2));
    exponential.beta = Some(pb::BetaSchedule {
        kind: Some(pb::beta_schedule::Kind::Exponential(pb::ExponentialBeta {
            p: 0.5,
        })),
    });
    let status = refused(&app, exponential.clone()).await;
    assert!(status.message().starts_with("spec.beta:"), "{status:?}");
    let runs = app
        .runs()
        .list_runs(pb::ListRunsRequest::default())
        .await
        .expect("list")
        .into_inner();
    assert!(runs.runs.is_empty(), "nothing was created: {runs:?}");

    // Accepted: the learner acts; the workers declare a driving expert; or the run is on a
    // built-in simulator, whose expert `apprentice worker` drives with.
    let mut learner = human(continuous_spec(3, 10, 2));
    learner.name = "learner-acts".into();
    learner.beta = Some(learner_acts());
    create_run(&app, learner).await;
    exponential.name = "local-expert".into();
    if let Some(labeling) = exponential.labeling.as_mut() {
        labeling.local_expert = true;
    }
    let run = create_run(&app, exponential).await;
    let labeling = run.spec.and_then(|s| s.labeling).expect("labeling");
    assert!(labeling.local_expert, "the spec keeps the declaration");
    let mut builtin = human(continuous_spec(4, 10, 2));
    builtin.name = "cartpole-people".into();
    builtin.action_space = Some(pb::ActionSpace {
        kind: Some(pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: 2 })),
    });
    builtin.learner = None;
    builtin.environment = Some(pb::Environment {
        name: "cartpole".into(),
        ..Default::default()
    });
    create_run(&app, builtin).await;
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn action_names_must_fit_the_action_space() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = human(discrete_spec(3, 4));
    spec.beta = Some(learner_acts());
    spec.action_names = vec!["noop".into(), "fire".into()];
    let status = refused(&app, spec.clone()).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with(
            "spec.action_names: has 2 names; the action space needs one per action: 4"
        ),
        "{status:?}"
    );
    spec.action_names = vec!["noop".into(), "fire".into(), "left".into(), "\n".into()];
    let status = refused(&app, spec.clone()).await;
    assert!(
        status.message().starts_with("spec.action_names[3]:"),
        "{status:?}"
    );
    spec.action_names[3] = "right".into();
    let run = create_run(&app, spec).await;
    assert_eq!(
        run.spec.expect("spec").action_names,
        ["noop", "fire", "left", "right"]
    );
    app.server.shutdown().await.expect("clean shutdown");
}
