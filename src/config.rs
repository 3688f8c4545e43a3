//! Settings of `apprentice serve`, merged from three places: a TOML config file, environment
//! variables (`APPRENTICE_*`) and command-line flags. Flags win over the environment (clap
//! reads both), and both win over the file; what none of them sets takes the default.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use serde::Deserialize;

use crate::server::{
    ServeOptions, TlsFiles, TokenSource, DEFAULT_HEADER_READ_TIMEOUT, DEFAULT_REQUEST_TIMEOUT,
    DEFAULT_SHUTDOWN_GRACE,
};
use crate::service::auth::Tokens;
use crate::service::compute::MAX_COMPUTE_THREADS;
use crate::service::{default_compute_threads, DEFAULT_MAX_BATCH_STEPS, DEFAULT_MAX_FIT_PANICS};
use crate::service::{DatabaseTimeouts, DatabaseUrl, Durability};

pub const DEFAULT_GRPC_ADDR: &str = "127.0.0.1:50051";
pub const DEFAULT_HTTP_ADDR: &str = "127.0.0.1:8080";
pub const DEFAULT_DATA_DIR: &str = "apprentice-data";

/// The longest shutdown grace and request timeout accepted: an hour.
const MAX_TIMEOUT: Duration = Duration::from_secs(3600);

