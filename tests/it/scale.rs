//! Fits past the in-memory budget: a logistic run whose feature matrix would not fit in the
//! trainer's 64 MiB streams D from SQLite page by page, and still learns.

use crate::common::*;
use apprentice::proto as pb;

/// The expert of the test: action 1 where x₀ + x₁ > 0, else 0.
fn expert(observation: &[f32]) -> u32 {
    u32::from(observation[0] + observation[1] > 0.0)
}

fn observation(k: u32) -> Vec<f32> {
    // A low-discrepancy spread over [-1, 1]⁴, the same on every run.
    (0..4)
        .map(|j| {
            ((k as f64 * [0.618_034, 0.754_878, 0.569_840, 0.831_254][j as usize]).fract() * 2.0
                - 1.0) as f32
        })
        .collect()
}

#[tokio::test]
async fn a_logistic_fit_too_large_to_hold_streams_its_data_and_learns_the_expert() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    // 16,384 steps × (4 + 1 + 600) features = 9.9 M values, past the 8 M held in memory.
    let n = 16_384u32;
    let mut spec = discrete_spec(4, 2);
    spec.learner = Some(pb::Learner {
        kind: Some(pb::learner::Kind::Logistic(pb::LogisticLearner::default())),
    });
    spec.feature_map = Some(pb::FeatureMapSpec {
        kind: Some(pb::feature_map_spec::Kind::RandomFourier(
            pb::RandomFourierSpec {
                features: 600,
                bandwidth: 1.0,
                seed: 3,
            },
        )),
    });
    spec.quota = Some(pb::Quota {
        episodes: 0,
        steps: n,
    });
    let run = create_run(&app, spec).await;
    let session = open_session(&app, &run.id).await;
    let batches = (0..n / 4096)
        .map(|b| {
            let steps = (0..4096)
                .map(|i| {
                    let k = b * 4096 + i;
                    let obs = observation(k);
                    let label = pb::Action {
                        values: Vec::new(),
                        index: expert(&obs),
                        ..Default::default()
                    };
                    let mut s = step(u64::from(b), i, obs, 1);
                    s.executed_action = Some(label.clone());
                    s.learner_action = Some(pb::Action::default());
                    s.expert_label = Some(label);
                    s
                })
                .collect();
            batch(&session.session_id, u64::from(b) + 1, steps)
        })
        .collect();
    assert!(stream(&app, batches).await.iter().all(Result::is_ok));
    let read_before = app.server.service.aggregate.rows_read();
    let update = wait_for_version(&app, &run.id, 1).await;
    let policy = update.policy.expect("the update carries the policy");
    assert_eq!(policy.dataset_size, u64::from(n));
    // The streamed fit reads D once per epoch; the exact fit would read it once.
    let read = app.server.service.aggregate.rows_read() - read_before;
    assert!(read >= 2 * u64::from(n), "rows read by the fit: {read}");

    let probes: Vec<Vec<f32>> = (0..500).map(|k| observation(1_000_003 + k * 7)).collect();
    let acted = act_newest(&app, &run.id, &probes.concat()).await;
    let agree = acted
        .actions
        .iter()
        .zip(&probes)
        .filter(|(a, obs)| a.index == expert(obs))
        .count();
    assert!(
        agree >= 475,
        "{agree} of 500 probe states agree with the expert"
    );
    app.server.shutdown().await.expect("clean shutdown");
}
