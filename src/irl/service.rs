//! The service side of inverse RL: datasets, rewards, discriminator versions and reset
//! states, shared by the gRPC `Rewards` service and the HTTP API.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Discriminator;
use crate::domain::{Action, ApiError, DatasetInfo, DatasetKind, FieldError, RunSpec, Transition};
use crate::learn::model::{ActContext, Policy};
use crate::learn::{FeatureMap, FeatureMapSpec};
use crate::service::{now_ms, store_error, RunHandle, Service};
use crate::store::codec::{encode_action, encode_f32s};
use crate::store::datasets::StoredDiscriminator;
use crate::store::{LabeledRow, Store};

/// The most states one `Reward` or `SampleResets` call may ask about.
pub const MAX_STATES: usize = 65_536;
pub const MAX_RESETS: u32 = 10_000;

/// Which reset distribution to draw from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResetDistribution {
    /// μ, the start states.
    Start,
    /// ρ_E, the expert's states.
    Expert,
    /// ρ_mix, expert and offline states.
    Mixture,
}

#[derive(Debug, Clone)]
pub struct ResetRequest {
    pub n: u32,
    pub distribution: ResetDistribution,
    pub expert_weight: Option<f64>,
    pub seed: u64,
    pub roll_in: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ResetState {
    pub observation: Vec<f32>,
    pub simulator_state: Vec<f32>,
    pub t: u32,
    pub source: Option<DatasetKind>,
}

/// The stored versions of a run's reward, with version 0 first.
pub async fn load_discriminators(
    store: &Store,
    run_key: i64,
    spec: &RunSpec,
    created_at_ms: i64,
) -> anyhow::Result<Vec<Arc<Discriminator>>> {
    let mut versions = vec![Arc::new(Discriminator::initial(
        spec.observation_dim as usize,
        &spec.irl_options_in_use(),
        created_at_ms,
    ))];
    for stored in store.discriminators(run_key).await? {
        // A version that cannot be read back is skipped, so one bad row cannot keep the
        // server from starting.
        let parsed = serde_json::from_str::<super::StoredState>(&stored.state).and_then(|state| {
            serde_json::from_str::<Option<super::reward::StepReport>>(&stored.report)
                .map(|report| (state, report))
        });
        let (state, report) = match parsed {
            Ok(parsed) => parsed,
            Err(err) => {
                tracing::error!(run_key, version = stored.version, error = %err, "skipping an unreadable discriminator version");
                continue;
            }
        };
        versions.push(Arc::new(Discriminator {
            version: stored.version,
            iteration: stored.iteration,
            reward: state.reward,
            mlp: state.mlp,
            report,
            penalty: state.penalty,
            created_at_ms: stored.created_at_ms,
        }));
    }
    Ok(versions)
}

impl RunHandle {
    pub fn newest_discriminator(&self) -> Arc<Discriminator> {
        let versions = self
            .discriminators
            .read()
            .unwrap_or_else(|p| p.into_inner());
        versions.last().cloned().unwrap_or_else(|| {
            Arc::new(Discriminator::initial(
                self.spec.observation_dim as usize,
                &self.spec.irl_options_in_use(),
                self.created_at_ms,
            ))
        })
    }

    /// A version of the reward; 0 asks for the newest.
    pub fn discriminator(&self, version: u32) -> Result<Arc<Discriminator>, ApiError> {
        if version == 0 {
            return Ok(self.newest_discriminator());
        }
        let versions = self
            .discriminators
            .read()
            .unwrap_or_else(|p| p.into_inner());
        versions
            .iter()
            .find(|d| d.version == version)
            .cloned()
            .ok_or_else(|| {
                ApiError::NotFound(format!(
                    "version: run {} has no discriminator version {version} (newest is {})",
                    self.id,
                    versions.last().map_or(0, |d| d.version)
                ))
            })
    }

    pub fn subscribe_discriminator(&self) -> tokio::sync::watch::Receiver<u32> {
        self.discriminator_watch.subscribe()
    }

