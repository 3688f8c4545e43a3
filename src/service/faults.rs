//! Faults injected by tests: a hook the server calls at named points of its work — inside each
//! piece of a trainer's compute, and at the start of every gRPC and HTTP request — where a
//! test's hook may panic, to check that the panic is contained (the run retries, then fails;
//! the call gets INTERNAL or 500; the server keeps serving).
//!
//! Only code that embeds the server can install a hook (`ServeOptions::faults`); no flag,
//! setting, environment variable or request reaches it, and without one every point is a
//! no-op.

use std::fmt;
use std::sync::Arc;

/// A piece of CPU-heavy work on the compute pool: a run's background work, or work a client
/// waits on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Work {
    /// Fitting the learner (or its ensemble, or DART's noise) on D.
    Fit,
    /// Scoring a new version on β = 0 episodes of the built-in simulator.
    Evaluation,
    /// The reward player's step (the MLP discriminator).
    RewardPlayer,
    /// The RL player's answer to the reward (PSDP, PPO).
    RlPlayer,
    /// The trainer itself, outside any one piece: restoring its state, its schedule.
    Trainer,
    /// `Act` over many states.
    Act,
    /// `Reward` over many states.
    Reward,
    /// `SampleResets`: draws, start states, the BC roll-in.
    Resets,
    /// The learner's uncertainty about the unlabeled steps of a batch at ingest.
    Uncertainty,
    /// A big policy turned into its wire or JSON form.
    Encoding,
    /// A built-in simulator built to say what a drawing of it needs.
    Scene,
    /// A page of D written into a LeRobotDataset's files.
    Export,
}

impl Work {
    pub fn as_str(self) -> &'static str {
        match self {
            Work::Fit => "fit",
            Work::Evaluation => "evaluation",
            Work::RewardPlayer => "reward player",
            Work::RlPlayer => "RL player",
            Work::Trainer => "trainer",
            Work::Act => "act",
            Work::Reward => "reward",
            Work::Resets => "reset sampling",
            Work::Uncertainty => "uncertainty scoring",
            Work::Encoding => "policy encoding",
            Work::Scene => "scene",
            Work::Export => "dataset export",
        }
    }
}

/// Where a fault may be injected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultPoint<'a> {
    /// A piece of run `run`'s work, on the blocking thread that runs it.
    Work { run: &'a str, work: Work },
    /// A request, inside the transport's panic guard and before its handler: the HTTP path
    /// (`/v1/runs/run-…`) or the gRPC method (`/apprentice.v1.Runs/GetRun`).
    Request { path: &'a str },
}

type Hook = dyn Fn(FaultPoint<'_>) + Send + Sync;

/// The hook a test installed, or none (the default: every point is a no-op).
#[derive(Clone, Default)]
pub struct Faults(Option<Arc<Hook>>);

impl Faults {
    /// Calls `hook` at every [`FaultPoint`]; it panics where the test wants a panic.
    pub fn new(hook: impl Fn(FaultPoint<'_>) + Send + Sync + 'static) -> Self {
        Faults(Some(Arc::new(hook)))
    }

    /// True when a hook is installed.
    pub fn is_set(&self) -> bool {
        self.0.is_some()
    }

    /// Gives the hook its chance to fail at `point`.
    pub fn at(&self, point: FaultPoint<'_>) {
        if let Some(hook) = &self.0 {
            hook(point);
        }
    }
}

impl fmt::Debug for Faults {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.0.is_some() {
            "Faults(hook)"
        } else {
            "Faults(none)"
        })
    }
}
