//! What the trainer does when an attempt at a fit fails. A panic anywhere in it — in the fit,
//! the evaluation, the reward or RL player on the compute pool, or in the trainer's own code —
//! is caught and becomes an error ([`Panicked`]) with the panic's message. The failure is
//! recorded on the run (`GetRun`, the metrics API and the dashboard show it, and
//! `apprentice_fit_failures_total` counts it), and the fit is tried again after a backoff of
//! 1 s, doubled after each failure in a row up to a minute.
//!
//! Errors are waited out however long they last (a locked database, an expert dataset not
//! uploaded yet); panics are bugs that retrying rarely cures, so after the server's
//! `max_fit_panics` of them in a row the run is failed with the reason and its trainer stops.

use std::future::Future;
use std::ops::ControlFlow;
use std::panic::AssertUnwindSafe;
use std::time::Duration;

use futures_util::FutureExt;

use super::Components;
use crate::clock::now_ms;
use crate::domain::failure::clip_message;
use crate::domain::{Failure, FailureCause};
use crate::service::compute::panic_message;
use crate::service::faults::Work;
use crate::service::{Panicked, RunHandle};

/// The backoff after the first failure in a row, doubled after each further one.
const RETRY_START: Duration = Duration::from_secs(1);
/// The longest backoff.
const RETRY_MAX: Duration = Duration::from_secs(60);

/// `future`'s result, with a panic in it returned as a [`Panicked`] error of `work`.
pub(super) async fn caught<T>(
    work: Work,
    future: impl Future<Output = anyhow::Result<T>>,
) -> anyhow::Result<T> {
    // Whatever state the panic interrupted is not trusted again: a failed fit publishes
    // nothing, and after a panic the trainer restores its learner from the store.
    match AssertUnwindSafe(future).catch_unwind().await {
        Ok(result) => result,
        Err(payload) => Err(Panicked {
            work,
            message: panic_message(payload.as_ref()),
        }
        .into()),
    }
}

/// True when `err` is (or was caused by) a panic.
pub(super) fn is_panic(err: &anyhow::Error) -> bool {
    err.chain().any(|cause| cause.is::<Panicked>())
}

/// The wait before the next attempt, after `in_a_row` failures in a row (at least one):
/// 1 s · 2^(in_a_row − 1), at most [`RETRY_MAX`].
fn backoff(in_a_row: u32) -> Duration {
    let doublings = in_a_row.saturating_sub(1).min(16);
    (RETRY_START * 2u32.pow(doublings)).min(RETRY_MAX)
}

/// Records `err`, a failed attempt at `iteration`'s fit, and waits out the backoff before the
/// next one. Breaks when the trainer is to stop: the run is failed (the panics in a row reached
/// the server's limit), or the server is shutting down.
pub(super) async fn after_failure(
    service: &Components,
    run: &RunHandle,
    iteration: u32,
    err: &anyhow::Error,
) -> ControlFlow<()> {
    let cause = if is_panic(err) {
        FailureCause::Panic
    } else {
        FailureCause::Error
    };
    let message = clip_message(&format!("{err:#}"));
    let before = run.failures();
    let panics = before.panics_in_a_row + u32::from(cause == FailureCause::Panic);
    let gives_up = panics >= service.core.max_fit_panics;
    let retry = backoff(before.in_a_row.saturating_add(1));
    let at_ms = now_ms();
    let failures = run.record_failure(Failure {
        iteration,
        cause,
        message: message.clone(),
        at_ms,
        retry_at_ms: (!gives_up).then(|| at_ms + retry.as_millis() as i64),
    });
    service.core.metrics.fit_failed(&run.id, cause);
    tracing::error!(
        run = %run.id,
        iteration,
        cause = cause.as_str(),
        error = %message,
        in_a_row = failures.in_a_row,
        panics_in_a_row = failures.panics_in_a_row,
        retry_in = ?(!gives_up).then_some(retry),
        "fit failed"
    );
    if gives_up {
        let reason = format!(
            "{panics} panics in a row (the limit is {}); the last, in iteration {iteration}: {message}",
            service.core.max_fit_panics
        );
        match service.runs.fail_run(run, &reason).await {
            Ok(()) => return ControlFlow::Break(()),
            // The run stays unfinished; the next attempt fails it if it panics again.
            Err(store) => {
                tracing::error!(run = %run.id, error = format!("{store:#}"), "could not mark the run failed")
            }
        }
    }
    tokio::select! {
        _ = tokio::time::sleep(retry) => ControlFlow::Continue(()),
        _ = service.core.shutdown.cancelled() => ControlFlow::Break(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_backoff_doubles_from_a_second_up_to_a_minute() {
        let waits: Vec<u64> = (1..=8).map(|n| backoff(n).as_secs()).collect();
        assert_eq!(waits, [1, 2, 4, 8, 16, 32, 60, 60]);
        assert_eq!(backoff(u32::MAX), RETRY_MAX);
    }

    #[tokio::test]
    async fn a_panic_in_a_future_is_returned_as_an_error_with_its_message() {
        let result: anyhow::Result<()> = caught(Work::Fit, async {
            let weights: Vec<f64> = Vec::new();
            let _ = weights[3];
            Ok(())
        })
        .await;
        let err = result.expect_err("the panic is caught");
        assert!(is_panic(&err));
        let text = err.to_string();
        assert!(
            text.starts_with("the fit panicked: index out of bounds"),
            "{text}"
        );
        assert!(!is_panic(&anyhow::anyhow!("database is locked")));
    }
}
