//! People take over live workers: HG-DAgger with a person for its gate.
//!
//! A live worker (a run with `RunSpec.live`) holds a control stream open (`Rollouts.Live`),
//! registered here with [`Live::connect_worker`]; it sends its newest frame, the learner's
//! proposal and uncertainty ([`Live::worker_frame`]). People watch the run's workers from a
//! console (the `/live` page, [`Live::open_console`]), take one over ([`Live::take_over`]),
//! drive it ([`Live::act`]: each action goes down the worker's control stream at once) and
//! let it go ([`Live::release`]). Every takeover is a segment (`takeovers`, opened before the
//! worker is told): the steps the person drove come back on the step stream with the
//! segment's id and the person's action as `expert_label`, and [`Live::steps_committed`]
//! records their range on the segment after their commit.
//!
//! The rules a user relies on:
//! - one person holds a worker at a time: a takeover of a held worker is a conflict naming
//!   the holder, decided under one lock;
//! - a takeover ends when its person releases it, when their console goes away (the
//!   console's guard is dropped with its connection) or when the worker's control stream
//!   ends; and at shutdown every holder is released before the streams close;
//! - workers that ask for help wait in the run's help queue, the most uncertain first; the
//!   top request is offered to the first free console, the next to the next.
//!
//! The component owns `takeovers` and `live_totals`. What it holds in memory (who is
//! connected, who holds what, the newest frames) is per replica: a worker and the consoles
//! that drive it meet on the replica the worker's control stream reached.

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::{mpsc, watch};

use super::core::Core;
use super::ingest::Session;
use super::runs::Runs;
use crate::domain::error::clip;
use crate::domain::{Action, ApiError, FieldError, Frame, LiveSpec};
use crate::store::{Driven, Store, TakeoverRow};

/// What the server tells a live worker, in order, on its control stream.
#[derive(Debug, Clone, PartialEq)]
pub enum Control {
    /// A person holds the worker from its next step: the steps they drive carry `segment`.
    TakenOver { segment: u64, labeler: String },
    /// The person's newest action.
    Act {
        segment: u64,
        sequence: u64,
        action: Action,
        pressed_at_us: i64,
    },
    /// The person let go: the learner drives from the next step.
    Released { segment: u64, reason: &'static str },
}

/// A live worker's newest state, as it sent it.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveFrame {
    pub episode: u64,
    pub t: u32,
    pub frame: Option<Frame>,
    pub observation: Vec<f32>,
    pub learner_action: Option<Action>,
    pub uncertainty: f32,
    pub captured_at_ms: i64,
    pub help: bool,
    pub executed_sequence: u64,
    pub executed_at_us: i64,
    pub episode_return: f64,
    /// When the server received it (ms since the epoch).
    pub received_at_ms: i64,
}

/// Who holds a worker.
#[derive(Debug, Clone, PartialEq)]
pub struct Hold {
    pub console: u64,
    pub labeler: String,
    /// 0 while the segment is being opened.
    pub segment: u64,
    pub since_ms: i64,
    /// The newest action's sequence.
    pub sequence: u64,
}

/// One worker as a console shows it.
#[derive(Debug, Clone)]
pub struct WorkerView {
    pub session_id: String,
    pub name: String,
    pub frame: Option<Arc<LiveFrame>>,
    /// Frames received so far: a console sends a tile again only when this moved.
    pub frames: u64,
    pub holder: Option<Hold>,
    /// Since when the worker has asked for help (while nobody holds it).
    pub help_since_ms: Option<i64>,
}

/// A run's live workers and consoles, now.
#[derive(Debug, Clone, Default)]
pub struct LiveView {
    pub workers: Vec<WorkerView>,
    /// Consoles open on the run: id and person.
    pub consoles: Vec<(u64, String)>,
    /// Workers asking for help that nobody holds, the most uncertain first (session ids).
    pub help_queue: Vec<String>,
    /// Each free console's offer: the help request it is the first to be offered.
    pub offers: Vec<(u64, String)>,
}

