//! Shared test support: a real server on 127.0.0.1:0 with a fresh SQLite file, and builders for
//! wire messages. Set TEST_LOG=1 to see the server's logs.
//!
//! With `APPRENTICE_TEST_POSTGRES` set to a PostgreSQL server's URL (`.ci/run` starts a
//! throwaway one), every server of the suite, in process or the real binary, keeps its data
//! in a database of that server instead: one database per data folder, made on first use, so
//! a test that starts a server again on its folder finds its data again, and two servers on
//! one folder share a database as replicas do.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use apprentice::clock::{Clock, SystemClock};
use apprentice::proto as pb;
use apprentice::server::{self, RunningServer, ServeOptions};
use apprentice::worker::AuthChannel;
use tokio_util::sync::CancellationToken;

/// The servers of the tests run with access control on, with one token of each role.
pub const ADMIN_TOKEN: &str = "test-admin-token-0001";
pub const WORKER_TOKEN: &str = "test-worker-token-0001";
pub const LABELER_TOKEN: &str = "test-labeler-token-001";

/// An HTTP client that presents `token`.
pub fn http_as(token: &str) -> reqwest::Client {
    let mut headers = reqwest::header::HeaderMap::new();
    headers.insert(
        reqwest::header::AUTHORIZATION,
        format!("Bearer {token}").parse().expect("a valid header"),
    );
    reqwest::Client::builder()
        .default_headers(headers)
        .build()
        .expect("a client")
}

/// An HTTP client with the admin token.
pub fn http() -> reqwest::Client {
    http_as(ADMIN_TOKEN)
}

pub struct TestApp {
    pub server: RunningServer,
    pub channel: AuthChannel,
    /// The server's PostgreSQL database, when the suite runs on PostgreSQL.
    pub postgres: Option<String>,
}

/// A test's own look at a server's database, beside the server: its SQLite file (read-only),
/// or its PostgreSQL database.
pub enum TestDb {
    Sqlite(sqlx::SqlitePool),
    Postgres(sqlx::PgPool),
}

impl TestApp {
    /// The server's database, for a test that reads what was stored straight from it.
    pub async fn database(&self) -> TestDb {
        match &self.postgres {
            Some(url) => TestDb::Postgres(sqlx::PgPool::connect(url).await.expect("connect")),
            None => {
                let path = self
                    .server
                    .service
                    .runs
                    .database_path()
                    .expect("a SQLite store");
                let url = format!("sqlite://{}?mode=ro", path.display());
                TestDb::Sqlite(
                    sqlx::SqlitePool::connect(&url)
                        .await
                        .expect("open read-only"),
                )
            }
        }
    }
}

impl TestApp {
    pub fn runs(&self) -> pb::runs_client::RunsClient<AuthChannel> {
        pb::runs_client::RunsClient::new(self.channel.clone())
    }
    pub fn rollouts(&self) -> pb::rollouts_client::RolloutsClient<AuthChannel> {
        pb::rollouts_client::RolloutsClient::new(self.channel.clone())
    }
    pub fn policies(&self) -> pb::policies_client::PoliciesClient<AuthChannel> {
        pb::policies_client::PoliciesClient::new(self.channel.clone())
    }
}

/// With TEST_LOG set, installs the process's one tracing subscriber, the first time a server
/// starts (every test of the crate shares the process, and the subscriber is global).
pub fn init_logs() {
    static LOGS: std::sync::Once = std::sync::Once::new();
    LOGS.call_once(|| {
        if std::env::var_os("TEST_LOG").is_some() {
            let _ = tracing_subscriber::fmt()
                .with_env_filter("info")
                .with_test_writer()
                .try_init();
        }
    });
}

/// The PostgreSQL server the suite runs against, if `APPRENTICE_TEST_POSTGRES` names one.
pub fn test_postgres() -> Option<String> {
    std::env::var("APPRENTICE_TEST_POSTGRES")
        .ok()
        .filter(|url| !url.is_empty())
}

/// Whether the suite runs against PostgreSQL; the few tests that read the SQLite file itself
/// check this and say they are skipped.
pub fn on_postgres(test: &str) -> bool {
    let on = test_postgres().is_some();
    if on {
        eprintln!("{test}: skipped on PostgreSQL (it reads the SQLite file itself)");
    }
    on
}

