//! What the people who label see besides the numbers: the frame of a request's state and
//! the frames before it in its episode, how many labels each person gave in the last hour,
//! and the states labeled more than once.
//!
//! A frame is the picture a worker sent with the step ([`crate::domain::Frame`]), or, for a
//! pixel run (a CNN learner), the step's own image observation encoded as PNG on the way out:
//! the last image of its frame stack, which is the state the step was taken in.

use serde::Serialize;

use super::Labeling;
use crate::domain::frame::FrameRef;
use crate::domain::frame::{encode_png, DEFAULT_CONTEXT_FRAMES, MAX_CONTEXT_FRAMES};
use crate::domain::{observation_to_bytes, Action, ApiError, FieldError, LearnerSpec, MediaType};
use crate::service::run::RunHandle;
use crate::store::codec::{decode_action, decode_observation};
use crate::store::frames::{NewFrame, StepPlace};

/// A request's frame and the frames of its episode before it.
#[derive(Debug, Clone, Serialize)]
pub struct FrameContext {
    pub request_id: i64,
    pub episode: i64,
    pub t: u32,
    /// Oldest first; the request's own frame is the last, when it has one.
    pub frames: Vec<FrameRef>,
}

/// A state labeled more than once, as the admin view shows it.
#[derive(Debug, Clone, Serialize)]
pub struct DisagreementView {
    pub request_id: i64,
    pub learner_action: Option<Action>,
    /// Every label given, oldest first; the last is the one the step holds.
    pub labels: Vec<LabelView>,
    /// More than one person labeled it (not only one person correcting themself).
    pub between_people: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct LabelView {
    pub labeler: String,
    pub given_at_ms: i64,
    pub action: Option<Action>,
}

/// The image of a pixel run's observation: height, width, channels and where the last image
/// of the stack starts.
fn pixel_layout(run: &RunHandle) -> Option<(usize, usize, usize, usize)> {
    match &run.spec.learner {
        LearnerSpec::Cnn(n) if matches!(n.channels(), 1 | 3 | 4) => {
            let image = n.image_height * n.image_width * n.channels();
            Some((
                n.image_height,
                n.image_width,
                n.channels(),
                (n.frames() - 1) * image,
            ))
        }
        _ => None,
    }
}

impl Labeling {
    /// How many frames `run` has kept.
    pub async fn frame_count(&self, run: &RunHandle) -> Result<u64, ApiError> {
        Ok(self.store.frame_count(run.key).await?)
    }

    /// Stores the frames a committed batch brought (its steps have the ids up to
    /// `last_step_id`, in order). A failure is logged, not returned: the batch is committed,
    /// and a frame is context for a person, not data the learner needs.
    pub(crate) async fn store_frames(
        &self,
        run: &RunHandle,
        session_key: i64,
        frames: Vec<NewFrame>,
    ) {
        if frames.is_empty() {
            return;
        }
        let keep = run.spec.labeling.frames_kept();
        if let Err(err) = self
            .store
            .put_frames(run.key, session_key, &frames, keep)
            .await
        {
            tracing::warn!(run = %run.id, error = %err, frames = frames.len(), "frames not stored");
        }
    }

    async fn place(&self, run: &RunHandle, step_id: i64) -> Result<StepPlace, ApiError> {
        self.store
            .step_place(run.key, step_id)
            .await?
            .ok_or_else(|| {
                ApiError::NotFound(format!("request_id: run {} has no step {step_id}", run.id))
            })
    }

