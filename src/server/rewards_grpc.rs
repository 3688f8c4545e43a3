//! The gRPC `Rewards` service: datasets, the learned reward and reset states.

use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::convert::action_from_proto;
use super::grpc::{authorize, failed_status, invalid, BoxStream};
use crate::domain::{DatasetInfo, DatasetKind, FieldError, Transition};
use crate::irl::resets::ResetDistribution;
use crate::irl::Discriminator;
use crate::proto as pb;
use crate::service::auth::Permission;
use crate::service::rewards::ResetRequest;
use crate::service::{Core, Rewards, Runs, Service};

fn kind_to_proto(kind: DatasetKind) -> pb::DatasetKind {
    match kind {
        DatasetKind::Expert => pb::DatasetKind::Expert,
        DatasetKind::Offline => pb::DatasetKind::Offline,
    }
}

fn info_to_proto(info: &DatasetInfo) -> pb::DatasetInfo {
    pb::DatasetInfo {
        name: info.name.clone(),
        kind: kind_to_proto(info.kind) as i32,
        transitions: info.transitions,
        episodes: info.episodes,
        created_at_ms: info.created_at_ms,
    }
}

pub fn discriminator_to_proto(run_id: &str, d: &Discriminator) -> pb::Discriminator {
    let report = d.report.unwrap_or(crate::irl::reward::StepReport {
        expert_value: 0.0,
        learner_value: 0.0,
        ipm_gap: 0.0,
        loss: 0.0,
        learning_rate: d.reward.learning_rate,
    });
    pb::Discriminator {
        run_id: run_id.to_string(),
        version: d.version,
        iteration: d.iteration,
        update: match d.reward.update {
            crate::domain::RewardUpdate::MirrorDescent => pb::RewardUpdate::MirrorDescent,
            crate::domain::RewardUpdate::GradientDescent => pb::RewardUpdate::GradientDescent,
        } as i32,
        bound: d.reward.bound,
        weights: if d.mlp.is_some() {
            Vec::new()
        } else {
            d.reward.weights.clone()
        },
        expert_value: report.expert_value,
        learner_value: report.learner_value,
        ipm_gap: report.ipm_gap,
        loss: report.loss,
        learning_rate: report.learning_rate,
        created_at_ms: d.created_at_ms,
        mlp: d.mlp.as_ref().map(|net| pb::MlpSummary {
            hidden: net.config.hidden as u32,
            parameters: net.parameters() as u64,
            gradient_penalty: d.penalty.unwrap_or(0.0),
            penalty_weight: f64::from(net.config.penalty_weight),
            target_gradient_norm: f64::from(net.config.target_gradient_norm),
        }),
    }
}

/// `Rewards` over the runs (to find one) and the rewards component.
#[derive(Clone)]
pub struct RewardsApi {
    core: Arc<Core>,
    runs: Arc<Runs>,
    rewards: Arc<Rewards>,
}

impl RewardsApi {
    pub fn of(service: &Service) -> Self {
        RewardsApi {
            core: service.core.clone(),
            runs: service.runs.clone(),
            rewards: service.rewards.clone(),
        }
    }
}

