//! The compute pool under load: while eight runs fit at once, the server still answers health
//! checks, a small `Act` and a small batch of steps promptly, and every run publishes.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::common::*;
use apprentice::proto as pb;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

/// Runs fitting at once.
const RUNS: usize = 8;
/// Labeled steps per run: its quota, all of it fit in its first (and only) iteration.
const STEPS: u32 = 6144;

/// The worst answer a client may wait for while the runs fit. A starved runtime answers
/// only between fits, seconds apart; a served one within milliseconds.
const BOUND: Duration = Duration::from_secs(2);

/// A discrete run whose one fit is heavy: logistic regression on 512 random Fourier features
/// of 6144 steps.
fn heavy_spec(k: usize) -> pb::RunSpec {
    let mut spec = discrete_spec(4, 3);
    spec.name = format!("heavy-{k}");
    spec.learner = Some(pb::Learner {
        kind: Some(pb::learner::Kind::Logistic(pb::LogisticLearner::default())),
    });
    spec.feature_map = Some(pb::FeatureMapSpec {
        kind: Some(pb::feature_map_spec::Kind::RandomFourier(
            pb::RandomFourierSpec {
                features: 512,
                bandwidth: 1.0,
                seed: k as u64,
            },
        )),
    });
    spec.quota = Some(pb::Quota {
        episodes: 0,
        steps: STEPS,
    });
    spec
}

/// `STEPS` labeled steps of a three-action expert, in batches of 4096.
fn heavy_batches(session_id: &str) -> Vec<pb::StepBatch> {
    let steps: Vec<pb::Step> = (0..STEPS)
        .map(|k| {
            let observation: Vec<f32> = [0.618_034, 0.754_878, 0.569_840, 0.831_254]
                .iter()
                .map(|a| ((f64::from(k) * a).fract() * 2.0 - 1.0) as f32)
                .collect();
            let label = pb::Action {
                values: Vec::new(),
                index: u32::from(observation[0] > 0.0) + u32::from(observation[1] > 0.5),
                ..Default::default()
            };
            let mut s = step(0, k, observation, 1);
            s.executed_action = Some(label.clone());
            s.learner_action = Some(pb::Action::default());
            s.expert_label = Some(label);
            s
        })
        .collect();
    steps
        .chunks(4096)
        .zip(1..)
        .map(|(chunk, sequence)| batch(session_id, sequence, chunk.to_vec()))
        .collect()
}

/// The slowest of each kind of call, and how many were made.
#[derive(Debug, Default)]
struct Worst {
    health: Duration,
    act: Duration,
    ingest: Duration,
    probes: u32,
}

#[tokio::test]
async fn eight_runs_fitting_at_once_leave_health_act_and_ingest_answering() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let threads = app.server.service.core.pool.threads();
    let mut heavy = Vec::new();
    for k in 0..RUNS {
        let run = create_run(&app, heavy_spec(k)).await;
        let session = open_session(&app, &run.id).await;
        heavy.push((run.id, heavy_batches(&session.session_id)));
    }
    // The run the probes act on and send steps to; its quota is never met.
    let light = create_run(&app, continuous_spec(3, 1_000_000, 1)).await;
    let light_session = open_session(&app, &light.id).await;

    let started = Instant::now();
    let feeds: Vec<_> = heavy
        .iter()
        .map(|(_, batches)| stream(&app, batches.clone()))
        .collect();
    for acks in futures_util::future::join_all(feeds).await {
        assert!(acks.iter().all(Result::is_ok), "{acks:?}");
    }
    let fed = started.elapsed();
    let done = AtomicBool::new(false);
    let waits = async {
        let waits = heavy.iter().map(|(id, _)| wait_for_version(&app, id, 1));
        let published = futures_util::future::join_all(waits).await;
        done.store(true, Ordering::SeqCst);
        published
    };
    let probes = probe_until(&app, &light.id, &light_session.session_id, &done);
    let (published, worst) = tokio::join!(waits, probes);
    let fitted = started.elapsed();
    eprintln!(
        "{RUNS} runs on a pool of {threads}: fed in {fed:?}, all published after {fitted:?}; \
         {} probes, worst health {:?}, act {:?}, ingest {:?}",
        worst.probes, worst.health, worst.act, worst.ingest
    );
    for update in &published {
        assert_eq!(update.version, 2);
        assert_eq!(
            update.policy.as_ref().map(|p| p.dataset_size),
            Some(u64::from(STEPS))
        );
    }
    // The probes ran while the fits did: the fits took seconds, each probe milliseconds.
    assert!(worst.probes >= 10, "{worst:?}");
    assert!(worst.health < BOUND, "{worst:?}");
    assert!(worst.act < BOUND, "{worst:?}");
    assert!(worst.ingest < BOUND, "{worst:?}");
    let mut fits = Vec::new();
    for (id, _) in &heavy {
        fits.push(get_run(&app, id).await.iterations[0].fit_seconds);
    }
    eprintln!("fit seconds: {fits:.2?}");
    app.server.shutdown().await.expect("clean shutdown");
}

/// Times a health check, an `Act` of one state on `run_id` and a batch of 16 steps to it, over
/// and over, until `done`.
async fn probe_until(app: &TestApp, run_id: &str, session_id: &str, done: &AtomicBool) -> Worst {
    let mut health = HealthClient::new(app.channel.clone());
    let mut worst = Worst::default();
    let mut sequence = 0;
    while !done.load(Ordering::SeqCst) {
        let asked = Instant::now();
        health
            .check(HealthCheckRequest {
                service: String::new(),
            })
            .await
            .expect("health answers");
        worst.health = worst.health.max(asked.elapsed());
        let asked = Instant::now();
        let acted = act_newest(app, run_id, &[0.1, 0.2, 0.3]).await;
        worst.act = worst.act.max(asked.elapsed());
        assert_eq!(acted.actions.len(), 1);
        sequence += 1;
        let asked = Instant::now();
        let acks = stream(
            app,
            vec![batch(session_id, sequence, steps(sequence, 0, 16, 3, 1))],
        )
        .await;
        worst.ingest = worst.ingest.max(asked.elapsed());
        assert!(acks.iter().all(Result::is_ok), "{acks:?}");
        worst.probes += 1;
        // Paces the probes; it bounds nothing.
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    worst
}
