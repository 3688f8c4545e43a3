//! Tests of the artifact's forms: every structure and part kind through the stored bytes and
//! the wire artifact and back equal, formats 1 and 2 from fixed bytes, the stored layout pinned,
//! damaged bytes refused with a typed error, and the JSON's shape.

mod fixtures;

use nalgebra::DMatrix;
use sha2::{Digest, Sha256};

use self::fixtures::{boxed, fixture_policies, unhex, FORMAT_2};
use super::stored::{decode, encode, map_keys, shared_maps, FORMAT};
use super::*;
use crate::domain::{ActionSpace, FeatureMapSpec};
use crate::learn::beta::BetaPolicy;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::features::Standardization;
use crate::learn::mlp::{Dense, Mlp};
use crate::learn::model::{ExpertNoise, Part, Policy, Structure};
use crate::learn::{FeatureMap, LinearPolicy};

fn rff(features: usize, input_dim: usize, seed: u64) -> FeatureMap {
    let spec = FeatureMapSpec::RandomFourier {
        features,
        bandwidth: 0.7,
        seed,
    };
    FeatureMap::new(&spec, input_dim).expect("a valid map")
}

/// A linear part on `map` with weights that differ in every entry.
fn linear(map: &FeatureMap, space: &ActionSpace, salt: f64) -> Part {
    let weights = DMatrix::from_fn(space.outputs(), map.dim(), |r, c| {
        ((r * 31 + c * 7) as f64 * 0.37 + salt).sin()
    });
    Part::Linear(LinearPolicy::new(map.clone(), weights, space.clone()).expect("valid"))
}

/// The stored bytes of `policy` (with made-up map keys), checked to read back equal; and its
/// wire artifact, checked the same way.
fn round_trip(policy: &Policy) -> Vec<u8> {
    let maps: Vec<FeatureMap> = shared_maps(policy).into_iter().cloned().collect();
    let keys: Vec<i64> = (0..maps.len() as i64).map(|j| 40 + 3 * j).collect();
    let bytes = encode(policy, &keys);
    assert_eq!(bytes[0], FORMAT);
    assert_eq!(map_keys(&bytes).expect("the keys"), keys);
    assert_eq!(&decode(&bytes, &maps).expect("reads back"), policy);
    let wire = WirePolicy::from(policy);
    assert_eq!(&Policy::try_from(wire).expect("reads back"), policy);
    bytes
}

