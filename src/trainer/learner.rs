//! The learner's state between fits: the incremental ridge statistics, the online learner,
//! or nothing (the fit reads its data back each time). Restored from the state saved with the
//! newest version when the trainer starts, so a restart refits nothing it had folded in.

use anyhow::Context;

use super::pages::PAGE;
use super::Components;
use crate::domain::{Action, LearnerSpec, RunSpec};
use crate::learn::linear::continuous_target;
use crate::learn::model::Part;
use crate::learn::online::OnlineLogistic;
use crate::learn::ridge::{ensemble_from_bytes, ensemble_to_bytes};
use crate::learn::{FeatureMap, RidgeStats};
use crate::service::faults::Work;
use crate::service::policies::FitState;
use crate::service::{OnlineSample, RunHandle};

/// The learner's state between fits.
pub(super) enum Learner {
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
pub(super) enum OnlineState {
    Ridge(RidgeStats),
    Logistic(OnlineLogistic),
}

impl Learner {
    /// What is saved with a version, so that a restart resumes from it.
    pub(super) fn saved(&self) -> Option<FitState> {
        match self {
            Learner::Ridge {
                members,
                through_step,
                through_label,
            } => Some(FitState {
                through_step: *through_step,
                through_label: *through_label,
                state: ensemble_to_bytes(members),
            }),
            Learner::Online {
                state,
                through_step,
            } => Some(FitState {
                through_step: *through_step,
                through_label: 0,
                state: match state {
                    OnlineState::Ridge(stats) => stats.to_bytes(),
                    OnlineState::Logistic(ogd) => ogd.to_bytes(),
                },
            }),
            Learner::Refit => None,
        }
    }
}

/// The feature map every linear part of the run uses: the initial policy's.
pub(super) fn run_feature_map(run: &RunHandle) -> anyhow::Result<FeatureMap> {
    match run.newest_policy().policy.parts.first() {
        Some(Part::Linear(p)) => Ok(p.feature_map.clone()),
        // Networks read the observation itself.
        Some(Part::Mlp(_) | Part::Cnn(_) | Part::Beta(_)) => Ok(FeatureMap::new(
            &crate::domain::FeatureMapSpec::Identity,
            run.spec.observation_dim as usize,
        )?),
        None => anyhow::bail!("the run's policy has no parts"),
    }
}

/// Reads the learner state saved with the newest version, or starts a fresh one; an online
/// learner then folds in what was committed after its state was saved.
pub(super) async fn restore_learner(
    service: &Components,
    run: &RunHandle,
    feature_map: &FeatureMap,
) -> anyhow::Result<Learner> {
    let saved = service.policies.fit_state(run).await?;
    let (spec, map) = (run.spec.clone(), feature_map.clone());
    // Saved ridge statistics are d² numbers per member: decoded on the compute pool.
    let mut learner = service
        .core
        .compute(&run.id, Work::Trainer, move || {
            saved_learner(&spec, &map, saved)
        })
        .await?;
    if run.spec.online {
        replay_committed(service, run, feature_map, &mut learner).await?;
    }
    Ok(learner)
}

/// The learner that `saved` (the state saved with the newest version, if any) describes.
fn saved_learner(
    spec: &RunSpec,
    feature_map: &FeatureMap,
    saved: Option<FitState>,
) -> anyhow::Result<Learner> {
    if spec.online {
        return restore_online(spec, feature_map, saved);
    }
    let incremental_ridge = matches!(spec.learner, LearnerSpec::Ridge { .. })
        && !spec.algorithm.fits_on_own_iteration()
        && !spec.algorithm.uses_datasets();
    if !incremental_ridge {
        return Ok(Learner::Refit);
    }
    let k = spec.ensemble_size() as usize;
    let outputs = spec.action_space.outputs();
    Ok(match saved {
        Some(saved) => {
            let members =
                ensemble_from_bytes(&saved.state).context("reading the saved ridge statistics")?;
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

/// The online learner as saved, or a fresh one.
fn restore_online(
    spec: &RunSpec,
    feature_map: &FeatureMap,
    saved: Option<FitState>,
) -> anyhow::Result<Learner> {
    let outputs = spec.action_space.outputs();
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
    Ok(Learner::Online {
        state,
        through_step,
    })
}

/// Folds in, once, the steps acknowledged after the saved state but before a restart, page
/// by page on the compute pool; in steady state nothing is read back. Should a page fail,
/// the learner is left as [`Learner::Refit`] and the trainer starts again from the store.
async fn replay_committed(
    service: &Components,
    run: &RunHandle,
    feature_map: &FeatureMap,
    learner: &mut Learner,
) -> anyhow::Result<()> {
    let mut after = match learner {
        Learner::Online { through_step, .. } => *through_step,
        _ => return Ok(()),
    };
    // Under an episode quota, the steps of episodes still under way wait: the commit may
    // set them aside yet, and the learner cannot take a step back out.
    let until = if run.spec.labeled_quota().episodes > 0 {
        service.aggregate.settled_before(run).await?
    } else {
        i64::MAX
    };
    loop {
        let page = service
            .aggregate
            .labeled_steps_between(run, after, until, PAGE)
            .await?;
        let Some(last) = page.last() else { break };
        after = last.id;
        let mut moved = std::mem::replace(learner, Learner::Refit);
        let (map, space) = (feature_map.clone(), run.spec.action_space.clone());
        *learner = service
            .core
            .compute(&run.id, Work::Trainer, move || {
                let samples = page
                    .iter()
                    .map(|row| {
                        let sample = row.decode(map.input_dim(), &space)?;
                        Ok(OnlineSample {
                            step_id: sample.id,
                            observation: sample.observation,
                            label: sample.label,
                        })
                    })
                    .collect::<anyhow::Result<Vec<_>>>()?;
                fold_online(&mut moved, &map, &samples)?;
                Ok(moved)
            })
            .await?;
    }
    Ok(())
}

/// Folds samples the online learner has not seen into it.
pub(super) fn fold_online(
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
            (OnlineState::Ridge(stats), Action::Continuous(_)) => {
                stats.add(&phi, &continuous_target(&sample.label, sample.step_id)?);
            }
            (OnlineState::Logistic(ogd), Action::Discrete(label)) => ogd.update(&phi, *label)?,
            _ => anyhow::bail!("step {} has a label of the wrong kind", sample.step_id),
        }
        *through_step = sample.step_id;
    }
    Ok(())
}

/// Takes the online inbox and folds it into the learner, off the async threads. Should the
/// fold panic, the learner is left as [`Learner::Refit`], which no online run fits with: the
/// trainer is started again, from the state saved in the store.
pub(super) async fn drain_inbox(
    service: &Components,
    run: &RunHandle,
    feature_map: &FeatureMap,
    learner: &mut Learner,
) -> anyhow::Result<()> {
    if !matches!(learner, Learner::Online { .. }) {
        return Ok(());
    }
    if service.runs.shared_database() {
        // Steps come through every replica, and only this one's reach the inbox: the
        // learner reads what was committed after its state from the store instead.
        run.take_online_inbox();
        return replay_committed(service, run, feature_map, learner).await;
    }
    let samples = run.take_online_inbox();
    if samples.is_empty() {
        return Ok(());
    }
    let mut moved = std::mem::replace(learner, Learner::Refit);
    let map = feature_map.clone();
    let (back, result) = service
        .core
        .compute(&run.id, Work::Fit, move || {
            let result = fold_online(&mut moved, &map, &samples);
            Ok((moved, result))
        })
        .await?;
    *learner = back;
    result
}
