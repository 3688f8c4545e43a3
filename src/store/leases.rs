//! Trainer leases: which replica trains each run, when several share one PostgreSQL database.
//!
//! A replica claims a run's lease for a time to live and renews it before it runs out (a
//! heartbeat); while it holds the lease no other replica trains the run. A lease that ran out
//! (its replica died, or lost the database) is taken by the next replica that claims it. The
//! database's clock decides, so the replicas' clocks need not agree. Publishing a version is
//! guarded apart from the lease (`versions.rs`: version N + 1 only over version N), so even a
//! replica that went on fitting after its lease ran out cannot publish a version twice.
//!
//! Fair shares: each replica upserts its row in `replicas` by heartbeat ([`Store::beat`]), and
//! a replica claims a free lease only while it holds fewer than ⌈N / R⌉ of them, R the live
//! rows, N the unfinished runs ([`Store::claim_fair_trainer_lease`]). One statement reads the
//! count and takes the lease, so a replica's claims (which it makes one at a time) never
//! take it past its share.
//!
//! SQLite has one process: its single server holds every lease, always.

use std::time::Duration;

use super::backend::{CallKind, Db};
use super::{Store, StoreError};

/// What a fair claim found ([`Store::claim_fair_trainer_lease`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Claim {
    /// The claimant holds the lease now.
    Held,
    /// Another replica's lease is live.
    HeldElsewhere,
    /// The lease is free, but the claimant holds its fair share already.
    OverShare,
}

impl Store {
    /// Claims the trainer lease of `run_key` for `holder` for `ttl` if it is free and
    /// `holder` holds fewer than ⌈`runs` / R⌉ live leases of other runs, R the live replicas
    /// (at least 1); with `force`, whatever it holds. SQLite's only server always holds it.
    pub async fn claim_fair_trainer_lease(
        &self,
        run_key: i64,
        holder: &str,
        ttl: Duration,
        runs: usize,
        force: bool,
    ) -> Result<Claim, StoreError> {
        let Db::Postgres(pool) = &*self.db else {
            return Ok(Claim::Held);
        };
        // held < ⌈N / R⌉ ⟺ held · R < N, for a whole number `held`. The outer SELECT sees
        // the table as the statement found it: `other` is the live holder before the claim.
        let claim = sqlx::query_as(
            "WITH live AS (
                 SELECT GREATEST(count(*), 1) AS replicas FROM replicas WHERE expires_at > now()
             ), mine AS (
                 SELECT count(*) AS held FROM trainer_leases
                 WHERE holder = $2 AND expires_at > now() AND run_key <> $1
             ), claimed AS (
                 INSERT INTO trainer_leases (run_key, holder, expires_at, acquired_at)
                 SELECT $1, $2, now() + $3 * interval '1 millisecond', now()
                 WHERE $5 OR (SELECT held FROM mine) * (SELECT replicas FROM live) < $4
                 ON CONFLICT (run_key) DO UPDATE SET
                   holder = excluded.holder,
                   expires_at = excluded.expires_at,
                   acquired_at = CASE WHEN trainer_leases.holder = excluded.holder
                                      THEN trainer_leases.acquired_at ELSE now() END
                 WHERE trainer_leases.holder = excluded.holder
                    OR trainer_leases.expires_at < now()
                 RETURNING holder
             )
             SELECT EXISTS (SELECT 1 FROM claimed),
                    EXISTS (SELECT 1 FROM trainer_leases
                            WHERE run_key = $1 AND holder <> $2 AND expires_at > now())",
        )
        .bind(run_key)
        .bind(holder)
        .bind(ttl.as_millis() as i64)
        .bind(runs as i64)
        .bind(force)
        .fetch_one(pool);
        let (taken, other): (bool, bool) = self
            .bounded(CallKind::Call, async { Ok(claim.await?) })
            .await?;
        Ok(match (taken, other) {
            (true, _) => Claim::Held,
            (false, true) => Claim::HeldElsewhere,
            (false, false) => Claim::OverShare,
        })
    }

    /// The replica that holds the run's live trainer lease, if any (`None` on SQLite, whose
    /// only server trains every run).
    pub async fn trainer_lease_holder(&self, run_key: i64) -> Result<Option<String>, StoreError> {
        let Db::Postgres(pool) = &*self.db else {
            return Ok(None);
        };
        let holder = sqlx::query_scalar(
            "SELECT holder FROM trainer_leases WHERE run_key = $1 AND expires_at > now()",
        )
        .bind(run_key)
        .fetch_optional(pool);
        self.bounded(CallKind::Call, async { Ok(holder.await?) })
            .await
    }

    /// The heartbeat of `replica`: its row in `replicas` live for `ttl` more (rows gone an
    /// hour are deleted). Returns the live replicas, this one included.
    pub async fn beat(&self, replica: &str, ttl: Duration) -> Result<usize, StoreError> {
        let Db::Postgres(pool) = &*self.db else {
            return Ok(1);
        };
        // The outer SELECT does not see the upsert: it counts the others.
        let beat = sqlx::query_scalar(
            "WITH beat AS (
                 INSERT INTO replicas (id, expires_at)
                 VALUES ($1, now() + $2 * interval '1 millisecond')
                 ON CONFLICT (id) DO UPDATE SET expires_at = excluded.expires_at
             ), gone AS (
                 DELETE FROM replicas WHERE expires_at < now() - interval '1 hour'
             )
             SELECT count(*) FROM replicas WHERE id <> $1 AND expires_at > now()",
        )
        .bind(replica)
        .bind(ttl.as_millis() as i64)
        .fetch_one(pool);
        let others: i64 = self
            .bounded(CallKind::Call, async { Ok(beat.await?) })
            .await?;
        Ok(others as usize + 1)
    }

    /// Removes `replica`'s row (it is stopping): the others count it gone at once.
    pub async fn leave(&self, replica: &str) -> Result<(), StoreError> {
        if let Db::Postgres(pool) = &*self.db {
            let leave = sqlx::query("DELETE FROM replicas WHERE id = $1")
                .bind(replica)
                .execute(pool);
            self.bounded(CallKind::Call, async { Ok(leave.await?) })
                .await?;
        }
        Ok(())
    }

    /// Claims or renews the trainer lease of `run_key` for `holder` for `ttl`: true when
    /// `holder` holds it now, false when another replica's lease is still live. The fair
    /// claim, forced: a renewal keeps what the holder has whatever its share.
    pub async fn claim_trainer_lease(
        &self,
        run_key: i64,
        holder: &str,
        ttl: Duration,
    ) -> Result<bool, StoreError> {
        let claim = self.claim_fair_trainer_lease(run_key, holder, ttl, 0, true);
        Ok(claim.await? == Claim::Held)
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
