//! Each kind of policy, exported and run by tract (a pure-Rust ONNX runtime) on 1,000 seeded
//! observations, against `Policy::act` in process: continuous actions within 1e-5, discrete
//! ones identical, probabilities within 1e-6.

use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tract_onnx::prelude::*;

use super::*;
use crate::domain::space::Action;
use crate::domain::FeatureMapSpec;
use crate::learn::beta::BetaPolicy;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::features::Standardization;
use crate::learn::mlp::Mlp;
use crate::learn::model::{ActContext, Part, Policy, Structure};
use crate::learn::{FeatureMap, LinearPolicy};

const STATES: usize = 1000;

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// A linear part on `spec` over `n` inputs, standardised with a made-up mean and scale when
/// `standardize`, with seeded weights of a few units.
fn linear(
    spec: &FeatureMapSpec,
    n: usize,
    space: &ActionSpace,
    standardize: bool,
    seed: u64,
) -> Part {
    let mut r = rng(seed);
    let mut map = FeatureMap::new(spec, n).expect("a valid map");
    if standardize {
        let mean = (0..n).map(|_| normal(&mut r) * 0.5).collect();
        let scale = (0..n).map(|_| 0.2 + r.random::<f64>()).collect();
        map = map
            .with_standardization(Some(Standardization::new(mean, scale).expect("valid")))
            .expect("as many inputs");
    }
    let weights = DMatrix::from_fn(space.outputs(), map.dim(), |_, _| normal(&mut r) * 2.0);
    Part::Linear(LinearPolicy::new(map, weights, space.clone()).expect("a valid policy"))
}

fn rff(features: usize) -> FeatureMapSpec {
    FeatureMapSpec::RandomFourier {
        features,
        bandwidth: 1.3,
        seed: 5,
    }
}

fn box2() -> ActionSpace {
    ActionSpace::Continuous {
        low: vec![-1.0, 0.0],
        high: vec![1.0, f32::INFINITY],
    }
}

fn mlp(n: usize, outputs: usize, seed: u64) -> Mlp {
    let mut m = Mlp::new(n, &[16, 16], outputs, seed).expect("valid sizes");
    let mut r = rng(seed + 100);
    let mean = (0..n).map(|_| normal(&mut r) as f32).collect();
    let scale = (0..n).map(|_| 0.5 + r.random::<f32>()).collect();
    m.set_normalisation(mean, scale).expect("one per input");
    m
}

fn single(part: Part, space: ActionSpace) -> Policy {
    Policy::new(Structure::Single, vec![part], space, None).expect("a valid policy")
}

/// `STATES` observations of `dim` values, normal around 0 with scale `spread`.
fn observations(dim: usize, spread: f64, seed: u64) -> Vec<f32> {
    let mut r = rng(seed);
    (0..STATES * dim)
        .map(|_| (normal(&mut r) * spread) as f32)
        .collect()
}

/// `STATES` uint8 observations and what the server reads them as (b / 255).
fn pixels(dim: usize, seed: u64) -> (Vec<u8>, Vec<f32>) {
    let mut r = rng(seed);
    let bytes: Vec<u8> = (0..STATES * dim).map(|_| r.random()).collect();
    let values = crate::domain::observation_from_bytes(&bytes);
    (bytes, values)
}

/// The exported model's outputs for the inputs, run by tract.
fn run_model(policy: &Policy, input: ObservationInput, inputs: TVec<TValue>) -> TVec<TValue> {
    let bytes = policy_to_onnx(
        policy,
        input,
        ModelFacts {
            run_id: "run-test",
            version: 3,
        },
    );
    let model = tract_onnx::onnx()
        .model_for_read(&mut bytes.as_slice())
        .expect("tract reads the model")
        .into_optimized()
        .expect("tract types and optimises the graph")
        .into_runnable()
        .expect("a runnable plan");
    model.run(inputs).expect("the model runs")
}

/// What each state's context is: the step and the draw.
fn contexts(seed: u64) -> Vec<ActContext> {
    let mut r = rng(seed);
    (0..STATES)
        .map(|_| ActContext {
            t: r.random_range(0..120),
            draw: r.random::<f64>(),
        })
        .collect()
}

