//! The store: the only module that writes SQL, on SQLite (the embedded default) or on
//! PostgreSQL (several server replicas sharing one database).
//!
//! Both backends take the same queries (`backend.rs` says how one body serves both drivers)
//! and keep the same guarantees: steps enter in one transaction per batch, an ack means
//! committed, step ids are assigned in commit order. What follows is SQLite's; PostgreSQL's
//! group commit is `commit/postgres.rs`, and its pool serves every other read and write.
//!
//! SQLite: one file in the data folder, in WAL mode, and one writer at a time. Writes take two paths:
//! batches of steps go to the writer thread (`writer_thread.rs`), which owns a rusqlite
//! connection of its own and commits them with statements prepared once and values bound in
//! place; every other write goes through a sqlx pool of exactly one connection. Both take the
//! same fair write turn first (`turn.rs`), so they queue instead of fighting over SQLite's lock
//! (a DEFERRED transaction that read before the other path committed could not write at all).
//! Reads use a separate pool and see committed data only. Batches of steps are committed in
//! groups the caller forms (the service's committer: the batches that waited while the last
//! group committed) in one transaction each, and each batch's duplicate check, order check
//! against its session's last step, rows, session cursor and iteration counters commit
//! together or not at all.
//!
//! Every query has one home, by what it is about; each file adds its methods to [`Store`] in
//! an `impl Store` block and its row types are re-exported here:
//!
//! | file | what |
//! |---|---|
//! | `mod.rs` | [`Store`]: opening either backend ([`DatabaseUrl`]; SQLite's pragmas, writer pool, writer thread and reader pool; PostgreSQL's pool), migrations and the newer-schema guard, closing |
//! | `durability.rs` | [`Durability`]: how hard a commit reaches the disk, by name |
//! | `backend.rs` | the two backends, and the macros that expand one query body for each driver; [`Columns`](backend::Columns) reads rows of either |
//! | `turn.rs` | the write turn both write paths take, and the sqlx writer pool behind it |
//! | `writer_thread.rs` | the group commit's thread and its rusqlite connection: jobs, panics, stopping |
//! | `runs.rs` | runs, their per-iteration counters, the heads replicas follow, and a run cancelled, archived or deleted with every row keyed by it |
//! | `sessions.rs` | worker sessions and their cursors |
//! | `commit.rs` | the group commit of step batches ([`Store::commit_batches`]); SQLite's, on the writer thread |
//! | `commit/batch.rs` | a batch as the core hands it, encoded for its group, and its answer |
//! | `commit/checks.rs` | the checks of each batch before anything is written, on either backend |
//! | `commit/rows.rs` | the group's rows and labeling requests, in multi-row INSERTs of fixed shapes |
//! | `commit/bookkeeping.rs` | the group's cursors, digests and counters, gathered for either backend |
//! | `commit/postgres.rs` | the group commit on PostgreSQL: the same checks, columns as arrays (`UNNEST`), one group at a time across replicas |
//! | `leases.rs` | trainer leases: which replica trains each run, claimed within the replica's fair share and renewed in the database; the replicas' heartbeats |
//! | `live.rs` | takeover segments of live workers (who drove which worker, when, which steps) and each live run's fleet totals |
//! | `steps.rs` | the fits' reads of labeled steps |
//! | `versions.rs` | policy versions, publishing one, and the learner's saved fit state |
//! | `evaluations.rs` | evaluation episodes workers report, with the version's summary and the run's best version |
//! | `queue.rs` | the labeling queue: leases, label submissions |
//! | `frames.rs` | pictures of the states people label, the newest per run kept, and a request's episode context |
//! | `label_history.rs` | labels per person since a time, and the states labeled more than once |
//! | `new_labels.rs` | the trainer's read of new labels since its last fit, page by page in one snapshot |
//! | `datasets.rs` | uploaded datasets and discriminator (learned reward) versions |
//! | `admin.rs` | scratch databases made and dropped on a PostgreSQL server (the benchmarks) |
//! | `codec.rs` | the byte encodings of observations and actions |
//! | `error.rs` | [`StoreError`] (with [`SqlError`], either driver's) and how the core reports it |

