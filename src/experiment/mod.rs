//! `apprentice experiment NAME`: the papers' comparisons, run through the real server and
//! workers (one process, loopback gRPC, one SQLite file), over several seeds, written as CSV,
//! SVG plots and a markdown table.
//!
//! One file per experiment, each with its trial list and its report:
//!
//! - `falls.rs`: falls per lap against the number of training data on `track` for DAgger,
//!   SMILe, BC and Forward Training (Figure 2 of the DAgger paper).
//! - `horizon.rs`: total cost over T steps against the horizon T for BC and DAgger, with the
//!   log-log slope: the reduction argument bounds BC's cost by O(εT²) and DAgger's by O(εT).
//! - `beta.rs`: DAgger with several β schedules (Figure 4 of the DAgger paper).
//! - `gating.rs`: return against labels asked for DAgger, HG-DAgger and the query-efficient
//!   variant.
//! - `guitar.rs`: MM, FILTER, GUITAR and the BC baselines on the blocked-path maze and the
//!   finite-data open maze (Figures 3 and 2 of the GUITAR paper), with the maze datasets.
//! - `ppo.rs`: the same algorithms with PPO as the RL player on the continuous `reach` and on
//!   `track`, with the perturbed-expert recordings.
//!
//! This file runs them: the trial runner (one loopback server, `--parallel` runs at a time,
//! each driven by `apprentice worker` code) and [`upload`]. What they share has files of its
//! own: `args.rs` the command's arguments, `trial.rs` the `Trial` a comparison is made of and
//! what a finished one leaves, `report.rs` the shared tables, curves, CSV and plots.
//!
//! Every trial is one run created over gRPC; the numbers are the server's own evaluations
//! (β = 0 episodes of each version), except the horizon experiment's cost, which rolls out the
//! final published policy here.

mod args;
mod beta;
mod falls;
mod gating;
mod guitar;
mod horizon;
mod ppo;
mod report;
mod trial;

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use tokio_util::sync::CancellationToken;

use crate::domain::{DatasetKind, Transition};
use crate::proto as pb;
use crate::server::{self, ServeOptions};
use crate::worker::{self, WorkerOptions, WorkerStats, DEFAULT_BATCH_STEPS};
use trial::{Outcome, Trial};

pub use args::{ExperimentArgs, ExperimentName};
pub use guitar::{finite_data_datasets, maze_datasets};
pub use ppo::record_expert;

// Each experiment's own file makes its trials and its report.
impl ExperimentName {
    /// The experiment's trials for one seed.
    fn trials(self, args: &ExperimentArgs, seed: u64) -> anyhow::Result<Vec<Trial>> {
        match self {
            ExperimentName::Falls => falls::trials(args, seed),
            ExperimentName::Horizon => horizon::trials(args, seed),
            ExperimentName::Beta => beta::trials(args, seed),
            ExperimentName::Gating => gating::trials(args, seed),
            ExperimentName::Guitar => guitar::trials(seed),
            ExperimentName::Ppo => ppo::trials(args, seed),
            ExperimentName::All => anyhow::bail!("`all` is run one experiment at a time"),
        }
    }

    /// The experiment's report on its finished trials.
    fn report(self, outcomes: &[Outcome]) -> anyhow::Result<report::Report> {
        Ok(match self {
            ExperimentName::Falls => falls::report(outcomes),
            ExperimentName::Beta => beta::report(outcomes),
            ExperimentName::Gating => gating::report(outcomes),
            ExperimentName::Horizon => horizon::report(outcomes)?,
            ExperimentName::Guitar => guitar::report(outcomes),
            ExperimentName::Ppo => ppo::report(outcomes),
            ExperimentName::All => unreachable!("split above"),
        })
    }
}

