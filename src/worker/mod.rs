//! `apprentice worker`: rollout workers that drive a built-in simulator for a run.
//!
//! Each worker opens a session, then runs episodes of the run's rollout policy: for DAgger the
//! β-mixture πᵢ = βᵢπ* + (1 − βᵢ)π̂ᵢ, where at every step the learner proposes an action, the
//! local expert labels the state, and a coin with probability βᵢ picks which of the two is
//! executed; for the other algorithms the [`Gate`] of `algo::rollout` decides who acts and
//! which steps are aggregated. Steps go to the server in batches
//! through the [`uplink::Uplink`], which survives reconnects. When an ack names a newer policy
//! version the worker fetches it and starts a fresh episode under it; when the iteration's
//! quota is met it waits on `WatchPolicy` for the next version; it stops when the run completes
//! or is cancelled (`BatchAck.run_cancelled`, or `WatchPolicy` ending).
//!
//! It rolls out no more than the iteration still takes ([`Credit`], from `wants` in the
//! session and every ack, less what it has sent since): under a step quota it sends its last
//! batch the moment the steps wanted are out, mid-episode; under an episode quota it starts an
//! episode only while more are wanted than are finished or under way anywhere, and otherwise
//! waits for the next version, for at most [`STALL`] (a worker that died mid-episode must not
//! hold the others back forever).
//!
//! For a run whose validation comes from the workers (`validation.source = workers` on a
//! built-in environment), the first worker of a `run_workers` call also scores each new
//! version: before it collects under a version (and once more after the run completes, for
//! the last one) it runs the spec's `evaluation_episodes` β = 0 episodes on the evaluation
//! seeds the server itself would use and reports them with `Rollouts.ReportEvaluation`, and
//! then the episodes the race for the best version asks for (`evaluation_requests` in the
//! report's answer and the acks), so its best version is the one the server would choose.

mod acting;
mod connect;
mod credit;
pub mod live;
pub mod servers;
mod tls;
pub mod uplink;

use crate::domain::frame::{encode_png, MediaType};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio_util::sync::CancellationToken;

use rand::Rng;

use crate::algo::evaluate::{evaluation_seed, run_episode};
use crate::algo::rollout::{Gate, Signals};
use crate::domain::{Algorithm, EnvSpec, EvaluationSource, RunSpec};
use crate::envs::Env;
use crate::learn::model::{ActContext, Policy};
use crate::proto as pb;
use crate::proto::policies_client::PoliciesClient;
use crate::proto::rollouts_client::RolloutsClient;
use crate::server::convert::action_to_proto;
use crate::server::MAX_MESSAGE_BYTES;
use acting::{fetch_policy, observe_acks, open_with_retry, wait_for_next_version, Acting};
use credit::Credit;
use uplink::Uplink;

pub use connect::{channel, tls_channel, AuthChannel, BearerToken};
pub use tls::{explain as explain_tls, ClientTls};

/// Steps per batch by default: a few hundred keeps both the per-batch overhead and the loss
/// window small.
pub const DEFAULT_BATCH_STEPS: usize = 256;

/// How long a worker told that no more episodes are wanted (those under way elsewhere are
/// enough) waits for the next version before it rolls one out anyway.
pub const STALL: Duration = Duration::from_secs(10);

#[derive(Debug, Clone)]
pub struct WorkerOptions {
    /// The gRPC endpoint, e.g. `http://127.0.0.1:50051`.
    pub server: String,
    pub run_id: String,
    /// Overrides the run's built-in environment (its name must match the run's dimensions).
    pub env: Option<EnvSpec>,
    pub workers: usize,
    pub batch_steps: usize,
    /// Prefix of the worker names reported to the server.
    pub name: String,
    /// The bearer token of a worker (or admin) role, when the server requires one.
    pub token: Option<String>,
    /// The CA file and client certificate for `https://` servers.
    pub tls: ClientTls,
}

/// Counters shared by the workers of one `run_workers` call.
#[derive(Debug, Default)]
pub struct WorkerStats {
    pub steps: AtomicU64,
    pub episodes: AtomicU64,
    pub resent_batches: AtomicU64,
    pub reconnects: AtomicU64,
}

