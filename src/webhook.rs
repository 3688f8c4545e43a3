//! The webhook expert: for runs whose labels come from an HTTP expert service, a background
//! task per run leases requests from the labeling queue, POSTs the states to the service and
//! submits its answers as labels.
//!
//! Failures lose nothing: a request stays in the queue until it is answered. A failed call
//! releases its lease at once, and the task retries with exponential backoff; after
//! [`BREAKER_THRESHOLD`] failures in a row the circuit breaker opens and no call is made for a
//! cool-down, after which one trial call decides whether it closes again. Meanwhile the queue
//! grows, and `/metrics` (`apprentice_webhook_calls_total`, `apprentice_webhook_breaker_open`)
//! and the logs say so; when the service answers again the queue drains.
//!
//! The protocol: `POST url` with
//! `{"run_id": "...", "requests": [{"request_id": 7, "observation": [...], "learner_action": {...},
//! "simulator_state": [...]}]}`;
//! the answer is `{"labels": [{"request_id": 7, "action": {"continuous": [...]}}]}` (or
//! `{"discrete": 2}`, or `{"multi_discrete": [2, 0]}`). Answers for requests not asked about are refused; requests left out
//! of the answer return to the queue.
//!
//! The URL may be `http://` or `https://`. TLS is rustls with the Mozilla roots built in; a
//! server started with `--webhook-ca-file` also trusts the PEM certificates of that file (an
//! expert service behind a private CA or a self-signed certificate). A certificate the client
//! does not trust fails the call like any other failure: the requests stay queued.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use serde::{Deserialize, Serialize};

use crate::domain::{Action, WebhookSpec};
use crate::service::labeling::{EndLease, LabelRequest, LeaseRequest, Submission, SubmittedLabel};
use crate::service::{Core, Labeling, RunHandle, Service};

/// Consecutive failures that open the circuit breaker.
pub const BREAKER_THRESHOLD: u32 = 5;
const BACKOFF_START: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(5);
const COOL_DOWN_START: Duration = Duration::from_secs(1);
const COOL_DOWN_MAX: Duration = Duration::from_secs(30);
/// How long a call's lease holds: longer than the call, so a crash mid-call frees the
/// requests soon after.
const LEASE_MARGIN_SECONDS: u32 = 30;
/// How often an idle task looks at the queue even without being woken (labels released by
/// people, leases that expired).
const IDLE_POLL: Duration = Duration::from_secs(2);
const LABELER: &str = "webhook";

#[derive(Serialize)]
struct ExpertRequest<'a> {
    run_id: &'a str,
    requests: Vec<ExpertState<'a>>,
}

#[derive(Serialize)]
struct ExpertState<'a> {
    request_id: i64,
    observation: &'a [f32],
    learner_action: &'a Option<Action>,
    simulator_state: &'a [f32],
}

#[derive(Deserialize)]
struct ExpertAnswer {
    labels: Vec<ExpertLabel>,
}

#[derive(Deserialize)]
struct ExpertLabel {
    request_id: i64,
    action: Action,
}

/// The HTTP client the webhook experts of one server call through: the built-in roots, and
/// the certificates of the server's CA file.
#[derive(Clone)]
pub struct ExpertClient(reqwest::Client);

impl ExpertClient {
    /// A client that trusts the built-in roots and, with `ca_file`, every PEM certificate in
    /// it; a file that cannot be read or holds no certificate is an error.
    pub fn new(ca_file: Option<&Path>) -> anyhow::Result<Self> {
        let mut builder = reqwest::Client::builder();
        if let Some(path) = ca_file {
            let pem = std::fs::read(path)
                .with_context(|| format!("reading the webhook CA file {}", path.display()))?;
            let certificates = reqwest::Certificate::from_pem_bundle(&pem)
                .with_context(|| format!("parsing the webhook CA file {} (PEM)", path.display()))?;
            anyhow::ensure!(
                !certificates.is_empty(),
                "the webhook CA file {} holds no PEM certificate",
                path.display()
            );
            for certificate in certificates {
                builder = builder.add_root_certificate(certificate);
            }
        }
        let client = builder.build().context("building the webhook client")?;
        Ok(ExpertClient(client))
    }
}