/// The people's figures of a run (the dashboard's): time in control, takeovers, and return
/// on human effort.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LiveStats {
    pub people: Vec<PersonStats>,
    pub takeovers: u64,
    /// Takeovers started in the last hour.
    pub takeovers_last_hour: u64,
    /// Time people held workers, in seconds (open segments count up to now).
    pub human_seconds: f64,
    /// Steps people drove.
    pub driven_steps: u64,
    /// Every live step committed, and the fleet's reward summed over them.
    pub fleet_steps: u64,
    pub fleet_reward: f64,
    /// Fleet-DAgger's return on human effort: the fleet's reward per unit of human time,
    /// Σ r / (1 + human minutes) (the 1 keeps a fleet nobody helped finite).
    pub return_on_human_effort: f64,
    /// Live workers connected now, and how many a person holds.
    pub workers: usize,
    pub held: usize,
    pub asking_for_help: usize,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PersonStats {
    pub labeler: String,
    pub takeovers: u64,
    pub seconds_in_control: f64,
    pub driven_steps: u64,
}

struct LiveWorker {
    name: String,
    /// Which registration of the session this is (a reconnect replaces the one before).
    connection: u64,
    control: mpsc::UnboundedSender<Control>,
    newest: Option<Arc<LiveFrame>>,
    frames: u64,
    holder: Option<Hold>,
    help_since_ms: Option<i64>,
}

struct LiveRun {
    key: i64,
    workers: BTreeMap<String, LiveWorker>,
    consoles: BTreeMap<u64, String>,
    changed: watch::Sender<u64>,
}

impl LiveRun {
    fn touch(&self) {
        self.changed.send_modify(|n| *n += 1);
    }
}

/// The live workers and the people driving them.
pub struct Live {
    core: Arc<Core>,
    store: Store,
    runs: Arc<Runs>,
    fleet: Mutex<HashMap<String, LiveRun>>,
    next_id: AtomicU64,
}

