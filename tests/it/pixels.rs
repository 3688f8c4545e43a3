//! Pixels as users have them: RGB frames (H × W × C, channels last), a frame stack the worker
//! builds (oldest frame first), a CNN whose layers the spec chooses, and uint8 observations
//! that travel and are stored as bytes and read as b / 255. Everything through gRPC against
//! the real server and its SQLite file.

use crate::common::*;
use apprentice::domain::{observation_from_bytes, Action};
use apprentice::learn::model::Policy;
use apprentice::proto as pb;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqlx::Row;

const SIDE: usize = 8;
const CHANNELS: usize = 3;
const FRAMES: usize = 2;
const FRAME: usize = SIDE * SIDE * CHANNELS;
const DIM: usize = FRAMES * FRAME;

/// A run over 8 × 8 RGB frames stacked twice, with a CNN of two chosen convolutions and one
/// dense layer, two discrete actions, one iteration of `steps` labeled steps.
fn pixel_spec(steps: u32) -> pb::RunSpec {
    let mut spec = discrete_spec(DIM as u32, 2);
    spec.name = "pixels".into();
    spec.quota = Some(pb::Quota { episodes: 0, steps });
    spec.iterations = 1;
    spec.learner = Some(pb::Learner {
        kind: Some(pb::learner::Kind::Cnn(pb::NeuralLearner {
            epochs: 40,
            batch_size: 32,
            learning_rate: 3e-3,
            image_height: SIDE as u32,
            image_width: SIDE as u32,
            image_channels: CHANNELS as u32,
            frame_stack: FRAMES as u32,
            conv: vec![
                pb::ConvLayer {
                    filters: 6,
                    kernel: 3,
                    stride: 1,
                },
                pb::ConvLayer {
                    filters: 8,
                    kernel: 3,
                    stride: 2,
                },
            ],
            dense: vec![16],
            ..Default::default()
        })),
    });
    spec
}

/// A stacked observation as uint8 pixels, (frame, y, x, channel) with the channel fastest, and
/// the expert's action: each frame has a dim noisy background and one bright 3 × 3 square, red
/// (channel 0) or blue (channel 2), at a random place. The expert acts 1 when the square of
/// the newest frame is red; the older frame's colour is a distractor, so only a network that
/// reads channels and the stack's order learns it.
fn pixel_state(rng: &mut ChaCha8Rng) -> (Vec<u8>, u32) {
    let mut pixels = vec![0u8; DIM];
    let mut newest_red = false;
    for f in 0..FRAMES {
        let frame = &mut pixels[f * FRAME..(f + 1) * FRAME];
        frame.iter_mut().for_each(|p| *p = rng.random_range(0..40));
        let red = rng.random_bool(0.5);
        let channel = if red { 0 } else { 2 };
        let (top, left) = (rng.random_range(0..SIDE - 2), rng.random_range(0..SIDE - 2));
        for y in top..top + 3 {
            for x in left..left + 3 {
                frame[(y * SIDE + x) * CHANNELS + channel] = 255;
            }
        }
        newest_red = red;
    }
    (pixels, u32::from(newest_red))
}

fn discrete(index: u32) -> pb::Action {
    pb::Action {
        values: Vec::new(),
        index,
        indices: Vec::new(),
    }
}

/// A labeled step in state `pixels`, sent as bytes or as the floats b / 255.
fn pixel_step(t: u32, pixels: &[u8], label: u32, as_bytes: bool) -> pb::Step {
    let (observation, observation_bytes) = if as_bytes {
        (Vec::new(), pixels.to_vec())
    } else {
        (observation_from_bytes(pixels), Vec::new())
    };
    pb::Step {
        episode: 1,
        t,
        observation,
        observation_bytes,
        executed_action: Some(discrete(label)),
        learner_action: Some(discrete(0)),
        expert_label: Some(discrete(label)),
        policy_version: 1,
        beta: 1.0,
        expert_executed: true,
        ..Default::default()
    }
}

/// Streams `n` labeled pixel steps in batches of 100 and waits for version 2.
async fn train(app: &TestApp, run_id: &str, n: u32, as_bytes: bool, seed: u64) {
    let session = open_session(app, run_id).await;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let steps: Vec<pb::Step> = (0..n)
        .map(|t| {
            let (pixels, label) = pixel_state(&mut rng);
            pixel_step(t, &pixels, label, as_bytes)
        })
        .collect();
    let batches = steps
        .chunks(100)
        .enumerate()
        .map(|(i, chunk)| batch(&session.session_id, i as u64 + 1, chunk.to_vec()))
        .collect();
    for reply in stream(app, batches).await {
        reply.expect("every batch is committed");
    }
    wait_for_version(app, run_id, 1).await;
}