/// The parts of the core the webhook expert works with: the labeling queue it leases from
/// and submits to, and the shutdown signal and metrics (`core`).
pub struct Components {
    pub core: Arc<Core>,
    pub labeling: Arc<Labeling>,
}

impl Components {
    pub fn of(service: &Service) -> Arc<Self> {
        Arc::new(Components {
            core: service.core.clone(),
            labeling: service.labeling.clone(),
        })
    }
}

/// The webhook expert of `run`, until the run finishes (completed, failed, cancelled) or the
/// service shuts down; a call under way when the run is cancelled is dropped.
pub async fn supervise(service: Arc<Components>, run: Arc<RunHandle>, client: ExpertClient) {
    let Some(hook) = run.spec.labeling.webhook.clone() else {
        tracing::error!(run = %run.id, "a webhook run without a webhook; no labels will come");
        return;
    };
    tokio::select! {
        () = label_from_webhook(service, run.clone(), hook, client.0) => {}
        () = run.until_finished() => {}
    }
}

/// What one round of leasing and calling did.
enum Round {
    /// The queue had nothing to offer.
    Idle,
    Answered,
    Failed(String),
}

async fn label_from_webhook(
    service: Arc<Components>,
    run: Arc<RunHandle>,
    hook: WebhookSpec,
    client: reqwest::Client,
) {
    let mut failures = 0u32;
    let mut backoff = BACKOFF_START;
    let mut cool_down = COOL_DOWN_START;
    loop {
        if service.core.shutdown.is_cancelled() || run.state().status.is_finished() {
            return;
        }
        if !run.trained_here() {
            // The expert is called from the replica that trains the run, one at a time.
            tokio::select! {
                () = run.until_trained_here() => {}
                _ = tokio::time::sleep(IDLE_POLL) => continue,
                _ = service.core.shutdown.cancelled() => return,
            }
        }
        let pause = match round(&service, &run, &hook, &client).await {
            Round::Idle => {
                tokio::select! {
                    _ = run.queue_wake.notified() => {}
                    _ = tokio::time::sleep(IDLE_POLL) => {}
                    _ = service.core.shutdown.cancelled() => return,
                }
                continue;
            }
            Round::Answered => {
                if failures >= BREAKER_THRESHOLD {
                    tracing::info!(run = %run.id, "the expert service answers again; circuit closed");
                }
                failures = 0;
                backoff = BACKOFF_START;
                cool_down = COOL_DOWN_START;
                service.core.metrics.webhook_breaker(&run.id, false);
                continue;
            }
            Round::Failed(reason) => {
                failures += 1;
                service.core.metrics.webhook_call(&run.id, "failed");
                if failures >= BREAKER_THRESHOLD {
                    service.core.metrics.webhook_breaker(&run.id, true);
                    tracing::warn!(run = %run.id, failures, %reason, cool_down = ?cool_down, "expert service failing; circuit open, requests stay queued");
                    let pause = cool_down;
                    cool_down = (cool_down * 2).min(COOL_DOWN_MAX);
                    pause
                } else {
                    tracing::warn!(run = %run.id, failures, %reason, retry_in = ?backoff, "expert call failed; requests returned to the queue");
                    let pause = backoff;
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                    pause
                }
            }
        };
        tokio::select! {
            _ = tokio::time::sleep(pause) => {}
            _ = service.core.shutdown.cancelled() => return,
        }
    }
}

