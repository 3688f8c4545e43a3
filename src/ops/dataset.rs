//! `apprentice export dataset` and `apprentice import dataset`: a run's D out as a
//! LeRobotDataset folder, and a LeRobotDataset's frames in as an expert or offline dataset.
//!
//! Both talk to a running server, as the other client commands do: the server reads D and
//! writes the files (`Datasets.ExportDataset`, the same export as the HTTP `dataset.tar`),
//! and an import is an ordinary `Rewards.UploadDataset`, checked and stored by the server in
//! one transaction. So there is one writer of the format and one path into the datasets,
//! and the command works against a server on another machine, with its tokens and TLS.
//!
//! An export is written into a hidden folder beside `--out` (`.NAME.partial-…`) and renamed
//! to `--out` only once the server has sent every file, `meta/info.json` last: an export cut
//! short leaves no folder that looks complete. An import reads the folder a batch at a time
//! and streams it; a row that does not fit the run stops it and cancels the upload (the
//! stream is never ended, the call is dropped), so the server stores nothing.

use std::io::Write;
use std::path::{Component, Path, PathBuf};

use anyhow::{bail, Context};
use tokio::sync::mpsc;

use crate::domain::dataset::validate_name;
use crate::domain::{RunSpec, Transition};
use crate::export::lerobot::reader::{DatasetReadError, LeRobotReader};
use crate::proto as pb;
use crate::server::convert::action_to_proto;
use crate::worker::{tls_channel, ClientTls};

/// The server, the token and the TLS files of a command.
#[derive(Debug, Clone, clap::Args)]
pub struct ServerArgs {
    /// The server's gRPC URL.
    #[arg(
        long,
        env = "APPRENTICE_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    pub server: String,
    #[command(flatten)]
    pub tls: ClientTls,
}

/// `apprentice export dataset`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportDatasetArgs {
    /// The run's id (`run-…`).
    #[arg(long)]
    pub run: String,
    /// The folder to write: it must not exist, or be empty.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames a second (meta/info.json's fps, the timestamps' step); by default the built-in
    /// simulator's (track 10, cartpole 50), else 10.
    #[arg(long)]
    pub fps: Option<u32>,
    #[command(flatten)]
    pub server: ServerArgs,
}

/// The kind of an imported dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ImportKind {
    /// Demonstrations of the expert (BC, FILTER's and GUITAR's ρ_E, the discriminator).
    Expert,
    /// Data of another policy (the offline part of GUITAR's ρ_mix, BC(π_E + π_B)).
    Offline,
}

/// `apprentice import dataset`.
#[derive(Debug, Clone, clap::Args)]
pub struct ImportDatasetArgs {
    /// The run's id (`run-…`).
    #[arg(long)]
    pub run: String,
    #[arg(long, value_enum)]
    pub kind: ImportKind,
    /// The dataset's name in the run; by default the folder's name.
    #[arg(long)]
    pub name: Option<String>,
    /// The LeRobotDataset folder (the one holding data/ and meta/).
    pub dir: PathBuf,
    #[command(flatten)]
    pub server: ServerArgs,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Exported {
    pub files: usize,
    pub bytes: u64,
    pub episodes: u64,
    pub frames: u64,
}

/// A path the server sent, as a path under the export's folder: relative, with no `..`.
fn relative(path: &str) -> anyhow::Result<PathBuf> {
    let candidate = Path::new(path);
    let plain = !path.is_empty()
        && candidate
            .components()
            .all(|c| matches!(c, Component::Normal(_)));
    if !plain {
        bail!("the server sent a file path {path:?} outside the dataset's folder");
    }
    Ok(candidate.to_path_buf())
}

/// Refuses an `out` that exists and is not an empty folder.
fn check_out(out: &Path) -> anyhow::Result<()> {
    match std::fs::read_dir(out) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                bail!(
                    "--out: {} exists and is not empty; give a new folder (it is made) or an empty one",
                    out.display()
                );
            }
            Ok(())
        }
        Err(err) if err.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(_) if out.exists() => bail!("--out: {} exists and is not a folder", out.display()),
        Err(err) => Err(err).with_context(|| format!("--out: reading {}", out.display())),
    }
}