/// Runs `options.workers` workers until the run completes or `shutdown` fires.
pub async fn run_workers(
    options: WorkerOptions,
    shutdown: CancellationToken,
    stats: Arc<WorkerStats>,
) -> anyhow::Result<()> {
    let channel = tls_channel(&options.server, options.token.as_deref(), &options.tls)?;
    let mut tasks = tokio::task::JoinSet::new();
    for index in 0..options.workers.max(1) {
        let (options, channel, shutdown, stats) = (
            options.clone(),
            channel.clone(),
            shutdown.clone(),
            stats.clone(),
        );
        tasks.spawn(async move {
            tokio::select! {
                result = worker(index, options, channel, stats) => result,
                _ = shutdown.cancelled() => Ok(()),
            }
        });
    }
    let mut first_error = None;
    while let Some(joined) = tasks.join_next().await {
        let result = joined.context("a worker panicked").and_then(|r| r);
        if let Err(err) = result {
            tracing::error!(error = format!("{err:#}"), "worker failed");
            first_error.get_or_insert(err);
        }
    }
    first_error.map_or(Ok(()), Err)
}

/// One worker: episodes under the newest version it knows of until the run completes, waiting
/// for the next version whenever the iteration has its data.
async fn worker(
    index: usize,
    options: WorkerOptions,
    channel: AuthChannel,
    stats: Arc<WorkerStats>,
) -> anyhow::Result<()> {
    let mut session = Session::open(index, &options, channel, stats).await?;
    let mut episode: u64 = 0;
    while !session.acting.completed && !session.acting.cancelled {
        session.evaluate_new_version().await?;
        if !session.acting.collecting {
            wait_for_next_version(&mut session.policies, &session.run_id, &mut session.acting)
                .await?;
            session.acting.credit = Credit::full(&session.spec);
            continue;
        }
        if !session.acting.credit.episode_wanted() {
            // The episodes under way elsewhere are enough: wait for the next version, for a
            // while; then roll out anyway (the commit keeps whatever is not wanted aside).
            let waited = tokio::time::timeout(
                STALL,
                wait_for_next_version(&mut session.policies, &session.run_id, &mut session.acting),
            )
            .await;
            if let Ok(waited) = waited {
                waited?;
                session.acting.credit = Credit::full(&session.spec);
                continue;
            }
        }
        episode += 1;
        if session.live.is_some() {
            session.run_live_episode(episode).await?;
        } else {
            session.run_episode(episode).await?;
        }
    }
    if !session.acting.cancelled {
        session.evaluate_new_version().await?;
    }
    // The batches still in flight are acked before the worker stops, so every step it
    // counted is committed (the server takes steps of a completed run too).
    session.uplink.flush().await?;
    session.close(episode);
    Ok(())
}

/// One worker's session on its run: the simulator, the uplink, the version it acts with and
/// the gate deciding who acts.
struct Session {
    index: usize,
    /// The worker's name as the server knows it.
    name: String,
    run_id: String,
    batch_steps: usize,
    spec: RunSpec,
    env: Box<dyn Env>,
    policies: PoliciesClient<AuthChannel>,
    /// For evaluation reports (the uplink holds its own for the steps).
    rollouts: RolloutsClient<AuthChannel>,
    uplink: Uplink,
    acting: Acting,
    /// The newest version this worker has evaluated and reported (0: none).
    evaluated: u32,
    /// The episodes the race for the best version asked for in the latest ack.
    requested: Vec<pb::EvaluationRequest>,
    rng: ChaCha8Rng,
    /// Whether labels come from people or an expert service rather than the local expert.
    labels_later: bool,
    gate: Gate,
    /// The version the gate was made for.
    gate_version: u32,
    stats: Arc<WorkerStats>,
    /// A live run's control stream: people take the worker over through it.
    live: Option<live::LiveLink>,
}

