//! gymnasium's `MultiDiscrete` action spaces: refused specs and actions name the component,
//! and logistic regression, an ensemble of it and the MLP (one softmax per component) learn an
//! expert whose components follow different rules, acting through `Act` as the policy read
//! back from the wire does.

use crate::common::*;
use apprentice::learn::model::{ActContext, Policy};
use apprentice::proto as pb;
use tonic::Code;

const DIM: u32 = 2;
const NVEC: [u32; 2] = [3, 2];

fn multi_discrete(nvec: &[u32]) -> Option<pb::ActionSpace> {
    Some(pb::ActionSpace {
        kind: Some(pb::action_space::Kind::MultiDiscrete(
            pb::MultiDiscreteSpace {
                nvec: nvec.to_vec(),
            },
        )),
    })
}

fn spec(learner: Option<pb::learner::Kind>, steps: u32) -> pb::RunSpec {
    let mut spec = continuous_spec(DIM, steps, 1);
    spec.name = "multi-discrete".into();
    spec.action_space = multi_discrete(&NVEC);
    spec.learner = learner.map(|kind| pb::Learner { kind: Some(kind) });
    spec
}

fn indices(indices: Vec<u32>) -> pb::Action {
    pb::Action {
        indices,
        ..Default::default()
    }
}

/// Component 0 by the first value's third, component 1 by the sign of the second.
fn expert(x: &[f32]) -> Vec<u32> {
    let first = if x[0] < -0.33 {
        0
    } else if x[0] < 0.33 {
        1
    } else {
        2
    };
    vec![first, u32::from(x[1] > 0.0)]
}

fn labeled(n: u32) -> Vec<pb::Step> {
    (0..n)
        .map(|t| {
            let observation: Vec<f32> = [0.618_034f32, 0.414_213]
                .iter()
                .map(|a| ((t as f32 + 1.0) * a).fract() * 2.0 - 1.0)
                .collect();
            let action = indices(expert(&observation));
            let mut s = step(1, t, observation, 1);
            s.executed_action = Some(action.clone());
            s.learner_action = Some(indices(vec![0, 0]));
            s.expert_label = Some(action);
            s
        })
        .collect()
}

async fn refused(app: &TestApp, spec: pb::RunSpec) -> tonic::Status {
    app.runs()
        .create_run(pb::CreateRunRequest {
            spec: Some(spec),
            if_absent: false,
        })
        .await
        .expect_err("refused")
}

#[tokio::test]
async fn refusals_name_the_component() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut bad = spec(None, 10);
    bad.action_space = multi_discrete(&[3, 0, 2]);
    let status = refused(&app, bad).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("spec.action_space.nvec[1]:")
            && status.message().contains("component 1 has 0 actions"),
        "{}",
        status.message()
    );
    let mut empty = spec(None, 10);
    empty.action_space = multi_discrete(&[]);
    let status = refused(&app, empty).await;
    assert!(
        status.message().starts_with("spec.action_space.nvec:"),
        "{}",
        status.message()
    );
    let ridge = spec(
        Some(pb::learner::Kind::Ridge(pb::RidgeLearner::default())),
        10,
    );
    let status = refused(&app, ridge).await;
    assert!(
        status.message().starts_with("spec.learner:")
            && status.message().contains("multi-discrete"),
        "{}",
        status.message()
    );
    let mut online = spec(None, 10);
    online.online = true;
    let status = refused(&app, online).await;
    assert!(
        status.message().starts_with("spec.online:"),
        "{}",
        status.message()
    );

    // A step whose label has a component out of range, or too few components, is refused
    // naming the step, the field and the component; nothing of the batch is stored.
    let run = create_run(&app, spec(None, 10)).await;
    let session = open_session(&app, &run.id).await;
    let mut steps = labeled(3);
    steps[1].expert_label = Some(indices(vec![2, 2]));
    let replies = stream(&app, vec![batch(&session.session_id, 1, steps)]).await;
    let status = replies[0].as_ref().expect_err("refused");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains("steps[1].expert_label")
            && status
                .message()
                .contains("component 1 is 2, not below its 2 actions"),
        "{}",
        status.message()
    );
    let mut steps = labeled(3);
    steps[2].executed_action = Some(indices(vec![1]));
    let replies = stream(&app, vec![batch(&session.session_id, 1, steps)]).await;
    let status = replies[0].as_ref().expect_err("refused");
    assert!(
        status.message().contains("steps[2].executed_action")
            && status.message().contains("1 indices"),
        "{}",
        status.message()
    );
    assert_eq!(get_run(&app, &run.id).await.steps, 0);
    app.server.shutdown().await.expect("clean shutdown");
}

