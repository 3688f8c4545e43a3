//! The service side of inverse RL: uploaded datasets, the learned reward and its versions,
//! and reset states, shared by the gRPC `Rewards` service and the HTTP API. The maths is in
//! `irl` (the reward, the reset distributions) and `algo::bc` (the roll-in's clone).
//!
//! The component owns the `datasets`, `dataset_rows` and `discriminators` tables; the
//! inverse-RL fits read the datasets through it ([`Rewards::select_datasets`],
//! [`Rewards::dataset_pages`]).

use std::sync::Arc;

use super::core::Core;
use super::faults::Work;
use super::run::{ResetPools, RewardReport, RewardVersions, RunHandle};
use crate::algo::bc::behaviour_cloning;
use crate::clock::now_ms;
use crate::domain::dataset::{validate_name, MAX_DATASET_TRANSITIONS};
use crate::domain::error::clip;
use crate::domain::{Action, ApiError, DatasetInfo, DatasetKind, FieldError, RunSpec, Transition};
use crate::irl::resets::{self, Reservoir, ResetDistribution, ResetState};
use crate::irl::reward::StepReport;
use crate::irl::{Discriminator, StoredState};
use crate::store::datasets::StoredDiscriminator;
use crate::store::{Store, StoreError};

pub use super::bounds::MAX_POOL_TRANSITIONS;
pub use crate::store::datasets::{DatasetPages, DatasetSelection};

/// The most states one `Reward` or `SampleResets` call may ask about.
pub const MAX_STATES: usize = 65_536;
pub const MAX_RESETS: u32 = 10_000;

/// `Reward` calls of at most this many states are scored on the calling task; more go to the
/// compute pool.
const INLINE_REWARD_STATES: usize = 64;

/// Dataset rows read from SQLite per page while a pool is filled.
const POOL_PAGE: u32 = 4096;

/// A `SampleResets` call.
#[derive(Debug, Clone)]
pub struct ResetRequest {
    pub n: u32,
    pub distribution: ResetDistribution,
    pub expert_weight: Option<f64>,
    pub seed: u64,
    /// Roll a behaviour clone of the distribution in instead of drawing stored states.
    pub roll_in: bool,
}

/// A stored version of a run's reward, parsed.
fn parse_discriminator(stored: &StoredDiscriminator) -> anyhow::Result<Discriminator> {
    let state = serde_json::from_str::<StoredState>(&stored.state)?;
    let report = serde_json::from_str::<Option<StepReport>>(&stored.report)?;
    Ok(Discriminator {
        version: stored.version,
        iteration: stored.iteration,
        reward: state.reward,
        mlp: state.mlp,
        report,
        penalty: state.penalty,
        created_at_ms: stored.created_at_ms,
    })
}

/// The versions of a run's reward as the run holds them: version 0, the newest stored one
/// that can be read, and what every readable version measured. A version that cannot be read
/// back is skipped, so one bad row cannot keep the server from starting.
pub async fn load_discriminators(
    store: &Store,
    run_key: i64,
    spec: &RunSpec,
    created_at_ms: i64,
) -> anyhow::Result<RewardVersions> {
    let initial = Discriminator::initial(
        spec.observation_dim as usize,
        &spec.irl_options_in_use(),
        created_at_ms,
    );
    let mut reports = Vec::new();
    for stored in store.discriminator_reports(run_key).await? {
        match serde_json::from_str::<Option<StepReport>>(&stored.report) {
            Ok(report) => reports.push(RewardReport {
                version: stored.version,
                iteration: stored.iteration,
                report,
            }),
            Err(err) => {
                tracing::error!(run_key, version = stored.version, error = %err, "skipping an unreadable discriminator version");
            }
        }
    }
    // The newest version whose reward reads back too.
    let mut newest = None;
    while let Some(last) = reports.last() {
        let version = last.version;
        let parsed = store
            .discriminator(run_key, version)
            .await?
            .map(|stored| parse_discriminator(&stored));
        match parsed {
            Some(Ok(discriminator)) => {
                newest = Some(discriminator);
                break;
            }
            Some(Err(err)) => {
                tracing::error!(run_key, version, error = %err, "skipping an unreadable discriminator version");
            }
            None => {}
        }
        reports.pop();
    }
    Ok(RewardVersions::new(initial, newest, reports))
}

/// Datasets, the learned reward and reset states.
pub struct Rewards {
    core: Arc<Core>,
    store: Store,
}

impl Rewards {
    pub(super) fn new(core: Arc<Core>, store: Store) -> Self {
        Rewards { core, store }
    }

