//! Each kind of part as a subgraph from the observation to its scores, computed as
//! `Part::scores` computes them (`src/learn/model.rs`): linear parts in float64 on their feature
//! map, the networks in float32, PPO's Beta part to its mean action in float64.

use super::graph::{int, ints, Elem, Graph, Value};
use crate::learn::beta::BetaPolicy;
use crate::learn::cnn::Cnn;
use crate::learn::mlp::{Dense, Mlp};
use crate::learn::model::Part;
use crate::learn::LinearPolicy;

/// The observation as the parts read it: float32, and float64 once a part asks for it.
pub struct Observation {
    pub x32: Value,
    x64: Option<Value>,
}

impl Observation {
    pub fn new(x32: Value) -> Self {
        Observation { x32, x64: None }
    }

    /// The observation widened to float64 (one Cast, shared by every part).
    fn x64(&mut self, g: &mut Graph) -> Value {
        if let Some(x) = &self.x64 {
            return x.clone();
        }
        let x = g.cast(&self.x32, Elem::Double);
        self.x64 = Some(x.clone());
        x
    }
}

/// The part's scores, batch × outputs: float64 for linear and Beta parts, float32 for the
/// networks (whose `f64` scores in Rust are these float32 numbers widened).
pub fn scores(g: &mut Graph, x: &mut Observation, part: &Part) -> Value {
    match part {
        Part::Linear(p) => {
            let x64 = x.x64(g);
            linear(g, &x64, p)
        }
        Part::Mlp(m) => mlp(g, &x.x32, m),
        Part::Cnn(c) => cnn(g, &x.x32, c),
        Part::Beta(b) => beta(g, &x.x32, b),
    }
}

/// s = W φ(x) in float64, with φ(x) = [z, 1, …] as `FeatureMap::apply_into` writes it:
///
/// - z = x, or (x − μ) ⊙ c with the map's standardisation;
/// - random Fourier features s·cos(Ω z + b) after [z, 1];
/// - the polynomial's zᵢzⱼ (i ≤ j, i the outer index) after [z, 1].
///
/// The constant 1 is W's bias column, added after the product: s = W′ φ′ + w₁ with φ′ the
/// features without the 1 and W′ the columns of W without the bias.
fn linear(g: &mut Graph, x64: &Value, policy: &LinearPolicy) -> Value {
    let map = &policy.feature_map;
    let n = map.input_dim();
    let z = match map.standardization() {
        None => x64.clone(),
        Some(s) => {
            let mean = g.f64s("mean", &[n], s.mean());
            let scale = g.f64s("scale", &[n], s.scale());
            let centred = g.op("Sub", &[x64, &mean], Vec::new(), Elem::Double);
            g.op("Mul", &[&centred, &scale], Vec::new(), Elem::Double)
        }
    };
    let mut features = vec![z.clone()];
    if let Some((omega, phase, scale)) = map.random_fourier_parts() {
        let d = phase.len();
        // Ωᵀ, n × D, for z (batch × n) · Ωᵀ.
        let omega_t: Vec<f64> = (0..n)
            .flat_map(|j| (0..d).map(move |k| omega[k * n + j]))
            .collect();
        let omega_t = g.f64s("omega_t", &[n, d], &omega_t);
        let phase = g.f64s("phase", &[d], phase);
        let scale = g.f64s("rff_scale", &[], &[scale]);
        let projected = g.op("MatMul", &[&z, &omega_t], Vec::new(), Elem::Double);
        let shifted = g.op("Add", &[&projected, &phase], Vec::new(), Elem::Double);
        let cosines = g.op("Cos", &[&shifted], Vec::new(), Elem::Double);
        features.push(g.op("Mul", &[&cosines, &scale], Vec::new(), Elem::Double));
    } else if map.is_polynomial() {
        // zᵢzⱼ for every (i, j) as a batch × n × n outer product, then the i ≤ j entries.
        let rows = g.ints("axis", &[2]);
        let cols = g.ints("axis", &[1]);
        let column = g.op("Unsqueeze", &[&z, &rows], Vec::new(), Elem::Double);
        let row = g.op("Unsqueeze", &[&z, &cols], Vec::new(), Elem::Double);
        let outer = g.op("Mul", &[&column, &row], Vec::new(), Elem::Double);
        let flat_shape = g.ints("shape", &[0, (n * n) as i64]);
        let flat = g.op("Reshape", &[&outer, &flat_shape], Vec::new(), Elem::Double);
        let upper: Vec<i64> = (0..n)
            .flat_map(|i| (i..n).map(move |j| (i * n + j) as i64))
            .collect();
        let upper = g.ints("upper_triangle", &upper);
        features.push(g.op(
            "Gather",
            &[&flat, &upper],
            vec![int("axis", 1)],
            Elem::Double,
        ));
    }
    let phi = g.concat(&features);
    let w = &policy.weights;
    let (outputs, dim) = w.shape();
    // W′ᵀ: (dim − 1) × outputs, the rows of φ′ in order (bias column n left out).
    let w_t: Vec<f64> = (0..dim)
        .filter(|&c| c != n)
        .flat_map(|c| (0..outputs).map(move |r| w[(r, c)]))
        .collect();
    let w_t = g.f64s("weights_t", &[dim - 1, outputs], &w_t);
    let bias: Vec<f64> = (0..outputs).map(|r| w[(r, n)]).collect();
    let bias = g.f64s("bias", &[outputs], &bias);
    let product = g.op("MatMul", &[&phi, &w_t], Vec::new(), Elem::Double);
    g.op("Add", &[&product, &bias], Vec::new(), Elem::Double)
}

