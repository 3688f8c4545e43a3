//! The background trainer of one run: "Train classifier π̂ᵢ₊₁ on D" whenever iteration i's
//! quota of labeled steps is committed.
//!
//! One task per unfinished run. It sleeps until the ingest path wakes it, checks the quota, and
//! then fits on the aggregated dataset of all iterations (numeric work on the blocking pool),
//! scores the new version with β = 0 episodes of the run's built-in simulator, and publishes
//! version i + 1 with its score and the learner's state in one transaction. Workers see the
//! new version in their next ack or through `WatchPolicy`.
//!
//! What is fit, and on which data, follows the algorithm:
//! - DAgger, BC, HG-DAgger, the query-efficient variant and DART fit on all of D; SMILe and
//!   Forward Training fit a new part on iteration i's data only and add it to the previous
//!   version's parts (a mixture, or the next timestep block).
//! - Ridge regression on all of D keeps ΦᵀΦ and ΦᵀY (one pair per ensemble member) with the
//!   id of the last step folded in, so a refit reads only the steps committed since the
//!   previous fit; after a restart it resumes from the statistics saved with the newest
//!   version. Other fits read their rows in pages, logistic regression warm-started from the
//!   previous weights.
//! - An ensemble of K members fits each on a bootstrap resample of D: step s counts
//!   Poisson(1)-many times in member k, drawn from a hash of (seed, k, s), so every refit sees
//!   the same resample.
//! - Online mode folds each labeled step into the learner as it is committed and never reads D
//!   back (it replays only steps committed after the last saved state when it restarts).
//! - DART fits the noise of the next iteration's rollouts to the new learner's error on the
//!   iteration's data.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::algo::dagger::best_version;
use crate::algo::evaluate::evaluate;
use crate::domain::{Action, ActionSpace, Algorithm, Evaluation, RunSpec, RunStatus};
use crate::learn::adam::inverse_frequency_weights;
use crate::learn::cnn::Cnn;
use crate::learn::mlp::{InputStats, Mlp};
use crate::learn::model::{ActContext, ExpertNoise, Part, Policy, Structure};
use crate::learn::neural::{train_page, Net, NetTrainer, NeuralConfig, Page, PageTargets};
use crate::learn::online::OnlineLogistic;
use crate::learn::{fit_logistic, FeatureMap, LearnerSpec, LinearPolicy, RidgeStats};
use crate::service::{now_ms, OnlineSample, PublishedPolicy, RunHandle, RunState, Service};
use crate::store::codec::{decode_action, decode_f32s};
use crate::store::queue::NewLabels;
use crate::store::{FitState, LabeledRow, NewVersion, PolicyMeta, Scope};

/// Steps read from SQLite per page while folding new data into a fit.
const PAGE: u32 = 8192;

/// Backoff between attempts at a fit that failed (a full disk, a locked file).
const RETRY_START: Duration = Duration::from_secs(1);
const RETRY_MAX: Duration = Duration::from_secs(60);

/// Starts the trainer of `run` on the service's task tracker.
pub fn spawn(service: Arc<Service>, run: Arc<RunHandle>) {
    let tasks = service.tasks.clone();
    tasks.spawn(async move {
        // A trainer that cannot even start (the saved state unreadable for a moment) tries
        // again, so a run is never left waiting for a fit that will not come.
        let mut retry = RETRY_START;
        loop {
            match train(service.clone(), run.clone()).await {
                Ok(()) => return,
                Err(err) => {
                    tracing::error!(run = %run.id, error = format!("{err:#}"), retry_in = ?retry, "trainer failed")
                }
            }
            tokio::select! {
                _ = tokio::time::sleep(retry) => {}
                _ = service.shutdown.cancelled() => return,
            }
            retry = (retry * 2).min(RETRY_MAX);
        }
    });
}

/// The learner's state between fits.
enum Learner {
    /// Ridge on all of D: ΦᵀΦ and ΦᵀY per ensemble member, and the last step and label ids
    /// they include.
    Ridge {
        members: Vec<RidgeStats>,
        through_step: i64,
        through_label: i64,
    },
    /// Refit from the stored rows each time.
    Refit,
    /// Online mode: updated from the run's inbox as steps are committed.
    Online {
        state: OnlineState,
        through_step: i64,
    },
}

#[derive(Clone)]
enum OnlineState {
    Ridge(RidgeStats),
    Logistic(OnlineLogistic),
}

impl OnlineState {
    fn to_bytes(&self) -> Vec<u8> {
        match self {
            OnlineState::Ridge(stats) => stats.to_bytes(),
            OnlineState::Logistic(ogd) => ogd.to_bytes(),
        }
    }
}

/// First bytes of the saved statistics of a ridge ensemble.
const ENSEMBLE_MAGIC: &[u8; 8] = b"APRENSEM";

fn members_to_bytes(members: &[RidgeStats]) -> Vec<u8> {
    if let [one] = members {
        return one.to_bytes();
    }
    let mut out = ENSEMBLE_MAGIC.to_vec();
    out.extend_from_slice(&(members.len() as u32).to_le_bytes());
    for member in members {
        let bytes = member.to_bytes();
        out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
        out.extend_from_slice(&bytes);
    }
    out
}

fn members_from_bytes(bytes: &[u8]) -> anyhow::Result<Vec<RidgeStats>> {
    if !bytes.starts_with(ENSEMBLE_MAGIC) {
        return Ok(vec![RidgeStats::from_bytes(bytes)?]);
    }
    let mut rest = &bytes[ENSEMBLE_MAGIC.len()..];
    let mut take = |n: usize| -> anyhow::Result<&[u8]> {
        anyhow::ensure!(
            rest.len() >= n,
            "the saved ensemble statistics are truncated"
        );
        let (head, tail) = rest.split_at(n);
        rest = tail;
        Ok(head)
    };
    let count = u32::from_le_bytes(take(4)?.try_into()?) as usize;
    let mut members = Vec::with_capacity(count);
    for _ in 0..count {
        let len = u64::from_le_bytes(take(8)?.try_into()?) as usize;
        members.push(RidgeStats::from_bytes(take(len)?)?);
    }
    Ok(members)
}

/// A step's identity for the bootstrap: a hash (FNV-1a) of its stored observation, so the
/// resample depends on the data alone, not on the row ids other runs' steps interleave with.
pub fn step_key(observation: &[u8]) -> u64 {
    observation.iter().fold(0xCBF2_9CE4_8422_2325u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3)
    })
}

