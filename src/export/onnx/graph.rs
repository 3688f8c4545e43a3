//! A small builder of ONNX graphs: nodes with fresh, readable value names (`part0/cos_12`),
//! constants as initializers in little-endian raw bytes, and the attributes the exporter uses.
//! It knows nothing of policies; [`super::parts`] and [`super::structure`] say what to build.

use super::pb;

/// The element types the exporter's tensors have (`TensorProto.DataType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elem {
    Float,
    Double,
    Int64,
    Uint8,
    Bool,
}

impl Elem {
    pub fn code(self) -> i32 {
        let t = match self {
            Elem::Float => pb::tensor_proto::DataType::Float,
            Elem::Double => pb::tensor_proto::DataType::Double,
            Elem::Int64 => pb::tensor_proto::DataType::Int64,
            Elem::Uint8 => pb::tensor_proto::DataType::Uint8,
            Elem::Bool => pb::tensor_proto::DataType::Bool,
        };
        t as i32
    }

    /// The name the documentation and ONNX Runtime use (`tensor(float)`'s `float`).
    pub fn name(self) -> &'static str {
        match self {
            Elem::Float => "float32",
            Elem::Double => "float64",
            Elem::Int64 => "int64",
            Elem::Uint8 => "uint8",
            Elem::Bool => "bool",
        }
    }
}

/// A value of the graph: its name and element type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Value {
    pub name: String,
    pub elem: Elem,
}

/// One dimension of a declared input or output: the batch (named `batch`) or a fixed size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    Batch,
    Fixed(usize),
}

/// The nodes and initializers built so far.
#[derive(Default)]
pub struct Graph {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    /// Values named so far, to keep every name unique.
    names: usize,
    /// What the values built now belong to (`part0`, `ensemble`), in front of their names.
    scope: String,
}

impl Graph {
    /// Names the values built from now on `scope/…`.
    pub fn scope(&mut self, scope: &str) {
        self.scope = scope.to_string();
    }

    /// A fresh value name: `scope/hint_n`.
    fn fresh(&mut self, hint: &str) -> String {
        self.names += 1;
        if self.scope.is_empty() {
            format!("{hint}_{}", self.names)
        } else {
            format!("{}/{hint}_{}", self.scope, self.names)
        }
    }

    /// One node of `op` on `inputs`, with one output of element type `elem`.
    pub fn op(
        &mut self,
        op: &str,
        inputs: &[&Value],
        attributes: Vec<pb::AttributeProto>,
        elem: Elem,
    ) -> Value {
        let name = self.fresh(&op.to_lowercase());
        self.node(op, inputs, attributes, name, elem)
    }

    fn node(
        &mut self,
        op: &str,
        inputs: &[&Value],
        attributes: Vec<pb::AttributeProto>,
        name: String,
        elem: Elem,
    ) -> Value {
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|v| v.name.clone()).collect(),
            output: vec![name.clone()],
            name: Some(name.clone()),
            op_type: Some(op.to_string()),
            attribute: attributes,
            ..Default::default()
        });
        Value { name, elem }
    }

    /// `x` under the name of one of the graph's declared outputs.
    pub fn output(&mut self, x: &Value, name: &str) -> Value {
        self.node("Identity", &[x], Vec::new(), name.to_string(), x.elem)
    }

    fn initializer(&mut self, hint: &str, dims: &[usize], elem: Elem, raw: Vec<u8>) -> Value {
        let name = self.fresh(hint);
        self.initializers.push(pb::TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: Some(elem.code()),
            name: Some(name.clone()),
            raw_data: Some(raw),
            ..Default::default()
        });
        Value { name, elem }
    }

    /// A float64 constant of shape `dims` (row-major `values`).
    pub fn f64s(&mut self, hint: &str, dims: &[usize], values: &[f64]) -> Value {
        debug_assert_eq!(dims.iter().product::<usize>(), values.len());
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializer(hint, dims, Elem::Double, raw)
    }

    /// A float32 constant of shape `dims` (row-major `values`).
    pub fn f32s(&mut self, hint: &str, dims: &[usize], values: &[f32]) -> Value {
        debug_assert_eq!(dims.iter().product::<usize>(), values.len());
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializer(hint, dims, Elem::Float, raw)
    }

    /// An int64 constant of shape `dims`.
    pub fn i64s(&mut self, hint: &str, dims: &[usize], values: &[i64]) -> Value {
        debug_assert_eq!(dims.iter().product::<usize>(), values.len());
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializer(hint, dims, Elem::Int64, raw)
    }

    /// A one-dimensional int64 constant (the shapes, axes and indices operators take).
    pub fn ints(&mut self, hint: &str, values: &[i64]) -> Value {
        self.i64s(hint, &[values.len()], values)
    }

    /// `x` cast to `to` (no node when it already is).
    pub fn cast(&mut self, x: &Value, to: Elem) -> Value {
        if x.elem == to {
            return x.clone();
        }
        self.op("Cast", &[x], vec![int("to", i64::from(to.code()))], to)
    }

    /// Columns `start..end` of a batch × n matrix.
    pub fn columns(&mut self, x: &Value, start: usize, end: usize) -> Value {
        let starts = self.ints("start", &[start as i64]);
        let ends = self.ints("end", &[end as i64]);
        let axes = self.ints("axis", &[1]);
        self.op("Slice", &[x, &starts, &ends, &axes], Vec::new(), x.elem)
    }

    /// The values side by side along axis 1 (the value itself when there is one).
    pub fn concat(&mut self, values: &[Value]) -> Value {
        if let [one] = values {
            return one.clone();
        }
        let refs: Vec<&Value> = values.iter().collect();
        self.op("Concat", &refs, vec![int("axis", 1)], values[0].elem)
    }

    /// The graph with its declared inputs and outputs.
    pub fn finish(
        self,
        name: &str,
        doc: String,
        inputs: &[(Value, Vec<Dim>)],
        outputs: &[(Value, Vec<Dim>)],
    ) -> pb::GraphProto {
        pb::GraphProto {
            node: self.nodes,
            name: Some(name.to_string()),
            initializer: self.initializers,
            doc_string: Some(doc),
            input: inputs.iter().map(|(v, dims)| value_info(v, dims)).collect(),
            output: outputs
                .iter()
                .map(|(v, dims)| value_info(v, dims))
                .collect(),
            ..Default::default()
        }
    }
}

/// A declared tensor of `dims` (the batch dimension named `batch`).
fn value_info(value: &Value, dims: &[Dim]) -> pb::ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| pb::tensor_shape_proto::Dimension {
            value: Some(match d {
                Dim::Batch => pb::tensor_shape_proto::dimension::Value::DimParam("batch".into()),
                Dim::Fixed(n) => pb::tensor_shape_proto::dimension::Value::DimValue(*n as i64),
            }),
            ..Default::default()
        })
        .collect();
    pb::ValueInfoProto {
        name: Some(value.name.clone()),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: Some(value.elem.code()),
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// An integer attribute.
pub fn int(name: &str, value: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: Some(name.to_string()),
        r#type: Some(pb::attribute_proto::AttributeType::Int as i32),
        i: Some(value),
        ..Default::default()
    }
}

/// A list-of-integers attribute.
pub fn ints(name: &str, values: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: Some(name.to_string()),
        r#type: Some(pb::attribute_proto::AttributeType::Ints as i32),
        ints: values.to_vec(),
        ..Default::default()
    }
}
