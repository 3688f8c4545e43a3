//! Deadlines on a shared database: how long a replica waits for PostgreSQL before it answers
//! UNAVAILABLE, how long PostgreSQL keeps what a lost replica left open, and whether the
//! database is answering this replica at all.
//!
//! A replica cut off from its database by a silent partition (nothing forwarded, nothing
//! reset) sees no error: its statements simply never return, and on the database's side its
//! backends sit in their transactions holding their locks until TCP gives up, two hours by
//! default. So both ends are bounded:
//!
//! - **Here**, every call to the database (a read, a write, a whole transaction, the group
//!   commit) runs under a deadline, [`DatabaseTimeouts::call`] (5 s by default;
//!   [`DatabaseTimeouts::bulk`] for the few that move a page of D or a whole run). A call past
//!   it fails [`StoreError::Deadline`] (UNAVAILABLE to clients) and its connection is closed
//!   rather than returned to the pool, so a stalled socket is never used again.
//! - **There**, each connection starts with PostgreSQL settings of its own ([`session_options`]):
//!   `idle_in_transaction_session_timeout` ends a transaction whose client stopped talking
//!   (releasing its row and advisory locks), `lock_timeout` bounds a wait for a lock,
//!   `statement_timeout` any statement, and the backend's TCP keepalives and
//!   `tcp_user_timeout` end a connection whose client vanished.
//!
//! [`DatabaseHealth`] follows the outcome of every call: a call that found the database
//! away (or past its deadline) makes it unreachable, and the replica's gRPC health says
//! NOT_SERVING; the next call that succeeds makes it reachable again.

use std::future::Future;
use std::time::Duration;

use tokio::sync::watch;

use super::StoreError;

/// The bounds a replica keeps on its PostgreSQL calls, and the settings its connections ask
/// PostgreSQL to keep on them. Derived from one number, [`DatabaseTimeouts::from_call`], each
/// overridable in the config file's `[database_timeouts]` table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DatabaseTimeouts {
    /// A call (its wait for a connection included) answers within this, or fails
    /// UNAVAILABLE: the bound the README promises.
    pub call: Duration,
    /// The same for calls that move a page of D, a dataset or a whole run.
    pub bulk: Duration,
    /// PostgreSQL's `statement_timeout`: any one statement.
    pub statement: Duration,
    /// PostgreSQL's `lock_timeout`: a wait for a row or advisory lock.
    pub lock: Duration,
    /// PostgreSQL's `idle_in_transaction_session_timeout`: a transaction whose client sends
    /// nothing for this long is ended, and its locks released.
    pub idle_in_transaction: Duration,
    /// PostgreSQL's `tcp_keepalives_idle`, `tcp_keepalives_interval` and
    /// `tcp_keepalives_count` for the backend's socket: a client gone silent is found after
    /// about idle + interval × count.
    pub keepalives_idle: Duration,
    pub keepalives_interval: Duration,
    pub keepalives_count: u32,
    /// PostgreSQL's `tcp_user_timeout`: data the backend sent unacknowledged this long ends
    /// the connection.
    pub tcp_user_timeout: Duration,
}

impl Default for DatabaseTimeouts {
    fn default() -> Self {
        DatabaseTimeouts::from_call(Duration::from_secs(5))
    }
}

impl DatabaseTimeouts {
    /// Every bound from the call's, `call` (5 s by default):
    ///
    /// | setting | value | at 5 s |
    /// |---|---|---|
    /// | `call` | `call` | 5 s |
    /// | `bulk` | 12 × `call` | 60 s |
    /// | `statement_timeout` | `bulk` | 60 s |
    /// | `lock_timeout` | 0.8 × `call` | 4 s |
    /// | `idle_in_transaction_session_timeout` | 0.6 × `call` | 3 s |
    /// | `tcp_keepalives_idle` / `_interval` / `_count` | 0.6 × `call` / 1 s / 3 | 3 s / 1 s / 3 |
    /// | `tcp_user_timeout` | 1.2 × `call` | 6 s |
    ///
    /// A transaction a lost replica left open is ended before a healthy replica waiting on
    /// its lock gives up (idle 3 s < lock 4 s < call 5 s), so the healthy one's call goes
    /// through late rather than failing. No transaction of apprentice's waits between its
    /// statements for anything but the database.
    pub fn from_call(call: Duration) -> Self {
        let call = call.max(Duration::from_secs(1));
        DatabaseTimeouts {
            call,
            bulk: call * 12,
            statement: call * 12,
            lock: call.mul_f64(0.8),
            idle_in_transaction: call.mul_f64(0.6),
            keepalives_idle: call.mul_f64(0.6).max(Duration::from_secs(1)),
            keepalives_interval: Duration::from_secs(1),
            keepalives_count: 3,
            tcp_user_timeout: call.mul_f64(1.2),
        }
    }

    /// Refuses bounds that cannot hold: zero, or a lock wait and idle transaction that outlast
    /// the call they are within.
    pub fn check(&self) -> Result<(), String> {
        let named = [
            ("call_seconds", self.call),
            ("bulk_seconds", self.bulk),
            ("statement_seconds", self.statement),
            ("lock_seconds", self.lock),
            ("idle_in_transaction_seconds", self.idle_in_transaction),
            ("keepalives_idle_seconds", self.keepalives_idle),
            ("keepalives_interval_seconds", self.keepalives_interval),
            ("tcp_user_timeout_seconds", self.tcp_user_timeout),
        ];
        for (name, value) in named {
            if value < Duration::from_millis(100) || value > Duration::from_secs(24 * 3600) {
                return Err(format!(
                    "database_timeouts.{name} must be between 0.1 s and a day, not {} s",
                    value.as_secs_f64()
                ));
            }
        }
        if self.keepalives_count == 0 {
            return Err("database_timeouts.keepalives_count must be at least 1".into());
        }
        if self.bulk < self.call {
            return Err(format!(
                "database_timeouts.bulk_seconds ({} s) must be at least call_seconds ({} s)",
                self.bulk.as_secs_f64(),
                self.call.as_secs_f64()
            ));
        }
        Ok(())
    }
}

