//! The SQLite store: the only module that writes SQL.
//!
//! One file in the data folder, in WAL mode, and one writer at a time. Writes take two paths:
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
//! | `mod.rs` | [`Store`]: opening (pragmas, the writer pool, the writer thread and the reader pool), closing, [`Durability`] |
//! | `turn.rs` | the write turn both write paths take, and the sqlx writer pool behind it |
//! | `writer_thread.rs` | the group commit's thread and its rusqlite connection: jobs, panics, stopping |
//! | `runs.rs` | runs and their per-iteration counters |
//! | `sessions.rs` | worker sessions and their cursors |
//! | `commit.rs` | the group commit of step batches ([`Store::commit_batches`]), on the writer thread: checks, bookkeeping |
//! | `commit/rows.rs` | the group's rows and labeling requests, in multi-row INSERTs of fixed shapes |
//! | `steps.rs` | the fits' reads of labeled steps |
//! | `versions.rs` | policy versions, publishing one, and the learner's saved fit state |
//! | `evaluations.rs` | evaluation episodes workers report, with the version's summary and the run's best version |
//! | `policy_bytes.rs` | the stored binary form of a policy, naming its random Fourier maps stored once per run |
//! | `queue.rs` | the labeling queue: leases, label submissions |
//! | `frames.rs` | pictures of the states people label, the newest per run kept, and a request's episode context |
//! | `label_history.rs` | labels per person since a time, and the states labeled more than once |
//! | `new_labels.rs` | the trainer's read of new labels since its last fit, page by page in one snapshot |
//! | `datasets.rs` | uploaded datasets and discriminator (learned reward) versions |
//! | `codec.rs` | the byte encodings of observations and actions |
//! | `error.rs` | [`StoreError`] (with [`SqlError`], either driver's) and how the core reports it |

pub mod codec;
mod commit;
pub mod datasets;
mod error;
mod evaluations;
pub mod frames;
pub mod label_history;
pub mod new_labels;
mod policy_bytes;
pub mod queue;
mod runs;
mod sessions;
mod steps;
mod turn;
mod versions;
mod writer_thread;

pub use commit::{AppendOutcome, EncodedBatch, NewBatch};
pub use error::{SqlError, StoreError};
pub use evaluations::{NewEvaluationReport, StoredEvaluation};
pub use runs::{IterationStats, RunRow};
pub use sessions::SessionRow;
pub use steps::{LabeledRow, Scope};
pub use versions::{FitState, NewVersion, PolicyMeta};

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::SqlitePool;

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

/// How durable a commit is. `Normal` (WAL) survives a crash of the process; `Full` also
/// survives losing power, at the price of an fsync per transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Durability {
    #[default]
    Normal,
    Full,
}

impl FromStr for Durability {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "normal" => Ok(Durability::Normal),
            "full" => Ok(Durability::Full),
            other => Err(format!("durability must be normal or full, not {other:?}")),
        }
    }
}

#[derive(Clone)]
pub struct Store {
    /// Every write but the group commit's: one connection, reached during the write turn the
    /// group commit takes too (`turn.rs`).
    writer: Writers,
    reader: SqlitePool,
    /// The group commit's own connection and thread.
    writer_thread: Arc<WriterThread>,
    path: PathBuf,
    /// Labeled rows read back for fits since the store was opened (online mode reads none).
    dataset_rows_read: Arc<AtomicU64>,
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

impl Store {
    /// Opens (creating if needed) `data_dir/apprentice.sqlite` and runs the migrations.
    pub async fn open(data_dir: &Path, durability: Durability) -> anyhow::Result<Self> {
        std::fs::create_dir_all(data_dir)
            .with_context(|| format!("creating the data folder {}", data_dir.display()))?;
        let path = data_dir.join(DATABASE_FILE);
        let options = SqliteConnectOptions::new()
            .filename(&path)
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
        refuse_newer_schema(&writer, &migrator, &path).await?;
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
            writer_thread::open_connection(&path, durability, BUSY_TIMEOUT, WRITER_CACHE_KIB)
                .with_context(|| format!("opening {} for the group commit", path.display()))?;
        let writer_thread =
            WriterThread::start(group_writer).context("starting the writer thread")?;
        Ok(Store {
            writer: Writers::new(writer),
            reader,
            writer_thread: Arc::new(writer_thread),
            path,
            dataset_rows_read: Arc::new(AtomicU64::new(0)),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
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
        self.writer_thread.stop().await;
        let checkpoint = match self.writer.acquire().await {
            Ok(mut conn) => sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
                .execute(&mut *conn)
                .await
                .map(drop),
            Err(err) => Err(err),
        };
        if let Err(err) = checkpoint {
            tracing::warn!(error = %err, "checkpoint at shutdown failed");
        }
        self.reader.close().await;
        self.writer.close().await;
    }
}

/// Refuses a database whose schema a newer apprentice wrote (a migration this binary does not
/// have), before anything is changed in it: this binary would misread or corrupt it.
async fn refuse_newer_schema(
    writer: &SqlitePool,
    migrator: &sqlx::migrate::Migrator,
    path: &Path,
) -> anyhow::Result<()> {
    let migrated: bool = sqlx::query_scalar(
        "SELECT EXISTS (SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = '_sqlx_migrations')",
    )
    .fetch_one(writer)
    .await?;
    if !migrated {
        return Ok(());
    }
    let newest: Option<i64> =
        sqlx::query_scalar("SELECT MAX(version) FROM _sqlx_migrations WHERE success")
            .fetch_one(writer)
            .await?;
    let known = migrator.iter().map(|m| m.version).max().unwrap_or(0);
    match newest {
        Some(newest) if newest > known => anyhow::bail!(
            "the database {} has schema version {newest}, newer than this apprentice knows \
             (its newest is {known}): a newer release wrote it. Run that release or a newer \
             one on it; this one leaves it untouched",
            path.display()
        ),
        _ => Ok(()),
    }
}
