//! The linear learners on raw observations: the input standardisation fitted on D at the first
//! fit, carried by every version and kept across refits and a restart; the degree-2
//! polynomial map; and the refusals of both, naming their fields.

use crate::common::*;
use apprentice::learn::model::{ActContext, Policy};
use apprentice::proto as pb;
use tonic::Code;

const DIM: u32 = 3;

fn rff() -> Option<pb::FeatureMapSpec> {
    Some(pb::FeatureMapSpec {
        kind: Some(pb::feature_map_spec::Kind::RandomFourier(
            pb::RandomFourierSpec {
                features: 32,
                bandwidth: 1.0,
                seed: 2,
            },
        )),
    })
}

fn polynomial() -> Option<pb::FeatureMapSpec> {
    Some(pb::FeatureMapSpec {
        kind: Some(pb::feature_map_spec::Kind::Polynomial(pb::PolynomialSpec {
            degree: 0,
        })),
    })
}

/// Observations in badly matched units: one in the hundreds around 500, one in thousandths,
/// one constant; `shift` moves the first.
fn badly_scaled(n: u32, t0: u32, shift: f32, version: u32) -> Vec<pb::Step> {
    (0..n)
        .map(|k| {
            let t = t0 + k;
            let u = ((t * 7) % 17) as f32 / 8.5 - 1.0;
            let v = ((t * 5 + 3) % 13) as f32 / 6.5 - 1.0;
            step(
                1,
                t,
                vec![300.0 * u + 500.0 + shift, 0.002 * v, 7.0],
                version,
            )
        })
        .collect()
}

/// Mean and population standard deviation of each input, in f64.
fn moments(steps: &[pb::Step]) -> (Vec<f64>, Vec<f64>) {
    let n = steps.len() as f64;
    let dim = steps[0].observation.len();
    let mean: Vec<f64> = (0..dim)
        .map(|j| {
            steps
                .iter()
                .map(|s| f64::from(s.observation[j]))
                .sum::<f64>()
                / n
        })
        .collect();
    let sd = (0..dim)
        .map(|j| {
            let var = steps
                .iter()
                .map(|s| (f64::from(s.observation[j]) - mean[j]).powi(2))
                .sum::<f64>()
                / n;
            var.sqrt()
        })
        .collect();
    (mean, sd)
}

fn feature_map(policy: &pb::Policy) -> &pb::FeatureMap {
    policy.feature_map.as_ref().expect("a single linear policy")
}

