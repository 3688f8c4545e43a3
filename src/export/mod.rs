//! What is learned leaves the service in the field's formats: the aggregated dataset D as a
//! LeRobotDataset ([`lerobot`]), which robot-learning stacks read, and from which expert
//! demonstrations recorded with lerobot come back in as uploaded datasets.

pub mod lerobot;