#[tonic::async_trait]
impl pb::rewards_server::Rewards for RewardsApi {
    async fn upload_dataset(
        &self,
        request: Request<Streaming<pb::DatasetChunk>>,
    ) -> Result<Response<pb::DatasetInfo>, Status> {
        authorize(&self.core.tokens, &request, Permission::Administer)?;
        let mut chunks = request.into_inner();
        let mut header: Option<(String, String, DatasetKind)> = None;
        let mut transitions = Vec::new();
        let mut run = None;
        // A chunk that could not be read (over the size limit, or not a DatasetChunk) ends the
        // upload with its status; nothing is stored.
        while let Some(chunk) = chunks.message().await.map_err(pb::codec::over_limit)? {
            if header.is_none() {
                let kind =
                    match pb::DatasetKind::try_from(chunk.kind) {
                        Ok(pb::DatasetKind::Expert) => DatasetKind::Expert,
                        Ok(pb::DatasetKind::Offline) => DatasetKind::Offline,
                        _ => return Err(invalid(FieldError::new(
                            "kind",
                            "set DATASET_KIND_EXPERT or DATASET_KIND_OFFLINE in the first chunk",
                        ))),
                    };
                run = Some(self.runs.find_run(&chunk.run_id).await?);
                header = Some((chunk.run_id.clone(), chunk.name.clone(), kind));
            }
            let handle = run.as_ref().ok_or_else(|| Status::internal("no run"))?;
            if chunk.run_id != handle.id {
                return Err(invalid(FieldError::new(
                    "run_id",
                    "every chunk of an upload names the same run",
                )));
            }
            let space = &handle.spec.action_space;
            for t in chunk.transitions {
                let at = transitions.len();
                let action = t.action.as_ref().ok_or_else(|| {
                    invalid(FieldError::new(
                        format!("transitions[{at}].action"),
                        "is required",
                    ))
                })?;
                let action = action_from_proto(action, space)
                    .map_err(|e| invalid(e.within(&format!("transitions[{at}].action"))))?;
                let transition = Transition {
                    episode: t.episode,
                    t: t.t,
                    observation: t.observation,
                    action,
                    simulator_state: t.simulator_state,
                };
                // Checked as it arrives, so a bad stream is refused before it is held whole.
                transition
                    .validate(&handle.spec)
                    .map_err(|e| invalid(e.within(&format!("transitions[{at}]"))))?;
                transitions.push(transition);
                if transitions.len() > crate::domain::dataset::MAX_DATASET_TRANSITIONS {
                    return Err(invalid(FieldError::new(
                        "transitions",
                        "the dataset is over the limit of 1000000 transitions",
                    )));
                }
            }
        }
        let (Some((_, name, kind)), Some(run)) = (header, run) else {
            return Err(invalid(FieldError::new(
                "chunks",
                "the stream sent no chunk",
            )));
        };
        let info = self
            .rewards
            .upload_dataset(&run, &name, kind, transitions)
            .await?;
        Ok(Response::new(info_to_proto(&info)))
    }