#[tokio::test]
async fn the_standardisation_is_fitted_on_d_and_kept_across_refits_and_a_restart() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(DIM, 40, 3);
    spec.feature_map = rff();
    let run = create_run(&app, spec).await;
    // Unset, and written out as the default for random Fourier features: on.
    let stored = get_run(&app, &run.id).await.spec.expect("spec").learner;
    let Some(pb::learner::Kind::Ridge(ridge)) = stored.and_then(|l| l.kind) else {
        panic!("a ridge learner")
    };
    assert_eq!(ridge.standardize, Some(true));
    // π̂₁ has nothing to standardise with yet.
    let initial = newest_policy(&app, &run.id).await;
    assert!(feature_map(&initial).input_mean.is_empty());

    let session = open_session(&app, &run.id).await;
    let first = badly_scaled(40, 0, 0.0, 1);
    let replies = stream(&app, vec![batch(&session.session_id, 1, first.clone())]).await;
    assert!(replies[0].is_ok());
    let v2 = wait_for_version(&app, &run.id, 1)
        .await
        .policy
        .expect("weights");
    let map = feature_map(&v2).clone();
    let (mean, sd) = moments(&first);
    assert_eq!(map.input_mean.len(), DIM as usize);
    for j in 0..2 {
        assert!(
            (map.input_mean[j] - mean[j]).abs() <= 1e-9 * mean[j].abs().max(1.0),
            "mean {j}: {} vs {}",
            map.input_mean[j],
            mean[j]
        );
        assert!(
            (map.input_scale[j] * sd[j] - 1.0).abs() < 1e-9,
            "scale {j}: {} vs 1/{}",
            map.input_scale[j],
            sd[j]
        );
    }
    // The constant input is centred, not blown up.
    assert_eq!((map.input_mean[2], map.input_scale[2]), (7.0, 1.0));

    // The server's Act and the policy read back from the wire (what workers evaluate) agree.
    let probe: Vec<f32> = badly_scaled(5, 100, 20.0, 2)
        .into_iter()
        .flat_map(|s| s.observation)
        .collect();
    let local = Policy::try_from(v2.clone()).expect("a valid policy");
    let acted = act_newest(&app, &run.id, &probe).await;
    for (k, action) in acted.actions.iter().enumerate() {
        let obs = &probe[k * DIM as usize..(k + 1) * DIM as usize];
        let apprentice::domain::Action::Continuous(values) =
            local.act(obs, ActContext { t: 0, draw: 0.0 })
        else {
            panic!("continuous")
        };
        assert_eq!(action.values, values, "state {k}");
    }

    // Iteration 2's data lies elsewhere; after a restart, its refit keeps the numbers of the
    // first fit (the ridge statistics were folded on them).
    app.server.shutdown().await.expect("clean shutdown");
    let app = spawn_app_in(dir.path(), 4096).await;
    let replies = stream(
        &app,
        vec![batch(
            &session.session_id,
            2,
            badly_scaled(40, 40, 250.0, 2),
        )],
    )
    .await;
    assert!(replies[0].is_ok());
    let v3 = wait_for_version(&app, &run.id, 2)
        .await
        .policy
        .expect("weights");
    assert_eq!(feature_map(&v3).input_mean, map.input_mean);
    assert_eq!(feature_map(&v3).input_scale, map.input_scale);
    assert_eq!(v3.dataset_size, 80);
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn logistic_regression_over_the_identity_standardises_when_asked() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = discrete_spec(DIM, 2);
    spec.learner = Some(pb::Learner {
        kind: Some(pb::learner::Kind::Logistic(pb::LogisticLearner {
            standardize: Some(true),
            ..Default::default()
        })),
    });
    spec.quota = Some(pb::Quota {
        episodes: 0,
        steps: 30,
    });
    let run = create_run(&app, spec).await;
    let session = open_session(&app, &run.id).await;
    let steps: Vec<pb::Step> = badly_scaled(30, 0, 0.0, 1)
        .into_iter()
        .map(|mut s| {
            let label = pb::Action {
                values: Vec::new(),
                index: u32::from(s.observation[0] > 500.0),
                ..Default::default()
            };
            s.expert_label = Some(label.clone());
            s.executed_action = Some(label.clone());
            s.learner_action = Some(label);
            s
        })
        .collect();
    let replies = stream(&app, vec![batch(&session.session_id, 1, steps)]).await;
    assert!(replies[0].is_ok());
    let v2 = wait_for_version(&app, &run.id, 1)
        .await
        .policy
        .expect("weights");
    let map = feature_map(&v2);
    assert!(matches!(map.kind, Some(pb::feature_map::Kind::Identity(_))));
    assert_eq!(map.input_mean.len(), DIM as usize);
    // A threshold at 500 in raw units is one at about 0 in standard ones: learned.
    let acted = act_newest(&app, &run.id, &[300.0, 0.0, 7.0, 700.0, 0.0, 7.0]).await;
    let actions: Vec<u32> = acted.actions.iter().map(|a| a.index).collect();
    assert_eq!(actions, vec![0, 1]);
    app.server.shutdown().await.expect("clean shutdown");
}

/// a = (0.3 x₀x₁ − 0.2 x₂², 0.5 + 0.2 x₀²): quadratic, inside the bounds for |x| ≤ 1.
fn quadratic_expert(x: &[f32]) -> [f32; 2] {
    [
        0.3 * x[0] * x[1] - 0.2 * x[2] * x[2],
        0.5 + 0.2 * x[0] * x[0],
    ]
}

