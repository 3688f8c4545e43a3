//! The `apprentice` command line: serve, worker, demo, experiment, bench, health, create-run,
//! runs, export, import.

// The library forbids `unsafe_code`; the binary denies it, so that the one function that calls
// glibc's `mallopt` (`fix_malloc_thresholds`) can allow it for itself.
#![deny(unsafe_code)]

use std::sync::{Arc, OnceLock};

use anyhow::Context;
use clap::{Parser, Subcommand};
use tokio_util::sync::CancellationToken;
use tracing_subscriber::EnvFilter;

use apprentice::config::ServeArgs;
use apprentice::domain::EnvSpec;
use apprentice::worker::{ClientTls, WorkerOptions, WorkerStats, DEFAULT_BATCH_STEPS};

/// Interactive imitation learning as a service.
///
/// A server keeps DAgger's aggregated dataset in SQLite, refits the learner in the background
/// and publishes policy versions; rollout workers stream every step to it over gRPC.
/// Start with `apprentice demo`.
#[derive(Parser)]
#[command(name = "apprentice", version, about, long_about)]
struct Cli {
    /// Log format: text or json. Levels come from RUST_LOG (default: info; warn for demo and bench).
    #[arg(
        long,
        global = true,
        default_value = "text",
        env = "APPRENTICE_LOG_FORMAT"
    )]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// Run the server: gRPC (rollouts, runs, policies, health, reflection) and HTTP (JSON API,
    /// /metrics), over TLS with --tls-cert and --tls-key. Stops cleanly on SIGINT or SIGTERM;
    /// SIGHUP reloads the TLS certificate and the access tokens.
    Serve(ServeArgs),
    /// Run K rollout workers for a run on a built-in simulator. A server with access control
    /// wants a worker token in APPRENTICE_TOKEN.
    Worker(WorkerArgs),
    /// BC vs DAgger on the built-in track, server and workers in this process; prints a table
    /// and writes a CSV and an SVG plot.
    Demo(apprentice::demo::DemoArgs),
    /// Reproduce the papers' comparisons through the real server and workers, over several
    /// seeds: `falls` (DAgger, SMILe, BC, Forward Training), `horizon` (cost against T),
    /// `beta` (DAgger's β schedules), `gating` (DAgger, HG-DAgger, query-efficient), `guitar`
    /// (MM, FILTER, GUITAR and BC on the blocked-path and finite-data mazes; use --seeds 5),
    /// `ppo` (the same on the continuous `reach`, PPO as the RL player). Writes CSV, SVG and a
    /// markdown table.
    Experiment(apprentice::experiment::ExperimentArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(apprentice::bench::BenchCommand),
    /// Check the server's gRPC health (grpc.health.v1): exit 0 when it is serving, 1 when not.
    /// For container health checks, and (with --wait) for scripts that start a server.
    Health {
        /// The server's gRPC URL.
        #[arg(
            long,
            env = "APPRENTICE_SERVER",
            default_value = "http://127.0.0.1:50051"
        )]
        server: String,
        /// Wait up to this many seconds for the server to be serving (asking every 200 ms)
        /// before saying it is not: for a script that has just started one.
        #[arg(long, value_name = "SECONDS", default_value_t = 0.0)]
        wait: f64,
        #[command(flatten)]
        tls: ClientTls,
    },
    /// Create a run from a spec file (the JSON of POST /v1/runs) and print its id. Needs an
    /// admin token in APPRENTICE_TOKEN when the server has access control.
    CreateRun {
        /// The run spec, JSON.
        spec: std::path::PathBuf,
        /// Print the id of the run of this name instead of creating another, if there is one
        /// (the newest of that name; its spec must be this one). Safe to run from several
        /// places at once: the run is created once.
        #[arg(long)]
        if_absent: bool,
        /// The server's gRPC URL.
        #[arg(
            long,
            env = "APPRENTICE_SERVER",
            default_value = "http://127.0.0.1:50051"
        )]
        server: String,
        #[command(flatten)]
        tls: ClientTls,
    },
    /// List, cancel, archive and delete runs. Every command but `list` needs an admin token
    /// in APPRENTICE_TOKEN when the server has access control (`list` takes any token).
    Runs(RunsArgs),
    /// TLS files for a deployment without a CA of its own.
    #[command(subcommand)]
    Tls(TlsCommand),
    /// What a run has learned, in the field's formats: `export policy` writes a version as
    /// ONNX, `export dataset` its D as a LeRobotDataset.
    #[command(subcommand)]
    Export(apprentice::ops::export::ExportCommand),
    /// Bring data recorded elsewhere into a run.
    #[command(subcommand)]
    Import(ImportCommand),
}