    /// The run's reset pools, read from the store once and kept until a dataset is uploaded
    /// or deleted.
    async fn reset_pools(&self, run: &RunHandle) -> Result<Arc<ResetPools>, ApiError> {
        let mut cached = run.reset_pools.lock().await;
        if let Some(pools) = cached.as_ref() {
            return Ok(pools.clone());
        }
        let pools = Arc::new(self.read_reset_pools(run).await?);
        *cached = Some(pools.clone());
        Ok(pools)
    }

    /// Reads the run's datasets page by page into reservoirs of at most
    /// [`MemoryBounds::dataset_sample`](super::MemoryBounds) ([`MAX_POOL_TRANSITIONS`] unless
    /// a test says otherwise) each: the expert transitions, the offline ones, and the start
    /// states of both. Each reservoir is seeded from the run's seed, so the same datasets give
    /// the same pools, after a restart too.
    async fn read_reset_pools(&self, run: &RunHandle) -> Result<ResetPools, ApiError> {
        // Each reservoir draws from a stream of its own: the run's seed mixed with a tag.
        let seed = run.spec.seed;
        let mut starts = Reservoir::new(self.core.bounds.dataset_sample, seed ^ 0x5354_4152_5453);
        let expert = self
            .read_pool(run, DatasetKind::Expert, seed ^ 0x4558, &mut starts)
            .await?;
        let offline = self
            .read_pool(run, DatasetKind::Offline, seed ^ 0x4f46, &mut starts)
            .await?;
        Ok(ResetPools {
            expert_total: expert.seen(),
            offline_total: offline.seen(),
            expert: expert.into_items(),
            offline: offline.into_items(),
            starts: starts.into_items(),
        })
    }

    /// The run's datasets of `kind` through a reservoir seeded with `seed`, their start
    /// states offered to `starts` as well.
    async fn read_pool(
        &self,
        run: &RunHandle,
        kind: DatasetKind,
        seed: u64,
        starts: &mut Reservoir<Transition>,
    ) -> Result<Reservoir<Transition>, ApiError> {
        let mut pool = Reservoir::new(self.core.bounds.dataset_sample, seed);
        let mut pages = self
            .store
            .select_datasets(run.key, kind)
            .await?
            .pages(&run.spec.action_space, POOL_PAGE);
        while let Some(page) = pages.next_page(&self.store).await? {
            for (_, transition) in page {
                if transition.t == 0 {
                    starts.offer(transition.clone());
                }
                pool.offer(transition);
            }
        }
        Ok(pool)
    }

    /// Drops the run's reset pools after a dataset changed; a pool being read is dropped as
    /// soon as it is in.
    async fn forget_pools(run: &RunHandle) {
        *run.reset_pools.lock().await = None;
    }

    /// Validates and stores a dataset; nothing is stored if any transition is bad.
    pub async fn upload_dataset(
        &self,
        run: &RunHandle,
        name: &str,
        kind: DatasetKind,
        transitions: Vec<Transition>,
    ) -> Result<DatasetInfo, ApiError> {
        validate_name(name)?;
        if transitions.is_empty() {
            return Err(
                FieldError::new("transitions", "a dataset needs at least one transition").into(),
            );
        }
        if transitions.len() > MAX_DATASET_TRANSITIONS {
            return Err(FieldError::new(
                "transitions",
                format!(
                    "{} is more than the limit of {}",
                    transitions.len(),
                    MAX_DATASET_TRANSITIONS
                ),
            )
            .into());
        }
        for (i, t) in transitions.iter().enumerate() {
            t.validate(&run.spec)
                .map_err(|e| e.within(&format!("transitions[{i}]")))?;
        }
        let info = self
            .store
            .create_dataset(run.key, name, kind, &transitions, now_ms())
            .await?;
        Self::forget_pools(run).await;
        tracing::info!(run = %run.id, dataset = name, kind = kind.as_str(), transitions = info.transitions, "stored dataset");
        run.wake.notify_one();
        Ok(info)
    }

    pub async fn list_datasets(&self, run: &RunHandle) -> Result<Vec<DatasetInfo>, ApiError> {
        self.store
            .list_datasets(run.key)
            .await
            .map_err(ApiError::from)
    }

    pub async fn delete_dataset(&self, run: &RunHandle, name: &str) -> Result<u64, ApiError> {
        let deleted = self.store.delete_dataset(run.key, name).await?;
        // After the delete, so no pool read before it is kept.
        Self::forget_pools(run).await;
        deleted.ok_or_else(|| {
            ApiError::NotFound(format!(
                "name: run {} has no dataset {}",
                run.id,
                clip(name)
            ))
        })
    }