/// A segment to close in the store, after the lock is let go.
type Ended = Vec<(u64, &'static str)>;

impl Live {
    pub(super) fn new(core: Arc<Core>, store: Store, runs: Arc<Runs>) -> Self {
        Live {
            core,
            store,
            runs,
            fleet: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(1),
        }
    }

    fn fleet(&self) -> MutexGuard<'_, HashMap<String, LiveRun>> {
        self.fleet.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Ends the segments a previous process left open: on one SQLite server none of them can
    /// still be held (PostgreSQL replicas end their own at shutdown).
    pub(super) async fn end_left_open(&self) -> Result<u64, ApiError> {
        if self.store.is_shared() {
            return Ok(0);
        }
        Ok(self
            .store
            .end_open_takeovers(self.core.clock.now_ms(), "server restarted")
            .await?)
    }

    /// The run's live spec, or why it has none.
    fn live_spec(&self, run_id: &str) -> Result<(i64, LiveSpec), ApiError> {
        let run = self.runs.run(run_id)?;
        match run.spec.live {
            Some(live) => Ok((run.key, live)),
            None => Err(ApiError::FailedPrecondition(format!(
                "run {} is not live: create it with a `live` spec (algorithm hg_dagger) for people to take its workers over",
                clip(run_id)
            ))),
        }
    }

    fn entry<'a>(
        fleet: &'a mut HashMap<String, LiveRun>,
        run_id: &str,
        key: i64,
    ) -> &'a mut LiveRun {
        fleet.entry(run_id.to_string()).or_insert_with(|| LiveRun {
            key,
            workers: BTreeMap::new(),
            consoles: BTreeMap::new(),
            changed: watch::channel(0).0,
        })
    }

    /// Registers a worker's control stream; the worker is live until the link drops.
    pub fn connect_worker(
        self: &Arc<Self>,
        session: &Session,
        name: &str,
    ) -> Result<(WorkerLink, mpsc::UnboundedReceiver<Control>, LiveSpec), ApiError> {
        let (key, spec) = self.live_spec(&session.run.id)?;
        let (tx, rx) = mpsc::unbounded_channel();
        let connection = self.next_id.fetch_add(1, Ordering::Relaxed);
        let name = if name.is_empty() {
            session.id.clone()
        } else {
            name.chars().take(64).collect()
        };
        let ended = {
            let mut fleet = self.fleet();
            let run = Self::entry(&mut fleet, &session.run.id, key);
            let before = run.workers.insert(
                session.id.clone(),
                LiveWorker {
                    name,
                    connection,
                    control: tx,
                    newest: None,
                    frames: 0,
                    holder: None,
                    help_since_ms: None,
                },
            );
            run.touch();
            before
                .and_then(|w| w.holder)
                .map(|h| (h.segment, "control stream ended"))
        };
        self.close_segments(ended.into_iter().collect());
        Ok((
            WorkerLink {
                live: self.clone(),
                run_id: session.run.id.clone(),
                session_id: session.id.clone(),
                connection,
            },
            rx,
            spec,
        ))
    }

    /// Takes in a worker's newest frame.
    pub fn worker_frame(&self, link: &WorkerLink, frame: LiveFrame) {
        let mut fleet = self.fleet();
        let Some(run) = fleet.get_mut(&link.run_id) else {
            return;
        };
        let Some(worker) = run.workers.get_mut(&link.session_id) else {
            return;
        };
        if worker.connection != link.connection {
            return;
        }
        worker.help_since_ms = match (frame.help && worker.holder.is_none(), worker.help_since_ms) {
            (true, Some(since)) => Some(since),
            (true, None) => Some(frame.received_at_ms),
            (false, _) => None,
        };
        worker.newest = Some(Arc::new(frame));
        worker.frames += 1;
        run.touch();
    }

    /// Opens a console for `labeler` on the run: what it shows, and what it holds until it
    /// is dropped.
    pub fn open_console(
        self: &Arc<Self>,
        run_id: &str,
        labeler: &str,
    ) -> Result<Console, ApiError> {
        crate::domain::labeling::check_labeler(labeler)?;
        let (key, _) = self.live_spec(run_id)?;
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let changed = {
            let mut fleet = self.fleet();
            let run = Self::entry(&mut fleet, run_id, key);
            run.consoles.insert(id, labeler.to_string());
            run.touch();
            run.changed.subscribe()
        };
        Ok(Console {
            live: self.clone(),
            run_id: run_id.to_string(),
            id,
            labeler: labeler.to_string(),
            changed,
        })
    }

    /// Gives `session`'s worker to `console`'s person, unless someone holds it: the segment
    /// is opened, then the worker told. CONFLICT naming the holder otherwise.
    pub async fn take_over(
        &self,
        run_id: &str,
        console: u64,
        session_id: &str,
    ) -> Result<u64, ApiError> {
        let now = self.core.clock.now_ms();
        let (key, labeler, name, help_wait) = {
            let mut fleet = self.fleet();
            let run = fleet.get_mut(run_id).ok_or_else(|| {
                ApiError::NotFound(format!("run {} has no live workers", clip(run_id)))
            })?;
            let key = run.key;
            let labeler = run
                .consoles
                .get(&console)
                .cloned()
                .ok_or_else(|| no_console(console))?;
            let worker = run
                .workers
                .get_mut(session_id)
                .ok_or_else(|| no_worker(session_id))?;
            if let Some(hold) = &worker.holder {
                return Err(if hold.console == console {
                    ApiError::Conflict(format!("worker: you hold {} already", worker.name))
                } else {
                    ApiError::Conflict(format!(
                        "worker: {} holds {}; two people never drive one worker",
                        hold.labeler, worker.name
                    ))
                });
            }
            worker.holder = Some(Hold {
                console,
                labeler: labeler.clone(),
                segment: 0,
                since_ms: now,
                sequence: 0,
            });
            let help_wait = worker.help_since_ms.take().map(|since| now - since);
            let name = worker.name.clone();
            run.touch();
            (key, labeler, name, help_wait)
        };
        let opened = self
            .store
            .start_takeover(key, session_id, &name, &labeler, now, help_wait)
            .await;
        let mut fleet = self.fleet();
        let worker = fleet
            .get_mut(run_id)
            .and_then(|run| run.workers.get_mut(session_id));
        let held = worker.and_then(|w| {
            w.holder
                .as_mut()
                .filter(|h| h.console == console && h.segment == 0)
                .map(|h| (h, w.control.clone()))
        });
        let segment = match (opened, held) {
            (Ok(segment), Some((hold, control))) => {
                hold.segment = segment;
                let _ = control.send(Control::TakenOver {
                    segment,
                    labeler: labeler.clone(),
                });
                segment
            }
            (Ok(segment), None) => {
                // The worker or the console went away meanwhile.
                drop(fleet);
                self.close_segments(vec![(segment, "worker went away")]);
                return Err(no_worker(session_id));
            }
            (Err(err), held) => {
                if held.is_some() {
                    if let Some(w) = fleet
                        .get_mut(run_id)
                        .and_then(|r| r.workers.get_mut(session_id))
                    {
                        w.holder = None;
                    }
                }
                return Err(err.into());
            }
        };
        if let Some(run) = fleet.get(run_id) {
            run.touch();
        }
        tracing::info!(run = run_id, worker = %name, %labeler, segment, "taken over");
        Ok(segment)
    }

    /// Sends the person's newest action to the worker they hold; its sequence.
    pub fn act(
        &self,
        run_id: &str,
        console: u64,
        session_id: &str,
        action: Action,
        pressed_at_us: i64,
    ) -> Result<u64, ApiError> {
        let run = self.runs.run(run_id)?;
        run.spec
            .action_space
            .check(&action)
            .map_err(|e| ApiError::InvalidArgument(FieldError::new("action", e.to_string())))?;
        let mut fleet = self.fleet();
        let worker = fleet
            .get_mut(run_id)
            .and_then(|r| r.workers.get_mut(session_id))
            .ok_or_else(|| no_worker(session_id))?;
        let hold = worker
            .holder
            .as_mut()
            .filter(|h| h.console == console && h.segment != 0)
            .ok_or_else(|| {
                ApiError::Conflict(format!(
                    "worker: this console does not hold {}; take it over first",
                    worker.name
                ))
            })?;
        hold.sequence += 1;
        let sequence = hold.sequence;
        let _ = worker.control.send(Control::Act {
            segment: hold.segment,
            sequence,
            action,
            pressed_at_us,
        });
        Ok(sequence)
    }

    /// Lets go of a worker the console holds.
    pub fn release(&self, run_id: &str, console: u64, session_id: &str) -> Result<u64, ApiError> {
        let ended = {
            let mut fleet = self.fleet();
            let run = fleet.get_mut(run_id).ok_or_else(|| no_worker(session_id))?;
            let worker = run
                .workers
                .get_mut(session_id)
                .ok_or_else(|| no_worker(session_id))?;
            if worker.holder.as_ref().is_none_or(|h| h.console != console) {
                return Err(ApiError::Conflict(format!(
                    "worker: this console does not hold {}",
                    worker.name
                )));
            }
            let ended = release_worker(worker, "released");
            run.touch();
            ended
        };
        let segment = ended.first().map_or(0, |e| e.0);
        self.close_segments(ended);
        Ok(segment)
    }

    /// Releases every worker a console holds (it closed).
    fn close_console(&self, run_id: &str, console: u64) {
        let ended = {
            let mut fleet = self.fleet();
            let Some(run) = fleet.get_mut(run_id) else {
                return;
            };
            run.consoles.remove(&console);
            let mut ended = Ended::new();
            for worker in run.workers.values_mut() {
                if worker.holder.as_ref().is_some_and(|h| h.console == console) {
                    ended.extend(release_worker(worker, "console closed"));
                }
            }
            run.touch();
            ended
        };
        self.close_segments(ended);
    }

    /// A worker's control stream ended: it is no longer live, and its holder lets go.
    fn disconnect_worker(&self, link: &WorkerLink, reason: &'static str) {
        let ended = {
            let mut fleet = self.fleet();
            let Some(run) = fleet.get_mut(&link.run_id) else {
                return;
            };
            let ours = run
                .workers
                .get(&link.session_id)
                .is_some_and(|w| w.connection == link.connection);
            if !ours {
                return;
            }
            let mut worker = run.workers.remove(&link.session_id);
            run.touch();
            worker
                .as_mut()
                .map(|w| release_worker(w, reason))
                .unwrap_or_default()
        };
        self.close_segments(ended);
    }

    /// Ends every takeover on this replica (the server shuts down): each worker is told
    /// before its stream closes, and the segments are closed in the store.
    pub async fn end_all(&self, reason: &'static str) {
        let ended: Ended = {
            let mut fleet = self.fleet();
            let mut ended = Ended::new();
            for run in fleet.values_mut() {
                for worker in run.workers.values_mut() {
                    ended.extend(release_worker(worker, reason));
                }
                run.touch();
            }
            ended
        };
        let now = self.core.clock.now_ms();
        for (segment, reason) in ended {
            if let Err(err) = self.store.end_takeover(segment, now, reason).await {
                tracing::warn!(segment, error = %err, "closing a takeover segment at shutdown failed");
            }
        }
    }

    /// Closes segments in the store, in the background (called where no await may be).
    fn close_segments(&self, ended: Ended) {
        if ended.is_empty() {
            return;
        }
        let store = self.store.clone();
        let now = self.core.clock.now_ms();
        tokio::spawn(async move {
            for (segment, reason) in ended {
                if segment == 0 {
                    continue;
                }
                if let Err(err) = store.end_takeover(segment, now, reason).await {
                    tracing::warn!(segment, error = %err, "closing a takeover segment failed");
                }
            }
        });
    }

    /// After a batch of a live run committed: its driven steps go to their segments, and
    /// every step's reward to the fleet's totals. `driven` is (segment, episode, t, reward) of
    /// each step a person drove, in order; `steps` and `reward` are the whole batch's.
    pub async fn steps_committed(
        &self,
        session: &Session,
        driven: &[(u64, u64, u32, f32)],
        steps: u64,
        reward: f64,
    ) -> Result<(), ApiError> {
        if session.run.spec.live.is_none() {
            return Ok(());
        }
        let mut by_segment: BTreeMap<u64, Driven> = BTreeMap::new();
        for &(segment, episode, t, r) in driven {
            by_segment
                .entry(segment)
                .and_modify(|d| {
                    d.last = (episode, t);
                    d.steps += 1;
                    d.reward += f64::from(r);
                })
                .or_insert(Driven {
                    first: (episode, t),
                    last: (episode, t),
                    steps: 1,
                    reward: f64::from(r),
                });
        }
        for (segment, d) in by_segment {
            self.store.record_driven(segment, &session.id, d).await?;
        }
        if steps > 0 {
            self.store
                .add_live_totals(session.run.key, steps, reward)
                .await?;
        }
        Ok(())
    }

    /// The run's live workers and consoles now.
    pub fn view(&self, run_id: &str) -> LiveView {
        let fleet = self.fleet();
        let Some(run) = fleet.get(run_id) else {
            return LiveView::default();
        };
        view_of(run)
    }

    /// The run's takeover segments, oldest first.
    pub async fn takeovers(&self, run_id: &str) -> Result<Vec<TakeoverRow>, ApiError> {
        let run = self.runs.run(run_id)?;
        Ok(self.store.takeovers(run.key).await?)
    }

    /// The people's figures of the run.
    pub async fn stats(&self, run_id: &str) -> Result<LiveStats, ApiError> {
        let run = self.runs.run(run_id)?;
        let rows = self.store.takeovers(run.key).await?;
        let (fleet_steps, fleet_reward) = self.store.live_totals(run.key).await?;
        let now = self.core.clock.now_ms();
        let mut people: BTreeMap<String, PersonStats> = BTreeMap::new();
        for row in &rows {
            let ms = row.ended_at_ms.unwrap_or(now) - row.started_at_ms;
            let person = people
                .entry(row.labeler.clone())
                .or_insert_with(|| PersonStats {
                    labeler: row.labeler.clone(),
                    takeovers: 0,
                    seconds_in_control: 0.0,
                    driven_steps: 0,
                });
            person.takeovers += 1;
            person.seconds_in_control += ms.max(0) as f64 / 1000.0;
            person.driven_steps += row.steps;
        }
        let human_seconds: f64 = people.values().map(|p| p.seconds_in_control).sum();
        let view = self.view(run_id);
        Ok(LiveStats {
            takeovers: rows.len() as u64,
            takeovers_last_hour: rows
                .iter()
                .filter(|r| now - r.started_at_ms <= 3_600_000)
                .count() as u64,
            human_seconds,
            driven_steps: rows.iter().map(|r| r.steps).sum(),
            fleet_steps,
            fleet_reward,
            return_on_human_effort: fleet_reward / (1.0 + human_seconds / 60.0),
            workers: view.workers.len(),
            held: view.workers.iter().filter(|w| w.holder.is_some()).count(),
            asking_for_help: view.help_queue.len(),
            people: people.into_values().collect(),
        })
    }
}

