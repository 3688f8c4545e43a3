//! Fixed bytes of versions stored in format 2, written once by the format 2 writer before it
//! was removed, and the policies they hold. Every number of those policies is given exactly
//! (multiples of 1/8, no random draws, no libm), so the expected policies are the same on every
//! platform and in every later release, whatever the learners' initialisation becomes.

use nalgebra::DMatrix;

use crate::domain::{ActionSpace, FeatureMapSpec};
use crate::learn::beta::BetaPolicy;
use crate::learn::cnn::{Cnn, CnnConfig};
use crate::learn::features::Standardization;
use crate::learn::mlp::{Dense, Mlp};
use crate::learn::model::{ExpertNoise, Part, Policy, Structure};
use crate::learn::{FeatureMap, LinearPolicy};

/// A box of k dimensions, [-1.5, 2] each.
pub(super) fn boxed(k: usize) -> ActionSpace {
    ActionSpace::Continuous {
        low: vec![-1.5; k],
        high: vec![2.0; k],
    }
}

/// The bytes of a hex text.
pub(super) fn unhex(text: &str) -> Vec<u8> {
    (0..text.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&text[i..i + 2], 16).expect("hex"))
        .collect()
}

/// The n-th value of a pattern that differs in neighbouring entries: a multiple of 1/8 in
/// [-1, 1).
fn pattern(n: usize) -> f64 {
    ((n * 7 + 3) % 17) as f64 * 0.125 - 1.0
}

/// `layer`'s shape with patterned weights and biases.
fn patterned_dense(layer: &Dense, salt: usize) -> Dense {
    let (outputs, inputs) = (layer.outputs(), layer.inputs());
    let weights: Vec<f32> = (0..outputs * inputs)
        .map(|i| pattern(i + salt) as f32)
        .collect();
    let bias: Vec<f32> = (0..outputs).map(|i| pattern(i + salt + 5) as f32).collect();
    Dense::from_row_major(outputs, inputs, &weights, &bias).expect("valid")
}

fn patterned_mlp(mlp: &Mlp, salt: usize) -> Mlp {
    let layers = mlp
        .layers()
        .iter()
        .enumerate()
        .map(|(k, layer)| patterned_dense(layer, salt + k))
        .collect();
    let n = mlp.input_dim();
    let mean = (0..n).map(|i| pattern(i + salt) as f32 * 0.5).collect();
    let scale = (0..n).map(|i| 1.0 + (i as f32) * 0.25).collect();
    Mlp::from_layers(layers, mean, scale).expect("valid")
}

fn patterned_cnn(cnn: &Cnn, salt: usize) -> Cnn {
    let extra = cnn.config().extra;
    Cnn::from_parts(
        cnn.config().clone(),
        cnn.conv_layers()
            .iter()
            .enumerate()
            .map(|(k, l)| patterned_dense(l, salt + k))
            .collect(),
        cnn.hidden_layers()
            .iter()
            .enumerate()
            .map(|(k, l)| patterned_dense(l, salt + 10 + k))
            .collect(),
        patterned_dense(cnn.output_layer(), salt + 20),
        (0..extra).map(|i| pattern(i) as f32).collect(),
        (0..extra).map(|i| 0.5 + i as f32).collect(),
    )
    .expect("valid")
}

/// A random Fourier map of D features on n inputs with patterned Ω and b.
fn patterned_rff(features: usize, n: usize, salt: usize) -> FeatureMap {
    let omega = (0..features * n).map(|i| pattern(i + salt)).collect();
    let phase = (0..features).map(|i| pattern(i + salt + 3) + 1.0).collect();
    FeatureMap::from_random_fourier_parts(n, omega, phase, 0.5).expect("valid")
}

fn patterned_standardization(n: usize, salt: usize) -> Option<Standardization> {
    Some(
        Standardization::new(
            (0..n).map(|i| pattern(i + salt)).collect(),
            (0..n).map(|i| 0.5 + 0.25 * i as f64).collect(),
        )
        .expect("valid"),
    )
}

fn patterned_linear(map: &FeatureMap, space: &ActionSpace, salt: usize) -> Part {
    let weights = DMatrix::from_fn(space.outputs(), map.dim(), |r, c| {
        pattern(r * 31 + c * 5 + salt)
    });
    Part::Linear(LinearPolicy::new(map.clone(), weights, space.clone()).expect("valid"))
}