/// z = a Wᵀ + b (Gemm with W as stored, outputs × inputs).
fn dense(g: &mut Graph, a: &Value, layer: &Dense) -> Value {
    let w = g.f32s(
        "weights",
        &[layer.outputs(), layer.inputs()],
        &layer.weights_row_major(),
    );
    let b = g.f32s("bias", &[layer.outputs()], layer.bias().as_slice());
    g.op("Gemm", &[a, &w, &b], vec![int("transB", 1)], Elem::Float)
}

fn relu(g: &mut Graph, x: &Value) -> Value {
    g.op("Relu", &[x], Vec::new(), Elem::Float)
}

/// (x − mean) ⊙ scale in float32.
fn normalise(g: &mut Graph, x: &Value, mean: &[f32], scale: &[f32]) -> Value {
    let mean = g.f32s("mean", &[mean.len()], mean);
    let scale = g.f32s("scale", &[scale.len()], scale);
    let centred = g.op("Sub", &[x, &mean], Vec::new(), Elem::Float);
    g.op("Mul", &[&centred, &scale], Vec::new(), Elem::Float)
}

/// Dense layers in order, ReLU between them and none after the last.
fn dense_stack<'a>(
    g: &mut Graph,
    input: Value,
    layers: impl IntoIterator<Item = &'a Dense>,
) -> Value {
    let layers: Vec<&Dense> = layers.into_iter().collect();
    let mut a = input;
    for (i, layer) in layers.iter().enumerate() {
        a = dense(g, &a, layer);
        if i + 1 < layers.len() {
            a = relu(g, &a);
        }
    }
    a
}

/// The MLP of `src/learn/mlp.rs`: a₀ = (x − μ) ⊙ s, ReLU hidden layers, a linear output.
fn mlp(g: &mut Graph, x32: &Value, m: &Mlp) -> Value {
    let a0 = normalise(g, x32, m.input_mean(), m.input_scale());
    dense_stack(g, a0, m.layers())
}

