//! The transports: gRPC (tonic) and HTTP JSON (axum), thin layers over the service's
//! components (each gRPC service, and the HTTP state, holds only the ones it calls), and the
//! function that starts the [`crate::service::Service`] and serves them until shutdown.

pub mod convert;
mod dashboard;
mod dataset_http;
mod datasets_grpc;
mod error;
mod frames_http;
mod grpc;
pub mod http;
mod http_state;
mod listener;
mod live_grpc;
mod live_http;
mod over_limit;
mod panics;
mod policies_grpc;
mod policy_onnx;
mod reload;
mod rewards_grpc;
mod rollouts_grpc;
mod runs_grpc;
mod starting;
mod tls;

pub use reload::{Reloader, TokenSource, POLL as RELOAD_POLL};
pub use tls::TlsFiles;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use futures_util::future::BoxFuture;
use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tonic::transport::server::TcpIncoming;
use tower::layer::util::{Identity, Stack};

use crate::clock::{Clock, SystemClock};
use crate::proto as pb;
use crate::service::auth::Tokens;
use crate::service::faults::Faults;
use crate::service::metrics::Metrics;
use crate::service::{
    default_compute_threads, MemoryBounds, RunTasks, Service, ServiceParts, DEFAULT_MAX_FIT_PANICS,
};
use crate::service::{Database, DatabaseTimeouts, DatabaseUrl, Durability};
use over_limit::OverLimitStatus;
use policies_grpc::PoliciesApi;
use rewards_grpc::RewardsApi;
use rollouts_grpc::RolloutsApi;
use runs_grpc::RunsApi;
use tls::ServerTls;

/// The background tasks of every unfinished run: its trainer and, for runs labeled by an
/// expert service, its webhook expert, which calls through `experts`.
fn run_tasks(experts: crate::webhook::ExpertClient) -> RunTasks {
    RunTasks {
        trainer: Arc::new(|service, run| {
            let trainer = crate::trainer::Components::of(&service);
            Box::pin(crate::trainer::supervise(trainer, run))
        }),
        webhook_expert: Arc::new(move |service, run| {
            let expert = crate::webhook::Components::of(&service);
            Box::pin(crate::webhook::supervise(expert, run, experts.clone()))
        }),
    }
}

/// gRPC messages up to this size are accepted (a batch of 4096 steps of a 1000-dimensional
/// observation, or a large policy).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Idle time after which the kernel probes a gRPC peer that sent nothing.
const GRPC_TCP_KEEPALIVE: Duration = Duration::from_secs(60);

/// HTTP/2 PING interval on idle gRPC connections, and how long a PING may go unanswered before
/// the connection is closed: a worker whose host vanished frees its streams within a minute.
const GRPC_HTTP2_KEEPALIVE: Duration = Duration::from_secs(30);
const GRPC_HTTP2_KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(20);

/// Flow-control windows: bytes a client may send on one stream, and on one connection, before
/// the server has read them. h2 also budgets small DATA frames against half the connection
/// window (a frame of p < 256 bytes costs 256 − p while it waits), so 4 MiB lets some 8,000
/// tiny batches wait on one connection; `rollouts.proto` tells clients to keep far fewer.
const GRPC_STREAM_WINDOW: u32 = 1024 * 1024;
const GRPC_CONNECTION_WINDOW: u32 = 4 * 1024 * 1024;

/// Concurrent streams per connection (watchers, step streams and unary calls together).
const GRPC_MAX_CONCURRENT_STREAMS: u32 = 1024;

/// How long shutdown waits for clients to finish their calls and close their connections,
/// unless `--shutdown-grace-seconds` says otherwise.
pub const DEFAULT_SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// How long an HTTP request may take, body included, unless `--request-timeout-seconds` says
/// otherwise; past it the request gets 408.
pub const DEFAULT_REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

/// How long an HTTP client has to send a request's headers once it starts a request (or opens
/// the connection); past it the connection is closed.
pub const DEFAULT_HEADER_READ_TIMEOUT: Duration = Duration::from_secs(10);

/// How long shutdown waits for background fits to finish.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(30);