/// The settings each PostgreSQL connection starts with (the `options` startup parameter, as
/// `-c name=value`, after any the URL gave, so these win): PostgreSQL's own ends to what a
/// lost replica leaves open. Milliseconds throughout.
pub(crate) fn session_options(t: &DatabaseTimeouts) -> Vec<(&'static str, String)> {
    let ms = |d: Duration| d.as_millis().to_string();
    vec![
        ("statement_timeout", ms(t.statement)),
        ("lock_timeout", ms(t.lock)),
        (
            "idle_in_transaction_session_timeout",
            ms(t.idle_in_transaction),
        ),
        // Whole seconds: PostgreSQL's keepalive settings take no finer unit.
        (
            "tcp_keepalives_idle",
            t.keepalives_idle.as_secs().max(1).to_string(),
        ),
        (
            "tcp_keepalives_interval",
            t.keepalives_interval.as_secs().max(1).to_string(),
        ),
        ("tcp_keepalives_count", t.keepalives_count.to_string()),
        ("tcp_user_timeout", ms(t.tcp_user_timeout)),
    ]
}

/// Which deadline a call runs under.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum CallKind {
    /// Most calls: [`DatabaseTimeouts::call`].
    Call,
    /// A page of D, a dataset, a whole run: [`DatabaseTimeouts::bulk`].
    Bulk,
}

/// Whether the database answers this replica: what its calls found, for the gRPC health.
pub(crate) struct DatabaseHealth {
    reachable: watch::Sender<bool>,
}

impl DatabaseHealth {
    pub(crate) fn new() -> Self {
        DatabaseHealth {
            reachable: watch::Sender::new(true),
        }
    }

    /// Follows what the database answers, `true` while it does.
    pub(crate) fn subscribe(&self) -> watch::Receiver<bool> {
        self.reachable.subscribe()
    }

    pub(crate) fn is_reachable(&self) -> bool {
        *self.reachable.borrow()
    }

    /// What a call found: the database away (a connection error, no connection in time, the
    /// deadline passed) or answering. Another refusal (a constraint, a lock wait given up)
    /// says nothing of whether it answers.
    pub(crate) fn observe<T>(&self, outcome: &Result<T, StoreError>) {
        match outcome {
            Ok(_) => self.set(true),
            Err(err) => self.observe_error(err),
        }
    }

    /// What a call that failed with `err` found.
    pub(crate) fn observe_error(&self, err: &StoreError) {
        if err.is_database_away() {
            self.set(false);
        }
    }

    fn set(&self, reachable: bool) {
        self.reachable.send_if_modified(|was| {
            let changed = *was != reachable;
            if changed && reachable {
                tracing::info!("the database answers again");
            } else if changed {
                tracing::error!("the database does not answer; calls that need it fail UNAVAILABLE until it does");
            }
            *was = reachable;
            changed
        });
    }
}

/// `call` within `limit`: its outcome, or [`StoreError::Deadline`] once `limit` passed (the
/// call is dropped: its transaction, if any, is rolled back by PostgreSQL when the connection
/// closes).
pub(crate) async fn within<T, E: From<StoreError>>(
    limit: Duration,
    call: impl Future<Output = Result<T, E>>,
) -> Result<T, E> {
    match tokio::time::timeout(limit, call).await {
        Ok(outcome) => outcome,
        Err(_) => Err(E::from(StoreError::Deadline(limit))),
    }
}

impl DatabaseTimeouts {
    /// The deadline of a call of `kind`.
    pub(crate) fn of(&self, kind: CallKind) -> Duration {
        match kind {
            CallKind::Call => self.call,
            CallKind::Bulk => self.bulk,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_end_a_lost_transaction_before_a_healthy_waiter_gives_up() {
        let t = DatabaseTimeouts::default();
        assert_eq!(t.call, Duration::from_secs(5));
        assert!(t.idle_in_transaction < t.lock && t.lock < t.call);
        assert!(t.keepalives_idle + t.keepalives_interval * t.keepalives_count <= t.call * 2);
        assert_eq!(t.check(), Ok(()));
        let options = session_options(&t);
        assert!(options.contains(&("lock_timeout", "4000".into())));
        assert!(options.contains(&("idle_in_transaction_session_timeout", "3000".into())));
        assert!(options.contains(&("tcp_keepalives_idle", "3".into())));
    }

    #[test]
    fn bounds_that_cannot_hold_are_refused_by_name() {
        let t = DatabaseTimeouts {
            lock: Duration::ZERO,
            ..Default::default()
        };
        assert!(t.check().unwrap_err().contains("lock_seconds"));
        let t = DatabaseTimeouts {
            bulk: Duration::from_secs(1),
            ..Default::default()
        };
        assert!(t.check().unwrap_err().contains("bulk_seconds"));
    }

    #[tokio::test]
    async fn a_call_past_its_deadline_fails_as_the_database_away() {
        let health = DatabaseHealth::new();
        let stalled: Result<(), StoreError> = within(Duration::from_millis(50), async {
            tokio::time::sleep(Duration::from_secs(60)).await;
            Ok(())
        })
        .await;
        assert!(matches!(stalled, Err(StoreError::Deadline(_))));
        health.observe(&stalled);
        assert!(!health.is_reachable());
        health.observe(&Ok::<_, StoreError>(()));
        assert!(health.is_reachable());
    }
}
