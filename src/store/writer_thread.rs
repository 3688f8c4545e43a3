//! The group commit's writer thread: one OS thread that owns a synchronous rusqlite connection
//! to the database file and runs the jobs the store sends it, one after the other.
//!
//! **Why a thread of its own.** Through sqlx, every value of a group (some 70,000 for 4,000
//! rows) became an owned argument, its blobs copied, built on the async side and shipped to
//! sqlx's worker thread, with a hop there and back per statement; the committer spent most of
//! its time there while SQLite itself waited. Here a group's statements run where the
//! connection lives: prepared once and kept (`prepare_cached`), each value bound straight from
//! the batch it belongs to, one channel message and one answer per group.
//!
//! **One writer at a time.** The store's other writes go through sqlx's writer pool; a group
//! commit takes the same write turn they take (`turn.rs`) before its `BEGIN IMMEDIATE` and
//! lets go of it once its transactions have ended, so the two never write at once.
//!
//! **Panics.** A job that panics is answered [`StoreError::Closed`] (its answer is dropped, and
//! the worker resends: a resend of a batch that did commit is acked as a duplicate); its open
//! transaction, if any, is rolled back and the thread goes on with the next job.
//!
//! **Closing.** [`WriterThread::stop`] takes no more jobs, lets the thread finish the queued
//! ones and waits until it has closed its connection, so the file is released.