#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    /// A TOML file with any of: grpc_addr, http_addr, data_dir, database_url,
    /// database_timeout_seconds, a [database_timeouts] table, durability, max_batch_steps,
    /// shutdown_grace_seconds, request_timeout_seconds, webhook_ca_file, max_fit_panics,
    /// compute_threads, fit_page_mib, tls_cert, tls_key, tls_client_ca, tokens, tokens_file. Access tokens
    /// otherwise come from APPRENTICE_TOKENS="role:token,..." (roles: worker, labeler, admin;
    /// an entry may be role:sha256:HEX, the token's SHA-256) and --tokens-file; without any
    /// the server is open. SIGHUP reloads the tokens and the TLS certificate.
    #[arg(long, env = "APPRENTICE_CONFIG")]
    pub config: Option<PathBuf>,
    /// Address of the gRPC API (rollouts, runs, policies, health, reflection)
    /// [default: 127.0.0.1:50051].
    #[arg(long, env = "APPRENTICE_GRPC_ADDR")]
    pub grpc_addr: Option<SocketAddr>,
    /// Address of the HTTP API (JSON runs and policies, /metrics, /healthz)
    /// [default: 127.0.0.1:8080].
    #[arg(long, env = "APPRENTICE_HTTP_ADDR")]
    pub http_addr: Option<SocketAddr>,
    /// Folder of the SQLite dataset (apprentice.sqlite, WAL) [default: ./apprentice-data].
    #[arg(long, env = "APPRENTICE_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Where the data lives instead of the data folder: sqlite://PATH, or
    /// postgres://user:password@host:port/database, which any number of `apprentice serve`
    /// replicas may share (each serves every run; one at a time trains each)
    /// [default: the SQLite file in --data-dir].
    #[arg(long, env = "APPRENTICE_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<DatabaseUrl>,
    /// PostgreSQL: every call to the database answers within this many seconds, its wait for a
    /// connection included, or fails UNAVAILABLE; PostgreSQL's own timeouts on each connection
    /// (lock, idle transaction, keepalives) derive from it, so that what a replica cut off
    /// leaves open is ended within seconds. The config file's [database_timeouts] table sets
    /// each apart [default: 5].
    #[arg(long, env = "APPRENTICE_DATABASE_TIMEOUT_SECONDS")]
    pub database_timeout_seconds: Option<f64>,
    /// normal: a commit survives a crash of the process; full: it also survives a power loss
    /// (an fsync per commit) [default: normal].
    #[arg(long, env = "APPRENTICE_DURABILITY")]
    pub durability: Option<Durability>,
    /// The largest batch of steps accepted [default: 4096].
    #[arg(long, env = "APPRENTICE_MAX_BATCH_STEPS")]
    pub max_batch_steps: Option<u32>,
    /// On shutdown, how long clients get to finish their calls before their connections are
    /// closed; 0 closes them at once [default: 10].
    #[arg(long, env = "APPRENTICE_SHUTDOWN_GRACE_SECONDS")]
    pub shutdown_grace_seconds: Option<u64>,
    /// How long an HTTP request may take, its body included, before it is cut with 408
    /// [default: 30].
    #[arg(long, env = "APPRENTICE_REQUEST_TIMEOUT_SECONDS")]
    pub request_timeout_seconds: Option<u64>,
    /// A PEM file of certificates that webhook experts' https:// URLs are also trusted with
    /// (a private CA, a self-signed certificate), besides the built-in roots.
    #[arg(long, env = "APPRENTICE_WEBHOOK_CA_FILE")]
    pub webhook_ca_file: Option<PathBuf>,
    /// Panics of a run's fits in a row after which the run is marked failed (a failed fit is
    /// retried with backoff until then) [default: 5].
    #[arg(long, env = "APPRENTICE_MAX_FIT_PANICS")]
    pub max_fit_panics: Option<u32>,
    /// Jobs of CPU-heavy work (fits, evaluations, RL, big Act/Reward/SampleResets calls) run
    /// at once; background fits take at most one fewer, so requests always find a thread
    /// [default: the number of cores].
    #[arg(long, env = "APPRENTICE_COMPUTE_THREADS")]
    pub compute_threads: Option<usize>,
    /// MiB one page of a neural (MLP, CNN) fit's data may take in memory; the fit reads D one
    /// page at a time, the pages in a random order each epoch [default: 256].
    #[arg(long, env = "APPRENTICE_FIT_PAGE_MIB")]
    pub fit_page_mib: Option<u64>,
    /// A file of access tokens, one `role:token` or `role:sha256:HEX` a line (`#` starts a
    /// comment), added to the others; read again when it changes and on SIGHUP, so a removed
    /// token stops working at once.
    #[arg(long, env = "APPRENTICE_TOKENS_FILE")]
    pub tokens_file: Option<PathBuf>,
    /// Serve gRPC and HTTP over TLS (1.2 and 1.3) with this PEM certificate chain, the
    /// server's own first; needs --tls-key. The files are read again when they change and on
    /// SIGHUP (open connections are kept).
    #[arg(long, env = "APPRENTICE_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert; a key that is not the certificate's stops the start.
    #[arg(long, env = "APPRENTICE_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// Accept only clients presenting a certificate issued by a CA in this PEM file (mutual
    /// TLS); tokens still decide what each may do. Needs --tls-cert.
    #[arg(long, env = "APPRENTICE_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// Access tokens as `role:token` entries separated by commas (roles: worker, labeler,
    /// admin). Only from the environment or the config file, never a flag: other users of the
    /// machine can read command lines.
    #[arg(skip)]
    pub tokens_env: Option<String>,
}

/// The config file's shape; unknown keys are an error, so a typo does not pass silently.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    pub grpc_addr: Option<SocketAddr>,
    pub http_addr: Option<SocketAddr>,
    pub data_dir: Option<PathBuf>,
    /// `sqlite://PATH` or `postgres://…`.
    pub database_url: Option<String>,
    pub database_timeout_seconds: Option<f64>,
    /// Each of PostgreSQL's bounds apart (`store/deadline.rs`), over what
    /// `database_timeout_seconds` derives.
    pub database_timeouts: Option<TimeoutsTable>,
    pub durability: Option<Durability>,
    pub max_batch_steps: Option<u32>,
    pub shutdown_grace_seconds: Option<u64>,
    pub request_timeout_seconds: Option<u64>,
    pub webhook_ca_file: Option<PathBuf>,
    pub max_fit_panics: Option<u32>,
    pub compute_threads: Option<usize>,
    pub fit_page_mib: Option<u64>,
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
    pub tls_client_ca: Option<PathBuf>,
    /// `["admin:…", "worker:…", "labeler:sha256:…"]`
    pub tokens: Option<Vec<String>>,
    pub tokens_file: Option<PathBuf>,
}