impl Session {
    /// Opens a session on the run, builds its simulator, fetches the acting version and
    /// connects the uplink.
    async fn open(
        index: usize,
        options: &WorkerOptions,
        channel: AuthChannel,
        stats: Arc<WorkerStats>,
    ) -> anyhow::Result<Session> {
        let mut rollouts = RolloutsClient::new(channel.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let mut policies =
            PoliciesClient::new(channel.clone()).max_decoding_message_size(MAX_MESSAGE_BYTES);
        let name = format!("{}-{index}", options.name);
        let opened = open_with_retry(&mut rollouts, &options.run_id, &name).await?;
        let run = opened.run.context("the server sent no run")?;
        anyhow::ensure!(
            run.status != pb::RunStatus::Failed as i32,
            "run {} failed: {}",
            options.run_id,
            run.failed_reason
        );
        let spec = RunSpec::try_from(run.spec.context("the server sent no run spec")?)
            .map_err(|e| anyhow::anyhow!("the server's run spec is malformed: {e}"))?;
        let (env_spec, env) = simulator(options, &spec)?;
        let acting = Acting {
            version: opened.policy_version,
            beta: opened.beta,
            policy: fetch_policy(&mut policies, &options.run_id, opened.policy_version).await?,
            collecting: true,
            completed: run.status == pb::RunStatus::Completed as i32,
            cancelled: run.status == pb::RunStatus::Cancelled as i32,
            credit: opened
                .wants
                .as_ref()
                .map_or_else(|| Credit::full(&spec), |w| Credit::of(w, 0)),
        };
        let live = match spec.live {
            Some(_) => Some(
                live::LiveLink::open(
                    channel.clone(),
                    opened.session_id.clone(),
                    name.clone(),
                    spec.action_space.clone(),
                )
                .await?,
            ),
            None => None,
        };
        let mut uplink = Uplink::new(channel, options.run_id.clone(), opened.session_id.clone());
        uplink.connect().await?;
        let rng = ChaCha8Rng::seed_from_u64(spec.seed ^ (0xA5A5_0000 + index as u64));
        let labels_later = spec.labeling.labels_arrive_later();
        let gate = Gate::new(&spec, acting.version, acting.beta);
        let gate_version = acting.version;
        tracing::info!(worker = %name, session = %opened.session_id, env = env_spec.name, "worker started");
        Ok(Session {
            index,
            name,
            run_id: options.run_id.clone(),
            batch_steps: options.batch_steps,
            spec,
            env,
            policies,
            rollouts,
            uplink,
            acting,
            evaluated: 0,
            requested: opened.evaluation_requests.clone(),
            rng,
            labels_later,
            gate,
            gate_version,
            stats,
            live,
        })
    }

    /// Rolls out one episode under the acting version, sending its steps in batches; it ends
    /// early when a new version is out or the iteration has its data, and always committed.
    async fn run_episode(&mut self, episode: u64) -> anyhow::Result<()> {
        let episode_seed = self
            .spec
            .seed
            .wrapping_mul(0x2545_F491_4F6C_DD1D)
            .wrapping_add(((self.index as u64) << 40) + episode);
        let mut observation = self.env.reset(episode_seed);
        let mut batch = Vec::with_capacity(self.batch_steps);
        let version_at_start = self.acting.version;
        if self.gate_version != self.acting.version {
            self.gate = Gate::new(&self.spec, self.acting.version, self.acting.beta);
            self.gate_version = self.acting.version;
        }
        self.gate.start_episode();
        let horizon = self.env.horizon();
        for t in 0..horizon {
            let step = rollout_step(
                &self.spec,
                self.env.as_mut(),
                &self.acting,
                &mut self.gate,
                &mut self.rng,
                &observation,
                t,
                self.labels_later,
            );
            let transition = self.env.step(&step.executed);
            let done = transition.done || t + 1 == horizon || step.decision.last;
            let seen = std::mem::replace(&mut observation, transition.observation);
            let message =
                step.into_message(episode, t, seen, transition.reward, done, &self.acting);
            if counts(&message, self.labels_later) {
                if let Some(steps) = self.acting.credit.steps.as_mut() {
                    *steps -= 1;
                }
            }
            batch.push(message);
            let spent = self.acting.credit.steps_spent();
            if batch.len() >= self.batch_steps || done || spent {
                self.send(std::mem::take(&mut batch)).await?;
            }
            if done {
                break;
            }
            if self.acting.version != version_at_start
                || !self.acting.collecting
                || self.acting.credit.steps_spent()
            {
                // A new version is out, the iteration has its data, or the steps it still
                // wants are sent: this episode's remaining steps would be surplus.
                break;
            }
        }
        self.end_episode(batch, version_at_start).await
    }

    /// Ends an episode: sends what is left of it and waits until every batch is committed, so
    /// the server's quota sees whole episodes; takes in the acks, and fetches the version a
    /// new one replaced `version_at_start` with.
    async fn end_episode(
        &mut self,
        batch: Vec<pb::Step>,
        version_at_start: u32,
    ) -> anyhow::Result<()> {
        if !batch.is_empty() {
            self.send(batch).await?;
        }
        let acks = self.uplink.flush().await?;
        self.observe(&acks);
        self.stats.episodes.fetch_add(1, Ordering::Relaxed);
        if self.acting.version != version_at_start {
            self.acting.policy =
                fetch_policy(&mut self.policies, &self.run_id, self.acting.version).await?;
        }
        Ok(())
    }

    /// Rolls out one live episode at the run's frames per second: at each step the learner
    /// proposes, [`live::LiveLink::decide`] says who acts (the learner, the person holding
    /// the worker, or nobody for now), the frame goes up, and the step (when one is taken) is
    /// streamed: the person's with their action as its label and the takeover's segment, the
    /// learner's unaggregated, as HG-DAgger's are.
    async fn run_live_episode(&mut self, episode: u64) -> anyhow::Result<()> {
        let seed = self
            .spec
            .seed
            .wrapping_mul(0x2545_F491_4F6C_DD1D)
            .wrapping_add(((self.index as u64) << 40) + episode);
        let mut observation = self.env.reset(seed);
        let version_at_start = self.acting.version;
        let Some(link) = self.live.as_mut() else {
            return Ok(());
        };
        let mut ticks = tokio::time::interval(link.period());
        ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        // Batches of a second's steps: a committed step is never lost, and a person's
        // segment reaches the store within about a second.
        let batch_steps = (link.period().as_secs_f64().recip().ceil() as usize).clamp(1, 64);
        let mut batch = Vec::with_capacity(batch_steps);
        let (horizon, mut t, mut episode_return) = (self.env.horizon(), 0, 0.0);
        while t < horizon {
            ticks.tick().await;
            let context = ActContext {
                t,
                draw: self.rng.random(),
            };
            let learner_action = self.acting.policy.act(&observation, context);
            let uncertainty = self.acting.policy.uncertainty(&observation, context);
            let Some(link) = self.live.as_mut() else {
                break;
            };
            let actor = link.decide(&learner_action, uncertainty);
            let frame = self
                .env
                .render()
                .and_then(|(w, h, rgb)| encode_png(w, h, 3, &rgb))
                .map(|data| pb::Frame {
                    data,
                    media_type: MediaType::Png.as_str().into(),
                });
            link.send_frame(pb::LiveFrame {
                episode,
                t,
                frame,
                observation: observation.clone(),
                learner_action: Some(action_to_proto(&learner_action)),
                uncertainty: uncertainty as f32,
                help: actor == live::Actor::Wait { help: true },
                episode_return,
                ..Default::default()
            });
            let (executed, label, segment, takeover) = match actor {
                live::Actor::Wait { .. } => continue,
                live::Actor::Learner => (learner_action.clone(), None, 0, false),
                live::Actor::Person {
                    segment,
                    action,
                    takeover,
                } => (action.clone(), Some(action), segment, takeover),
            };
            let transition = self.env.step(&executed);
            episode_return += f64::from(transition.reward);
            let done = transition.done || t + 1 == horizon;
            let seen = std::mem::replace(&mut observation, transition.observation);
            if label.is_some() {
                if let Some(steps) = self.acting.credit.steps.as_mut() {
                    *steps = steps.saturating_sub(1);
                }
            }
            batch.push(pb::Step {
                episode,
                t,
                observation: seen,
                executed_action: Some(action_to_proto(&executed)),
                learner_action: Some(action_to_proto(&learner_action)),
                aggregate: label.is_none().then_some(false),
                expert_label: label.as_ref().map(action_to_proto),
                reward: transition.reward,
                done,
                policy_version: self.acting.version,
                beta: self.acting.beta,
                expert_executed: segment != 0,
                takeover,
                takeover_segment: segment,
                ..Default::default()
            });
            if batch.len() >= batch_steps || done {
                self.send(std::mem::take(&mut batch)).await?;
            }
            t += 1;
            if done || self.acting.version != version_at_start || !self.acting.collecting {
                break;
            }
        }
        self.end_episode(batch, version_at_start).await
    }

    /// Scores the acting version with the spec's evaluation episodes and reports them, if the
    /// run's validation comes from the workers, this is the first worker, and the version is a
    /// fitted one not yet reported; then runs the episodes the race for the best version asks
    /// for (in the report's answer, or in the acks since), until it asks for none.
    async fn evaluate_new_version(&mut self) -> anyhow::Result<()> {
        let wanted = self.spec.evaluation_episodes();
        let version = self.acting.version;
        if self.index != 0
            || self.spec.evaluation_source() != EvaluationSource::Workers
            || wanted == 0
        {
            return Ok(());
        }
        let mut requests = std::mem::take(&mut self.requested);
        if version >= 2 && self.evaluated < version {
            let seeds: Vec<u64> = (0..wanted)
                .map(|k| evaluation_seed(self.spec.seed, k))
                .collect();
            let policy = self.acting.policy.clone();
            let response = self.report_evaluation(version, &policy, &seeds).await?;
            self.evaluated = version;
            requests = response.evaluation_requests;
        }
        // Each answer says what the race asks for now; a report that stored nothing would
        // leave the race where it was.
        while let Some(request) = requests.first().cloned() {
            let policy = if request.policy_version == self.acting.version {
                self.acting.policy.clone()
            } else {
                fetch_policy(&mut self.policies, &self.run_id, request.policy_version).await?
            };
            let response = self
                .report_evaluation(request.policy_version, &policy, &request.seeds)
                .await?;
            if response.stored == 0 {
                break;
            }
            requests = response.evaluation_requests;
        }
        Ok(())
    }

    /// Runs `policy` alone from each of `seeds` and reports the episodes as `version`'s.
    async fn report_evaluation(
        &mut self,
        version: u32,
        policy: &Policy,
        seeds: &[u64],
    ) -> anyhow::Result<pb::ReportEvaluationResponse> {
        let episodes: Vec<pb::EvaluationEpisode> = seeds
            .iter()
            .map(|&seed| {
                let report = run_episode(self.env.as_mut(), policy, seed);
                pb::EvaluationEpisode {
                    seed,
                    total_return: report.total_return,
                    steps: report.steps,
                    metrics: [
                        ("falls_per_lap".to_string(), report.falls_per_lap()),
                        ("laps".to_string(), report.laps),
                    ]
                    .into(),
                }
            })
            .collect();
        let request = pb::ReportEvaluationRequest {
            session_id: self.uplink.session_id.clone(),
            policy_version: version,
            episodes,
        };
        let mut delay = Duration::from_millis(100);
        let mut attempt = 0;
        let response = loop {
            attempt += 1;
            match self.rollouts.report_evaluation(request.clone()).await {
                Ok(response) => break response.into_inner(),
                Err(status) if uplink::is_retryable(&status) && attempt < 40 => {
                    tracing::warn!(%status, "reporting the evaluation of version {version} failed; retrying");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(5));
                }
                Err(status) => {
                    return Err(anyhow::anyhow!(
                        "reporting the evaluation of version {version}: {status}"
                    ))
                }
            }
        };
        tracing::info!(
            worker = %self.name,
            version,
            episodes = seeds.len(),
            stored = response.stored,
            mean_return = response.evaluation.as_ref().map(|e| e.mean_return),
            best_version = response.best_version,
            requests = response.evaluation_requests.len(),
            "evaluation reported"
        );
        Ok(response)
    }

