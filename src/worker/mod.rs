//! `apprentice worker`: rollout workers that drive a built-in simulator for a run.
//!
//! Each worker opens a session, then runs episodes of the run's rollout policy: for DAgger the
//! β-mixture πᵢ = βᵢπ* + (1 − βᵢ)π̂ᵢ, where at every step the learner proposes an action, the
//! local expert labels the state, and a coin with probability βᵢ picks which of the two is
//! executed; for the other algorithms the [`Gate`] of `algo::rollout` decides who acts and
//! which steps are aggregated. Steps go to the server in batches
//! through the [`uplink::Uplink`], which survives reconnects. When an ack names a newer policy
//! version the worker fetches it and starts a fresh episode under it; when the iteration's
//! quota is met it waits on `WatchPolicy` for the next version; it stops when the run completes.

pub mod uplink;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio_util::sync::CancellationToken;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

use rand::Rng;

use crate::algo::rollout::{Gate, Signals};
use crate::domain::{Algorithm, EnvSpec, RunSpec};
use crate::envs::Env;
use crate::learn::model::{ActContext, Policy};
use crate::proto as pb;
use crate::proto::policies_client::PoliciesClient;
use crate::proto::rollouts_client::RolloutsClient;
use crate::server::convert::action_to_proto;
use crate::server::MAX_MESSAGE_BYTES;
use uplink::Uplink;

/// Steps per batch by default: a few hundred keeps both the per-batch overhead and the loss
/// window small.
pub const DEFAULT_BATCH_STEPS: usize = 256;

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
}

/// Counters shared by the workers of one `run_workers` call.
#[derive(Debug, Default)]
pub struct WorkerStats {
    pub steps: AtomicU64,
    pub episodes: AtomicU64,
    pub resent_batches: AtomicU64,
    pub reconnects: AtomicU64,
}

/// Adds `authorization: Bearer <token>` to every call when a token is set.
#[derive(Clone)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for BearerToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// A channel that presents the caller's token.
pub type AuthChannel = InterceptedService<Channel, BearerToken>;

/// Connects lazily (the channel dials on first use and redials after a drop), presenting
/// `token` as a bearer token when one is given.
pub fn channel(server: &str, token: Option<&str>) -> anyhow::Result<AuthChannel> {
    let inner = Endpoint::from_shared(server.to_string())
        .with_context(|| format!("{server:?} is not a valid server URL"))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .connect_lazy();
    let header = token
        .map(|t| {
            format!("Bearer {t}")
                .parse::<MetadataValue<Ascii>>()
                .context("the token has characters a header cannot carry")
        })
        .transpose()?;
    Ok(InterceptedService::new(inner, BearerToken(header)))
}