/// The policies of the format 2 fixtures, with the maps they name and those maps' keys.
pub(super) fn fixture_policies() -> Vec<(Policy, Vec<FeatureMap>, Vec<i64>)> {
    let n = 3;
    let space = boxed(2);
    let omega = patterned_rff(2, n, 0);
    let identity = FeatureMap::new(&FeatureMapSpec::Identity, n).expect("valid");
    let polynomial = FeatureMap::new(&FeatureMapSpec::Polynomial { degree: 2 }, n)
        .and_then(|m| m.with_standardization(patterned_standardization(n, 1)))
        .expect("valid");
    let mlp = patterned_mlp(&Mlp::new(n, &[4], 2, 1).expect("valid"), 2);
    let beta = BetaPolicy::new(n, 4, vec![-1.5; 2], vec![2.0; 2], 1).expect("valid");
    let beta = BetaPolicy::from_parts(
        patterned_mlp(beta.network(), 3),
        beta.low().to_vec(),
        beta.high().to_vec(),
    )
    .expect("valid");
    // Every part kind but the CNN, one Ω under two standardisations, and DART's noise.
    let every_kind = Policy::new(
        Structure::PerTimestep { steps_per_part: 3 },
        vec![
            patterned_linear(
                &omega
                    .with_standardization(patterned_standardization(n, 4))
                    .expect("valid"),
                &space,
                0,
            ),
            patterned_linear(
                &omega
                    .with_standardization(patterned_standardization(n, 5))
                    .expect("valid"),
                &space,
                1,
            ),
            patterned_linear(&polynomial, &space, 2),
            patterned_linear(&identity, &space, 3),
            Part::Mlp(mlp),
            Part::Beta(beta),
        ],
        space.clone(),
        Some(ExpertNoise::Gaussian {
            covariance: vec![0.25, 0.125, 0.125, 0.5],
        }),
    )
    .expect("valid");
    // SMILe's mixture over two distinct Ω and the identity.
    let discrete = ActionSpace::Discrete { n: 2 };
    let (a, b) = (patterned_rff(2, 2, 6), patterned_rff(3, 2, 7));
    let identity_2 = FeatureMap::new(&FeatureMapSpec::Identity, 2).expect("valid");
    let mixture = Policy::new(
        Structure::Mixture {
            weights: vec![0.25, 0.5, 0.25],
        },
        vec![
            patterned_linear(&a, &discrete, 0),
            patterned_linear(&b, &discrete, 1),
            patterned_linear(&identity_2, &discrete, 2),
        ],
        discrete.clone(),
        None,
    )
    .expect("valid");
    // An ensemble on a multi-discrete space with a random-action probability.
    let multi = ActionSpace::MultiDiscrete { nvec: vec![2, 3] };
    let ensemble = Policy::new(
        Structure::Ensemble,
        (0..2)
            .map(|j| patterned_linear(&identity_2, &multi, j))
            .collect(),
        multi,
        Some(ExpertNoise::RandomAction { probability: 0.125 }),
    )
    .expect("valid");
    // The fixed CNN (part 2) and one of chosen layers (part 4).
    let fixed = CnnConfig {
        height: 3,
        width: 3,
        extra: 1,
        channels: vec![1, 2],
        kernels: vec![2, 1],
        strides: vec![1, 1],
        dense: vec![2],
        ..CnnConfig::default()
    };
    let fixed = patterned_cnn(&Cnn::new(fixed, 2, 1).expect("valid"), 8);
    let layered = CnnConfig {
        height: 2,
        width: 2,
        image_channels: 1,
        frames: 2,
        extra: 0,
        channels: vec![1],
        kernels: vec![1],
        strides: vec![1],
        dense: vec![2, 2],
    };
    let layered = patterned_cnn(&Cnn::new(layered, 2, 1).expect("valid"), 9);
    vec![
        (every_kind, vec![omega], vec![17]),
        (mixture, vec![a, b], vec![17, 23]),
        (ensemble, vec![], vec![]),
        (
            Policy::single(Part::Cnn(Box::new(fixed)), discrete),
            vec![],
            vec![],
        ),
        (
            Policy::single(Part::Cnn(Box::new(layered)), space),
            vec![],
            vec![],
        ),
    ]
}