/// Takes a worker's holder away and tells the worker; the segment to close.
fn release_worker(worker: &mut LiveWorker, reason: &'static str) -> Ended {
    match worker.holder.take() {
        Some(hold) => {
            if hold.segment != 0 {
                let _ = worker.control.send(Control::Released {
                    segment: hold.segment,
                    reason,
                });
            }
            vec![(hold.segment, reason)]
        }
        None => Vec::new(),
    }
}

fn view_of(run: &LiveRun) -> LiveView {
    let workers: Vec<WorkerView> = run
        .workers
        .iter()
        .map(|(session_id, w)| WorkerView {
            session_id: session_id.clone(),
            name: w.name.clone(),
            frame: w.newest.clone(),
            frames: w.frames,
            holder: w.holder.clone(),
            help_since_ms: w.help_since_ms,
        })
        .collect();
    // Most uncertain first; equal ones, the longest waiting first.
    let mut asking: Vec<&WorkerView> = workers
        .iter()
        .filter(|w| w.holder.is_none() && w.help_since_ms.is_some())
        .collect();
    asking.sort_by(|a, b| {
        let u = |w: &WorkerView| w.frame.as_ref().map_or(0.0, |f| f.uncertainty);
        u(b).total_cmp(&u(a))
            .then(a.help_since_ms.cmp(&b.help_since_ms))
    });
    let help_queue: Vec<String> = asking.iter().map(|w| w.session_id.clone()).collect();
    let free = run.consoles.keys().filter(|&&c| {
        !workers
            .iter()
            .any(|w| w.holder.as_ref().is_some_and(|h| h.console == c))
    });
    let offers = free.copied().zip(help_queue.iter().cloned()).collect();
    LiveView {
        workers,
        consoles: run
            .consoles
            .iter()
            .map(|(&id, l)| (id, l.clone()))
            .collect(),
        help_queue,
        offers,
    }
}

