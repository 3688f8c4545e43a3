//! What is learned, in the formats the field's tools read: a policy version as an ONNX model
//! ([`onnx`]) that runs where apprentice does not, on a robot's ONNX Runtime or TensorRT.

pub mod onnx;