/// Runs `policy`'s graph on `observation` (float32 values, or the bytes when given) and checks
/// every state's action and probabilities against the policy in process.
fn check(policy: &Policy, values: &[f32], bytes: Option<&[u8]>) -> f64 {
    let dim = policy.input_dim();
    let contexts = contexts(99);
    let observation: Tensor = match bytes {
        None => tract_ndarray::Array2::from_shape_vec((STATES, dim), values.to_vec())
            .expect("STATES × dim")
            .into(),
        Some(b) => tract_ndarray::Array2::from_shape_vec((STATES, dim), b.to_vec())
            .expect("STATES × dim")
            .into(),
    };
    let mut inputs: TVec<TValue> = tvec![observation.into()];
    match policy.structure {
        Structure::PerTimestep { .. } => {
            let t: Vec<i64> = contexts.iter().map(|c| i64::from(c.t)).collect();
            inputs.push(tensor1(&t).into());
        }
        Structure::Mixture { .. } => {
            let draw: Vec<f64> = contexts.iter().map(|c| c.draw).collect();
            inputs.push(tensor1(&draw).into());
        }
        _ => {}
    }
    let input = if bytes.is_some() {
        ObservationInput::Uint8
    } else {
        ObservationInput::Float32
    };
    let outputs = run_model(policy, input, inputs);
    let mut worst = 0.0f64;
    let mut discrete_checked = 0;
    for (s, (obs, context)) in values.chunks_exact(dim).zip(&contexts).enumerate() {
        let want = policy.act(obs, *context);
        match &want {
            Action::Continuous(v) => {
                let got = outputs[0].to_array_view::<f32>().expect("float32 actions");
                for (k, &w) in v.iter().enumerate() {
                    let diff = f64::from((got[[s, k]] - w).abs());
                    assert!(
                        diff <= 1e-5,
                        "state {s}, dimension {k}: {} against {w}",
                        got[[s, k]]
                    );
                    worst = worst.max(diff);
                }
            }
            Action::Discrete(a) => {
                let got = outputs[0].to_array_view::<i64>().expect("int64 actions");
                assert_eq!(got[[s]], i64::from(*a), "state {s}");
                discrete_checked += 1;
            }
            Action::MultiDiscrete(a) => {
                let got = outputs[0].to_array_view::<i64>().expect("int64 actions");
                for (k, &w) in a.iter().enumerate() {
                    assert_eq!(got[[s, k]], i64::from(w), "state {s}, component {k}");
                }
                discrete_checked += 1;
            }
        }
        if let Some(p) = policy.probabilities(obs, *context) {
            let got = outputs[1]
                .to_array_view::<f32>()
                .expect("float32 probabilities");
            for (k, &w) in p.iter().enumerate() {
                let diff = (f64::from(got[[s, k]]) - w).abs();
                assert!(
                    diff <= 1e-6,
                    "state {s}, probability {k}: {} against {w}",
                    got[[s, k]]
                );
            }
        }
    }
    assert_eq!(
        outputs.len(),
        1 + usize::from(policy.action_space.is_categorical())
    );
    if policy.action_space.is_categorical() {
        assert_eq!(discrete_checked, STATES);
    }
    worst
}

/// No one action is taken in more than 90 % of the states (a check that sees only clipped or
/// constant actions would prove little).
fn assert_varied(policy: &Policy, values: &[f32], what: &str) {
    let dim = policy.input_dim();
    let actions: Vec<Action> = values
        .chunks_exact(dim)
        .zip(contexts(99))
        .map(|(obs, c)| policy.act(obs, c))
        .collect();
    let most = actions
        .iter()
        .map(|a| actions.iter().filter(|b| *b == a).count())
        .max()
        .unwrap_or(0);
    assert!(
        most < STATES * 9 / 10,
        "{what}: one action is taken in {most} of {STATES} states"
    );
}

#[test]
fn ridge_over_identity_rff_and_polynomial_features_acts_as_in_process() {
    for (spec, n, standardize) in [
        (FeatureMapSpec::Identity, 5, false),
        (FeatureMapSpec::Identity, 5, true),
        // 11 inputs: the dot products use the eight partial sums and a remainder.
        (rff(48), 11, true),
        (rff(16), 3, false),
        (FeatureMapSpec::Polynomial { degree: 2 }, 4, true),
    ] {
        let policy = single(linear(&spec, n, &box2(), standardize, 1), box2());
        let values = observations(n, 1.5, 2);
        assert_varied(&policy, &values, &format!("{spec:?}"));
        let worst = check(&policy, &values, None);
        assert!(worst <= 1e-5, "{spec:?}: {worst}");
    }
}

