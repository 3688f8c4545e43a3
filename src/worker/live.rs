//! A live worker's side of `Rollouts.Live`: the control stream kept open (and opened again
//! after it drops), the newest frame sent up at the run's rate, and who acts at each step.
//!
//! At every step of a live episode the worker asks [`LiveLink::decide`]:
//!
//! | the worker is | and | it |
//! | --- | --- | --- |
//! | held by a person | whose newest action is fresh | executes that action, labeled with it |
//! | held | whose action is late (older than `late_after_ms`) | holds it (executes it again) or pauses, as `late_action` says; before the first action it executes the learner's proposal under hold, unlabeled |
//! | not held | the learner is surer than `help_uncertainty` | lets the learner act (unaggregated, as HG-DAgger's learner steps) |
//! | not held | the learner is less sure | asks for help and pauses, until a person takes over or `help_timeout_seconds` pass; then the learner drives, and asks again only once it has been sure |
//! | cut off from the server | | lets the learner act or pauses, as `control_lost` says |

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;

use super::connect::AuthChannel;
use crate::domain::{Action, ActionSpace};
use crate::proto as pb;
use crate::proto::rollouts_client::RolloutsClient;
use crate::server::convert::action_from_proto;

/// Who acts at a step.
#[derive(Debug, Clone, PartialEq)]
pub enum Actor {
    /// The learner's proposal executes; the step is not aggregated.
    Learner,
    /// The person's action executes and labels the step.
    Person {
        segment: u64,
        action: Action,
        /// Control passed to the person at this step.
        takeover: bool,
    },
    /// No step now (paused: a late action, help asked for, the control stream lost).
    Wait { help: bool },
}

#[derive(Debug, Default)]
struct Control {
    connected: bool,
    /// The segment held, and whether a step of it has executed yet.
    segment: Option<(u64, bool)>,
    /// The newest action: its sequence, the action, when it arrived.
    newest: Option<(u64, Action, Instant)>,
    /// The newest sequence executed, and when (µs since the epoch).
    executed: (u64, i64),
}

/// The control stream of one live worker.
pub struct LiveLink {
    control: Arc<Mutex<Control>>,
    frames: watch::Sender<Option<pb::LiveFrame>>,
    settings: pb::LiveSettings,
    /// Since when the worker has asked for help, and whether its ask timed out.
    help_since: Option<Instant>,
    help_expired: bool,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for LiveLink {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl LiveLink {
    /// Opens the control stream of `session_id` and keeps it open in the background.
    pub async fn open(
        channel: AuthChannel,
        session_id: String,
        worker: String,
        space: ActionSpace,
    ) -> anyhow::Result<LiveLink> {
        let control = Arc::new(Mutex::new(Control::default()));
        let (frames, frames_rx) = watch::channel(None);
        let (settings_tx, mut settings_rx) = watch::channel(None);
        let task = tokio::spawn(keep_open(
            RolloutsClient::new(channel),
            session_id,
            worker,
            space,
            control.clone(),
            frames_rx,
            settings_tx,
        ));
        // The first settings, or the reason the stream could not open.
        let settings = tokio::time::timeout(Duration::from_secs(30), async {
            loop {
                if let Some(settings) = *settings_rx.borrow_and_update() {
                    return Ok(settings);
                }
                if settings_rx.changed().await.is_err() {
                    return Err(anyhow::anyhow!("the live control stream did not open"));
                }
            }
        })
        .await
        .map_err(|_| anyhow::anyhow!("the live control stream did not open in 30 s"))??;
        Ok(LiveLink {
            control,
            frames,
            settings,
            help_since: None,
            help_expired: false,
            task,
        })
    }

    fn control(&self) -> MutexGuard<'_, Control> {
        self.control.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The time between steps: 1 / frames_per_second.
    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / f64::from(self.settings.frames_per_second.max(1)))
    }

    /// Who acts at this step, given the learner's proposal and uncertainty.
    pub fn decide(&mut self, learner: &Action, uncertainty: f64) -> Actor {
        let late_after = Duration::from_millis(u64::from(self.settings.late_after_ms));
        let pause_when_late = self.settings.late_action == pb::LateAction::Pause as i32;
        let mut control = self.control.lock().unwrap_or_else(|p| p.into_inner());
        if !control.connected {
            return if self.settings.control_lost == pb::ControlLost::Pause as i32 {
                Actor::Wait { help: false }
            } else {
                Actor::Learner
            };
        }
        if let Some((segment, started)) = control.segment {
            self.help_since = None;
            let Some((sequence, action, at)) = control.newest.clone() else {
                return if pause_when_late {
                    Actor::Wait { help: false }
                } else {
                    Actor::Learner
                };
            };
            if pause_when_late && at.elapsed() > late_after {
                return Actor::Wait { help: false };
            }
            control.segment = Some((segment, true));
            // When the action first executed: a held action executes again at every step.
            if control.executed.0 != sequence {
                control.executed = (sequence, now_us());
            }
            return Actor::Person {
                segment,
                action,
                takeover: !started,
            };
        }
        let _ = learner;
        let Some(threshold) = self.settings.help_uncertainty else {
            return Actor::Learner;
        };
        if uncertainty <= f64::from(threshold) {
            self.help_since = None;
            self.help_expired = false;
            return Actor::Learner;
        }
        if self.help_expired {
            return Actor::Learner;
        }
        let since = *self.help_since.get_or_insert_with(Instant::now);
        if since.elapsed() > Duration::from_secs(u64::from(self.settings.help_timeout_seconds)) {
            self.help_since = None;
            self.help_expired = true;
            return Actor::Learner;
        }
        Actor::Wait { help: true }
    }

