//! `apprentice bench ingest` (and `bench fit` in [`fit`], `bench act` in [`act`], `bench scale`
//! in [`scale`]): how many steps per second the server commits when K workers
//! stream over loopback gRPC, against inserting the same rows straight into SQLite through the
//! store and through plain prepared SQLite inserts (the [`sqlite3`] baseline), measured in the
//! same run.

pub mod act;
pub mod fit;
pub mod fit_cnn;
pub mod live;
pub mod scale;
mod setup;
mod sqlite3;

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio_util::sync::CancellationToken;

use crate::domain::step::BatchDigest;
use crate::domain::{Action, Step};
use crate::learn::{FeatureMap, LinearPolicy};
use crate::proto as pb;
use crate::server::convert::step_to_proto;
use crate::server::{self, ServeOptions};
use crate::store::admin::ScratchDatabase;
use crate::store::{DatabaseUrl, Durability, NewBatch, Store};
use crate::worker::uplink::{Uplink, WINDOW};
use setup::{bench_spec, cpu_seconds, open_uplinks, stat_fields, temp_dir, USER_HZ};

#[derive(Debug, Clone, clap::Args)]
pub struct IngestArgs {
    /// Concurrent workers streaming steps.
    #[arg(long, default_value_t = 8)]
    pub workers: usize,
    /// Steps in all (split over the workers).
    #[arg(long, default_value_t = 400_000)]
    pub steps: usize,
    /// Steps per batch.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Observation dimension.
    #[arg(long, default_value_t = 32)]
    pub obs_dim: u32,
    /// Send each observation as uint8 pixels (`observation_bytes`, stored a byte a value), as a
    /// camera's frames are: e.g. `--pixels --obs-dim 13824` for 48 × 48 RGB frames stacked
    /// twice.
    #[arg(long)]
    pub pixels: bool,
    /// Commit durability of both measurements.
    #[arg(long, default_value = "normal")]
    pub durability: Durability,
    /// Also measure gRPC ingest into this PostgreSQL server, through 1 server replica on one
    /// run and through 2 replicas sharing one database, on a run each: a fresh database is
    /// created on it for each measurement and dropped after (the user needs CREATEDB), e.g.
    /// postgres://postgres@127.0.0.1:5432/postgres.
    #[arg(long, env = "APPRENTICE_BENCH_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<DatabaseUrl>,
}

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Steps per second committed over gRPC vs straight into SQLite.
    Ingest(IngestArgs),
    /// Ridge refit time against dataset size, MLP epoch time and CNN samples/s, against
    /// scikit-learn (and, with --torch, PyTorch) on the same data (Python virtual environments
    /// are created under bench/ on first use).
    Fit(Box<fit::FitArgs>),
    /// Latency of `Act` with 1, 16, 256 and 1,024 observations per call, next to a gRPC health
    /// check on the same channel.
    Act(act::ActArgs),
    /// People driving live workers: key press to the worker executing it (p50, p99) with 4
    /// live CartPole workers and 2 people, frame age at the console, and the server's CPU per
    /// live worker, the server in a child process.
    Live(live::LiveArgs),
    /// Peak memory and fit time of a logistic and a ridge run grown through gRPC to N labeled
    /// steps, iteration by iteration, with the server in a child process.
    Scale(scale::ScaleArgs),
}

/// The run the ingest benchmark streams into: [`bench_spec`], with a small MLP for pixels
/// (ridge keeps a d × d matrix, and allows no frame's worth of values).
fn ingest_spec(args: &IngestArgs) -> crate::domain::RunSpec {
    let mut spec = bench_spec(args.obs_dim);
    if args.pixels {
        spec.learner = crate::domain::LearnerSpec::Mlp(crate::domain::NeuralConfig {
            hidden: vec![16],
            ..Default::default()
        });
    }
    spec
}