pub mod admin;
#[macro_use]
mod backend;
pub mod codec;
mod commit;
pub mod datasets;
mod deadline;
mod durability;
mod error;
mod evaluations;
pub mod export;
pub mod frames;
pub mod label_history;
mod leases;
mod live;
pub mod new_labels;
pub mod queue;
mod runs;
mod sessions;
mod steps;
mod turn;
mod versions;
mod writer_thread;

pub use commit::{AppendOutcome, Cut, EncodedBatch, NewBatch};
pub use deadline::DatabaseTimeouts;
pub use durability::{Durability, DurabilityError};
pub use error::{SqlError, StoreError};
pub use evaluations::{NewEvaluationReport, StoredEvaluation};
pub use leases::Claim;
pub use live::{Driven, TakeoverRow};
pub use runs::{Cancelled, Deleted, RunHead, RunRow};
pub use sessions::SessionRow;
pub use steps::{LabeledRow, Scope};
pub use versions::{FitState, NewVersion};

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use sqlx::postgres::{PgConnectOptions, PgPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::PgPool;

use backend::{Db, SqliteDb};
use turn::Writers;
use writer_thread::WriterThread;

/// The database file inside the data folder.
pub const DATABASE_FILE: &str = "apprentice.sqlite";

/// Deletes the database in `data_dir` with its WAL and shared-memory files, for commands that
/// start from an empty store each time (the demo, the experiments).
pub fn remove_database(data_dir: &Path) -> anyhow::Result<()> {
    for suffix in ["", "-wal", "-shm"] {
        let path = data_dir.join(format!("{DATABASE_FILE}{suffix}"));
        if path.exists() {
            std::fs::remove_file(&path)
                .with_context(|| format!("removing the old database {}", path.display()))?;
        }
    }
    Ok(())
}

/// Where a store keeps its data: `sqlite://PATH` or `postgres://user:pass@host:port/db`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DatabaseUrl {
    /// A SQLite file (created when missing).
    Sqlite(PathBuf),
    /// A PostgreSQL database, shared by any number of replicas.
    Postgres(String),
}

impl DatabaseUrl {
    /// The SQLite file in `data_dir`, the default.
    pub fn in_data_dir(data_dir: &Path) -> Self {
        DatabaseUrl::Sqlite(data_dir.join(DATABASE_FILE))
    }

    /// The URL as logs and messages show it: a PostgreSQL password is replaced by `***`.
    pub fn redacted(&self) -> String {
        match self {
            DatabaseUrl::Sqlite(path) => format!("sqlite://{}", path.display()),
            DatabaseUrl::Postgres(url) => match url::Url::parse(url) {
                Ok(mut parsed) if parsed.password().is_some() => {
                    let _ = parsed.set_password(Some("***"));
                    parsed.to_string()
                }
                _ => url.clone(),
            },
        }
    }
}

/// A `database_url` that names no database the store can open ([`DatabaseUrl`]'s `FromStr`).
#[derive(Debug, thiserror::Error)]
pub enum DatabaseUrlError {
    /// `sqlite://` with nothing after it.
    #[error("database_url: sqlite:// needs a file path, e.g. sqlite:///var/lib/apprentice/apprentice.sqlite")]
    NoSqlitePath,
    /// A `postgres://` URL that sqlx cannot read.
    #[error("database_url: not a PostgreSQL URL: {0}")]
    NotPostgres(#[source] sqlx::Error),
    /// Another scheme (the one given, or the whole text when it has none).
    #[error("database_url must start with sqlite:// or postgres://, not {0:?}")]
    Scheme(String),
}

impl FromStr for DatabaseUrl {
    type Err = DatabaseUrlError;
    fn from_str(url: &str) -> Result<Self, DatabaseUrlError> {
        if let Some(path) = url.strip_prefix("sqlite://") {
            let path = path.split('?').next().unwrap_or_default();
            if path.is_empty() {
                return Err(DatabaseUrlError::NoSqlitePath);
            }
            return Ok(DatabaseUrl::Sqlite(PathBuf::from(path)));
        }
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            PgConnectOptions::from_str(url).map_err(DatabaseUrlError::NotPostgres)?;
            return Ok(DatabaseUrl::Postgres(url.to_string()));
        }
        Err(DatabaseUrlError::Scheme(
            url.split("://").next().unwrap_or(url).to_string(),
        ))
    }
}