    /// Sends the worker's newest state up (the stream sends the newest whenever it can).
    pub fn send_frame(&self, mut frame: pb::LiveFrame) {
        let (sequence, at) = self.control().executed;
        frame.executed_sequence = sequence;
        frame.executed_at_us = at;
        frame.captured_at_ms = crate::clock::now_ms();
        self.frames.send_replace(Some(frame));
    }
}

pub fn now_us() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as i64)
        .unwrap_or(0)
}

/// Opens the stream, serves it until it drops, and opens it again, with backoff.
async fn keep_open(
    mut client: RolloutsClient<AuthChannel>,
    session_id: String,
    worker: String,
    space: ActionSpace,
    control: Arc<Mutex<Control>>,
    frames: watch::Receiver<Option<pb::LiveFrame>>,
    settings: watch::Sender<Option<pb::LiveSettings>>,
) {
    let mut delay = Duration::from_millis(100);
    loop {
        let outcome = serve_once(
            &mut client,
            &session_id,
            &worker,
            &space,
            &control,
            frames.clone(),
            &settings,
        )
        .await;
        {
            let mut c = control.lock().unwrap_or_else(|p| p.into_inner());
            c.connected = false;
            c.segment = None;
            c.newest = None;
        }
        match outcome {
            Ok(()) => delay = Duration::from_millis(100),
            Err(status) => {
                tracing::warn!(%status, "the live control stream dropped; opening it again");
            }
        }
        tokio::time::sleep(delay).await;
        delay = (delay * 2).min(Duration::from_secs(2));
    }
}

async fn serve_once(
    client: &mut RolloutsClient<AuthChannel>,
    session_id: &str,
    worker: &str,
    space: &ActionSpace,
    control: &Mutex<Control>,
    mut frames: watch::Receiver<Option<pb::LiveFrame>>,
    settings: &watch::Sender<Option<pb::LiveSettings>>,
) -> Result<(), tonic::Status> {
    let (tx, rx) = mpsc::channel(4);
    let hello = pb::LiveUpdate {
        update: Some(pb::live_update::Update::Hello(pb::LiveHello {
            session_id: session_id.to_string(),
            worker: worker.to_string(),
        })),
    };
    let _ = tx.send(hello).await;
    let forward = tokio::spawn(async move {
        while frames.changed().await.is_ok() {
            let frame = frames.borrow_and_update().clone();
            if let Some(frame) = frame {
                let update = pb::LiveUpdate {
                    update: Some(pb::live_update::Update::Frame(frame)),
                };
                if tx.send(update).await.is_err() {
                    break;
                }
            }
        }
    });
    let _abort = AbortOnDrop(forward);
    let mut inbound = client.live(ReceiverStream::new(rx)).await?.into_inner();
    while let Some(message) = inbound.message().await? {
        use pb::live_control::Control as C;
        let mut c = control.lock().unwrap_or_else(|p| p.into_inner());
        match message.control {
            Some(C::Settings(s)) => {
                c.connected = true;
                settings.send_replace(Some(s));
            }
            Some(C::TakenOver(taken)) => {
                tracing::info!(labeler = %taken.labeler, segment = taken.segment, "a person took over");
                c.segment = Some((taken.segment, false));
                c.newest = None;
                c.executed = (0, 0);
            }
            Some(C::Action(act)) => {
                let current = c.segment.map(|s| s.0);
                let newer = c.newest.as_ref().is_none_or(|n| act.sequence > n.0);
                if current == Some(act.segment) && newer {
                    if let Some(action) = act.action.as_ref() {
                        match action_from_proto(action, space) {
                            Ok(action) => c.newest = Some((act.sequence, action, Instant::now())),
                            Err(err) => {
                                tracing::warn!(%err, "the server sent an action outside the space")
                            }
                        }
                    }
                }
            }
            Some(C::Released(released)) => {
                tracing::info!(reason = %released.reason, segment = released.segment, "the person let go");
                if c.segment.map(|s| s.0) == Some(released.segment) {
                    c.segment = None;
                    c.newest = None;
                }
            }
            None => {}
        }
    }
    Ok(())
}

struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}