/// What `serve` needs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    pub data_dir: PathBuf,
    /// Where the data lives instead of the SQLite file in `data_dir`: another SQLite file,
    /// or a PostgreSQL database that several replicas may share.
    pub database_url: Option<DatabaseUrl>,
    pub durability: Durability,
    /// The deadlines on every PostgreSQL call and connection (`store/deadline.rs`).
    pub database_timeouts: DatabaseTimeouts,
    pub max_batch_steps: u32,
    /// Print `apprentice listening: grpc=ADDR http=ADDR` on stdout once bound.
    pub announce: bool,
    /// Bearer tokens and their roles; none configured means an open server.
    pub tokens: Tokens,
    /// Where the tokens are read again on a reload (SIGHUP, a changed file); none keeps them.
    pub token_source: Option<TokenSource>,
    /// Serve both listeners over TLS with these files; none serves plaintext.
    pub tls: Option<TlsFiles>,
    /// How often the TLS and token files are looked at for changes: [`reload::POLL`], unless
    /// a test shortens it (no flag or setting sets it).
    #[doc(hidden)]
    pub reload_poll: Duration,
    /// How long shutdown waits for clients' calls before it closes their connections.
    pub shutdown_grace: Duration,
    /// How long an HTTP request may take, from its headers to its response (408 past it).
    pub request_timeout: Duration,
    /// How long an HTTP client may take to send a request's headers.
    pub header_read_timeout: Duration,
    /// PEM certificates the webhook experts trust besides the built-in roots (a private CA).
    pub webhook_ca_file: Option<PathBuf>,
    /// Panics of a run's fits in a row after which the run is failed.
    pub max_fit_panics: u32,
    /// Jobs of CPU-heavy work (fits, evaluations, big `Act` calls, …) run at once.
    pub compute_threads: usize,
    /// A hook that tests inject panics with; none otherwise (no flag or setting sets it).
    #[doc(hidden)]
    pub faults: Faults,
    /// How much data the fits hold in memory: the defaults, unless a test lowers them to
    /// reach the large-data paths with small data (no flag or setting sets them).
    #[doc(hidden)]
    pub bounds: MemoryBounds,
}

impl ServeOptions {
    /// A server for this process alone: both APIs on loopback ports the OS picks, default
    /// limits, no announcement on stdout. The demo, the benchmark and the tests start one.
    pub fn loopback(data_dir: PathBuf, tokens: Tokens) -> Self {
        let any_port = "127.0.0.1:0".parse().expect("a valid address");
        ServeOptions {
            grpc_addr: any_port,
            http_addr: any_port,
            data_dir,
            database_url: None,
            durability: Durability::Normal,
            database_timeouts: DatabaseTimeouts::default(),
            max_batch_steps: crate::service::DEFAULT_MAX_BATCH_STEPS,
            announce: false,
            tokens,
            token_source: None,
            tls: None,
            reload_poll: reload::POLL,
            shutdown_grace: DEFAULT_SHUTDOWN_GRACE,
            request_timeout: DEFAULT_REQUEST_TIMEOUT,
            header_read_timeout: DEFAULT_HEADER_READ_TIMEOUT,
            webhook_ca_file: None,
            max_fit_panics: DEFAULT_MAX_FIT_PANICS,
            compute_threads: default_compute_threads(),
            faults: Faults::default(),
            bounds: MemoryBounds::default(),
        }
    }
}

/// A server started in this process.
pub struct RunningServer {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    pub service: Arc<Service>,
    shutdown: CancellationToken,
    reloader: Reloader,
    handle: JoinHandle<anyhow::Result<()>>,
}

impl RunningServer {
    /// The gRPC endpoint as a URL, e.g. `http://127.0.0.1:50051` (`https://` with TLS).
    pub fn grpc_url(&self) -> String {
        format!("{}://{}", self.scheme(), self.grpc_addr)
    }

    pub fn http_url(&self) -> String {
        format!("{}://{}", self.scheme(), self.http_addr)
    }

    fn scheme(&self) -> &'static str {
        if self.reloader.tls.is_some() {
            "https"
        } else {
            "http"
        }
    }

    /// What reloads the server's certificate and tokens (SIGHUP calls its `reload`).
    pub fn reloader(&self) -> Reloader {
        self.reloader.clone()
    }

    /// A token that stops the server when cancelled.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.shutdown.clone()
    }

    /// Stops accepting, ends open streams, waits for running fits, flushes the database.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        self.shutdown.cancel();
        self.wait().await
    }

    /// Waits until the server has stopped (after its shutdown token is cancelled).
    pub async fn wait(self) -> anyhow::Result<()> {
        self.handle.await.context("the server task panicked")?
    }
}