fn policies() -> Vec<Policy> {
    let discrete = ActionSpace::Discrete { n: 3 };
    let multi = ActionSpace::MultiDiscrete {
        nvec: vec![3, 2, 4],
    };
    let identity = FeatureMap::new(&FeatureMapSpec::Identity, 4).expect("valid");
    let (a, b) = (rff(16, 4, 1), rff(8, 4, 2));
    let mut mlp = Mlp::new(4, &[5, 3], 2, 9).expect("valid");
    mlp.set_normalisation(vec![0.5, -1.0, 0.0, 2.0], vec![1.0, 0.25, 3.0, 0.5])
        .expect("valid");
    let cnn_config = CnnConfig {
        height: 9,
        width: 8,
        extra: 2,
        channels: vec![2, 3],
        kernels: vec![3, 2],
        strides: vec![2, 1],
        dense: vec![4],
        ..CnnConfig::default()
    };
    let cnn = Cnn::new(cnn_config, 3, 5).expect("valid");
    let stacked_rgb = CnnConfig {
        height: 7,
        width: 6,
        image_channels: 3,
        frames: 2,
        extra: 1,
        channels: vec![3, 4, 2],
        kernels: vec![3, 2, 2],
        strides: vec![1, 1, 2],
        dense: vec![5, 4],
    };
    let stacked_rgb = Cnn::new(stacked_rgb, 2, 6).expect("valid");
    let beta = BetaPolicy::new(4, 6, vec![-1.5, -1.5], vec![2.0, 2.0], 3).expect("valid");
    let standardization = |salt: f64| {
        Some(
            Standardization::new(
                vec![0.5 + salt, -1.0, 0.0, 2.0],
                vec![1.0, 0.25, 3.0 + salt, 0.5],
            )
            .expect("valid"),
        )
    };
    let polynomial = FeatureMap::new(&FeatureMapSpec::Polynomial { degree: 2 }, 4)
        .and_then(|m| m.with_standardization(standardization(0.0)))
        .expect("valid");
    let (a1, a2) = (
        a.with_standardization(standardization(1.0)).expect("valid"),
        a.with_standardization(standardization(2.0)).expect("valid"),
    );
    vec![
        // SMILe's parts: one Ω under two standardisations, a polynomial and a plain map.
        Policy::new(
            Structure::Mixture {
                weights: vec![0.25, 0.25, 0.25, 0.25],
            },
            vec![
                linear(&a1, &discrete, 0.0),
                linear(&a2, &discrete, 1.0),
                linear(&polynomial, &discrete, 2.0),
                linear(&a, &discrete, 3.0),
            ],
            discrete.clone(),
            None,
        )
        .expect("valid"),
        Policy::single(linear(&polynomial, &boxed(2), 0.3), boxed(2)),
        Policy::new(
            Structure::Ensemble,
            (0..2).map(|j| linear(&a1, &multi, j as f64)).collect(),
            multi.clone(),
            Some(ExpertNoise::RandomAction { probability: 0.1 }),
        )
        .expect("valid"),
        Policy::new(
            Structure::Single,
            vec![linear(&identity, &boxed(2), 0.1)],
            boxed(2),
            Some(ExpertNoise::Gaussian {
                covariance: vec![0.3, 0.1, 0.1, 0.2],
            }),
        )
        .expect("valid"),
        Policy::new(
            Structure::Ensemble,
            (0..3).map(|j| linear(&a, &discrete, j as f64)).collect(),
            discrete.clone(),
            Some(ExpertNoise::RandomAction { probability: 0.15 }),
        )
        .expect("valid"),
        Policy::new(
            Structure::Mixture {
                weights: vec![0.2, 0.3, 0.5],
            },
            vec![
                linear(&a, &discrete, 0.0),
                linear(&b, &discrete, 1.0),
                linear(&identity, &discrete, 2.0),
            ],
            discrete.clone(),
            None,
        )
        .expect("valid"),
        Policy::new(
            Structure::PerTimestep { steps_per_part: 4 },
            vec![Part::Mlp(mlp.clone()), Part::Mlp(mlp)],
            boxed(2),
            None,
        )
        .expect("valid"),
        Policy::single(Part::Cnn(Box::new(cnn)), discrete),
        Policy::single(Part::Cnn(Box::new(stacked_rgb)), boxed(2)),
        Policy::single(Part::Beta(beta), boxed(2)),
    ]
}

#[test]
fn every_structure_and_part_kind_reads_back_equal() {
    let policies = policies();
    for policy in &policies {
        round_trip(policy);
    }
    // The ensemble names its one map once, the mixture its two distinct maps, and the
    // standardised mixture its one Ω once.
    assert_eq!(shared_maps(&policies[4]).len(), 1);
    assert_eq!(shared_maps(&policies[5]).len(), 2);
    assert_eq!(shared_maps(&policies[3]).len(), 0);
    assert_eq!(shared_maps(&policies[0]).len(), 1);
    assert_eq!(shared_maps(&policies[1]).len(), 0);
}