async fn act_bytes(
    app: &TestApp,
    run_id: &str,
    pixels: &[u8],
) -> Result<pb::ActResponse, tonic::Status> {
    app.policies()
        .act(pb::ActRequest {
            run_id: run_id.to_string(),
            observation_bytes: pixels.to_vec(),
            ..Default::default()
        })
        .await
        .map(tonic::Response::into_inner)
}

#[tokio::test]
async fn an_rgb_frame_stack_run_learns_the_pixel_expert_and_acts_as_its_weights_say() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, pixel_spec(600)).await;
    train(&app, &run.id, 600, false, 1).await;

    let newest = newest_policy(&app, &run.id).await;
    let Some(pb::policy_part::Kind::Cnn(part)) = &newest.parts[0].kind else {
        panic!("a CNN part")
    };
    assert_eq!((part.channels, part.frames, part.conv.len()), (3, 2, 2));
    assert_eq!(part.conv[0].inputs, 3 * 3 * (CHANNELS * FRAMES) as u32);
    let policy = Policy::try_from(newest.clone()).expect("valid weights");

    // Held-out states: the server's actions match the exported weights and the expert's.
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let held_out: Vec<(Vec<u8>, u32)> = (0..100).map(|_| pixel_state(&mut rng)).collect();
    let floats: Vec<f32> = held_out
        .iter()
        .flat_map(|(p, _)| observation_from_bytes(p))
        .collect();
    let acted = act_newest(&app, &run.id, &floats).await;
    let mut correct = 0;
    for ((pixels, label), action) in held_out.iter().zip(&acted.actions) {
        let local = policy.act(&observation_from_bytes(pixels), Default::default());
        assert_eq!(local, Action::Discrete(action.index));
        correct += usize::from(action.index == *label);
    }
    assert!(
        correct >= 90,
        "held-out agreement with the expert {correct}/100"
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn uint8_steps_are_stored_as_bytes_and_read_as_b_over_255() {
    if crate::common::on_postgres("uint8_steps_are_stored_as_bytes_and_read_as_b_over_255") {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, pixel_spec(300)).await;
    train(&app, &run.id, 300, true, 2).await;

    // The step rows hold a 4-byte marker and one byte a value, not four.
    let key = app.server.service.runs.run(&run.id).expect("run").key;
    let url = format!(
        "sqlite://{}?mode=ro",
        app.server
            .service
            .runs
            .database_path()
            .expect("a SQLite store")
            .display()
    );
    let pool = sqlx::SqlitePool::connect(&url)
        .await
        .expect("open read-only");
    let rows = sqlx::query("SELECT observation FROM steps WHERE run_key = ? ORDER BY id")
        .bind(key)
        .fetch_all(&pool)
        .await
        .expect("steps");
    assert_eq!(rows.len(), 300);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (first, _) = pixel_state(&mut rng);
    let blob: Vec<u8> = rows[0].get("observation");
    assert_eq!(blob.len(), 4 + DIM);
    assert_eq!(&blob[4..], &first[..]);
    assert_eq!(
        apprentice::store::codec::decode_observation(&blob),
        Some(observation_from_bytes(&first))
    );

    // Act reads bytes as the floats b / 255: the same actions both ways, and as the weights.
    let policy = Policy::try_from(newest_policy(&app, &run.id).await).expect("valid weights");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for _ in 0..10 {
        let (pixels, _) = pixel_state(&mut rng);
        let by_bytes = act_bytes(&app, &run.id, &pixels)
            .await
            .expect("act on bytes");
        let floats = observation_from_bytes(&pixels);
        let by_floats = act_newest(&app, &run.id, &floats).await;
        assert_eq!(by_bytes.actions, by_floats.actions);
        assert_eq!(
            policy.act(&floats, Default::default()),
            Action::Discrete(by_bytes.actions[0].index)
        );
    }
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn wrong_sizes_and_layers_are_refused_naming_the_field_and_write_nothing() {
    if crate::common::on_postgres(
        "wrong_sizes_and_layers_are_refused_naming_the_field_and_write_nothing",
    ) {
        return;
    }
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let run = create_run(&app, pixel_spec(100)).await;
    let session = open_session(&app, &run.id).await;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (pixels, label) = pixel_state(&mut rng);
    let good = pixel_step(0, &pixels, label, true);

    // One frame short (a stack of 1 sent to a run of 2), as bytes.
    let mut short = pixel_step(1, &pixels[..FRAME], label, true);
    short.t = 1;
    let replies = stream(
        &app,
        vec![batch(&session.session_id, 1, vec![good.clone(), short])],
    )
    .await;
    let status = replies[0].as_ref().expect_err("refused");
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(
        status.message().contains("steps[1].observation_bytes")
            && status.message().contains("has 192 bytes")
            && status.message().contains("2 x 8 x 8 x 3 image"),
        "{}",
        status.message()
    );
    // Both encodings at once.
    let mut both = good.clone();
    both.observation = vec![0.5; DIM];
    let session = open_session(&app, &run.id).await;
    let replies = stream(&app, vec![batch(&session.session_id, 1, vec![both])]).await;
    let status = replies[0].as_ref().expect_err("refused");
    assert!(
        status.message().contains("steps[0].observation_bytes"),
        "{}",
        status.message()
    );
    // Nothing of either batch was stored.
    let stored = app.server.service.runs.run(&run.id).expect("run");
    let key = stored.key;
    let url = format!(
        "sqlite://{}?mode=ro",
        app.server
            .service
            .runs
            .database_path()
            .expect("a SQLite store")
            .display()
    );
    let pool = sqlx::SqlitePool::connect(&url)
        .await
        .expect("open read-only");
    let count: i64 = sqlx::query("SELECT COUNT(*) AS n FROM steps WHERE run_key = ?")
        .bind(key)
        .fetch_one(&pool)
        .await
        .expect("count")
        .get("n");
    assert_eq!(count, 0);

    // Act: a wrong number of bytes names the field and the image.
    let status = act_bytes(&app, &run.id, &pixels[..DIM - 1])
        .await
        .expect_err("refused");
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(
        status.message().contains("observation_bytes"),
        "{}",
        status.message()
    );
    act_bytes(&app, &run.id, &pixels)
        .await
        .expect("one whole state acts");

    // Specs: an image bigger than the observation, a kernel that does not fit, too many layers.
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
    let mut spec = pixel_spec(100);
    spec.observation_dim = (DIM - 1) as u32;
    let status = refused(spec).await;
    assert!(
        status.message().contains("learner.image_height"),
        "{}",
        status.message()
    );
    let mut spec = pixel_spec(100);
    if let Some(pb::learner::Kind::Cnn(n)) = spec.learner.as_mut().and_then(|l| l.kind.as_mut()) {
        n.conv[1].kernel = 7;
    }
    let status = refused(spec).await;
    assert!(
        status.message().contains("learner.conv[1].kernel"),
        "{}",
        status.message()
    );
    let mut spec = pixel_spec(100);
    if let Some(pb::learner::Kind::Cnn(n)) = spec.learner.as_mut().and_then(|l| l.kind.as_mut()) {
        n.conv[0].stride = 0;
        n.dense = vec![16; 5];
    }
    let status = refused(spec).await;
    assert!(
        status.message().contains("learner.conv[0].stride"),
        "{}",
        status.message()
    );
    app.server.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn the_cnn_settings_travel_as_json_over_http_and_bad_ones_name_the_field() {
    let dir = tempfile::tempdir().expect("temp dir");
    let app = spawn_app_in(dir.path(), 4096).await;
    let base = app.server.http_url();
    let spec = |conv: serde_json::Value| {
        serde_json::json!({
            "name": "pixels-http",
            "observation_dim": DIM,
            "action_space": {"discrete": {"n": 2}},
            "algorithm": "dagger",
            "learner": {
                "kind": "cnn",
                "image_height": SIDE,
                "image_width": SIDE,
                "image_channels": CHANNELS,
                "frame_stack": FRAMES,
                "conv": conv,
                "dense": [16, 8]
            },
            "quota": {"steps": 100},
            "iterations": 1,
            "seed": 11
        })
    };
    let created = http()
        .post(format!("{base}/v1/runs"))
        .json(&spec(
            serde_json::json!([{"filters": 4, "kernel": 3, "stride": 2}]),
        ))
        .send()
        .await
        .expect("post");
    assert_eq!(created.status(), reqwest::StatusCode::CREATED);
    let run: serde_json::Value = created.json().await.expect("json");
    let id = run["id"].as_str().expect("an id");
    assert_eq!(run["spec"]["learner"]["conv"][0]["kernel"], 3);
    // The same settings over gRPC, and in the initial policy's network.
    let grpc = get_run(&app, id).await.spec.expect("spec");
    let Some(pb::learner::Kind::Cnn(n)) = grpc.learner.and_then(|l| l.kind) else {
        panic!("a CNN learner")
    };
    assert_eq!(
        (n.image_channels, n.frame_stack, n.dense),
        (3, 2, vec![16, 8])
    );
    let Some(pb::policy_part::Kind::Cnn(part)) =
        newest_policy(&app, id).await.parts[0].kind.clone()
    else {
        panic!("a CNN part")
    };
    assert_eq!((part.conv.len(), part.more_hidden.len()), (1, 1));

    let refused = http()
        .post(format!("{base}/v1/runs"))
        .json(&spec(
            serde_json::json!([{"filters": 4, "kernel": 17, "stride": 2}]),
        ))
        .send()
        .await
        .expect("post");
    assert_eq!(refused.status(), reqwest::StatusCode::BAD_REQUEST);
    let body = refused.text().await.expect("body");
    assert!(body.contains("learner.conv[0].kernel"), "{body}");
    app.server.shutdown().await.expect("clean shutdown");
}