    /// Rewards r(s) = w · φ(s) of row-major `observations` under a discriminator version;
    /// many states are scored on the compute pool.
    pub async fn rewards(
        &self,
        run: &RunHandle,
        observations: Vec<f32>,
        actions: &[Action],
        version: u32,
    ) -> Result<(u32, Vec<f64>), ApiError> {
        let dim = run.spec.observation_dim as usize;
        if observations.len() % dim != 0 {
            return Err(FieldError::new(
                "observations",
                format!(
                    "has {} values, not a multiple of observation_dim {dim}",
                    observations.len()
                ),
            )
            .into());
        }
        let count = observations.len() / dim;
        if count > MAX_STATES {
            return Err(FieldError::new(
                "observations",
                format!("holds {count} states, more than the limit of {MAX_STATES}"),
            )
            .into());
        }
        if let Some(k) = observations.iter().position(|v| !v.is_finite()) {
            return Err(
                FieldError::new(format!("observations[{k}]"), "is not a finite number").into(),
            );
        }
        if !actions.is_empty() {
            if actions.len() != count {
                return Err(FieldError::new(
                    "actions",
                    format!("has {} actions for {count} states", actions.len()),
                )
                .into());
            }
            for (i, a) in actions.iter().enumerate() {
                run.spec
                    .action_space
                    .check(a)
                    .map_err(|m| FieldError::new(format!("actions[{i}]"), m))?;
            }
        }
        let discriminator = self.discriminator(run, version).await?;
        let version = discriminator.version;
        let score = move || -> Vec<f64> {
            observations
                .chunks_exact(dim)
                .map(|o| discriminator.reward_of(o))
                .collect()
        };
        let rewards = if count <= INLINE_REWARD_STATES {
            score()
        } else {
            self.core
                .compute(&run.id, Work::Reward, move || Ok(score()))
                .await
                .map_err(ApiError::Internal)?
        };
        Ok((version, rewards))
    }

    /// A version of the run's reward; 0 asks for the newest. The newest and version 0 are
    /// held in memory; an older one is read back from the store (and parsed on the compute
    /// pool: an MLP's JSON can be megabytes), then kept among the few read last.
    pub async fn discriminator(
        &self,
        run: &RunHandle,
        version: u32,
    ) -> Result<Arc<Discriminator>, ApiError> {
        if let Some(held) = run.held_discriminator(version) {
            return Ok(held);
        }
        let newest = run.newest_discriminator().version;
        let not_found = || {
            ApiError::NotFound(format!(
                "version: run {} has no discriminator version {version} (newest is {newest})",
                run.id
            ))
        };
        if version > newest {
            return Err(not_found());
        }
        let Some(stored) = self.store.discriminator(run.key, version).await? else {
            return Err(not_found());
        };
        let parsed = self
            .core
            .compute(&run.id, Work::Encoding, move || {
                Ok(parse_discriminator(&stored))
            })
            .await
            .map_err(ApiError::Internal)?;
        let discriminator = match parsed {
            Ok(discriminator) => Arc::new(discriminator),
            Err(err) => {
                tracing::error!(run = %run.id, version, error = %err, "an unreadable discriminator version");
                return Err(not_found());
            }
        };
        run.remember_discriminator(discriminator.clone());
        Ok(discriminator)
    }

    /// Draws reset states from one of the run's distributions, on the compute pool.
    pub async fn sample_resets(
        &self,
        run: &RunHandle,
        request: &ResetRequest,
    ) -> Result<(Vec<ResetState>, f64), ApiError> {
        if request.n == 0 || request.n > MAX_RESETS {
            return Err(
                FieldError::new("n", format!("{} is not in 1..={MAX_RESETS}", request.n)).into(),
            );
        }
        if let Some(w) = request.expert_weight {
            if !(0.0..=1.0).contains(&w) {
                return Err(
                    FieldError::new("expert_weight", format!("{w} is not in [0, 1]")).into(),
                );
            }
        }
        let pools = self.reset_pools(run).await?;
        let (spec, request) = (run.spec.clone(), request.clone());
        self.core
            .compute(&run.id, Work::Resets, move || {
                Ok(draw_resets(&spec, &pools, &request))
            })
            .await
            .map_err(ApiError::Internal)?
    }
    /// The run's uploaded datasets of `kind`, for a fit to read page by page.
    pub async fn select_datasets(
        &self,
        run: &RunHandle,
        kind: DatasetKind,
    ) -> Result<DatasetSelection, StoreError> {
        self.store.select_datasets(run.key, kind).await
    }

    /// The next page of `pages`; `None` once every selected dataset is read.
    pub async fn dataset_page(
        &self,
        pages: &mut DatasetPages,
    ) -> Result<Option<Vec<(i64, Transition)>>, StoreError> {
        pages.next_page(&self.store).await
    }

