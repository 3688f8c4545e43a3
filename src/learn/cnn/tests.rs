//! Unit tests of the CNN: shapes, the im2col layout, gradients, the channel layout, learning.

use super::config::ConvGeometry;
use super::conv::{col2im, im2col};
use super::*;
use crate::learn::adam::AdamConfig;
use rand::Rng;

fn random_matrix(rows: usize, cols: usize, rng: &mut ChaCha8Rng) -> DMatrix<f32> {
    DMatrix::from_fn(rows, cols, |_, _| rng.random_range(0.0..1.0))
}

fn shifted_loss(
    cnn: &Cnn,
    tensor: usize,
    index: usize,
    delta: f32,
    x: &DMatrix<f32>,
    t: &Targets,
) -> f32 {
    let mut c = cnn.clone();
    let mut params: Vec<&mut [f32]> = c
        .layers_mut()
        .into_iter()
        .flat_map(Dense::params_mut)
        .collect();
    params[tensor][index] += delta;
    c.loss_and_gradients(x, t).unwrap().0
}

/// Compares every `stride`-th analytic gradient entry of every tensor with the central
/// difference (L(θ + h) − L(θ − h)) / 2h.
fn gradient_check(cnn: &Cnn, x: &DMatrix<f32>, t: &Targets, stride: usize, tensor_relative: bool) {
    let (_, grads) = cnn.loss_and_gradients(x, t).unwrap();
    assert_eq!(grads.len(), 2 * cnn.layers().len());
    let h = 1e-3;
    for (tensor, g) in grads.iter().enumerate() {
        let largest = g.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        for index in (0..g.len()).step_by(stride) {
            let numeric = (shifted_loss(cnn, tensor, index, h, x, t)
                - shifted_loss(cnn, tensor, index, -h, x, t))
                / (2.0 * h);
            let analytic = g[index];
            let scale = if tensor_relative {
                largest
            } else {
                numeric.abs().max(analytic.abs())
            };
            let err = (numeric - analytic).abs() / (1e-2 + scale);
            assert!(
                err < 2e-2,
                "tensor {tensor} entry {index}: numeric {numeric}, analytic {analytic}"
            );
        }
    }
}

fn tiny() -> (Cnn, DMatrix<f32>) {
    // 9×8 image → 2×4×3 → 3×3×2 = 18 features, + 2 extra → 5 → 3 outputs.
    let config = CnnConfig {
        height: 9,
        width: 8,
        extra: 2,
        channels: vec![2, 3],
        kernels: vec![3, 2],
        strides: vec![2, 1],
        dense: vec![5],
        ..CnnConfig::default()
    };
    let mut cnn = Cnn::new(config, 3, 4).unwrap();
    cnn.set_extra_normalisation(vec![0.5, 0.2], vec![2.0, 1.5])
        .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    for layer in cnn.layers_mut() {
        layer.params_mut()[1]
            .iter_mut()
            .for_each(|b| *b = rng.random_range(0.0..0.2));
    }
    let x = random_matrix(4, cnn.input_dim(), &mut rng);
    (cnn, x)
}

#[test]
fn geometry_of_default_and_large_images() {
    let cnn = Cnn::new(CnnConfig::default(), 3, 0).unwrap();
    assert_eq!(cnn.config().conv_features().unwrap(), 16 * 10 * 10);
    assert_eq!(cnn.input_dim(), 48 * 48);
    let expected = (8 * 25 + 8) + (16 * 72 + 16) + (64 * 1600 + 64) + (3 * 64 + 3);
    assert_eq!(cnn.parameter_count(), expected);
    let big = CnnConfig {
        height: 96,
        width: 96,
        extra: 1,
        ..CnnConfig::default()
    };
    assert_eq!(big.conv_features().unwrap(), 16 * 22 * 22);
    let cnn = Cnn::new(big, 2, 0).unwrap();
    let x = vec![0.5f32; 96 * 96 + 1];
    assert_eq!(cnn.forward(&x).unwrap().len(), 2);
}

