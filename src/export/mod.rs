//! What is learned leaves the service in the field's formats: a policy version as an ONNX
//! model ([`onnx`]) that runs where apprentice does not, on a robot's ONNX Runtime or
//! TensorRT; the aggregated dataset D as a LeRobotDataset ([`lerobot`]), which robot-learning
//! stacks read, and from which expert demonstrations recorded with lerobot come back in as
//! uploaded datasets.

pub mod lerobot;
pub mod onnx;
