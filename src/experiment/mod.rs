//! `apprentice experiment NAME`: the papers' comparisons, run through the real server and
//! workers (one process, loopback gRPC, one SQLite file), over several seeds, written as CSV,
//! SVG plots and a markdown table.
//!
//! - `falls`: falls per lap against the number of training data on `track` for DAgger, SMILe,
//!   BC and Forward Training (Figure 2 of the DAgger paper).
//! - `horizon`: total cost over T steps against the horizon T for BC and DAgger, with the
//!   log-log slope: the reduction argument bounds BC's cost by O(εT²) and DAgger's by O(εT).
//! - `beta`: DAgger with several β schedules (Figure 4 of the DAgger paper).
//! - `gating`: return against labels asked for DAgger, HG-DAgger and the query-efficient
//!   variant.
//!
//! Every trial is one run created over gRPC and driven by `apprentice worker` code; the
//! numbers are the server's own evaluations (β = 0 episodes of each version), except the
//! horizon experiment's cost, which rolls out the final published policy here.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use tokio_util::sync::CancellationToken;

use crate::domain::EnvSpec;
use crate::domain::LearnerSpec;
use crate::domain::{Action, Algorithm, BetaSchedule, Labeling, Run, RunSpec};
use crate::learn::model::{ActContext, Policy};
use crate::proto as pb;
use crate::report::plot::{Plot, Series, PALETTE};
use crate::server::{self, ServeOptions};
use crate::worker::{self, WorkerOptions, WorkerStats, DEFAULT_BATCH_STEPS};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExperimentName {
    /// Falls per lap against training data: DAgger, SMILe, BC, Forward Training.
    Falls,
    /// Total cost against horizon T for BC and DAgger, with log-log slopes.
    Horizon,
    /// DAgger with several β schedules.
    Beta,
    /// Return against labels asked: DAgger, HG-DAgger, query-efficient DAgger.
    Gating,
    /// MM, FILTER, GUITAR, BC(πE), BC(πE+πB) on the blocked-path maze and the finite-data
    /// open maze (GUITAR paper, Figures 3 and 2).
    Guitar,
    /// MM, FILTER, GUITAR (with PPO as the RL player) and the BC baselines on the continuous
    /// `reach` simulator.
    Ppo,
    /// All six, one after another.
    All,
}