/// Synthetic labeled steps: episodes of 500 steps, seeded; with `pixels`, observations of
/// uint8 values (b / 255).
fn synthetic_steps(worker: usize, n: usize, obs_dim: u32, pixels: bool) -> Vec<Step> {
    let mut rng = ChaCha8Rng::seed_from_u64(worker as u64);
    let observation = |rng: &mut ChaCha8Rng| -> Vec<f32> {
        if pixels {
            (0..obs_dim)
                .map(|_| f32::from(rng.random::<u8>()) / 255.0)
                .collect()
        } else {
            (0..obs_dim).map(|_| rng.random_range(-1.0..1.0)).collect()
        }
    };
    (0..n)
        .map(|i| {
            let action = Action::Continuous(vec![
                rng.random_range(-1.0..1.0),
                rng.random_range(0.0..1.0),
            ]);
            Step {
                episode: (i / 500) as u64 + 1,
                t: (i % 500) as u32,
                observation: observation(&mut rng),
                executed_action: action.clone(),
                learner_action: Some(action.clone()),
                expert_label: Some(action),
                reward: 1.0,
                done: i % 500 == 499,
                policy_version: 1,
                beta: 1.0,
                expert_executed: true,
                simulator_state: Vec::new(),
                aggregate: true,
                takeover: false,
                observation_bytes: pixels,
                frame: None,
            }
        })
        .collect()
}

pub async fn run(command: BenchCommand) -> anyhow::Result<()> {
    let args = match command {
        BenchCommand::Ingest(args) => args,
        BenchCommand::Fit(args) => {
            return tokio::task::spawn_blocking(move || fit::run(*args)).await?
        }
        BenchCommand::Act(args) => return act::run(args).await,
        BenchCommand::Scale(args) => return scale::run(args).await,
        BenchCommand::Live(args) => return live::run(args).await,
    };
    anyhow::ensure!(
        args.workers > 0 && args.batch > 0 && args.steps > 0,
        "workers, batch and steps must be positive"
    );
    let per_worker = args.steps / args.workers;
    println!(
        "bench ingest: {} workers x {} steps, batches of {}, observation dimension {}, durability {:?}",
        args.workers, per_worker, args.batch, args.obs_dim, args.durability
    );
    let mut data: Vec<Vec<Step>> = (0..args.workers)
        .map(|w| synthetic_steps(w, per_worker, args.obs_dim, args.pixels))
        .collect();
    let total = (per_worker * args.workers) as f64;
    let grpc_dir = temp_dir("grpc");
    let over_sqlite = over_grpc(&args, &data, total, &grpc_dir, &[]).await?;
    let grpc_seconds = over_sqlite.seconds;
    let direct_dir = temp_dir("direct");
    let direct_seconds = straight_into_sqlite(&args, &data, total, &direct_dir).await?;
    let plain_dir = temp_dir("plain");
    // The PostgreSQL measurements after it stream the same steps again.
    let plain_data = match args.database_url {
        Some(_) => data.clone(),
        None => std::mem::take(&mut data),
    };
    let plain_seconds = sqlite3::plain_sqlite(
        args.durability,
        args.obs_dim,
        args.batch,
        plain_data,
        total,
        &plain_dir,
    )
    .await?;
    print_rates(&args, total, [grpc_seconds, direct_seconds, plain_seconds]);
    for dir in [grpc_dir, direct_dir, plain_dir] {
        let _ = std::fs::remove_dir_all(dir);
    }
    match &args.database_url {
        Some(DatabaseUrl::Postgres(url)) => {
            postgres_rates(&args, &data, total, url, &over_sqlite).await
        }
        Some(DatabaseUrl::Sqlite(_)) => {
            anyhow::bail!(
                "--database-url: the SQLite figures are measured anyway; give a postgres:// URL"
            )
        }
        None => Ok(()),
    }
}