/// Exports run `args.run`'s D into `args.out` (see the module's doc).
pub async fn export_dataset(
    args: &ExportDatasetArgs,
    token: Option<&str>,
) -> anyhow::Result<Exported> {
    check_out(&args.out)?;
    let parent = match args.out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = args
        .out
        .file_name()
        .with_context(|| format!("--out: {} names no folder", args.out.display()))?
        .to_string_lossy()
        .to_string();
    std::fs::create_dir_all(&parent)
        .with_context(|| format!("--out: making {}", parent.display()))?;
    let channel = tls_channel(&args.server.server, token, &args.server.tls)?;
    let mut client = pb::datasets_client::DatasetsClient::new(channel)
        .max_decoding_message_size(crate::server::MAX_MESSAGE_BYTES);
    let mut pieces = client
        .export_dataset(pb::ExportDatasetRequest {
            run_id: args.run.clone(),
            fps: args.fps.unwrap_or(0),
        })
        .await
        .map_err(|status| anyhow::anyhow!("exporting {}: {}", args.run, status.message()))?
        .into_inner();
    let partial = parent.join(format!(
        ".{name}.partial-{}",
        &uuid::Uuid::new_v4().simple().to_string()[..8]
    ));
    let written = receive(&mut pieces, &partial).await;
    let written = match written {
        Ok(written) => written,
        Err(err) => {
            let _ = std::fs::remove_dir_all(&partial);
            return Err(err.context(format!("exporting {}", args.run)));
        }
    };
    // An empty --out folder is replaced by the export.
    if args.out.is_dir() {
        std::fs::remove_dir(&args.out)
            .with_context(|| format!("--out: replacing the empty {}", args.out.display()))?;
    }
    std::fs::rename(&partial, &args.out)
        .with_context(|| format!("renaming {} to {}", partial.display(), args.out.display()))?;
    Ok(written)
}

/// Writes the stream's files under `folder`; errors unless it ended with `meta/info.json`.
async fn receive(
    pieces: &mut tonic::Streaming<pb::DatasetFilePiece>,
    folder: &Path,
) -> anyhow::Result<Exported> {
    std::fs::create_dir_all(folder).with_context(|| format!("making {}", folder.display()))?;
    let mut written = Exported {
        files: 0,
        bytes: 0,
        episodes: 0,
        frames: 0,
    };
    let mut open: Option<(String, std::fs::File)> = None;
    let mut last_file = String::new();
    while let Some(piece) = pieces
        .message()
        .await
        .map_err(|status| anyhow::anyhow!("{}", status.message()))?
    {
        if written.files == 0 && open.is_none() {
            written.episodes = piece.episodes;
            written.frames = piece.frames;
        }
        let file = match &mut open {
            Some((path, file)) if *path == piece.path => file,
            _ => {
                let path = folder.join(relative(&piece.path)?);
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir)
                        .with_context(|| format!("making {}", dir.display()))?;
                }
                let file = std::fs::File::create(&path)
                    .with_context(|| format!("writing {}", path.display()))?;
                &mut open.insert((piece.path.clone(), file)).1
            }
        };
        file.write_all(&piece.data)
            .with_context(|| format!("writing {}", piece.path))?;
        written.bytes += piece.data.len() as u64;
        if piece.last {
            if let Some((path, file)) = open.take() {
                file.sync_all().with_context(|| format!("writing {path}"))?;
                last_file = path;
            }
            written.files += 1;
        }
    }
    if open.is_some() || last_file != "meta/info.json" {
        bail!("the server's stream ended before the dataset was complete");
    }
    Ok(written)
}

/// What the reader hands the upload: a chunk, or that the folder was read to its end.
enum Feed {
    Chunk(pb::DatasetChunk),
    Done,
}

/// The upload's chunks. The stream ends (and the server stores the dataset) only after
/// [`Feed::Done`]: when the reader stops without it (a row that does not fit, a file that
/// does not read), the stream stays open until the call is dropped, which cancels it, so the
/// server stores nothing of the folder.
fn upload_stream(
    rx: mpsc::Receiver<Feed>,
) -> impl futures_util::Stream<Item = pb::DatasetChunk> + Send + 'static {
    futures_util::stream::unfold(rx, |mut rx| async move {
        match rx.recv().await {
            Some(Feed::Chunk(chunk)) => Some((chunk, rx)),
            Some(Feed::Done) => None,
            None => std::future::pending().await,
        }
    })
}

/// What an import stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Imported {
    pub name: String,
    pub transitions: u64,
    pub episodes: u64,
    /// Rows apprentice's `labeled` column marked false, left out.
    pub unlabeled_rows: u64,
}

/// Transitions a chunk of the upload carries at most (and about 1 MiB).
fn chunk_transitions(spec: &RunSpec) -> usize {
    let bytes = 16 + 4 * spec.observation_dim as usize + 16;
    ((1 << 20) / bytes).clamp(1, 4096)
}