fn no_worker(session_id: &str) -> ApiError {
    ApiError::NotFound(format!(
        "worker: no live worker {} on this run (it may have disconnected)",
        clip(session_id)
    ))
}

fn no_console(console: u64) -> ApiError {
    ApiError::NotFound(format!(
        "console: no open console {console} (open the console's stream first; it closes with its connection)"
    ))
}

/// A live worker's registration: dropped when its control stream ends, which ends its
/// takeover.
pub struct WorkerLink {
    live: Arc<Live>,
    pub run_id: String,
    pub session_id: String,
    connection: u64,
}

impl WorkerLink {
    pub fn live(&self) -> &Arc<Live> {
        &self.live
    }
}

impl Drop for WorkerLink {
    fn drop(&mut self) {
        self.live.disconnect_worker(self, "control stream ended");
    }
}

/// A person's console on a run: what they hold is released when it is dropped (their page
/// closed, or its connection dropped).
pub struct Console {
    live: Arc<Live>,
    pub run_id: String,
    pub id: u64,
    pub labeler: String,
    changed: watch::Receiver<u64>,
}

impl Console {
    /// Waits until something on the run changed since the last call (or `timeout` passes),
    /// then returns the view.
    pub async fn next_view(&mut self, timeout: std::time::Duration) -> LiveView {
        let _ = tokio::time::timeout(timeout, self.changed.changed()).await;
        self.changed.borrow_and_update();
        self.live.view(&self.run_id)
    }
}