    /// Stores a new discriminator version and hands it to readers and watchers.
    pub(crate) async fn publish_discriminator(
        &self,
        run: &RunHandle,
        discriminator: Discriminator,
    ) -> anyhow::Result<()> {
        let (state, report) = (
            StoredState {
                reward: discriminator.reward.clone(),
                mlp: discriminator.mlp.clone(),
                penalty: discriminator.penalty,
            },
            discriminator.report,
        );
        // An MLP discriminator's JSON is big enough to write off the async threads.
        let (state, report) = self
            .core
            .compute(&run.id, Work::RewardPlayer, move || {
                Ok((
                    serde_json::to_string(&state)?,
                    serde_json::to_string(&report)?,
                ))
            })
            .await?;
        self.store
            .save_discriminator(
                run.key,
                &StoredDiscriminator {
                    version: discriminator.version,
                    iteration: discriminator.iteration,
                    state,
                    report,
                    created_at_ms: discriminator.created_at_ms,
                },
            )
            .await?;
        run.install_discriminator(discriminator);
        Ok(())
    }
}

/// The states of a `SampleResets` call drawn from the run's pools, and the expert weight of
/// the mixture they were drawn with.
fn draw_resets(
    spec: &RunSpec,
    pools: &ResetPools,
    request: &ResetRequest,
) -> Result<(Vec<ResetState>, f64), ApiError> {
    let (expert, offline) = (pools.expert.as_slice(), pools.offline.as_slice());
    let total = pools.expert_total + pools.offline_total;
    let pooled_share = if total == 0 {
        0.0
    } else {
        pools.expert_total as f64 / total as f64
    };
    let weight = match request.distribution {
        ResetDistribution::Expert => 1.0,
        ResetDistribution::Start => 0.0,
        ResetDistribution::Mixture => request
            .expert_weight
            .or(spec.irl.expert_weight)
            .unwrap_or(pooled_share),
    };
    let needs = |pool: &[Transition], what: &str| -> Result<(), ApiError> {
        if pool.is_empty() {
            Err(FieldError::new(
                "distribution",
                format!("the run has no {what} dataset to draw from; upload one first"),
            )
            .into())
        } else {
            Ok(())
        }
    };
    if request.distribution == ResetDistribution::Start {
        return start_states(spec, request, &pools.starts).map(|s| (s, 0.0));
    }
    if weight > 0.0 {
        needs(expert, "expert")?;
    }
    if weight < 1.0 {
        needs(offline, "offline")?;
    }
    if request.roll_in {
        return roll_in(spec, request, expert, offline, weight).map(|s| (s, weight));
    }
    let states = resets::draw_mixture(expert, offline, weight, request.n, request.seed);
    Ok((states, weight))
}

/// Start states: of the run's built-in simulator, else the data's `t = 0` transitions.
fn start_states(
    spec: &RunSpec,
    request: &ResetRequest,
    starts: &[Transition],
) -> Result<Vec<ResetState>, ApiError> {
    if let Some(env_spec) = &spec.environment {
        let mut env =
            crate::envs::make(env_spec).map_err(|m| ApiError::Internal(anyhow::anyhow!(m)))?;
        return Ok(resets::simulator_starts(
            env.as_mut(),
            request.n,
            request.seed,
        ));
    }
    resets::data_starts(starts, request.n, request.seed).ok_or_else(|| {
        FieldError::new(
            "distribution",
            "the run has no built-in environment and no t = 0 transitions to draw start states from",
        )
        .into()
    })
}

/// The BC roll-in substitute: behaviour cloning on the distribution (each pool weighted by
/// its share of it), rolled in on the run's built-in simulator.
fn roll_in(
    spec: &RunSpec,
    request: &ResetRequest,
    expert: &[Transition],
    offline: &[Transition],
    weight: f64,
) -> Result<Vec<ResetState>, ApiError> {
    let env_spec = spec.environment.as_ref().ok_or_else(|| {
        FieldError::new("roll_in", "rolling in needs the run's built-in environment")
    })?;
    let (pool, weights): (Vec<Transition>, Vec<f64>) = match request.distribution {
        ResetDistribution::Expert => (expert.to_vec(), vec![1.0; expert.len()]),
        _ => (
            expert.iter().chain(offline).cloned().collect(),
            resets::mixture_weights(expert.len(), offline.len(), weight),
        ),
    };
    let policy = behaviour_cloning(spec, &pool, &weights).map_err(ApiError::Internal)?;
    let mut env =
        crate::envs::make(env_spec).map_err(|m| ApiError::Internal(anyhow::anyhow!(m)))?;
    Ok(resets::roll_in(
        env.as_mut(),
        &policy,
        request.n,
        request.seed,
    ))
}