#[test]
fn rejects_bad_configs_and_inputs() {
    let bad = CnnConfig {
        height: 4,
        ..CnnConfig::default()
    };
    assert!(matches!(
        Cnn::new(bad, 2, 0),
        Err(NnError::InvalidConfig(_))
    ));
    let bad = CnnConfig {
        strides: vec![2, 0],
        ..CnnConfig::default()
    };
    assert!(Cnn::new(bad, 2, 0).is_err());
    // 48 → 22 after the first layer; a 23×23 second kernel does not fit.
    let bad = CnnConfig {
        kernels: vec![5, 23],
        ..CnnConfig::default()
    };
    assert!(Cnn::new(bad, 2, 0).is_err());
    assert!(Cnn::new(CnnConfig::default(), 0, 0).is_err());
    let (mut cnn, _) = tiny();
    assert!(cnn.forward(&[0.0; 10]).is_err());
    assert!(cnn.forward_batch(&DMatrix::zeros(2, 3)).is_err());
    let mut nan = vec![0.0f32; cnn.input_dim()];
    nan[3] = f32::NAN;
    assert_eq!(
        cnn.forward(&nan).unwrap_err(),
        NnError::NonFinite("observation")
    );
    assert!(cnn.set_extra_normalisation(vec![0.0], vec![1.0]).is_err());
}

