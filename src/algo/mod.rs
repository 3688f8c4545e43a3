//! The imitation-learning algorithms, as pure logic: which policy acts at a step, how β moves
//! with the iteration, when an iteration is complete and which version is returned. The trainer
//! and the workers call into here; nothing here does I/O.

pub mod beta;
pub mod dagger;
pub mod evaluate;
pub mod rollout;

pub use beta::BetaSchedule;