use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::sync::{mpsc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use rusqlite::{Connection, OpenFlags};
use tokio::sync::oneshot;

use super::{Durability, StoreError};

/// Prepared statements the connection keeps: the group commit uses 18 (two INSERTs in six
/// shapes each, six others).
const STATEMENT_CACHE: usize = 32;

type Job = Box<dyn FnOnce(&mut Connection) + Send>;

/// The thread and the queue of its jobs.
pub(super) struct WriterThread {
    /// `None` once stopped: jobs sent then are answered `Closed`.
    jobs: Mutex<Option<mpsc::Sender<Job>>>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

/// Opens `path` (created and migrated already) for the writer thread, with the pragmas of the
/// store's sqlx writer: WAL, `synchronous` per `durability`, foreign keys, the busy timeout
/// and the writer's page cache.
pub(super) fn open_connection(
    path: &Path,
    durability: Durability,
    busy_timeout: Duration,
    cache_kib: &str,
) -> anyhow::Result<Connection> {
    let conn = Connection::open_with_flags(
        path,
        OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )?;
    conn.busy_timeout(busy_timeout)?;
    let mode: String =
        conn.pragma_update_and_check(None, "journal_mode", "WAL", |row| row.get(0))?;
    anyhow::ensure!(
        mode.eq_ignore_ascii_case("wal"),
        "the database stays in journal mode {mode}, not WAL"
    );
    let synchronous = match durability {
        Durability::Normal => "NORMAL",
        Durability::Full => "FULL",
    };
    conn.pragma_update(None, "synchronous", synchronous)?;
    conn.pragma_update(None, "foreign_keys", "ON")?;
    conn.pragma_update(None, "cache_size", cache_kib)?;
    conn.pragma_update(None, "temp_store", "MEMORY")?;
    conn.set_prepared_statement_cache_capacity(STATEMENT_CACHE);
    Ok(conn)
}

impl WriterThread {
    /// Starts the thread that owns `conn`.
    pub(super) fn start(conn: Connection) -> std::io::Result<Self> {
        let (jobs, queue) = mpsc::channel::<Job>();
        let thread = std::thread::Builder::new()
            .name("apprentice-writer".into())
            .spawn(move || serve(conn, queue))?;
        Ok(WriterThread {
            jobs: Mutex::new(Some(jobs)),
            thread: Mutex::new(Some(thread)),
        })
    }

    /// Runs `work` on the thread with its connection, after the jobs queued before it: its
    /// result, or [`StoreError::Closed`] when the thread is stopped or `work` panicked.
    pub(super) async fn run<T, F>(&self, work: F) -> Result<T, StoreError>
    where
        F: FnOnce(&mut Connection) -> T + Send + 'static,
        T: Send + 'static,
    {
        let (answer, answered) = oneshot::channel();
        let job: Job = Box::new(move |conn| {
            let _ = answer.send(work(conn));
        });
        {
            let jobs = self.jobs.lock().unwrap_or_else(PoisonError::into_inner);
            let jobs = jobs.as_ref().ok_or(StoreError::Closed)?;
            jobs.send(job).map_err(|_| StoreError::Closed)?;
        }
        answered.await.map_err(|_| StoreError::Closed)
    }

    /// Takes no more jobs, and waits until the thread has run the queued ones and closed its
    /// connection. Stopping twice does nothing more.
    pub(super) async fn stop(&self) {
        drop(
            self.jobs
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .take(),
        );
        let thread = self
            .thread
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
        if let Some(thread) = thread {
            match tokio::task::spawn_blocking(move || thread.join()).await {
                Ok(Ok(())) => {}
                _ => tracing::error!("the writer thread did not end cleanly"),
            }
        }
    }
}

/// The thread's loop: every job in turn, until the store stops it (or is dropped).
fn serve(mut conn: Connection, queue: mpsc::Receiver<Job>) {
    for job in queue {
        if std::panic::catch_unwind(AssertUnwindSafe(|| job(&mut conn))).is_err() {
            tracing::error!(
                "a job of the writer thread panicked; its caller is told the store is closed"
            );
            recover(&conn);
        }
    }
}

/// After a panic: no transaction left open (a rusqlite transaction rolls back as it is
/// dropped; this is for one begun by hand) and no statement left half-run.
fn recover(conn: &Connection) {
    conn.flush_prepared_statement_cache();
    if !conn.is_autocommit() {
        if let Err(err) = conn.execute_batch("ROLLBACK") {
            tracing::error!(error = %err, "rolling back after a panic failed");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn thread_on(dir: &Path) -> WriterThread {
        let path = dir.join("t.sqlite");
        Connection::open(&path)
            .unwrap()
            .execute_batch("PRAGMA journal_mode = WAL; CREATE TABLE t (x INTEGER);")
            .unwrap();
        let conn =
            open_connection(&path, Durability::Normal, Duration::from_secs(1), "-1024").unwrap();
        WriterThread::start(conn).unwrap()
    }

    fn count(conn: &Connection) -> i64 {
        conn.query_row("SELECT COUNT(*) FROM t", [], |r| r.get(0))
            .unwrap()
    }

    /// A job that panics inside its transaction is answered `Closed` and leaves nothing
    /// written; the next job finds the connection free (it can begin IMMEDIATE) and runs.
    #[tokio::test]
    async fn a_job_that_panics_is_answered_closed_and_the_thread_goes_on() {
        let dir = tempfile::tempdir().unwrap();
        let thread = thread_on(dir.path());
        let panicked = thread
            .run(|conn| {
                conn.execute_batch("BEGIN IMMEDIATE; INSERT INTO t VALUES (1);")
                    .unwrap();
                if count(conn) == 1 {
                    panic!("a job panics mid-transaction");
                }
            })
            .await;
        assert!(matches!(panicked, Err(StoreError::Closed)), "{panicked:?}");
        let after = thread
            .run(|conn| {
                let tx = conn
                    .transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)
                    .unwrap();
                let before = count(&tx);
                tx.execute("INSERT INTO t VALUES (2)", []).unwrap();
                tx.commit().unwrap();
                before
            })
            .await;
        assert_eq!(after.unwrap(), 0, "the panicked job's row was rolled back");
        thread.stop().await;
    }

    /// After `stop`, the queued jobs have run, the connection is closed (SQLite removes the
    /// WAL file when the last connection closes), and later jobs are answered `Closed`.
    #[tokio::test]
    async fn a_stopped_thread_has_released_the_file_and_refuses_jobs() {
        let dir = tempfile::tempdir().unwrap();
        let thread = thread_on(dir.path());
        thread
            .run(|conn| conn.execute("INSERT INTO t VALUES (1)", []).unwrap())
            .await
            .unwrap();
        let wal = dir.path().join("t.sqlite-wal");
        assert!(wal.exists(), "the open connection keeps its WAL");
        thread.stop().await;
        thread.stop().await;
        assert!(!wal.exists(), "the thread's connection is closed");
        let refused = thread.run(|conn| count(conn)).await;
        assert!(matches!(refused, Err(StoreError::Closed)), "{refused:?}");
        let conn = Connection::open(dir.path().join("t.sqlite")).unwrap();
        assert_eq!(count(&conn), 1);
    }
}