#[derive(Clone)]
pub struct Store {
    db: Arc<Db>,
    /// Labeled rows read back for fits since the store was opened (online mode reads none).
    dataset_rows_read: Arc<AtomicU64>,
    /// PostgreSQL's deadlines, and whether its calls find it answering (`deadline.rs`);
    /// SQLite's calls run without either.
    shared: Arc<SharedDatabase>,
}

struct SharedDatabase {
    timeouts: DatabaseTimeouts,
    health: deadline::DatabaseHealth,
}

/// SQLite's page cache per connection (a negative `cache_size` is KiB). The cache is memory
/// that fills as the database grows, up to this bound, so it is kept small: the writer's holds
/// the b-tree pages that inserts touch, which are few since steps are appended (16 MiB); each
/// of the 4 readers', which mostly scan D once per fit and find the file in the operating
/// system's cache, 2 MiB. 24 MiB in all.
const WRITER_CACHE_KIB: &str = "-16384";
const READER_CACHE_KIB: &str = "-2048";

/// How long a connection waits for SQLite's lock before it reports the database busy.
const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// PostgreSQL connections a replica holds at most: the group commit's, the trainers' reads,
/// requests. The database's `max_connections` (100 by default) bounds the replicas × this.
pub const POSTGRES_CONNECTIONS: u32 = 16;

impl Store {
    /// Opens (creating if needed) `data_dir/apprentice.sqlite` and runs the migrations.
    pub async fn open(data_dir: &Path, durability: Durability) -> anyhow::Result<Self> {
        std::fs::create_dir_all(data_dir)
            .with_context(|| format!("creating the data folder {}", data_dir.display()))?;
        Self::connect(&DatabaseUrl::in_data_dir(data_dir), durability).await
    }

    /// Opens the database at `url` and runs its backend's migrations; a database whose schema
    /// is newer than this binary's is refused untouched, and an unreachable one is an error
    /// naming it.
    pub async fn connect(url: &DatabaseUrl, durability: Durability) -> anyhow::Result<Self> {
        Self::connect_with(url, durability, DatabaseTimeouts::default()).await
    }

    /// [`Store::connect`], with `timeouts` on every PostgreSQL call and connection (SQLite
    /// has no use for them).
    pub async fn connect_with(
        url: &DatabaseUrl,
        durability: Durability,
        timeouts: DatabaseTimeouts,
    ) -> anyhow::Result<Self> {
        timeouts.check().map_err(anyhow::Error::msg)?;
        let db = match url {
            DatabaseUrl::Sqlite(path) => Db::Sqlite(open_sqlite(path, durability).await?),
            DatabaseUrl::Postgres(url) => Db::Postgres(open_postgres(url, &timeouts).await?),
        };
        Ok(Store {
            db: Arc::new(db),
            dataset_rows_read: Arc::new(AtomicU64::new(0)),
            shared: Arc::new(SharedDatabase {
                timeouts,
                health: deadline::DatabaseHealth::new(),
            }),
        })
    }

    /// Follows whether the database answers this replica: `false` from the first call that
    /// found it away or past its deadline until the next that succeeds. Always `true` on
    /// SQLite.
    pub fn database_reachable(&self) -> tokio::sync::watch::Receiver<bool> {
        self.shared.health.subscribe()
    }

    /// Whether the last call to the shared database found it answering (`true` on SQLite).
    pub fn is_database_reachable(&self) -> bool {
        self.shared.health.is_reachable()
    }