#[test]
fn im2col_and_col2im_are_adjoint() {
    // ⟨im2col(u), V⟩ = ⟨u, col2im(V)⟩ for random u, V.
    let g = ConvGeometry {
        in_channels: 2,
        in_height: 7,
        in_width: 6,
        kernel: 3,
        stride: 2,
        out_channels: 1,
        out_height: 3,
        out_width: 2,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let u: Vec<f32> = (0..g.input_len()).map(|_| rng.random()).collect();
    let v: Vec<f32> = (0..g.positions() * g.patch_len())
        .map(|_| rng.random())
        .collect();
    let mut cols = vec![0.0; v.len()];
    im2col(&u, &g, &mut cols);
    let lhs: f32 = cols.iter().zip(&v).map(|(a, b)| a * b).sum();
    let mut back = vec![1.0; u.len()];
    col2im(&v, &g, &mut back);
    let rhs: f32 = u.iter().zip(&back).map(|(a, b)| a * b).sum();
    assert!((lhs - rhs).abs() < 1e-3 * lhs.abs());
    // One explicit entry: output (1, 1), patch (c 1, ky 2, kx 0) is input (c 1, y 4, x 2).
    let position = g.out_width + 1;
    let row = 9 + 2 * 3;
    assert_eq!(cols[row * g.positions() + position], u[(7 + 4) * 6 + 2]);
}

#[test]
fn convolution_matches_direct_computation() {
    let (cnn, x) = tiny();
    let mut ws = Workspace::default();
    cnn.forward_pass(Images::Values(x.transpose().as_slice()), &mut ws, 1)
        .unwrap();
    // First filter of the first layer at output (1, 2) of sample 3, computed directly.
    let (f, oy, ox, b) = (1, 1, 2, 3);
    let w = cnn.conv[0].weights();
    let mut z = cnn.conv[0].bias()[f];
    for ky in 0..3 {
        for kx in 0..3 {
            z += w[(f, ky * 3 + kx)] * x[(b, (oy * 2 + ky) * 8 + ox * 2 + kx)];
        }
    }
    // Sample after sample, filter after filter, positions row by row (4 × 3 outputs).
    let got = ws.conv_out[0][(b * 2 + f) * 12 + oy * 3 + ox];
    assert!((got - z.max(0.0)).abs() < 1e-5, "{got} vs {z}");
}

#[test]
fn gradient_check_mean_squared_error() {
    let (cnn, x) = tiny();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let y = random_matrix(4, 3, &mut rng);
    gradient_check(&cnn, &x, &Targets::Continuous(&y), 1, false);
}

#[test]
fn gradient_check_weighted_cross_entropy() {
    let (cnn, x) = tiny();
    let labels = [2u32, 0, 1, 2];
    gradient_check(
        &cnn,
        &x,
        &Targets::Classes {
            labels: &labels,
            class_weights: Some(&[1.5, 0.5, 1.0]),
        },
        1,
        false,
    );
}

#[test]
fn gradient_check_sgemm_sized_layers() {
    // Every matrix dimension above 5, so all products go through sgemm; sampled entries.
    // Each first-layer filter feeds hundreds of ReLUs, so a central difference often
    // straddles a kink; errors are measured relative to the largest entry of the tensor.
    let config = CnnConfig {
        height: 12,
        width: 11,
        extra: 1,
        channels: vec![6, 7],
        kernels: vec![3, 3],
        strides: vec![1, 1],
        dense: vec![6],
        ..CnnConfig::default()
    };
    let cnn = Cnn::new(config, 6, 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let x = random_matrix(6, cnn.input_dim(), &mut rng);
    let y = random_matrix(6, 6, &mut rng);
    gradient_check(&cnn, &x, &Targets::Continuous(&y), 7, true);
}

#[test]
fn forward_matches_forward_batch_and_seed_reproduces() {
    let (cnn, x) = tiny();
    let batch = cnn.forward_batch(&x).unwrap();
    for r in 0..x.nrows() {
        let row: Vec<f32> = x.row(r).iter().copied().collect();
        let one = cnn.forward(&row).unwrap();
        for (j, v) in one.iter().enumerate() {
            assert!((v - batch[(r, j)]).abs() < 1e-5);
        }
    }
    let a = Cnn::new(CnnConfig::default(), 2, 9).unwrap();
    assert_eq!(a, Cnn::new(CnnConfig::default(), 2, 9).unwrap());
    assert_ne!(a, Cnn::new(CnnConfig::default(), 2, 10).unwrap());
    assert_eq!(
        cnn.forward_batch(&DMatrix::zeros(0, cnn.input_dim()))
            .unwrap()
            .nrows(),
        0
    );
}

#[test]
fn serde_round_trip_and_rebuild_give_identical_outputs() {
    let (mut cnn, x) = tiny();
    let mut trainer = CnnTrainer::new(&cnn, AdamConfig::default());
    let labels = [0u32, 1, 2, 0];
    let t = Targets::Classes {
        labels: &labels,
        class_weights: None,
    };
    trainer.train_batch(&mut cnn, &x, t).unwrap();
    let mut cnn2: Cnn = serde_json::from_str(&serde_json::to_string(&cnn).unwrap()).unwrap();
    let mut trainer2: CnnTrainer =
        serde_json::from_str(&serde_json::to_string(&trainer).unwrap()).unwrap();
    assert_eq!(cnn, cnn2);
    assert_eq!(
        cnn.forward_batch(&x).unwrap(),
        cnn2.forward_batch(&x).unwrap()
    );
    trainer.train_batch(&mut cnn, &x, t).unwrap();
    trainer2.train_batch(&mut cnn2, &x, t).unwrap();
    assert_eq!(cnn, cnn2);

    let rebuilt = Cnn::from_parts(
        cnn.config().clone(),
        cnn.conv_layers().to_vec(),
        cnn.hidden_layers().to_vec(),
        cnn.output_layer().clone(),
        cnn.extra_mean().to_vec(),
        cnn.extra_scale().to_vec(),
    )
    .unwrap();
    assert_eq!(rebuilt, cnn);
    // Parts of the wrong shape are refused, also when deserializing.
    let wrong = Cnn::from_parts(
        cnn.config().clone(),
        vec![cnn.conv_layers()[1].clone(), cnn.conv_layers()[1].clone()],
        cnn.hidden_layers().to_vec(),
        cnn.output_layer().clone(),
        cnn.extra_mean().to_vec(),
        cnn.extra_scale().to_vec(),
    );
    assert!(matches!(wrong, Err(NnError::ShapeMismatch { .. })));
    let mut value = serde_json::to_value(&cnn).unwrap();
    value["config"]["dense"] = serde_json::json!([6]);
    assert!(serde_json::from_value::<Cnn>(value).is_err());
}

/// 17×17 images ((17 − 5)/2 + 1 = 7 and (7 − 3)/2 + 1 = 3 are exact, so both stride-2
/// convolutions cover every pixel) of a bright 3×3 square at a random place on a dim noisy background, plus one
/// extra feature drawn from U(−1, 1). Returns the images, the square's column centre scaled
/// to [0, 1], and a label: 2 if the extra feature is ≥ 0.3, else 0 (square in the left half)
/// or 1 (right half).
fn squares(n: usize, rng: &mut ChaCha8Rng) -> (DMatrix<f32>, Vec<f32>, Vec<u32>) {
    let side = 17;
    let mut x = DMatrix::zeros(n, side * side + 1);
    let mut centre = Vec::with_capacity(n);
    let mut labels = Vec::with_capacity(n);
    for r in 0..n {
        for p in 0..side * side {
            x[(r, p)] = rng.random_range(0.0..0.2);
        }
        let (top, left) = (rng.random_range(0..side - 2), rng.random_range(0..side - 2));
        for dy in 0..3 {
            for dx in 0..3 {
                x[(r, (top + dy) * side + left + dx)] = 1.0;
            }
        }
        let extra: f32 = rng.random_range(-1.0..1.0);
        x[(r, side * side)] = extra;
        let c = left as f32 + 1.0;
        centre.push(c / 16.0);
        labels.push(if extra >= 0.3 { 2 } else { u32::from(c >= 8.0) });
    }
    (x, centre, labels)
}

fn small_config() -> CnnConfig {
    CnnConfig {
        height: 17,
        width: 17,
        extra: 1,
        channels: vec![4, 8],
        kernels: vec![5, 3],
        strides: vec![2, 2],
        dense: vec![16],
        ..CnnConfig::default()
    }
}

#[test]
fn learns_a_classification_using_pixels_and_extra() {
    // Train 2000 images for 12 epochs; require ≥ 95 % held-out accuracy on 400.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (x, _, labels) = squares(2000, &mut rng);
    let mut cnn = Cnn::new(small_config(), 3, 1).unwrap();
    let config = AdamConfig {
        learning_rate: 3e-3,
        ..AdamConfig::default()
    };
    let mut trainer = CnnTrainer::new(&cnn, config);
    let t = Targets::Classes {
        labels: &labels,
        class_weights: None,
    };
    for _ in 0..12 {
        trainer.train_epoch(&mut cnn, &x, t, 32, &mut rng).unwrap();
    }
    let (tx, _, tl) = squares(400, &mut rng);
    let scores = cnn.forward_batch(&tx).unwrap();
    let correct = (0..400)
        .filter(|&r| scores.row(r).transpose().argmax().0 as u32 == tl[r])
        .count();
    assert!(correct >= 380, "held-out accuracy {correct}/400");
}

#[test]
fn learns_a_regression_of_position() {
    // Regress the square's column centre (in [0, 1], variance ≈ 0.09); require held-out
    // MSE below 0.01 after 20 epochs on 800 images.
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let (x, centre, _) = squares(800, &mut rng);
    let y = DMatrix::from_column_slice(800, 1, &centre);
    let mut cnn = Cnn::new(small_config(), 1, 2).unwrap();
    let config = AdamConfig {
        learning_rate: 3e-3,
        ..AdamConfig::default()
    };
    let mut trainer = CnnTrainer::new(&cnn, config);
    for _ in 0..20 {
        trainer
            .train_epoch(&mut cnn, &x, Targets::Continuous(&y), 32, &mut rng)
            .unwrap();
    }
    let (tx, tc, _) = squares(400, &mut rng);
    let pred = cnn.forward_batch(&tx).unwrap();
    let mse = pred
        .iter()
        .zip(&tc)
        .map(|(p, c)| (p - c) * (p - c))
        .sum::<f32>()
        / 400.0;
    assert!(mse < 0.01, "held-out MSE {mse}");
}

/// A 7×6 RGB image stacked twice, three convolutions and two dense layers.
fn stacked_rgb() -> Cnn {
    let config = CnnConfig {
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
    Cnn::new(config, 2, 8).unwrap()
}

#[test]
fn channels_last_frames_first_layout_feeds_the_right_input_channel() {
    let cnn = stacked_rgb();
    // 7×6 → 5×4 → 4×3 → 2×1; 2·2 = 4 features + 1 extra.
    assert_eq!(cnn.config().conv_features().unwrap(), 4);
    assert_eq!(cnn.input_dim(), 2 * 7 * 6 * 3 + 1);
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let x = random_matrix(3, cnn.input_dim(), &mut rng);
    let mut ws = Workspace::default();
    cnn.forward_pass(Images::Values(x.transpose().as_slice()), &mut ws, 1)
        .unwrap();
    // Filter 2 of the first layer at output (oy 2, ox 1) of sample 1, read straight from the
    // observation: channel c of frame f at (y, x) is value ((f·7 + y)·6 + x)·3 + c.
    let (filter, oy, ox, b) = (2, 2, 1, 1);
    let w = cnn.conv[0].weights();
    let mut z = cnn.conv[0].bias()[filter];
    for f in 0..2 {
        for c in 0..3 {
            for ky in 0..3 {
                for kx in 0..3 {
                    let value = x[(b, ((f * 7 + oy + ky) * 6 + ox + kx) * 3 + c)];
                    z += w[(filter, ((f * 3 + c) * 3 + ky) * 3 + kx)] * value;
                }
            }
        }
    }
    let got = ws.conv_out[0][(b * 3 + filter) * 20 + oy * 4 + ox];
    assert!((got - z.max(0.0)).abs() < 1e-5, "{got} vs {z}");
    // An RGB frame is all image: nothing is left over as "extra features".
    let rgb = image_learner(16, 16, 3, 1);
    let config = CnnConfig::for_learner(&rgb, 16 * 16 * 3).unwrap();
    assert_eq!((config.image_channels, config.extra), (3, 0));
}

#[test]
fn gradient_check_deeper_stacked_rgb_network() {
    let cnn = stacked_rgb();
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let x = random_matrix(3, cnn.input_dim(), &mut rng);
    let y = random_matrix(3, 2, &mut rng);
    let (_, grads) = cnn
        .loss_and_gradients(&x, &Targets::Continuous(&y))
        .unwrap();
    assert_eq!(grads.len(), 12);
    gradient_check(&cnn, &x, &Targets::Continuous(&y), 1, true);
}

#[test]
fn reads_the_stored_form_of_the_fixed_network() {
    // Versions stored before the layers could be chosen: `dense` a number, `hidden` one layer,
    // no image_channels or frames.
    let (cnn, x) = tiny();
    let mut value = serde_json::to_value(&cnn).unwrap();
    value["config"]["dense"] = serde_json::json!(5);
    value["config"]
        .as_object_mut()
        .unwrap()
        .remove("image_channels");
    value["config"].as_object_mut().unwrap().remove("frames");
    value["hidden"] = value["hidden"][0].clone();
    let old: Cnn = serde_json::from_value(value).unwrap();
    assert_eq!(old, cnn);
    assert_eq!(
        old.forward_batch(&x).unwrap(),
        cnn.forward_batch(&x).unwrap()
    );
}

#[test]
fn learner_settings_become_layers_with_errors_naming_the_field() {
    let mut spec = image_learner(16, 16, 3, 2);
    spec.conv = vec![
        crate::domain::ConvLayerSpec {
            filters: 4,
            kernel: 3,
            stride: 2,
        },
        crate::domain::ConvLayerSpec {
            filters: 6,
            kernel: 3,
            stride: 1,
        },
    ];
    spec.dense = vec![32, 16];
    let config = CnnConfig::for_learner(&spec, 2 * 16 * 16 * 3 + 2).unwrap();
    assert_eq!(config.channels, vec![4, 6]);
    assert_eq!(config.dense, vec![32, 16]);
    assert_eq!((config.frames, config.extra), (2, 2));
    // 16 → 7: a kernel of 8 does not fit the second layer.
    spec.conv[1].kernel = 8;
    let err = CnnConfig::for_learner(&spec, 2 * 16 * 16 * 3).unwrap_err();
    assert_eq!(err.field, "learner.conv[1].kernel");
    spec.conv[1].kernel = 0;
    let err = CnnConfig::for_learner(&spec, 2 * 16 * 16 * 3).unwrap_err();
    assert_eq!(err.field, "learner.conv[1].kernel");
    spec.conv[1].kernel = 3;
    // One value short of the stacked image.
    let err = CnnConfig::for_learner(&spec, 2 * 16 * 16 * 3 - 1).unwrap_err();
    assert_eq!(err.field, "learner.image_height");
    assert!(err.message.contains("1536"), "{}", err.message);
    // The default layers: today's network.
    let plain = image_learner(48, 48, 0, 0);
    let config = CnnConfig::for_learner(&plain, 48 * 48).unwrap();
    assert_eq!(config, CnnConfig::default());
}

/// Neural learner settings for a k × H × W × C image (0 channels or frames: the default 1).
fn image_learner(
    height: usize,
    width: usize,
    channels: usize,
    frames: usize,
) -> crate::domain::NeuralConfig {
    crate::domain::NeuralConfig {
        image_height: height,
        image_width: width,
        image_channels: channels,
        frame_stack: frames,
        ..crate::domain::NeuralConfig::default()
    }
}

#[test]
fn bytes_read_as_b_over_255_and_threads_give_the_same_bits() {
    let cnn = stacked_rgb();
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    // 19 samples: two whole tiles and a part.
    let n = 19;
    let image = cnn.config().image_len();
    let pixels: Vec<u8> = (0..n * image).map(|_| rng.random()).collect();
    let extra: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let x = DMatrix::from_fn(n, cnn.input_dim(), |r, c| {
        if c < image {
            f32::from(pixels[r * image + c]) / 255.0
        } else {
            extra[r]
        }
    });
    let bytes = Images::Bytes {
        pixels: &pixels,
        extra: &extra,
    };
    let from_values = cnn.forward_batch(&x).unwrap();
    let from_bytes = cnn.forward_images(bytes, 1).unwrap();
    assert!((from_values - &from_bytes).abs().max() < 1e-5);
    let y = random_matrix(n, 2, &mut rng);
    let targets = Targets::Continuous(&y);
    let one = cnn.loss_and_gradients_images(bytes, &targets, 1).unwrap();
    for threads in [2, 3, 8] {
        assert_eq!(cnn.forward_images(bytes, threads).unwrap(), from_bytes);
        let many = cnn
            .loss_and_gradients_images(bytes, &targets, threads)
            .unwrap();
        assert_eq!(many, one, "{threads} threads");
    }
    // A batch of bytes that is not a whole number of images, or extras that do not match.
    let short = Images::Bytes {
        pixels: &pixels[..image + 1],
        extra: &extra[..1],
    };
    assert!(matches!(
        cnn.forward_images(short, 1),
        Err(NnError::ShapeMismatch { .. })
    ));
    let wrong = Images::Bytes {
        pixels: &pixels[..image],
        extra: &extra[..2],
    };
    assert!(cnn.forward_images(wrong, 1).is_err());
}
