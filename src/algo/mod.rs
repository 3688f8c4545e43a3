//! The imitation-learning algorithms, as pure logic: which policy acts at a step, how a
//! version is assembled from what an iteration fitted, when an iteration is complete and which
//! version is returned. The trainer and the workers call into here; nothing here does I/O.
//!
//! | file | the paper's part |
//! | --- | --- |
//! | [`dagger`] | DAgger's loop (Algorithm 3.1) and "return the best π̂ᵢ on validation" |
//! | [`rollout`] | who acts at each step and which steps are aggregated, for every algorithm (the β-mixture, Forward's blocks, HG-DAgger's takeovers, query gating) |
//! | [`assemble`] | SMILe's mixture (Algorithm 4.1), Forward Training's parts, ensembles |
//! | [`dart`] | DART's noise fitted to the learner's error |
//! | [`bc`] | behaviour cloning on uploaded data (the GUITAR paper's BC baselines) |
//! | [`evaluate`] | β = 0 episodes that score a version |
//! | [`race`] | the race that picks the best version among those within noise (paired episodes, a budget) |
//!
//! The β schedules themselves are spec data (`domain::beta`).

pub mod assemble;
pub mod bc;
pub mod dagger;
pub mod dart;
pub mod evaluate;
pub mod race;
pub mod rollout;