    /// Sends a batch, counts its steps and takes in what the acks say.
    async fn send(&mut self, batch: Vec<pb::Step>) -> anyhow::Result<()> {
        let n = batch.len() as u64;
        let acks = self.uplink.send(batch).await?;
        self.stats.steps.fetch_add(n, Ordering::Relaxed);
        self.observe(&acks);
        Ok(())
    }

    /// Takes in what the acks say, the credit less the steps still in flight.
    fn observe(&mut self, acks: &[pb::BatchAck]) {
        observe_acks(acks, &mut self.acting);
        if let Some(ack) = acks.last() {
            self.requested = ack.evaluation_requests.clone();
        }
        if let Some(wants) = acks.last().and_then(|ack| ack.wants.as_ref()) {
            let labels_later = self.labels_later;
            let in_flight = self.uplink.unacked_steps(|s| counts(s, labels_later));
            self.acting.credit = Credit::of(wants, in_flight);
        }
    }

    /// Adds the uplink's counters to the shared stats once the run is complete.
    fn close(self, episodes: u64) {
        self.stats
            .resent_batches
            .fetch_add(self.uplink.resent, Ordering::Relaxed);
        self.stats
            .reconnects
            .fetch_add(self.uplink.reconnects, Ordering::Relaxed);
        let why = if self.acting.cancelled {
            "run cancelled"
        } else {
            "run completed"
        };
        tracing::info!(worker = %self.name, episodes, "{why}; worker stopping");
    }
}

