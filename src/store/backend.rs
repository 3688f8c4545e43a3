//! The two backends behind one [`Store`](super::Store): what each holds, and the macros that
//! write a query body once for both.
//!
//! SQLite and PostgreSQL accept the same SQL for nearly everything the store asks: `$1, $2`
//! placeholders (SQLite binds them by index, repeats included), `RETURNING`, `ON CONFLICT`,
//! `FILTER`, `CAST(… AS BIGINT)`. So a method is written once and the macros below expand its
//! body for each concrete driver, natively typed: [`read!`] on the backend's read pool,
//! [`writing!`] on a connection that may write (SQLite's is the single writer's, taken during
//! the write turn), [`transaction!`] in a transaction on one. A value that one driver cannot
//! bind or decode (an unsigned integer: PostgreSQL has none) is a compile error in that arm,
//! not a surprise at run time, and every integer column is `BIGINT` in PostgreSQL's schema so
//! that `i64` reads either.
//!
//! Statements that take a connection (a step of a transaction) are methods of a trait per
//! file, implemented for both connection types by one macro expansion of the same body; where
//! the dialects differ, the body asks [`Dialect::POSTGRES`].
//!
//! Rows are read through [`Columns`], which takes any type both drivers decode.

use std::path::PathBuf;

use sqlx::{PgConnection, PgPool, Postgres, Sqlite, SqliteConnection, SqlitePool};

pub(crate) use super::deadline::CallKind;
use super::turn::Writers;
use super::writer_thread::WriterThread;

/// The backend a store runs on.
pub(crate) enum Db {
    Sqlite(SqliteDb),
    Postgres(PgPool),
}

/// The embedded backend: one file, one writer, readers beside it.
pub(crate) struct SqliteDb {
    /// Every write but the group commit's: one connection, reached during the write turn the
    /// group commit takes too (`turn.rs`).
    pub(crate) writer: Writers,
    pub(crate) reader: SqlitePool,
    /// The group commit's own connection and thread.
    pub(crate) writer_thread: WriterThread,
    pub(crate) path: PathBuf,
}

/// What differs between the two dialects, asked by the bodies written once for both.
pub(crate) trait Dialect {
    /// PostgreSQL (row locks, `SKIP LOCKED`, advisory locks) rather than SQLite (one writer).
    const POSTGRES: bool;
}

impl Dialect for SqliteConnection {
    const POSTGRES: bool = false;
}

impl Dialect for PgConnection {
    const POSTGRES: bool = true;
}

/// ` FOR UPDATE` where the dialect locks the rows a transaction read to write them
/// (PostgreSQL: another replica may write them meanwhile); SQLite's single writer needs none.
pub(crate) fn for_update<C: Dialect>(_conn: &C) -> &'static str {
    if C::POSTGRES {
        " FOR UPDATE"
    } else {
        ""
    }
}

/// Where apprentice's PostgreSQL advisory lock keys start (the store's locks are
/// transaction-scoped, by key): far from small numbers another application sharing the
/// database might pick. A run's locks ([`RunLock`]) take the keys above it.
pub(crate) const ADVISORY_LOCKS: i64 = 0x6170_7072_0000_0000;

/// What a run's advisory lock serialises across replicas, for writes that read what the
/// others wrote (SQLite's single writer serialises them already).
#[derive(Debug, Clone, Copy)]
pub(crate) enum RunLock {
    /// Label submissions: label ids committed in order, so the trainer's read of the labels
    /// since its cursor misses none.
    Labels = 1,
    /// Frames: each write keeps the run's newest frames counting every other write's.
    Frames = 2,
    /// Steps: the run's group commits one after the other, so its step ids are committed in
    /// order (the trainer's read of D since its cursor misses none), and the checks read the
    /// run's cursors, counters and open episodes while no other replica moves them.
    Steps = 3,
}

impl RunLock {
    /// The advisory lock key of `run_key`'s lock of this kind.
    pub(crate) fn key(self, run_key: i64) -> i64 {
        ADVISORY_LOCKS + 4 * run_key + self as i64
    }
}

