//! Trainer leases: which replica trains each run, when several share one PostgreSQL database.
//!
//! A replica claims a run's lease for a time to live and renews it before it runs out (a
//! heartbeat); while it holds the lease no other replica trains the run. A lease that ran out
//! (its replica died, or lost the database) is taken by the next replica that claims it. The
//! database's clock decides, so the replicas' clocks need not agree. Publishing a version is
//! guarded apart from the lease (`versions.rs`: version N + 1 only over version N), so even a
//! replica that went on fitting after its lease ran out cannot publish a version twice.
//!
//! SQLite has one process: its single server holds every lease, always.

use std::time::Duration;

use super::backend::{CallKind, Db};
use super::{Store, StoreError};

impl Store {
    /// Claims or renews the trainer lease of `run_key` for `holder` for `ttl`: true when
    /// `holder` holds it now, false when another replica's lease is still live.
    pub async fn claim_trainer_lease(
        &self,
        run_key: i64,
        holder: &str,
        ttl: Duration,
    ) -> Result<bool, StoreError> {
        let Db::Postgres(pool) = &*self.db else {
            return Ok(true);
        };
        let claim = sqlx::query_scalar(
            "INSERT INTO trainer_leases (run_key, holder, expires_at, acquired_at)
             VALUES ($1, $2, now() + $3 * interval '1 millisecond', now())
             ON CONFLICT (run_key) DO UPDATE SET
               holder = excluded.holder,
               expires_at = excluded.expires_at,
               acquired_at = CASE WHEN trainer_leases.holder = excluded.holder
                                  THEN trainer_leases.acquired_at ELSE now() END
             WHERE trainer_leases.holder = excluded.holder OR trainer_leases.expires_at < now()
             RETURNING holder",
        )
        .bind(run_key)
        .bind(holder)
        .bind(ttl.as_millis() as i64)
        .fetch_optional(pool);
        let held: Option<String> = self
            .bounded(CallKind::Call, async { Ok(claim.await?) })
            .await?;
        Ok(held.is_some())
    }

    /// Gives the lease up (the replica is stopping), so another takes the run over at once.
    pub async fn release_trainer_lease(
        &self,
        run_key: i64,
        holder: &str,
    ) -> Result<(), StoreError> {
        if let Db::Postgres(pool) = &*self.db {
            let release =
                sqlx::query("DELETE FROM trainer_leases WHERE run_key = $1 AND holder = $2")
                    .bind(run_key)
                    .bind(holder)
                    .execute(pool);
            self.bounded(CallKind::Call, async { Ok(release.await?) })
                .await?;
        }
        Ok(())
    }
}