/// The simulator a worker drives: the run's built-in environment, or `options.env` with the
/// run's seed and horizon; it must match the run's dimensions.
fn simulator(options: &WorkerOptions, spec: &RunSpec) -> anyhow::Result<(EnvSpec, Box<dyn Env>)> {
    let env_spec = options
        .env
        .clone()
        .map(|mut e| {
            if let Some(run_env) = &spec.environment {
                e.seed = run_env.seed;
                e.horizon = e.horizon.or(run_env.horizon);
            }
            e
        })
        .or_else(|| spec.environment.clone())
        .context("the run names no built-in environment; pass --env")?;
    let env: Box<dyn Env> = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        env.observation_dim() == spec.observation_dim as usize
            && env.action_space() == spec.action_space,
        "the {} environment does not match run {}'s observation_dim and action_space",
        env_spec.name,
        options.run_id
    );
    Ok((env_spec, env))
}

/// One step's choices: what the learner proposes, what the gate decides, what executes.
struct RolloutStep {
    learner_action: crate::domain::Action,
    decision: crate::algo::rollout::Decision,
    executed: crate::domain::Action,
    /// The expert's label when the step is aggregated and the worker is the expert.
    expert_label: Option<crate::domain::Action>,
    /// The simulator's state when the step waits for an expert elsewhere.
    simulator_state: Vec<f32>,
    /// The simulator's picture of the state (PNG) when a person or a service labels it.
    frame: Option<pb::Frame>,
}