    pub(crate) fn install_discriminator(&self, discriminator: Discriminator) {
        let version = discriminator.version;
        self.discriminators
            .write()
            .unwrap_or_else(|p| p.into_inner())
            .push(Arc::new(discriminator));
        self.discriminator_watch.send_replace(version);
    }
}

/// Transitions as the trainer's rows, for fitting behaviour cloning on them.
pub fn as_rows(transitions: &[Transition]) -> Vec<LabeledRow> {
    transitions
        .iter()
        .enumerate()
        .map(|(k, t)| LabeledRow {
            id: k as i64 + 1,
            observation: encode_f32s(&t.observation),
            expert_label: encode_action(&t.action),
        })
        .collect()
}

/// Behaviour cloning with the run's (linear) learner on `transitions`.
pub fn behaviour_cloning(spec: &RunSpec, transitions: &[Transition]) -> anyhow::Result<Policy> {
    behaviour_cloning_weighted(spec, transitions, &vec![1.0; transitions.len()])
}

/// Behaviour cloning with transition i counted `weights[i]` times.
pub fn behaviour_cloning_weighted(
    spec: &RunSpec,
    transitions: &[Transition],
    weights: &[f64],
) -> anyhow::Result<Policy> {
    let mut spec = spec.clone();
    if spec.learner.is_neural() {
        spec.learner = match spec.action_space {
            crate::domain::ActionSpace::Continuous { .. } => crate::learn::LearnerSpec::default(),
            crate::domain::ActionSpace::Discrete { .. } => {
                crate::learn::LearnerSpec::Logistic(Default::default())
            }
        };
    }
    let map = FeatureMap::new(&FeatureMapSpec::Identity, spec.observation_dim as usize)?;
    let rows = as_rows(transitions);
    let linear = crate::trainer::refit_linear(&spec, &rows, weights, &map, None)?;
    Ok(Policy::linear(linear))
}

impl Service {
    /// The run's expert and offline transitions, read once and kept until a dataset is
    /// uploaded or deleted.
    async fn reset_pools(
        &self,
        run: &RunHandle,
    ) -> Result<Arc<(Vec<Transition>, Vec<Transition>)>, ApiError> {
        if let Some(pools) = run
            .reset_pools
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
        {
            return Ok(pools);
        }
        let space = &run.spec.action_space;
        let expert = self
            .store
            .dataset_transitions(run.key, DatasetKind::Expert, space)
            .await
            .map_err(store_error)?;
        let offline = self
            .store
            .dataset_transitions(run.key, DatasetKind::Offline, space)
            .await
            .map_err(store_error)?;
        let pools = Arc::new((expert, offline));
        *run.reset_pools.lock().unwrap_or_else(|p| p.into_inner()) = Some(pools.clone());
        Ok(pools)
    }

    fn forget_pools(run: &RunHandle) {
        *run.reset_pools.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }

