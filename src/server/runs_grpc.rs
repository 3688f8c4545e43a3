//! The gRPC `Runs` service: create, get and list runs; cancel, archive and delete them.

use std::sync::Arc;

use tonic::{Request, Response, Status};

use super::convert::run_to_proto;
use super::grpc::{authorize, invalid};
use crate::domain::{ApiError, FieldError, RunSpec};
use crate::proto as pb;
use crate::service::auth::Permission;
use crate::service::{Core, Runs, Service};

/// `Runs` over the runs component.
#[derive(Clone)]
pub struct RunsApi {
    core: Arc<Core>,
    runs: Arc<Runs>,
}

impl RunsApi {
    pub fn of(service: &Service) -> Self {
        RunsApi {
            core: service.core.clone(),
            runs: service.runs.clone(),
        }
    }
}

#[tonic::async_trait]
impl pb::runs_server::Runs for RunsApi {
    async fn create_run(
        &self,
        request: Request<pb::CreateRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        authorize(&self.core.tokens, &request, Permission::Administer)?;
        let request = request.into_inner();
        let spec = request
            .spec
            .ok_or_else(|| invalid(FieldError::new("spec", "is required")))?;
        let spec = RunSpec::try_from(spec).map_err(|e| invalid(e.within("spec")))?;
        let created = if request.if_absent {
            self.runs
                .create_run_if_absent(spec)
                .await
                .map(|(run, _)| run)
        } else {
            self.runs.create_run(spec).await
        };
        // Field paths name the spec inside the request, as the message nests it.
        let run = created.map_err(|err| match err {
            ApiError::InvalidArgument(field) => ApiError::InvalidArgument(field.within("spec")),
            other => other,
        })?;
        Ok(Response::new(run_to_proto(&run)))
    }

    async fn get_run(
        &self,
        request: Request<pb::GetRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        self.runs.ensure_current()?;
        let run = self.runs.find_run(&request.into_inner().run_id).await?;
        Ok(Response::new(run_to_proto(&run.snapshot())))
    }

    async fn list_runs(
        &self,
        request: Request<pb::ListRunsRequest>,
    ) -> Result<Response<pb::ListRunsResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        self.runs.ensure_current()?;
        let include_archived = request.into_inner().include_archived;
        let runs = self
            .runs
            .listed(include_archived)
            .iter()
            .map(|r| run_to_proto(&r.snapshot()))
            .collect();
        Ok(Response::new(pb::ListRunsResponse { runs }))
    }

    async fn cancel_run(
        &self,
        request: Request<pb::CancelRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        authorize(&self.core.tokens, &request, Permission::Administer)?;
        let run = self.runs.cancel_run(&request.into_inner().run_id).await?;
        Ok(Response::new(run_to_proto(&run)))
    }

    async fn delete_run(
        &self,
        request: Request<pb::DeleteRunRequest>,
    ) -> Result<Response<pb::DeleteRunResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Administer)?;
        let request = request.into_inner();
        let steps = self.runs.delete_run(&request.run_id, request.force).await?;
        Ok(Response::new(pb::DeleteRunResponse {
            run_id: request.run_id,
            steps,
        }))
    }

    async fn archive_run(
        &self,
        request: Request<pb::ArchiveRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        authorize(&self.core.tokens, &request, Permission::Administer)?;
        let request = request.into_inner();
        let run = self
            .runs
            .archive_run(&request.run_id, request.archived)
            .await?;
        Ok(Response::new(run_to_proto(&run)))
    }
}
