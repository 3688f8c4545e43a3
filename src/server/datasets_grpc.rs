//! The gRPC `Datasets` service: a run's D as the files of a LeRobotDataset, streamed in
//! pieces (`apprentice export dataset` writes them into a folder).

use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use super::grpc::{authorize, BoxStream};
use crate::proto as pb;
use crate::service::auth::Permission;
use crate::service::export::DatasetExports;
use crate::service::{Core, Service};

/// The largest piece of a file in one message, well under the message limit.
pub const PIECE_BYTES: usize = 1 << 20;

#[derive(Clone)]
pub struct DatasetsApi {
    core: Arc<Core>,
    exports: DatasetExports,
}

impl DatasetsApi {
    pub fn of(service: &Service) -> Self {
        DatasetsApi {
            core: service.core.clone(),
            exports: DatasetExports::of(service),
        }
    }
}

#[tonic::async_trait]
impl pb::datasets_server::Datasets for DatasetsApi {
    type ExportDatasetStream = BoxStream<pb::DatasetFilePiece>;

    async fn export_dataset(
        &self,
        request: Request<pb::ExportDatasetRequest>,
    ) -> Result<Response<Self::ExportDatasetStream>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        let request = request.into_inner();
        let fps = (request.fps != 0).then_some(request.fps);
        let mut export = self.exports.export(&request.run_id, fps).await?;
        let (tx, rx) = mpsc::channel(4);
        let (episodes, frames) = (export.episodes, export.frames);
        super::panics::spawn_stream(tx.clone(), async move {
            let mut first = true;
            while let Some(file) = export.files.recv().await {
                let file = match file {
                    Ok(file) => file,
                    Err(err) => {
                        let _ = tx.send(Err(err.into())).await;
                        return;
                    }
                };
                // An empty file is one empty piece.
                let pieces: Vec<&[u8]> = if file.bytes.is_empty() {
                    vec![&[]]
                } else {
                    file.bytes.chunks(PIECE_BYTES).collect()
                };
                let count = pieces.len();
                for (i, piece) in pieces.into_iter().enumerate() {
                    let message = pb::DatasetFilePiece {
                        path: file.path.clone(),
                        data: piece.to_vec(),
                        last: i + 1 == count,
                        episodes: if first { episodes } else { 0 },
                        frames: if first { frames } else { 0 },
                    };
                    first = false;
                    if tx.send(Ok(message)).await.is_err() {
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}