/// Takes a run's lock until the transaction ends (PostgreSQL; nothing on SQLite).
pub(crate) trait RunLocks {
    async fn lock_run(&mut self, lock: RunLock, run_key: i64) -> Result<(), sqlx::Error>;
}

impl RunLocks for SqliteConnection {
    async fn lock_run(&mut self, _lock: RunLock, _run_key: i64) -> Result<(), sqlx::Error> {
        Ok(())
    }
}

impl RunLocks for PgConnection {
    async fn lock_run(&mut self, lock: RunLock, run_key: i64) -> Result<(), sqlx::Error> {
        sqlx::query("SELECT pg_advisory_xact_lock($1)")
            .bind(lock.key(run_key))
            .execute(&mut *self)
            .await?;
        Ok(())
    }
}

/// A type both drivers decode (and bind): `i64`, `f64`, `bool`, `String`, `Vec<u8>`, and
/// options of them.
pub(crate) trait Both:
    for<'r> sqlx::Decode<'r, Sqlite>
    + sqlx::Type<Sqlite>
    + for<'r> sqlx::Decode<'r, Postgres>
    + sqlx::Type<Postgres>
{
}

impl<T> Both for T where
    T: for<'r> sqlx::Decode<'r, Sqlite>
        + sqlx::Type<Sqlite>
        + for<'r> sqlx::Decode<'r, Postgres>
        + sqlx::Type<Postgres>
{
}

/// A row of either driver, read by column name.
pub(crate) trait Columns {
    fn column<T: Both>(&self, name: &str) -> Result<T, sqlx::Error>;

    /// A count or an id that cannot be negative, as `u64`.
    fn count(&self, name: &str) -> Result<u64, sqlx::Error> {
        let value: i64 = self.column(name)?;
        u64::try_from(value).map_err(|_| decode_error(name, value))
    }

    /// An iteration, a version, a timestep: a `u32` stored as `BIGINT`.
    fn small(&self, name: &str) -> Result<u32, sqlx::Error> {
        let value: i64 = self.column(name)?;
        u32::try_from(value).map_err(|_| decode_error(name, value))
    }
}

fn decode_error(name: &str, value: i64) -> sqlx::Error {
    sqlx::Error::ColumnDecode {
        index: name.to_string(),
        source: format!("{value} is out of range").into(),
    }
}

impl Columns for sqlx::sqlite::SqliteRow {
    fn column<T: Both>(&self, name: &str) -> Result<T, sqlx::Error> {
        sqlx::Row::try_get(self, name)
    }
}

impl Columns for sqlx::postgres::PgRow {
    fn column<T: Both>(&self, name: &str) -> Result<T, sqlx::Error> {
        sqlx::Row::try_get(self, name)
    }
}

/// `$body` with `$db` the backend's read pool (SQLite's readers see committed data only).
///
/// On PostgreSQL each of these macros runs its body under a deadline (`deadline.rs`: the
/// call's, 5 s by default, its wait for a connection included), and the health follows
/// what it found. Before the closure:
///
/// - nothing: the body's value is the macro's, and a `?` inside it returns a
///   [`StoreError`](crate::store::StoreError) from the macro;
/// - `result`: the body is the method's whole answer, a `Result` of any error that a
///   `StoreError` converts into, and its `return`s answer for the method as they read;
/// - `bulk` (or `bulk result`): the same under the bulk deadline, for a page of D, a dataset
///   or a whole run.
macro_rules! read {
    ($store:expr, |$db:ident| $body:expr) => { read!(@ $store, Call, value, |$db| $body) };
    ($store:expr, result, |$db:ident| $body:expr) => { read!(@ $store, Call, result, |$db| $body) };
    ($store:expr, bulk, |$db:ident| $body:expr) => { read!(@ $store, Bulk, value, |$db| $body) };
    ($store:expr, bulk result, |$db:ident| $body:expr) => { read!(@ $store, Bulk, result, |$db| $body) };
    (@ $store:expr, $kind:ident, $flavour:ident, |$db:ident| $body:expr) => {
        match &*$store.db {
            $crate::store::backend::Db::Sqlite(sqlite) => {
                let $db = &sqlite.reader;
                $body
            }
            $crate::store::backend::Db::Postgres(pool) => {
                $crate::store::backend::bounded!($store, $kind, $flavour, {
                    let $db = pool;
                    $body
                })
            }
        }
    };
}

