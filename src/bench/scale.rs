//! `apprentice bench scale`: memory and fit time as D grows. A real `apprentice serve` child
//! process (its own binary, so its memory is its own), and two runs grown through gRPC to N
//! labeled steps in iterations of N / 10: a discrete logistic run on random Fourier features
//! and a continuous ridge run. After each iteration's fit it prints |D|, the fit's seconds,
//! the server's peak resident memory during the iteration (`VmHWM`, reset between iterations
//! through `/proc/PID/clear_refs`) and the database's size on disk.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::setup::{bench_spec, open_uplinks, temp_dir};
use crate::domain::{
    Action, ActionSpace, Algorithm, BetaSchedule, FeatureMapSpec, LearnerSpec, LogisticConfig,
    Quota, RunSpec, Step,
};
use crate::proto as pb;
use crate::server::convert::step_to_proto;
use crate::worker::uplink::Uplink;
use crate::worker::AuthChannel;

#[derive(Debug, Clone, clap::Args)]
pub struct ScaleArgs {
    /// Labeled steps each run grows to.
    #[arg(long, default_value_t = 2_000_000)]
    pub steps: u64,
    /// Iterations (fits) per run; each adds steps / iterations.
    #[arg(long, default_value_t = 10)]
    pub iterations: u32,
    /// Observation dimension.
    #[arg(long, default_value_t = 32)]
    pub obs_dim: u32,
    /// Random Fourier features of the logistic run.
    #[arg(long, default_value_t = 512)]
    pub features: usize,
    /// Discrete actions of the logistic run.
    #[arg(long, default_value_t = 4)]
    pub actions: u32,
    /// Steps per batch.
    #[arg(long, default_value_t = 4096)]
    pub batch: usize,
    /// Which runs to grow: logistic, ridge, or both.
    #[arg(long, default_value = "both")]
    pub runs: ScaleRuns,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ScaleRuns {
    Logistic,
    Ridge,
    Both,
}

/// Sessions streaming each iteration's steps at once.
const WORKERS: usize = 2;
/// Steps per synthetic episode.
const EPISODE_STEPS: u64 = 500;

/// The server under test: a child process and its addresses (`bench live` starts one too).
pub(super) struct Served {
    pub(super) child: Child,
    pub(super) grpc_url: String,
    pub(super) http_url: String,
    data_dir: PathBuf,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.data_dir);
    }
}

pub async fn run(args: ScaleArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.iterations > 0 && args.steps >= u64::from(args.iterations),
        "--steps must be at least --iterations, and --iterations positive"
    );
    anyhow::ensure!(args.actions >= 2, "--actions must be at least 2");
    anyhow::ensure!(
        args.batch > 0 && args.batch <= 4096,
        "--batch must be 1 to 4096"
    );
    let admin_token = "bench-scale-admin";
    let served = serve(&format!("admin:{admin_token}"), "scale")?;
    let channel = crate::worker::channel(&served.grpc_url, Some(admin_token))?;
    println!(
        "bench scale: {} labeled steps per run in {} iterations, observation dimension {}, server pid {}",
        args.steps,
        args.iterations,
        args.obs_dim,
        served.child.id()
    );
    let kinds: &[ScaleRuns] = match args.runs {
        ScaleRuns::Both => &[ScaleRuns::Logistic, ScaleRuns::Ridge],
        ScaleRuns::Logistic => &[ScaleRuns::Logistic],
        ScaleRuns::Ridge => &[ScaleRuns::Ridge],
    };
    for &kind in kinds {
        grow(&args, kind, &channel, &served).await?;
    }
    Ok(())
}

/// Starts `apprentice serve` on ports the OS picks with `tokens` (`APPRENTICE_TOKENS`), its
/// data in a fresh folder named after `name`.
pub(super) fn serve(tokens: &str, name: &str) -> anyhow::Result<Served> {
    let data_dir = temp_dir(name);
    let mut child = Command::new(std::env::current_exe()?)
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
        ])
        .arg("--data-dir")
        .arg(&data_dir)
        .env("RUST_LOG", "warn")
        .env("APPRENTICE_TOKENS", tokens)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context("starting apprentice serve")?;
    let stdout = child.stdout.take().context("the server's stdout")?;
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .context("reading the server's announced addresses")?;
    let grpc = line
        .split_whitespace()
        .find_map(|part| part.strip_prefix("grpc="))
        .with_context(|| format!("no grpc= address in {line:?}"))?;
    let http = line
        .split_whitespace()
        .find_map(|part| part.strip_prefix("http="))
        .with_context(|| format!("no http= address in {line:?}"))?;
    Ok(Served {
        grpc_url: format!("http://{grpc}"),
        http_url: format!("http://{http}"),
        child,
        data_dir,
    })
}