impl ExperimentName {
    fn as_str(self) -> &'static str {
        match self {
            ExperimentName::Falls => "falls",
            ExperimentName::Horizon => "horizon",
            ExperimentName::Beta => "beta",
            ExperimentName::Gating => "gating",
            ExperimentName::Guitar => "guitar",
            ExperimentName::Ppo => "ppo",
            ExperimentName::All => "all",
        }
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct ExperimentArgs {
    /// Which comparison to run.
    #[arg(value_enum)]
    pub name: ExperimentName,
    /// Seeds per algorithm; seed s drives both the track's shape and the run.
    #[arg(long, default_value_t = 3)]
    pub seeds: u32,
    /// Iterations per run (Forward Training always learns 10 parts).
    #[arg(long, default_value_t = 10)]
    pub iterations: u32,
    /// Episodes rolled out per iteration.
    #[arg(long, default_value_t = 3)]
    pub episodes: u32,
    /// Evaluation episodes (β = 0) per version.
    #[arg(long, default_value_t = 5)]
    pub evaluation_episodes: u32,
    /// Runs collected at the same time.
    #[arg(long, default_value_t = 2)]
    pub parallel: usize,
    /// Folder for the SQLite file (replaced at every start).
    #[arg(long, default_value = "experiment-data")]
    pub data_dir: PathBuf,
    /// Folder for CSV, SVG and markdown results.
    #[arg(long, default_value = "experiments")]
    pub out: PathBuf,
}

/// One run of a comparison.
#[derive(Debug, Clone)]
struct Trial {
    /// The curve it belongs to ("DAgger", "β = 0.5", ...).
    group: String,
    seed: u64,
    /// The horizon experiment's T; 0 elsewhere.
    horizon: u32,
    spec: RunSpec,
    /// Datasets uploaded before the workers start (inverse RL and its BC baselines).
    datasets: Datasets,
    /// The finite-expert-data setting's number of offline episodes.
    offline_episodes: Option<u64>,
}

/// A finished trial: its run as the server reports it, and its final policy.
#[derive(Clone)]
struct Outcome {
    trial: Trial,
    run: Run,
    policy: Policy,
}

fn track(seed: u64, horizon: Option<u32>) -> EnvSpec {
    EnvSpec {
        name: "track".into(),
        seed,
        horizon,
        image: None,
    }
}

/// The shared settings of every trial: ridge (λ = 0.01) on the track's rays and speed.
fn base_spec(
    args: &ExperimentArgs,
    algorithm: Algorithm,
    seed: u64,
    horizon: Option<u32>,
) -> anyhow::Result<RunSpec> {
    let mut spec = crate::envs::run_spec(track(seed, horizon), algorithm)?;
    spec.name = format!("experiment-{}-{seed}", algorithm.as_str());
    spec.learner = LearnerSpec::Ridge { lambda: 0.01 };
    spec.seed = seed;
    spec.quota.episodes = args.episodes;
    spec.evaluation_episodes = args.evaluation_episodes;
    if algorithm != Algorithm::Forward {
        spec.iterations = args.iterations;
    }
    Ok(spec)
}

fn trials(args: &ExperimentArgs, name: ExperimentName) -> anyhow::Result<Vec<Trial>> {
    let mut out = Vec::new();
    for seed in 1..=u64::from(args.seeds) {
        let mut add = |group: &str, horizon: u32, spec: RunSpec| {
            out.push(Trial {
                group: group.to_string(),
                seed,
                horizon,
                spec,
                datasets: Vec::new(),
                offline_episodes: None,
            })
        };
        match name {
            ExperimentName::Falls => {
                add("DAgger", 0, base_spec(args, Algorithm::Dagger, seed, None)?);
                add("SMILe", 0, base_spec(args, Algorithm::Smile, seed, None)?);
                add("BC", 0, base_spec(args, Algorithm::Bc, seed, None)?);
                let mut forward = base_spec(args, Algorithm::Forward, seed, None)?;
                // Ten parts of 45 steps over the 450-step lap.
                forward.options.forward_steps_per_part = 45;
                forward.iterations = 10;
                add("Forward", 0, forward);
            }
            ExperimentName::Horizon => {
                for horizon in [50, 100, 200, 400, 800] {
                    for (group, algorithm) in [("BC", Algorithm::Bc), ("DAgger", Algorithm::Dagger)]
                    {
                        let mut spec = base_spec(args, algorithm, seed, Some(horizon))?;
                        spec.iterations = args.iterations.min(5);
                        add(group, horizon, spec);
                    }
                }
            }
            ExperimentName::Beta => {
                let n = args.iterations;
                for (group, schedule) in [
                    ("β₁ = 1, then 0", BetaSchedule::FirstThenZero),
                    ("βᵢ = 0.5ⁱ⁻¹", BetaSchedule::Exponential { p: 0.5 }),
                    ("βᵢ = 0.5", BetaSchedule::Constant { beta: 0.5 }),
                    ("linear ramp", BetaSchedule::Linear { iterations: n / 2 }),
                    ("β = 1 (BC)", BetaSchedule::Constant { beta: 1.0 }),
                ] {
                    let mut spec = base_spec(args, Algorithm::Dagger, seed, None)?;
                    spec.beta = schedule;
                    add(group, 0, spec);
                }
            }
            ExperimentName::Gating => {
                add("DAgger", 0, base_spec(args, Algorithm::Dagger, seed, None)?);
                add(
                    "HG-DAgger",
                    0,
                    base_spec(args, Algorithm::HgDagger, seed, None)?,
                );
                let mut thrifty = base_spec(args, Algorithm::QueryEfficient, seed, None)?;
                thrifty.options.query_fraction = 0.1;
                thrifty.labeling = Labeling {
                    budget_per_iteration: Some(400),
                    ..Labeling::default()
                };
                add("query-efficient", 0, thrifty);
            }
            ExperimentName::Guitar => {
                let algorithms = [
                    ("MM", Algorithm::Mm),
                    ("FILTER", Algorithm::Filter),
                    ("GUITAR", Algorithm::Guitar),
                    ("BC(πE)", Algorithm::BcExpert),
                    ("BC(πE+πB)", Algorithm::BcMixed),
                ];
                // Figure 3: the blocked path; Figure 2: finite expert data in the open maze,
                // with more or less offline data from a trembling expert.
                let mut settings: Vec<(&str, Datasets, Option<u64>)> =
                    vec![("maze", maze_datasets(seed), None)];
                for episodes in [1, 3, 10, 30] {
                    settings.push((
                        "maze-open",
                        finite_data_datasets(seed, 0.3, episodes),
                        Some(episodes),
                    ));
                }
                for (env, datasets, offline_episodes) in settings {
                    for (group, algorithm) in algorithms {
                        let maze = EnvSpec {
                            name: env.into(),
                            seed,
                            horizon: None,
                            image: None,
                        };
                        let mut spec = crate::envs::run_spec(maze, algorithm)?;
                        spec.name = format!("experiment-{env}-{}-{seed}", algorithm.as_str());
                        spec.seed = seed;
                        spec.quota.episodes = 2;
                        // The open maze starts anywhere: score each version from 20 starts.
                        spec.evaluation_episodes = if offline_episodes.is_some() { 20 } else { 1 };
                        spec.iterations = if algorithm.is_irl() { 5 } else { 1 };
                        out.push(Trial {
                            group: group.to_string(),
                            seed,
                            horizon: 0,
                            spec,
                            datasets: datasets.clone(),
                            offline_episodes,
                        });
                    }
                }
            }
            ExperimentName::Ppo => {
                for env in ["reach", "track"] {
                    let env = EnvSpec {
                        name: env.into(),
                        seed,
                        horizon: None,
                        image: None,
                    };
                    let datasets: Datasets = vec![
                        (
                            "expert".into(),
                            crate::domain::DatasetKind::Expert,
                            record_expert(&env, 10, 0.0, seed)?,
                        ),
                        (
                            "offline".into(),
                            crate::domain::DatasetKind::Offline,
                            record_expert(&env, 10, 0.3, seed + 1)?,
                        ),
                    ];
                    for (group, algorithm) in [
                        ("MM", Algorithm::Mm),
                        ("FILTER", Algorithm::Filter),
                        ("GUITAR", Algorithm::Guitar),
                        ("BC(πE)", Algorithm::BcExpert),
                        ("BC(πE+πB)", Algorithm::BcMixed),
                    ] {
                        let mut spec = crate::envs::run_spec(env.clone(), algorithm)?;
                        spec.name =
                            format!("experiment-{}-{}-{seed}", env.name, algorithm.as_str());
                        spec.seed = seed;
                        spec.quota.episodes = 2;
                        spec.evaluation_episodes = args.evaluation_episodes;
                        spec.iterations = if algorithm.is_irl() { 4 } else { 1 };
                        out.push(Trial {
                            group: group.to_string(),
                            seed,
                            horizon: 0,
                            spec,
                            datasets: datasets.clone(),
                            offline_episodes: None,
                        });
                    }
                }
            }
            ExperimentName::All => anyhow::bail!("`all` is run one experiment at a time"),
        }
    }
    Ok(out)
}

type Datasets = Vec<(
    String,
    crate::domain::DatasetKind,
    Vec<crate::domain::Transition>,
)>;

/// Episodes of a maze world: the expert's moves, or (in the learner's world) the behaviour
/// policy's way round, each replaced by a uniformly random move with probability `tremble`.
fn record_maze(
    seed: u64,
    world: crate::envs::tabular::World,
    episodes: u64,
    tremble: f64,
) -> Vec<crate::domain::Transition> {
    use crate::envs::maze::{Maze, ACTIONS};
    use crate::envs::tabular::World;
    use crate::envs::Env;
    use rand::{Rng, SeedableRng};
    let mut maze = Maze::in_world(seed, None, world);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xB0B ^ (tremble * 1e6) as u64);
    let mut out = Vec::new();
    for episode in 0..episodes {
        let mut observation = maze.reset(episode);
        for t in 0..maze.horizon() {
            let action = match world {
                World::Learner => Action::Discrete(maze.behaviour_action(tremble, &mut rng) as u32),
                World::Expert | World::Open if rng.gen::<f64>() < tremble => {
                    Action::Discrete(rng.gen_range(0..ACTIONS) as u32)
                }
                World::Expert | World::Open => maze.expert_action(),
            };
            let state = maze.simulator_state();
            let next = maze.step(&action).observation;
            out.push(crate::domain::Transition {
                episode,
                t,
                observation: std::mem::replace(&mut observation, next),
                action,
                simulator_state: state,
            });
        }
    }
    out
}