/// Runs `options.workers` workers until the run completes or `shutdown` fires.
pub async fn run_workers(
    options: WorkerOptions,
    shutdown: CancellationToken,
    stats: Arc<WorkerStats>,
) -> anyhow::Result<()> {
    let channel = channel(&options.server, options.token.as_deref())?;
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

/// What a worker acts with: a version of the learner and its β.
struct Acting {
    version: u32,
    beta: f32,
    policy: Policy,
    collecting: bool,
    completed: bool,
}

/// Fetches a version's weights, retrying with backoff while the server is restarting.
async fn fetch_policy(
    policies: &mut PoliciesClient<AuthChannel>,
    run_id: &str,
    version: u32,
) -> anyhow::Result<Policy> {
    let mut delay = Duration::from_millis(100);
    let mut attempt = 0;
    loop {
        attempt += 1;
        let request = pb::GetPolicyRequest {
            run_id: run_id.to_string(),
            known_version: 0,
            version,
        };
        match policies.get_policy(request).await {
            Ok(response) => {
                let policy = response
                    .into_inner()
                    .policy
                    .context("the server sent no policy")?;
                return Policy::try_from(policy)
                    .map_err(|e| anyhow::anyhow!("the server's policy is malformed: {e}"));
            }
            Err(status) if uplink::is_retryable(&status) && attempt < 40 => {
                tracing::warn!(%status, "fetching policy version {version} failed; retrying");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => {
                return Err(anyhow::anyhow!(
                    "fetching policy version {version}: {status}"
                ))
            }
        }
    }
}

async fn worker(
    index: usize,
    options: WorkerOptions,
    channel: AuthChannel,
    stats: Arc<WorkerStats>,
) -> anyhow::Result<()> {
    let mut rollouts = RolloutsClient::new(channel.clone())
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut policies = PoliciesClient::new(channel).max_decoding_message_size(MAX_MESSAGE_BYTES);
    let name = format!("{}-{index}", options.name);
    let opened = open_with_retry(&mut rollouts, &options.run_id, &name).await?;
    let run = opened.run.context("the server sent no run")?;
    let spec = RunSpec::try_from(run.spec.context("the server sent no run spec")?)
        .map_err(|e| anyhow::anyhow!("the server's run spec is malformed: {e}"))?;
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
    let mut env: Box<dyn Env> = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        env.observation_dim() == spec.observation_dim as usize
            && env.action_space() == spec.action_space,
        "the {} environment does not match run {}'s observation_dim and action_space",
        env_spec.name,
        options.run_id
    );
    let mut acting = Acting {
        version: opened.policy_version,
        beta: opened.beta,
        policy: fetch_policy(&mut policies, &options.run_id, opened.policy_version).await?,
        collecting: true,
        completed: run.status == pb::RunStatus::Completed as i32,
    };
    let mut uplink = Uplink::new(rollouts, options.run_id.clone(), opened.session_id.clone());
    uplink.connect().await?;
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ (0xA5A5_0000 + index as u64));
    let mut episode: u64 = 0;
    let labels_later = spec.labeling.labels_arrive_later();
    let mut gate = Gate::new(&spec, acting.version, acting.beta);
    let mut gate_version = acting.version;
    tracing::info!(worker = %name, session = %opened.session_id, env = env_spec.name, "worker started");

    while !acting.completed {
        if !acting.collecting {
            wait_for_next_version(&mut policies, &options.run_id, &mut acting).await?;
            continue;
        }
        episode += 1;
        let episode_seed = spec
            .seed
            .wrapping_mul(0x2545_F491_4F6C_DD1D)
            .wrapping_add(((index as u64) << 40) + episode);
        let mut observation = env.reset(episode_seed);
        let mut batch = Vec::with_capacity(options.batch_steps);
        let version_at_start = acting.version;
        if gate_version != acting.version {
            gate = Gate::new(&spec, acting.version, acting.beta);
            gate_version = acting.version;
        }
        gate.start_episode();
        let horizon = env.horizon();
        for t in 0..horizon {
            let step = rollout_step(
                &spec,
                env.as_mut(),
                &acting,
                &mut gate,
                &mut rng,
                &observation,
                t,
                labels_later,
            );
            let transition = env.step(&step.executed);
            let done = transition.done || t + 1 == horizon || step.decision.last;
            batch.push(pb::Step {
                episode,
                t,
                observation: std::mem::replace(&mut observation, transition.observation),
                executed_action: Some(action_to_proto(&step.executed)),
                learner_action: Some(action_to_proto(&step.learner_action)),
                expert_label: step.expert_label.as_ref().map(action_to_proto),
                reward: transition.reward,
                done,
                policy_version: acting.version,
                beta: acting.beta,
                expert_executed: step.decision.expert_executes,
                simulator_state: step.simulator_state,
                aggregate: (!step.decision.aggregate).then_some(false),
                takeover: step.decision.takeover,
            });
            if batch.len() >= options.batch_steps || done {
                let n = batch.len() as u64;
                let acks = uplink.send(std::mem::take(&mut batch)).await?;
                stats.steps.fetch_add(n, Ordering::Relaxed);
                observe_acks(&acks, &mut acting);
            }
            if done {
                break;
            }
            if acting.version != version_at_start || !acting.collecting {
                // A new version is out, or the iteration has its data: this episode's
                // remaining steps would belong to no iteration's rollouts.
                break;
            }
        }
        if !batch.is_empty() {
            let n = batch.len() as u64;
            let acks = uplink.send(batch).await?;
            stats.steps.fetch_add(n, Ordering::Relaxed);
            observe_acks(&acks, &mut acting);
        }
        // Every episode ends committed, so the server's quota sees whole episodes.
        let acks = uplink.flush().await?;
        observe_acks(&acks, &mut acting);
        stats.episodes.fetch_add(1, Ordering::Relaxed);
        if acting.version != version_at_start {
            acting.policy = fetch_policy(&mut policies, &options.run_id, acting.version).await?;
        }
    }
    stats
        .resent_batches
        .fetch_add(uplink.resent, Ordering::Relaxed);
    stats
        .reconnects
        .fetch_add(uplink.reconnects, Ordering::Relaxed);
    tracing::info!(worker = %name, episodes = episode, "run completed; worker stopping");
    Ok(())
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
    let context = ActContext { t, draw: rng.gen() };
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
    RolloutStep {
        learner_action,
        decision,
        executed,
        expert_label,
        simulator_state,
    }
}