fn transition_to_proto(t: Transition) -> pb::Transition {
    pb::Transition {
        episode: t.episode,
        t: t.t,
        action: Some(action_to_proto(&t.action)),
        observation: t.observation,
        simulator_state: t.simulator_state,
    }
}

/// The dataset name a folder gives: its name, with what a name may not hold made `_`.
fn name_of(dir: &Path) -> String {
    let name: String = dir
        .canonicalize()
        .ok()
        .and_then(|d| d.file_name().map(|n| n.to_string_lossy().to_string()))
        .unwrap_or_else(|| "lerobot".into())
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .take(100)
        .collect();
    if name.is_empty() {
        "lerobot".into()
    } else {
        name
    }
}

/// Imports the LeRobotDataset in `args.dir` into run `args.run` (see the module's doc).
pub async fn import_dataset(
    args: &ImportDatasetArgs,
    token: Option<&str>,
) -> anyhow::Result<Imported> {
    let name = args.name.clone().unwrap_or_else(|| name_of(&args.dir));
    validate_name(&name).map_err(|e| anyhow::anyhow!("--name: {}", e.message))?;
    let channel = tls_channel(&args.server.server, token, &args.server.tls)?;
    let run = pb::runs_client::RunsClient::new(channel.clone())
        .get_run(pb::GetRunRequest {
            run_id: args.run.clone(),
        })
        .await
        .map_err(|status| anyhow::anyhow!("finding run {}: {}", args.run, status.message()))?
        .into_inner();
    let spec: RunSpec = run
        .spec
        .context("the server sent a run without its spec")?
        .try_into()
        .map_err(|e: crate::domain::FieldError| anyhow::anyhow!("the run's spec: {e}"))?;
    // Opened here, so that a folder that is not a dataset is refused before anything is sent.
    let mut reader = LeRobotReader::open(&args.dir, &spec)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.dir.display()))?;
    let kind = match args.kind {
        ImportKind::Expert => pb::DatasetKind::Expert,
        ImportKind::Offline => pb::DatasetKind::Offline,
    };
    let (tx, rx) = mpsc::channel::<Feed>(4);
    let per_chunk = chunk_transitions(&spec);
    let (run_id, chunk_name) = (args.run.clone(), name.clone());
    let reading = tokio::task::spawn_blocking(move || -> Result<u64, DatasetReadError> {
        let mut first = true;
        while let Some(batch) = reader.next_batch()? {
            let mut batch = batch.into_iter().peekable();
            while batch.peek().is_some() {
                let transitions: Vec<_> = batch
                    .by_ref()
                    .take(per_chunk)
                    .map(transition_to_proto)
                    .collect();
                let chunk = pb::DatasetChunk {
                    run_id: run_id.clone(),
                    name: if first {
                        chunk_name.clone()
                    } else {
                        String::new()
                    },
                    kind: kind as i32,
                    transitions,
                };
                first = false;
                if tx.blocking_send(Feed::Chunk(chunk)).is_err() {
                    // The call is over (the server refused it): its answer says why.
                    return Ok(reader.unlabeled_rows);
                }
            }
        }
        let _ = tx.blocking_send(Feed::Done);
        Ok(reader.unlabeled_rows)
    });
    let mut rewards = pb::rewards_client::RewardsClient::new(channel)
        .max_encoding_message_size(crate::server::MAX_MESSAGE_BYTES);
    // Boxed, so that dropping it drops the call itself, which resets the stream.
    let mut upload = Box::pin(rewards.upload_dataset(upload_stream(rx)));
    let mut reading = reading;
    let read = tokio::select! {
        read = &mut reading => read,
        answer = &mut upload => match answer {
            // The server answered before the folder was read: a refusal.
            Err(status) => bail!("importing into {}: {}", args.run, status.message()),
            Ok(_) => bail!("importing into {}: the server answered before the upload ended", args.run),
        },
    };
    let unlabeled_rows = match read {
        Ok(Ok(unlabeled)) => unlabeled,
        Ok(Err(err)) => bail!("{}: {err}; nothing was imported", args.dir.display()),
        Err(join) => bail!(
            "reading {}: {join}; nothing was imported",
            args.dir.display()
        ),
    };
    let info = upload
        .await
        .map_err(|status| anyhow::anyhow!("importing into {}: {}", args.run, status.message()))?
        .into_inner();
    Ok(Imported {
        name: info.name,
        transitions: info.transitions,
        episodes: info.episodes,
        unlabeled_rows,
    })
}
