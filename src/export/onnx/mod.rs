//! A published policy as an ONNX model that computes what `Act` computes, for ONNX Runtime,
//! TensorRT, OpenVINO or tract on the robot: raw observations in, the action out.
//!
//! The graph holds the whole of `Policy::act`: the uint8 pixels' b / 255, the feature maps
//! and their standardisation, the networks, the ensemble's mean, SMILe's and Forward
//! Training's choice of part, the clipping to the action bounds and the argmax of each
//! component (with the probabilities as a second output). Every structure the server
//! publishes fits in one graph: a non-stationary policy takes the step `t` as an input, a
//! stochastic mixture a uniform `draw`, as `ActRequest` does. DART's expert noise is the
//! expert's, not the policy's, and is not part of the graph.
//!
//! Inputs and outputs (the batch dimension is named `batch`; docs/deploying.md has the table):
//!
//! | name | type | shape | when |
//! | --- | --- | --- | --- |
//! | `observation` | float32, or uint8 read as b / 255 | batch × observation_dim | always |
//! | `t` | int64 | batch | Forward Training (per-timestep parts) |
//! | `draw` | float64 in [0, 1) | batch | SMILe (a mixture of parts) |
//! | `action` | float32 | batch × k | continuous actions |
//! | `action` | int64 | batch | discrete actions |
//! | `action` | int64 | batch × components | multi-discrete actions |
//! | `probabilities` | float32 | batch × Σ nₖ | discrete and multi-discrete |
//!
//! Linear parts compute in float64, as the server does, so a ridge or logistic policy's
//! actions are the server's to the last float32 bit in practice; the networks compute in
//! float32 and agree to float32 rounding (their sums run in another order).
//!
//! The model is ONNX IR version [`IR_VERSION`] with the default operator set at [`OPSET`],
//! written with prost from `proto/onnx/onnx.proto` (ONNX's own file, compiled by build.rs).

mod graph;
mod parts;
pub mod pb;
mod structure;
#[cfg(test)]
mod tests;

use prost::Message;

use crate::domain::space::ActionSpace;
use crate::learn::model::{Part, Policy, Structure};
use graph::{Dim, Elem, Graph, Value};
use parts::Observation;
use structure::Chooser;

/// The default-domain operator set the graphs use (ONNX 1.12 and later, ONNX Runtime 1.12 and
/// later, TensorRT 8.5 and later).
pub const OPSET: i64 = 17;

/// The ONNX IR version of opset 17.
pub const IR_VERSION: i64 = 8;

/// The inputs' and outputs' names.
pub const OBSERVATION: &str = "observation";
pub const STEP: &str = "t";
pub const DRAW: &str = "draw";
pub const ACTION: &str = "action";
pub const PROBABILITIES: &str = "probabilities";

/// The element type of the `observation` input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObservationInput {
    /// float32 values, as `ActRequest.observations`.
    Float32,
    /// uint8 values, each byte b read as b / 255 in float32, as `ActRequest.observation_bytes`.
    Uint8,
}

impl ObservationInput {
    /// uint8 for a pixel policy (CNN parts whose observation is all image), float32 otherwise.
    pub fn natural_for(policy: &Policy) -> Self {
        let pixels = policy
            .parts
            .iter()
            .all(|p| matches!(p, Part::Cnn(c) if c.config().extra == 0));
        if pixels {
            ObservationInput::Uint8
        } else {
            ObservationInput::Float32
        }
    }

    /// The word the HTTP query, the command line and the docs use: `float32` or `uint8`.
    pub fn name(self) -> &'static str {
        match self {
            ObservationInput::Float32 => "float32",
            ObservationInput::Uint8 => "uint8",
        }
    }

    /// The input named by [`name`](Self::name).
    pub fn parse(word: &str) -> Option<Self> {
        match word {
            "float32" => Some(ObservationInput::Float32),
            "uint8" => Some(ObservationInput::Uint8),
            _ => None,
        }
    }
}

/// Which version is exported, for the model's metadata.
#[derive(Debug, Clone, Copy)]
pub struct ModelFacts<'a> {
    pub run_id: &'a str,
    pub version: u32,
}

/// The ONNX model of `policy`, encoded: the bytes of a `.onnx` file.
pub fn policy_to_onnx(policy: &Policy, input: ObservationInput, facts: ModelFacts) -> Vec<u8> {
    policy_model(policy, input, facts).encode_to_vec()
}

