//! Reading a fit's data: the labeled steps of a scope, page by page in id order, so that no
//! fit holds more of D than it chooses to.

use std::sync::Arc;

use super::PAGE;
use crate::learn::linear::Sample;
use crate::service::faults::Work;
use crate::service::{RunHandle, Service};
use crate::store::{LabeledRow, Scope};

/// Every labeled step of `scope`, read page by page and decoded.
pub(super) async fn read_samples(
    service: &Service,
    run: &RunHandle,
    scope: Scope,
) -> anyhow::Result<Vec<Sample>> {
    let (dim, space) = (run.spec.observation_dim as usize, &run.spec.action_space);
    let mut samples = Vec::new();
    let mut through = 0;
    loop {
        let page = service
            .store
            .labeled_steps_after(run.key, scope, through, PAGE)
            .await?;
        let Some(last) = page.last() else { break };
        through = last.id;
        for row in &page {
            samples.push(row.decode(dim, space)?);
        }
    }
    Ok(samples)
}

/// Feeds the labeled rows of `scope` to `fold`, one page of [`PAGE`] rows at a time in
/// id order, off the async threads, reading the next page while the current one is folded.
/// The state moves into each blocking task and back.
pub(super) async fn fold_pages<S, F>(
    service: &Service,
    run: &RunHandle,
    scope: Scope,
    mut state: S,
    fold: F,
) -> anyhow::Result<S>
where
    S: Send + 'static,
    F: Fn(&mut S, &[LabeledRow]) -> anyhow::Result<()> + Send + Sync + 'static,
{
    let (store, run_key) = (&service.store, run.key);
    let fold = Arc::new(fold);
    let mut rows = store.labeled_steps_after(run_key, scope, 0, PAGE).await?;
    while let Some(last) = rows.last() {
        let after = last.id;
        let task_fold = Arc::clone(&fold);
        let task = service.compute(&run.id, Work::Fit, move || {
            task_fold(&mut state, &rows)?;
            Ok(state)
        });
        let (folded, next) =
            tokio::join!(task, store.labeled_steps_after(run_key, scope, after, PAGE));
        state = folded?;
        rows = next?;
    }
    Ok(state)
}
