//! `apprentice demo`: behaviour cloning against DAgger on the built-in track, through the real
//! service — the paper's Figure 2 (falls per lap against the number of training data) on a
//! laptop.
//!
//! One process: the server on loopback with its SQLite file in a local folder, two runs created
//! over gRPC (BC: every iteration rolls out the expert alone; DAgger: β₁ = 1, then βᵢ = 0), and
//! rollout workers for each over loopback gRPC. Both runs get the same label budget per
//! iteration. When both are complete the demo prints a table per iteration, and writes a CSV
//! and an SVG plot.

pub mod experts;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use tokio_util::sync::CancellationToken;

use crate::algo::evaluate::evaluate_expert;
use crate::domain::EnvSpec;
use crate::domain::{
    Algorithm, BetaSchedule, ExpertKind, Labeling, Quota, Run, RunSpec, Validation, WebhookSpec,
};
use crate::domain::{FeatureMapSpec, LearnerSpec};
use crate::proto as pb;
use crate::report::plot::{Plot, Series, PALETTE};
use crate::server::{self, RunningServer, ServeOptions};
use crate::service::auth::Generated;
use crate::worker::{self, WorkerOptions, WorkerStats, DEFAULT_BATCH_STEPS};

#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Folder of the demo's SQLite dataset; its database is replaced at every start.
    #[arg(long, default_value = "demo-data")]
    pub data_dir: PathBuf,
    /// Folder for the CSV and SVG results.
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// DAgger iterations N (and BC's, with the same labels per iteration).
    #[arg(long, default_value_t = 10)]
    pub iterations: u32,
    /// Episodes rolled out (and labeled) per iteration.
    #[arg(long, default_value_t = 3)]
    pub episodes_per_iteration: u32,
    /// Rollout workers per run. One keeps the run exactly repeatable; more run episodes in
    /// parallel.
    #[arg(long, default_value_t = 1)]
    pub workers_per_run: usize,
    /// Evaluation episodes (β = 0) that score each version.
    #[arg(long, default_value_t = 5)]
    pub evaluation_episodes: u32,
    /// Seed of the runs (rollouts, evaluation starts).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seed of the procedurally generated track.
    #[arg(long, default_value_t = 1)]
    pub track_seed: u64,
    /// Ridge regularisation λ of both learners.
    #[arg(long, default_value_t = 0.01)]
    pub lambda: f64,
    /// Who labels: the workers' own expert (worker), an HTTP expert service the server calls
    /// (webhook), or a simulated person labeling over the HTTP API (human-sim).
    #[arg(long, value_enum, default_value_t = DemoExpert::Worker)]
    pub expert: DemoExpert,
    /// With --expert human-sim: the person's time per label.
    #[arg(long, default_value_t = 1)]
    pub label_delay_ms: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DemoExpert {
    Worker,
    Webhook,
    HumanSim,
}

fn spec(args: &DemoArgs, algorithm: Algorithm, webhook: Option<&str>) -> anyhow::Result<RunSpec> {
    let environment = EnvSpec {
        name: "track".into(),
        seed: args.track_seed,
        horizon: None,
        image: None,
    };
    let env = crate::envs::make(&environment).map_err(anyhow::Error::msg)?;
    Ok(RunSpec {
        name: format!("demo-{}", algorithm.as_str()),
        observation_dim: env.observation_dim() as u32,
        action_space: env.action_space(),
        algorithm,
        beta: match algorithm {
            Algorithm::Bc => BetaSchedule::Constant { beta: 1.0 },
            _ => BetaSchedule::FirstThenZero,
        },
        learner: LearnerSpec::ridge(args.lambda),
        feature_map: FeatureMapSpec::Identity,
        quota: Quota {
            episodes: args.episodes_per_iteration,
            steps: 0,
        },
        iterations: args.iterations,
        seed: args.seed,
        environment: Some(environment),
        evaluation_episodes: Some(args.evaluation_episodes),
        labeling: Labeling {
            expert: match args.expert {
                DemoExpert::Worker => ExpertKind::Worker,
                DemoExpert::Webhook => ExpertKind::Webhook,
                DemoExpert::HumanSim => ExpertKind::Human,
            },
            webhook: webhook.map(|url| WebhookSpec {
                url: url.to_string(),
                batch: 256,
                timeout_ms: 10_000,
            }),
            ..Labeling::default()
        },
        options: Default::default(),
        ensemble: 0,
        online: false,
        irl: Default::default(),
        // Every version on the same evaluation episodes, no race for the best one: the curves
        // of BC and DAgger compare point by point.
        validation: Validation {
            race_episodes: Some(0),
            ..Default::default()
        },
        action_names: Vec::new(),
        observation_names: Vec::new(),
        live: None,
    })
}