/// gRPC ingest into PostgreSQL through 1 replica on one run and 2 replicas on a run each,
/// each on a database of its own made for it on `url`'s server, beside the SQLite figure of
/// the same run.
async fn postgres_rates(
    args: &IngestArgs,
    data: &[Vec<Step>],
    total: f64,
    url: &str,
    sqlite: &Measured,
) -> anyhow::Result<()> {
    let sqlite_seconds = sqlite.seconds;
    let mut rows = Vec::new();
    for replicas in [1usize, 2] {
        let name = format!(
            "apprentice_bench_{}_{}_{replicas}",
            std::process::id(),
            crate::clock::now_ms()
        );
        let database = ScratchDatabase::create(url, &name).await?;
        let dir = temp_dir("postgres");
        let servers = vec![database.url.clone(); replicas];
        let measured = over_grpc(args, data, total, &dir, &servers).await;
        let _ = std::fs::remove_dir_all(dir);
        database.drop().await?;
        rows.push((replicas, measured?));
    }
    let rate = |seconds: f64| total / seconds;
    println!();
    println!(
        "path                                   steps    seconds    steps/s  x SQLite   ack p50   ack p99   CPU us/step: PostgreSQL  this process"
    );
    println!(
        "gRPC -> SQLite                     {:>9}   {:>8.3}   {:>8.0}      1.00",
        total,
        sqlite_seconds,
        rate(sqlite_seconds)
    );
    for (replicas, m) in &rows {
        let per_step =
            |cpu: Option<f64>| cpu.map_or("n/a".to_string(), |s| format!("{:.1}", s * 1e6 / total));
        println!(
            "gRPC -> PostgreSQL, {replicas} replica{} {} {:>9}   {:>8.3}   {:>8.0}      {:.2}  {:>6.1}ms  {:>6.1}ms   {:>23}  {:>12}",
            if *replicas == 1 { " " } else { "s" },
            if *replicas == 1 { "on 1 run " } else { "on 2 runs" },
            total,
            m.seconds,
            rate(m.seconds),
            sqlite_seconds / m.seconds,
            m.ack_ms(0.50),
            m.ack_ms(0.99),
            per_step(m.postgres_cpu),
            per_step(Some(m.process_cpu)),
        );
    }
    let megabytes = |m: &Measured| m.bytes_per_step * 1e6 / (1 << 20) as f64;
    println!();
    println!(
        "database size per million steps ({} {} an observation): SQLite {:.0} MiB, PostgreSQL {:.0} MiB",
        args.obs_dim,
        if args.pixels { "uint8 pixels" } else { "f32 values" },
        megabytes(sqlite),
        megabytes(&rows[0].1)
    );
    println!();
    println!(
        "The replicas run in this process, each with its own pool, committer and ports; the \
         workers are split between them, and with 2 replicas each replica's workers stream to \
         a run of their own. A run's group commits are serialised across replicas (its advisory \
         lock keeps its step ids in commit order); groups of different runs commit side by side. \
         ack: from a batch's send to its ack, with {WINDOW} batches in flight per worker. CPU: \
         PostgreSQL's processes on this machine (n/a when the server runs elsewhere), and this \
         process (the replicas and the workers) per committed step."
    );
    Ok(())
}

/// What one gRPC measurement saw.
struct Measured {
    seconds: f64,
    /// Each batch's time from its send to its ack.
    acks: Vec<std::time::Duration>,
    /// CPU seconds PostgreSQL's processes on this machine spent meanwhile.
    postgres_cpu: Option<f64>,
    /// CPU seconds this process spent meanwhile.
    process_cpu: f64,
    /// The database's size per step stored: PostgreSQL's `steps` with its indexes and TOAST,
    /// or the SQLite file with its WAL.
    bytes_per_step: f64,
}

impl Measured {
    /// The `q` quantile of the ack latencies, in milliseconds.
    fn ack_ms(&self, q: f64) -> f64 {
        let mut acks = self.acks.clone();
        acks.sort_unstable();
        let Some(last) = acks.len().checked_sub(1) else {
            return 0.0;
        };
        acks[((last as f64) * q).round() as usize].as_secs_f64() * 1e3
    }
}

