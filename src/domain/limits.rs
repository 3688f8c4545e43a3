//! Upper bounds that keep one run's memory and one fit's time sane, checked when a run is
//! created. A leaf of `domain`: every spec type may use them.

/// The widest observation a run may declare.
pub const MAX_OBSERVATION_DIM: u32 = 1 << 16;
/// The most iterations N a run may ask for.
pub const MAX_ITERATIONS: u32 = 10_000;
/// The largest feature dimension d of a ridge learner: its ΦᵀΦ is d × d (128 MiB at 4096).
pub const MAX_RIDGE_FEATURES: usize = 4096;
/// The most numbers a policy's weights and feature map may hold (32 MiB of f64), so that
/// every version fits in one gRPC message.
pub const MAX_POLICY_NUMBERS: usize = 1 << 22;
/// The longest episode a built-in simulator may be asked for, and the most evaluation steps
/// per version, so that scoring a version stays a matter of seconds.
pub const MAX_HORIZON: u32 = 100_000;
pub const MAX_EVALUATION_STEPS: u64 = 2_000_000;
/// The most evaluation episodes a version may be scored on, and the most one report carries.
pub const MAX_EVALUATION_EPISODES: u32 = 1000;
/// The most named metrics one reported evaluation episode may carry, and the longest name.
pub const MAX_EPISODE_METRICS: usize = 32;
pub const MAX_METRIC_NAME_CHARS: usize = 64;
/// The most random Fourier features a run may ask for.
pub const MAX_RANDOM_FEATURES: usize = 4096;
/// The widest observation a degree-2 polynomial map takes: 256 inputs give 32,896 products.
/// (A ridge learner's d × d statistics allow far fewer: 89 inputs.)
pub const MAX_POLYNOMIAL_INPUTS: usize = 256;

/// Ensemble members of a query-efficient run that does not say.
pub const DEFAULT_QUERY_ENSEMBLE: u32 = 5;
/// The most members an ensemble may have.
pub const MAX_ENSEMBLE: u32 = 32;

/// The most labeled steps and episodes one iteration may ask for. A client that writes −1
/// into the wire's unsigned field sends 4,294,967,295; that is refused, not waited for.
pub const MAX_QUOTA_STEPS: u32 = 100_000_000;
pub const MAX_QUOTA_EPISODES: u32 = 10_000_000;
/// The longest a fit may wait for queued labels: a week.
pub const MAX_FIT_DEADLINE_SECONDS: u32 = 7 * 24 * 3600;

/// The longest run name, in characters.
pub const MAX_RUN_NAME_CHARS: usize = 200;
/// The longest worker name a session records, and a labeler's name, in characters.
pub const MAX_WORKER_CHARS: usize = 100;
pub const MAX_LABELER_CHARS: usize = 100;
/// The longest id a client may name (the server's own are shorter: `ses-` and 32 hex digits).
pub const MAX_ID_CHARS: usize = 64;
/// The longest webhook URL.
pub const MAX_URL_CHARS: usize = 2048;