/// Follows a run's versions over `WatchPolicy` and moves its progress bar.
async fn follow(
    grpc_url: String,
    token: String,
    run_id: String,
    label: &'static str,
    bar: ProgressBar,
) -> anyhow::Result<()> {
    let channel = worker::channel(&grpc_url, Some(&token))?;
    let mut policies = pb::policies_client::PoliciesClient::new(channel.clone());
    let mut runs = pb::runs_client::RunsClient::new(channel);
    let mut updates = policies
        .watch_policy(pb::WatchPolicyRequest {
            run_id: run_id.clone(),
            after_version: 1,
            include_weights: false,
        })
        .await?
        .into_inner();
    while let Some(update) = updates.message().await? {
        let run = runs
            .get_run(pb::GetRunRequest {
                run_id: run_id.clone(),
            })
            .await?
            .into_inner();
        if let Some(last) = run.iterations.last() {
            let falls = last
                .evaluation
                .as_ref()
                .map_or(f64::NAN, |e| e.falls_per_lap);
            bar.set_message(format!(
                "{label:<6} labels {:>6}  falls/lap {falls:>6.2}",
                last.dataset_size
            ));
        }
        bar.set_position(u64::from(update.version.saturating_sub(1)));
    }
    bar.finish();
    Ok(())
}

pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    crate::service::remove_database(&args.data_dir)?;
    let shutdown = CancellationToken::new();
    // The demo runs with access control on, as a deployment should: an admin token creates
    // the runs, a worker token streams the rollouts.
    let (tokens, generated) = crate::service::auth::Tokens::generate();
    let server = server::start(
        ServeOptions::loopback(args.data_dir.clone(), tokens),
        shutdown.clone(),
    )
    .await?;
    print_header(&args, &server);
    let track = EnvSpec {
        name: "track".into(),
        seed: args.track_seed,
        horizon: None,
        image: None,
    };
    let webhook = start_labels(&args, &track).await?;
    let created = create_runs(&args, &server.grpc_url(), &generated.admin, webhook).await?;
    collect(&args, &server, &generated, &created, &track, &shutdown).await?;

    let mut finished: Vec<(Run, &str)> = Vec::new();
    for (run_id, label) in &created {
        finished.push((server.service.runs.run(run_id)?.snapshot(), label));
    }
    let expert = evaluate_the_expert(&args, &finished)?;
    print_table(&finished, expert.falls_per_lap, expert.laps);
    let (csv_path, svg_path) = write_results(&args, &finished, expert.falls_per_lap)?;
    print_best_versions(&finished);
    println!("wrote {} and {}", csv_path.display(), svg_path.display());
    println!("done in {:.1} s", started.elapsed().as_secs_f64());
    server.shutdown().await
}

fn print_header(args: &DemoArgs, server: &RunningServer) {
    println!(
        "apprentice demo: BC vs DAgger on the built-in track (seed {}), {} iterations of {} episodes each",
        args.track_seed, args.iterations, args.episodes_per_iteration
    );
    println!(
        "server on {} (gRPC) and {} (HTTP), dataset {}",
        server.grpc_addr,
        server.http_url(),
        server.service.runs.database_location()
    );
}

