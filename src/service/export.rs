//! A run's aggregated dataset D leaving as a LeRobotDataset (`crate::export::lerobot`), the
//! one path behind gRPC's `ExportDataset` (the files in pieces) and HTTP's `dataset.tar`.
//!
//! The run, the frame rate and D's episodes are checked before anything is sent, so a bad
//! request gets its error as an answer. Then a task reads D episode by episode, a page of
//! steps at a time, and each page is written on the compute pool (encoding images as PNG and
//! columns as parquet is CPU work); every file the writer completes is handed to the
//! transport and dropped. What is held is one page, the writer's open file and the episodes'
//! id spans (40 bytes an episode), whatever the size of D. The transport stops the task by
//! dropping the receiver (a client gone away).

use std::sync::Arc;

use tokio::sync::mpsc;

use super::aggregate::{Aggregate, EpisodeSpan};
use super::core::Core;
use super::faults::Work;
use super::run::RunHandle;
use super::runs::Runs;
use super::Service;
use crate::domain::{ApiError, FieldError};
use crate::export::lerobot::{Layout, LeRobotWriter, MAX_FPS};

pub use crate::export::lerobot::DatasetFile;

/// Steps read from the store, and written on the pool, at a time.
pub const PAGE_STEPS: u32 = 2048;

/// An export under way: its layout, then its files in order, `meta/info.json` last. An error
/// met on the way is the last item; a stream that ends without `meta/info.json` was cut.
pub struct DatasetExport {
    pub layout: Layout,
    pub episodes: u64,
    pub frames: u64,
    pub files: mpsc::Receiver<Result<DatasetFile, ApiError>>,
}

/// What an export needs of the core: the runs (to find one), D (to read it) and the
/// compute pool (to write it).
#[derive(Clone)]
pub struct DatasetExports {
    core: Arc<Core>,
    runs: Arc<Runs>,
    aggregate: Arc<Aggregate>,
}

impl DatasetExports {
    pub fn of(service: &Service) -> DatasetExports {
        DatasetExports {
            core: service.core.clone(),
            runs: service.runs.clone(),
            aggregate: service.aggregate.clone(),
        }
    }

    /// Starts exporting run `run_id`'s D at `fps` frames a second (`None`: the simulator's,
    /// or the default). An unknown run, an fps outside 1..=1000 and a run with no steps yet
    /// are refused here, before any file.
    pub async fn export(&self, run_id: &str, fps: Option<u32>) -> Result<DatasetExport, ApiError> {
        if let Some(fps) = fps {
            if fps == 0 || fps > MAX_FPS {
                return Err(FieldError::new(
                    "fps",
                    format!("is {fps}; give a frame rate from 1 to {MAX_FPS}"),
                )
                .into());
            }
        }
        let run = self.runs.find_run(run_id).await?;
        let spans = self.aggregate.episode_spans(&run).await?;
        if spans.is_empty() {
            return Err(ApiError::FailedPrecondition(format!(
                "run {run_id} has no steps yet: there is no dataset to export"
            )));
        }
        let layout = Layout::for_run(&run.spec, fps);
        let (tx, files) = mpsc::channel(1);
        let export = DatasetExport {
            layout: layout.clone(),
            episodes: spans.len() as u64,
            frames: spans.iter().map(|s| s.steps).sum(),
            files,
        };
        let (aggregate, core) = (self.aggregate.clone(), self.core.clone());
        tokio::spawn(async move {
            let written = write_dataset(&aggregate, &core, &run, layout, spans, &tx).await;
            if let Err(err) = written {
                tracing::warn!(run = %run.id, error = %err, "a dataset export failed");
                let _ = tx.send(Err(err)).await;
            }
        });
        Ok(export)
    }
}

/// What a job on the pool hands back: the writer, and the files it completed.
type Written = (LeRobotWriter, Vec<DatasetFile>);

async fn write_dataset(
    aggregate: &Aggregate,
    core: &Core,
    run: &Arc<RunHandle>,
    layout: Layout,
    spans: Vec<EpisodeSpan>,
    tx: &mpsc::Sender<Result<DatasetFile, ApiError>>,
) -> Result<(), ApiError> {
    let mut writer = LeRobotWriter::new(layout);
    for span in spans {
        let mut after = span.first_id - 1;
        let mut first = true;
        loop {
            let page = aggregate
                .episode_steps(run, &span, after, PAGE_STEPS)
                .await?;
            let last = page.last().is_none_or(|&(id, _)| id >= span.last_id);
            if let Some(&(id, _)) = page.last() {
                after = id;
            }
            let job = move || -> anyhow::Result<Written> {
                let mut files = Vec::new();
                if first {
                    files.extend(writer.begin_episode(span.steps)?);
                }
                for (_, step) in &page {
                    writer.push(step)?;
                }
                if last {
                    files.extend(writer.end_episode()?);
                }
                Ok((writer, files))
            };
            let (back, files) = core
                .compute(&run.id, Work::Export, job)
                .await
                .map_err(ApiError::Internal)?;
            writer = back;
            first = false;
            if !send(tx, files).await {
                return Ok(());
            }
            if last {
                break;
            }
        }
    }
    let files = core
        .compute(&run.id, Work::Export, move || writer.finish())
        .await
        .map_err(ApiError::Internal)?;
    send(tx, files).await;
    Ok(())
}

/// Hands `files` on; false once the receiver is gone.
async fn send(tx: &mpsc::Sender<Result<DatasetFile, ApiError>>, files: Vec<DatasetFile>) -> bool {
    for file in files {
        if tx.send(Ok(file)).await.is_err() {
            return false;
        }
    }
    true
}