/// How many times the step with key `key` ([`step_key`]) counts in ensemble member
/// `member`: 1 without an ensemble, else a Poisson(1) draw from a hash of (seed, member,
/// step), the online bootstrap.
pub fn bootstrap_weight(seed: u64, member: usize, members: usize, key: u64) -> f64 {
    if members <= 1 {
        return 1.0;
    }
    let mut z = seed ^ (member as u64).wrapping_mul(0xD1B5_4A32_D192_ED03) ^ key;
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let u = (z >> 11) as f64 / (1u64 << 53) as f64;
    // Inverse CDF of Poisson(1): P(k) = e⁻¹ / k!.
    let mut k = 0u32;
    let mut p = (-1.0f64).exp();
    let mut cdf = p;
    while u > cdf && k < 12 {
        k += 1;
        p /= f64::from(k);
        cdf += p;
    }
    f64::from(k)
}

/// The feature map every linear part of the run uses: the initial policy's.
fn run_feature_map(run: &RunHandle) -> anyhow::Result<FeatureMap> {
    match run.newest_policy().policy.parts.first() {
        Some(Part::Linear(p)) => Ok(p.feature_map.clone()),
        // Networks read the observation itself.
        Some(Part::Mlp(_) | Part::Cnn(_) | Part::Beta(_)) => Ok(FeatureMap::new(
            &crate::learn::FeatureMapSpec::Identity,
            run.spec.observation_dim as usize,
        )?),
        None => anyhow::bail!("the run's policy has no parts"),
    }
}