/// The config file's `[database_timeouts]`: seconds, each optional.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimeoutsTable {
    pub call_seconds: Option<f64>,
    pub bulk_seconds: Option<f64>,
    pub statement_seconds: Option<f64>,
    pub lock_seconds: Option<f64>,
    pub idle_in_transaction_seconds: Option<f64>,
    pub keepalives_idle_seconds: Option<f64>,
    pub keepalives_interval_seconds: Option<f64>,
    pub keepalives_count: Option<u32>,
    pub tcp_user_timeout_seconds: Option<f64>,
}

impl FileConfig {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the config file {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing the config file {}", path.display()))
    }
}

impl ServeArgs {
    /// Flags and environment over the file over the defaults.
    pub fn resolve(&self) -> anyhow::Result<ServeOptions> {
        let file = match &self.config {
            Some(path) => FileConfig::load(path)?,
            None => FileConfig::default(),
        };
        let max_batch_steps = self
            .max_batch_steps
            .or(file.max_batch_steps)
            .unwrap_or(DEFAULT_MAX_BATCH_STEPS);
        anyhow::ensure!(
            (1..=1_000_000).contains(&max_batch_steps),
            "max_batch_steps must be in 1..=1000000, not {max_batch_steps}"
        );
        let shutdown_grace = self
            .shutdown_grace_seconds
            .or(file.shutdown_grace_seconds)
            .map_or(DEFAULT_SHUTDOWN_GRACE, Duration::from_secs);
        anyhow::ensure!(
            shutdown_grace <= MAX_TIMEOUT,
            "shutdown_grace_seconds must be at most {}, not {}",
            MAX_TIMEOUT.as_secs(),
            shutdown_grace.as_secs()
        );
        let request_timeout = self
            .request_timeout_seconds
            .or(file.request_timeout_seconds)
            .map_or(DEFAULT_REQUEST_TIMEOUT, Duration::from_secs);
        anyhow::ensure!(
            (Duration::from_secs(1)..=MAX_TIMEOUT).contains(&request_timeout),
            "request_timeout_seconds must be in 1..={}, not {}",
            MAX_TIMEOUT.as_secs(),
            request_timeout.as_secs()
        );
        let max_fit_panics = self
            .max_fit_panics
            .or(file.max_fit_panics)
            .unwrap_or(DEFAULT_MAX_FIT_PANICS);
        anyhow::ensure!(
            (1..=1000).contains(&max_fit_panics),
            "max_fit_panics must be in 1..=1000, not {max_fit_panics}"
        );
        let compute_threads = self.compute_threads(&file)?;
        let mut bounds = crate::service::MemoryBounds::default();
        if let Some(mib) = self.fit_page_mib.or(file.fit_page_mib) {
            anyhow::ensure!(
                (1..=65_536).contains(&mib),
                "fit_page_mib must be in 1..=65536, not {mib}"
            );
            bounds.fit_page_bytes = mib << 20;
        }
        let database_url = match (&self.database_url, &file.database_url) {
            (Some(url), _) => Some(url.clone()),
            (None, Some(url)) => Some(url.parse::<DatabaseUrl>()?),
            (None, None) => None,
        };
        let database_timeouts = self.database_timeouts(&file)?;
        let tokens_env = self
            .tokens_env
            .clone()
            .or_else(|| std::env::var("APPRENTICE_TOKENS").ok());
        let tokens_file = self.tokens_file.clone().or(file.tokens_file.clone());
        let (tokens, token_source) = self.token_source(tokens_env, tokens_file)?;
        let tls = self.tls(&file)?;
        Ok(ServeOptions {
            grpc_addr: self
                .grpc_addr
                .or(file.grpc_addr)
                .unwrap_or_else(|| DEFAULT_GRPC_ADDR.parse().expect("a valid default address")),
            http_addr: self
                .http_addr
                .or(file.http_addr)
                .unwrap_or_else(|| DEFAULT_HTTP_ADDR.parse().expect("a valid default address")),
            data_dir: self
                .data_dir
                .clone()
                .or(file.data_dir)
                .unwrap_or_else(|| PathBuf::from(DEFAULT_DATA_DIR)),
            database_url,
            durability: self.durability.or(file.durability).unwrap_or_default(),
            database_timeouts,
            max_batch_steps,
            announce: true,
            tokens,
            token_source: Some(token_source),
            tls,
            reload_poll: crate::server::RELOAD_POLL,
            shutdown_grace,
            request_timeout,
            header_read_timeout: DEFAULT_HEADER_READ_TIMEOUT,
            webhook_ca_file: self.webhook_ca_file.clone().or(file.webhook_ca_file),
            max_fit_panics,
            compute_threads,
            faults: Default::default(),
            bounds,
        })
    }