/// The database that `data_dir` stands for on the test PostgreSQL server, made on first use;
/// `None` when the suite runs on SQLite.
pub fn database_url_for(data_dir: &Path) -> Option<String> {
    use std::collections::HashSet;
    use std::hash::{Hash, Hasher};
    use std::sync::Mutex;
    static MADE: Mutex<Option<HashSet<String>>> = Mutex::new(None);
    let admin = test_postgres()?;
    let mut hasher = std::collections::hash_map::DefaultHasher::new();
    data_dir.hash(&mut hasher);
    let name = format!("t_{:016x}", hasher.finish());
    let mut made = MADE.lock().unwrap_or_else(|p| p.into_inner());
    let made = made.get_or_insert_with(HashSet::new);
    if made.insert(name.clone()) {
        let status = std::process::Command::new("psql")
            .args(["-X", "-q", "-v", "ON_ERROR_STOP=1", &admin, "-c"])
            .arg(format!("CREATE DATABASE {name}"))
            .status()
            .expect("psql runs");
        assert!(status.success(), "creating the test database {name}");
    }
    let (base, _) = admin.rsplit_once('/').expect("a URL with a database");
    Some(format!("{base}/{name}"))
}

/// Starts a server on `data_dir` with ports chosen by the OS.
pub async fn spawn_app_in(data_dir: &Path, max_batch_steps: u32) -> TestApp {
    spawn_app_at(data_dir, max_batch_steps, "127.0.0.1:0").await
}

pub async fn spawn_app_at(data_dir: &Path, max_batch_steps: u32, grpc_addr: &str) -> TestApp {
    spawn_app_with_clock(data_dir, max_batch_steps, grpc_addr, Arc::new(SystemClock)).await
}

/// A server whose leases are measured by `clock`.
pub async fn spawn_app_with_clock(
    data_dir: &Path,
    max_batch_steps: u32,
    grpc_addr: &str,
    clock: Arc<dyn Clock>,
) -> TestApp {
    let options = ServeOptions {
        grpc_addr: grpc_addr.parse().expect("a valid address"),
        max_batch_steps,
        ..test_options(data_dir)
    };
    spawn_app_with(options, clock).await
}

/// The options of the tests' servers: loopback ports the OS picks, the three test tokens, the
/// defaults otherwise.
pub fn test_options(data_dir: &Path) -> ServeOptions {
    let mut options = ServeOptions::loopback(
        data_dir.to_path_buf(),
        apprentice::service::auth::Tokens::parse([
            &*format!("admin:{ADMIN_TOKEN}"),
            &*format!("worker:{WORKER_TOKEN}"),
            &*format!("labeler:{LABELER_TOKEN}"),
        ])
        .expect("valid tokens"),
    );
    options.database_url =
        database_url_for(data_dir).map(|url| url.parse().expect("a PostgreSQL URL"));
    options
}

/// A server with `options` (start from [`test_options`]).
pub async fn spawn_app_with(options: ServeOptions, clock: Arc<dyn Clock>) -> TestApp {
    init_logs();
    let postgres = match &options.database_url {
        Some(apprentice::store::DatabaseUrl::Postgres(url)) => Some(url.clone()),
        _ => None,
    };
    let server = server::start_with_clock(options, CancellationToken::new(), clock)
        .await
        .expect("the server starts");
    let channel =
        apprentice::worker::channel(&server.grpc_url(), Some(ADMIN_TOKEN)).expect("a valid URL");
    TestApp {
        server,
        channel,
        postgres,
    }
}

/// A spec for a run without a built-in simulator: continuous actions in [-1,1] x [0,1].
pub fn continuous_spec(observation_dim: u32, quota_steps: u32, iterations: u32) -> pb::RunSpec {
    pb::RunSpec {
        name: "test-continuous".into(),
        observation_dim,
        action_space: Some(pb::ActionSpace {
            kind: Some(pb::action_space::Kind::Continuous(pb::ContinuousSpace {
                low: vec![-1.0, 0.0],
                high: vec![1.0, 1.0],
            })),
        }),
        algorithm: pb::Algorithm::Dagger as i32,
        beta: Some(pb::BetaSchedule {
            kind: Some(pb::beta_schedule::Kind::FirstThenZero(pb::FirstThenZero {})),
        }),
        learner: Some(pb::Learner {
            kind: Some(pb::learner::Kind::Ridge(pb::RidgeLearner {
                lambda: Some(1e-6),
                standardize: None,
            })),
        }),
        feature_map: None,
        quota: Some(pb::Quota {
            episodes: 0,
            steps: quota_steps,
        }),
        iterations,
        seed: 7,
        environment: None,
        evaluation_episodes: Some(0),
        labeling: None,
        ..Default::default()
    }
}