/// A version written in format 1 (before standardisation and the polynomial map) reads back
/// as the identity and random Fourier policy it was.
#[test]
fn format_1_still_reads() {
    let map = rff(3, 2, 8);
    let mut bytes = vec![1];
    let push_u32 = |bytes: &mut Vec<u8>, v: u32| bytes.extend_from_slice(&v.to_le_bytes());
    push_u32(&mut bytes, 1); // one shared map
    bytes.extend_from_slice(&17i64.to_le_bytes());
    bytes.push(1); // discrete
    push_u32(&mut bytes, 2);
    bytes.push(1); // ensemble
    bytes.push(0); // no noise
    push_u32(&mut bytes, 2); // two parts
    let weights = |dim: usize| DMatrix::from_fn(2, dim, |r, c| (r * 10 + c) as f64 * 0.5);
    for (j, dim) in [(0u32, 3usize), (1, 6)] {
        bytes.push(0); // linear
        push_u32(&mut bytes, 2);
        push_u32(&mut bytes, j);
        push_u32(&mut bytes, 2);
        push_u32(&mut bytes, dim as u32);
        for w in weights(dim).as_slice() {
            bytes.extend_from_slice(&w.to_le_bytes());
        }
    }
    assert_eq!(map_keys(&bytes).expect("keys"), vec![17]);
    let policy = decode(&bytes, std::slice::from_ref(&map)).expect("format 1 reads");
    let space = ActionSpace::Discrete { n: 2 };
    let identity = FeatureMap::new(&FeatureMapSpec::Identity, 2).expect("valid");
    let expected = Policy::new(
        Structure::Ensemble,
        vec![
            Part::Linear(LinearPolicy::new(identity, weights(3), space.clone()).expect("ok")),
            Part::Linear(LinearPolicy::new(map, weights(6), space.clone()).expect("ok")),
        ],
        space,
        None,
    )
    .expect("valid");
    assert_eq!(policy, expected);
    // Written again, it is format 3 and reads back equal.
    round_trip(&policy);
}

/// The layout of format 2, written out by hand: a count or dimension as a u32, a list as its
/// count and values.
fn format_2_dense(out: &mut Vec<u8>, layer: &Dense) {
    let u32s = |out: &mut Vec<u8>, v: usize| out.extend_from_slice(&(v as u32).to_le_bytes());
    u32s(out, layer.outputs());
    u32s(out, layer.inputs());
    for values in [layer.weights_row_major(), layer.bias().as_slice().to_vec()] {
        u32s(out, values.len());
        values
            .iter()
            .for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
    }
}

/// Versions written in format 2 read back as the policies they were, from fixed bytes: the
/// fixed CNN as part 2 (its bytes as that part's layout says) and a layered one as part 4.
#[test]
fn format_2_still_reads() {
    let fixtures = fixture_policies();
    assert_eq!(fixtures.len(), FORMAT_2.len());
    for ((policy, maps, keys), text) in fixtures.iter().zip(FORMAT_2) {
        let bytes = unhex(text);
        assert_eq!(bytes[0], 2);
        assert_eq!(&map_keys(&bytes).expect("the keys"), keys);
        assert_eq!(&decode(&bytes, maps).expect("format 2 reads"), policy);
    }
    // format · no maps · space · single · no noise · one part: its tag after 16 bytes for a
    // discrete space, 36 for a box of two dimensions (two [f32] of 2).
    let (fixed, layered) = (unhex(FORMAT_2[3]), unhex(FORMAT_2[4]));
    assert_eq!(fixed[16], 2, "the fixed network");
    assert_eq!(layered[36], 4, "a network of chosen layers");
    let Part::Cnn(c) = &fixtures[3].0.parts[0] else {
        panic!("a CNN")
    };
    let mut part = vec![2u8];
    for v in [3u32, 3, 1, 1, 2, 2, 1, 1, 1, 2] {
        part.extend_from_slice(&v.to_le_bytes());
    }
    for layer in c.conv_layers().iter().chain(c.hidden_layers()) {
        format_2_dense(&mut part, layer);
    }
    format_2_dense(&mut part, c.output_layer());
    for values in [c.extra_mean(), c.extra_scale()] {
        part.extend_from_slice(&(values.len() as u32).to_le_bytes());
        values
            .iter()
            .for_each(|v| part.extend_from_slice(&v.to_le_bytes()));
    }
    assert_eq!(&fixed[16..], &part[..]);
}

/// The SHA-256 of each fixture policy's format 3 bytes. A change here is a change of the
/// stored layout: it takes a new format byte, with format 3's types kept to read what was
/// stored (see the module documentation).
const FORMAT_3_DIGESTS: [&str; 5] = [
    "b18f60cdbd1687df3b4cc68a44d1a54edae9843a28af31c9cba26181930f3b1a",
    "b0513ac511e1f8a7eec21370d7eaf3fe8dfa1689210cb192cdc7baa1bfd6c4c2",
    "5bed33af877f38d88d8e607fbff55c4a4f1ee325df9b9e20410cf9d8f4f82509",
    "53608d8ed1f89cec88973383f551d31b5f2865aebb98de8a58eef2fe61902fe6",
    "3c29cd98ca0f9cee61369dbc1c5f2267a2850a0c6505df99eeee1ef1c4d057a4",
];