    /// The PostgreSQL deadlines: each from the file's `[database_timeouts]`, else derived from
    /// the flag's or file's `database_timeout_seconds`, else the defaults.
    fn database_timeouts(&self, file: &FileConfig) -> anyhow::Result<DatabaseTimeouts> {
        let seconds = |name: &str, value: f64| -> anyhow::Result<Duration> {
            anyhow::ensure!(
                value.is_finite() && (0.1..=86_400.0).contains(&value),
                "{name} must be between 0.1 and 86400 seconds, not {value}"
            );
            Ok(Duration::from_secs_f64(value))
        };
        let mut timeouts = match self
            .database_timeout_seconds
            .or(file.database_timeout_seconds)
        {
            Some(call) => DatabaseTimeouts::from_call(seconds("database_timeout_seconds", call)?),
            None => DatabaseTimeouts::default(),
        };
        if let Some(table) = &file.database_timeouts {
            let fields = [
                ("call_seconds", table.call_seconds, &mut timeouts.call),
                ("bulk_seconds", table.bulk_seconds, &mut timeouts.bulk),
                (
                    "statement_seconds",
                    table.statement_seconds,
                    &mut timeouts.statement,
                ),
                ("lock_seconds", table.lock_seconds, &mut timeouts.lock),
                (
                    "idle_in_transaction_seconds",
                    table.idle_in_transaction_seconds,
                    &mut timeouts.idle_in_transaction,
                ),
                (
                    "keepalives_idle_seconds",
                    table.keepalives_idle_seconds,
                    &mut timeouts.keepalives_idle,
                ),
                (
                    "keepalives_interval_seconds",
                    table.keepalives_interval_seconds,
                    &mut timeouts.keepalives_interval,
                ),
                (
                    "tcp_user_timeout_seconds",
                    table.tcp_user_timeout_seconds,
                    &mut timeouts.tcp_user_timeout,
                ),
            ];
            for (name, value, field) in fields {
                if let Some(value) = value {
                    *field = seconds(&format!("database_timeouts.{name}"), value)?;
                }
            }
            if let Some(count) = table.keepalives_count {
                timeouts.keepalives_count = count;
            }
        }
        timeouts.check().map_err(anyhow::Error::msg)?;
        Ok(timeouts)
    }

    /// The tokens, and where they are read again at each reload: the environment's (fixed for
    /// the process's life) or else the config file's, and the tokens file's besides.
    fn token_source(
        &self,
        env: Option<String>,
        tokens_file: Option<PathBuf>,
    ) -> anyhow::Result<(Tokens, TokenSource)> {
        let config = self.config.clone();
        let files: Vec<PathBuf> = tokens_file
            .iter()
            .cloned()
            .chain(config.iter().filter(|_| env.is_none()).cloned())
            .collect();
        let load = move || read_tokens(env.as_deref(), config.as_deref(), tokens_file.as_deref());
        let tokens = load()?;
        Ok((tokens, TokenSource::new(files, load)))
    }