/// β = 0 in every iteration: the schedule of a run people label without a driving expert
/// (`CreateRun` refuses a `human` run whose β₁ > 0 unless `labeling.local_expert`).
pub fn learner_acts() -> pb::BetaSchedule {
    pb::BetaSchedule {
        kind: Some(pb::beta_schedule::Kind::Constant(pb::ConstantBeta {
            beta: 0.0,
        })),
    }
}

pub fn discrete_spec(observation_dim: u32, n: u32) -> pb::RunSpec {
    let mut spec = continuous_spec(observation_dim, 10, 1);
    spec.name = "test-discrete".into();
    spec.action_space = Some(pb::ActionSpace {
        kind: Some(pb::action_space::Kind::Discrete(pb::DiscreteSpace { n })),
    });
    spec.learner = None;
    spec
}

pub fn continuous(values: &[f32]) -> pb::Action {
    pb::Action {
        values: values.to_vec(),
        ..Default::default()
    }
}

/// The expert of the test runs: a fixed linear map of the observation, inside the bounds.
pub fn linear_expert(observation: &[f32]) -> [f32; 2] {
    let s: f32 = observation.iter().sum();
    [
        (0.5 * s).clamp(-1.0, 1.0),
        (0.25 + 0.1 * observation[0]).clamp(0.0, 1.0),
    ]
}

/// A labeled step acting under `policy_version`.
pub fn step(episode: u64, t: u32, observation: Vec<f32>, policy_version: u32) -> pb::Step {
    let label = linear_expert(&observation);
    pb::Step {
        episode,
        t,
        executed_action: Some(continuous(&label)),
        learner_action: Some(continuous(&[0.0, 0.0])),
        expert_label: Some(continuous(&label)),
        observation,
        reward: 1.0,
        done: false,
        policy_version,
        beta: 1.0,
        expert_executed: true,
        simulator_state: Vec::new(),
        ..Default::default()
    }
}

/// `n` labeled steps of one episode starting at `t0`, with observations spread over [-1, 1].
pub fn steps(episode: u64, t0: u32, n: u32, dim: u32, policy_version: u32) -> Vec<pb::Step> {
    (0..n)
        .map(|k| {
            let t = t0 + k;
            let observation = (0..dim)
                .map(|j| (((t * 7 + j * 13) % 17) as f32 / 8.5 - 1.0) * 0.8)
                .collect();
            step(episode, t, observation, policy_version)
        })
        .collect()
}

pub async fn create_run(app: &TestApp, spec: pb::RunSpec) -> pb::Run {
    app.runs()
        .create_run(pb::CreateRunRequest {
            spec: Some(spec),
            if_absent: false,
        })
        .await
        .expect("the run is created")
        .into_inner()
}

pub async fn open_session(app: &TestApp, run_id: &str) -> pb::OpenSessionResponse {
    app.rollouts()
        .open_session(pb::OpenSessionRequest {
            run_id: run_id.to_string(),
            worker: "test".into(),
            session_id: String::new(),
        })
        .await
        .expect("the session opens")
        .into_inner()
}

/// Sends `batches` on one stream and collects the reply to each: an ack, or the status that
/// ended the stream.
pub async fn stream(
    app: &TestApp,
    batches: Vec<pb::StepBatch>,
) -> Vec<Result<pb::BatchAck, tonic::Status>> {
    let count = batches.len();
    let outbound = tokio_stream::iter(batches);
    let mut replies = Vec::new();
    let mut inbound = match app.rollouts().stream_steps(outbound).await {
        Ok(response) => response.into_inner(),
        Err(status) => return vec![Err(status)],
    };
    while replies.len() < count {
        match inbound.message().await {
            Ok(Some(ack)) => replies.push(Ok(ack)),
            Ok(None) => break,
            Err(status) => {
                replies.push(Err(status));
                break;
            }
        }
    }
    replies
}