/// Format 2 bytes, as the format 2 writer (before format 3) wrote them for
/// [`fixture_policies`], in order, with their map keys.
pub(super) const FORMAT_2: [&str; 5] = [
    // every part kind but the CNN, per timestep, with a Gaussian noise (1274 bytes).
    concat!(
        "0201000000110000000000000000020000000000c0bf0000c0bf020000000000004000000040030300000001",
        "04000000000000000000d03f000000000000c03f000000000000c03f000000000000e03f0600000000030000",
        "00010000000003000000000000000000e83f000000000000e0bf000000000000d83f03000000000000000000",
        "e03f000000000000e83f000000000000f03f0200000006000000000000000000e4bf000000000000f03f0000",
        "00000000e0bf000000000000f0bf000000000000d8bf000000000000ecbf000000000000d0bf000000000000",
        "e8bf000000000000c0bf000000000000e4bf0000000000000000000000000000e0bf00030000000100000000",
        "03000000000000000000e0bf000000000000d83f000000000000ecbf03000000000000000000e03f00000000",
        "0000e83f000000000000f03f0200000006000000000000000000d03f000000000000d0bf000000000000d83f",
        "000000000000c0bf000000000000e03f0000000000000000000000000000e43f000000000000c03f00000000",
        "0000e83f000000000000d03f000000000000ec3f000000000000d83f00030000000000000002030000000000",
        "00000000d03f000000000000f0bf000000000000c0bf03000000000000000000e03f000000000000e83f0000",
        "00000000f03f020000000a000000000000000000f0bf000000000000e43f000000000000ecbf000000000000",
        "e83f000000000000e8bf000000000000ec3f000000000000e4bf000000000000f03f000000000000e0bf0000",
        "00000000f0bf000000000000d8bf000000000000ecbf000000000000d0bf000000000000e8bf000000000000",
        "c0bf000000000000e4bf0000000000000000000000000000e0bf000000000000c03f000000000000d8bf0003",
        "000000000000000000000000000000000200000004000000000000000000c0bf000000000000e4bf00000000",
        "00000000000000000000e0bf000000000000c03f000000000000d8bf000000000000d03f000000000000d0bf",
        "010200000004000000030000000c000000000080bf000000be0000403f000000bf0000c03e000060bf000000",
        "000000603f0000c0be0000003f000040bf0000003e04000000000060bf000000000000603f0000c0be020000",
        "000400000008000000000000be0000403f000000bf0000c03e000060bf000000000000603f0000c0be020000",
        "00000000000000603f03000000000000bf000080bd0000c03e030000000000803f0000a03f0000c03f030300",
        "000004000000030000000c000000000000be0000403f000000bf0000c03e000060bf000000000000603f0000",
        "c0be0000003f000040bf0000003e0000803f04000000000000000000603f0000c0be0000003f040000000400",
        "0000100000000000403f000000bf0000c03e000060bf000000000000603f0000c0be0000003f000040bf0000",
        "003e0000803f000080be0000203f000020bf0000803e000080bf040000000000603f0000c0be0000003f0000",
        "40bf050000000400000014000000000000bf0000c03e000060bf000000000000603f0000c0be0000003f0000",
        "40bf0000003e0000803f000080be0000203f000020bf0000803e000080bf000000be0000403f000000bf0000",
        "c03e000060bf050000000000c0be0000003f000040bf0000003e0000803f03000000000080bd0000c03e0000",
        "80be030000000000803f0000a03f0000c03f020000000000c0bf0000c0bf020000000000004000000040",
    ),
    // a mixture over two shared maps and the identity (362 bytes).
    concat!(
        "02020000001100000000000000170000000000000001020000000203000000000000000000d03f0000000000",
        "00e03f000000000000d03f000300000000020000000100000000000000000000000002000000050000000000",
        "00000000e4bf000000000000f03f000000000000e0bf000000000000f0bf000000000000d8bf000000000000",
        "ecbf000000000000d0bf000000000000e8bf000000000000c0bf000000000000e4bf00020000000200000000",
        "00000000000000000200000006000000000000000000d03f000000000000d0bf000000000000d83f00000000",
        "0000c0bf000000000000e03f0000000000000000000000000000e43f000000000000c03f000000000000e83f",
        "000000000000d03f000000000000ec3f000000000000d83f0002000000000000000000000000000000000200",
        "000003000000000000000000f0bf000000000000e43f000000000000ecbf000000000000e83f000000000000",
        "e8bf000000000000ec3f",
    ),
    // an ensemble on a multi-discrete space with a random-action probability (324 bytes).
    concat!(
        "0200000000020200000002000000030000000102000000000000c03f02000000000200000000000000000000",
        "0000000000000500000003000000000000000000e4bf000000000000f03f000000000000e03f000000000000",
        "0000000000000000e0bf000000000000e0bf000000000000f0bf000000000000e43f000000000000c03f0000",
        "00000000d8bf000000000000d8bf000000000000ecbf000000000000e83f000000000000d03f000000000000",
        "d0bf0002000000000000000000000000000000000500000003000000000000000000d03f000000000000d0bf",
        "000000000000e8bf000000000000ec3f000000000000d83f000000000000d83f000000000000c0bf00000000",
        "0000e4bf000000000000f03f000000000000e03f000000000000e03f0000000000000000000000000000e0bf",
        "000000000000f0bf000000000000e43f",
    ),
    // the fixed CNN (part 2) on a discrete space (277 bytes).
    concat!(
        "0200000000010200000000000100000002030000000300000001000000010000000200000002000000010000",
        "00010000000100000002000000010000000400000004000000000000000000603f0000c0be0000003f010000",
        "000000003e0200000001000000020000000000603f0000c0be020000000000803f000080be02000000090000",
        "00120000000000803e000080bf000000be0000403f000000bf0000c03e000060bf000000000000603f0000c0",
        "be0000003f000040bf0000003e0000803f000080be0000203f000020bf0000803e020000000000c03e000060",
        "bf0200000002000000040000000000003f000040bf0000003e0000803f020000000000203f000020bf010000",
        "00000020bf010000000000003f",
    ),
    // a CNN of chosen layers (part 4) on a box (265 bytes).
    concat!(
        "020000000000020000000000c0bf0000c0bf0200000000000040000000400000010000000402000000020000",
        "0001000000020000000000000001000000010000000100000001000000010000000100000002000000020000",
        "00020000000100000002000000020000000000603f0000c0be010000000000803f0200000004000000080000",
        "00000080bf000000be0000403f000000bf0000c03e000060bf000000000000603f02000000000060bf000000",
        "00020000000200000004000000000000be0000403f000000bf0000c03e02000000000000000000603f020000",
        "000200000004000000000040bf0000003e0000803f000080be02000000000020bf0000803e00000000000000",
        "00",
    ),
];
