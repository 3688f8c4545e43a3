//! The write turn: one writer at a time, whichever of the store's two write paths it takes.
//!
//! Every write but the group commit goes through sqlx's writer pool of exactly one connection;
//! the group commit goes through the writer thread's own rusqlite connection
//! (`writer_thread.rs`). Several sqlx writes open DEFERRED transactions that read, then write:
//! had the thread committed in between, SQLite would refuse their write at once with
//! `SQLITE_BUSY_SNAPSHOT` (a stale read cannot become a write), and any two writers at once
//! would make one wait on SQLite's lock. So both paths take turns on one fair lock first: a
//! sqlx write holds it from acquiring the connection (or beginning its transaction) until it
//! lets go of it, the writer thread from `BEGIN IMMEDIATE` until its group's transactions
//! have ended. Waiters are served in the order they came, so neither path starves the other.
//!
//! The pool is only reachable through [`Writers::acquire`] and [`Writers::begin`], which take
//! the turn with the connection: a write cannot forget it. (Holding the pool's connection
//! itself as the gate would do the same, but sqlx hands a connection back to its pool on a
//! task of the runtime, and the next group could only start once that task had run: two
//! scheduler hops per group on the commit path. The lock is let go where it is held.)

use std::ops::{Deref, DerefMut};
use std::sync::Arc;

use sqlx::pool::PoolConnection;
use sqlx::{Sqlite, SqliteConnection, SqlitePool, Transaction};
use tokio::sync::{Mutex, OwnedMutexGuard};

/// The sqlx writer pool behind the write turn, and the turn the writer thread takes too.
#[derive(Clone)]
pub(super) struct Writers {
    pool: SqlitePool,
    turn: Arc<Mutex<()>>,
}

/// The write turn without the pool: what a group commit takes to the writer thread.
pub(super) struct Turn(Arc<Mutex<()>>);

impl Turn {
    /// Blocks the calling thread until every write that came before has let go. Not for
    /// async code.
    pub(super) fn blocking(self) -> OwnedMutexGuard<()> {
        self.0.blocking_lock_owned()
    }
}

/// The writer connection, during the holder's turn.
pub(super) struct WriteConn {
    conn: PoolConnection<Sqlite>,
    _turn: OwnedMutexGuard<()>,
}

/// A transaction on the writer connection, during the holder's turn (which ends when it is
/// committed or dropped; a dropped one rolls back).
pub(super) struct WriteTx {
    tx: Transaction<'static, Sqlite>,
    _turn: OwnedMutexGuard<()>,
}

impl Writers {
    pub(super) fn new(pool: SqlitePool) -> Self {
        Writers {
            pool,
            turn: Arc::new(Mutex::new(())),
        }
    }

    /// The writer connection, once it is the caller's turn.
    pub(super) async fn acquire(&self) -> Result<WriteConn, sqlx::Error> {
        let turn = self.turn.clone().lock_owned().await;
        let conn = self.pool.acquire().await?;
        Ok(WriteConn { conn, _turn: turn })
    }

    /// A DEFERRED transaction on the writer connection, once it is the caller's turn.
    pub(super) async fn begin(&self) -> Result<WriteTx, sqlx::Error> {
        let turn = self.turn.clone().lock_owned().await;
        let tx = self.pool.begin().await?;
        Ok(WriteTx { tx, _turn: turn })
    }

    /// The turn alone, for the writer thread's jobs.
    pub(super) fn turn(&self) -> Turn {
        Turn(self.turn.clone())
    }

    /// Closes the pool (the store is closing).
    pub(super) async fn close(&self) {
        self.pool.close().await;
    }
}

impl Deref for WriteConn {
    type Target = SqliteConnection;
    fn deref(&self) -> &SqliteConnection {
        &self.conn
    }
}

impl DerefMut for WriteConn {
    fn deref_mut(&mut self) -> &mut SqliteConnection {
        &mut self.conn
    }
}

impl WriteTx {
    pub(super) async fn commit(self) -> Result<(), sqlx::Error> {
        self.tx.commit().await
    }
}

impl Deref for WriteTx {
    type Target = SqliteConnection;
    fn deref(&self) -> &SqliteConnection {
        &self.tx
    }
}

impl DerefMut for WriteTx {
    fn deref_mut(&mut self) -> &mut SqliteConnection {
        &mut self.tx
    }
}