/// Binds both listeners (answering NOT_SERVING until the core is up), opens the store, loads
/// the runs and serves until `shutdown`.
pub async fn start(
    options: ServeOptions,
    shutdown: CancellationToken,
) -> anyhow::Result<RunningServer> {
    start_with_clock(options, shutdown, Arc::new(SystemClock)).await
}

/// [`start`] with the clock leases are measured by (tests move a [`crate::clock::ManualClock`]).
pub async fn start_with_clock(
    options: ServeOptions,
    shutdown: CancellationToken,
    clock: Arc<dyn Clock>,
) -> anyhow::Result<RunningServer> {
    let tls = options.tls.as_ref().map(ServerTls::load).transpose()?;
    warn_of_plaintext_tokens(&options);
    let grpc_listener = TcpListener::bind(options.grpc_addr)
        .await
        .with_context(|| format!("binding the gRPC address {}", options.grpc_addr))?;
    let http_listener = TcpListener::bind(options.http_addr)
        .await
        .with_context(|| format!("binding the HTTP address {}", options.http_addr))?;
    let grpc_addr = grpc_listener.local_addr()?;
    let http_addr = http_listener.local_addr()?;
    // Probes get NOT_SERVING while the core starts: the schema may be migrated by another
    // replica meanwhile (`starting.rs`).
    let (grpc_listener, grpc_starting) = starting::twin(grpc_listener)?;
    let (http_listener, http_starting) = starting::twin(http_listener)?;
    let (starting_health, starting_health_service) = tonic_health::server::health_reporter();
    mark_not_serving(&starting_health).await;
    starting_health
        .set_service_status("", tonic_health::ServingStatus::NotServing)
        .await;
    let started = starting::answer_while_starting(
        grpc_starting,
        http_starting,
        starting_health_service,
        tls.clone(),
        options.header_read_timeout,
    );
    let service = start_core(&options, &shutdown, clock).await;
    started.cancel();
    let service = service?;

    let (health, health_service) = tonic_health::server::health_reporter();
    mark_serving(&health).await;
    // A replica whose shared database is out of reach says so, so that a load balancer's
    // readiness check sends new connections elsewhere until it is back.
    let mut reachable = service.core.database_reachable.clone();
    let reporter = health.clone();
    let watching = shutdown.clone();
    tokio::spawn(async move {
        loop {
            tokio::select! {
                changed = reachable.changed() => if changed.is_err() { return },
                _ = watching.cancelled() => return,
            }
            let up = *reachable.borrow_and_update();
            let overall = if up {
                mark_serving(&reporter).await;
                tonic_health::ServingStatus::Serving
            } else {
                mark_not_serving(&reporter).await;
                tonic_health::ServingStatus::NotServing
            };
            // The server as a whole (service ""), which `apprentice health` and Kubernetes'
            // gRPC probes ask.
            reporter.set_service_status("", overall).await;
        }
    });
    // Accepted sockets get TCP_NODELAY here: with `serve_with_incoming` tonic ignores the
    // builder's `tcp_nodelay`, and Nagle's algorithm meeting the client's delayed ACK holds
    // every reply that spans more than one segment (an `Act` of 64 observations, a policy) for
    // some 40 ms. Keepalive probes find peers that vanished without closing.
    let grpc_incoming = TcpIncoming::from(grpc_listener)
        .with_nodelay(Some(true))
        .with_keepalive(Some(GRPC_TCP_KEEPALIVE));
    let grpc_routes = grpc_routes(&service, health_service)?;
    let stopped = shutdown.clone().cancelled_owned();
    let grpc_server: BoxFuture<'static, Result<(), tonic::transport::Error>> = match &tls {
        None => Box::pin(grpc_routes.serve_with_incoming_shutdown(grpc_incoming, stopped)),
        Some(tls) => {
            // The handshake is bounded as HTTP's headers are.
            let incoming = listener::tls_incoming(
                Box::pin(grpc_incoming),
                tls.clone(),
                options.header_read_timeout,
                shutdown.clone(),
            );
            Box::pin(grpc_routes.serve_with_incoming_shutdown(incoming, stopped))
        }
    };
    let http_server = listener::serve(
        http_listener,
        http::router(&service, options.request_timeout),
        tls.clone(),
        options.header_read_timeout,
        shutdown.clone(),
    );
    let reloader = Reloader {
        tls: tls.clone(),
        tokens: service.core.tokens.clone(),
        token_source: options.token_source.clone(),
    };
    tokio::spawn(
        reloader
            .clone()
            .watch(options.reload_poll, shutdown.clone()),
    );
    tracing::info!(%grpc_addr, %http_addr, tls = tls.is_some(), "serving");
    if options.announce {
        // One plain line on stdout for scripts and supervisors that start us on port 0.
        println!("apprentice listening: grpc={grpc_addr} http={http_addr}");
    }
    let servers = async {
        let (grpc, http) = tokio::join!(grpc_server, http_server);
        grpc.context("the gRPC server failed")?;
        http.context("the HTTP server failed")
    };
    let drain = Drain {
        service: service.clone(),
        shutdown: shutdown.clone(),
        health,
        grace: options.shutdown_grace,
    };
    let handle = tokio::spawn(serve_then_drain(drain, servers));
    Ok(RunningServer {
        grpc_addr,
        http_addr,
        service,
        shutdown,
        reloader,
        handle,
    })
}

