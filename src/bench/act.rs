//! `apprentice bench act`: the latency of remote inference. A real server on loopback, one
//! channel, and on it, in the same run, a `grpc.health.v1` Check (the floor: a round trip that
//! does no work) and `Act` with 1, 16, 256 and 1,024 observations per call. Per size it prints
//! p50 and p99 of the calls and the observations per second one connection gets.
//!
//! What it exposes: Nagle's algorithm on the server's sockets holds a reply that spans more
//! than one TCP segment until the client's delayed ACK, some 40 ms, so every call with more
//! than a few observations would take 40 ms whatever the work.

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio_util::sync::CancellationToken;

use super::setup::{bench_spec, temp_dir};
use crate::domain::{
    ActionSpace, Algorithm, BetaSchedule, FeatureMapSpec, LearnerSpec, LogisticConfig, Quota,
    RunSpec,
};
use crate::proto as pb;
use crate::server::{self, ServeOptions};
use crate::worker::AuthChannel;

#[derive(Debug, Clone, clap::Args)]
pub struct ActArgs {
    /// Timed calls per batch size (after 20 untimed ones).
    #[arg(long, default_value_t = 400)]
    pub calls: usize,
    /// Observation dimension.
    #[arg(long, default_value_t = 32)]
    pub obs_dim: u32,
    /// Discrete actions of the policy.
    #[arg(long, default_value_t = 4)]
    pub actions: u32,
    /// Random Fourier features of the policy; 0 for the identity features.
    #[arg(long, default_value_t = 0)]
    pub features: usize,
}

/// The batch sizes measured.
const SIZES: [usize; 4] = [1, 16, 256, 1024];
/// Untimed calls before each measurement: connection set-up, allocations, caches.
const WARMUP: usize = 20;

/// Latencies of one measurement, sorted.
struct Timings {
    sorted: Vec<Duration>,
    total: Duration,
}

impl Timings {
    fn new(mut calls: Vec<Duration>) -> Self {
        let total = calls.iter().sum();
        calls.sort();
        Self {
            sorted: calls,
            total,
        }
    }

    fn quantile(&self, q: f64) -> Duration {
        let k = ((self.sorted.len() as f64 - 1.0) * q).round() as usize;
        self.sorted[k.min(self.sorted.len() - 1)]
    }
}

pub async fn run(args: ActArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.calls > 0, "--calls must be positive");
    anyhow::ensure!(args.actions >= 2, "--actions must be at least 2");
    let dir = temp_dir("act");
    let (tokens, generated) = crate::service::auth::Tokens::generate();
    let server = server::start(
        ServeOptions::loopback(dir.clone(), tokens),
        CancellationToken::new(),
    )
    .await?;
    let channel = crate::worker::channel(&server.grpc_url(), Some(&generated.admin))?;
    let run = pb::runs_client::RunsClient::new(channel.clone())
        .create_run(pb::CreateRunRequest {
            spec: Some(pb::RunSpec::from(&act_spec(&args))),
            if_absent: false,
        })
        .await?
        .into_inner();
    println!(
        "bench act: {} calls per size, observation dimension {}, {} actions, {} features, one channel over loopback",
        args.calls,
        args.obs_dim,
        args.actions,
        if args.features == 0 {
            "identity".to_string()
        } else {
            format!("{} random Fourier", args.features)
        }
    );
    println!(
        "{:<22} {:>10} {:>10} {:>16} {:>12}",
        "call", "p50 µs", "p99 µs", "observations/s", "p50 / health"
    );
    let health = time_health(channel.clone(), args.calls).await?;
    let floor = health.quantile(0.5);
    print_row("health Check", &health, None, floor);
    for size in SIZES {
        let timings = time_act(channel.clone(), &run.id, &args, size).await?;
        print_row(&format!("Act({size})"), &timings, Some(size), floor);
    }
    server.shutdown().await?;
    let _ = std::fs::remove_dir_all(dir);
    Ok(())
}

/// A discrete logistic run, never collecting enough to fit: `Act` answers with its initial
/// policy, which costs what any policy of that shape costs.
fn act_spec(args: &ActArgs) -> RunSpec {
    let mut spec = bench_spec(args.obs_dim);
    spec.name = "bench-act".into();
    spec.action_space = ActionSpace::Discrete { n: args.actions };
    spec.algorithm = Algorithm::Dagger;
    spec.beta = BetaSchedule::FirstThenZero;
    spec.learner = LearnerSpec::Logistic(LogisticConfig::default());
    spec.feature_map = if args.features == 0 {
        FeatureMapSpec::Identity
    } else {
        FeatureMapSpec::RandomFourier {
            features: args.features,
            bandwidth: 1.0,
            seed: 0,
        }
    };
    spec.quota = Quota {
        episodes: 0,
        steps: crate::domain::limits::MAX_QUOTA_STEPS,
    };
    spec
}

async fn time_health(channel: AuthChannel, calls: usize) -> anyhow::Result<Timings> {
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut times = Vec::with_capacity(calls);
    for k in 0..WARMUP + calls {
        let started = Instant::now();
        health
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await?;
        if k >= WARMUP {
            times.push(started.elapsed());
        }
    }
    Ok(Timings::new(times))
}

async fn time_act(
    channel: AuthChannel,
    run_id: &str,
    args: &ActArgs,
    size: usize,
) -> anyhow::Result<Timings> {
    let mut policies = pb::policies_client::PoliciesClient::new(channel);
    let mut rng = ChaCha8Rng::seed_from_u64(size as u64);
    let observations: Vec<f32> = (0..size * args.obs_dim as usize)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut times = Vec::with_capacity(args.calls);
    for k in 0..WARMUP + args.calls {
        let request = pb::ActRequest {
            run_id: run_id.to_string(),
            version: 0,
            observations: observations.clone(),
            t: 0,
            draw: 0.0,
            observation_bytes: Vec::new(),
        };
        let started = Instant::now();
        let reply = policies.act(request).await?.into_inner();
        if k >= WARMUP {
            times.push(started.elapsed());
        }
        anyhow::ensure!(
            reply.actions.len() == size,
            "Act answered {} actions for {size} observations",
            reply.actions.len()
        );
    }
    Ok(Timings::new(times))
}

fn print_row(label: &str, timings: &Timings, size: Option<usize>, floor: Duration) {
    let micros = |d: Duration| d.as_secs_f64() * 1e6;
    let rate = size.map_or("".to_string(), |size| {
        let per_second = (size * timings.sorted.len()) as f64 / timings.total.as_secs_f64();
        format!("{per_second:.0}")
    });
    println!(
        "{label:<22} {:>10.0} {:>10.0} {rate:>16} {:>12.2}",
        micros(timings.quantile(0.5)),
        micros(timings.quantile(0.99)),
        timings.quantile(0.5).as_secs_f64() / floor.as_secs_f64()
    );
}
