//! A trained version as ONNX through the real server: `GET /v1/runs/{id}/policy.onnx` and
//! `Policies.GetPolicyOnnx`, run by tract on 1,000 states against `Policies.Act` over gRPC,
//! `apprentice export policy` writing the same model, and the errors for what is not there.

use apprentice::proto as pb;
use tract_onnx::prelude::*;

use crate::common::*;

const STATES: usize = 1000;

/// A ridge run over random Fourier features (standardised), trained on one iteration of the
/// linear expert's labels, at version 2.
async fn trained_run(app: &TestApp) -> String {
    let mut spec = continuous_spec(3, 200, 1);
    spec.name = "onnx".into();
    spec.feature_map = Some(pb::FeatureMapSpec {
        kind: Some(pb::feature_map_spec::Kind::RandomFourier(
            pb::RandomFourierSpec {
                features: 32,
                bandwidth: 1.5,
                seed: 3,
            },
        )),
    });
    let run = create_run(app, spec).await;
    let session = open_session(app, &run.id).await;
    let batches = (0..4)
        .map(|b| {
            batch(
                &session.session_id,
                b + 1,
                steps(b, b as u32 * 50, 50, 3, 1),
            )
        })
        .collect();
    for ack in stream(app, batches).await {
        ack.expect("the batch is acked");
    }
    let update = wait_for_version(app, &run.id, 1).await;
    assert_eq!(update.version, 2);
    run.id
}

/// `STATES` states of 3 values in [-1.5, 1.5], past where the expert labeled.
fn probe() -> Vec<f32> {
    (0..STATES * 3)
        .map(|i| ((i * 7919 % 3001) as f32 / 1000.0) - 1.5)
        .collect()
}

fn run_onnx(model: &[u8], observations: &[f32]) -> Vec<f32> {
    let plan = tract_onnx::onnx()
        .model_for_read(&mut &model[..])
        .expect("tract reads the model")
        .into_optimized()
        .expect("tract optimises it")
        .into_runnable()
        .expect("a plan");
    let input: Tensor =
        tract_ndarray::Array2::from_shape_vec((observations.len() / 3, 3), observations.to_vec())
            .expect("states × 3")
            .into();
    let outputs = plan.run(tvec![input.into()]).expect("the model runs");
    assert_eq!(outputs.len(), 1, "a continuous policy has one output");
    outputs[0]
        .to_array_view::<f32>()
        .expect("float32 actions")
        .iter()
        .copied()
        .collect()
}

async fn onnx_over_http(app: &TestApp, query: &str) -> reqwest::Response {
    http()
        .get(format!("{}/v1/runs/{query}", app.server.http_url()))
        .send()
        .await
        .expect("the server answers")
}