    /// A PostgreSQL call under its deadline, its outcome followed by the health.
    pub(crate) async fn bounded<T>(
        &self,
        kind: deadline::CallKind,
        call: impl std::future::Future<Output = Result<T, StoreError>>,
    ) -> Result<T, StoreError> {
        let outcome = deadline::within(self.shared.timeouts.of(kind), call).await;
        self.shared.health.observe(&outcome);
        outcome
    }

    /// [`Store::bounded`] for a call that answers with an error of its own (a refusal the
    /// store explains), which a [`StoreError`] converts into.
    pub(crate) async fn bounded_result<T, E>(
        &self,
        kind: deadline::CallKind,
        call: impl std::future::Future<Output = Result<T, E>>,
    ) -> Result<T, E>
    where
        E: From<StoreError> + error::StoreFailure,
    {
        let outcome = deadline::within(self.shared.timeouts.of(kind), call).await;
        match &outcome {
            Ok(_) => self.shared.health.observe(&Ok::<(), StoreError>(())),
            Err(err) => {
                if let Some(err) = err.store_error() {
                    self.shared.health.observe_error(err);
                }
            }
        }
        outcome
    }

    /// The SQLite file, when the store is one.
    pub fn path(&self) -> Option<&Path> {
        match &*self.db {
            Db::Sqlite(sqlite) => Some(&sqlite.path),
            Db::Postgres(_) => None,
        }
    }

    /// Whether the store is PostgreSQL, which several replicas may share.
    pub fn is_shared(&self) -> bool {
        matches!(&*self.db, Db::Postgres(_))
    }

    /// Where the data is, for logs: the SQLite file, or the PostgreSQL database without its
    /// password.
    pub fn location(&self) -> String {
        match &*self.db {
            Db::Sqlite(sqlite) => sqlite.path.display().to_string(),
            Db::Postgres(pool) => {
                let options = pool.connect_options();
                format!(
                    "postgres://{}:{}/{}",
                    options.get_host(),
                    options.get_port(),
                    options.get_database().unwrap_or_default()
                )
            }
        }
    }

    /// Labeled rows read back for fits since the store was opened.
    pub fn dataset_rows_read(&self) -> u64 {
        self.dataset_rows_read.load(Ordering::Relaxed)
    }

    pub(crate) fn count_rows_read(&self, n: usize) {
        self.dataset_rows_read
            .fetch_add(n as u64, Ordering::Relaxed);
    }

    /// Stops the writer thread (after the groups it was given), flushes the WAL into the main
    /// file and closes every connection.
    pub async fn close(&self) {
        match &*self.db {
            Db::Sqlite(sqlite) => {
                sqlite.writer_thread.stop().await;
                let checkpoint = match sqlite.writer.acquire().await {
                    Ok(mut conn) => sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
                        .execute(&mut *conn)
                        .await
                        .map(drop),
                    Err(err) => Err(err),
                };
                if let Err(err) = checkpoint {
                    tracing::warn!(error = %err, "checkpoint at shutdown failed");
                }
                sqlite.reader.close().await;
                sqlite.writer.close().await;
            }
            Db::Postgres(pool) => pool.close().await,
        }
    }
}