    /// The frame of a step of the run: the one its worker sent, else (a pixel run) its image
    /// observation as PNG.
    pub async fn frame(
        &self,
        run_id: &str,
        step_id: i64,
    ) -> Result<(MediaType, Vec<u8>), ApiError> {
        let run = self.runs.find_run(run_id).await?;
        if let Some((media_type, data)) = self.store.frame(run.key, step_id).await? {
            let media_type = MediaType::parse(&media_type).ok_or_else(|| {
                ApiError::Internal(anyhow::anyhow!(
                    "frame {step_id} has media type {media_type}"
                ))
            })?;
            return Ok((media_type, data));
        }
        let place = self.place(&run, step_id).await?;
        let Some((height, width, channels, start)) = pixel_layout(&run) else {
            return Err(ApiError::NotFound(format!(
                "request_id: step {step_id} has no frame (none was sent, or it is older than the newest {} the run keeps)",
                run.spec.labeling.frames_kept()
            )));
        };
        let observation = decode_observation(&place.observation).ok_or_else(|| {
            ApiError::Internal(anyhow::anyhow!(
                "step {step_id} has a malformed observation"
            ))
        })?;
        let pixels = observation
            .get(start..start + height * width * channels)
            .map(observation_to_bytes)
            .ok_or_else(|| {
                ApiError::Internal(anyhow::anyhow!("step {step_id} is too short for its image"))
            })?;
        let png =
            encode_png(width as u32, height as u32, channels as u8, &pixels).ok_or_else(|| {
                ApiError::Internal(anyhow::anyhow!("image of step {step_id} did not encode"))
            })?;
        Ok((MediaType::Png, png))
    }

    /// The frames of a step's episode up to it, at most `before` before it.
    pub async fn frame_context(
        &self,
        run_id: &str,
        step_id: i64,
        before: Option<u32>,
    ) -> Result<FrameContext, ApiError> {
        let run = self.runs.find_run(run_id).await?;
        let before = before.unwrap_or(DEFAULT_CONTEXT_FRAMES);
        if before > MAX_CONTEXT_FRAMES {
            return Err(FieldError::new(
                "before",
                format!("{before} is not in 0..={MAX_CONTEXT_FRAMES}"),
            )
            .into());
        }
        let place = self.place(&run, step_id).await?;
        let frames = self.context_of(&run, &place, before).await?;
        Ok(FrameContext {
            request_id: step_id,
            episode: place.episode,
            t: place.t,
            frames,
        })
    }

    async fn context_of(
        &self,
        run: &RunHandle,
        place: &StepPlace,
        before: u32,
    ) -> Result<Vec<FrameRef>, ApiError> {
        let stored = self.store.frame_context(run.key, place, before).await?;
        if !stored.is_empty() || pixel_layout(run).is_none() {
            return Ok(stored);
        }
        Ok(self.store.step_context(run.key, place, before).await?)
    }

    /// The context frames of leased requests, by request, for the lease's answer: empty for
    /// a run whose steps came without frames.
    pub(crate) async fn lease_frames(
        &self,
        run: &RunHandle,
        step_ids: &[i64],
    ) -> Result<Vec<Vec<FrameRef>>, ApiError> {
        let mut out = Vec::with_capacity(step_ids.len());
        if pixel_layout(run).is_none() && !self.store.has_frames(run.key).await? {
            out.resize(step_ids.len(), Vec::new());
            return Ok(out);
        }
        for &step_id in step_ids {
            let Some(place) = self.store.step_place(run.key, step_id).await? else {
                out.push(Vec::new());
                continue;
            };
            out.push(self.context_of(run, &place, DEFAULT_CONTEXT_FRAMES).await?);
        }
        Ok(out)
    }

    /// The run's states labeled more than once, after request `after`, at most `limit`.
    pub async fn disagreements(
        &self,
        run_id: &str,
        after: i64,
        limit: u32,
    ) -> Result<Vec<DisagreementView>, ApiError> {
        let run = self.runs.find_run(run_id).await?;
        if limit == 0 || limit > 1000 {
            return Err(FieldError::new("limit", format!("{limit} is not in 1..=1000")).into());
        }
        let space = &run.spec.action_space;
        let rows = self.store.disagreements(run.key, after, limit).await?;
        Ok(rows
            .into_iter()
            .map(|d| {
                let first = d.labels.first().map(|l| l.labeler.clone());
                DisagreementView {
                    request_id: d.step_id,
                    learner_action: d.learner_action.and_then(|b| decode_action(&b, space)),
                    between_people: d.labels.iter().any(|l| Some(&l.labeler) != first.as_ref()),
                    labels: d
                        .labels
                        .into_iter()
                        .map(|l| LabelView {
                            action: decode_action(&l.label, space),
                            labeler: l.labeler,
                            given_at_ms: l.given_at_ms,
                        })
                        .collect(),
                }
            })
            .collect())
    }
}
