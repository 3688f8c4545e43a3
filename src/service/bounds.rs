//! How much data the fits hold in memory, whatever the size of D and of the uploaded
//! datasets ([`MemoryBounds`]), and the defaults the server runs with.

/// The largest feature matrix (N × d values, 64 MiB of f64) a logistic fit holds by default;
/// larger data streams.
pub const IN_MEMORY_FEATURE_VALUES: u64 = 1 << 23;

/// The most transitions each of a run's reset pools holds in memory (its expert states, its
/// offline states, the start states of both): datasets larger than this are sampled into
/// the pool, uniformly and seeded. A pool of 32-dimensional observations with no simulator
/// state then takes some 15 MiB, whatever the datasets' size. The reward and RL players of
/// the inverse-RL fits sample the data they need random access to with the same cap
/// (`trainer::players`).
pub const MAX_POOL_TRANSITIONS: usize = 65_536;

/// The bytes a page of a neural fit's data may take in memory by default (`--fit-page-mib`):
/// 256 MiB.
pub const FIT_PAGE_BYTES: u64 = 256 << 20;

/// How much data the fits hold in memory, whatever the size of D and of the uploaded
/// datasets. The defaults are the server's; `--fit-page-mib` sets the neural fits' page, and
/// code that embeds the server may set the others (a test that reaches the large-data paths
/// with small data).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryBounds {
    /// The largest feature matrix (N × d values) a logistic fit builds and solves exactly
    /// (L-BFGS); on more data it streams pages through minibatch Adam. DAgger and its
    /// relatives on D, and the BC baselines on the uploaded datasets.
    pub in_memory_feature_values: u64,
    /// The most transitions of uploaded data (or of an iteration's rollouts) held for random
    /// access, as a seeded uniform sample read page by page: each `SampleResets` pool, and
    /// the reward and RL players' samples of the inverse-RL fits (the MLP discriminator's
    /// states, the Monte-Carlo PSDP and PPO resets). Data no larger is held whole, in order.
    pub dataset_sample: usize,
    /// The bytes one page of a neural fit's steps may take in memory, as stored and as
    /// decoded (f32 values at most 4 per observation value, and each row's overhead); the fit
    /// holds one page at a time.
    pub fit_page_bytes: u64,
}

impl Default for MemoryBounds {
    fn default() -> Self {
        MemoryBounds {
            in_memory_feature_values: IN_MEMORY_FEATURE_VALUES,
            dataset_sample: MAX_POOL_TRANSITIONS,
            fit_page_bytes: FIT_PAGE_BYTES,
        }
    }
}