#[test]
fn format_3_layout_is_pinned() {
    for ((policy, maps, keys), digest) in fixture_policies().iter().zip(FORMAT_3_DIGESTS) {
        let bytes = encode(policy, keys);
        assert_eq!(&decode(&bytes, maps).expect("reads back"), policy);
        let found: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(found, digest, "the format 3 bytes of {policy:?}");
    }
}

#[test]
fn a_random_fourier_part_stores_its_weights_and_no_omega() {
    // Logistic regression on 32 inputs with D = 512: 4 classes × 545 features, five members.
    let map = rff(512, 32, 7);
    let space = ActionSpace::Discrete { n: 4 };
    let members = (0..5).map(|j| linear(&map, &space, j as f64)).collect();
    let policy = Policy::new(Structure::Ensemble, members, space, None).expect("valid");
    let bytes = round_trip(&policy);
    let weights = 5 * 4 * 545 * 8;
    assert!(
        // Per member a few bytes of shape and basis; the rest is the header.
        bytes.len() >= weights && bytes.len() < weights + 192,
        "{} bytes for {weights} bytes of weights",
        bytes.len()
    );
    let json = serde_json::to_string(&policy).expect("serializable").len();
    assert!(
        json > 20 * bytes.len(),
        "JSON {json} bytes, binary {}",
        bytes.len()
    );
    // One member alone: its weights, and Ω (stored once per run) no longer in every version.
    let single = Policy::single(policy.parts[0].clone(), policy.action_space.clone());
    let bytes = round_trip(&single).len();
    let json = serde_json::to_string(&single).expect("serializable").len();
    assert!(bytes < 4 * 545 * 8 + 80, "{bytes} bytes");
    eprintln!("logistic 4 x 545 on RFF 512 x 32: JSON {json} bytes, binary {bytes} bytes");
}

/// Every cut is an error, a byte more is one, a missing map is one, and any flipped byte makes
/// reading return (an error or some valid policy), never panic.
fn assert_damage_is_refused(bytes: &[u8], maps: &[FeatureMap]) {
    for end in 0..bytes.len() {
        assert!(decode(&bytes[..end], maps).is_err(), "cut at {end}");
    }
    let mut longer = bytes.to_vec();
    longer.push(0);
    assert_eq!(
        decode(&longer, maps).expect_err("a byte after the end"),
        ArtifactError::TrailingBytes(1)
    );
    if !maps.is_empty() {
        assert!(
            matches!(
                decode(bytes, &maps[1..]),
                Err(ArtifactError::MapCount { .. })
            ),
            "a map missing"
        );
    }
    // Every byte flipped in turn (a sample of positions for the big ones).
    let step = (bytes.len() / 2000).max(1);
    for at in (0..bytes.len()).step_by(step) {
        let mut damaged = bytes.to_vec();
        damaged[at] ^= 0xA5;
        let _ = decode(&damaged, maps);
    }
}

#[test]
fn damaged_bytes_are_an_error_never_a_panic() {
    for policy in policies() {
        let maps: Vec<FeatureMap> = shared_maps(&policy).into_iter().cloned().collect();
        let keys: Vec<i64> = (1..=maps.len() as i64).collect();
        assert_damage_is_refused(&encode(&policy, &keys), &maps);
    }
    // The same of the format 2 reader.
    for ((_, maps, _), text) in fixture_policies().iter().zip(FORMAT_2) {
        assert_damage_is_refused(&unhex(text), maps);
    }
}