#[derive(Subcommand)]
enum ImportCommand {
    /// Upload a LeRobotDataset's frames (observation.state, action, episode_index,
    /// frame_index) as an expert or offline dataset of a run, for BC, GUITAR, FILTER and MM.
    /// Needs an admin token in APPRENTICE_TOKEN when the server has access control.
    Dataset(apprentice::ops::dataset::ImportDatasetArgs),
}

#[derive(Subcommand)]
enum TlsCommand {
    /// Make a private CA and a server certificate it issues: writes ca.pem (for the clients'
    /// --ca-file), cert.pem and key.pem (for serve's --tls-cert and --tls-key) and, with
    /// --client, client.pem and client-key.pem (for --client-cert and --client-key, trusted by
    /// serve --tls-client-ca ca.pem). The CA's key is not kept.
    SelfSigned {
        /// The folder to write them in (made if missing).
        #[arg(long)]
        out: std::path::PathBuf,
        /// A name or IP address the server is reached by; repeat for several.
        #[arg(long = "host", required = true)]
        hosts: Vec<String>,
        /// Days the certificates are valid.
        #[arg(long, default_value_t = 365)]
        days: u32,
        /// Also issue a client certificate.
        #[arg(long)]
        client: bool,
        /// Leave the folder as it is when it already holds a cert.pem (a one-shot container
        /// started again keeps the CA its clients trust).
        #[arg(long)]
        if_absent: bool,
    },
}

#[derive(clap::Args)]
struct RunsArgs {
    /// The server's gRPC URL.
    #[arg(
        long,
        global = true,
        env = "APPRENTICE_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    server: String,
    #[command(flatten)]
    tls: ClientTls,
    #[command(subcommand)]
    command: RunsCommand,
}

#[derive(Subcommand)]
enum RunsCommand {
    /// Print the runs as a table: id, name, status, iteration, steps, when a worker was last
    /// seen, archived. A collecting run with no worker seen for five minutes says `(stale)`.
    List {
        /// Also the archived runs.
        #[arg(long)]
        all: bool,
    },
    /// Stop a run that is still running: its status becomes `cancelled`, its trainer stops,
    /// its workers are told in their acks and return, and its data and versions stay.
    /// Cancelling a completed or failed run is an error; a cancelled one is left as it is.
    Cancel {
        /// The run's id (`run-…`).
        run: String,
    },
    /// Remove a finished run (completed, failed or cancelled) with all its data: steps,
    /// labels, frames, versions, evaluations, datasets. It cannot be undone. A running run is
    /// refused unless --force, which cancels it first.
    Delete {
        /// The run's id (`run-…`).
        run: String,
        /// Cancel the run first if it is still running.
        #[arg(long)]
        force: bool,
    },
    /// Hide a run from `runs list`, the dashboard and ListRuns (they show it with --all /
    /// include_archived); --undo brings it back. The run itself is untouched.
    Archive {
        /// The run's id (`run-…`).
        run: String,
        /// Clear the flag instead.
        #[arg(long)]
        undo: bool,
    },
}