    /// The TLS files: flags and environment over the file; a certificate without its key, or
    /// a client CA without TLS, is an error.
    fn tls(&self, file: &FileConfig) -> anyhow::Result<Option<TlsFiles>> {
        let cert = self.tls_cert.clone().or(file.tls_cert.clone());
        let key = self.tls_key.clone().or(file.tls_key.clone());
        let client_ca = self.tls_client_ca.clone().or(file.tls_client_ca.clone());
        match (cert, key) {
            (Some(cert), Some(key)) => Ok(Some(TlsFiles {
                cert,
                key,
                client_ca,
            })),
            (None, None) => {
                anyhow::ensure!(
                    client_ca.is_none(),
                    "tls_client_ca needs TLS: give tls_cert and tls_key too"
                );
                Ok(None)
            }
            (Some(_), None) => anyhow::bail!("tls_cert needs tls_key, the certificate's key"),
            (None, Some(_)) => anyhow::bail!("tls_key needs tls_cert, the key's certificate"),
        }
    }

    /// The compute pool's size: the flag or the environment, else the file, else one thread
    /// per core.
    fn compute_threads(&self, file: &FileConfig) -> anyhow::Result<usize> {
        let threads = self
            .compute_threads
            .or(file.compute_threads)
            .unwrap_or_else(default_compute_threads);
        anyhow::ensure!(
            (1..=MAX_COMPUTE_THREADS).contains(&threads),
            "compute_threads must be in 1..={MAX_COMPUTE_THREADS}, not {threads}"
        );
        Ok(threads)
    }
}