#[test]
fn logistic_and_multi_discrete_heads_take_the_same_argmax() {
    let discrete = ActionSpace::Discrete { n: 4 };
    let multi = ActionSpace::MultiDiscrete {
        nvec: vec![3, 2, 4],
    };
    for (spec, space) in [
        (FeatureMapSpec::Identity, discrete.clone()),
        (rff(32), discrete.clone()),
        (FeatureMapSpec::Polynomial { degree: 2 }, discrete),
        (FeatureMapSpec::Identity, multi.clone()),
        (rff(32), multi),
    ] {
        let what = format!("{spec:?} {space:?}");
        let policy = single(linear(&spec, 6, &space, true, 3), space);
        let values = observations(6, 1.0, 4);
        assert_varied(&policy, &values, &what);
        check(&policy, &values, None);
    }
}

#[test]
fn ensembles_average_their_members_as_in_process() {
    let continuous = box2();
    let discrete = ActionSpace::Discrete { n: 3 };
    let multi = ActionSpace::MultiDiscrete { nvec: vec![2, 3] };
    for space in [continuous, discrete, multi] {
        // Members that mostly agree, as bootstrapped ones do: two alike, a third and an MLP.
        let mut parts: Vec<Part> = [10, 10, 11]
            .into_iter()
            .map(|seed| linear(&rff(24), 4, &space, true, seed))
            .collect();
        parts.push(Part::Mlp(mlp(4, space.outputs(), 7)));
        let what = format!("ensemble {space:?}");
        let policy = Policy::new(Structure::Ensemble, parts, space, None).expect("valid");
        let values = observations(4, 1.5, 5);
        assert_varied(&policy, &values, &what);
        check(&policy, &values, None);
    }
}

#[test]
fn smile_mixtures_and_forward_training_choose_the_acting_part_from_their_inputs() {
    for space in [
        box2(),
        ActionSpace::Discrete { n: 3 },
        ActionSpace::MultiDiscrete { nvec: vec![2, 2] },
    ] {
        let parts = |seed: u64| -> Vec<Part> {
            (0..3)
                .map(|j| linear(&FeatureMapSpec::Identity, 3, &space, j == 1, seed + j))
                .collect()
        };
        let mixture = Policy::new(
            Structure::Mixture {
                weights: vec![0.2, 0.5, 0.3],
            },
            parts(20),
            space.clone(),
            None,
        )
        .expect("valid");
        let forward = Policy::new(
            Structure::PerTimestep { steps_per_part: 25 },
            parts(30),
            space.clone(),
            None,
        )
        .expect("valid");
        let values = observations(3, 1.0, 6);
        for policy in [mixture, forward] {
            assert_varied(&policy, &values, &format!("{:?}", policy.structure));
            check(&policy, &values, None);
            // Each part acts for some states: the choice is exercised, not one part throughout.
            let acting: std::collections::BTreeSet<usize> = contexts(99)
                .iter()
                .map(|c| {
                    let part = policy.acting_part(*c).expect("one part acts");
                    policy
                        .parts
                        .iter()
                        .position(|p| std::ptr::eq(p, part))
                        .expect("a part of the policy")
                })
                .collect();
            assert_eq!(acting.len(), 3);
        }
    }
}

#[test]
fn mlps_act_as_in_process_to_float32_rounding() {
    for space in [
        box2(),
        ActionSpace::Discrete { n: 5 },
        ActionSpace::MultiDiscrete { nvec: vec![3, 3] },
    ] {
        let policy = single(Part::Mlp(mlp(7, space.outputs(), 11)), space);
        let values = observations(7, 1.0, 8);
        assert_varied(&policy, &values, &format!("{:?}", policy.structure));
        check(&policy, &values, None);
    }
}