pub fn batch(session_id: &str, sequence: u64, steps: Vec<pb::Step>) -> pb::StepBatch {
    pb::StepBatch {
        session_id: session_id.to_string(),
        sequence,
        steps,
    }
}

/// Waits (through WatchPolicy, not by polling time) until `run_id` publishes a version above
/// `after`. The timeout only turns a hang into a failure.
pub async fn wait_for_version(app: &TestApp, run_id: &str, after: u32) -> pb::PolicyUpdate {
    let mut updates = app
        .policies()
        .watch_policy(pb::WatchPolicyRequest {
            run_id: run_id.to_string(),
            after_version: after,
            include_weights: true,
        })
        .await
        .expect("watch starts")
        .into_inner();
    tokio::time::timeout(Duration::from_secs(120), updates.message())
        .await
        .expect("a new version within the guard timeout")
        .expect("the watch stream is healthy")
        .expect("an update arrives")
}

pub async fn get_run(app: &TestApp, run_id: &str) -> pb::Run {
    app.runs()
        .get_run(pb::GetRunRequest {
            run_id: run_id.to_string(),
        })
        .await
        .expect("the run exists")
        .into_inner()
}

/// Asks the newest policy of `run_id` to act in `probe` and checks it matches `expert` there,
/// which a ridge fit on that expert's (linear) labels does to within 1e-3.
pub async fn assert_acts_like(
    app: &TestApp,
    run_id: &str,
    probe: &[f32],
    expert: impl Fn(&[f32]) -> [f32; 2],
    why: &str,
) {
    let acted = act_newest(app, run_id, probe).await;
    let want = expert(probe);
    assert_eq!(
        acted.actions[0].values.len(),
        want.len(),
        "{why}: acted {:?}, expected {want:?}",
        acted.actions[0].values
    );
    for (got, want) in acted.actions[0].values.iter().zip(want) {
        assert!(
            (got - want).abs() < 1e-3,
            "{why}: acted {got}, expected {want}"
        );
    }
}

/// Drives run `run_id` to completion with `workers` built-in workers (named `name` in the
/// server's logs), failing the test after `guard`; returns the finished run.
pub async fn drive_to_completion(
    app: &TestApp,
    run_id: &str,
    workers: usize,
    name: &str,
    guard: Duration,
) -> pb::Run {
    let options = apprentice::worker::WorkerOptions {
        server: app.server.grpc_url(),
        run_id: run_id.to_string(),
        env: None,
        workers,
        batch_steps: 64,
        name: name.into(),
        token: Some(WORKER_TOKEN.into()),
        tls: Default::default(),
    };
    tokio::time::timeout(
        guard,
        apprentice::worker::run_workers(
            options,
            CancellationToken::new(),
            Arc::new(apprentice::worker::WorkerStats::default()),
        ),
    )
    .await
    .expect("the run completes within the guard timeout")
    .expect("the workers finish the run");
    get_run(app, run_id).await
}

/// The run's newest policy version, with its weights.
pub async fn newest_policy(app: &TestApp, run_id: &str) -> pb::Policy {
    app.policies()
        .get_policy(pb::GetPolicyRequest {
            run_id: run_id.to_string(),
            known_version: 0,
            version: 0,
        })
        .await
        .expect("get policy")
        .into_inner()
        .policy
        .expect("weights")
}

/// The newest policy's actions in `observations` (row-major states), from `Policies.Act`.
pub async fn act_newest(app: &TestApp, run_id: &str, observations: &[f32]) -> pb::ActResponse {
    app.policies()
        .act(pb::ActRequest {
            run_id: run_id.to_string(),
            version: 0,
            observations: observations.to_vec(),
            ..Default::default()
        })
        .await
        .expect("act")
        .into_inner()
}

/// The run's labeling queue statistics, from the HTTP API without a token.
pub async fn queue_stats(app: &TestApp, run_id: &str) -> serde_json::Value {
    http()
        .get(format!(
            "{}/v1/runs/{run_id}/queue/stats",
            app.server.http_url()
        ))
        .send()
        .await
        .expect("stats")
        .json()
        .await
        .expect("json")
}