/// `$body` with `$conn` a connection that may write: SQLite's single writer during the write
/// turn, or one of PostgreSQL's pool. (`?` inside turns driver errors into the caller's;
/// `result` and `bulk` as for [`read!`].)
macro_rules! writing {
    ($store:expr, |$conn:ident| $body:expr) => { writing!(@ $store, Call, value, |$conn| $body) };
    ($store:expr, result, |$conn:ident| $body:expr) => { writing!(@ $store, Call, result, |$conn| $body) };
    ($store:expr, bulk, |$conn:ident| $body:expr) => { writing!(@ $store, Bulk, value, |$conn| $body) };
    (@ $store:expr, $kind:ident, $flavour:ident, |$conn:ident| $body:expr) => {
        match &*$store.db {
            $crate::store::backend::Db::Sqlite(sqlite) => {
                let mut held = sqlite.writer.acquire().await?;
                let $conn: &mut sqlx::SqliteConnection = &mut held;
                $body
            }
            $crate::store::backend::Db::Postgres(pool) => {
                $crate::store::backend::bounded!($store, $kind, $flavour, {
                    let mut held = pool
                        .acquire()
                        .await
                        .map_err($crate::store::StoreError::from)?;
                    let $conn: &mut sqlx::PgConnection = &mut held;
                    $body
                })
            }
        }
    };
}

/// `$body` with `$tx` a transaction that may write; the body commits it (dropped, it rolls
/// back). SQLite's is DEFERRED on the single writer during the write turn, so no other write
/// comes between its reads and its writes; PostgreSQL's is READ COMMITTED, and the bodies lock
/// the rows they read to write (`FOR UPDATE`) where another replica could write them too.
/// (`result` and `bulk` as for [`read!`].)
macro_rules! transaction {
    ($store:expr, |$tx:ident| $body:expr) => { transaction!(@ $store, Call, value, |$tx| $body) };
    ($store:expr, result, |$tx:ident| $body:expr) => { transaction!(@ $store, Call, result, |$tx| $body) };
    ($store:expr, bulk, |$tx:ident| $body:expr) => { transaction!(@ $store, Bulk, value, |$tx| $body) };
    ($store:expr, bulk result, |$tx:ident| $body:expr) => { transaction!(@ $store, Bulk, result, |$tx| $body) };
    (@ $store:expr, $kind:ident, $flavour:ident, |$tx:ident| $body:expr) => {
        match &*$store.db {
            $crate::store::backend::Db::Sqlite(sqlite) => {
                let mut $tx = sqlite.writer.begin().await?;
                $body
            }
            $crate::store::backend::Db::Postgres(pool) => {
                $crate::store::backend::bounded!($store, $kind, $flavour, {
                    let mut $tx = pool
                        .begin()
                        .await
                        .map_err($crate::store::StoreError::from)?;
                    $body
                })
            }
        }
    };
}

/// The PostgreSQL arm of the macros above: `$body` under the `$kind` deadline, its value
/// (`value`: `?` on the outcome) or its whole `Result` (`result`).
macro_rules! bounded {
    ($store:expr, $kind:ident, value, $body:block) => {
        $store
            .bounded($crate::store::backend::CallKind::$kind, async {
                Ok::<_, $crate::store::StoreError>($body)
            })
            .await?
    };
    ($store:expr, $kind:ident, result, $body:block) => {
        $store
            .bounded_result($crate::store::backend::CallKind::$kind, async { $body })
            .await
    };
}
pub(crate) use bounded;