/// The ONNX model of `policy` (see the module documentation for its inputs and outputs).
pub fn policy_model(policy: &Policy, input: ObservationInput, facts: ModelFacts) -> pb::ModelProto {
    let mut g = Graph::default();
    let dim = policy.input_dim();
    let observation = Value {
        name: OBSERVATION.into(),
        elem: match input {
            ObservationInput::Float32 => Elem::Float,
            ObservationInput::Uint8 => Elem::Uint8,
        },
    };
    let mut inputs = vec![(observation.clone(), vec![Dim::Batch, Dim::Fixed(dim)])];
    g.scope("observation");
    let x32 = match input {
        ObservationInput::Float32 => observation,
        ObservationInput::Uint8 => {
            // f32::from(b) / 255.0, as `observation_from_bytes` reads a byte.
            let wide = g.cast(&observation, Elem::Float);
            let full = g.f32s("full_scale", &[], &[255.0]);
            g.op("Div", &[&wide, &full], Vec::new(), Elem::Float)
        }
    };
    let step = Value {
        name: STEP.into(),
        elem: Elem::Int64,
    };
    let draw = Value {
        name: DRAW.into(),
        elem: Elem::Double,
    };
    let chooser = match policy.structure {
        Structure::PerTimestep { .. } => {
            inputs.push((step.clone(), vec![Dim::Batch]));
            Chooser::Step(&step)
        }
        Structure::Mixture { .. } => {
            inputs.push((draw.clone(), vec![Dim::Batch]));
            Chooser::Draw(&draw)
        }
        Structure::Single | Structure::Ensemble => Chooser::None,
    };
    let built = structure::build(&mut g, policy, &mut Observation::new(x32), chooser);
    let action_dims = match &policy.action_space {
        ActionSpace::Continuous { low, .. } => vec![Dim::Batch, Dim::Fixed(low.len())],
        ActionSpace::Discrete { .. } => vec![Dim::Batch],
        ActionSpace::MultiDiscrete { nvec } => vec![Dim::Batch, Dim::Fixed(nvec.len())],
    };
    let mut outputs = vec![(g.output(&built.action, ACTION), action_dims)];
    if let Some(p) = &built.probabilities {
        let dims = vec![Dim::Batch, Dim::Fixed(policy.action_space.outputs())];
        outputs.push((g.output(p, PROBABILITIES), dims));
    }
    let doc = describe(policy, &inputs, &outputs, facts);
    let graph = g.finish("apprentice_policy", doc.clone(), &inputs, &outputs);
    let metadata = [
        ("apprentice.run_id", facts.run_id.to_string()),
        ("apprentice.version", facts.version.to_string()),
        (
            "apprentice.structure",
            structure_name(&policy.structure).into(),
        ),
        (
            "apprentice.action_space",
            serde_json::to_string(&policy.action_space)
                .expect("an action space serialises as JSON"),
        ),
    ];
    pb::ModelProto {
        ir_version: Some(IR_VERSION),
        opset_import: vec![pb::OperatorSetIdProto {
            domain: Some(String::new()),
            version: Some(OPSET),
        }],
        producer_name: Some("apprentice".into()),
        producer_version: Some(env!("CARGO_PKG_VERSION").into()),
        model_version: Some(i64::from(facts.version)),
        doc_string: Some(doc),
        graph: Some(graph),
        metadata_props: metadata
            .into_iter()
            .map(|(key, value)| pb::StringStringEntryProto {
                key: Some(key.into()),
                value: Some(value),
            })
            .collect(),
        ..Default::default()
    }
}

fn structure_name(structure: &Structure) -> &'static str {
    match structure {
        Structure::Single => "single",
        Structure::Ensemble => "ensemble",
        Structure::Mixture { .. } => "mixture",
        Structure::PerTimestep { .. } => "per_timestep",
    }
}

/// The model's documentation string: what it is and its signature, for a reader of the file
/// (Netron shows it).
fn describe(
    policy: &Policy,
    inputs: &[(Value, Vec<Dim>)],
    outputs: &[(Value, Vec<Dim>)],
    facts: ModelFacts,
) -> String {
    let signature = |values: &[(Value, Vec<Dim>)]| {
        values
            .iter()
            .map(|(v, dims)| {
                let dims: Vec<String> = dims
                    .iter()
                    .map(|d| match d {
                        Dim::Batch => "batch".to_string(),
                        Dim::Fixed(n) => n.to_string(),
                    })
                    .collect();
                format!("{} {}[{}]", v.name, v.elem.name(), dims.join(", "))
            })
            .collect::<Vec<_>>()
            .join(", ")
    };
    format!(
        "apprentice policy: run {}, version {} ({}, {} part(s)); the action Act returns. Inputs: {}. Outputs: {}.",
        facts.run_id,
        facts.version,
        structure_name(&policy.structure),
        policy.parts.len(),
        signature(inputs),
        signature(outputs)
    )
}