/// The first measurement, over gRPC: a real server on loopback (its database in `dir`), or
/// one replica per entry of `databases` (each of them the same PostgreSQL database) with a run
/// each, K sessions streaming concurrently, split over the replicas; the seconds until every
/// step is committed, each batch's ack latency and the CPU spent.
async fn over_grpc(
    args: &IngestArgs,
    data: &[Vec<Step>],
    total: f64,
    dir: &Path,
    databases: &[DatabaseUrl],
) -> anyhow::Result<Measured> {
    let shutdown = CancellationToken::new();
    let (tokens, generated) = crate::service::auth::Tokens::generate();
    let (admin_token, worker_token) = (generated.admin.clone(), generated.worker.clone());
    let mut servers = Vec::new();
    let databases: Vec<Option<DatabaseUrl>> = if databases.is_empty() {
        vec![None]
    } else {
        databases.iter().cloned().map(Some).collect()
    };
    let postgres_url = databases.iter().find_map(|d| match d {
        Some(DatabaseUrl::Postgres(url)) => Some(url.clone()),
        _ => None,
    });
    for database_url in databases {
        servers.push(
            server::start(
                ServeOptions {
                    durability: args.durability,
                    database_url,
                    max_batch_steps: args
                        .batch
                        .max(crate::service::DEFAULT_MAX_BATCH_STEPS as usize)
                        as u32,
                    ..ServeOptions::loopback(dir.to_path_buf(), tokens.clone())
                },
                shutdown.clone(),
            )
            .await?,
        );
    }
    let server = &servers[0];
    let admin = crate::worker::channel(&server.grpc_url(), Some(&admin_token))?;
    let channels = servers
        .iter()
        .map(|s| crate::worker::channel(&s.grpc_url(), Some(&worker_token)))
        .collect::<Result<Vec<_>, _>>()?;
    // With replicas, a run per replica: groups of different runs commit side by side.
    let mut run_ids = Vec::new();
    for _ in 0..servers.len() {
        let run = pb::runs_client::RunsClient::new(admin.clone())
            .create_run(pb::CreateRunRequest {
                spec: Some(pb::RunSpec::from(&ingest_spec(args))),
                if_absent: false,
            })
            .await?
            .into_inner();
        run_ids.push(run.id);
    }
    let uplinks = open_uplinks(&channels, &run_ids, args.workers).await?;
    let encoded: Vec<Vec<Vec<pb::Step>>> = data
        .iter()
        .map(|steps| {
            steps
                .chunks(args.batch)
                .map(|c| c.iter().map(step_to_proto).collect())
                .collect()
        })
        .collect();
    let (postgres_before, process_before) = (postgres_cpu_seconds(), process_cpu_seconds());
    let started = Instant::now();
    let acks = stream(uplinks, encoded).await?;
    let seconds = started.elapsed().as_secs_f64();
    let postgres_cpu = postgres_cpu_seconds()
        .zip(postgres_before)
        .map(|(after, before)| after - before);
    let process_cpu = process_cpu_seconds() - process_before;
    let mut committed = 0;
    for run_id in &run_ids {
        let handle = server.service.runs.run(run_id)?;
        committed += server.service.aggregate.count_steps(&handle).await?;
    }
    anyhow::ensure!(
        committed as f64 == total,
        "committed {committed} of {total} steps"
    );
    for server in servers {
        server.shutdown().await?;
    }
    let stored_bytes = match postgres_url {
        Some(url) => crate::store::admin::steps_table_bytes(&url).await? as f64,
        None => ["", "-wal"]
            .iter()
            .filter_map(|suffix| {
                std::fs::metadata(dir.join(format!("{}{suffix}", crate::store::DATABASE_FILE))).ok()
            })
            .map(|m| m.len() as f64)
            .sum(),
    };
    Ok(Measured {
        seconds,
        acks,
        postgres_cpu,
        process_cpu,
        bytes_per_step: stored_bytes / total,
    })
}

/// CPU seconds (user and system) the PostgreSQL processes on this machine have spent, those
/// that ended included (their parent's children's times): `None` when there are none.
fn postgres_cpu_seconds() -> Option<f64> {
    let mut ticks = 0u64;
    let mut found = false;
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else {
            continue;
        };
        if let Some((comm, fields)) = stat_fields(&stat) {
            if comm == "postgres" {
                found = true;
                // utime, stime, cutime, cstime: fields 14 to 17 of proc(5), 11 to 14 after the state.
                ticks += fields.iter().skip(10).take(4).sum::<u64>();
            }
        }
    }
    found.then(|| ticks as f64 / USER_HZ)
}

/// CPU seconds (user and system) this process has spent.
fn process_cpu_seconds() -> f64 {
    cpu_seconds("self")
}

