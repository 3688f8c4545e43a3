//! The input standardisation of the linear learners, z = (x − μ) ⊙ c before the feature map
//! (`learn::features`): which μ and c a fit uses.
//!
//! They are fitted on the fit's data, streamed page by page into a running mean and variance
//! (Welford), whenever a linear part starts fresh: the run's first fit on data, and every new
//! part of SMILe and Forward Training (each fit on its own iteration's data). A later refit of
//! the same policy (DAgger, BC, HG-DAgger, the query-efficient variant, DART) keeps the
//! standardisation of the newest version, as the MLP keeps its input normalisation across
//! warm starts: the incremental ridge statistics, the streamed logistic fit and the warm starts
//! all stay on the features they were computed on. The standardisation travels in every
//! version's feature map, so the server's `Act`, its evaluation rollouts, the workers and the
//! clients all apply the same numbers.

use std::sync::Arc;

use super::learner::Learner;
use super::pages::{fold_samples, Rows};
use super::Components;
use crate::learn::features::Standardization;
use crate::learn::mlp::InputStats;
use crate::learn::model::Part;
use crate::learn::FeatureMap;
use crate::service::aggregate::Scope;
use crate::service::RunHandle;

/// The feature map this fit learns on: the run's map with the standardisation it keeps or
/// fits now (none where the run does not standardise).
pub(super) async fn learning_map(
    service: &Components,
    run: &Arc<RunHandle>,
    run_map: &FeatureMap,
    learner: &Learner,
    scope: Scope,
) -> anyhow::Result<FeatureMap> {
    let spec = &run.spec;
    if !spec.standardizes() || spec.learner.is_neural() {
        return Ok(run_map.with_standardization(None)?);
    }
    let kept = match run.newest_policy().policy.parts.first() {
        Some(Part::Linear(p)) => p.feature_map.standardization().cloned(),
        _ => None,
    };
    let fresh = match learner {
        // Statistics already folded in were folded on the kept standardisation (or on none).
        Learner::Ridge { members, .. } => members.iter().all(|m| m.count() == 0),
        // Validation refuses standardisation in online mode.
        Learner::Online { .. } => false,
        Learner::Refit => spec.algorithm.fits_on_own_iteration() || kept.is_none(),
    };
    if !fresh {
        return Ok(run_map.with_standardization(kept)?);
    }
    let fitted = fit_standardization(service, run, scope).await?;
    Ok(run_map.with_standardization(fitted)?)
}

/// μ and c of the observations of `scope`, one streaming pass (`None` when it has none).
async fn fit_standardization(
    service: &Components,
    run: &Arc<RunHandle>,
    scope: Scope,
) -> anyhow::Result<Option<Standardization>> {
    let dim = run.spec.observation_dim as usize;
    let stats = fold_samples(
        service,
        run,
        &Rows::Labeled(scope),
        InputStats::new(dim),
        move |stats, samples| {
            for sample in samples {
                stats.add(&sample.observation)?;
            }
            Ok(())
        },
    )
    .await?;
    Ok(Standardization::fit(&stats))
}