#[test]
fn errors_say_what_is_wrong_and_where() {
    let policy = &policies()[5];
    let maps: Vec<FeatureMap> = shared_maps(policy).into_iter().cloned().collect();
    let bytes = encode(policy, &[7, 9]);
    assert_eq!(decode(&[], &maps), Err(ArtifactError::Truncated));
    assert_eq!(decode(&[9, 0], &maps), Err(ArtifactError::UnknownFormat(9)));
    assert_eq!(map_keys(&[9]), Err(ArtifactError::UnknownFormat(9)));
    assert_eq!(
        decode(&bytes[..bytes.len() - 1], &maps),
        Err(ArtifactError::Truncated)
    );
    assert_eq!(
        decode(&bytes, &maps[..1]),
        Err(ArtifactError::MapCount { named: 2, given: 1 })
    );
    // A map of other inputs than the part reads: the builder's refusal, at the part's map.
    let wrong = vec![maps[0].clone(), rff(8, 3, 2)];
    let err = decode(&bytes, &wrong).expect_err("a map of 3 inputs for a part of 4");
    assert_eq!(err.field(), "parts[1].feature_map");
    assert!(matches!(err.cause(), ArtifactError::Invalid(_)), "{err}");
    // On the wire: the weights of part 0 one short.
    let mut wire = WirePolicy::from(policy);
    let PartArtifact::Linear(part) = &mut wire.parts[0] else {
        panic!("a linear part")
    };
    part.weights.pop();
    let err = Policy::try_from(wire).expect_err("weights short");
    assert_eq!(err.field(), "parts[0].weights");
    assert!(
        matches!(err.cause(), ArtifactError::BadCount { found, .. } if *found == 3 * 21 - 1),
        "{err}"
    );
    let field = crate::domain::FieldError::from(err);
    assert_eq!(field.field, "parts[0].weights");
    // A layer that refuses its numbers: the network's own error, at the layer.
    let mut wire = WirePolicy::from(&policies()[6]);
    let PartArtifact::Mlp(mlp) = &mut wire.parts[1] else {
        panic!("an MLP part")
    };
    mlp.layers[1].bias[0] = f32::NAN;
    let err = Policy::try_from(wire).expect_err("a NaN bias");
    assert_eq!(err.field(), "parts[1].layers[1]");
    assert!(
        matches!(err.cause(), ArtifactError::InvalidNetwork(_)),
        "{err}"
    );
    // A Beta part's bounds out of order: the bound named.
    let mut wire = WirePolicy::from(&policies()[9]);
    let PartArtifact::Beta(beta) = &mut wire.parts[0] else {
        panic!("a Beta part")
    };
    beta.high[1] = -2.0;
    let err = Policy::try_from(wire).expect_err("high below low");
    assert_eq!(err.field(), "parts[0].high[1]");
    assert_eq!(err.cause(), &ArtifactError::Bounds);
}

