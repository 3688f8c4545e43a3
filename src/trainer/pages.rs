//! Reading a fit's data page by page, so that no fit holds more of it than it chooses to:
//! the labeled steps of a scope of D in id order, the transitions of uploaded datasets in
//! upload order, or the steps an iteration's policy collected.

use std::sync::Arc;

use super::Components;
use crate::domain::{ActionSpace, Transition};
use crate::learn::linear::Sample;
use crate::service::aggregate::{LabeledRow, Scope, StateRow};
use crate::service::faults::Work;
use crate::service::rewards::{DatasetPages, DatasetSelection};
use crate::service::RunHandle;

/// Steps read from SQLite per page while folding new data into a fit.
pub(super) const PAGE: u32 = 8192;

/// Where a fit's rows come from.
#[derive(Debug, Clone)]
pub(super) enum Rows {
    /// The labeled steps of a scope of D.
    Labeled(Scope),
    /// The transitions of uploaded datasets, each labeled with its action.
    Datasets(DatasetSelection),
    /// Every step collected under an iteration's policy, labeled or not.
    Visits(u32),
}

impl From<Scope> for Rows {
    fn from(scope: Scope) -> Self {
        Rows::Labeled(scope)
    }
}

/// One page of [`Rows`].
pub(super) enum Page {
    Labeled(Vec<LabeledRow>),
    Transitions(Vec<(i64, Transition)>),
    Visits(Vec<StateRow>),
}

impl Page {
    /// The page as a learner's samples, read as the run's observation dimension and action
    /// space say; an error for visits, which carry no labels.
    pub(super) fn into_samples(
        self,
        input_dim: usize,
        space: &ActionSpace,
    ) -> anyhow::Result<Vec<Sample>> {
        match self {
            Page::Labeled(rows) => rows
                .iter()
                .map(|row| row.decode(input_dim, space))
                .collect(),
            Page::Transitions(rows) => rows
                .into_iter()
                .map(|(id, t)| {
                    anyhow::ensure!(
                        t.observation.len() == input_dim,
                        "dataset row {id} has {} observation values, not {input_dim}",
                        t.observation.len()
                    );
                    Ok(Sample {
                        id,
                        observation: t.observation,
                        label: t.action,
                    })
                })
                .collect(),
            Page::Visits(_) => anyhow::bail!("the learner's visits carry no labels to fit on"),
        }
    }
}

/// Where a read of [`Rows`] has got to.
enum Cursor {
    Labeled { scope: Scope, after: i64 },
    Datasets(DatasetPages),
    Visits { iteration: u32, after: i64 },
}

impl Cursor {
    fn new(rows: &Rows, space: &ActionSpace) -> Self {
        match rows {
            Rows::Labeled(scope) => Cursor::Labeled {
                scope: *scope,
                after: 0,
            },
            Rows::Datasets(selection) => Cursor::Datasets(selection.pages(space, PAGE)),
            Rows::Visits(iteration) => Cursor::Visits {
                iteration: *iteration,
                after: 0,
            },
        }
    }

    /// The next page of at most [`PAGE`] rows; `None` after the last.
    async fn next(
        &mut self,
        service: &Components,
        run: &RunHandle,
    ) -> anyhow::Result<Option<Page>> {
        Ok(match self {
            Cursor::Labeled { scope, after } => {
                let page = service
                    .aggregate
                    .labeled_steps_after(run, *scope, *after, PAGE)
                    .await?;
                page.last().map(|last| last.id).map(|last| {
                    *after = last;
                    Page::Labeled(page)
                })
            }
            Cursor::Datasets(pages) => service
                .rewards
                .dataset_page(pages)
                .await?
                .map(Page::Transitions),
            Cursor::Visits { iteration, after } => {
                let page = service
                    .aggregate
                    .visits_after(run, *iteration, *after, PAGE)
                    .await?;
                page.last().map(|last| last.id).map(|last| {
                    *after = last;
                    Page::Visits(page)
                })
            }
        })
    }
}

/// Every row of `rows`, read page by page and decoded: for data that a fit has chosen to
/// hold whole.
pub(super) async fn read_samples(
    service: &Components,
    run: &RunHandle,
    rows: impl Into<Rows>,
) -> anyhow::Result<Vec<Sample>> {
    let (dim, space) = (run.spec.observation_dim as usize, &run.spec.action_space);
    let mut cursor = Cursor::new(&rows.into(), space);
    let mut samples = Vec::new();
    while let Some(page) = cursor.next(service, run).await? {
        samples.extend(page.into_samples(dim, space)?);
    }
    Ok(samples)
}

/// Feeds `rows` to `fold`, one page of [`PAGE`] rows at a time in order, off the async
/// threads, reading the next page while the current one is folded. The state moves into each
/// blocking task and back.
pub(super) async fn fold_pages<S, F>(
    service: &Components,
    run: &RunHandle,
    rows: &Rows,
    mut state: S,
    fold: F,
) -> anyhow::Result<S>
where
    S: Send + 'static,
    F: Fn(&mut S, Page) -> anyhow::Result<()> + Send + Sync + 'static,
{
    let fold = Arc::new(fold);
    let mut cursor = Cursor::new(rows, &run.spec.action_space);
    let mut page = cursor.next(service, run).await?;
    while let Some(rows) = page {
        let task_fold = Arc::clone(&fold);
        let task = service.core.compute(&run.id, Work::Fit, move || {
            task_fold(&mut state, rows)?;
            Ok(state)
        });
        let (folded, next) = tokio::join!(task, cursor.next(service, run));
        state = folded?;
        page = next?;
    }
    Ok(state)
}

/// [`fold_pages`] over the rows decoded as samples (on the compute pool).
pub(super) async fn fold_samples<S, F>(
    service: &Components,
    run: &RunHandle,
    rows: &Rows,
    state: S,
    fold: F,
) -> anyhow::Result<S>
where
    S: Send + 'static,
    F: Fn(&mut S, &[Sample]) -> anyhow::Result<()> + Send + Sync + 'static,
{
    let (dim, space) = (
        run.spec.observation_dim as usize,
        run.spec.action_space.clone(),
    );
    fold_pages(service, run, rows, state, move |state, page| {
        fold(state, &page.into_samples(dim, &space)?)
    })
    .await
}