/// The blocked-path maze's datasets: 20 expert demonstrations (the expert's world, through the
/// door) and 20 episodes of the behaviour policy (the learner's world, the way round)
/// trembling with probability 0.5.
pub fn maze_datasets(seed: u64) -> Datasets {
    use crate::domain::DatasetKind;
    use crate::envs::tabular::World;
    vec![
        (
            "expert".to_string(),
            DatasetKind::Expert,
            record_maze(seed, World::Expert, 20, 0.0),
        ),
        (
            "offline".to_string(),
            DatasetKind::Offline,
            record_maze(seed, World::Learner, 20, 0.5),
        ),
    ]
}

/// Episodes of a built-in simulator driven by its expert, every action perturbed by Gaussian
/// noise of standard deviation `noise` (times the action range) and clipped: demonstrations
/// with `noise` = 0, sub-optimal offline data above. Continuous action spaces only.
pub fn record_expert(
    env: &crate::domain::EnvSpec,
    episodes: u64,
    noise: f64,
    seed: u64,
) -> anyhow::Result<Vec<crate::domain::Transition>> {
    use crate::domain::{Action, ActionSpace};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut sim = crate::envs::make(env).map_err(anyhow::Error::msg)?;
    let ActionSpace::Continuous { low, high } = sim.action_space() else {
        anyhow::bail!(
            "record_expert perturbs continuous actions; {} has discrete ones",
            env.name
        );
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ (noise * 1e6) as u64);
    let normal = Normal::new(0.0, noise.max(0.0))?;
    let mut out = Vec::new();
    for episode in 0..episodes {
        let mut observation = sim.reset(seed.wrapping_mul(1_000).wrapping_add(episode));
        for t in 0..sim.horizon() {
            let Action::Continuous(mut a) = sim.expert_action() else {
                anyhow::bail!("the expert of {} gave a discrete action", env.name);
            };
            for (v, (&lo, &hi)) in a.iter_mut().zip(low.iter().zip(&high)) {
                let jitter = normal.sample(&mut rng) * f64::from(hi - lo);
                *v = (f64::from(*v) + jitter).clamp(f64::from(lo), f64::from(hi)) as f32;
            }
            let simulator_state = sim.simulator_state();
            let transition = sim.step(&Action::Continuous(a.clone()));
            out.push(crate::domain::Transition {
                episode,
                t,
                observation: std::mem::replace(&mut observation, transition.observation),
                action: Action::Continuous(a),
                simulator_state,
            });
            if transition.done {
                break;
            }
        }
    }
    Ok(out)
}

/// The finite-expert-data setting (the open maze, random starts): 2 expert demonstrations,
/// and `episodes` episodes of the expert trembling with probability `tremble` as offline data.
pub fn finite_data_datasets(seed: u64, tremble: f64, episodes: u64) -> Datasets {
    use crate::domain::DatasetKind;
    use crate::envs::tabular::World;
    vec![
        (
            "expert".to_string(),
            DatasetKind::Expert,
            record_maze(seed, World::Open, 2, 0.0),
        ),
        (
            "offline".to_string(),
            DatasetKind::Offline,
            record_maze(seed, World::Open, episodes, tremble),
        ),
    ]
}

pub async fn run(args: ExperimentArgs) -> anyhow::Result<()> {
    let names = match args.name {
        ExperimentName::All => vec![
            ExperimentName::Falls,
            ExperimentName::Horizon,
            ExperimentName::Beta,
            ExperimentName::Gating,
            ExperimentName::Guitar,
            ExperimentName::Ppo,
        ],
        one => vec![one],
    };
    anyhow::ensure!(args.seeds >= 1, "--seeds must be at least 1");
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    for name in names {
        run_one(&args, name).await?;
    }
    Ok(())
}

