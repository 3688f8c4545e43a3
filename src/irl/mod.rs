//! Inverse reinforcement learning with resets (GUITAR, FILTER, MM): a reward player that
//! separates the expert's states from the learner's ([`reward`]) and an RL player that
//! answers it from a reset distribution ([`psdp`]).

pub mod psdp;
pub mod reward;