impl Drop for Console {
    fn drop(&mut self) {
        self.live.close_console(&self.run_id, self.id);
        tracing::info!(run = %self.run_id, console = self.id, labeler = %self.labeler, "console closed");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn worker(uncertainty: f32, help_since: Option<i64>, console: Option<u64>) -> LiveWorker {
        LiveWorker {
            name: "w".into(),
            connection: 1,
            control: mpsc::unbounded_channel().0,
            newest: Some(Arc::new(LiveFrame {
                episode: 1,
                t: 0,
                frame: None,
                observation: Vec::new(),
                learner_action: None,
                uncertainty,
                captured_at_ms: 0,
                help: help_since.is_some(),
                executed_sequence: 0,
                executed_at_us: 0,
                episode_return: 0.0,
                received_at_ms: 0,
            })),
            frames: 1,
            holder: console.map(|console| Hold {
                console,
                labeler: "p".into(),
                segment: 9,
                since_ms: 0,
                sequence: 0,
            }),
            help_since_ms: help_since,
        }
    }

    #[test]
    fn help_goes_to_the_most_uncertain_worker_first_one_per_free_console() {
        let mut run = LiveRun {
            key: 1,
            workers: BTreeMap::new(),
            consoles: BTreeMap::new(),
            changed: watch::channel(0).0,
        };
        run.workers.insert("a".into(), worker(0.6, Some(10), None));
        run.workers.insert("b".into(), worker(0.9, Some(20), None));
        run.workers.insert("c".into(), worker(0.95, None, None));
        run.workers
            .insert("d".into(), worker(0.7, Some(5), Some(1)));
        run.workers.insert("e".into(), worker(0.6, Some(5), None));
        for (id, who) in [(1, "held-one"), (2, "free"), (3, "free too")] {
            run.consoles.insert(id, who.into());
        }
        let view = view_of(&run);
        // c does not ask, d is held; a and e tie on uncertainty, e has waited longer.
        assert_eq!(view.help_queue, ["b", "e", "a"]);
        assert_eq!(view.offers, [(2, "b".to_string()), (3, "e".to_string())]);
    }
}