async fn run_one(args: &ExperimentArgs, name: ExperimentName) -> anyhow::Result<()> {
    let started = Instant::now();
    let trials = trials(args, name)?;
    println!(
        "apprentice experiment {}: {} runs ({} seeds) through a loopback server",
        name.as_str(),
        trials.len(),
        args.seeds
    );
    let outcomes = run_trials(args, trials).await?;
    let report = match name {
        ExperimentName::Falls => iteration_report(
            &outcomes,
            "Falls per lap on the track against training data",
            "Number of training data (labeled steps)",
            "Average falls per lap",
            falls_per_lap,
        ),
        ExperimentName::Beta => iteration_report(
            &outcomes,
            "DAgger's β schedules: falls per lap against training data",
            "Number of training data (labeled steps)",
            "Average falls per lap",
            falls_per_lap,
        ),
        ExperimentName::Gating => gating_report(&outcomes),
        ExperimentName::Horizon => horizon_report(&outcomes)?,
        ExperimentName::Guitar => guitar_report(&outcomes),
        ExperimentName::Ppo => ppo_report(&outcomes),
        ExperimentName::All => unreachable!("split above"),
    };
    let stem = args.out.join(name.as_str());
    let csv = stem.with_extension("csv");
    std::fs::write(&csv, &report.csv).with_context(|| format!("writing {}", csv.display()))?;
    let md = stem.with_extension("md");
    std::fs::write(&md, &report.markdown).with_context(|| format!("writing {}", md.display()))?;
    let mut written = vec![csv.display().to_string(), md.display().to_string()];
    for (suffix, plot) in &report.plots {
        let path = args.out.join(format!("{}{suffix}.svg", name.as_str()));
        std::fs::write(&path, plot.to_svg())
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path.display().to_string());
    }
    println!("\n{}", report.markdown);
    println!("wrote {}", written.join(", "));
    println!("done in {:.1} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// Runs every trial to completion on one server, `args.parallel` at a time.
async fn run_trials(args: &ExperimentArgs, trials: Vec<Trial>) -> anyhow::Result<Vec<Outcome>> {
    crate::store::remove_database(&args.data_dir)?;
    let shutdown = CancellationToken::new();
    let (tokens, generated) = crate::service::auth::Tokens::generate();
    let server = server::start(
        ServeOptions::loopback(args.data_dir.clone(), tokens),
        shutdown.clone(),
    )
    .await?;
    let grpc_url = server.grpc_url();
    let bar = ProgressBar::new(trials.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30.cyan/blue} {pos}/{len} runs  {msg}  [{elapsed}]")
            .expect("a valid progress template")
            .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    let permits = Arc::new(tokio::sync::Semaphore::new(args.parallel.max(1)));
    let mut tasks = tokio::task::JoinSet::new();
    for (index, trial) in trials.into_iter().enumerate() {
        let (grpc_url, admin, worker_token, permits, bar, shutdown) = (
            grpc_url.clone(),
            generated.admin.clone(),
            generated.worker.clone(),
            permits.clone(),
            bar.clone(),
            shutdown.clone(),
        );
        tasks.spawn(async move {
            let _permit = permits.acquire_owned().await?;
            bar.set_message(format!("{} seed {}", trial.group, trial.seed));
            let mut runs =
                pb::runs_client::RunsClient::new(worker::channel(&grpc_url, Some(&admin))?);
            let created = runs
                .create_run(pb::CreateRunRequest {
                    spec: Some(pb::RunSpec::from(&trial.spec)),
                })
                .await
                .with_context(|| format!("creating the {} run (seed {})", trial.group, trial.seed))?
                .into_inner();
            if !trial.datasets.is_empty() {
                let mut rewards = pb::rewards_client::RewardsClient::new(worker::channel(
                    &grpc_url,
                    Some(&admin),
                )?);
                for (name, kind, transitions) in &trial.datasets {
                    upload(&mut rewards, &created.id, name, *kind, transitions).await?;
                }
            }
            let options = WorkerOptions {
                server: grpc_url.clone(),
                run_id: created.id.clone(),
                env: None,
                workers: 1,
                batch_steps: DEFAULT_BATCH_STEPS,
                name: format!("experiment-{index}"),
                token: Some(worker_token),
            };
            worker::run_workers(options, shutdown, Arc::new(WorkerStats::default())).await?;
            bar.inc(1);
            anyhow::Ok((index, trial, created.id))
        });
    }
    let mut finished = Vec::new();
    while let Some(joined) = tasks.join_next().await {
        finished.push(joined.context("an experiment task panicked")??);
    }
    bar.finish_and_clear();
    finished.sort_by_key(|(index, _, _)| *index);
    let mut outcomes = Vec::with_capacity(finished.len());
    for (_, trial, run_id) in finished {
        let handle = server.service.run(&run_id)?;
        let run = handle.snapshot();
        let policy = handle.newest_policy().policy.clone();
        outcomes.push(Outcome { trial, run, policy });
    }
    server.shutdown().await?;
    Ok(outcomes)
}

/// Streams a dataset to a run over `Rewards.UploadDataset`, 1,000 transitions a chunk.
pub async fn upload(
    rewards: &mut pb::rewards_client::RewardsClient<worker::AuthChannel>,
    run_id: &str,
    name: &str,
    kind: crate::domain::DatasetKind,
    transitions: &[crate::domain::Transition],
) -> anyhow::Result<pb::DatasetInfo> {
    let kind = match kind {
        crate::domain::DatasetKind::Expert => pb::DatasetKind::Expert,
        crate::domain::DatasetKind::Offline => pb::DatasetKind::Offline,
    } as i32;
    let chunks: Vec<pb::DatasetChunk> = transitions
        .chunks(1000)
        .enumerate()
        .map(|(k, chunk)| pb::DatasetChunk {
            run_id: run_id.to_string(),
            name: if k == 0 {
                name.to_string()
            } else {
                String::new()
            },
            kind,
            transitions: chunk
                .iter()
                .map(|t| pb::Transition {
                    episode: t.episode,
                    t: t.t,
                    observation: t.observation.clone(),
                    action: Some(crate::server::convert::action_to_proto(&t.action)),
                    simulator_state: t.simulator_state.clone(),
                })
                .collect(),
        })
        .collect();
    Ok(rewards
        .upload_dataset(tokio_stream::iter(chunks))
        .await
        .with_context(|| format!("uploading dataset {name:?} to {run_id}"))?
        .into_inner())
}

struct Report {
    csv: String,
    markdown: String,
    plots: Vec<(&'static str, Plot)>,
}

/// Mean and sample standard deviation.
fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// The groups in the order the trials named them.
fn groups(outcomes: &[Outcome]) -> Vec<String> {
    let mut groups: Vec<String> = Vec::new();
    for o in outcomes {
        if !groups.contains(&o.trial.group) {
            groups.push(o.trial.group.clone());
        }
    }
    groups
}

/// One iteration of a curve: the seeds' mean training data, and mean ± std of a metric.
struct Point {
    data: f64,
    mean: f64,
    std: f64,
}

/// A group's points, one per iteration.
type Curve = (String, Vec<Point>);

/// Per group and iteration, the seeds' mean training data and mean ± std of `metric`.
fn iteration_curves(
    outcomes: &[Outcome],
    metric: impl Fn(&crate::domain::IterationSummary) -> f64,
) -> Vec<Curve> {
    groups(outcomes)
        .into_iter()
        .map(|group| {
            let runs: Vec<&Run> = outcomes
                .iter()
                .filter(|o| o.trial.group == group)
                .map(|o| &o.run)
                .collect();
            let iterations = runs.iter().map(|r| r.iterations.len()).min().unwrap_or(0);
            let curve = (0..iterations)
                .map(|k| {
                    // Labels collected so far: the data DAgger's fit sees, and what SMILe's
                    // and Forward Training's parts were trained on together.
                    let data: Vec<f64> = runs
                        .iter()
                        .map(|r| {
                            r.iterations[..=k]
                                .iter()
                                .map(|s| s.labeled_steps as f64)
                                .sum()
                        })
                        .collect();
                    let values: Vec<f64> = runs.iter().map(|r| metric(&r.iterations[k])).collect();
                    let (mean, std) = mean_std(&values);
                    Point {
                        data: mean_std(&data).0,
                        mean,
                        std,
                    }
                })
                .collect();
            (group, curve)
        })
        .collect()
}

fn raw_csv(outcomes: &[Outcome]) -> String {
    let mut out = String::from(
        "group,seed,horizon,iteration,beta,steps,labeled_steps,takeovers,dataset_size,falls_per_lap,laps,mean_return,fit_seconds\n",
    );
    for o in outcomes {
        for s in &o.run.iterations {
            let e = s.evaluation.unwrap_or_default();
            out.push_str(&format!(
                "{},{},{},{},{:.4},{},{},{},{},{:.4},{:.4},{:.3},{:.6}\n",
                o.trial.group,
                o.trial.seed,
                o.trial.horizon,
                s.iteration,
                s.beta,
                s.steps,
                s.labeled_steps,
                s.takeovers,
                s.dataset_size,
                e.falls_per_lap,
                e.laps,
                e.mean_return,
                s.fit_seconds
            ));
        }
    }
    out
}

fn curve_plot(curves: &[Curve], title: &str, x_label: &str, y_label: &str) -> Plot {
    Plot {
        title: title.into(),
        x_label: x_label.into(),
        y_label: y_label.into(),
        series: curves
            .iter()
            .enumerate()
            .map(|(k, (group, curve))| Series {
                name: group.clone(),
                color: PALETTE[k % PALETTE.len()],
                points: curve.iter().map(|p| (p.data, p.mean)).collect(),
                reference: false,
            })
            .collect(),
    }
}

/// Markdown: one row per iteration, per group "mean ± std (data)".
fn curve_table(curves: &[Curve], what: &str) -> String {
    curve_table_with(curves, what, true)
}

/// [`curve_table`], with the training data in parentheses or not.
fn curve_table_with(curves: &[Curve], what: &str, show_data: bool) -> String {
    let mut md = format!(
        "| iteration | {} |\n|---|{}\n",
        curves
            .iter()
            .map(|(g, _)| g.as_str())
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(curves.len())
    );
    let rows = curves.iter().map(|(_, c)| c.len()).max().unwrap_or(0);
    for k in 0..rows {
        md.push_str(&format!("| {} |", k + 1));
        for (_, curve) in curves {
            match curve.get(k) {
                Some(p) if show_data => {
                    md.push_str(&format!(" {:.2} ± {:.2} ({:.0}) |", p.mean, p.std, p.data))
                }
                Some(p) => md.push_str(&format!(" {:.2} ± {:.2} |", p.mean, p.std)),
                None => md.push_str(" |"),
            }
        }
        md.push('\n');
    }
    if show_data {
        md.push_str(&format!(
            "\nEach cell: {what}, mean ± standard deviation over seeds, with the mean number of training data (expert labels collected so far) in parentheses.\n"
        ));
    } else {
        md.push_str(&format!(
            "\nEach cell: {what}, mean ± standard deviation over seeds.\n"
        ));
    }
    md
}

fn falls_per_lap(s: &crate::domain::IterationSummary) -> f64 {
    s.evaluation.map_or(f64::NAN, |e| e.falls_per_lap)
}

fn iteration_report(
    outcomes: &[Outcome],
    title: &str,
    x_label: &str,
    y_label: &str,
    metric: impl Fn(&crate::domain::IterationSummary) -> f64,
) -> Report {
    let curves = iteration_curves(outcomes, metric);
    Report {
        csv: raw_csv(outcomes),
        markdown: curve_table(
            &curves,
            "falls per lap of the version fit after the iteration",
        ),
        plots: vec![("", curve_plot(&curves, title, x_label, y_label))],
    }
}

fn gating_report(outcomes: &[Outcome]) -> Report {
    let returns = iteration_curves(outcomes, |s| {
        s.evaluation.map(|e| e.mean_return).unwrap_or(f64::NAN)
    });
    let falls = iteration_curves(outcomes, falls_per_lap);
    let mut md = String::from("Return per episode against labels asked:\n\n");
    md.push_str(&curve_table(
        &returns,
        "mean return of the version fit after the iteration",
    ));
    md.push_str("\nWhat each algorithm asked for, totals over all iterations (mean over seeds):\n\n| algorithm | steps rolled out | labels asked | fraction asked | labels saved vs DAgger | takeovers | final falls/lap | final return |\n|---|---|---|---|---|---|---|---|\n");
    let dagger_labels = mean_of(outcomes, "DAgger", |r| r.labeled_steps as f64);
    for group in groups(outcomes) {
        let steps = mean_of(outcomes, &group, |r| r.steps as f64);
        let labels = mean_of(outcomes, &group, |r| r.labeled_steps as f64);
        let takeovers = mean_of(outcomes, &group, |r| {
            r.iterations.iter().map(|s| s.takeovers as f64).sum()
        });
        let final_falls = mean_of(outcomes, &group, |r| {
            r.iterations
                .last()
                .and_then(|s| s.evaluation)
                .map_or(f64::NAN, |e| e.falls_per_lap)
        });
        let finals: Vec<f64> = outcomes
            .iter()
            .filter(|o| o.trial.group == group)
            .map(|o| {
                o.run
                    .iterations
                    .last()
                    .and_then(|s| s.evaluation)
                    .map_or(f64::NAN, |e| e.mean_return)
            })
            .collect();
        let (final_return, final_std) = mean_std(&finals);
        md.push_str(&format!(
            "| {group} | {steps:.0} | {labels:.0} | {:.3} | {:.0} | {takeovers:.1} | {final_falls:.2} | {final_return:.1} ± {final_std:.1} |\n",
            labels / steps.max(1.0),
            dagger_labels - labels,
        ));
    }
    Report {
        csv: raw_csv(outcomes),
        markdown: md,
        plots: vec![
            (
                "",
                curve_plot(
                    &returns,
                    "Return against labels asked",
                    "Labels asked (labeled steps in D)",
                    "Mean return per episode",
                ),
            ),
            (
                "_falls",
                curve_plot(
                    &falls,
                    "Falls per lap against labels asked",
                    "Labels asked (labeled steps in D)",
                    "Average falls per lap",
                ),
            ),
        ],
    }
}

/// The share of the (t, cell) pairs the expert visits from every start cell of the open maze
/// that a reset distribution's data holds: how well it covers ρ_E, the coverage the paper's
/// Corollary 5.1 asks of the reset distribution.
fn coverage(datasets: &Datasets, kinds: &[crate::domain::DatasetKind]) -> f64 {
    use crate::envs::maze::{Maze, CELLS};
    use crate::envs::tabular::Tabular;
    use crate::envs::Env;
    let probe = Maze::open(0, None);
    let horizon = probe.horizon() as usize;
    let mut support = vec![vec![false; CELLS]; horizon];
    for (_, kind, transitions) in datasets {
        if kinds.contains(kind) {
            for t in transitions {
                if let (Some(row), Some(s)) = (
                    support.get_mut(t.t as usize),
                    probe.state_of(&t.observation),
                ) {
                    row[s] = true;
                }
            }
        }
    }
    let (mut visited, mut covered) = (0usize, 0usize);
    // Every start the open maze can draw: a free cell other than the goal.
    let mut starts: Vec<usize> = Vec::new();
    let mut env = Maze::open(0, None);
    for episode in 0..2000 {
        env.reset(episode);
        if !starts.contains(&env.cell()) {
            starts.push(env.cell());
        }
    }
    for start in starts {
        if env.restore(&[start as f32]).is_err() {
            continue;
        }
        for row in &support {
            visited += 1;
            covered += usize::from(row[env.cell()]);
            let action = env.expert_action();
            env.step(&action);
        }
    }
    covered as f64 / visited.max(1) as f64
}

fn final_return(o: &Outcome) -> f64 {
    o.run
        .iterations
        .last()
        .and_then(|s| s.evaluation)
        .map_or(f64::NAN, |e| e.mean_return)
}

fn guitar_report(outcomes: &[Outcome]) -> Report {
    use crate::domain::DatasetKind;
    let blocked: Vec<&Outcome> = outcomes
        .iter()
        .filter(|o| o.trial.offline_episodes.is_none())
        .collect();
    let finite: Vec<&Outcome> = outcomes
        .iter()
        .filter(|o| o.trial.offline_episodes.is_some())
        .collect();
    let group_names = groups(outcomes);
    let mut md = String::from(
        "**Blocked path** (Figure 3): true return on the maze whose expert route is closed to the learner (the way round pays at most 11), mean ± std over seeds:\n\n| algorithm | final return | solved (return > 0) |\n|---|---|---|\n",
    );
    for group in &group_names {
        let finals: Vec<f64> = blocked
            .iter()
            .filter(|o| &o.trial.group == group)
            .map(|o| final_return(o))
            .collect();
        let solved = finals.iter().filter(|&&r| r > 0.0).count();
        let (mean, std) = mean_std(&finals);
        md.push_str(&format!(
            "| {group} | {mean:.2} ± {std:.2} | {solved} of {} |\n",
            finals.len()
        ));
    }
    md.push_str("\n**Finite expert data** (Figure 2): the open maze with random starts, 2 expert demonstrations, and M episodes of the expert trembling with probability 0.3 as offline data. Coverage is the share of the expert's (t, state) visits from every start that the reset data holds (FILTER resets to the expert data, GUITAR to expert and offline); returns are from 20 random starts:\n\n| M | coverage ρ_E | coverage ρ_mix |");
    for group in &group_names {
        md.push_str(&format!(" {group} |"));
    }
    md.push_str(&format!(
        "\n|---|---|---|{}\n",
        "---|".repeat(group_names.len())
    ));
    let mut sizes: Vec<u64> = finite
        .iter()
        .filter_map(|o| o.trial.offline_episodes)
        .collect();
    sizes.sort_unstable();
    sizes.dedup();
    let mut series: Vec<Series> = Vec::new();
    for (k, group) in group_names.iter().enumerate() {
        series.push(Series {
            name: group.clone(),
            color: PALETTE[k % PALETTE.len()],
            points: Vec::new(),
            reference: false,
        });
    }
    for &m in &sizes {
        let at: Vec<&&Outcome> = finite
            .iter()
            .filter(|o| o.trial.offline_episodes == Some(m))
            .collect();
        let cover = |kinds: &[DatasetKind]| {
            let values: Vec<f64> = at
                .iter()
                .filter(|o| o.trial.group == "GUITAR")
                .map(|o| coverage(&o.trial.datasets, kinds))
                .collect();
            mean_std(&values).0
        };
        let (expert_cover, mix_cover) = (
            cover(&[DatasetKind::Expert]),
            cover(&[DatasetKind::Expert, DatasetKind::Offline]),
        );
        md.push_str(&format!("| {m} | {expert_cover:.2} | {mix_cover:.2} |"));
        for (k, group) in group_names.iter().enumerate() {
            let finals: Vec<f64> = at
                .iter()
                .filter(|o| &o.trial.group == group)
                .map(|o| final_return(o))
                .collect();
            let (mean, std) = mean_std(&finals);
            md.push_str(&format!(" {mean:.2} ± {std:.2} |"));
            // FILTER, MM and BC(πE) reset to (or learn from) the expert data alone.
            let x = if matches!(group.as_str(), "GUITAR" | "BC(πE+πB)") {
                mix_cover
            } else {
                expert_cover
            };
            series[k].points.push((x, mean));
        }
        md.push('\n');
    }
    let mut csv = raw_csv(outcomes);
    csv = csv.replacen("group,", "setting,group,", 1);
    let mut lines: Vec<String> = csv.lines().map(str::to_string).collect();
    let mut row = 1;
    for o in outcomes {
        let setting = o
            .trial
            .offline_episodes
            .map_or("blocked".to_string(), |m| format!("finite M={m}"));
        for _ in &o.run.iterations {
            if let Some(line) = lines.get_mut(row) {
                *line = format!("{setting},{line}");
            }
            row += 1;
        }
    }
    csv = lines.join("\n") + "\n";
    Report {
        csv,
        markdown: md,
        plots: vec![(
            "",
            Plot {
                title: "Finite expert data: true return against reset coverage".into(),
                x_label: "Coverage of the expert's visits by rho_mix".into(),
                y_label: "True return from random starts".into(),
                series,
            },
        )],
    }
}

/// The PPO experiment: per simulator, the true return (and on the track falls per lap) of the
/// policy published after each outer iteration.
fn ppo_report(outcomes: &[Outcome]) -> Report {
    let on = |name: &str| -> Vec<Outcome> {
        outcomes
            .iter()
            .filter(|o| o.trial.spec.environment.as_ref().map(|e| e.name.as_str()) == Some(name))
            .cloned()
            .collect()
    };
    let returns = |outcomes: &[Outcome]| {
        iteration_curves(outcomes, |s| {
            s.evaluation.map(|e| e.mean_return).unwrap_or(f64::NAN)
        })
    };
    let (reach, track) = (on("reach"), on("track"));
    let mut md = String::from(
        "PPO answers the learned reward for MM, FILTER and GUITAR; BC fits once. Mean ± std over seeds.\n\n**reach**: true return of the policy published after each outer iteration (standing still scores about −79, the expert about −13).\n\n",
    );
    let reach_returns = returns(&reach);
    md.push_str(&curve_table_with(&reach_returns, "mean true return", false));
    let track_returns = returns(&track);
    md.push_str("\n**track**: true return per episode:\n\n");
    md.push_str(&curve_table_with(&track_returns, "mean true return", false));
    md.push_str("\n**track**: falls per lap:\n\n");
    md.push_str(&curve_table_with(
        &iteration_curves(&track, falls_per_lap),
        "falls per lap",
        false,
    ));
    let plot = |curves: &[Curve], title: &str| Plot {
        title: title.into(),
        x_label: "Outer iteration".into(),
        y_label: "True return".into(),
        series: curves
            .iter()
            .enumerate()
            .map(|(k, (group, curve))| Series {
                name: group.clone(),
                color: PALETTE[k % PALETTE.len()],
                points: curve
                    .iter()
                    .enumerate()
                    .map(|(i, p)| ((i + 1) as f64, p.mean))
                    .collect(),
                reference: false,
            })
            .collect(),
    };
    let mut csv = String::new();
    for (name, outcomes) in [("reach", &reach), ("track", &track)] {
        for (k, line) in raw_csv(outcomes).lines().enumerate() {
            match k {
                0 if csv.is_empty() => csv.push_str(&format!("env,{line}\n")),
                0 => {}
                _ => csv.push_str(&format!("{name},{line}\n")),
            }
        }
    }
    Report {
        csv,
        markdown: md,
        plots: vec![
            (
                "",
                plot(&reach_returns, "reach: true return per outer iteration"),
            ),
            (
                "-track",
                plot(&track_returns, "track: true return per outer iteration"),
            ),
        ],
    }
}

fn mean_of(outcomes: &[Outcome], group: &str, f: impl Fn(&Run) -> f64) -> f64 {
    let values: Vec<f64> = outcomes
        .iter()
        .filter(|o| o.trial.group == group)
        .map(|o| f(&o.run))
        .collect();
    mean_std(&values).0
}

/// The horizon experiment's cost of a policy over T steps: the steps where the learner,
/// driving alone, acts differently from the expert in the state it reached (steering off by
/// more than 0.1 or throttle off by more than 0.1), the 0-1 surrogate loss the reduction
/// bounds, summed over the episode; averaged over `episodes` evaluation starts.
fn total_cost(
    policy: &Policy,
    env_spec: &EnvSpec,
    seed: u64,
    episodes: u32,
) -> anyhow::Result<f64> {
    let mut env = crate::envs::make(env_spec).map_err(anyhow::Error::msg)?;
    let mut total = 0.0;
    for k in 0..episodes {
        let mut observation = env.reset(crate::algo::evaluate::evaluation_seed(seed, k));
        for t in 0..env.horizon() {
            let action = policy.act(&observation, ActContext { t, draw: 0.0 });
            let mistake = match (&action, env.expert_action()) {
                (Action::Continuous(a), Action::Continuous(e)) => {
                    a.iter().zip(&e).any(|(a, e)| (a - e).abs() > 0.1)
                }
                (a, e) => *a != e,
            };
            total += f64::from(u8::from(mistake));
            let transition = env.step(&action);
            observation = transition.observation;
            if transition.done {
                break;
            }
        }
    }
    Ok(total / f64::from(episodes.max(1)))
}

/// Least-squares slope of log y against log x.
fn log_log_slope(points: &[(f64, f64)]) -> f64 {
    let logs: Vec<(f64, f64)> = points
        .iter()
        .filter(|(x, y)| *x > 0.0 && *y > 0.0)
        .map(|(x, y)| (x.ln(), y.ln()))
        .collect();
    let n = logs.len() as f64;
    if logs.len() < 2 {
        return f64::NAN;
    }
    let mx = logs.iter().map(|p| p.0).sum::<f64>() / n;
    let my = logs.iter().map(|p| p.1).sum::<f64>() / n;
    let sxy: f64 = logs.iter().map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = logs.iter().map(|(x, _)| (x - mx).powi(2)).sum();
    sxy / sxx
}

fn horizon_report(outcomes: &[Outcome]) -> anyhow::Result<Report> {
    let mut csv = String::from("group,seed,horizon,cost,final_falls_per_lap,dataset_size\n");
    let mut by_group: Vec<(String, Vec<(u32, f64)>)> = Vec::new();
    for o in outcomes {
        let env_spec = o
            .run
            .spec
            .environment
            .clone()
            .context("horizon trials run on the track")?;
        let cost = total_cost(&o.policy, &env_spec, o.trial.seed, 10)?;
        let last = o.run.iterations.last();
        csv.push_str(&format!(
            "{},{},{},{cost:.2},{:.4},{}\n",
            o.trial.group,
            o.trial.seed,
            o.trial.horizon,
            last.and_then(|s| s.evaluation)
                .map_or(f64::NAN, |e| e.falls_per_lap),
            last.map_or(0, |s| s.dataset_size)
        ));
        match by_group.iter_mut().find(|(g, _)| *g == o.trial.group) {
            Some((_, costs)) => costs.push((o.trial.horizon, cost)),
            None => by_group.push((o.trial.group.clone(), vec![(o.trial.horizon, cost)])),
        }
    }
    let mut md = String::from("Total cost over T steps of the final policy driving alone (steps where it acts differently from the expert), mean ± std over seeds:\n\n| T |");
    let horizons: Vec<u32> = {
        let mut h: Vec<u32> = outcomes.iter().map(|o| o.trial.horizon).collect();
        h.sort_unstable();
        h.dedup();
        h
    };
    for (group, _) in &by_group {
        md.push_str(&format!(" {group} |"));
    }
    md.push_str(&format!("\n|---|{}\n", "---|".repeat(by_group.len())));
    let mut series = Vec::new();
    let mut slopes = Vec::new();
    for (k, (group, costs)) in by_group.iter().enumerate() {
        let points: Vec<(f64, f64)> = horizons
            .iter()
            .map(|&h| {
                let values: Vec<f64> = costs
                    .iter()
                    .filter(|(t, _)| *t == h)
                    .map(|(_, c)| *c)
                    .collect();
                (f64::from(h), mean_std(&values).0)
            })
            .collect();
        slopes.push((group.clone(), log_log_slope(&points)));
        series.push(Series {
            name: group.clone(),
            color: PALETTE[k % PALETTE.len()],
            points: points
                .iter()
                .filter(|(_, y)| *y > 0.0)
                .map(|(x, y)| (x.log10(), y.log10()))
                .collect(),
            reference: false,
        });
    }
    for &h in &horizons {
        md.push_str(&format!("| {h} |"));
        for (_, costs) in &by_group {
            let values: Vec<f64> = costs
                .iter()
                .filter(|(t, _)| *t == h)
                .map(|(_, c)| *c)
                .collect();
            let (mean, std) = mean_std(&values);
            md.push_str(&format!(" {mean:.1} ± {std:.1} |"));
        }
        md.push('\n');
    }
    md.push_str("\nLog-log slope of cost against T (2 means εT², 1 means εT):\n\n");
    for (group, slope) in &slopes {
        md.push_str(&format!("- {group}: {slope:.2}\n"));
        println!("log-log slope of {group}: {slope:.2}");
    }
    Ok(Report {
        csv,
        markdown: md,
        plots: vec![(
            "",
            Plot {
                title: "Total cost against horizon (log-log)".into(),
                x_label: "log10 T".into(),
                y_label: "log10 total cost".into(),
                series,
            },
        )],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slopes_of_power_laws() {
        let quadratic: Vec<(f64, f64)> = [10.0, 20.0, 40.0]
            .iter()
            .map(|&t| (t, 3.0 * t * t))
            .collect();
        assert!((log_log_slope(&quadratic) - 2.0).abs() < 1e-9);
        let linear: Vec<(f64, f64)> = [10.0, 20.0, 40.0].iter().map(|&t| (t, 0.5 * t)).collect();
        assert!((log_log_slope(&linear) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn every_experiment_builds_valid_specs() {
        let args = ExperimentArgs {
            name: ExperimentName::Falls,
            seeds: 3,
            iterations: 10,
            episodes: 3,
            evaluation_episodes: 5,
            parallel: 2,
            data_dir: PathBuf::from("unused"),
            out: PathBuf::from("unused"),
        };
        for name in [
            ExperimentName::Falls,
            ExperimentName::Horizon,
            ExperimentName::Beta,
            ExperimentName::Gating,
            ExperimentName::Ppo,
        ] {
            let trials = trials(&args, name).expect("specs");
            assert!(trials.len() >= 3 * 2, "{name:?}");
            for trial in trials {
                trial
                    .spec
                    .validate()
                    .unwrap_or_else(|e| panic!("{name:?} {}: {e}", trial.group));
            }
        }
    }
}