/// Every trial of an experiment, seed by seed.
fn trials(args: &ExperimentArgs, name: ExperimentName) -> anyhow::Result<Vec<Trial>> {
    let mut out = Vec::new();
    for seed in 1..=u64::from(args.seeds) {
        out.extend(name.trials(args, seed)?);
    }
    Ok(out)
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
    let report = name.report(&outcomes)?;
    let written = write_report(args, name, &report)?;
    println!("\n{}", report.markdown);
    println!("wrote {}", written.join(", "));
    println!("done in {:.1} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// Writes `NAME.csv`, `NAME.md` and the plots `NAME{suffix}.svg` under `--out`; the paths
/// written.
fn write_report(
    args: &ExperimentArgs,
    name: ExperimentName,
    report: &report::Report,
) -> anyhow::Result<Vec<String>> {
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
    Ok(written)
}

/// What every trial's task shares: the loopback server's address and tokens, the
/// `--parallel` permits, the progress bar.
#[derive(Clone)]
struct Loopback {
    grpc_url: String,
    admin: String,
    worker_token: String,
    permits: Arc<tokio::sync::Semaphore>,
    bar: ProgressBar,
    shutdown: CancellationToken,
}

/// Runs every trial to completion on one server, `args.parallel` at a time.
async fn run_trials(args: &ExperimentArgs, trials: Vec<Trial>) -> anyhow::Result<Vec<Outcome>> {
    crate::service::remove_database(&args.data_dir)?;
    let shutdown = CancellationToken::new();
    let (tokens, generated) = crate::service::auth::Tokens::generate();
    let server = server::start(
        ServeOptions::loopback(args.data_dir.clone(), tokens),
        shutdown.clone(),
    )
    .await?;
    let loopback = Loopback {
        grpc_url: server.grpc_url(),
        admin: generated.admin.clone(),
        worker_token: generated.worker.clone(),
        permits: Arc::new(tokio::sync::Semaphore::new(args.parallel.max(1))),
        bar: progress_bar(trials.len()),
        shutdown,
    };
    let mut tasks = tokio::task::JoinSet::new();
    for (index, trial) in trials.into_iter().enumerate() {
        tasks.spawn(run_trial(loopback.clone(), index, trial));
    }
    let mut finished = Vec::new();
    while let Some(joined) = tasks.join_next().await {
        finished.push(joined.context("an experiment task panicked")??);
    }
    loopback.bar.finish_and_clear();
    finished.sort_by_key(|(index, _, _)| *index);
    let mut outcomes = Vec::with_capacity(finished.len());
    for (_, trial, run_id) in finished {
        let handle = server.service.runs.run(&run_id)?;
        let run = handle.snapshot();
        let policy = handle.newest_policy().policy.clone();
        outcomes.push(Outcome { trial, run, policy });
    }
    server.shutdown().await?;
    Ok(outcomes)
}

fn progress_bar(runs: usize) -> ProgressBar {
    let bar = ProgressBar::new(runs as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30.cyan/blue} {pos}/{len} runs  {msg}  [{elapsed}]")
            .expect("a valid progress template")
            .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

/// One trial, once a permit is free: creates its run, uploads its datasets and drives it with
/// one worker until it completes; its index, the trial and the run's id.
async fn run_trial(
    loopback: Loopback,
    index: usize,
    trial: Trial,
) -> anyhow::Result<(usize, Trial, String)> {
    let Loopback {
        grpc_url,
        admin,
        worker_token,
        permits,
        bar,
        shutdown,
    } = loopback;
    let _permit = permits.acquire_owned().await?;
    bar.set_message(format!("{} seed {}", trial.group, trial.seed));
    let mut runs = pb::runs_client::RunsClient::new(worker::channel(&grpc_url, Some(&admin))?);
    let created = runs
        .create_run(pb::CreateRunRequest {
            spec: Some(pb::RunSpec::from(&trial.spec)),
            if_absent: false,
        })
        .await
        .with_context(|| format!("creating the {} run (seed {})", trial.group, trial.seed))?
        .into_inner();
    if !trial.datasets.is_empty() {
        let mut rewards =
            pb::rewards_client::RewardsClient::new(worker::channel(&grpc_url, Some(&admin))?);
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
        tls: Default::default(),
    };
    worker::run_workers(options, shutdown, Arc::new(WorkerStats::default())).await?;
    bar.inc(1);
    Ok((index, trial, created.id))
}

/// Streams a dataset to a run over `Rewards.UploadDataset`, 1,000 transitions a chunk.
pub async fn upload(
    rewards: &mut pb::rewards_client::RewardsClient<worker::AuthChannel>,
    run_id: &str,
    name: &str,
    kind: DatasetKind,
    transitions: &[Transition],
) -> anyhow::Result<pb::DatasetInfo> {
    let kind = match kind {
        DatasetKind::Expert => pb::DatasetKind::Expert,
        DatasetKind::Offline => pb::DatasetKind::Offline,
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

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;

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
