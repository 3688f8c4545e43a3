//! The background trainer of one run: "Train classifier π̂ᵢ₊₁ on D" whenever iteration i's
//! quota of labeled steps is committed.
//!
//! One task per unfinished run. It sleeps until the ingest path wakes it, checks the quota, and
//! then fits on the aggregated dataset of all iterations (numeric work on the compute pool),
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
//!
//! The trainer schedules and publishes; the algorithms' own code lives below it (`algo` for
//! SMILe's mixture, Forward's parts and DART's noise, `learn` for the fits, the bootstrap
//! and the ridge statistics, `irl` for the reward and RL players):
//!
//! | file | what lives there |
//! | --- | --- |
//! | `mod.rs` | the task of one run: wait for data, fit when the quota is in, retry a failed fit |
//! | `components.rs` | [`Components`]: the parts of the core a run's trainer works with |
//! | [`failure`] | a failed or panicking fit: recorded on the run, retried with backoff, the run failed after K panics in a row |
//! | [`learner`] | the learner's state between fits, restored after a restart |
//! | [`fit`] | one fit: read D, fit the members, assemble, score, publish |
//! | [`race`] | the race for the best version: versions within noise of each other evaluated on more of the same seeds |
//! | [`neural`] | the MLP and CNN fits, streaming D in pages |
//! | [`standardize`] | the linear learners' input standardisation: fitted on D when a part starts fresh, kept after |
//! | [`irl`] | MM, FILTER, GUITAR and the BC baselines, from the uploaded datasets |
//! | [`players`] | what the inverse-RL reward and RL players read of the datasets and rollouts, in one paged pass: exact sums, bounded samples |
//! | [`pages`] | reading a fit's rows page by page (the page's size too): D's labeled steps, the uploaded datasets, an iteration's rollouts |

mod components;
mod failure;
mod fit;
mod irl;
mod learner;
mod linear;
mod neural;
mod pages;
mod players;
mod race;
mod standardize;

use std::sync::Arc;
use std::time::Duration;

use crate::domain::RunStatus;
use crate::service::faults::Work;
use crate::service::RunHandle;
use failure::{after_failure, caught, is_panic};
use learner::{drain_inbox, restore_learner, run_feature_map};

pub use components::Components;

/// The trainer of `run`, until the run completes, fails or is cancelled, or the service
/// shuts down, on the replica that holds the run's trainer lease (`service::leases`; on
/// SQLite, the only server). A trainer that fails outside a fit (its saved state unreadable
/// for a moment) or panics anywhere is started again from the store after a backoff, so a run
/// is never left waiting for a fit that will not come. A cancelled run's trainer stops at
/// once, a fit under way dropped (the store refuses its version anyway).
pub async fn supervise(service: Arc<Components>, run: Arc<RunHandle>) {
    service
        .runs
        .while_training(&run, || {
            let (service, run) = (service.clone(), run.clone());
            async move {
                tokio::select! {
                    () = supervise_here(service, run.clone()) => {}
                    () = run.until_finished() => {}
                }
            }
        })
        .await
}

async fn supervise_here(service: Arc<Components>, run: Arc<RunHandle>) {
    loop {
        let Err(err) = caught(Work::Trainer, train(service.clone(), run.clone())).await else {
            return;
        };
        if after_failure(&service, &run, run.state().iteration, &err)
            .await
            .is_break()
        {
            return;
        }
    }
}

/// Sleeps until the ingest path wakes it (or the fit deadline passes), and fits whenever the
/// current iteration is ready.
async fn train(service: Arc<Components>, run: Arc<RunHandle>) -> anyhow::Result<()> {
    let feature_map = run_feature_map(&run)?;
    let mut learner = restore_learner(&service, &run, &feature_map).await?;
    loop {
        let state = run.state();
        if state.status.is_finished() || service.core.shutdown.is_cancelled() {
            return Ok(());
        }
        drain_inbox(&service, &run, &feature_map, &mut learner).await?;
        if run.ready_to_fit(service.core.clock.now_ms()) {
            drain_inbox(&service, &run, &feature_map, &mut learner).await?;
            let fitted = fit::fit_iteration(&service, &run, &feature_map, &mut learner, state);
            if let Err(err) = caught(Work::Fit, fitted).await {
                // Nothing of a failed fit was published; the iteration is fit again, so
                // workers waiting for the next version are not left waiting forever.
                run.set_status(RunStatus::Collecting);
                if is_panic(&err) {
                    // The panic may have left the learner half-updated: the supervisor
                    // records it and starts the trainer again from the store.
                    return Err(err);
                }
                if after_failure(&service, &run, state.iteration, &err)
                    .await
                    .is_break()
                {
                    return Ok(());
                }
            }
            continue;
        }
        // Sleep until new data arrives, or until the fit deadline if the run has one.
        let until_deadline = run
            .fit_deadline_ms()
            .map(|deadline| {
                Duration::from_millis((deadline - service.core.clock.now_ms()).max(0) as u64 + 1)
            })
            .unwrap_or(Duration::from_secs(3600));
        tokio::select! {
            _ = run.wake.notified() => {}
            _ = tokio::time::sleep(until_deadline) => {}
            _ = service.core.shutdown.cancelled() => return Ok(()),
        }
    }
}