    /// Validates and stores a dataset; nothing is stored if any transition is bad.
    pub async fn upload_dataset(
        &self,
        run: &RunHandle,
        name: &str,
        kind: DatasetKind,
        transitions: Vec<Transition>,
    ) -> Result<DatasetInfo, ApiError> {
        crate::domain::dataset::validate_name(name)?;
        if transitions.is_empty() {
            return Err(
                FieldError::new("transitions", "a dataset needs at least one transition").into(),
            );
        }
        if transitions.len() > crate::domain::dataset::MAX_DATASET_TRANSITIONS {
            return Err(FieldError::new(
                "transitions",
                format!(
                    "{} is more than the limit of {}",
                    transitions.len(),
                    crate::domain::dataset::MAX_DATASET_TRANSITIONS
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
            .await
            .map_err(store_error)?;
        Self::forget_pools(run);
        tracing::info!(run = %run.id, dataset = name, kind = kind.as_str(), transitions = info.transitions, "stored dataset");
        run.wake.notify_one();
        Ok(info)
    }

    pub async fn list_datasets(&self, run: &RunHandle) -> Result<Vec<DatasetInfo>, ApiError> {
        self.store.list_datasets(run.key).await.map_err(store_error)
    }

    pub async fn delete_dataset(&self, run: &RunHandle, name: &str) -> Result<u64, ApiError> {
        Self::forget_pools(run);
        self.store
            .delete_dataset(run.key, name)
            .await
            .map_err(store_error)?
            .ok_or_else(|| {
                ApiError::NotFound(format!("name: run {} has no dataset {name:?}", run.id))
            })
    }

    /// Rewards r(s) = w · φ(s) of row-major `observations` under a discriminator version.
    pub fn rewards(
        &self,
        run: &RunHandle,
        observations: &[f32],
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
        let discriminator = run.discriminator(version)?;
        let rewards = observations
            .chunks_exact(dim)
            .map(|o| discriminator.reward_of(o))
            .collect();
        Ok((discriminator.version, rewards))
    }

    /// Draws reset states from one of the run's distributions.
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
        let (expert, offline) = (pools.0.as_slice(), pools.1.as_slice());
        let pooled_share = if expert.is_empty() && offline.is_empty() {
            0.0
        } else {
            expert.len() as f64 / (expert.len() + offline.len()) as f64
        };
        let weight = match request.distribution {
            ResetDistribution::Expert => 1.0,
            ResetDistribution::Start => 0.0,
            ResetDistribution::Mixture => request
                .expert_weight
                .or(run.spec.irl.expert_weight)
                .unwrap_or(pooled_share),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(request.seed);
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
            return self
                .start_states(run, request, expert, offline)
                .map(|s| (s, 0.0));
        }
        if weight > 0.0 {
            needs(expert, "expert")?;
        }
        if weight < 1.0 {
            needs(offline, "offline")?;
        }
        if request.roll_in {
            // Behaviour cloning on the distribution: each pool weighted by its share of it.
            let (pool, weights): (Vec<Transition>, Vec<f64>) = match request.distribution {
                ResetDistribution::Expert => (expert.to_vec(), vec![1.0; expert.len()]),
                _ => {
                    let per_expert = weight / expert.len().max(1) as f64;
                    let per_offline = (1.0 - weight) / offline.len().max(1) as f64;
                    let weights = std::iter::repeat_n(per_expert, expert.len())
                        .chain(std::iter::repeat_n(per_offline, offline.len()))
                        .map(|w| w * (expert.len() + offline.len()) as f64)
                        .collect();
                    (expert.iter().chain(offline).cloned().collect(), weights)
                }
            };
            let (spec, request) = (run.spec.clone(), request.clone());
            return tokio::task::spawn_blocking(move || roll_in(&spec, &request, &pool, &weights))
                .await
                .map_err(|e| ApiError::Internal(e.into()))?
                .map(|s| (s, weight));
        }
        let states = (0..request.n)
            .map(|_| {
                let (pool, kind) = if rng.gen::<f64>() < weight {
                    (expert, DatasetKind::Expert)
                } else {
                    (offline, DatasetKind::Offline)
                };
                let t = &pool[rng.gen_range(0..pool.len())];
                ResetState {
                    observation: t.observation.clone(),
                    simulator_state: t.simulator_state.clone(),
                    t: t.t,
                    source: Some(kind),
                }
            })
            .collect();
        Ok((states, weight))
    }

    fn start_states(
        &self,
        run: &RunHandle,
        request: &ResetRequest,
        expert: &[Transition],
        offline: &[Transition],
    ) -> Result<Vec<ResetState>, ApiError> {
        if let Some(env_spec) = &run.spec.environment {
            let mut env =
                crate::envs::make(env_spec).map_err(|m| ApiError::Internal(anyhow::anyhow!(m)))?;
            return Ok((0..request.n)
                .map(|k| {
                    let observation = env.reset(request.seed.wrapping_add(u64::from(k)));
                    ResetState {
                        observation,
                        simulator_state: env.simulator_state(),
                        t: 0,
                        source: None,
                    }
                })
                .collect());
        }
        let starts: Vec<&Transition> = expert.iter().chain(offline).filter(|t| t.t == 0).collect();
        if starts.is_empty() {
            return Err(FieldError::new(
                "distribution",
                "the run has no built-in environment and no t = 0 transitions to draw start states from",
            )
            .into());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(request.seed);
        Ok((0..request.n)
            .map(|_| {
                let t = starts[rng.gen_range(0..starts.len())];
                ResetState {
                    observation: t.observation.clone(),
                    simulator_state: t.simulator_state.clone(),
                    t: 0,
                    source: None,
                }
            })
            .collect())
    }

    /// Stores a new discriminator version and hands it to readers and watchers.
    pub(crate) async fn publish_discriminator(
        &self,
        run: &RunHandle,
        discriminator: Discriminator,
    ) -> anyhow::Result<()> {
        self.store
            .save_discriminator(
                run.key,
                &StoredDiscriminator {
                    version: discriminator.version,
                    iteration: discriminator.iteration,
                    state: serde_json::to_string(&super::StoredState {
                        reward: discriminator.reward.clone(),
                        mlp: discriminator.mlp.clone(),
                        penalty: discriminator.penalty,
                    })?,
                    report: serde_json::to_string(&discriminator.report)?,
                    created_at_ms: discriminator.created_at_ms,
                },
            )
            .await?;
        run.install_discriminator(discriminator);
        Ok(())
    }
}

/// The BC roll-in substitute for simulators that cannot be set to a state: behaviour
/// cloning on the pool, rolled in from a start state for t ~ U{0..H−1} steps.
fn roll_in(
    spec: &RunSpec,
    request: &ResetRequest,
    pool: &[Transition],
    weights: &[f64],
) -> Result<Vec<ResetState>, ApiError> {
    let env_spec = spec.environment.as_ref().ok_or_else(|| {
        ApiError::InvalidArgument(FieldError::new(
            "roll_in",
            "rolling in needs the run's built-in environment",
        ))
    })?;
    let policy = behaviour_cloning_weighted(spec, pool, weights).map_err(ApiError::Internal)?;
    let mut env =
        crate::envs::make(env_spec).map_err(|m| ApiError::Internal(anyhow::anyhow!(m)))?;
    let mut rng = ChaCha8Rng::seed_from_u64(request.seed);
    let horizon = env.horizon();
    Ok((0..request.n)
        .map(|k| {
            let mut observation = env.reset(request.seed.wrapping_add(u64::from(k)));
            let steps = rng.gen_range(0..horizon);
            let mut t = 0;
            while t < steps {
                let action = policy.act(&observation, ActContext { t, draw: rng.gen() });
                let transition = env.step(&action);
                observation = transition.observation;
                t += 1;
                if transition.done {
                    break;
                }
            }
            ResetState {
                observation,
                simulator_state: env.simulator_state(),
                t,
                source: None,
            }
        })
        .collect())
}
