//! One trainer per run across replicas: the trainer lease.
//!
//! A run's trainer (and its webhook expert) work only on the replica that holds the run's
//! trainer lease in the database ([`Store::claim_trainer_lease`]). Every replica's trainer
//! task of the run claims it every [`CLAIM_INTERVAL`]; the holder renews it every
//! [`RENEW_INTERVAL`], for [`TRAINER_LEASE_TTL`] each time. When the holder dies its lease
//! runs out, and another replica's next claim takes it: the run is trained again at most
//! `TRAINER_LEASE_TTL + CLAIM_INTERVAL` (12 s) after its last renewal. A holder that cannot
//! renew in time (the database lost, or another replica holding the lease) stops training at
//! once and claims again like the others. The fit it was in the middle of is dropped; the
//! next holder fits the iteration again from the store.
//!
//! On SQLite, the only server holds every lease.
//!
//! [`Store::claim_trainer_lease`]: crate::store::Store::claim_trainer_lease

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::Runs;
use crate::service::RunHandle;

/// How long a lease holds without a renewal.
pub const TRAINER_LEASE_TTL: Duration = Duration::from_secs(10);

/// How often the holder renews its lease: three tries before it runs out.
pub const RENEW_INTERVAL: Duration = Duration::from_millis(3300);

/// How often a replica that does not hold a run's lease tries to take it.
pub const CLAIM_INTERVAL: Duration = Duration::from_secs(2);

impl Runs {
    /// Runs `work` for `run` while this replica holds the run's trainer lease, from the
    /// moment it takes the lease; when the lease is lost, `work` is dropped and the lease
    /// claimed again. Returns once `work` returns (the run finished, or shutdown), giving the
    /// lease up so another replica need not wait for it to run out.
    pub async fn while_training<F, W>(&self, run: &Arc<RunHandle>, work: W)
    where
        W: Fn() -> F,
        F: Future<Output = ()>,
    {
        if !self.store.is_shared() {
            run.set_trained_here(true);
            work().await;
            run.set_trained_here(false);
            return;
        }
        loop {
            if !self.claim_until_held(run).await {
                return;
            }
            tracing::info!(run = %run.id, replica = %self.core.replica, "took the trainer lease");
            // What the previous holder published, before fitting on top of it.
            if let Err(err) = self.catch_up(run).await {
                tracing::warn!(run = %run.id, error = %err, "reading the run back failed; training on what this replica holds");
            }
            run.set_trained_here(true);
            let outcome = tokio::select! {
                () = work() => None,
                lost = self.renew_until_lost(run) => Some(lost),
            };
            run.set_trained_here(false);
            match outcome {
                None => {
                    if let Err(err) = self
                        .store
                        .release_trainer_lease(run.key, &self.core.replica)
                        .await
                    {
                        tracing::warn!(run = %run.id, error = %err, "giving the trainer lease up failed; it runs out by itself");
                    }
                    return;
                }
                Some(reason) => {
                    tracing::warn!(run = %run.id, replica = %self.core.replica, reason, "lost the trainer lease; training stopped here");
                }
            }
        }
    }

    /// Claims the lease until it is held (true), or the run finishes or the service shuts
    /// down (false).
    async fn claim_until_held(&self, run: &RunHandle) -> bool {
        loop {
            if self.core.shutdown.is_cancelled() || run.state().status.is_finished() {
                return false;
            }
            match self
                .store
                .claim_trainer_lease(run.key, &self.core.replica, TRAINER_LEASE_TTL)
                .await
            {
                Ok(true) => return true,
                Ok(false) => {}
                Err(err) => {
                    tracing::warn!(run = %run.id, error = %err, "claiming the trainer lease failed")
                }
            }
            tokio::select! {
                _ = tokio::time::sleep(CLAIM_INTERVAL) => {}
                _ = self.core.shutdown.cancelled() => return false,
            }
        }
    }

    /// Renews the lease until a renewal is refused, or none succeeded before the lease ran
    /// out; says which.
    async fn renew_until_lost(&self, run: &RunHandle) -> &'static str {
        let mut held_until = Instant::now() + TRAINER_LEASE_TTL;
        loop {
            tokio::time::sleep(RENEW_INTERVAL).await;
            let asked = Instant::now();
            match self
                .store
                .claim_trainer_lease(run.key, &self.core.replica, TRAINER_LEASE_TTL)
                .await
            {
                Ok(true) => held_until = asked + TRAINER_LEASE_TTL,
                Ok(false) => return "another replica holds it",
                Err(err) => {
                    tracing::warn!(run = %run.id, error = %err, "renewing the trainer lease failed");
                    // Stop before the lease can have run out: another replica may take it
                    // then.
                    if Instant::now() + RENEW_INTERVAL >= held_until {
                        return "the database did not answer in time";
                    }
                }
            }
        }
    }

    /// Reads the run back from the store, as the replica that trained it before left it.
    async fn catch_up(&self, run: &RunHandle) -> anyhow::Result<()> {
        let epoch = run.count_epoch();
        if let Some(row) = self.store.load_run(run.key).await? {
            let fresh = self.load_run(row).await?;
            run.follow(epoch, fresh);
        }
        Ok(())
    }
}