async fn open_sqlite(path: &Path, durability: Durability) -> anyhow::Result<SqliteDb> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the folder {}", dir.display()))?;
    }
    let options = SqliteConnectOptions::new()
        .filename(path)
        .create_if_missing(true)
        .journal_mode(SqliteJournalMode::Wal)
        .synchronous(match durability {
            Durability::Normal => SqliteSynchronous::Normal,
            Durability::Full => SqliteSynchronous::Full,
        })
        .busy_timeout(BUSY_TIMEOUT)
        .foreign_keys(true)
        .pragma("cache_size", WRITER_CACHE_KIB)
        .pragma("temp_store", "memory");
    // No ping before each use (sqlx's default): the connection is to a local file and
    // cannot go away, and every group commit acquires it as its gate.
    let writer = SqlitePoolOptions::new()
        .max_connections(1)
        .min_connections(1)
        .test_before_acquire(false)
        .acquire_timeout(Duration::from_secs(60))
        .connect_with(options.clone())
        .await
        .with_context(|| format!("opening {}", path.display()))?;
    let migrator = sqlx::migrate!("./migrations/sqlite");
    let migrated: bool = sqlx::query_scalar(
        "SELECT EXISTS (SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = '_sqlx_migrations')",
    )
    .fetch_one(&writer)
    .await?;
    if migrated {
        let newest: Option<i64> = sqlx::query_scalar(NEWEST_MIGRATION)
            .fetch_one(&writer)
            .await?;
        refuse_newer_schema(newest, &migrator, &path.display().to_string())?;
    }
    migrator
        .run(&writer)
        .await
        .context("running the database migrations")?;
    let reader = SqlitePoolOptions::new()
        .max_connections(4)
        .connect_with(
            options
                .read_only(true)
                .pragma("cache_size", READER_CACHE_KIB),
        )
        .await
        .with_context(|| format!("opening {} for reading", path.display()))?;
    let group_writer =
        writer_thread::open_connection(path, durability, BUSY_TIMEOUT, WRITER_CACHE_KIB)
            .with_context(|| format!("opening {} for the group commit", path.display()))?;
    let writer_thread = WriterThread::start(group_writer).context("starting the writer thread")?;
    Ok(SqliteDb {
        writer: Writers::new(writer),
        reader,
        writer_thread,
        path: path.to_path_buf(),
    })
}

async fn open_postgres(url: &str, timeouts: &DatabaseTimeouts) -> anyhow::Result<PgPool> {
    let shown = DatabaseUrl::Postgres(url.to_string()).redacted();
    // Each connection asks PostgreSQL to end what it leaves open (`deadline.rs`).
    let options = PgConnectOptions::from_str(url)
        .with_context(|| format!("database_url {shown} is not a PostgreSQL URL"))?
        .application_name("apprentice")
        .options(deadline::session_options(timeouts));
    // A call waits for a connection (the database down, or every connection busy) no longer
    // than its own deadline.
    let pool = PgPoolOptions::new()
        .max_connections(POSTGRES_CONNECTIONS)
        .acquire_timeout(timeouts.call)
        .connect_with(options)
        .await
        .with_context(|| format!("cannot reach the database {shown}"))?;
    let migrator = sqlx::migrate!("./migrations/postgres");
    let migrated: bool = sqlx::query_scalar("SELECT to_regclass('_sqlx_migrations') IS NOT NULL")
        .fetch_one(&pool)
        .await?;
    if migrated {
        let newest: Option<i64> = sqlx::query_scalar(NEWEST_MIGRATION)
            .fetch_one(&pool)
            .await?;
        refuse_newer_schema(newest, &migrator, &shown)?;
    }
    // Replicas starting together migrate once: sqlx takes an advisory lock around it. On a
    // connection of its own without the call's bounds: a migration may rewrite a large table,
    // and a replica starting beside one that migrates waits for its lock; the connection is
    // closed after, so its settings reach no other call.
    let mut migrating = pool.acquire().await?;
    sqlx::query("SET statement_timeout = 0")
        .execute(&mut *migrating)
        .await?;
    sqlx::query("SET lock_timeout = 0")
        .execute(&mut *migrating)
        .await?;
    migrator
        .run(&mut *migrating)
        .await
        .context("running the database migrations")?;
    migrating.close().await?;
    Ok(pool)
}

const NEWEST_MIGRATION: &str = "SELECT MAX(version) FROM _sqlx_migrations WHERE success";

/// Refuses a database whose schema a newer apprentice wrote (a migration this binary does not
/// have), before anything is changed in it: this binary would misread or corrupt it.
fn refuse_newer_schema(
    newest: Option<i64>,
    migrator: &sqlx::migrate::Migrator,
    location: &str,
) -> anyhow::Result<()> {
    let known = migrator.iter().map(|m| m.version).max().unwrap_or(0);
    match newest {
        Some(newest) if newest > known => anyhow::bail!(
            "the database {location} has schema version {newest}, newer than this apprentice knows \
             (its newest is {known}): a newer release wrote it. Run that release or a newer \
             one on it; this one leaves it untouched"
        ),
        _ => Ok(()),
    }
}