/// Starts the HTTP expert service when the webhook labels (its URL), and says who labels when
/// it is not the workers.
async fn start_labels(args: &DemoArgs, track: &EnvSpec) -> anyhow::Result<Option<String>> {
    let webhook = match args.expert {
        DemoExpert::Webhook => Some(experts::start_expert_service(track).await?),
        DemoExpert::Worker | DemoExpert::HumanSim => None,
    };
    if args.expert != DemoExpert::Worker {
        println!(
            "labels: {}",
            match args.expert {
                DemoExpert::Webhook =>
                    "an HTTP expert service labels the queue (the server calls it)",
                _ => "a simulated person labels the queue over the HTTP API",
            }
        );
    }
    Ok(webhook)
}

/// Creates the BC and the DAgger run over gRPC: their ids and labels.
async fn create_runs(
    args: &DemoArgs,
    grpc_url: &str,
    admin_token: &str,
    webhook: Option<String>,
) -> anyhow::Result<Vec<(String, &'static str)>> {
    let mut runs_client =
        pb::runs_client::RunsClient::new(worker::channel(grpc_url, Some(admin_token))?);
    let mut created = Vec::new();
    for (algorithm, label) in [(Algorithm::Bc, "BC"), (Algorithm::Dagger, "DAgger")] {
        let run = runs_client
            .create_run(pb::CreateRunRequest {
                spec: Some(pb::RunSpec::from(&spec(
                    args,
                    algorithm,
                    webhook.as_deref(),
                )?)),
                if_absent: false,
            })
            .await
            .with_context(|| format!("creating the {label} run"))?
            .into_inner();
        created.push((run.id, label));
    }
    Ok(created)
}