/// Leases a batch, asks the expert, submits its answers; on any failure the lease is released
/// so that the requests are offered again.
async fn round(
    service: &Components,
    run: &RunHandle,
    hook: &WebhookSpec,
    client: &reqwest::Client,
) -> Round {
    let ttl = hook.timeout_ms / 1000 + LEASE_MARGIN_SECONDS;
    let lease = match service
        .labeling
        .lease_labels(
            &run.id,
            LeaseRequest {
                labeler: LABELER.into(),
                max: Some(hook.batch),
                ttl_seconds: Some(ttl),
            },
        )
        .await
    {
        Ok(lease) if lease.requests.is_empty() => return Round::Idle,
        Ok(lease) => lease,
        Err(err) => return Round::Failed(format!("leasing: {err}")),
    };
    let outcome = ask(run, hook, client, &lease.requests).await;
    let result = match outcome {
        Ok(labels) => {
            let submission = Submission {
                labeler: LABELER.into(),
                lease_id: Some(lease.lease_id.clone()),
                labels,
            };
            match service
                .labeling
                .submit_labels(&run.id, submission, crate::service::auth::Role::Labeler)
                .await
            {
                Ok(_) => {
                    service.core.metrics.webhook_call(&run.id, "answered");
                    Round::Answered
                }
                Err(err) => Round::Failed(format!("the answer was refused: {err}")),
            }
        }
        Err(reason) => Round::Failed(reason),
    };
    // Whatever the expert left unanswered (or everything, after a failure) goes back.
    let release = EndLease {
        lease_id: lease.lease_id,
        request_ids: Vec::new(),
    };
    if let Err(err) = service.labeling.end_lease(&run.id, release, false).await {
        tracing::warn!(run = %run.id, error = %err, "releasing a webhook lease failed; it will expire");
    }
    result
}

/// An error with its causes (reqwest's own message hides why a TLS handshake failed).
fn error_chain(err: &dyn std::error::Error) -> String {
    let mut text = err.to_string();
    let mut source = err.source();
    while let Some(cause) = source {
        text.push_str(": ");
        text.push_str(&cause.to_string());
        source = cause.source();
    }
    text
}

/// Why calling `url` failed, with a hint where the expert's certificate was not trusted.
fn call_failure(url: &str, err: &reqwest::Error) -> String {
    let chain = error_chain(err);
    let hint = if chain.contains("certificate") {
        " (the expert's TLS certificate is not trusted: give its CA to the server with \
         --webhook-ca-file)"
    } else {
        ""
    };
    format!("calling {url}: {chain}{hint}")
}

async fn ask(
    run: &RunHandle,
    hook: &WebhookSpec,
    client: &reqwest::Client,
    requests: &[LabelRequest],
) -> Result<Vec<SubmittedLabel>, String> {
    let body = ExpertRequest {
        run_id: &run.id,
        requests: requests
            .iter()
            .map(|r| ExpertState {
                request_id: r.request_id,
                observation: &r.observation,
                learner_action: &r.learner_action,
                simulator_state: &r.simulator_state,
            })
            .collect(),
    };
    let response = client
        .post(&hook.url)
        .timeout(Duration::from_millis(u64::from(hook.timeout_ms)))
        .json(&body)
        .send()
        .await
        .map_err(|e| call_failure(&hook.url, &e))?;
    if !response.status().is_success() {
        return Err(format!("{} answered {}", hook.url, response.status()));
    }
    let answer: ExpertAnswer = response
        .json()
        .await
        .map_err(|e| format!("{} sent a malformed answer: {e}", hook.url))?;
    let asked: std::collections::HashSet<i64> = requests.iter().map(|r| r.request_id).collect();
    if let Some(stray) = answer
        .labels
        .iter()
        .find(|l| !asked.contains(&l.request_id))
    {
        return Err(format!(
            "{} answered request {} it was not asked about",
            hook.url, stray.request_id
        ));
    }
    Ok(answer
        .labels
        .into_iter()
        .map(|l| SubmittedLabel {
            request_id: l.request_id,
            action: l.action,
            replace: false,
        })
        .collect())
}