/// Warns when tokens are configured but would cross the network in clear: no TLS, and a
/// listener on an address other than loopback.
fn warn_of_plaintext_tokens(options: &ServeOptions) {
    let exposed = [options.grpc_addr, options.http_addr]
        .into_iter()
        .filter(|addr| !addr.ip().is_loopback())
        .map(|addr| addr.to_string())
        .collect::<Vec<_>>();
    if options.tls.is_none() && !options.tokens.is_empty() && !exposed.is_empty() {
        tracing::warn!(
            addresses = %exposed.join(", "),
            "access tokens are configured but TLS is not (--tls-cert, --tls-key): they cross the network in clear unless a proxy in front terminates TLS"
        );
    }
}

/// Starts the core on its database with every run's background tasks, their webhook
/// experts calling through a client that trusts `webhook_ca_file`.
async fn start_core(
    options: &ServeOptions,
    shutdown: &CancellationToken,
    clock: Arc<dyn Clock>,
) -> anyhow::Result<Arc<Service>> {
    let experts = crate::webhook::ExpertClient::new(options.webhook_ca_file.as_deref())?;
    let database = match &options.database_url {
        Some(url) => Database::Url(url.clone()),
        None => Database::Folder(options.data_dir.clone()),
    };
    if options.tokens.is_empty() {
        tracing::warn!(
            "no access tokens configured: anyone who reaches the ports may use every API"
        );
    }
    Service::start(ServiceParts {
        database,
        durability: options.durability,
        database_timeouts: options.database_timeouts,
        metrics: Arc::new(Metrics::default()),
        max_batch_steps: options.max_batch_steps,
        shutdown: shutdown.clone(),
        clock,
        tokens: options.tokens.clone(),
        tasks: run_tasks(experts),
        max_fit_panics: options.max_fit_panics,
        faults: options.faults.clone(),
        compute_threads: options.compute_threads,
        bounds: options.bounds,
    })
    .await
}

/// Marks the four services serving in `grpc.health.v1`.
async fn mark_serving(health: &tonic_health::server::HealthReporter) {
    use pb::{policies_server::PoliciesServer, rewards_server::RewardsServer};
    use pb::{rollouts_server::RolloutsServer, runs_server::RunsServer};
    health.set_serving::<RolloutsServer<RolloutsApi>>().await;
    health.set_serving::<RunsServer<RunsApi>>().await;
    health.set_serving::<PoliciesServer<PoliciesApi>>().await;
    health.set_serving::<RewardsServer<RewardsApi>>().await;
}