/// One run grown to `args.steps`, a line per iteration.
async fn grow(
    args: &ScaleArgs,
    kind: ScaleRuns,
    channel: &AuthChannel,
    served: &Served,
) -> anyhow::Result<()> {
    let per_iteration = args.steps / u64::from(args.iterations);
    let spec = scale_spec(args, kind, per_iteration)?;
    let run = pb::runs_client::RunsClient::new(channel.clone())
        .create_run(pb::CreateRunRequest {
            spec: Some(pb::RunSpec::from(&spec)),
            if_absent: false,
        })
        .await?
        .into_inner();
    println!(
        "\n{} ({})",
        spec.name,
        match kind {
            ScaleRuns::Logistic => format!(
                "logistic, {} actions, {} random Fourier features",
                args.actions, args.features
            ),
            _ => "ridge, 2 continuous actions, identity features".to_string(),
        }
    );
    println!(
        "{:>9} {:>10} {:>9} {:>11} {:>12} {:>10} {:>9}",
        "iteration", "|D|", "fit s", "ingest s", "steps/s", "peak MiB", "db MiB"
    );
    let mut uplinks = open_uplinks(
        std::slice::from_ref(channel),
        std::slice::from_ref(&run.id),
        WORKERS,
    )
    .await?;
    let mut version = 1;
    for iteration in 1..=args.iterations {
        reset_peak(served.child.id());
        let started = Instant::now();
        uplinks = stream_iteration(uplinks, &spec, iteration, per_iteration, version, args).await?;
        let ingest_seconds = started.elapsed().as_secs_f64();
        let update = wait_for_version(channel, &run.id, version).await?;
        version = update.version;
        let got = pb::runs_client::RunsClient::new(channel.clone())
            .get_run(pb::GetRunRequest {
                run_id: run.id.clone(),
            })
            .await?
            .into_inner();
        let summary = got
            .iterations
            .iter()
            .find(|s| s.iteration == iteration)
            .with_context(|| format!("no summary of iteration {iteration}"))?;
        println!(
            "{:>9} {:>10} {:>9.2} {:>11.2} {:>12.0} {:>10.0} {:>9.0}",
            iteration,
            summary.dataset_size,
            summary.fit_seconds,
            ingest_seconds,
            per_iteration as f64 / ingest_seconds,
            peak_rss_mib(served.child.id())?,
            directory_mib(&served.data_dir)?
        );
    }
    Ok(())
}

fn scale_spec(args: &ScaleArgs, kind: ScaleRuns, per_iteration: u64) -> anyhow::Result<RunSpec> {
    let mut spec = bench_spec(args.obs_dim);
    spec.algorithm = Algorithm::Dagger;
    spec.beta = BetaSchedule::FirstThenZero;
    spec.iterations = args.iterations;
    spec.quota = Quota {
        episodes: 0,
        steps: u32::try_from(per_iteration).context("steps per iteration above u32")?,
    };
    if kind == ScaleRuns::Logistic {
        spec.name = "bench-scale-logistic".into();
        spec.action_space = ActionSpace::Discrete { n: args.actions };
        spec.learner = LearnerSpec::Logistic(LogisticConfig::default());
        spec.feature_map = FeatureMapSpec::RandomFourier {
            features: args.features,
            bandwidth: (args.obs_dim as f64).sqrt(),
            seed: 0,
        };
    } else {
        spec.name = "bench-scale-ridge".into();
    }
    Ok(spec)
}