    async fn list_datasets(
        &self,
        request: Request<pb::ListDatasetsRequest>,
    ) -> Result<Response<pb::ListDatasetsResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        let run = self.runs.find_run(&request.get_ref().run_id).await?;
        let datasets = self.rewards.list_datasets(&run).await?;
        Ok(Response::new(pb::ListDatasetsResponse {
            datasets: datasets.iter().map(info_to_proto).collect(),
        }))
    }

    async fn delete_dataset(
        &self,
        request: Request<pb::DeleteDatasetRequest>,
    ) -> Result<Response<pb::DeleteDatasetResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Administer)?;
        let request = request.into_inner();
        let run = self.runs.find_run(&request.run_id).await?;
        let transitions = self.rewards.delete_dataset(&run, &request.name).await?;
        Ok(Response::new(pb::DeleteDatasetResponse { transitions }))
    }

    async fn reward(
        &self,
        request: Request<pb::RewardRequest>,
    ) -> Result<Response<pb::RewardResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Rollout)?;
        let request = request.into_inner();
        let run = self.runs.find_run(&request.run_id).await?;
        let actions = request
            .actions
            .iter()
            .enumerate()
            .map(|(i, a)| {
                action_from_proto(a, &run.spec.action_space)
                    .map_err(|e| invalid(e.within(&format!("actions[{i}]"))))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let (version, rewards) = self
            .rewards
            .rewards(&run, request.observations, &actions, request.version)
            .await?;
        Ok(Response::new(pb::RewardResponse { version, rewards }))
    }

    async fn get_discriminator(
        &self,
        request: Request<pb::GetDiscriminatorRequest>,
    ) -> Result<Response<pb::Discriminator>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        let request = request.into_inner();
        let run = self.runs.find_run(&request.run_id).await?;
        let d = self.rewards.discriminator(&run, request.version).await?;
        Ok(Response::new(discriminator_to_proto(&run.id, &d)))
    }

    type WatchDiscriminatorStream = BoxStream<pb::Discriminator>;

    async fn watch_discriminator(
        &self,
        request: Request<pb::WatchDiscriminatorRequest>,
    ) -> Result<Response<Self::WatchDiscriminatorStream>, Status> {
        authorize(&self.core.tokens, &request, Permission::Read)?;
        let request = request.into_inner();
        let run = self.runs.find_run(&request.run_id).await?;
        let mut changes = run.subscribe_discriminator();
        let mut states = run.subscribe();
        let (tx, rx) = mpsc::channel(8);
        let (shutdown, rewards) = (self.core.shutdown.clone(), self.rewards.clone());
        super::panics::spawn_stream(tx.clone(), async move {
            // From 0: the current version first; else every version after the one given.
            let mut sent = request.after_version;
            let mut current_first = request.after_version == 0;
            loop {
                let newest = *changes.borrow_and_update();
                let versions: Vec<u32> = if current_first {
                    vec![newest]
                } else {
                    (sent.saturating_add(1)..=newest).collect()
                };
                current_first = false;
                for version in versions {
                    let found = if version == 0 {
                        // Version 0 is the zero reward, which `discriminator(0)` (the newest)
                        // would not give once a step was taken.
                        Ok(run.initial_discriminator())
                    } else {
                        rewards.discriminator(&run, version).await
                    };
                    if let Ok(d) = found {
                        if tx
                            .send(Ok(discriminator_to_proto(&run.id, &d)))
                            .await
                            .is_err()
                        {
                            return;
                        }
                    }
                    sent = version;
                }
                if states.borrow_and_update().status.is_finished() {
                    if let Some(failed) = failed_status(&run) {
                        let _ = tx.send(Err(failed)).await;
                    }
                    return;
                }
                tokio::select! {
                    changed = changes.changed() => if changed.is_err() { return },
                    changed = states.changed() => if changed.is_err() { return },
                    _ = shutdown.cancelled() => {
                        let _ = tx.send(Err(Status::unavailable("the server is shutting down"))).await;
                        return;
                    }
                    _ = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn sample_resets(
        &self,
        request: Request<pb::SampleResetsRequest>,
    ) -> Result<Response<pb::SampleResetsResponse>, Status> {
        authorize(&self.core.tokens, &request, Permission::Rollout)?;
        let request = request.into_inner();
        let run = self.runs.find_run(&request.run_id).await?;
        let distribution = match pb::ResetDistribution::try_from(request.distribution) {
            Ok(pb::ResetDistribution::Start) => ResetDistribution::Start,
            Ok(pb::ResetDistribution::Expert) => ResetDistribution::Expert,
            Ok(pb::ResetDistribution::Mixture) => ResetDistribution::Mixture,
            _ => {
                return Err(invalid(FieldError::new(
                    "distribution",
                    "set RESET_DISTRIBUTION_START, _EXPERT or _MIXTURE",
                )))
            }
        };
        let (states, expert_weight) = self
            .rewards
            .sample_resets(
                &run,
                &ResetRequest {
                    n: request.n,
                    distribution,
                    expert_weight: request.expert_weight,
                    seed: request.seed,
                    roll_in: request.roll_in,
                },
            )
            .await?;
        Ok(Response::new(pb::SampleResetsResponse {
            states: states
                .into_iter()
                .map(|s| pb::ResetState {
                    observation: s.observation,
                    simulator_state: s.simulator_state,
                    t: s.t,
                    source: s.source.map_or(pb::DatasetKind::Unspecified, kind_to_proto) as i32,
                })
                .collect(),
            expert_weight,
        }))
    }
}