/// Marks the four services not serving (their database is out of reach).
async fn mark_not_serving(health: &tonic_health::server::HealthReporter) {
    use pb::{policies_server::PoliciesServer, rewards_server::RewardsServer};
    use pb::{rollouts_server::RolloutsServer, runs_server::RunsServer};
    health
        .set_not_serving::<RolloutsServer<RolloutsApi>>()
        .await;
    health.set_not_serving::<RunsServer<RunsApi>>().await;
    health
        .set_not_serving::<PoliciesServer<PoliciesApi>>()
        .await;
    health.set_not_serving::<RewardsServer<RewardsApi>>().await;
}

/// The gRPC router with its layers: the panic guard outermost, the fault hook inside it.
type GrpcRouter = tonic::transport::server::Router<
    Stack<panics::InjectFaultsLayer, Stack<panics::GrpcGuard, Identity>>,
>;

/// The gRPC services: health, reflection, and the four of `proto/apprentice/v1`, each with
/// the message limit of [`MAX_MESSAGE_BYTES`] (a request over it is RESOURCE_EXHAUSTED); a
/// call whose handler panics gets INTERNAL.
fn grpc_routes(
    service: &Service,
    health: tonic_health::pb::health_server::HealthServer<
        impl tonic_health::pb::health_server::Health,
    >,
) -> anyhow::Result<GrpcRouter> {
    let faults = panics::InjectFaultsLayer(service.core.faults.clone());
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("building gRPC reflection")?;
    Ok(tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(GRPC_HTTP2_KEEPALIVE))
        .http2_keepalive_timeout(Some(GRPC_HTTP2_KEEPALIVE_TIMEOUT))
        .initial_stream_window_size(GRPC_STREAM_WINDOW)
        .initial_connection_window_size(GRPC_CONNECTION_WINDOW)
        .max_concurrent_streams(GRPC_MAX_CONCURRENT_STREAMS)
        // The first layer is the outermost: the guard also holds what the fault hook does.
        .layer(panics::grpc_guard())
        .layer(faults)
        .add_service(health)
        .add_service(reflection)
        .add_service(OverLimitStatus(
            pb::runs_server::RunsServer::new(RunsApi::of(service))
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        ))
        .add_service(OverLimitStatus(
            pb::rollouts_server::RolloutsServer::new(RolloutsApi::of(service))
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        ))
        .add_service(OverLimitStatus(
            pb::policies_server::PoliciesServer::new(PoliciesApi::of(service))
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        ))
        .add_service(OverLimitStatus(
            pb::rewards_server::RewardsServer::new(RewardsApi::of(service))
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        ))
        .add_service(OverLimitStatus(
            pb::datasets_server::DatasetsServer::new(datasets_grpc::DatasetsApi::of(service))
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        )))
}

/// What shutdown drains, and how long it waits for clients.
struct Drain {
    service: Arc<Service>,
    shutdown: CancellationToken,
    health: tonic_health::server::HealthReporter,
    /// How long clients get after the signal to finish their calls.
    grace: Duration,
}

/// Serves until shutdown, then drains: clients get the shutdown grace after the signal to
/// finish their calls (the connections still open then are closed, so a client that holds its
/// connection open longer does not hold up the exit), background fits [`DRAIN_TIMEOUT`] to
/// finish, and the database is closed.
async fn serve_then_drain(
    drain: Drain,
    servers: impl std::future::Future<Output = anyhow::Result<()>>,
) -> anyhow::Result<()> {
    let Drain {
        service,
        shutdown,
        health,
        grace,
    } = drain;
    let mut servers = Box::pin(servers);
    let grace_over = async {
        shutdown.cancelled().await;
        tokio::time::sleep(grace).await;
    };
    tokio::select! {
        result = &mut servers => result?,
        _ = grace_over => {
            tracing::warn!("connections still open {grace:?} after the shutdown signal; closing them");
        }
    }
    // Dropping the servers closes every connection still open.
    drop(servers);
    // Workers that check health stop opening streams here.
    health
        .set_not_serving::<pb::rollouts_server::RolloutsServer<RolloutsApi>>()
        .await;
    let tasks = service.runs.tasks();
    tasks.close();
    if tokio::time::timeout(DRAIN_TIMEOUT, tasks.wait())
        .await
        .is_err()
    {
        tracing::warn!("background fits did not finish within {DRAIN_TIMEOUT:?}; their iterations will refit at the next start");
    }
    service.close().await;
    tracing::info!("stopped");
    Ok(())
}