#[derive(clap::Args)]
struct WorkerArgs {
    /// The server's gRPC URL, or several replicas' as a comma list
    /// (`http://10.0.0.5:50051,http://10.0.0.6:50051`, or gRPC's `ipv4:10.0.0.5:50051,10.0.0.6:50051`):
    /// calls go to one at a time, and move to the next when it stops answering; sessions resume
    /// there.
    #[arg(
        long,
        env = "APPRENTICE_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    server: String,
    /// The run to collect for.
    #[arg(long, env = "APPRENTICE_RUN", required_unless_present = "run_name")]
    run: Option<String>,
    /// Or: the name of the run, waiting until one of that name exists (the newest wins).
    #[arg(long, env = "APPRENTICE_RUN_NAME", conflicts_with = "run")]
    run_name: Option<String>,
    /// Built-in environment (track or cartpole); defaults to the run's.
    #[arg(long)]
    env: Option<String>,
    /// Parallel workers, each with its own session and simulator.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Steps per batch.
    #[arg(long, default_value_t = DEFAULT_BATCH_STEPS)]
    batch_steps: usize,
    /// Name prefix reported to the server.
    #[arg(long, default_value = "worker")]
    name: String,
    #[command(flatten)]
    tls: ClientTls,
}

/// The worker's bearer token, from the environment only (command lines are visible to other
/// users of the machine).
const WORKER_TOKEN_ENV: &str = "APPRENTICE_TOKEN";

fn init_tracing(format: LogFormat, default_level: &str) {
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_level));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
    for parameter in MALLOPT_REFUSED.get().into_iter().flatten() {
        tracing::warn!(
            parameter,
            "glibc malloc refused mallopt({parameter}, 128 KiB); that threshold stays adaptive, so freed memory may be kept longer"
        );
    }
}

/// Cancels `token` on SIGINT or SIGTERM.
fn cancel_on_signal(token: CancellationToken) {
    tokio::spawn(async move {
        let ctrl_c = tokio::signal::ctrl_c();
        #[cfg(unix)]
        {
            let mut term =
                match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                    Ok(term) => term,
                    Err(err) => {
                        tracing::error!(error = %err, "cannot listen for SIGTERM");
                        let _ = ctrl_c.await;
                        token.cancel();
                        return;
                    }
                };
            tokio::select! {
                _ = ctrl_c => {}
                _ = term.recv() => {}
            }
        }
        #[cfg(not(unix))]
        let _ = ctrl_c.await;
        tracing::info!("shutdown requested: draining");
        token.cancel();
    });
}

/// Reloads the server's TLS certificate and access tokens on every SIGHUP.
fn reload_on_hangup(reloader: apprentice::server::Reloader) {
    #[cfg(unix)]
    tokio::spawn(async move {
        use tokio::signal::unix::{signal, SignalKind};
        let mut hangups = match signal(SignalKind::hangup()) {
            Ok(hangups) => hangups,
            Err(err) => {
                tracing::error!(error = %err, "cannot listen for SIGHUP; the files are still watched");
                return;
            }
        };
        while hangups.recv().await.is_some() {
            tracing::info!("SIGHUP: reloading the TLS certificate and the access tokens");
            reloader.reload();
        }
    });
    #[cfg(not(unix))]
    drop(reloader);
}

fn main() -> anyhow::Result<()> {
    let _ = MALLOPT_REFUSED.set(fix_malloc_thresholds());
    let cli = Cli::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let result = runtime.block_on(run(cli));
    // Blocking work still running (a long evaluation) does not hold up the exit.
    runtime.shutdown_timeout(std::time::Duration::from_secs(5));
    result
}