/// Every uplink sends its batches and flushes, all at the same time; returns each batch's
/// time from its send to its ack.
async fn stream(
    uplinks: Vec<Uplink>,
    encoded: Vec<Vec<Vec<pb::Step>>>,
) -> anyhow::Result<Vec<std::time::Duration>> {
    let mut tasks = tokio::task::JoinSet::new();
    for (mut uplink, batches) in uplinks.into_iter().zip(encoded) {
        tasks.spawn(async move {
            // The uplink numbers its batches 1, 2, …; an ack settles its sequence and all
            // before it.
            let mut sent = std::collections::VecDeque::new();
            let mut latencies = Vec::with_capacity(batches.len());
            let mut settle =
                |acks: Vec<pb::BatchAck>, sent: &mut std::collections::VecDeque<(u64, Instant)>| {
                    for ack in acks {
                        while sent.front().is_some_and(|&(s, _)| s <= ack.sequence) {
                            if let Some((_, at)) = sent.pop_front() {
                                latencies.push(at.elapsed());
                            }
                        }
                    }
                };
            for (k, batch) in batches.into_iter().enumerate() {
                sent.push_back((k as u64 + 1, Instant::now()));
                let acks = uplink.send(batch).await?;
                settle(acks, &mut sent);
            }
            let acks = uplink.flush().await?;
            settle(acks, &mut sent);
            Ok::<_, tonic::Status>(latencies)
        });
    }
    let mut latencies = Vec::new();
    while let Some(joined) = tasks.join_next().await {
        latencies.extend(joined.context("a bench worker panicked")??);
    }
    Ok(latencies)
}

/// The second measurement, straight into SQLite: the same rows through the store (its
/// database in `dir`), one transaction per batch; the seconds the inserts took.
async fn straight_into_sqlite(
    args: &IngestArgs,
    data: &[Vec<Step>],
    total: f64,
    dir: &Path,
) -> anyhow::Result<f64> {
    let store = Store::open(dir, args.durability).await?;
    let spec = ingest_spec(args);
    let map = FeatureMap::new(&spec.feature_map, args.obs_dim as usize)?;
    let row = store
        .create_run(
            "bench-direct",
            &spec,
            0,
            &crate::learn::model::Policy::linear(LinearPolicy::initial(
                map,
                spec.action_space.clone(),
            )),
        )
        .await?;
    let mut sessions = Vec::new();
    for w in 0..args.workers {
        sessions.push(
            store
                .open_session(row.key, &format!("direct-{w}"), "bench", 0, 0)
                .await?,
        );
    }
    // The batches are made before the clock starts; each session commits its own in order,
    // all sessions at once, as the server's streams do.
    let batches: Vec<(i64, Vec<Vec<Step>>)> = sessions
        .iter()
        .zip(data)
        .map(|(session, steps)| {
            let batches = steps.chunks(args.batch).map(<[Step]>::to_vec).collect();
            (session.key, batches)
        })
        .collect();
    let started = Instant::now();
    let mut tasks = tokio::task::JoinSet::new();
    for (session_key, batches) in batches {
        let (store, run_key) = (store.clone(), row.key);
        tasks.spawn(async move {
            for (k, steps) in batches.into_iter().enumerate() {
                store
                    .append_batch(NewBatch {
                        run_key,
                        session_key,
                        sequence: k as u64 + 1,
                        digest: BatchDigest::of(&steps),
                        steps,
                        uncertainty: Vec::new(),
                        label_budget: None,
                        cut: None,
                        now_ms: 0,
                    })
                    .await?;
            }
            Ok::<_, crate::store::StoreError>(())
        });
    }
    while let Some(joined) = tasks.join_next().await {
        joined.context("a bench session panicked")??;
    }
    let direct_seconds = started.elapsed().as_secs_f64();
    anyhow::ensure!(
        store.count_steps(row.key).await? as f64 == total,
        "the direct insert lost rows"
    );
    store.close().await;
    Ok(direct_seconds)
}

fn print_rates(args: &IngestArgs, total: f64, [grpc, direct, plain]: [f64; 3]) {
    let rate = |seconds: f64| total / seconds;
    println!();
    println!("path                      steps      seconds   steps/s");
    println!(
        "gRPC, {:>2} workers      {:>9}   {:>8.3}   {:>9.0}",
        args.workers,
        total,
        grpc,
        rate(grpc)
    );
    println!(
        "SQLite direct (store)   {:>9}   {:>8.3}   {:>9.0}",
        total,
        direct,
        rate(direct)
    );
    println!(
        "plain SQLite inserts    {:>9}   {:>8.3}   {:>9.0}",
        total,
        plain,
        rate(plain)
    );
    println!();
    println!(
        "gRPC / direct = {:.2}   gRPC / plain = {:.2}   (targets: >= 200000 steps/s with 8 workers, >= 1.0 of plain)",
        rate(grpc) / rate(direct),
        rate(grpc) / rate(plain)
    );
}
