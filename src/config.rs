//! Settings of `apprentice serve`, merged from three places: a TOML config file, environment
//! variables (`APPRENTICE_*`) and command-line flags. Flags win over the environment (clap
//! reads both), and both win over the file; what none of them sets takes the default.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use serde::Deserialize;

use crate::server::{
    ServeOptions, DEFAULT_HEADER_READ_TIMEOUT, DEFAULT_REQUEST_TIMEOUT, DEFAULT_SHUTDOWN_GRACE,
};
use crate::service::auth::Tokens;
use crate::service::compute::MAX_COMPUTE_THREADS;
use crate::service::{default_compute_threads, DEFAULT_MAX_BATCH_STEPS, DEFAULT_MAX_FIT_PANICS};
use crate::service::{DatabaseUrl, Durability};

pub const DEFAULT_GRPC_ADDR: &str = "127.0.0.1:50051";
pub const DEFAULT_HTTP_ADDR: &str = "127.0.0.1:8080";
pub const DEFAULT_DATA_DIR: &str = "apprentice-data";

/// The longest shutdown grace and request timeout accepted: an hour.
const MAX_TIMEOUT: Duration = Duration::from_secs(3600);

#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// A TOML file with any of: grpc_addr, http_addr, data_dir, database_url, durability,
    /// max_batch_steps,
    /// shutdown_grace_seconds, request_timeout_seconds, webhook_ca_file, max_fit_panics,
    /// compute_threads, tokens. Access tokens
    /// otherwise come from APPRENTICE_TOKENS="role:token,..." (roles: worker, labeler, admin);
    /// without any the server is open.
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
    pub durability: Option<Durability>,
    pub max_batch_steps: Option<u32>,
    pub shutdown_grace_seconds: Option<u64>,
    pub request_timeout_seconds: Option<u64>,
    pub webhook_ca_file: Option<PathBuf>,
    pub max_fit_panics: Option<u32>,
    pub compute_threads: Option<usize>,
    /// `["admin:…", "worker:…", "labeler:…"]`
    pub tokens: Option<Vec<String>>,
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
        let database_url = match (&self.database_url, &file.database_url) {
            (Some(url), _) => Some(url.clone()),
            (None, Some(url)) => Some(url.parse::<DatabaseUrl>()?),
            (None, None) => None,
        };
        let tokens_env = self
            .tokens_env
            .clone()
            .or_else(|| std::env::var("APPRENTICE_TOKENS").ok());
        let tokens = match (&tokens_env, &file.tokens) {
            (Some(env), _) => Tokens::parse(env.split(',')),
            (None, Some(list)) => Tokens::parse(list.iter().map(String::as_str)),
            (None, None) => Ok(Tokens::default()),
        }
        .map_err(|e| anyhow::anyhow!("access tokens: {e}"))?;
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
            max_batch_steps,
            announce: true,
            tokens,
            shutdown_grace,
            request_timeout,
            header_read_timeout: DEFAULT_HEADER_READ_TIMEOUT,
            webhook_ca_file: self.webhook_ca_file.clone().or(file.webhook_ca_file),
            max_fit_panics,
            compute_threads,
            faults: Default::default(),
            bounds: Default::default(),
        })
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
            durability: None,
            max_batch_steps: None,
            shutdown_grace_seconds: Some(3),
            request_timeout_seconds: None,
            webhook_ca_file: None,
            max_fit_panics: None,
            compute_threads: None,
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