/// Fixes glibc malloc's mmap and trim thresholds at their defaults (128 KiB), before any
/// thread exists, unless the environment sets malloc's tunables itself. Returns the names of
/// the parameters malloc refused (logged once tracing is up, by [`init_tracing`]).
///
/// glibc raises its mmap threshold to the size of each large block freed (up to 32 MiB) and the
/// trim threshold to twice that, so after a few pages of a fit every arena keeps up to 64 MiB
/// of freed memory instead of giving it back. Measured with `bench scale --steps 600000`, the
/// memory in use stayed at 35 MiB while the arenas' grew from 64 to 104 MiB, and the server's
/// peak from 94 MiB at 60,000 steps to 162 MiB at 600,000; with the thresholds fixed it went
/// from 91 to 104 MiB. Blocks of 128 KiB and more are then mapped and unmapped each time, a
/// few per page of 8,192 rows.
///
/// The crate's only `unsafe`: the binary denies `unsafe_code` (the library forbids it), and
/// this one function allows it, for the FFI call (`forbid` could not be lifted here).
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)]
fn fix_malloc_thresholds() -> Vec<&'static str> {
    const DEFAULT_THRESHOLD: libc::c_int = 128 * 1024;
    let tuned = [
        "GLIBC_TUNABLES",
        "MALLOC_MMAP_THRESHOLD_",
        "MALLOC_TRIM_THRESHOLD_",
    ]
    .iter()
    .any(|name| std::env::var_os(name).is_some());
    if tuned {
        return Vec::new();
    }
    let parameters = [
        ("M_MMAP_THRESHOLD", libc::M_MMAP_THRESHOLD),
        ("M_TRIM_THRESHOLD", libc::M_TRIM_THRESHOLD),
    ];
    parameters
        .into_iter()
        .filter(|&(_, parameter)| {
            // SAFETY: mallopt only sets one of malloc's parameters (it takes malloc's own
            // locks); it is called with constants glibc documents, before the runtime starts
            // any thread. It returns 1 on success and 0 on error.
            unsafe { libc::mallopt(parameter, DEFAULT_THRESHOLD) != 1 }
        })
        .map(|(name, _)| name)
        .collect()
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn fix_malloc_thresholds() -> Vec<&'static str> {
    Vec::new()
}

/// The malloc parameters [`fix_malloc_thresholds`] could not set, for [`init_tracing`] to warn
/// about (nothing logs before tracing is set up).
static MALLOPT_REFUSED: OnceLock<Vec<&'static str>> = OnceLock::new();

async fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(args) => {
            init_tracing(cli.log_format, "info");
            let options = args.resolve()?;
            let shutdown = CancellationToken::new();
            cancel_on_signal(shutdown.clone());
            let server = apprentice::server::start(options, shutdown).await?;
            reload_on_hangup(server.reloader());
            server.wait().await
        }
        Command::Worker(args) => {
            init_tracing(cli.log_format, "info");
            worker(args).await
        }
        Command::Demo(args) => {
            init_tracing(cli.log_format, "warn");
            apprentice::demo::run(args).await
        }
        Command::Health { server, wait, tls } => health(&server, wait, &tls).await,
        Command::Tls(TlsCommand::SelfSigned {
            out,
            hosts,
            days,
            client,
            if_absent,
        }) => {
            if if_absent && out.join("cert.pem").is_file() {
                eprintln!("{} already holds cert.pem; left as it is", out.display());
                return Ok(());
            }
            for file in apprentice::ops::self_signed::write(&out, &hosts, days, client)? {
                println!("{}", file.display());
            }
            Ok(())
        }
        Command::CreateRun {
            spec,
            if_absent,
            server,
            tls,
        } => {
            init_tracing(cli.log_format, "warn");
            let token = token_from_env();
            let id = apprentice::ops::create_run(&server, token.as_deref(), &tls, &spec, if_absent)
                .await?;
            println!("{id}");
            Ok(())
        }
        Command::Experiment(args) => {
            init_tracing(cli.log_format, "warn");
            apprentice::experiment::run(args).await
        }
        Command::Runs(args) => {
            init_tracing(cli.log_format, "warn");
            runs(args).await
        }
        Command::Export(command) => {
            init_tracing(cli.log_format, "warn");
            apprentice::ops::export::run(command).await
        }
        Command::Bench(command) => {
            init_tracing(cli.log_format, "warn");
            apprentice::bench::run(command).await
        }
        Command::Import(ImportCommand::Dataset(args)) => {
            init_tracing(cli.log_format, "warn");
            let token = token_from_env();
            let imported =
                apprentice::ops::dataset::import_dataset(&args, token.as_deref()).await?;
            println!(
                "imported {} into {} ({} transitions, {} episodes; {} unlabeled rows left out)",
                imported.name,
                args.run,
                imported.transitions,
                imported.episodes,
                imported.unlabeled_rows
            );
            Ok(())
        }
    }
}

