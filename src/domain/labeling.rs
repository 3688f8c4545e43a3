//! Where a run's expert labels come from, and how its labeling queue hands out requests.

use serde::{Deserialize, Serialize};

use super::error::{check_name, clip, FieldError};
use super::limits::{MAX_FIT_DEADLINE_SECONDS, MAX_LABELER_CHARS, MAX_QUOTA_STEPS, MAX_URL_CHARS};

/// Who labels a run's steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ExpertKind {
    /// The workers' own expert labels every step as it is streamed.
    #[default]
    Worker,
    /// People label over HTTP: steps arrive unlabeled and wait in the queue.
    Human,
    /// An HTTP expert service labels the queue: the server posts it batches of states.
    Webhook,
}

/// How the server calls an HTTP expert.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebhookSpec {
    /// Where the server POSTs `{"run_id", "requests": [{"request_id", "observation",
    /// "learner_action"}]}`; the answer is `{"labels": [{"request_id", "action"}]}`.
    pub url: String,
    /// States per call [default: 64].
    #[serde(default = "default_webhook_batch")]
    pub batch: u32,
    /// How long one call may take [default: 10000 ms].
    #[serde(default = "default_webhook_timeout")]
    pub timeout_ms: u32,
}

fn default_webhook_batch() -> u32 {
    64
}

fn default_webhook_timeout() -> u32 {
    10_000
}

/// In which order the queue offers its requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum QueueOrder {
    /// The oldest request first.
    #[default]
    OldestFirst,
    /// The states where the learner is least sure first (1 − the margin between its two
    /// likeliest actions, for discrete learners); requests without a score come last, oldest
    /// first.
    MostUncertainFirst,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Labeling {
    #[serde(default)]
    pub expert: ExpertKind,
    #[serde(default)]
    pub order: QueueOrder,
    /// Fit on what is labeled once this many seconds have passed since the iteration began
    /// (and at least one of its steps is labeled), instead of waiting for the whole quota.
    #[serde(default)]
    pub fit_deadline_seconds: Option<u32>,
    /// The expert service, for `expert = webhook`.
    #[serde(default)]
    pub webhook: Option<WebhookSpec>,
    /// Label at most this many steps of each iteration; the rest stay unlabeled (and
    /// unasked). An iteration then fits once its budget is labeled.
    #[serde(default)]
    pub budget_per_iteration: Option<u32>,
    /// The workers have an expert that can act (drive) in real time, although the labels come
    /// from the queue. Without it (or a built-in environment, whose expert the built-in worker
    /// drives with) a `human` run must let the learner act: see `RunSpec::validate`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub local_expert: bool,
    /// Frames kept per run, the newest by step [default: [`DEFAULT_KEEP_FRAMES`]].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keep_frames: Option<u32>,
}

impl Labeling {
    pub fn validate(&self) -> Result<(), FieldError> {
        match (&self.expert, &self.webhook) {
            (ExpertKind::Webhook, None) => {
                return Err(FieldError::new(
                    "webhook",
                    "is required when expert is webhook",
                ))
            }
            (ExpertKind::Webhook, Some(hook)) => {
                if hook.url.len() > MAX_URL_CHARS
                    || !(hook.url.starts_with("http://") || hook.url.starts_with("https://"))
                    || url::Url::parse(&hook.url).is_err()
                {
                    return Err(FieldError::new(
                        "webhook.url",
                        format!(
                            "{} is not an http(s) URL of at most {MAX_URL_CHARS} characters",
                            clip(&hook.url)
                        ),
                    ));
                }
                if hook.batch == 0 || hook.batch > super::labeling::MAX_LEASE_REQUESTS {
                    return Err(FieldError::new(
                        "webhook.batch",
                        format!("{} is not in 1..={MAX_LEASE_REQUESTS}", hook.batch),
                    ));
                }
                if hook.timeout_ms == 0 || hook.timeout_ms > 600_000 {
                    return Err(FieldError::new(
                        "webhook.timeout_ms",
                        "must be in 1..=600000",
                    ));
                }
            }
            (_, Some(_)) => {
                return Err(FieldError::new(
                    "webhook",
                    "is only used when expert is webhook",
                ))
            }
            (_, None) => {}
        }
        if let Some(budget) = self.budget_per_iteration {
            if budget == 0 || budget > MAX_QUOTA_STEPS {
                return Err(FieldError::new(
                    "budget_per_iteration",
                    format!("{budget} is not in 1..={MAX_QUOTA_STEPS}"),
                ));
            }
        }
        if let Some(keep) = self.keep_frames {
            if keep == 0 || keep > MAX_KEEP_FRAMES {
                return Err(FieldError::new(
                    "keep_frames",
                    format!("{keep} is not in 1..={MAX_KEEP_FRAMES}"),
                ));
            }
        }
        if let Some(deadline) = self.fit_deadline_seconds {
            if deadline == 0 || deadline > MAX_FIT_DEADLINE_SECONDS {
                return Err(FieldError::new(
                    "fit_deadline_seconds",
                    format!("{deadline} is not in 1..={MAX_FIT_DEADLINE_SECONDS} (a week)"),
                ));
            }
        }
        Ok(())
    }

    /// How many frames of the run the store keeps (the newest by step).
    pub fn frames_kept(&self) -> u32 {
        self.keep_frames.unwrap_or(DEFAULT_KEEP_FRAMES)
    }

    /// True when steps arrive without labels and wait in the queue.
    pub fn labels_arrive_later(&self) -> bool {
        self.expert != ExpertKind::Worker
    }

    /// The time (ms) after which iteration data is fit on whatever is labeled, given when the
    /// iteration began.
    pub fn deadline_ms(&self, iteration_started_ms: i64) -> Option<i64> {
        self.fit_deadline_seconds
            .map(|s| iteration_started_ms + i64::from(s) * 1000)
    }
}

/// Frames kept per run when the spec does not say, and the most it may ask for.
pub const DEFAULT_KEEP_FRAMES: u32 = 4096;
pub const MAX_KEEP_FRAMES: u32 = 1_000_000;

/// The longest lease a labeler may take, and the default.
pub const MAX_LEASE_SECONDS: u32 = 24 * 3600;
pub const DEFAULT_LEASE_SECONDS: u32 = 300;
/// The most requests one lease may hold, and the default.
pub const MAX_LEASE_REQUESTS: u32 = 1000;
pub const DEFAULT_LEASE_REQUESTS: u32 = 10;

/// A labeler's name: 1 to 100 printable characters.
pub fn check_labeler(labeler: &str) -> Result<(), FieldError> {
    check_name("labeler", labeler, MAX_LABELER_CHARS)
}