/// Reads the learner state saved with the newest version, or starts a fresh one.
async fn restore_learner(
    service: &Service,
    run: &RunHandle,
    feature_map: &FeatureMap,
) -> anyhow::Result<Learner> {
    let spec = &run.spec;
    let outputs = spec.action_space.outputs();
    let saved = service.store.fit_state(run.key).await?;
    if spec.online {
        let (state, through_step) = match (&spec.learner, saved) {
            (LearnerSpec::Ridge { .. }, Some(saved)) => {
                let stats = RidgeStats::from_bytes(&saved.state)?;
                anyhow::ensure!(
                    stats.feature_dim() == feature_map.dim() && stats.outputs() == outputs,
                    "the saved online statistics are {}x{}, the run needs {}x{}",
                    stats.feature_dim(),
                    stats.outputs(),
                    feature_map.dim(),
                    outputs
                );
                (OnlineState::Ridge(stats), saved.through_step)
            }
            (LearnerSpec::Logistic(_), Some(saved)) => {
                let ogd = OnlineLogistic::from_bytes(&saved.state)?;
                anyhow::ensure!(
                    ogd.weights.shape() == (outputs, feature_map.dim()),
                    "the saved online weights do not fit the run's {outputs} classes x {} features",
                    feature_map.dim()
                );
                (OnlineState::Logistic(ogd), saved.through_step)
            }
            (LearnerSpec::Ridge { .. }, None) => (
                OnlineState::Ridge(RidgeStats::new(feature_map.dim(), outputs)),
                0,
            ),
            (LearnerSpec::Logistic(config), None) => (
                OnlineState::Logistic(OnlineLogistic::new(
                    outputs,
                    feature_map.dim(),
                    config.learning_rate,
                    config.l2,
                )),
                0,
            ),
            (LearnerSpec::Mlp(_) | LearnerSpec::Cnn(_), _) => {
                anyhow::bail!("online mode needs a ridge or logistic learner")
            }
        };
        let mut learner = Learner::Online {
            state,
            through_step,
        };
        // Steps acknowledged after the saved state but before a restart are folded in
        // once; in steady state nothing is read back.
        let mut after = through_step;
        loop {
            let page = service
                .store
                .labeled_steps_after(run.key, Scope::All, after, PAGE)
                .await?;
            let Some(last) = page.last() else { break };
            after = last.id;
            let samples = page
                .iter()
                .map(|row| {
                    let (observation, label) =
                        decode_row(row, feature_map.input_dim(), &spec.action_space)?;
                    Ok(OnlineSample {
                        step_id: row.id,
                        observation,
                        label,
                    })
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            fold_online(&mut learner, feature_map, &samples)?;
        }
        return Ok(learner);
    }
    let incremental_ridge = matches!(spec.learner, LearnerSpec::Ridge { .. })
        && !spec.algorithm.fits_on_own_iteration()
        && !spec.algorithm.uses_datasets();
    if !incremental_ridge {
        return Ok(Learner::Refit);
    }
    let k = spec.ensemble_size() as usize;
    Ok(match saved {
        Some(saved) => {
            let members =
                members_from_bytes(&saved.state).context("reading the saved ridge statistics")?;
            anyhow::ensure!(
                members.len() == k
                    && members
                        .iter()
                        .all(|m| m.feature_dim() == feature_map.dim() && m.outputs() == outputs),
                "the saved ridge statistics do not fit the run's {k} members of {}x{}",
                feature_map.dim(),
                outputs
            );
            Learner::Ridge {
                members,
                through_step: saved.through_step,
                through_label: saved.through_label,
            }
        }
        None => Learner::Ridge {
            members: vec![RidgeStats::new(feature_map.dim(), outputs); k],
            through_step: 0,
            through_label: 0,
        },
    })
}

/// Folds samples the online learner has not seen into it.
fn fold_online(
    learner: &mut Learner,
    map: &FeatureMap,
    samples: &[OnlineSample],
) -> anyhow::Result<()> {
    let Learner::Online {
        state,
        through_step,
    } = learner
    else {
        return Ok(());
    };
    let mut phi = vec![0.0; map.dim()];
    for sample in samples {
        if sample.step_id <= *through_step {
            continue;
        }
        map.apply_into(&sample.observation, &mut phi);
        match (&mut *state, &sample.label) {
            (OnlineState::Ridge(stats), Action::Continuous(values)) => {
                let y: Vec<f64> = values.iter().map(|&v| f64::from(v)).collect();
                stats.add(&phi, &y);
            }
            (OnlineState::Logistic(ogd), Action::Discrete(label)) => ogd.update(&phi, *label)?,
            _ => anyhow::bail!("step {} has a label of the wrong kind", sample.step_id),
        }
        *through_step = sample.step_id;
    }
    Ok(())
}

/// Takes the online inbox and folds it into the learner, off the async threads.
async fn drain_inbox(
    run: &RunHandle,
    feature_map: &FeatureMap,
    learner: &mut Learner,
) -> anyhow::Result<()> {
    if !matches!(learner, Learner::Online { .. }) {
        return Ok(());
    }
    let samples = std::mem::take(&mut *run.online_inbox.lock().unwrap_or_else(|p| p.into_inner()));
    if samples.is_empty() {
        return Ok(());
    }
    let mut moved = std::mem::replace(learner, Learner::Refit);
    let map = feature_map.clone();
    let (back, result) = tokio::task::spawn_blocking(move || {
        let result = fold_online(&mut moved, &map, &samples);
        (moved, result)
    })
    .await?;
    *learner = back;
    result
}

async fn train(service: Arc<Service>, run: Arc<RunHandle>) -> anyhow::Result<()> {
    let feature_map = run_feature_map(&run)?;
    let mut learner = restore_learner(&service, &run, &feature_map).await?;
    let mut retry = RETRY_START;
    loop {
        let state = run.state();
        if state.status == RunStatus::Completed || service.shutdown.is_cancelled() {
            return Ok(());
        }
        drain_inbox(&run, &feature_map, &mut learner).await?;
        if run.ready_to_fit(service.clock.now_ms()) {
            drain_inbox(&run, &feature_map, &mut learner).await?;
            match fit_iteration(&service, &run, &feature_map, &mut learner, state).await {
                Ok(()) => retry = RETRY_START,
                Err(err) => {
                    // Nothing of a failed fit was published; the iteration is fit again, so
                    // workers waiting for the next version are not left waiting forever.
                    tracing::error!(run = %run.id, iteration = state.iteration, error = format!("{err:#}"), retry_in = ?retry, "fit failed");
                    run.set_status(RunStatus::Collecting);
                    tokio::select! {
                        _ = tokio::time::sleep(retry) => {}
                        _ = service.shutdown.cancelled() => return Ok(()),
                    }
                    retry = (retry * 2).min(RETRY_MAX);
                }
            }
            continue;
        }
        // Sleep until new data arrives, or until the fit deadline if the run has one.
        let until_deadline = run
            .fit_deadline_ms()
            .map(|deadline| {
                Duration::from_millis((deadline - service.clock.now_ms()).max(0) as u64 + 1)
            })
            .unwrap_or(Duration::from_secs(3600));
        tokio::select! {
            _ = run.wake.notified() => {}
            _ = tokio::time::sleep(until_deadline) => {}
            _ = service.shutdown.cancelled() => return Ok(()),
        }
    }
}

/// Reads every labeled row of `scope`, page by page.
async fn read_rows(
    service: &Service,
    run: &RunHandle,
    scope: Scope,
) -> anyhow::Result<Vec<LabeledRow>> {
    let mut rows = Vec::new();
    let mut through = 0;
    loop {
        let page = service
            .store
            .labeled_steps_after(run.key, scope, through, PAGE)
            .await?;
        let Some(last) = page.last() else { break };
        through = last.id;
        rows.extend(page);
    }
    Ok(rows)
}

/// The fitted members, |D| they saw, and the learner state to keep if the version is
/// published.
struct Fitted {
    members: Vec<Part>,
    dataset_size: u64,
    learner: Option<Learner>,
}

/// Fits the iteration's learner(s) on the data its algorithm reads.
async fn fit_members(
    service: &Service,
    run: &Arc<RunHandle>,
    feature_map: &FeatureMap,
    learner: &Learner,
    state: RunState,
) -> anyhow::Result<Fitted> {
    let spec = &run.spec;
    match (learner, &spec.learner) {
        (
            Learner::Ridge {
                members,
                through_step,
                through_label,
            },
            LearnerSpec::Ridge { lambda },
        ) => {
            // One snapshot: the labeled steps the statistics have not seen, and the labels
            // that arrived (or were overridden) for steps they had already passed over.
            let new = service
                .store
                .new_labels(run.key, *through_step, *through_label)
                .await?;
            let (members, map, space, lambda, seed) = (
                members.clone(),
                feature_map.clone(),
                spec.action_space.clone(),
                *lambda,
                spec.seed,
            );
            let (through_step, through_label, dataset_size) =
                (new.through_step, new.through_label, new.dataset_size);
            let (members, parts) = tokio::task::spawn_blocking(
                move || -> anyhow::Result<(Vec<RidgeStats>, Vec<Part>)> {
                    let k = members.len();
                    let mut folded = Vec::with_capacity(k);
                    let mut parts = Vec::with_capacity(k);
                    for (member, stats) in members.into_iter().enumerate() {
                        let weight = |id| bootstrap_weight(seed, member, k, id);
                        let stats = fold_ridge(stats, &map, &space, &new, weight)?;
                        let weights = stats.solve(lambda)?;
                        parts.push(Part::Linear(LinearPolicy::new(
                            map.clone(),
                            weights,
                            space.clone(),
                        )?));
                        folded.push(stats);
                    }
                    Ok((folded, parts))
                },
            )
            .await??;
            Ok(Fitted {
                members: parts,
                dataset_size,
                learner: Some(Learner::Ridge {
                    members,
                    through_step,
                    through_label,
                }),
            })
        }
        (
            Learner::Online {
                state: online,
                through_step,
            },
            _,
        ) => {
            let weights = match (online, &spec.learner) {
                (OnlineState::Ridge(stats), LearnerSpec::Ridge { lambda }) => {
                    stats.solve(*lambda)?
                }
                (OnlineState::Logistic(ogd), _) => ogd.weights.clone(),
                _ => anyhow::bail!("the online state does not match the run's learner"),
            };
            // |D| as folded in: the steps the statistics (or gradient steps) have seen.
            let dataset_size = match online {
                OnlineState::Ridge(stats) => stats.count(),
                OnlineState::Logistic(ogd) => ogd.n,
            };
            let part = Part::Linear(LinearPolicy::new(
                feature_map.clone(),
                weights,
                spec.action_space.clone(),
            )?);
            Ok(Fitted {
                members: vec![part],
                dataset_size,
                learner: Some(Learner::Online {
                    state: online.clone(),
                    through_step: *through_step,
                }),
            })
        }
        (Learner::Refit, LearnerSpec::Mlp(config) | LearnerSpec::Cnn(config)) => {
            let (members, dataset_size) =
                fit_neural(service, run, config, fit_scope(spec, state), state).await?;
            Ok(Fitted {
                members,
                dataset_size,
                learner: None,
            })
        }
        (Learner::Refit, _) => {
            let rows = read_rows(service, run, fit_scope(spec, state)).await?;
            let dataset_size = rows.len() as u64;
            let k = spec.ensemble_size() as usize;
            let newest = run.newest_policy();
            // Warm starts: member j from the previous version's member j, where it has one.
            let warm: Vec<Option<DMatrix<f64>>> = (0..k)
                .map(
                    |j| match (&newest.policy.structure, newest.policy.parts.get(j)) {
                        (Structure::Single | Structure::Ensemble, Some(Part::Linear(p))) => {
                            Some(p.weights.clone())
                        }
                        _ => None,
                    },
                )
                .collect();
            let (spec, map) = (spec.clone(), feature_map.clone());
            let members = tokio::task::spawn_blocking(move || -> anyhow::Result<Vec<Part>> {
                (0..k)
                    .map(|member| {
                        let weights: Vec<f64> = rows
                            .iter()
                            .map(|row| {
                                bootstrap_weight(spec.seed, member, k, step_key(&row.observation))
                            })
                            .collect();
                        refit_linear(&spec, &rows, &weights, &map, warm[member].as_ref())
                            .map(Part::Linear)
                    })
                    .collect()
            })
            .await??;
            Ok(Fitted {
                members,
                dataset_size,
                learner: None,
            })
        }
        _ => anyhow::bail!("the learner state does not match the run's learner"),
    }
}

/// MM, FILTER, GUITAR and the BC baselines, which learn from the uploaded datasets.
///
/// The BC baselines fit the run's learner on the expert data (and the offline data). The
/// inverse-RL algorithms take one no-regret step of the reward against the learner's visits
/// in this iteration, publish the new discriminator version, and answer it with PSDP from
/// their reset distribution: MM the learner's own visits from the start states, FILTER the
/// expert's states, GUITAR the expert's and the offline data's. PSDP runs exactly on tabular
/// built-in environments; on any other the policy is left to the client's own RL (the version
/// republishes the previous policy).
async fn fit_from_datasets(
    service: &Service,
    run: &Arc<RunHandle>,
    state: RunState,
) -> anyhow::Result<(Policy, u64)> {
    use crate::domain::DatasetKind;
    let spec = &run.spec;
    let space = &spec.action_space;
    let expert = service
        .store
        .dataset_transitions(run.key, DatasetKind::Expert, space)
        .await?;
    anyhow::ensure!(
        !expert.is_empty(),
        "run {} has no expert dataset: upload one (Rewards.UploadDataset or POST /v1/runs/{}/datasets) before its first fit",
        run.id,
        run.id
    );
    let needs_offline = matches!(spec.algorithm, Algorithm::Guitar | Algorithm::BcMixed);
    let offline = if needs_offline {
        service
            .store
            .dataset_transitions(run.key, DatasetKind::Offline, space)
            .await?
    } else {
        Vec::new()
    };
    anyhow::ensure!(
        !needs_offline || !offline.is_empty(),
        "run {} ({}) needs an offline dataset as well",
        run.id,
        spec.algorithm.as_str()
    );
    if matches!(spec.algorithm, Algorithm::BcExpert | Algorithm::BcMixed) {
        let mut data = expert;
        data.extend(offline);
        let n = data.len() as u64;
        let spec = spec.clone();
        let policy = tokio::task::spawn_blocking(move || {
            crate::irl::service::behaviour_cloning(&spec, &data)
        })
        .await??;
        return Ok((policy, n));
    }

    // The reward player: one step against this iteration's learner, unless an interrupted
    // fit of the same iteration already took it.
    let dim = spec.observation_dim as usize;
    let learner = service
        .store
        .iteration_states(run.key, state.iteration)
        .await?;
    anyhow::ensure!(
        !learner.is_empty(),
        "iteration {} has no rollouts",
        state.iteration
    );
    let previous = run.newest_discriminator();
    let discriminator = if previous.iteration == state.iteration && previous.version > 0 {
        previous
    } else {
        let expert_mean =
            crate::irl::mean_features(expert.iter().map(|t| t.observation.as_slice()), dim);
        let learner_mean =
            crate::irl::mean_features(learner.iter().map(|(_, o, _)| o.as_slice()), dim);
        let mut reward = previous.reward.clone();
        let (mlp, report, penalty) = match &previous.mlp {
            None => (None, reward.step(&expert_mean, &learner_mean), None),
            Some(net) => {
                let mut net = net.clone();
                let expert_states: Vec<Vec<f32>> =
                    expert.iter().map(|t| t.observation.clone()).collect();
                let learner_states: Vec<Vec<f32>> =
                    learner.iter().map(|(_, o, _)| o.clone()).collect();
                let (iteration, iterations, seed) = (
                    state.iteration,
                    spec.iterations,
                    spec.seed ^ u64::from(state.iteration),
                );
                let (net, trained) = tokio::task::spawn_blocking(move || {
                    let trained =
                        net.train(&expert_states, &learner_states, iteration, iterations, seed);
                    (net, trained)
                })
                .await?;
                let trained = trained?;
                // r = −f: the expert's and the learner's mean rewards, and the gap between.
                let report = crate::irl::reward::StepReport {
                    expert_value: -trained.expert_mean,
                    learner_value: -trained.learner_mean,
                    ipm_gap: trained.learner_mean - trained.expert_mean,
                    loss: trained.learner_mean - trained.expert_mean,
                    learning_rate: trained.learning_rate,
                };
                (Some(net), report, Some(trained.penalty))
            }
        };
        let next = crate::irl::Discriminator {
            version: previous.version + 1,
            iteration: state.iteration,
            reward,
            mlp,
            report: Some(report),
            penalty,
            created_at_ms: now_ms(),
        };
        tracing::info!(
            version = next.version,
            ipm_gap = report.ipm_gap,
            loss = report.loss,
            "reward step"
        );
        anyhow::ensure!(
            next.reward.is_finite() && report.loss.is_finite(),
            "the reward step gave non-finite numbers (are the observations finite and of a sane scale?)"
        );
        service.publish_discriminator(run, next.clone()).await?;
        Arc::new(next)
    };

    // The RL player.
    let newest = run.newest_policy();
    let tabular = spec
        .environment
        .as_ref()
        .and_then(crate::envs::maze::tabular)
        .filter(|_| spec.irl.rl == crate::domain::run::RlSolver::Auto);
    let Some((model, horizon)) = tabular else {
        let resets = ResetSets {
            expert: &expert,
            offline: &offline,
            learner: &learner,
        };
        return rl_response(spec, state.iteration, &newest, &discriminator, resets)
            .await
            .map(|policy| (policy, expert.len() as u64));
    };
    let model = &*model;
    let horizon = horizon as usize;
    let mut support = vec![vec![false; model.states()]; horizon];
    let mut mark = |t: u32, observation: &[f32]| {
        if let (Some(row), Some(s)) = (support.get_mut(t as usize), model.state_of(observation)) {
            row[s] = true;
        }
    };
    match spec.algorithm {
        Algorithm::Mm => learner.iter().for_each(|(t, o, _)| mark(*t, o)),
        Algorithm::Filter => expert.iter().for_each(|t| mark(t.t, &t.observation)),
        _ => expert
            .iter()
            .chain(&offline)
            .for_each(|t| mark(t.t, &t.observation)),
    }
    let previous_policy =
        crate::irl::psdp::TabularPolicy::from_policy(&newest.policy, model, horizon);
    let reward = |s: usize| discriminator.reward_of(&model.observation_of(s));
    let improved = crate::irl::psdp::psdp(model, reward, &support, &previous_policy);
    Ok((improved.to_policy(model)?, expert.len() as u64))
}

/// Where the RL player's rollouts may start: the expert's and the offline data, and the
/// learner's own visits this iteration.
struct ResetSets<'a> {
    expert: &'a [crate::domain::Transition],
    offline: &'a [crate::domain::Transition],
    learner: &'a [(u32, Vec<f32>, Vec<f32>)],
}

/// The RL player's answer to the new reward on a built-in simulator, from the mode's reset
/// states: Monte-Carlo PSDP with discrete actions, PPO with continuous ones; the previous
/// policy where there is no built-in simulator (clients then run their own RL with `Reward`
/// and `SampleResets`).
async fn rl_response(
    spec: &RunSpec,
    iteration: u32,
    newest: &PublishedPolicy,
    discriminator: &Arc<crate::irl::Discriminator>,
    sets: ResetSets<'_>,
) -> anyhow::Result<Policy> {
    use crate::irl::psdp_mc::{psdp_monte_carlo, McConfig, ResetPoint};
    let ResetSets {
        expert,
        offline,
        learner,
    } = sets;
    let Some(env_spec) = spec.environment.clone() else {
        return Ok(newest.policy.clone());
    };
    let point = |t: &crate::domain::Transition| ResetPoint {
        t: t.t,
        observation: t.observation.clone(),
        simulator_state: t.simulator_state.clone(),
    };
    let resets: Vec<ResetPoint> = match spec.algorithm {
        Algorithm::Mm => learner
            .iter()
            .map(|(t, o, s)| ResetPoint {
                t: *t,
                observation: o.clone(),
                simulator_state: s.clone(),
            })
            .collect(),
        Algorithm::Filter => expert.iter().map(point).collect(),
        _ => expert.iter().chain(offline).map(point).collect(),
    };
    let (previous, discriminator) = (newest.policy.clone(), discriminator.clone());
    if let ActionSpace::Continuous { .. } = &spec.action_space {
        let warm = match previous.parts.as_slice() {
            [Part::Beta(policy)] => Some(policy.clone()),
            _ => None,
        };
        let (config, seed, space) = (
            spec.irl.ppo,
            spec.seed ^ u64::from(iteration).wrapping_mul(0x9E37_79B9),
            spec.action_space.clone(),
        );
        return tokio::task::spawn_blocking(move || {
            let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
            let reward = |o: &[f32]| discriminator.reward_of(o);
            let (policy, rounds) =
                crate::irl::ppo::ppo(env.as_mut(), &reward, &resets, warm, &config, seed)?;
            if let (Some(first), Some(last)) = (rounds.first(), rounds.last()) {
                tracing::info!(
                    iteration,
                    rounds = rounds.len(),
                    first_reward = first.mean_reward,
                    last_reward = last.mean_reward,
                    clip_fraction = last.clip_fraction,
                    "PPO on the learned reward"
                );
            }
            Ok(Policy::single(Part::Beta(policy), space))
        })
        .await?;
    }
    let config = McConfig {
        steps_per_part: spec.irl.psdp_steps_per_part,
        seed: spec.seed,
        ..McConfig::default()
    };
    tokio::task::spawn_blocking(move || {
        let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
        let reward = |o: &[f32]| discriminator.reward_of(o);
        psdp_monte_carlo(env.as_mut(), &reward, &resets, &previous, &config)
    })
    .await?
}

/// The data iteration `state.iteration`'s fit reads.
fn fit_scope(spec: &RunSpec, state: RunState) -> Scope {
    if spec.algorithm.fits_on_own_iteration() {
        Scope::Iteration(state.iteration)
    } else {
        Scope::All
    }
}

/// Decodes a page of stored rows into observations and targets for minibatch training.
fn decode_page(rows: &[LabeledRow], spec: &RunSpec) -> anyhow::Result<Page> {
    let dim = spec.observation_dim as usize;
    let space = &spec.action_space;
    let mut x = DMatrix::<f32>::zeros(rows.len(), dim);
    let mut classes = Vec::new();
    let mut continuous = DMatrix::<f32>::zeros(
        if matches!(space, ActionSpace::Continuous { .. }) {
            rows.len()
        } else {
            0
        },
        space.outputs(),
    );
    for (i, row) in rows.iter().enumerate() {
        let (observation, label) = decode_row(row, dim, space)?;
        for (j, v) in observation.iter().enumerate() {
            x[(i, j)] = *v;
        }
        match label {
            Action::Continuous(values) => {
                for (j, v) in values.iter().enumerate() {
                    continuous[(i, j)] = *v;
                }
            }
            Action::Discrete(label) => classes.push(label),
        }
    }
    let targets = match space {
        ActionSpace::Continuous { .. } => PageTargets::Continuous(continuous),
        ActionSpace::Discrete { .. } => PageTargets::Classes(classes),
    };
    Ok(Page { x, targets })
}

/// Neural members, trained with Adam on minibatches that stream from the store one page of
/// [`PAGE`] rows at a time (shuffled within the page), `epochs` passes per fit. Networks
/// warm-start from the previous version's where the algorithm refits the same policy; new
/// networks get the input normalisation of one streaming pass over the data, which also
/// counts the classes for the inverse-frequency weights.
async fn fit_neural(
    service: &Service,
    run: &Arc<RunHandle>,
    config: &NeuralConfig,
    scope: Scope,
    state: RunState,
) -> anyhow::Result<(Vec<Part>, u64)> {
    let spec = &run.spec;
    let dim = spec.observation_dim as usize;
    let outputs = spec.action_space.outputs();
    let k = spec.ensemble_size() as usize;
    let mut stats = InputStats::new(dim);
    let mut counts = vec![0u64; outputs];
    let mut n = 0u64;
    let mut after = 0;
    loop {
        let page = service
            .store
            .labeled_steps_after(run.key, scope, after, PAGE)
            .await?;
        let Some(last) = page.last() else { break };
        after = last.id;
        for row in &page {
            let (observation, label) = decode_row(row, dim, &spec.action_space)?;
            stats.add(&observation)?;
            if let Action::Discrete(label) = label {
                *counts.get_mut(label as usize).with_context(|| {
                    format!("step {} has label {label} out of range", row.id)
                })? += 1;
            }
            n += 1;
        }
    }
    let newest = run.newest_policy();
    let warm = !spec.algorithm.fits_on_own_iteration() && newest.meta.trained_after_iteration > 0;
    let (mean, scale) = stats.normalisation();
    let mut members: Vec<(Net, NetTrainer)> = Vec::with_capacity(k);
    for member in 0..k {
        let previous = match (warm, newest.policy.parts.get(member)) {
            (true, Some(Part::Mlp(m))) => Some(Net::Mlp(m.clone())),
            (true, Some(Part::Cnn(c))) => Some(Net::Cnn(c.clone())),
            _ => None,
        };
        let net = match previous {
            Some(net) => net,
            None => {
                let seed = spec.seed
                    ^ (u64::from(state.iteration) << 32)
                    ^ (member as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                match &spec.learner {
                    LearnerSpec::Cnn(_) => {
                        let architecture = config.cnn(dim).map_err(anyhow::Error::msg)?;
                        let extra = architecture.extra;
                        let mut cnn = Cnn::new(architecture, outputs, seed)?;
                        cnn.set_extra_normalisation(
                            mean[dim - extra..].to_vec(),
                            scale[dim - extra..].to_vec(),
                        )?;
                        Net::Cnn(Box::new(cnn))
                    }
                    _ => {
                        let mut mlp = Mlp::new(dim, &config.hidden, outputs, seed)?;
                        mlp.set_normalisation(mean.clone(), scale.clone())?;
                        Net::Mlp(mlp)
                    }
                }
            }
        };
        let trainer = net.trainer(config.adam());
        members.push((net, trainer));
    }
    let class_weights = (config.class_weighted
        && matches!(spec.action_space, ActionSpace::Discrete { .. }))
    .then(|| inverse_frequency_weights(&counts));
    if n > 0 {
        for epoch in 0..config.epochs {
            let mut after = 0;
            let mut page_index = 0u64;
            loop {
                let rows = service
                    .store
                    .labeled_steps_after(run.key, scope, after, PAGE)
                    .await?;
                let Some(last) = rows.last() else { break };
                after = last.id;
                let (spec, batch, class_weights) =
                    (spec.clone(), config.batch_size, class_weights.clone());
                let seed = spec.seed
                    ^ (u64::from(state.iteration) << 40)
                    ^ (u64::from(epoch) << 20)
                    ^ page_index;
                page_index += 1;
                members = tokio::task::spawn_blocking(
                    move || -> anyhow::Result<Vec<(Net, NetTrainer)>> {
                        let page = decode_page(&rows, &spec)?;
                        let mut rng = ChaCha8Rng::seed_from_u64(seed);
                        for (member, (net, trainer)) in members.iter_mut().enumerate() {
                            let copies: Vec<u32> = rows
                                .iter()
                                .map(|row| {
                                    bootstrap_weight(
                                        spec.seed,
                                        member,
                                        k,
                                        step_key(&row.observation),
                                    ) as u32
                                })
                                .collect();
                            train_page(
                                net,
                                trainer,
                                &page,
                                &copies,
                                batch,
                                class_weights.as_deref(),
                                &mut rng,
                            )?;
                        }
                        Ok(members)
                    },
                )
                .await??;
            }
        }
    }
    let parts = members
        .into_iter()
        .map(|(net, _)| match net {
            Net::Mlp(m) => Part::Mlp(m),
            Net::Cnn(c) => Part::Cnn(c),
        })
        .collect();
    Ok((parts, n))
}

/// One linear part on `rows`, each counted `weights[i]` times.
pub(crate) fn refit_linear(
    spec: &RunSpec,
    rows: &[LabeledRow],
    weights: &[f64],
    map: &FeatureMap,
    warm: Option<&DMatrix<f64>>,
) -> anyhow::Result<LinearPolicy> {
    let space = &spec.action_space;
    match &spec.learner {
        LearnerSpec::Ridge { lambda } => {
            let mut stats = RidgeStats::new(map.dim(), space.outputs());
            let mut phi = vec![0.0; map.dim()];
            for (row, &w) in rows.iter().zip(weights) {
                let (observation, label) = decode_row(row, map.input_dim(), space)?;
                map.apply_into(&observation, &mut phi);
                stats.add_weighted(&phi, &continuous_target(label, row.id)?, w);
            }
            Ok(LinearPolicy::new(
                map.clone(),
                stats.solve(*lambda)?,
                space.clone(),
            )?)
        }
        LearnerSpec::Logistic(config) => {
            if rows.is_empty() || weights.iter().all(|&w| w == 0.0) {
                // Nothing to fit on (an iteration whose episodes all ended before its block):
                // the part keeps the initial weights.
                return Ok(LinearPolicy::initial(map.clone(), space.clone()));
            }
            let warm = warm.filter(|w| w.shape() == (space.outputs(), map.dim()));
            let weights = if config.class_weighted {
                class_weighted(rows, weights, space)?
            } else {
                weights.to_vec()
            };
            fit_discrete(rows, &weights, map, space, config, warm)
        }
        LearnerSpec::Mlp(_) | LearnerSpec::Cnn(_) => {
            anyhow::bail!("neural learners are fit by fit_neural")
        }
    }
}

/// Sample weights times the inverse frequency of each sample's class.
fn class_weighted(
    rows: &[LabeledRow],
    weights: &[f64],
    space: &ActionSpace,
) -> anyhow::Result<Vec<f64>> {
    let labels = rows
        .iter()
        .map(|row| match decode_action(&row.expert_label, space) {
            Some(Action::Discrete(label)) => Ok(label as usize),
            _ => anyhow::bail!("step {} has no discrete label", row.id),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut counts = vec![0u64; space.outputs()];
    for &label in &labels {
        *counts
            .get_mut(label)
            .with_context(|| format!("label {label} is out of range"))? += 1;
    }
    let class = inverse_frequency_weights(&counts);
    Ok(labels
        .iter()
        .zip(weights)
        .map(|(&label, &w)| w * f64::from(class[label]))
        .collect())
}

/// Combines the fitted members with the previous version as the algorithm says.
fn assemble(
    spec: &RunSpec,
    previous: &PublishedPolicy,
    members: Vec<Part>,
) -> anyhow::Result<Policy> {
    let space = spec.action_space.clone();
    // The initial version (trained after no iteration) holds no learned part.
    let learned_before = previous.meta.trained_after_iteration > 0;
    let policy = match spec.algorithm {
        Algorithm::Smile => {
            // πᵢ = (1 − α)πᵢ₋₁ + α π̂ᵢ with π₀ = π*: the learned parts hold the share
            // Lᵢ = 1 − (1 − α)ⁱ; renormalised, old parts scale by (1 − α)Lᵢ₋₁/Lᵢ and the new
            // part gets α/Lᵢ. The expert's share is what β of the next iteration executes.
            let alpha = spec.options.smile_alpha;
            let (mut parts, old_weights, i) = if learned_before {
                let weights = match &previous.policy.structure {
                    Structure::Mixture { weights } => weights.clone(),
                    _ => vec![1.0; previous.policy.parts.len()],
                };
                (
                    previous.policy.parts.clone(),
                    weights,
                    previous.meta.trained_after_iteration + 1,
                )
            } else {
                (Vec::new(), Vec::new(), 1)
            };
            let share = |i: u32| 1.0 - (1.0 - alpha).powi(i as i32);
            let (before, now) = (share(i - 1), share(i));
            let mut weights: Vec<f64> = old_weights
                .iter()
                .map(|w| w * (1.0 - alpha) * before / now)
                .collect();
            weights.push(alpha / now);
            let total: f64 = weights.iter().sum();
            weights.iter_mut().for_each(|w| *w /= total);
            parts.extend(members);
            Policy::new(Structure::Mixture { weights }, parts, space, None)?
        }
        Algorithm::Forward => {
            let mut parts = if learned_before {
                previous.policy.parts.clone()
            } else {
                Vec::new()
            };
            parts.extend(members);
            Policy::new(
                Structure::PerTimestep {
                    steps_per_part: spec.options.forward_steps_per_part,
                },
                parts,
                space,
                None,
            )?
        }
        _ if members.len() == 1 => Policy::new(Structure::Single, members, space, None)?,
        _ => Policy::new(Structure::Ensemble, members, space, None)?,
    };
    Ok(policy)
}

/// DART: the noise of the next rollouts, fitted to the new learner's error on the
/// iteration's data: Σ = scale · mean (π̂(s) − π*(s))(π̂(s) − π*(s))ᵀ for continuous
/// actions; for discrete ones the probability of a random action is scale · the error rate.
fn fit_expert_noise(
    policy: &Policy,
    rows: &[LabeledRow],
    input_dim: usize,
    scale: f64,
) -> anyhow::Result<Option<ExpertNoise>> {
    if rows.is_empty() {
        return Ok(None);
    }
    let space = &policy.action_space;
    let context = ActContext::default();
    match space {
        ActionSpace::Continuous { low, .. } => {
            let k = low.len();
            let mut covariance = DMatrix::<f64>::zeros(k, k);
            for row in rows {
                let (observation, label) = decode_row(row, input_dim, space)?;
                let (Action::Continuous(a), Action::Continuous(y)) =
                    (policy.act(&observation, context), label)
                else {
                    anyhow::bail!("step {} has a discrete label in a continuous run", row.id);
                };
                let e = nalgebra::DVector::from_iterator(
                    k,
                    a.iter().zip(&y).map(|(&a, &y)| f64::from(a - y)),
                );
                covariance += &e * e.transpose();
            }
            covariance *= scale / rows.len() as f64;
            // A little jitter keeps the Cholesky factor of an error that vanished defined.
            for j in 0..k {
                covariance[(j, j)] += 1e-9;
            }
            let mut flat = Vec::with_capacity(k * k);
            for r in 0..k {
                for c in 0..k {
                    flat.push(covariance[(r, c)]);
                }
            }
            Ok(Some(ExpertNoise::Gaussian { covariance: flat }))
        }
        ActionSpace::Discrete { .. } => {
            let mut wrong = 0usize;
            for row in rows {
                let (observation, label) = decode_row(row, input_dim, space)?;
                wrong += usize::from(policy.act(&observation, context) != label);
            }
            let probability = (scale * wrong as f64 / rows.len() as f64).clamp(0.0, 1.0);
            Ok(Some(ExpertNoise::RandomAction { probability }))
        }
    }
}

/// Fits π̂ᵢ₊₁ on the data the algorithm reads and publishes it.
#[tracing::instrument(skip_all, fields(run = %run.id, iteration = state.iteration))]
async fn fit_iteration(
    service: &Service,
    run: &Arc<RunHandle>,
    feature_map: &FeatureMap,
    learner: &mut Learner,
    state: RunState,
) -> anyhow::Result<()> {
    run.set_status(RunStatus::Fitting);
    let started = Instant::now();
    let spec = &run.spec;
    let (policy, dataset_size, fit_state) = if spec.algorithm.uses_datasets() {
        let (policy, dataset_size) = fit_from_datasets(service, run, state).await?;
        (policy, dataset_size, None)
    } else {
        let Fitted {
            members,
            dataset_size,
            learner: fit_state,
        } = fit_members(service, run, feature_map, learner, state).await?;
        let previous = run.newest_policy();
        let mut policy = assemble(spec, &previous, members)?;
        if spec.algorithm == Algorithm::Dart {
            let rows = read_rows(service, run, Scope::Iteration(state.iteration)).await?;
            let (fitted, input_dim, scale) = (
                policy.clone(),
                spec.observation_dim as usize,
                spec.options.dart_noise_scale,
            );
            policy.expert_noise = tokio::task::spawn_blocking(move || {
                fit_expert_noise(&fitted, &rows, input_dim, scale)
            })
            .await??;
        }
        (policy, dataset_size, fit_state)
    };
    let fit_seconds = started.elapsed().as_secs_f64();
    let evaluation = match &spec.environment {
        Some(env_spec) if spec.evaluation_episodes > 0 => {
            let (env_spec, policy, seed, episodes) = (
                env_spec.clone(),
                policy.clone(),
                spec.seed,
                spec.evaluation_episodes,
            );
            Some(
                tokio::task::spawn_blocking(move || -> anyhow::Result<Evaluation> {
                    let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
                    Ok(evaluate(env.as_mut(), &policy, seed, episodes))
                })
                .await??,
            )
        }
        _ => None,
    };

    let version = state.policy_version + 1;
    let mut evaluated = Service::evaluated_versions(run);
    if let Some(e) = evaluation {
        evaluated.push((version, e));
    }
    // Without a simulator to validate on, the newest version (trained on the most data) is
    // reported as the best.
    let best = best_version(&evaluated).unwrap_or(version);
    let completed = state.iteration >= spec.iterations;
    // A completed run stays at its last iteration; only a running one moves on.
    let next_iteration = if completed {
        state.iteration
    } else {
        state.iteration + 1
    };
    let next = RunState {
        iteration: next_iteration,
        policy_version: version,
        beta: spec.beta(next_iteration),
        status: if completed {
            RunStatus::Completed
        } else {
            RunStatus::Collecting
        },
        best_version: best,
    };
    let meta = PolicyMeta {
        version,
        created_at_ms: now_ms(),
        trained_after_iteration: state.iteration,
        beta: state.beta,
        dataset_size,
        fit_seconds,
        evaluation,
    };
    let saved_state = match &fit_state {
        Some(Learner::Ridge {
            members,
            through_step,
            through_label,
        }) => Some(FitState {
            through_step: *through_step,
            through_label: *through_label,
            state: members_to_bytes(members),
        }),
        Some(Learner::Online {
            state,
            through_step,
        }) => Some(FitState {
            through_step: *through_step,
            through_label: 0,
            state: state.to_bytes(),
        }),
        _ => None,
    };
    service
        .store
        .publish_version(NewVersion {
            run_key: run.key,
            version,
            created_at_ms: meta.created_at_ms,
            trained_after_iteration: state.iteration,
            beta: state.beta,
            dataset_size,
            fit_seconds,
            policy: &policy,
            evaluation,
            fit_state: saved_state,
            next_iteration: next.iteration,
            status: next.status,
            best_version: best,
        })
        .await?;
    if let Some(state) = fit_state {
        *learner = state;
    }

    service.metrics.fit(&run.id, fit_seconds, dataset_size);
    service
        .metrics
        .run_progress(&run.id, next.iteration, version);
    if let Some(e) = evaluation {
        service
            .metrics
            .iteration_score(&run.id, "mean_return", e.mean_return);
        service
            .metrics
            .iteration_score(&run.id, "falls_per_lap", e.falls_per_lap);
        service.metrics.iteration_score(&run.id, "laps", e.laps);
    }
    tracing::info!(
        version,
        dataset_size,
        fit_seconds,
        falls_per_lap = evaluation.map(|e| e.falls_per_lap),
        mean_return = evaluation.map(|e| e.mean_return),
        best_version = best,
        "published policy version"
    );
    run.publish(PublishedPolicy { meta, policy }, next);
    Ok(())
}

/// A stored step's observation and expert label, read as the run's spaces say.
fn decode_row(
    row: &LabeledRow,
    input_dim: usize,
    space: &crate::domain::ActionSpace,
) -> anyhow::Result<(Vec<f32>, Action)> {
    let observation = decode_f32s(&row.observation)
        .filter(|o| o.len() == input_dim)
        .with_context(|| format!("step {} has a malformed observation", row.id))?;
    let label = decode_action(&row.expert_label, space)
        .with_context(|| format!("step {} has a malformed expert label", row.id))?;
    Ok((observation, label))
}

/// A continuous label as a regression target.
fn continuous_target(label: Action, id: i64) -> anyhow::Result<Vec<f64>> {
    match label {
        Action::Continuous(values) => Ok(values.iter().map(|&v| f64::from(v)).collect()),
        Action::Discrete(_) => anyhow::bail!("step {id} has a discrete label in a continuous run"),
    }
}

/// Folds new data into ridge statistics: ΦᵀΦ += w φφᵀ, ΦᵀY += w φyᵀ for each newly labeled
/// step (w its bootstrap weight); for a label that replaces one already folded in, the old
/// sample is taken out first.
fn fold_ridge(
    mut stats: RidgeStats,
    map: &FeatureMap,
    space: &ActionSpace,
    new: &NewLabels,
    weight: impl Fn(u64) -> f64,
) -> anyhow::Result<RidgeStats> {
    let mut phi = vec![0.0; map.dim()];
    for row in &new.steps {
        let (observation, label) = decode_row(row, map.input_dim(), space)?;
        map.apply_into(&observation, &mut phi);
        stats.add_weighted(
            &phi,
            &continuous_target(label, row.id)?,
            weight(step_key(&row.observation)),
        );
    }
    for late in &new.late {
        let row = LabeledRow {
            id: late.step_id,
            observation: late.observation.clone(),
            expert_label: late.label.clone(),
        };
        let (observation, label) = decode_row(&row, map.input_dim(), space)?;
        map.apply_into(&observation, &mut phi);
        let w = weight(step_key(&late.observation));
        if let Some(previous) = &late.previous_label {
            let previous = decode_action(previous, space)
                .with_context(|| format!("label {} replaces a malformed label", late.label_id))?;
            stats.add_weighted(&phi, &continuous_target(previous, late.step_id)?, -w);
        }
        stats.add_weighted(&phi, &continuous_target(label, late.step_id)?, w);
    }
    Ok(stats)
}

/// Multinomial logistic regression on the labeled steps, step i counted `weights[i]` times.
fn fit_discrete(
    rows: &[LabeledRow],
    weights: &[f64],
    map: &FeatureMap,
    space: &ActionSpace,
    config: &crate::learn::LogisticConfig,
    warm: Option<&DMatrix<f64>>,
) -> anyhow::Result<LinearPolicy> {
    let d = map.dim();
    let mut phis = DMatrix::zeros(rows.len(), d);
    let mut labels = Vec::with_capacity(rows.len());
    let mut phi = vec![0.0; d];
    for (i, row) in rows.iter().enumerate() {
        let (observation, label) = decode_row(row, map.input_dim(), space)?;
        let Action::Discrete(label) = label else {
            anyhow::bail!("step {} has a continuous label in a discrete run", row.id);
        };
        map.apply_into(&observation, &mut phi);
        for (j, v) in phi.iter().enumerate() {
            phis[(i, j)] = *v;
        }
        labels.push(label);
    }
    let weights = fit_logistic(&phis, &labels, space.outputs(), Some(weights), config, warm)?;
    Ok(LinearPolicy::new(map.clone(), weights, space.clone())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::codec::encode_action;

    #[test]
    fn bootstrap_weights_are_poisson_one_and_repeatable() {
        let n = 20_000;
        let weights: Vec<f64> = (0..n).map(|id| bootstrap_weight(7, 2, 5, id)).collect();
        let mean = weights.iter().sum::<f64>() / n as f64;
        let zeros = weights.iter().filter(|&&w| w == 0.0).count() as f64 / n as f64;
        assert!((mean - 1.0).abs() < 0.03, "mean {mean}");
        assert!((zeros - (-1.0f64).exp()).abs() < 0.02, "P(0) = {zeros}");
        assert_eq!(
            bootstrap_weight(7, 2, 5, 123),
            bootstrap_weight(7, 2, 5, 123)
        );
        assert_ne!(
            (0..50)
                .map(|id| bootstrap_weight(7, 0, 5, id))
                .collect::<Vec<_>>(),
            (0..50)
                .map(|id| bootstrap_weight(7, 1, 5, id))
                .collect::<Vec<_>>(),
            "members resample differently"
        );
        assert_eq!(
            bootstrap_weight(7, 0, 1, 99),
            1.0,
            "no ensemble, no resampling"
        );
    }

    #[test]
    fn class_weights_even_out_a_rare_action() {
        let space = ActionSpace::Discrete { n: 3 };
        let rows: Vec<LabeledRow> = [0u32, 0, 0, 1]
            .iter()
            .enumerate()
            .map(|(id, &label)| LabeledRow {
                id: id as i64,
                observation: Vec::new(),
                expert_label: encode_action(&Action::Discrete(label)),
            })
            .collect();
        let weights = class_weighted(&rows, &[1.0; 4], &space).expect("discrete labels");
        // N / (C · n_c) with N = 4, C = 2 present classes: 4/6 for class 0, 2 for class 1.
        assert!((weights[0] - 4.0 / 6.0).abs() < 1e-6);
        assert!((weights[3] - 2.0).abs() < 1e-6);
        let class_0: f64 = weights[..3].iter().sum();
        assert!(
            (class_0 - weights[3]).abs() < 1e-6,
            "each class weighs the same"
        );
    }

    #[test]
    fn ensemble_statistics_round_trip() {
        let mut members = vec![RidgeStats::new(3, 1); 2];
        members[0].add(&[1.0, 2.0, 1.0], &[0.5]);
        members[1].add_weighted(&[0.0, 1.0, 1.0], &[1.5], 2.0);
        let back = members_from_bytes(&members_to_bytes(&members)).expect("round trip");
        assert_eq!(back, members);
        let one = members_from_bytes(&members_to_bytes(&members[..1])).expect("one member");
        assert_eq!(one, members[..1].to_vec());
        assert!(members_from_bytes(&members_to_bytes(&members)[..20]).is_err());
    }
}
