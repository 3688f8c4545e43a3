//! `Rollouts.Live`: a live worker's control stream. The first message names the session;
//! the answer starts with the run's live settings, then carries takeovers, the person's
//! actions and releases as `service::live` sends them, while the worker's frames come in.

use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};

use super::convert::{
    action_from_proto, action_to_proto, control_lost_to_proto, late_action_to_proto,
};
use super::grpc::{invalid, BoxStream};
use super::panics::spawn_stream;
use crate::domain::{FieldError, Frame, LiveSpec};
use crate::proto as pb;
use crate::service::live::{Control, LiveFrame, WorkerLink};
use crate::service::{Core, Ingest, Live};

/// The most observation values a live frame carries (the console shows them).
pub const MAX_LIVE_OBSERVATION: usize = 1024;

/// Opens the control stream of the worker whose session the first message names.
pub(crate) async fn open(
    core: Arc<Core>,
    ingest: Arc<Ingest>,
    live: Arc<Live>,
    mut inbound: Streaming<pb::LiveUpdate>,
) -> Result<BoxStream<pb::LiveControl>, Status> {
    let hello = match inbound.message().await? {
        Some(pb::LiveUpdate {
            update: Some(pb::live_update::Update::Hello(hello)),
        }) => hello,
        _ => {
            return Err(invalid(FieldError::new(
                "hello",
                "the first message of a live stream is hello, naming the session",
            )))
        }
    };
    let session = ingest.session(&hello.session_id).await?;
    let (link, controls, spec) = live.connect_worker(&session, &hello.worker)?;
    tracing::info!(run = %session.run.id, session = %session.id, "live worker connected");
    let (tx, rx) = mpsc::channel(64);
    let _ = tx
        .send(Ok(pb::LiveControl {
            control: Some(pb::live_control::Control::Settings(settings(&spec))),
        }))
        .await;
    let space = session.run.spec.action_space.clone();
    spawn_stream(tx.clone(), async move {
        serve(core, link, controls, inbound, tx, space).await;
    });
    Ok(Box::pin(ReceiverStream::new(rx)))
}

fn settings(spec: &LiveSpec) -> pb::LiveSettings {
    pb::LiveSettings {
        frames_per_second: spec.fps(),
        late_action: late_action_to_proto(spec.late_action) as i32,
        late_after_ms: spec.late_after_ms(),
        control_lost: control_lost_to_proto(spec.control_lost) as i32,
        help_uncertainty: spec.help_uncertainty,
        help_timeout_seconds: spec.help_timeout_seconds(),
    }
}

/// Forwards controls to the worker and frames to the component until either side ends or
/// the server shuts down (then every takeover ends first, and the stream with UNAVAILABLE).
async fn serve(
    core: Arc<Core>,
    link: WorkerLink,
    mut controls: mpsc::UnboundedReceiver<Control>,
    mut inbound: Streaming<pb::LiveUpdate>,
    tx: mpsc::Sender<Result<pb::LiveControl, Status>>,
    space: crate::domain::ActionSpace,
) {
    loop {
        tokio::select! {
            biased;
            control = controls.recv() => {
                let Some(control) = control else { break };
                if tx.send(Ok(control_to_proto(control))).await.is_err() {
                    break;
                }
            }
            _ = core.shutdown.cancelled() => {
                link.live().end_all("server shutting down").await;
                while let Ok(control) = controls.try_recv() {
                    let _ = tx.send(Ok(control_to_proto(control))).await;
                }
                let _ = tx
                    .send(Err(Status::unavailable(
                        "the server is shutting down; every takeover has ended",
                    )))
                    .await;
                break;
            }
            update = inbound.message() => match update {
                Ok(Some(pb::LiveUpdate { update: Some(pb::live_update::Update::Frame(frame)) })) => {
                    match frame_from_proto(frame, &space) {
                        Ok(frame) => link.live().worker_frame(&link, frame),
                        Err(err) => {
                            let _ = tx.send(Err(invalid(err.within("frame")))).await;
                            break;
                        }
                    }
                }
                Ok(Some(_)) => {
                    let _ = tx
                        .send(Err(invalid(FieldError::new("update", "after hello, send only frames"))))
                        .await;
                    break;
                }
                Ok(None) | Err(_) => break,
            },
        }
    }
    tracing::info!(run = %link.run_id, session = %link.session_id, "live worker disconnected");
}

fn control_to_proto(control: Control) -> pb::LiveControl {
    use pb::live_control::Control as C;
    let control = match control {
        Control::TakenOver { segment, labeler } => {
            C::TakenOver(pb::LiveTakenOver { segment, labeler })
        }
        Control::Act {
            segment,
            sequence,
            action,
            pressed_at_us,
        } => C::Action(pb::LiveAction {
            segment,
            sequence,
            action: Some(action_to_proto(&action)),
            pressed_at_us,
        }),
        Control::Released { segment, reason } => C::Released(pb::LiveReleased {
            segment,
            reason: reason.into(),
        }),
    };
    pb::LiveControl {
        control: Some(control),
    }
}

/// A frame off the wire, checked: errors name the field within `frame`.
fn frame_from_proto(
    frame: pb::LiveFrame,
    space: &crate::domain::ActionSpace,
) -> Result<LiveFrame, FieldError> {
    let picture = frame
        .frame
        .map(|f| Frame::parse(f.data, &f.media_type))
        .transpose()?;
    if frame.observation.len() > MAX_LIVE_OBSERVATION {
        return Err(FieldError::new(
            "observation",
            format!(
                "{} values; a live frame carries at most {MAX_LIVE_OBSERVATION}",
                frame.observation.len()
            ),
        ));
    }
    if !(frame.uncertainty.is_finite() && (0.0..=1.0).contains(&frame.uncertainty)) {
        return Err(FieldError::new(
            "uncertainty",
            format!("{} is not in [0, 1]", frame.uncertainty),
        ));
    }
    let learner_action = frame
        .learner_action
        .as_ref()
        .map(|a| action_from_proto(a, space))
        .transpose()
        .map_err(|e| e.within("learner_action"))?;
    Ok(LiveFrame {
        episode: frame.episode,
        t: frame.t,
        frame: picture,
        observation: frame.observation,
        learner_action,
        uncertainty: frame.uncertainty,
        captured_at_ms: frame.captured_at_ms,
        help: frame.help,
        executed_sequence: frame.executed_sequence,
        executed_at_us: frame.executed_at_us,
        episode_return: if frame.episode_return.is_finite() {
            frame.episode_return
        } else {
            0.0
        },
        received_at_ms: crate::clock::now_ms(),
    })
}
