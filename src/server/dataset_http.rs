//! The HTTP download of a run's D as a LeRobotDataset, merged into the API of [`super::http`]:
//!
//! | method | path | what |
//! | --- | --- | --- |
//! | GET | `/v1/runs/{id}/dataset.tar?fps=N` | the dataset's folder as one tar stream, `{id}/meta/info.json` last |
//!
//! The tar is streamed as the export writes its files (each file's header needs its size, so
//! a file is sent once it is complete, and the export holds one at a time). An unknown run,
//! a bad `fps` and a run with no steps are answered with their error before the first byte;
//! an export that fails later cuts the stream short, before `meta/info.json` and the tar's
//! end, so what was received neither unpacks cleanly nor loads as a dataset.

use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use serde::Deserialize;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use super::http_state::{query_error, Api};
use crate::domain::ApiError;
use crate::service::auth::Permission;
use crate::service::export::{DatasetExports, DatasetFile};
use crate::service::Service;

/// A tar block.
const BLOCK: usize = 512;

pub fn routes(service: &Service) -> Router<Api> {
    let exports = DatasetExports::of(service);
    Router::new().route(
        "/v1/runs/{id}/dataset.tar",
        get(move |state, headers, path, query| {
            download(exports.clone(), state, headers, path, query)
        }),
    )
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DatasetQuery {
    fps: Option<u32>,
}

async fn download(
    exports: DatasetExports,
    State(api): State<Api>,
    headers: HeaderMap,
    Path(id): Path<String>,
    query: Result<Query<DatasetQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let token = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    api.core.tokens.role(token, Permission::Read)?;
    let Query(query) = query.map_err(|e| query_error(e, "fps"))?;
    let mut export = exports.export(&id, query.fps).await?;
    let (tx, rx) = mpsc::channel::<Result<Bytes, std::io::Error>>(2);
    let folder = id.clone();
    tokio::spawn(async move {
        while let Some(file) = export.files.recv().await {
            let sent = match file {
                Ok(file) => match tar_entry(&folder, &file) {
                    Ok(entry) => tx.send(Ok(entry)).await.is_ok(),
                    Err(err) => {
                        let _ = tx.send(Err(err)).await;
                        return;
                    }
                },
                Err(err) => {
                    let _ = tx.send(Err(std::io::Error::other(err.to_string()))).await;
                    return;
                }
            };
            if !sent {
                return;
            }
        }
        // The end of the archive: two empty blocks.
        let _ = tx.send(Ok(Bytes::from(vec![0u8; 2 * BLOCK]))).await;
    });
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-tar".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{id}.tar\""),
            ),
        ],
        Body::from_stream(ReceiverStream::new(rx)),
    )
        .into_response())
}

/// `file` as a tar entry under `folder/`: its ustar header, its bytes, the padding to a block.
fn tar_entry(folder: &str, file: &DatasetFile) -> std::io::Result<Bytes> {
    let mut header = tar::Header::new_ustar();
    header.set_path(format!("{folder}/{}", file.path))?;
    header.set_size(file.bytes.len() as u64);
    header.set_mode(0o644);
    header.set_entry_type(tar::EntryType::Regular);
    header.set_mtime(crate::clock::now_ms().max(0) as u64 / 1000);
    header.set_cksum();
    let padding = (BLOCK - file.bytes.len() % BLOCK) % BLOCK;
    let mut entry = Vec::with_capacity(BLOCK + file.bytes.len() + padding);
    entry.extend_from_slice(header.as_bytes());
    entry.extend_from_slice(&file.bytes);
    entry.resize(entry.len() + padding, 0);
    Ok(Bytes::from(entry))
}