/// Rolls out both runs to completion: per run a progress bar following its versions, its
/// workers, and with `--expert human-sim` the simulated person labeling its queue.
async fn collect(
    args: &DemoArgs,
    server: &RunningServer,
    generated: &Generated,
    created: &[(String, &'static str)],
    track: &EnvSpec,
    shutdown: &CancellationToken,
) -> anyhow::Result<()> {
    let grpc_url = server.grpc_url();
    let bars = MultiProgress::new();
    let style = ProgressStyle::with_template(
        "{bar:30.cyan/blue} {pos:>2}/{len} iterations  {msg}  [{elapsed}]",
    )
    .expect("a valid progress template")
    .progress_chars("=> ");
    let stats = Arc::new(WorkerStats::default());
    let mut tasks = tokio::task::JoinSet::new();
    for (run_id, label) in created {
        let bar = bars.add(ProgressBar::new(u64::from(args.iterations)));
        bar.set_style(style.clone());
        bar.set_message(format!("{label:<6} collecting"));
        bar.enable_steady_tick(Duration::from_millis(200));
        tasks.spawn(follow(
            grpc_url.clone(),
            generated.admin.clone(),
            run_id.clone(),
            label,
            bar,
        ));
        let options = WorkerOptions {
            server: grpc_url.clone(),
            run_id: run_id.clone(),
            env: None,
            workers: args.workers_per_run,
            batch_steps: DEFAULT_BATCH_STEPS,
            name: format!("demo-{}", label.to_lowercase()),
            token: Some(generated.worker.clone()),
            tls: Default::default(),
        };
        if args.expert == DemoExpert::HumanSim {
            let person = experts::simulated_person(
                server.http_url(),
                generated.labeler.clone(),
                run_id.clone(),
                track.clone(),
                Duration::from_millis(args.label_delay_ms),
            );
            tasks.spawn(async move { person.await.map(|_| ()) });
        }
        let (shutdown, stats) = (shutdown.clone(), stats.clone());
        tasks.spawn(async move { worker::run_workers(options, shutdown, stats).await });
    }
    while let Some(joined) = tasks.join_next().await {
        joined.context("a demo task panicked")??;
    }
    Ok(())
}

/// The expert's own falls per lap and laps on the runs' track, from the same evaluation
/// starts as the versions.
fn evaluate_the_expert(
    args: &DemoArgs,
    finished: &[(Run, &str)],
) -> anyhow::Result<crate::domain::Evaluation> {
    let env_spec = finished[0]
        .0
        .spec
        .environment
        .clone()
        .context("the demo run has a track")?;
    let mut env = crate::envs::make(&env_spec).map_err(anyhow::Error::msg)?;
    Ok(evaluate_expert(
        env.as_mut(),
        args.seed,
        args.evaluation_episodes,
    ))
}

/// Writes `falls_per_lap.csv` and `falls_per_lap.svg` under `--out`; their paths.
fn write_results(
    args: &DemoArgs,
    finished: &[(Run, &str)],
    expert_falls: f64,
) -> anyhow::Result<(PathBuf, PathBuf)> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let csv_path = args.out.join("falls_per_lap.csv");
    std::fs::write(&csv_path, csv(finished))
        .with_context(|| format!("writing {}", csv_path.display()))?;
    let svg_path = args.out.join("falls_per_lap.svg");
    std::fs::write(&svg_path, plot(finished, expert_falls).to_svg())
        .with_context(|| format!("writing {}", svg_path.display()))?;
    Ok((csv_path, svg_path))
}

/// Per run, the version that scored best on validation.
fn print_best_versions(finished: &[(Run, &str)]) {
    for (run, label) in finished {
        let best = run
            .iterations
            .iter()
            .find(|s| s.policy_version == run.best_version);
        if let Some(best) = best {
            let e = best.evaluation.clone().unwrap_or_default();
            println!(
                "{label}: best version on validation is {} (after iteration {}): {:.2} falls per lap, {:.2} laps",
                run.best_version, best.iteration, e.falls_per_lap, e.laps
            );
        }
    }
}

fn falls(s: &crate::domain::IterationSummary) -> f64 {
    s.evaluation.as_ref().map_or(f64::NAN, |e| e.falls_per_lap)
}

fn laps(s: &crate::domain::IterationSummary) -> f64 {
    s.evaluation.as_ref().map_or(f64::NAN, |e| e.laps)
}

fn print_table(finished: &[(Run, &str)], expert_falls: f64, expert_laps: f64) {
    let [(bc, _), (dagger, _)] = finished else {
        return;
    };
    println!();
    println!("iteration | BC labels  falls/lap  laps | DAgger labels  falls/lap  laps");
    println!("----------+----------------------------+-------------------------------");
    for (b, d) in bc.iterations.iter().zip(&dagger.iterations) {
        println!(
            "{:>9} | {:>9}  {:>9.2}  {:>4.2} | {:>13}  {:>9.2}  {:>4.2}",
            b.iteration,
            b.dataset_size,
            falls(b),
            laps(b),
            d.dataset_size,
            falls(d),
            laps(d)
        );
    }
    println!(
        "   expert | {:>9}  {expert_falls:>9.2}  {expert_laps:>4.2} |",
        "-"
    );
    println!();
}

fn csv(finished: &[(Run, &str)]) -> String {
    let mut out = String::from("algorithm,iteration,policy_version,dataset_size,falls_per_lap,laps,mean_return,fit_seconds\n");
    for (run, label) in finished {
        for s in &run.iterations {
            let e = s.evaluation.clone().unwrap_or_default();
            out.push_str(&format!(
                "{label},{},{},{},{:.4},{:.4},{:.3},{:.6}\n",
                s.iteration,
                s.policy_version,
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

fn plot(finished: &[(Run, &str)], expert_falls: f64) -> Plot {
    let x_max = finished
        .iter()
        .flat_map(|(run, _)| run.iterations.iter().map(|s| s.dataset_size as f64))
        .fold(0.0, f64::max);
    // The expert first, so the learners' lines are drawn over it.
    let mut series = vec![Series {
        name: "expert".into(),
        color: PALETTE[2],
        points: vec![(0.0, expert_falls), (x_max, expert_falls)],
        reference: true,
    }];
    series.extend(finished.iter().enumerate().map(|(k, (run, label))| {
        Series {
            name: label.to_string(),
            color: PALETTE[k % PALETTE.len()],
            points: run
                .iterations
                .iter()
                .map(|s| (s.dataset_size as f64, falls(s)))
                .collect(),
            reference: false,
        }
    }));
    Plot {
        title: "Falls per lap on the track (BC vs DAgger)".into(),
        x_label: "Number of training data (labeled steps)".into(),
        y_label: "Average falls per lap".into(),
        series,
    }
}