impl RolloutStep {
    /// The step as the uplink sends it: `observation` is the one the step was taken in.
    fn into_message(
        self,
        episode: u64,
        t: u32,
        observation: Vec<f32>,
        reward: f32,
        done: bool,
        acting: &Acting,
    ) -> pb::Step {
        pb::Step {
            episode,
            t,
            observation,
            executed_action: Some(action_to_proto(&self.executed)),
            learner_action: Some(action_to_proto(&self.learner_action)),
            expert_label: self.expert_label.as_ref().map(action_to_proto),
            reward,
            done,
            policy_version: acting.version,
            beta: acting.beta,
            expert_executed: self.decision.expert_executes,
            simulator_state: self.simulator_state,
            aggregate: (!self.decision.aggregate).then_some(false),
            takeover: self.decision.takeover,
            observation_bytes: Vec::new(),
            frame: self.frame,
            takeover_segment: 0,
        }
    }
}

/// The gate's view of the worker's simulator and learner.
struct WorkerSignals<'a> {
    env: &'a dyn Env,
    policy: &'a Policy,
    observation: &'a [f32],
}

impl Signals for WorkerSignals<'_> {
    fn expert_would_intervene(&mut self) -> bool {
        self.env.expert_would_intervene()
    }
    fn disagreement(&mut self) -> f64 {
        self.policy.disagreement(self.observation)
    }
}

#[allow(clippy::too_many_arguments)]
fn rollout_step(
    spec: &RunSpec,
    env: &mut dyn Env,
    acting: &Acting,
    gate: &mut Gate,
    rng: &mut ChaCha8Rng,
    observation: &[f32],
    t: u32,
    labels_later: bool,
) -> RolloutStep {
    let context = ActContext {
        t,
        draw: rng.random(),
    };
    let learner_action = acting.policy.act(observation, context);
    let decision = gate.decide(
        t,
        rng,
        &mut WorkerSignals {
            env: &*env,
            policy: &acting.policy,
            observation,
        },
    );
    let expert = env.expert_action();
    let executed = if decision.expert_executes {
        match (&acting.policy.expert_noise, spec.algorithm) {
            (Some(noise), Algorithm::Dart) => noise.perturb(&expert, &spec.action_space, rng),
            _ => expert.clone(),
        }
    } else {
        learner_action.clone()
    };
    let (expert_label, simulator_state) = match (decision.aggregate, labels_later) {
        // When labels come from people or an expert service, the step waits for them.
        (true, true) => (None, env.simulator_state()),
        (true, false) => (Some(expert), Vec::new()),
        // Inverse RL resets MM's RL player to the learner's own states: keep where they were.
        (false, _) if spec.algorithm.is_irl() => (None, env.simulator_state()),
        (false, _) => (None, Vec::new()),
    };
    // Drawn before the step is taken, like the observation it shows.
    let frame = (labels_later && decision.aggregate)
        .then(|| env.render())
        .flatten()
        .and_then(|(width, height, rgb)| encode_png(width, height, 3, &rgb))
        .map(|data| pb::Frame {
            data,
            media_type: MediaType::Png.as_str().into(),
        });
    RolloutStep {
        learner_action,
        decision,
        executed,
        expert_label,
        simulator_state,
        frame,
    }
}

/// Whether a step counts toward the step quota, if it joins D: a labeled step where the
/// workers label, a step of D where labels come later.
fn counts(step: &pb::Step, labels_later: bool) -> bool {
    if labels_later {
        step.aggregate != Some(false)
    } else {
        step.expert_label.is_some()
    }
}
