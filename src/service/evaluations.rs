//! Evaluations that workers report: β = 0 episodes of a version in the worker's own simulator,
//! checked, stored, summarised into the version's evaluation, and ranked into the run's best
//! version, the "return the best π̂ᵢ on validation" of runs the server cannot evaluate.
//!
//! Resends: an episode is named by (version, seed). A report of a seed the version already
//! has is a duplicate and is not stored again, whichever session sends it, so a worker that
//! reconnects (or several workers that share the default seeds) may send a report twice. The
//! first `evaluation_episodes` distinct episodes of a version count; after them only the
//! seeds a race may ask for (the run's first `validation.max_episodes` evaluation seeds) are
//! stored, up to `max_episodes` per version, and the rest is surplus. A report is checked
//! whole before anything is written, and written in one transaction.
//!
//! Every stored report reruns the race for the best version (`algo::race`) over every
//! version's stored episodes: the best version is its outcome, and the episodes it asks for
//! next are the run's evaluation requests, which workers read in their acks.
//!
//! The component owns the `evaluation_episodes` table; a version's evaluation and the run's
//! best version are written with them.

use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;

use super::core::Core;
use super::ingest::Session;
use crate::algo::evaluate::evaluation_seed;
use crate::algo::race::{race, seeds_to_run, Contestant, Race, RaceRules};
use crate::clock::now_ms;
use crate::domain::evaluation::{summarize_reported, validate_report};
use crate::domain::{
    ApiError, Evaluation, EvaluationEpisode, EvaluationRequest, FieldError, RunSpec,
};
use crate::store::{NewEvaluationReport, Store, StoredEvaluation};

/// What a report did, and where the version and the run stand after it.
#[derive(Debug, Clone, PartialEq)]
pub struct EvaluationReceipt {
    pub stored: u32,
    pub duplicates: u32,
    pub surplus: u32,
    pub evaluation: Option<Evaluation>,
    /// The run's evaluation_episodes.
    pub wanted: u32,
    pub best_version: u32,
    /// The episodes the race for the best version asks for next.
    pub requests: Vec<EvaluationRequest>,
}

/// Evaluations workers report, and the best version they rank.
pub struct Evaluations {
    core: Arc<Core>,
    store: Store,
}

impl Evaluations {
    pub(super) fn new(core: Arc<Core>, store: Store) -> Self {
        Evaluations { core, store }
    }

    /// Stores evaluation episodes of `version` reported on `session`, updates the version's
    /// evaluation and the run's best version; refuses the whole report when any of it is bad.
    #[tracing::instrument(skip(self, session, episodes), fields(run = %session.run.id, session = %session.id, episodes = episodes.len()))]
    pub async fn report_evaluation(
        &self,
        session: &Session,
        version: u32,
        episodes: Vec<EvaluationEpisode>,
    ) -> Result<EvaluationReceipt, ApiError> {
        let run = &session.run;
        let spec = &run.spec;
        if spec.server_evaluates() {
            return Err(ApiError::FailedPrecondition(format!(
                "run {} is evaluated by the server on its built-in environment {:?}; workers report evaluations only for runs whose validation.source is workers",
                run.id,
                spec.environment.as_ref().map_or("", |e| e.name.as_str())
            )));
        }
        let wanted = spec.evaluation_episodes();
        if wanted == 0 {
            return Err(ApiError::FailedPrecondition(format!(
                "run {}'s spec asks for no evaluation episodes; create it with evaluation_episodes set to score its versions",
                run.id
            )));
        }
        let newest = run.state().policy_version;
        if version < 2 || version > newest {
            let why = if version == 1 {
                "is the initial policy, fitted on nothing".to_string()
            } else {
                format!("is no version of run {} (it has 1 to {newest})", run.id)
            };
            return Err(FieldError::new(
                "policy_version",
                format!("{version} {why}; report versions 2 to {newest}"),
            )
            .into());
        }
        validate_report(&episodes, &spec.validation)?;

        let _ranking = run.evaluation_lock.lock().await;
        // Read under the lock: a fit may have published a version since.
        let newest = run.state().policy_version;
        let validation = spec.validation.clone();
        let summarize = |stored: &[EvaluationEpisode]| summarize_reported(stored, &validation);
        let rules = RaceRules::of_spec(spec);
        let mut standing: Option<Race> = None;
        let mut held = BTreeMap::new();
        let rank = |all: &BTreeMap<u32, Vec<EvaluationEpisode>>| {
            let contestants: Vec<Contestant> = all
                .iter()
                .map(|(v, episodes)| Contestant::reported(*v, episodes, &spec.validation, None))
                .collect();
            let outcome = race(&contestants, &spec.validation, rules);
            let best = outcome.best.unwrap_or(newest);
            held = contestants.into_iter().map(|c| (c.version, c)).collect();
            standing = Some(outcome);
            best
        };
        let race_seeds = race_seeds(spec);
        let StoredEvaluation {
            stored,
            duplicates,
            surplus,
            evaluation,
            best_version,
        } = self
            .store
            .record_evaluation(
                NewEvaluationReport {
                    run_key: run.key,
                    version,
                    session_key: session.key,
                    episodes: &episodes,
                    wanted,
                    race_seeds: &race_seeds,
                    max_episodes: rules.max_episodes,
                    reported_at_ms: now_ms(),
                },
                summarize,
                rank,
            )
            .await?;
        if let Some(standing) = &standing {
            run.request_evaluations(requests(spec, standing, &held));
        }
        if stored > 0 {
            if let Some(evaluation) = &evaluation {
                run.record_evaluation(version, evaluation.clone(), best_version);
                let evaluated = run.evaluated_versions();
                if evaluated.last().map(|(v, _)| *v) == Some(version) {
                    self.core.metrics.evaluation_scores(&run.id, evaluation);
                }
                let best = evaluated.iter().find(|(v, _)| *v == best_version);
                self.core.metrics.validation_scores(
                    &run.id,
                    evaluated.last().map(|(_, e)| e),
                    best.map(|(_, e)| e),
                );
            }
        }
        let requests = run.evaluation_requests();
        tracing::info!(
            version,
            stored,
            duplicates,
            surplus,
            best_version,
            "evaluation reported"
        );
        Ok(EvaluationReceipt {
            stored,
            duplicates,
            surplus,
            evaluation,
            wanted,
            best_version,
            requests,
        })
    }
}

/// The seeds a race may ask a version for: the run's first `max_episodes` evaluation seeds.
fn race_seeds(spec: &RunSpec) -> HashSet<u64> {
    let most = RaceRules::of_spec(spec).max_episodes;
    (0..most).map(|k| evaluation_seed(spec.seed, k)).collect()
}

/// The episodes `standing` asks for, as seeds per version (`held`: what each has).
fn requests(
    spec: &RunSpec,
    standing: &Race,
    held: &BTreeMap<u32, Contestant>,
) -> Vec<EvaluationRequest> {
    standing
        .more
        .iter()
        .filter_map(|&(version, target)| {
            let has = held.get(&version)?;
            let seeds = seeds_to_run(spec.seed, &has.scores, has.episodes, target);
            (!seeds.is_empty()).then_some(EvaluationRequest { version, seeds })
        })
        .collect()
}