/// The tokens of `APPRENTICE_TOKENS` (`env`), or else of the config file, and those of the
/// tokens file; an error names where a bad entry is.
fn read_tokens(
    env: Option<&str>,
    config: Option<&Path>,
    tokens_file: Option<&Path>,
) -> anyhow::Result<Tokens> {
    let base = match (env, config) {
        (Some(env), _) => Tokens::parse(env.split(','))
            .map_err(|e| anyhow::anyhow!("access tokens in APPRENTICE_TOKENS: {e}"))?,
        (None, Some(path)) => match FileConfig::load(path)?.tokens {
            Some(list) => Tokens::parse(list.iter().map(String::as_str))
                .map_err(|e| anyhow::anyhow!("access tokens in {}: {e}", path.display()))?,
            None => Tokens::default(),
        },
        (None, None) => Tokens::default(),
    };
    let Some(path) = tokens_file else {
        return Ok(base);
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading the tokens file {}", path.display()))?;
    let listed = Tokens::parse(
        text.lines()
            .map(|line| line.split('#').next().unwrap_or_default()),
    )
    .map_err(|e| anyhow::anyhow!("the tokens file {}: {e}", path.display()))?;
    Ok(Tokens::union([&base, &listed]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_win_over_the_file_and_the_file_over_defaults() {
        let dir = std::env::temp_dir().join(format!("apprentice-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("apprentice.toml");
        std::fs::write(
            &path,
            "grpc_addr = \"0.0.0.0:6000\"\nhttp_addr = \"0.0.0.0:6001\"\nmax_batch_steps = 512\n\
             shutdown_grace_seconds = 20\nrequest_timeout_seconds = 90\n\
             webhook_ca_file = \"/etc/apprentice/expert-ca.pem\"\nmax_fit_panics = 3\n\
             compute_threads = 6\n",
        )
        .expect("write config");
        let args = ServeArgs {
            config: Some(path.clone()),
            grpc_addr: Some("127.0.0.1:7000".parse().expect("addr")),
            http_addr: None,
            data_dir: None,
            database_url: None,
            database_timeout_seconds: None,
            durability: None,
            max_batch_steps: None,
            shutdown_grace_seconds: Some(3),
            request_timeout_seconds: None,
            webhook_ca_file: None,
            max_fit_panics: None,
            compute_threads: None,
            fit_page_mib: None,
            tokens_file: None,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            tokens_env: Some("admin:0123456789abcdef".into()),
        };
        let options = args.resolve().expect("resolves");
        assert_eq!(options.grpc_addr.port(), 7000);
        assert_eq!(options.http_addr.port(), 6001);
        assert_eq!(options.max_batch_steps, 512);
        assert_eq!(options.data_dir, PathBuf::from(DEFAULT_DATA_DIR));
        assert!(!options.tokens.is_empty());
        assert_eq!(options.shutdown_grace, Duration::from_secs(3));
        assert_eq!(options.request_timeout, Duration::from_secs(90));
        assert_eq!(options.header_read_timeout, DEFAULT_HEADER_READ_TIMEOUT);
        assert_eq!(options.max_fit_panics, 3);
        assert_eq!(options.compute_threads, 6);
        assert_eq!(
            options.webhook_ca_file.as_deref(),
            Some(Path::new("/etc/apprentice/expert-ca.pem"))
        );

        let none = ServeArgs {
            compute_threads: Some(0),
            ..args.clone()
        };
        let err = none.resolve().expect_err("a pool needs a thread");
        assert!(format!("{err:#}").contains("compute_threads"), "{err:#}");
        let pages = ServeArgs {
            fit_page_mib: Some(64),
            ..args.clone()
        };
        assert_eq!(pages.resolve().unwrap().bounds.fit_page_bytes, 64 << 20);
        let err = ServeArgs {
            fit_page_mib: Some(0),
            ..args.clone()
        }
        .resolve()
        .expect_err("a page holds something");
        assert!(format!("{err:#}").contains("fit_page_mib"), "{err:#}");

        std::fs::write(&path, "grpc_adr = \"0.0.0.0:6000\"\n").expect("write config");
        let err = args.resolve().expect_err("a typo is an error");
        assert!(format!("{err:#}").contains("grpc_adr"), "{err:#}");

        // The store: the file's database_url, a flag's over it, a bad one named.
        std::fs::write(
            &path,
            "database_url = \"postgres://apprentice:pw@db:5432/apprentice\"\n",
        )
        .expect("write config");
        let options = args.resolve().expect("resolves");
        assert_eq!(
            options.database_url,
            Some(DatabaseUrl::Postgres(
                "postgres://apprentice:pw@db:5432/apprentice".into()
            ))
        );
        let flagged = ServeArgs {
            database_url: Some(
                "sqlite:///var/lib/apprentice/other.sqlite"
                    .parse()
                    .expect("url"),
            ),
            ..args.clone()
        };
        assert_eq!(
            flagged.resolve().expect("resolves").database_url,
            Some(DatabaseUrl::Sqlite(PathBuf::from(
                "/var/lib/apprentice/other.sqlite"
            )))
        );
        std::fs::write(&path, "database_url = \"mysql://db/apprentice\"\n").expect("write config");
        let err = args.resolve().expect_err("neither backend");
        assert!(format!("{err:#}").contains("database_url"), "{err:#}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn database_timeouts_derive_from_one_bound_and_each_can_be_set_apart() {
        let dir = std::env::temp_dir().join(format!("apprentice-timeouts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("apprentice.toml");
        let args = ServeArgs {
            config: Some(path.clone()),
            ..ServeArgs::default()
        };
        std::fs::write(&path, "database_timeout_seconds = 10\n").expect("write config");
        let timeouts = args.resolve().expect("resolves").database_timeouts;
        assert_eq!(
            timeouts,
            DatabaseTimeouts::from_call(Duration::from_secs(10))
        );
        assert_eq!(timeouts.lock, Duration::from_secs(8));

        std::fs::write(
            &path,
            "database_timeout_seconds = 10\n[database_timeouts]\nlock_seconds = 2.5\nkeepalives_count = 6\n",
        )
        .expect("write config");
        let timeouts = args.resolve().expect("resolves").database_timeouts;
        assert_eq!(timeouts.lock, Duration::from_millis(2500));
        assert_eq!(timeouts.keepalives_count, 6);
        assert_eq!(timeouts.call, Duration::from_secs(10));
        // The flag's bound over the file's.
        let flagged = ServeArgs {
            database_timeout_seconds: Some(3.0),
            ..args.clone()
        };
        assert_eq!(
            flagged.resolve().expect("resolves").database_timeouts.call,
            Duration::from_secs(3)
        );

        // A typo and a bound that cannot hold are named.
        std::fs::write(&path, "[database_timeouts]\nlock_secs = 2\n").expect("write config");
        let err = format!("{:#}", args.resolve().expect_err("unknown key"));
        assert!(err.contains("lock_secs"), "{err}");
        std::fs::write(&path, "[database_timeouts]\nbulk_seconds = 1\n").expect("write config");
        let err = format!("{:#}", args.resolve().expect_err("bulk below call"));
        assert!(err.contains("bulk_seconds"), "{err}");
        std::fs::write(&path, "database_timeout_seconds = 0\n").expect("write config");
        let err = format!("{:#}", args.resolve().expect_err("zero"));
        assert!(err.contains("database_timeout_seconds"), "{err}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn tls_files_and_a_tokens_file_come_from_the_config_file() {
        let dir =
            std::env::temp_dir().join(format!("apprentice-tls-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let (config, tokens) = (dir.join("apprentice.toml"), dir.join("tokens"));
        std::fs::write(
            &tokens,
            format!(
                "# one a line\nworker:wwwwwwwwwwwwwwww\nlabeler:sha256:{}  # hashed\n",
                "ab".repeat(32)
            ),
        )
        .expect("write tokens");
        std::fs::write(
            &config,
            format!(
                "tls_cert = \"/etc/apprentice/tls/tls.crt\"\ntls_key = \"/etc/apprentice/tls/tls.key\"\n\
                 tokens = [\"admin:aaaaaaaaaaaaaaaa\"]\ntokens_file = {:?}\n",
                tokens.display().to_string()
            ),
        )
        .expect("write config");
        let args = ServeArgs {
            config: Some(config.clone()),
            grpc_addr: None,
            http_addr: None,
            data_dir: None,
            database_url: None,
            database_timeout_seconds: None,
            durability: None,
            max_batch_steps: None,
            shutdown_grace_seconds: None,
            request_timeout_seconds: None,
            webhook_ca_file: None,
            max_fit_panics: None,
            compute_threads: Some(1),
            fit_page_mib: None,
            tokens_file: None,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            tokens_env: Some(String::new()),
        };
        // An empty APPRENTICE_TOKENS still stands for the environment: the file's tokens list
        // is not read, the tokens file is.
        let options = args.resolve().expect("resolves");
        assert_eq!(options.tokens.len(), 2);
        let options = ServeArgs {
            tokens_env: None,
            ..args.clone()
        };
        let options = if std::env::var_os("APPRENTICE_TOKENS").is_none() {
            options.resolve().expect("resolves")
        } else {
            return;
        };
        assert_eq!(
            options.tokens.len(),
            3,
            "the file's admin and the tokens file's two"
        );
        let tls = options.tls.expect("TLS from the file");
        assert_eq!(tls.cert, PathBuf::from("/etc/apprentice/tls/tls.crt"));
        assert_eq!(tls.client_ca, None);

        std::fs::write(&config, "tls_cert = \"/etc/apprentice/tls/tls.crt\"\n").expect("write");
        let err = args.resolve().expect_err("a certificate without its key");
        assert!(format!("{err:#}").contains("tls_key"), "{err:#}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn a_database_url_shows_without_its_password() {
        let url: DatabaseUrl = "postgres://apprentice:s3cret@db:5432/apprentice"
            .parse()
            .expect("a URL");
        assert_eq!(
            url.redacted(),
            "postgres://apprentice:***@db:5432/apprentice"
        );
        assert!("sqlite://".parse::<DatabaseUrl>().is_err());
        assert!("postgresql://db/apprentice".parse::<DatabaseUrl>().is_ok());
    }
}