#[tokio::test]
async fn the_served_onnx_model_acts_as_act_does_and_the_cli_writes_the_same() {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let app = spawn_app_in(dir.path(), 256).await;
    let run_id = trained_run(&app).await;

    let response = onnx_over_http(&app, &format!("{run_id}/policy.onnx")).await;
    assert_eq!(response.status(), 200);
    assert_eq!(
        response.headers()["content-disposition"],
        format!("attachment; filename=\"{run_id}-v2.onnx\"").as_str()
    );
    let model = response.bytes().await.expect("the model").to_vec();

    let observations = probe();
    let onnx = run_onnx(&model, &observations);
    let act = act_newest(&app, &run_id, &observations).await;
    assert_eq!(act.version, 2);
    let mut worst = 0.0f32;
    let mut inside = 0;
    for (s, action) in act.actions.iter().enumerate() {
        for (k, &want) in action.values.iter().enumerate() {
            let got = onnx[s * 2 + k];
            worst = worst.max((got - want).abs());
            inside += usize::from(want > [-1.0, 0.0][k] && want < 1.0);
        }
    }
    assert!(worst <= 1e-5, "the largest difference is {worst}");
    // Most actions are inside the bounds, so the comparison is of the fit, not of the clips.
    assert!(inside > STATES, "{inside} of {} values inside", 2 * STATES);

    // gRPC gives the same model; so does the command line, written to a file.
    let grpc = app
        .policies()
        .get_policy_onnx(pb::GetPolicyOnnxRequest {
            run_id: run_id.clone(),
            version: 2,
            observation: pb::OnnxObservation::Unspecified as i32,
        })
        .await
        .expect("GetPolicyOnnx")
        .into_inner();
    assert_eq!((grpc.version, &grpc.model), (2, &model));
    let out = dir.path().join("policy.onnx");
    // The binary is a client of this process's server: it runs beside the runtime, not on it.
    let cli = |extra: &[&str]| {
        let mut command = tokio::process::Command::new(env!("CARGO_BIN_EXE_apprentice"));
        command
            .args(["export", "policy", "--run", &run_id, "--out"])
            .arg(&out)
            .args(extra)
            .env("APPRENTICE_SERVER", app.server.grpc_url())
            .env("APPRENTICE_TOKEN", WORKER_TOKEN)
            .env("RUST_LOG", "warn")
            .kill_on_drop(true);
        async move {
            tokio::time::timeout(std::time::Duration::from_secs(60), command.output())
                .await
                .expect("the command ends within a minute")
                .expect("the binary runs")
        }
    };
    let written = cli(&[]).await;
    assert!(written.status.success(), "{written:?}");
    assert_eq!(std::fs::read(&out).expect("the file"), model);
    let again = cli(&["--version", "1"]).await;
    assert!(!again.status.success());
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("already exists; pass --force"),
        "{again:?}"
    );
    let initial = cli(&["--version", "1", "--force"]).await;
    assert!(initial.status.success(), "{initial:?}");
    // Version 1 is π̂₁: all weights zero, so clip(0) in every state.
    let zeros = run_onnx(&std::fs::read(&out).expect("the file"), &observations[..30]);
    assert_eq!(zeros, vec![0.0; 20]);
    let missing = cli(&["--version", "9", "--force"]).await;
    assert!(!missing.status.success());
    assert!(
        String::from_utf8_lossy(&missing.stderr).contains("no policy version 9"),
        "{missing:?}"
    );
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .expect("the folder")
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[tokio::test]
async fn a_version_or_run_that_is_not_there_and_a_bad_input_type_are_named() {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let app = spawn_app_in(dir.path(), 256).await;
    let run = create_run(&app, continuous_spec(3, 50, 1)).await;

    let error = |response: reqwest::Response| async move {
        let status = response.status().as_u16();
        let body: serde_json::Value = response.json().await.expect("a JSON error");
        let message = body["error"].as_str().unwrap_or_default().to_string();
        (status, body["field"].clone(), message)
    };
    let (status, field, message) =
        error(onnx_over_http(&app, &format!("{}/policy.onnx?version=4", run.id)).await).await;
    assert_eq!(
        (status, field.as_str()),
        (404, Some("version")),
        "{message}"
    );
    assert!(
        message.contains("version: run")
            && message.contains("has no policy version 4 (newest is 1)"),
        "{message}"
    );
    let (status, field, message) = error(onnx_over_http(&app, "run-nope/policy.onnx").await).await;
    assert_eq!((status, field.as_str()), (404, Some("run_id")), "{message}");
    assert!(message.contains("no run \"run-nope\""), "{message}");
    let (status, field, message) =
        error(onnx_over_http(&app, &format!("{}/policy.onnx?observation=float64", run.id)).await)
            .await;
    assert_eq!(
        (status, field.as_str()),
        (400, Some("observation")),
        "{message}"
    );
    let unauthenticated = reqwest::Client::new()
        .get(format!(
            "{}/v1/runs/{}/policy.onnx",
            app.server.http_url(),
            run.id
        ))
        .send()
        .await
        .expect("an answer");
    assert_eq!(unauthenticated.status(), 401);

    let grpc = |version: u32, observation: i32| {
        let mut policies = app.policies();
        let run_id = run.id.clone();
        async move {
            policies
                .get_policy_onnx(pb::GetPolicyOnnxRequest {
                    run_id,
                    version,
                    observation,
                })
                .await
        }
    };
    let status = grpc(4, 0).await.expect_err("no version 4");
    assert_eq!(status.code(), tonic::Code::NotFound);
    assert!(status.message().contains("version"), "{status:?}");
    let status = grpc(0, 7).await.expect_err("no such input type");
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(status.message().contains("observation"), "{status:?}");
    let uint8 = grpc(0, pb::OnnxObservation::Uint8 as i32)
        .await
        .expect("version 1 as uint8")
        .into_inner();
    assert_eq!(uint8.version, 1);
}
