//! The labeling queue as both transports see it: leases, label submissions, releases and
//! skips, listings and counts. Steps stored without an expert label wait here until a labeler
//! (a person over HTTP, or the webhook expert) labels them; each label moves the quota of
//! its iteration, and the trainer fits once the quota of labeled steps is in.
//!
//! The component owns the `label_requests`, `labels`, `leases` and `frames` tables.
//!
//! | file | what lives there |
//! | --- | --- |
//! | `mod.rs` | [`Labeling`]: leases, submissions, releases, skips, listings and counts |
//! | [`frames`] | the frames people see beside a request, and the states labeled more than once |

pub mod frames;

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::auth::Role;
use super::core::Core;
use super::run::RunHandle;
use super::runs::Runs;
use crate::domain::error::{check_name, clip};
use crate::domain::frame::FrameRef;
use crate::domain::labeling::{
    check_labeler, DEFAULT_LEASE_REQUESTS, DEFAULT_LEASE_SECONDS, MAX_LEASE_REQUESTS,
    MAX_LEASE_SECONDS,
};
use crate::domain::limits::MAX_ID_CHARS;
use crate::domain::{Action, ApiError, FieldError};
use crate::domain::{QueueEntry, QueueStats};
use crate::store::codec::{decode_action, decode_f32s, decode_observation, encode_action};
use crate::store::queue::{LabelItem, NewLease, SubmitError};
use crate::store::Store;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaseRequest {
    pub labeler: String,
    /// How many requests at most [default: 10, at most 1000].
    #[serde(default)]
    pub max: Option<u32>,
    /// How long the lease holds [default: 300 s, at most a day].
    #[serde(default)]
    pub ttl_seconds: Option<u32>,
}