/// The token in [`WORKER_TOKEN_ENV`], when it is set and not empty.
fn token_from_env() -> Option<String> {
    std::env::var(WORKER_TOKEN_ENV)
        .ok()
        .filter(|t| !t.is_empty())
}

/// `apprentice worker`: finds the run, runs the workers until it completes or a signal comes,
/// and prints their counters.
async fn worker(args: WorkerArgs) -> anyhow::Result<()> {
    let shutdown = CancellationToken::new();
    cancel_on_signal(shutdown.clone());
    let token = token_from_env();
    let run_id = match (args.run, args.run_name) {
        (Some(id), _) => id,
        (None, Some(name)) => {
            apprentice::ops::wait_for_run(&args.server, token.as_deref(), &args.tls, &name).await?
        }
        (None, None) => anyhow::bail!("give --run or --run-name"),
    };
    let options = WorkerOptions {
        server: args.server,
        run_id,
        env: args.env.map(|name| EnvSpec {
            name,
            seed: 0,
            horizon: None,
            image: None,
        }),
        workers: args.workers,
        batch_steps: args.batch_steps.max(1),
        name: args.name,
        token,
        tls: args.tls.clone(),
    };
    let stats = Arc::new(WorkerStats::default());
    apprentice::worker::run_workers(options, shutdown, stats.clone())
        .await
        .context("the workers stopped")?;
    let load = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
    println!(
        "workers done: {} episodes, {} steps, {} batches resent after {} reconnects",
        load(&stats.episodes),
        load(&stats.steps),
        load(&stats.resent_batches),
        load(&stats.reconnects)
    );
    Ok(())
}

/// `apprentice runs …`: one call to the server, its answer printed.
async fn runs(args: RunsArgs) -> anyhow::Result<()> {
    let token = token_from_env();
    let (server, token) = (args.server.as_str(), token.as_deref());
    match args.command {
        RunsCommand::List { all } => {
            let runs = apprentice::ops::list_runs(server, token, &args.tls, all).await?;
            println!(
                "{}",
                apprentice::ops::runs_table(&runs, apprentice::clock::now_ms())
            );
        }
        RunsCommand::Cancel { run } => {
            apprentice::ops::cancel_run(server, token, &args.tls, &run).await?;
            println!("cancelled {run}");
        }
        RunsCommand::Delete { run, force } => {
            let steps = apprentice::ops::delete_run(server, token, &args.tls, &run, force).await?;
            println!("deleted {run} ({steps} steps)");
        }
        RunsCommand::Archive { run, undo } => {
            apprentice::ops::archive_run(server, token, &args.tls, &run, !undo).await?;
            println!("{} {run}", if undo { "unarchived" } else { "archived" });
        }
    }
    Ok(())
}

/// `apprentice health`: prints whether the server is serving; exits 1 when it is not.
async fn health(server: &str, wait_seconds: f64, tls: &ClientTls) -> anyhow::Result<()> {
    if !wait_seconds.is_finite() || wait_seconds < 0.0 {
        anyhow::bail!("--wait: {wait_seconds} is not a number of seconds (0 or more)");
    }
    let deadline = tokio::time::Instant::now()
        + std::time::Duration::from_secs_f64(wait_seconds.min(86_400.0));
    let mut answer = apprentice::ops::health(server, tls).await;
    while !matches!(answer, Ok(true)) && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
        answer = apprentice::ops::health(server, tls).await;
    }
    match answer {
        Ok(true) => {
            println!("serving");
            Ok(())
        }
        Ok(false) => {
            println!("not serving");
            std::process::exit(1)
        }
        Err(err) => {
            eprintln!("{err:#}");
            std::process::exit(1)
        }
    }
}