/// The JSON of every kind of part and map: the wire's field names, a `kind` beside each part's
/// and map's numbers, the structure's name, and a single linear policy also at the top level.
#[test]
fn the_json_is_the_wire_with_kinds() {
    let facts = || json::VersionFacts {
        run_id: "r",
        version: 3,
        trained_after_iteration: 2,
        dataset_size: 40,
        created_at_ms: 5,
        evaluation: None,
    };
    let to_json = |policy: &Policy| -> serde_json::Value {
        let bytes = json::to_vec(facts(), &WirePolicy::from(policy)).expect("serializable");
        serde_json::from_slice(&bytes).expect("JSON")
    };
    let policies = policies();
    let mixture = to_json(&policies[0]);
    assert_eq!(mixture["run_id"], "r");
    assert_eq!(mixture["version"], 3);
    assert_eq!(mixture["trained_after_iteration"], 2);
    assert_eq!(mixture["dataset_size"], 40);
    assert_eq!(mixture["created_at_ms"], 5);
    assert_eq!(mixture["evaluation"], serde_json::Value::Null);
    assert_eq!(mixture["structure"], "mixture");
    assert_eq!(
        mixture["mixture_weights"],
        serde_json::json!([0.25, 0.25, 0.25, 0.25])
    );
    assert_eq!(
        mixture["action_space"],
        serde_json::json!({"discrete": {"n": 3}})
    );
    assert_eq!(mixture["feature_map"], serde_json::Value::Null);
    assert_eq!(mixture["outputs"], 0);
    assert_eq!(mixture["weights"], serde_json::json!([]));
    let parts = mixture["parts"].as_array().expect("parts");
    let kinds: Vec<&str> = parts
        .iter()
        .map(|p| p["feature_map"]["kind"].as_str().expect("a kind"))
        .collect();
    assert_eq!(
        kinds,
        [
            "random_fourier",
            "random_fourier",
            "polynomial",
            "random_fourier"
        ]
    );
    assert!(parts.iter().all(|p| p["kind"] == "linear"));
    let rff = &parts[0]["feature_map"];
    assert_eq!(rff["input_dim"], 4);
    assert_eq!(rff["features"], 16);
    assert_eq!(rff["omega"].as_array().map(Vec::len), Some(64));
    assert_eq!(rff["phase"].as_array().map(Vec::len), Some(16));
    assert!(rff["scale"].is_f64());
    assert_eq!(rff["input_mean"], serde_json::json!([1.5, -1.0, 0.0, 2.0]));
    assert_eq!(parts[2]["feature_map"]["degree"], 2);
    assert!(
        parts[3]["feature_map"].get("input_mean").is_none(),
        "no standardisation"
    );
    assert_eq!(parts[0]["outputs"], 3);
    assert_eq!(parts[0]["features"], 21);
    // Row-major: weights[r * features + c] is W[r, c].
    let Part::Linear(first) = &policies[0].parts[0] else {
        panic!("a linear part")
    };
    assert_eq!(parts[0]["weights"][21 + 2], first.weights[(1, 2)]);

    // A single linear policy: the same part at the top level too.
    let single = to_json(&policies[3]);
    assert_eq!(single["structure"], "single");
    assert_eq!(
        single["feature_map"],
        serde_json::json!({"kind": "identity", "input_dim": 4})
    );
    assert_eq!(single["outputs"], 2);
    assert_eq!(single["features"], 5);
    assert_eq!(single["weights"], single["parts"][0]["weights"]);
    assert_eq!(
        single["expert_noise"],
        serde_json::json!([0.3, 0.1, 0.1, 0.2])
    );
    assert_eq!(
        single["action_space"],
        serde_json::json!({"continuous": {"low": [-1.5, -1.5], "high": [2.0, 2.0]}})
    );

    let per_timestep = to_json(&policies[6]);
    assert_eq!(per_timestep["structure"], "per_timestep");
    assert_eq!(per_timestep["steps_per_part"], 4);
    let mlp = &per_timestep["parts"][0];
    assert_eq!(mlp["kind"], "mlp");
    assert_eq!(mlp["input_mean"], serde_json::json!([0.5, -1.0, 0.0, 2.0]));
    let layer = &mlp["layers"][1];
    assert_eq!(layer["inputs"], 5);
    assert_eq!(layer["outputs"], 3);
    assert_eq!(layer["weights"].as_array().map(Vec::len), Some(15));
    assert_eq!(layer["bias"].as_array().map(Vec::len), Some(3));

    let cnn = &to_json(&policies[8])["parts"][0];
    assert_eq!(cnn["kind"], "cnn");
    for (field, value) in [
        ("height", 7),
        ("width", 6),
        ("extra", 1),
        ("channels", 3),
        ("frames", 2),
    ] {
        assert_eq!(cnn[field], value, "{field}");
    }
    assert_eq!(cnn["kernels"], serde_json::json!([3, 2, 2]));
    assert_eq!(cnn["strides"], serde_json::json!([1, 1, 2]));
    assert_eq!(cnn["conv"].as_array().map(Vec::len), Some(3));
    assert_eq!(cnn["hidden"]["outputs"], 5);
    assert_eq!(cnn["more_hidden"][0]["outputs"], 4);
    assert_eq!(cnn["output"]["outputs"], 2);
    assert_eq!(cnn["extra_mean"].as_array().map(Vec::len), Some(1));

    let beta = &to_json(&policies[9])["parts"][0];
    assert_eq!(beta["kind"], "beta");
    assert_eq!(beta["network"]["kind"], "mlp");
    assert_eq!(beta["network"]["layers"].as_array().map(Vec::len), Some(3));
    assert_eq!(beta["low"], serde_json::json!([-1.5, -1.5]));
    assert_eq!(beta["high"], serde_json::json!([2.0, 2.0]));

    let ensemble = to_json(&policies[2]);
    assert_eq!(ensemble["structure"], "ensemble");
    assert_eq!(ensemble["expert_noise"], serde_json::json!([0.1]));
    assert_eq!(
        ensemble["action_space"],
        serde_json::json!({"multi_discrete": {"nvec": [3, 2, 4]}})
    );
}