/// The iteration's steps, split over the uplinks and streamed at once; each worker makes its
/// share batch by batch, so the client holds one batch per worker.
async fn stream_iteration(
    uplinks: Vec<Uplink>,
    spec: &RunSpec,
    iteration: u32,
    steps: u64,
    version: u32,
    args: &ScaleArgs,
) -> anyhow::Result<Vec<Uplink>> {
    let mut tasks = tokio::task::JoinSet::new();
    let share = steps.div_ceil(WORKERS as u64);
    for (w, mut uplink) in uplinks.into_iter().enumerate() {
        let (spec, batch) = (spec.clone(), args.batch as u64);
        let mine = share.min(steps.saturating_sub(share * w as u64));
        tasks.spawn(async move {
            let seed = (u64::from(iteration) << 8) | w as u64;
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let first_episode = u64::from(iteration) * (share.div_ceil(EPISODE_STEPS) + 1);
            let mut made = 0;
            while made < mine {
                let n = batch.min(mine - made);
                let steps: Vec<pb::Step> = (made..made + n)
                    .map(|i| step_to_proto(&synthetic(&spec, &mut rng, first_episode, i, version)))
                    .collect();
                uplink.send(steps).await?;
                made += n;
            }
            uplink.flush().await?;
            Ok::<_, anyhow::Error>((w, uplink))
        });
    }
    let mut back = Vec::new();
    while let Some(joined) = tasks.join_next().await {
        back.push(joined.context("a bench worker panicked")??);
    }
    back.sort_by_key(|(w, _)| *w);
    Ok(back.into_iter().map(|(_, u)| u).collect())
}

/// Step `i` of a worker's share: a uniform observation in [-1, 1]ⁿ labeled by a fixed expert
/// (the sign pattern of two coordinates for discrete actions, a clipped linear map for
/// continuous ones).
fn synthetic(
    spec: &RunSpec,
    rng: &mut ChaCha8Rng,
    first_episode: u64,
    i: u64,
    version: u32,
) -> Step {
    let observation: Vec<f32> = (0..spec.observation_dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let label = match &spec.action_space {
        ActionSpace::Discrete { n } => {
            let quadrant = u32::from(observation[0] > 0.0) * 2 + u32::from(observation[1] > 0.0);
            Action::Discrete(quadrant % n)
        }
        ActionSpace::MultiDiscrete { nvec } => Action::MultiDiscrete(
            nvec.iter()
                .zip(&observation)
                .map(|(&n, &x)| u32::from(x > 0.0) % n)
                .collect(),
        ),
        ActionSpace::Continuous { .. } => {
            let s: f32 = observation.iter().take(4).sum();
            Action::Continuous(vec![
                (0.5 * s).clamp(-1.0, 1.0),
                (0.5 + 0.25 * observation[0]).clamp(0.0, 1.0),
            ])
        }
    };
    Step {
        episode: first_episode + i / EPISODE_STEPS,
        t: (i % EPISODE_STEPS) as u32,
        observation,
        executed_action: label.clone(),
        learner_action: Some(label.clone()),
        expert_label: Some(label),
        reward: 0.0,
        done: i % EPISODE_STEPS == EPISODE_STEPS - 1,
        policy_version: version,
        beta: 1.0,
        expert_executed: true,
        simulator_state: Vec::new(),
        aggregate: true,
        takeover: false,
        observation_bytes: false,
        frame: None,
    }
}

/// Waits for a version above `after`, through WatchPolicy.
async fn wait_for_version(
    channel: &AuthChannel,
    run_id: &str,
    after: u32,
) -> anyhow::Result<pb::PolicyUpdate> {
    let mut updates = pb::policies_client::PoliciesClient::new(channel.clone())
        .watch_policy(pb::WatchPolicyRequest {
            run_id: run_id.to_string(),
            after_version: after,
            include_weights: false,
        })
        .await?
        .into_inner();
    updates
        .message()
        .await?
        .context("the watch ended before a new version")
}

/// Resets the peak resident size the kernel reports (`VmHWM`) to the current one. Linux only;
/// elsewhere the peak stays the peak since start.
fn reset_peak(pid: u32) {
    let _ = std::fs::write(format!("/proc/{pid}/clear_refs"), "5");
}

/// `VmHWM` of process `pid`, in MiB.
fn peak_rss_mib(pid: u32) -> anyhow::Result<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .context("reading the server's /proc status (Linux only)")?;
    let kib: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .context("no VmHWM in /proc status")?;
    Ok(kib / 1024.0)
}

/// The size of the files in `dir` (the SQLite database, its WAL), in MiB.
fn directory_mib(dir: &Path) -> anyhow::Result<f64> {
    let mut bytes = 0;
    for entry in std::fs::read_dir(dir)? {
        let meta = entry?.metadata()?;
        if meta.is_file() {
            bytes += meta.len();
        }
    }
    Ok(bytes as f64 / (1024.0 * 1024.0))
}