/// The CNN of `src/learn/cnn/`: the k × H × W × C image (frames oldest first, channels last)
/// read as k·C input channels (channel f·C + c) of H × W, valid convolutions with ReLU, the
/// last one flattened (channel, row, column), the normalised extra features joined after it,
/// ReLU dense layers and a linear output.
fn cnn(g: &mut Graph, x32: &Value, c: &Cnn) -> Value {
    let config = c.config();
    let (k, h, w, channels) = (
        config.frames as i64,
        config.height as i64,
        config.width as i64,
        config.image_channels as i64,
    );
    let image_len = config.image_len();
    let image = if config.extra == 0 {
        x32.clone()
    } else {
        g.columns(x32, 0, image_len)
    };
    let mut a = if channels == 1 {
        let shape = g.ints("shape", &[0, k, h, w]);
        g.op("Reshape", &[&image, &shape], Vec::new(), Elem::Float)
    } else {
        let shape = g.ints("shape", &[0, k, h, w, channels]);
        let frames = g.op("Reshape", &[&image, &shape], Vec::new(), Elem::Float);
        let moved = g.op(
            "Transpose",
            &[&frames],
            vec![ints("perm", &[0, 1, 4, 2, 3])],
            Elem::Float,
        );
        let shape = g.ints("shape", &[0, k * channels, h, w]);
        g.op("Reshape", &[&moved, &shape], Vec::new(), Elem::Float)
    };
    let mut in_channels = config.frames * config.image_channels;
    for ((layer, &kernel), &stride) in c
        .conv_layers()
        .iter()
        .zip(&config.kernels)
        .zip(&config.strides)
    {
        // The im2col columns are (input channel, kernel row, kernel column): W row-major is
        // the filters' out × in × k × k.
        let filters = g.f32s(
            "filters",
            &[layer.outputs(), in_channels, kernel, kernel],
            &layer.weights_row_major(),
        );
        let bias = g.f32s("bias", &[layer.outputs()], layer.bias().as_slice());
        let (kernel, stride) = (kernel as i64, stride as i64);
        let conv = g.op(
            "Conv",
            &[&a, &filters, &bias],
            vec![
                ints("kernel_shape", &[kernel, kernel]),
                ints("strides", &[stride, stride]),
            ],
            Elem::Float,
        );
        a = relu(g, &conv);
        in_channels = layer.outputs();
    }
    let mut joined = vec![g.op("Flatten", &[&a], vec![int("axis", 1)], Elem::Float)];
    if config.extra > 0 {
        let extra = g.columns(x32, image_len, image_len + config.extra);
        joined.push(normalise(g, &extra, c.extra_mean(), c.extra_scale()));
    }
    let mut h = g.concat(&joined);
    for layer in c.hidden_layers() {
        let z = dense(g, &h, layer);
        h = relu(g, &z);
    }
    dense(g, &h, c.output_layer())
}

/// PPO's published action (`BetaPolicy::mean_action`): the network's a, b heads as
/// α = 1 + softplus(a), β = 1 + softplus(b) in float64, softplus(x) = x above 30 and
/// ln(1 + eˣ) below, and each Beta's mean α / (α + β) mapped onto the box as
/// low + (high − low) ⊙ u.
fn beta(g: &mut Graph, x32: &Value, b: &BetaPolicy) -> Value {
    let k = b.dims();
    let heads = mlp(g, x32, b.network());
    let heads = g.cast(&heads, Elem::Double);
    let one = g.f64s("one", &[], &[1.0]);
    let threshold = g.f64s("softplus_linear_above", &[], &[30.0]);
    let mut concentrations = Vec::with_capacity(2);
    for start in [0, k] {
        let x = g.columns(&heads, start, start + k);
        let e = g.op("Exp", &[&x], Vec::new(), Elem::Double);
        let e1 = g.op("Add", &[&e, &one], Vec::new(), Elem::Double);
        let log = g.op("Log", &[&e1], Vec::new(), Elem::Double);
        let above = g.op("Greater", &[&x, &threshold], Vec::new(), Elem::Bool);
        let softplus = g.op("Where", &[&above, &x, &log], Vec::new(), Elem::Double);
        concentrations.push(g.op("Add", &[&one, &softplus], Vec::new(), Elem::Double));
    }
    let (alpha, beta) = (&concentrations[0], &concentrations[1]);
    let total = g.op("Add", &[alpha, beta], Vec::new(), Elem::Double);
    let u = g.op("Div", &[alpha, &total], Vec::new(), Elem::Double);
    let low: Vec<f64> = b.low().iter().map(|&v| f64::from(v)).collect();
    let range: Vec<f64> = b
        .low()
        .iter()
        .zip(b.high())
        .map(|(&lo, &hi)| f64::from(hi) - f64::from(lo))
        .collect();
    let low = g.f64s("low", &[k], &low);
    let range = g.f64s("range", &[k], &range);
    let spread = g.op("Mul", &[&range, &u], Vec::new(), Elem::Double);
    g.op("Add", &[&low, &spread], Vec::new(), Elem::Double)
}