/// Fits `spec` on 200 labeled steps and checks that `Act` follows the expert on most probes,
/// and that the policy from the wire acts as `Act` does.
async fn learns(spec: pb::RunSpec, members: usize) {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, spec).await;
    let session = open_session(&app, &run.id).await;
    let replies = stream(&app, vec![batch(&session.session_id, 1, labeled(200))]).await;
    assert!(replies[0].is_ok(), "{:?}", replies[0]);
    let v2 = wait_for_version(&app, &run.id, 1)
        .await
        .policy
        .expect("weights");
    let local = Policy::try_from(v2).expect("a valid policy");
    assert_eq!(local.parts.len(), members);
    let probes: Vec<[f32; 2]> = (0..50)
        .map(|k| {
            let a = (k as f32 * 0.754_877).fract() * 1.8 - 0.9;
            let b = (k as f32 * 0.569_840).fract() * 1.8 - 0.9;
            [a, b]
        })
        .collect();
    let flat: Vec<f32> = probes.iter().flatten().copied().collect();
    let acted = act_newest(&app, &run.id, &flat).await;
    let mut right = 0;
    for (probe, action) in probes.iter().zip(&acted.actions) {
        assert_eq!(action.indices.len(), 2);
        assert!(action.values.is_empty());
        let apprentice::domain::Action::MultiDiscrete(local_action) =
            local.act(probe, ActContext::default())
        else {
            panic!("a multi-discrete action")
        };
        assert_eq!(action.indices, local_action, "{probe:?}");
        right += usize::from(action.indices == expert(probe));
    }
    assert!(right >= 44, "{right} of 50 probes as the expert");
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn logistic_regression_learns_one_softmax_per_component() {
    learns(spec(None, 200), 1).await;
}

#[tokio::test]
async fn an_ensemble_of_logistic_regressions_votes_per_component() {
    let mut spec = spec(None, 200);
    spec.ensemble = 3;
    learns(spec, 3).await;
}

#[tokio::test]
async fn the_mlp_learns_one_softmax_head_per_component() {
    learns(
        spec(
            Some(pb::learner::Kind::Mlp(pb::NeuralLearner {
                hidden: vec![32],
                epochs: 60,
                learning_rate: 0.01,
                class_weighted: true,
                ..Default::default()
            })),
            200,
        ),
        1,
    )
    .await;
}

#[tokio::test]
async fn people_label_multi_discrete_requests_over_http() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let mut human = spec(None, 120);
    human.labeling = Some(pb::Labeling {
        expert: pb::ExpertKind::Human as i32,
        // The uncertainty that orders the queue is computed from the components' softmaxes.
        order: pb::QueueOrder::MostUncertainFirst as i32,
        ..Default::default()
    });
    human.beta = Some(learner_acts());
    let run = create_run(&app, human).await;
    let session = open_session(&app, &run.id).await;
    let unlabeled: Vec<pb::Step> = labeled(120)
        .into_iter()
        .map(|mut s| {
            s.expert_label = None;
            s
        })
        .collect();
    let replies = stream(&app, vec![batch(&session.session_id, 1, unlabeled)]).await;
    assert!(replies[0].is_ok(), "{:?}", replies[0]);

    let client = http();
    let post = |path: String, body: serde_json::Value| {
        let client = client.clone();
        let url = format!("{base}{path}");
        async move {
            let response = client.post(url).json(&body).send().await.expect("request");
            let status = response.status();
            let body: serde_json::Value = response.json().await.unwrap_or_default();
            (status, body)
        }
    };
    let (status, lease) = post(
        format!("/v1/runs/{}/queue/lease", run.id),
        serde_json::json!({"labeler": "ann", "max": 120, "ttl_seconds": 300}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK, "{lease}");
    let requests = lease["requests"].as_array().expect("requests").clone();
    assert_eq!(requests.len(), 120);
    assert_eq!(
        requests[0]["learner_action"],
        serde_json::json!({"multi_discrete": [0, 0]})
    );
    let label = |r: &serde_json::Value| {
        let x: Vec<f32> = r["observation"]
            .as_array()
            .expect("observation")
            .iter()
            .map(|v| v.as_f64().expect("number") as f32)
            .collect();
        serde_json::json!({"request_id": r["request_id"], "action": {"multi_discrete": expert(&x)}})
    };
    // A label with a component out of range is refused, naming it; nothing is stored.
    let mut labels: Vec<serde_json::Value> = requests.iter().map(label).collect();
    labels[3]["action"] = serde_json::json!({"multi_discrete": [3, 0]});
    let (status, body) = post(
        format!("/v1/runs/{}/labels", run.id),
        serde_json::json!({"labeler": "ann", "lease_id": lease["lease_id"], "labels": labels}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::BAD_REQUEST, "{body}");
    assert!(
        body["error"]
            .as_str()
            .expect("message")
            .contains("component 0 is 3, not below its 3 actions"),
        "{body}"
    );
    let labels: Vec<serde_json::Value> = requests.iter().map(label).collect();
    let (status, body) = post(
        format!("/v1/runs/{}/labels", run.id),
        serde_json::json!({"labeler": "ann", "lease_id": lease["lease_id"], "labels": labels}),
    )
    .await;
    assert_eq!(status, reqwest::StatusCode::OK, "{body}");
    assert_eq!(body["accepted"], 120);
    let v2 = wait_for_version(&app, &run.id, 1).await;
    assert_eq!(v2.policy.expect("weights").dataset_size, 120);
    let acted = act_newest(&app, &run.id, &[0.7, -0.5, -0.7, 0.5]).await;
    let actions: Vec<Vec<u32>> = acted.actions.iter().map(|a| a.indices.clone()).collect();
    assert_eq!(actions, vec![vec![2, 0], vec![0, 1]]);
    app.server.shutdown().await.expect("clean shutdown");
}
