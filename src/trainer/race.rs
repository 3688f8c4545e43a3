//! The race for the best version on the server's own evaluations: after a new version is
//! scored on `evaluation_episodes`, the versions its score cannot be told apart from are
//! evaluated on more of the same seeds (`algo::race`) until one leads alone or the budget is
//! spent, and the versions evaluated again are published with the new one.

use std::collections::BTreeMap;

use super::Components;
use crate::algo::evaluate::evaluate;
use crate::algo::race::race_evaluated;
use crate::domain::Evaluation;
use crate::learn::model::Policy;
use crate::service::faults::Work;
use crate::service::RunHandle;

/// Runs the race with `version` (`policy`, scored `evaluation`) in it; `evaluation` takes the
/// new version's episodes. Returns the earlier versions evaluated again, with their new
/// evaluations.
pub(super) async fn race_versions(
    service: &Components,
    run: &RunHandle,
    version: u32,
    policy: &Policy,
    evaluation: &mut Evaluation,
) -> anyhow::Result<Vec<(u32, Evaluation)>> {
    let spec = &run.spec;
    let Some(env_spec) = spec.environment.clone() else {
        return Ok(Vec::new());
    };
    let mut evaluated = run.evaluated_versions();
    evaluated.push((version, evaluation.clone()));
    let mut reevaluated = BTreeMap::new();
    loop {
        let standing = race_evaluated(spec, &evaluated);
        if standing.settled() {
            break;
        }
        for (racing, episodes) in standing.more {
            let racer = if racing == version {
                policy.clone()
            } else {
                service.policies.policy(run, racing).await?.policy.clone()
            };
            let (env_spec, seed, validation) =
                (env_spec.clone(), spec.seed, spec.validation.clone());
            // The first episodes repeat exactly (the same seeds), so the evaluation is the
            // one it had, continued.
            let more = service
                .core
                .compute(&run.id, Work::Evaluation, move || {
                    let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
                    Ok(evaluate(env.as_mut(), &racer, seed, episodes, &validation))
                })
                .await?;
            if let Some(entry) = evaluated.iter_mut().find(|(v, _)| *v == racing) {
                entry.1 = more.clone();
            }
            if racing == version {
                *evaluation = more;
            } else {
                reevaluated.insert(racing, more);
            }
        }
    }
    tracing::info!(
        run = %run.id,
        version,
        reevaluated = reevaluated.len(),
        "race for the best version settled"
    );
    Ok(reevaluated.into_iter().collect())
}