/// A state to label, as a labeler sees it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LabelRequest {
    pub request_id: i64,
    pub iteration: u32,
    pub episode: i64,
    pub t: u32,
    pub created_at_ms: i64,
    pub uncertainty: Option<f64>,
    pub observation: Vec<f32>,
    /// What the learner proposed in this state.
    pub learner_action: Option<Action>,
    /// The simulator's privileged state, when the worker sent one.
    #[serde(default)]
    pub simulator_state: Vec<f32>,
    /// The frames of the request's episode up to it, oldest first (the request's own last,
    /// when it has one): GET `/v1/runs/{id}/frames/{step_id}` for each. Empty when the run's
    /// steps come without pictures.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub frames: Vec<FrameRef>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Lease {
    pub lease_id: String,
    pub labeler: String,
    pub expires_at_ms: i64,
    pub requests: Vec<LabelRequest>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Submission {
    pub labeler: String,
    /// The lease the labels answer, handed out to `labeler` by this run. Only an admin may
    /// leave it out (to label or override requests nobody holds without leasing them).
    #[serde(default)]
    pub lease_id: Option<String>,
    pub labels: Vec<SubmittedLabel>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubmittedLabel {
    pub request_id: i64,
    pub action: Action,
    /// Replace a label the step already has; the old one stays in the history.
    #[serde(default, rename = "override")]
    pub replace: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct SubmissionReceipt {
    pub accepted: u32,
    pub unchanged: u32,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EndLease {
    pub lease_id: String,
    /// Which requests of the lease; empty means all of them.
    #[serde(default)]
    pub request_ids: Vec<i64>,
}

/// A lease to hold longer: a page open in front of a person renews its short lease while it is
/// open, so the requests of a page that was closed go back to the queue within a TTL.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenewLease {
    pub lease_id: String,
    /// How long from now the lease holds [default: 300 s, at most a day].
    #[serde(default)]
    pub ttl_seconds: Option<u32>,
}

/// What a renewal did: the requests the lease still holds, and until when.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct Renewed {
    pub renewed: u64,
    pub expires_at_ms: i64,
}

/// The most labels one submission may carry.
pub const MAX_SUBMISSION: usize = 10_000;

/// The labeling queue and what people see of it.
pub struct Labeling {
    core: Arc<Core>,
    store: Store,
    runs: Arc<Runs>,
}

/// When a lease taken or renewed at `now_ms` for `ttl_seconds` (default
/// [`DEFAULT_LEASE_SECONDS`], at most [`MAX_LEASE_SECONDS`]) ends.
fn lease_expiry(ttl_seconds: Option<u32>, now_ms: i64) -> Result<i64, FieldError> {
    let ttl = ttl_seconds.unwrap_or(DEFAULT_LEASE_SECONDS);
    if ttl == 0 || ttl > MAX_LEASE_SECONDS {
        return Err(FieldError::new(
            "ttl_seconds",
            format!("{ttl} is not in 1..={MAX_LEASE_SECONDS}"),
        ));
    }
    Ok(now_ms + i64::from(ttl) * 1000)
}

/// A lease id as a request names one: given, and a name the store may hold.
fn check_lease_id(lease_id: &str) -> Result<(), FieldError> {
    if lease_id.is_empty() {
        return Err(FieldError::new("lease_id", "is required"));
    }
    check_name("lease_id", lease_id, MAX_ID_CHARS)
}

impl Labeling {
    pub(super) fn new(core: Arc<Core>, store: Store, runs: Arc<Runs>) -> Self {
        Labeling { core, store, runs }
    }

    /// Leases requests of a run to a labeler for a while.
    pub async fn lease_labels(
        &self,
        run_id: &str,
        request: LeaseRequest,
    ) -> Result<Lease, ApiError> {
        let run = self.runs.find_run(run_id).await?;
        check_labeler(&request.labeler)?;
        let max = request.max.unwrap_or(DEFAULT_LEASE_REQUESTS);
        if max == 0 || max > MAX_LEASE_REQUESTS {
            return Err(FieldError::new(
                "max",
                format!("{max} is not in 1..={MAX_LEASE_REQUESTS}"),
            )
            .into());
        }
        let now = self.core.clock.now_ms();
        let expires_at_ms = lease_expiry(request.ttl_seconds, now)?;
        let lease_id = format!("lease-{}", uuid::Uuid::new_v4().simple());
        let rows = self
            .store
            .lease(
                run.key,
                &NewLease {
                    lease_id: &lease_id,
                    labeler: &request.labeler,
                    max,
                    now_ms: now,
                    expires_at_ms,
                    order: run.spec.labeling.order,
                    budget_per_iteration: run.spec.labeling.budget_per_iteration,
                },
            )
            .await?;
        let space = &run.spec.action_space;
        let requests = rows
            .into_iter()
            .map(|row| {
                Ok(LabelRequest {
                    request_id: row.step_id,
                    iteration: row.iteration,
                    episode: row.episode,
                    t: row.t,
                    created_at_ms: row.created_at_ms,
                    uncertainty: row.uncertainty,
                    observation: decode_observation(&row.observation).ok_or_else(|| {
                        ApiError::Internal(anyhow::anyhow!(
                            "step {} has a malformed observation",
                            row.step_id
                        ))
                    })?,
                    learner_action: row
                        .learner_action
                        .and_then(|bytes| decode_action(&bytes, space)),
                    simulator_state: row
                        .simulator_state
                        .and_then(|bytes| decode_f32s(&bytes))
                        .unwrap_or_default(),
                    frames: Vec::new(),
                })
            })
            .collect::<Result<Vec<_>, ApiError>>()?;
        let mut requests = requests;
        let ids: Vec<i64> = requests.iter().map(|r| r.request_id).collect();
        for (request, frames) in requests
            .iter_mut()
            .zip(self.lease_frames(&run, &ids).await?)
        {
            request.frames = frames;
        }
        tracing::info!(run = %run.id, labeler = %request.labeler, lease = %lease_id, requests = requests.len(), "leased");
        Ok(Lease {
            lease_id,
            labeler: request.labeler,
            expires_at_ms,
            requests,
        })
    }

    /// Stores labels, all or none; a request leased to someone else is a 409 conflict, and so is
    /// a lease of someone else's; a lease the run never handed out is a 404.
    pub async fn submit_labels(
        &self,
        run_id: &str,
        submission: Submission,
        caller: Role,
    ) -> Result<SubmissionReceipt, ApiError> {
        let run = self.runs.find_run(run_id).await?;
        check_labeler(&submission.labeler)?;
        if let Some(lease) = &submission.lease_id {
            check_name("lease_id", lease, MAX_ID_CHARS)?;
        }
        if submission.lease_id.is_none() && caller != Role::Admin {
            return Err(ApiError::PermissionDenied(format!(
                "lease_id: a {} submits labels under a lease it holds (POST /v1/runs/{{id}}/queue/lease); only an admin submits without one",
                caller.as_str()
            )));
        }
        if submission.labels.is_empty() || submission.labels.len() > MAX_SUBMISSION {
            return Err(FieldError::new(
                "labels",
                format!("must hold 1 to {MAX_SUBMISSION} labels"),
            )
            .into());
        }
        let mut items = Vec::with_capacity(submission.labels.len());
        for (i, label) in submission.labels.iter().enumerate() {
            run.spec
                .action_space
                .check(&label.action)
                .map_err(|m| FieldError::new(format!("labels[{i}].action"), m))?;
            items.push(LabelItem {
                step_id: label.request_id,
                label: encode_action(&label.action),
                allow_override: label.replace,
            });
        }
        let _counting = run.counting();
        let outcome = self
            .store
            .submit_labels(
                run.key,
                submission.lease_id.as_deref(),
                &submission.labeler,
                &items,
                self.core.clock.now_ms(),
            )
            .await
            .map_err(|err| match err {
                SubmitError::NotFound { .. } => ApiError::NotFound(err.to_string()),
                SubmitError::Conflict { .. } | SubmitError::NotYourLease { .. } => {
                    ApiError::Conflict(err.to_string())
                }
                SubmitError::UnknownLease(_) => ApiError::NotFound(err.to_string()),
                SubmitError::Store(e) => e.into(),
            })?;
        self.labels_committed(&run, &outcome.newly_labeled);
        Ok(SubmissionReceipt {
            accepted: outcome.accepted,
            unchanged: outcome.unchanged,
        })
    }

    /// Counts new labels and wakes the trainer when they belong to the current iteration.
    fn labels_committed(&self, run: &Arc<RunHandle>, newly_labeled: &[(u32, u64)]) {
        if newly_labeled.is_empty() {
            return;
        }
        run.record_labels(newly_labeled);
        let labeled: u64 = newly_labeled.iter().map(|(_, n)| n).sum();
        self.core.metrics.labels_submitted(&run.id, labeled);
        let current = run.state().iteration;
        if newly_labeled.iter().any(|(i, _)| *i == current) {
            run.wake.notify_one();
        }
    }

    /// Returns a lease's requests to the queue, or (`skip`) sets them aside for good.
    pub async fn end_lease(
        &self,
        run_id: &str,
        end: EndLease,
        skip: bool,
    ) -> Result<u64, ApiError> {
        let run = self.runs.find_run(run_id).await?;
        check_lease_id(&end.lease_id)?;
        // A lease holds at most MAX_LEASE_REQUESTS requests, so a longer list names requests
        // it cannot hold; bounding it also keeps the query under SQLite's limit of bound
        // values (32766), past which it failed as an internal error.
        if end.request_ids.len() > MAX_LEASE_REQUESTS as usize {
            return Err(FieldError::new(
                "request_ids",
                format!(
                    "names {} requests; a lease holds at most {MAX_LEASE_REQUESTS}",
                    end.request_ids.len()
                ),
            )
            .into());
        }
        self.store
            .end_lease(run.key, &end.lease_id, &end.request_ids, skip)
            .await
            .map_err(ApiError::from)
    }

    /// Holds a lease's live requests for `ttl_seconds` more; the ones it lost (expired and
    /// leased again, labeled, released) are not taken back.
    pub async fn renew_lease(&self, run_id: &str, renew: RenewLease) -> Result<Renewed, ApiError> {
        let run = self.runs.find_run(run_id).await?;
        check_lease_id(&renew.lease_id)?;
        let now = self.core.clock.now_ms();
        let expires_at_ms = lease_expiry(renew.ttl_seconds, now)?;
        let renewed = self
            .store
            .renew_lease(run.key, &renew.lease_id, now, expires_at_ms)
            .await?;
        Ok(Renewed {
            renewed,
            expires_at_ms,
        })
    }

    /// A page of the queue, optionally of one state (pending, leased, labeled, skipped).
    pub async fn queue(
        &self,
        run_id: &str,
        state: Option<&str>,
        after: i64,
        limit: u32,
    ) -> Result<Vec<QueueEntry>, ApiError> {
        let run = self.runs.find_run(run_id).await?;
        if let Some(state) = state {
            if !["pending", "leased", "labeled", "skipped"].contains(&state) {
                return Err(FieldError::new(
                    "state",
                    format!(
                        "{} is not one of pending, leased, labeled, skipped",
                        clip(state)
                    ),
                )
                .into());
            }
        }
        if limit == 0 || limit > 10_000 {
            return Err(FieldError::new("limit", "must be in 1..=10000").into());
        }
        self.store
            .list_requests(run.key, state, after, limit, self.core.clock.now_ms())
            .await
            .map_err(ApiError::from)
    }

    pub async fn queue_stats(&self, run_id: &str) -> Result<QueueStats, ApiError> {
        let run = self.runs.find_run(run_id).await?;
        self.store
            .queue_stats(run.key, self.core.clock.now_ms())
            .await
            .map_err(ApiError::from)
    }
}