fn observe_acks(acks: &[pb::BatchAck], acting: &mut Acting) {
    if let Some(ack) = acks.last() {
        if ack.policy_version > acting.version {
            acting.version = ack.policy_version;
            acting.beta = ack.beta;
        }
        acting.collecting = ack.collecting;
        acting.completed = ack.run_completed;
    }
}

/// Blocks on `WatchPolicy` until a version newer than the one acting is published.
async fn wait_for_next_version(
    policies: &mut PoliciesClient<AuthChannel>,
    run_id: &str,
    acting: &mut Acting,
) -> anyhow::Result<()> {
    let mut delay = Duration::from_millis(100);
    loop {
        let watched = policies
            .watch_policy(pb::WatchPolicyRequest {
                run_id: run_id.to_string(),
                after_version: acting.version,
                include_weights: true,
            })
            .await;
        let mut stream = match watched {
            Ok(response) => response.into_inner(),
            Err(status) if uplink::is_retryable(&status) => {
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
                continue;
            }
            Err(status) => return Err(status.into()),
        };
        match stream.message().await {
            Ok(Some(update)) => {
                acting.completed = update.status == pb::RunStatus::Completed as i32;
                acting.collecting = !acting.completed;
                acting.version = update.version;
                acting.beta = update.beta;
                let policy = update.policy.context("the update carried no weights")?;
                acting.policy = Policy::try_from(policy)
                    .map_err(|e| anyhow::anyhow!("the server's policy is malformed: {e}"))?;
                return Ok(());
            }
            Ok(None) => {
                // The stream ends without an update only when the run is complete.
                acting.completed = true;
                return Ok(());
            }
            Err(status) if uplink::is_retryable(&status) => {
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => return Err(status.into()),
        }
    }
}

async fn open_with_retry(
    rollouts: &mut RolloutsClient<AuthChannel>,
    run_id: &str,
    worker: &str,
) -> anyhow::Result<pb::OpenSessionResponse> {
    let mut delay = Duration::from_millis(100);
    let mut attempt = 0;
    loop {
        attempt += 1;
        match rollouts
            .open_session(pb::OpenSessionRequest {
                run_id: run_id.to_string(),
                worker: worker.to_string(),
                session_id: String::new(),
            })
            .await
        {
            Ok(response) => return Ok(response.into_inner()),
            Err(status) if status.code() == tonic::Code::Unavailable && attempt < 30 => {
                tracing::warn!(%status, "server unavailable; retrying");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => {
                return Err(anyhow::anyhow!(
                    "opening a session on run {run_id}: {status}"
                ))
            }
        }
    }
}