#[test]
fn cnns_read_channels_frame_stacks_extras_and_uint8_pixels() {
    // Two stacked RGB frames of 9 × 8 and one extra value, read as float32.
    let rgb = CnnConfig {
        height: 9,
        width: 8,
        image_channels: 3,
        frames: 2,
        extra: 1,
        channels: vec![4, 6],
        kernels: vec![3, 2],
        strides: vec![2, 1],
        dense: vec![12, 8],
    };
    let mut cnn = Cnn::new(rgb, 3, 12).expect("a valid network");
    cnn.set_extra_normalisation(vec![0.4], vec![2.0])
        .expect("one extra");
    let policy = single(Part::Cnn(Box::new(cnn)), ActionSpace::Discrete { n: 3 });
    let values = observations(policy.input_dim(), 0.5, 9);
    assert_varied(&policy, &values, &format!("{:?}", policy.structure));
    check(&policy, &values, None);
    assert_eq!(
        ObservationInput::natural_for(&policy),
        ObservationInput::Float32
    );

    // A grayscale image alone, as uint8 pixels, with a continuous action.
    let gray = CnnConfig {
        height: 10,
        width: 10,
        channels: vec![4],
        kernels: vec![3],
        strides: vec![2],
        dense: vec![8],
        ..CnnConfig::default()
    };
    let space = box2();
    let cnn = Cnn::new(gray, 2, 13).expect("a valid network");
    let policy = single(Part::Cnn(Box::new(cnn)), space);
    assert_eq!(
        ObservationInput::natural_for(&policy),
        ObservationInput::Uint8
    );
    let (bytes, values) = pixels(policy.input_dim(), 10);
    assert_varied(&policy, &values, &format!("{:?}", policy.structure));
    check(&policy, &values, Some(&bytes));
}

#[test]
fn ppo_beta_policies_act_with_each_betas_mean_on_the_box() {
    let (low, high) = (vec![-2.0f32, 0.0], vec![2.0f32, 0.5]);
    let mut beta = BetaPolicy::new(5, 16, low.clone(), high.clone(), 14).expect("valid");
    // Heads of tens of units: softplus is linear above 30, and some heads pass it.
    beta.network_mut().scale_last_layer(4000.0);
    let space = ActionSpace::Continuous { low, high };
    let policy = single(Part::Beta(beta.clone()), space);
    let values = observations(5, 1.0, 15);
    let heads_above = values
        .chunks_exact(5)
        .filter(|obs| {
            beta.network()
                .forward(obs)
                .expect("finite")
                .iter()
                .take(4)
                .any(|&h| h > 30.0)
        })
        .count();
    assert!(
        heads_above > 10,
        "{heads_above} states have a head above 30"
    );
    assert_varied(&policy, &values, &format!("{:?}", policy.structure));
    check(&policy, &values, None);
}

#[test]
fn the_signature_and_metadata_say_what_the_graph_takes_and_returns() {
    let space = ActionSpace::MultiDiscrete { nvec: vec![3, 2] };
    let policy = Policy::new(
        Structure::PerTimestep { steps_per_part: 4 },
        vec![
            linear(&FeatureMapSpec::Identity, 2, &space, false, 1),
            linear(&FeatureMapSpec::Identity, 2, &space, false, 2),
        ],
        space,
        None,
    )
    .expect("valid");
    let model = policy_model(
        &policy,
        ObservationInput::Float32,
        ModelFacts {
            run_id: "run-abc",
            version: 7,
        },
    );
    assert_eq!(model.ir_version, Some(IR_VERSION));
    assert_eq!(model.opset_import[0].version, Some(OPSET));
    let graph = model.graph.as_ref().expect("a graph");
    let names = |values: &[pb::ValueInfoProto]| -> Vec<String> {
        values.iter().filter_map(|v| v.name.clone()).collect()
    };
    assert_eq!(names(&graph.input), [OBSERVATION, STEP]);
    assert_eq!(names(&graph.output), [ACTION, PROBABILITIES]);
    let doc = model.doc_string.clone().unwrap_or_default();
    assert!(
        doc.contains("observation float32[batch, 2], t int64[batch]")
            && doc.contains("action int64[batch, 2], probabilities float32[batch, 5]"),
        "{doc}"
    );
    let meta: Vec<(String, String)> = model
        .metadata_props
        .iter()
        .map(|e| {
            (
                e.key.clone().unwrap_or_default(),
                e.value.clone().unwrap_or_default(),
            )
        })
        .collect();
    assert!(meta.contains(&("apprentice.run_id".into(), "run-abc".into())));
    assert!(meta.contains(&("apprentice.version".into(), "7".into())));
    assert!(meta.contains(&("apprentice.structure".into(), "per_timestep".into())));
    // Every value is produced once: no name is written by two nodes.
    let mut outputs: Vec<&String> = graph.node.iter().flat_map(|n| &n.output).collect();
    let count = outputs.len();
    outputs.sort();
    outputs.dedup();
    assert_eq!(outputs.len(), count);
}