#[tokio::test]
async fn a_polynomial_map_fits_a_quadratic_expert() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let mut spec = continuous_spec(DIM, 60, 1);
    spec.feature_map = polynomial();
    let run = create_run(&app, spec).await;
    let session = open_session(&app, &run.id).await;
    // States spread over [-0.8, 0.8]³ (a Weyl sequence per input), not on one curve.
    let steps: Vec<pb::Step> = (0..60u32)
        .map(|t| {
            let observation: Vec<f32> = [0.618_034f32, 0.414_213, 0.732_050]
                .iter()
                .map(|a| ((t as f32 + 1.0) * a).fract() * 1.6 - 0.8)
                .collect();
            let mut s = step(1, t, observation, 1);
            let label = continuous(&quadratic_expert(&s.observation));
            s.expert_label = Some(label.clone());
            s.executed_action = Some(label);
            s
        })
        .collect();
    let replies = stream(&app, vec![batch(&session.session_id, 1, steps)]).await;
    assert!(replies[0].is_ok());
    let v2 = wait_for_version(&app, &run.id, 1)
        .await
        .policy
        .expect("weights");
    // n + 1 + n(n + 1)/2 features, standardised by default.
    assert_eq!(v2.features, 3 + 1 + 6);
    let map = feature_map(&v2);
    assert!(matches!(
        map.kind,
        Some(pb::feature_map::Kind::Polynomial(pb::PolynomialFeatures {
            degree: 2
        }))
    ));
    assert_eq!(map.input_mean.len(), DIM as usize);
    for probe in [[0.3f32, -0.5, 0.2], [-0.7, 0.6, -0.4], [0.1, 0.1, 0.7]] {
        let acted = act_newest(&app, &run.id, &probe).await;
        let expected = quadratic_expert(&probe);
        assert_eq!(
            acted.actions[0].values.len(),
            expected.len(),
            "{probe:?}: acted {:?}, the expert {expected:?}",
            acted.actions[0].values
        );
        for (got, want) in acted.actions[0].values.iter().zip(expected) {
            assert!((got - want).abs() < 1e-3, "{probe:?}: {got} vs {want}");
        }
    }
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn refusals_name_the_field() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let refused = |spec: pb::RunSpec| {
        let mut runs = app.runs();
        async move {
            runs.create_run(pb::CreateRunRequest {
                spec: Some(spec),
                if_absent: false,
            })
            .await
            .expect_err("refused")
        }
    };
    // Past the polynomial map's size limit, with a way out in the message.
    let mut spec = discrete_spec(257, 2);
    spec.feature_map = polynomial();
    let status = refused(spec).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("spec.feature_map:")
            && status.message().contains("at most 256 inputs")
            && status.message().contains("random_fourier"),
        "{}",
        status.message()
    );
    // Ridge's d x d statistics allow fewer inputs.
    let mut spec = continuous_spec(90, 10, 1);
    spec.feature_map = polynomial();
    let status = refused(spec).await;
    assert!(
        status.message().starts_with("spec.observation_dim:")
            && status.message().contains("at most 89 inputs"),
        "{}",
        status.message()
    );
    let mut spec = continuous_spec(DIM, 10, 1);
    spec.feature_map = Some(pb::FeatureMapSpec {
        kind: Some(pb::feature_map_spec::Kind::Polynomial(pb::PolynomialSpec {
            degree: 3,
        })),
    });
    let status = refused(spec).await;
    assert!(
        status.message().starts_with("spec.feature_map.degree:"),
        "{}",
        status.message()
    );
    // Online mode has no D to fit on before the first step.
    let mut spec = continuous_spec(DIM, 10, 1);
    spec.online = true;
    spec.learner = Some(pb::Learner {
        kind: Some(pb::learner::Kind::Ridge(pb::RidgeLearner {
            lambda: None,
            standardize: Some(true),
        })),
    });
    let status = refused(spec.clone()).await;
    assert!(
        status.message().starts_with("spec.learner.standardize:"),
        "{}",
        status.message()
    );
    // Left unset, an online run over random Fourier features does not standardise.
    spec.learner = None;
    spec.feature_map = rff();
    let run = create_run(&app, spec).await;
    let stored = get_run(&app, &run.id).await.spec.expect("spec").learner;
    let Some(pb::learner::Kind::Ridge(ridge)) = stored.and_then(|l| l.kind) else {
        panic!("a ridge learner")
    };
    assert_eq!(ridge.standardize, Some(false));
    app.server.shutdown().await.expect("clean shutdown");
}
