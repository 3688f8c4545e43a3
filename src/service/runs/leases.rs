//! One trainer per run across replicas, the runs spread over them: the trainer lease.
//!
//! A run's trainer (and its webhook expert) work only on the replica that holds the run's
//! trainer lease in the database ([`Store::claim_trainer_lease`]). The holder renews it every
//! [`RENEW_INTERVAL`], for [`TRAINER_LEASE_TTL`] each time; every other replica's trainer
//! task of the run claims it every [`CLAIM_INTERVAL`].
//!
//! The spread: each replica beats every [`HEARTBEAT_INTERVAL`] in the `replicas` table, live
//! for [`REPLICA_TTL`]. With N unfinished runs and R live replicas, a replica claims a free
//! lease only while it holds fewer than its fair share ⌈N / R⌉ (one statement counts and
//! claims, and a replica claims one run at a time, so claims never take it past its share).
//! A replica that holds more than its share (a replica joined) gives the excess up, one run
//! at a time and only between fits (the run collecting, never fitting), and the replica below
//! its share takes it at its next claim. A lease found free for [`UNCLAIMED_GRACE`] is
//! claimed whatever the share, and kept, so no run waits on a share counted wrong.
//!
//! The bound: a run is trained again at most `TRAINER_LEASE_TTL + CLAIM_INTERVAL` (12 s)
//! after its holder's last renewal (it died, or lost the database), or after the database
//! came back when it was away longer than that. A dead replica's row runs out before its
//! leases do (`REPLICA_TTL` 6 s < `TRAINER_LEASE_TTL − RENEW_INTERVAL` 6.7 s), so the
//! survivors' shares have grown by the time its leases are free. Claims tick every
//! `CLAIM_INTERVAL` whatever the database does: each is bounded by the interval. A holder that
//! cannot renew stops training before its lease can run out: each renewal is bounded by
//! the time the lease has left, less [`STOP_MARGIN`]. The fit it was in the middle of is
//! dropped; the next holder fits the iteration again from the store.
//!
//! On SQLite, the only server holds every lease.
//!
//! [`Store::claim_trainer_lease`]: crate::store::Store::claim_trainer_lease

use std::future::Future;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::Runs;
use crate::domain::RunStatus;
use crate::service::RunHandle;
use crate::store::Claim;

/// How long a lease holds without a renewal.
pub const TRAINER_LEASE_TTL: Duration = Duration::from_secs(10);

/// How often the holder renews its lease: three tries before it runs out.
pub const RENEW_INTERVAL: Duration = Duration::from_millis(3300);

/// How often a replica that does not hold a run's lease tries to take it.
pub const CLAIM_INTERVAL: Duration = Duration::from_secs(2);

/// How often a replica says it is alive in `replicas`.
pub const HEARTBEAT_INTERVAL: Duration = Duration::from_secs(2);

/// How long a replica's row counts it alive without a heartbeat: three beats, and shorter
/// than the least a dead replica's lease has left (`TRAINER_LEASE_TTL - RENEW_INTERVAL`).
pub const REPLICA_TTL: Duration = Duration::from_secs(6);

/// How long a lease may be free, refused to this replica for its share, before it claims it
/// anyway.
pub const UNCLAIMED_GRACE: Duration = Duration::from_secs(4);

/// How long before its lease can run out a holder that could not renew stops.
pub const STOP_MARGIN: Duration = Duration::from_millis(500);

/// How often a holder over its share looks whether a run can be given up.
const GIVE_WAY_POLL: Duration = Duration::from_millis(500);

/// Why training a run here ended.
enum Ended {
    /// `work` returned: the run finished, or shutdown.
    Done,
    /// The lease was lost, for this reason.
    Lost(&'static str),
    /// This replica held more than its share and gave this run up.
    GaveWay,
}

/// A lease counted among those this replica holds while the guard lives (whatever drops the
/// trainer's future).
struct Counted<'a>(Option<&'a AtomicUsize>);

impl<'a> Counted<'a> {
    fn new(held: &'a AtomicUsize) -> Self {
        held.fetch_add(1, Ordering::SeqCst);
        Counted(Some(held))
    }

    /// Giving way counted the lease off already.
    fn given_way(&mut self) {
        self.0 = None;
    }
}

impl Drop for Counted<'_> {
    fn drop(&mut self) {
        if let Some(held) = self.0 {
            held.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

impl Runs {
    /// Runs `work` for `run` while this replica holds the run's trainer lease, from the
    /// moment it takes the lease; when the lease is lost or given up to another replica,
    /// `work` is dropped and the lease claimed again. Returns once `work` returns (the run
    /// finished, or shutdown), giving the lease up so another replica need not wait for it to
    /// run out.
    pub async fn while_training<F, W>(&self, run: &Arc<RunHandle>, work: W)
    where
        W: Fn() -> F,
        F: Future<Output = ()>,
    {
        if !self.store.is_shared() {
            self.trained_here(run, true);
            work().await;
            self.trained_here(run, false);
            return;
        }
        loop {
            let Some((claimed_at, forced)) = self.claim_until_held(run).await else {
                return;
            };
            let mut counted = Counted::new(&self.spread.held);
            tracing::info!(run = %run.id, replica = %self.core.replica, "took the trainer lease");
            // What the previous holder published, before fitting on top of it.
            if let Err(err) = self.catch_up(run).await {
                tracing::warn!(run = %run.id, error = %err, "reading the run back failed; training on what this replica holds");
            }
            self.trained_here(run, true);
            let ended = tokio::select! {
                () = work() => Ended::Done,
                lost = self.renew_until_lost(run, claimed_at) => Ended::Lost(lost),
                // A lease every share refused is kept: giving it up would leave it so again.
                () = self.until_given_way(run), if !forced => Ended::GaveWay,
            };
            self.trained_here(run, false);
            if matches!(ended, Ended::GaveWay) {
                counted.given_way();
            }
            drop(counted);
            match ended {
                Ended::Done => {
                    self.release(run).await;
                    return;
                }
                Ended::GaveWay => {
                    tracing::info!(run = %run.id, replica = %self.core.replica, "gave the trainer lease up: this replica held more than its share");
                    self.release(run).await;
                }
                Ended::Lost(reason) => {
                    tracing::warn!(run = %run.id, replica = %self.core.replica, reason, "lost the trainer lease; training stopped here");
                }
            }
        }
    }

    /// The replica that trains `run` now: the holder of its live lease, or this replica on
    /// SQLite.
    pub async fn trainer_of(&self, run: &RunHandle) -> Option<String> {
        if !self.store.is_shared() {
            return Some(self.core.replica.clone());
        }
        match self.store.trainer_lease_holder(run.key).await {
            Ok(holder) => holder,
            Err(err) => {
                tracing::warn!(run = %run.id, error = %err, "reading the trainer lease failed");
                None
            }
        }
    }

    /// Beats in `replicas` every [`HEARTBEAT_INTERVAL`] until shutdown, keeping the count of
    /// live replicas for the fair share, then takes this replica's row out. Only with a
    /// shared database.
    pub(super) async fn heartbeat(self: Arc<Self>) {
        if !self.store.is_shared() {
            return;
        }
        loop {
            tokio::select! {
                _ = tokio::time::sleep(HEARTBEAT_INTERVAL) => {}
                _ = self.core.shutdown.cancelled() => break,
            }
            self.beat().await;
        }
        if let Err(err) = self.store.leave(&self.core.replica).await {
            tracing::warn!(error = %err, "taking this replica out of `replicas` failed; its row runs out by itself");
        }
    }

    /// One heartbeat; a failed one leaves the count as it was.
    pub(super) async fn beat(&self) {
        match self.store.beat(&self.core.replica, REPLICA_TTL).await {
            Ok(live) => {
                let before = self.spread.replicas.swap(live, Ordering::SeqCst);
                if before != live {
                    tracing::info!(replica = %self.core.replica, replicas = live, "live replicas changed");
                }
            }
            Err(err) => tracing::warn!(error = %err, "the replica heartbeat failed"),
        }
    }

    /// The unfinished runs this replica knows of: N of the fair share.
    fn unfinished(&self) -> usize {
        self.runs()
            .iter()
            .filter(|run| !run.state().status.is_finished())
            .count()
    }

    /// ⌈N / R⌉, by this replica's last count of R.
    fn fair_share(&self) -> usize {
        let replicas = self.spread.replicas.load(Ordering::SeqCst).max(1);
        self.unfinished().div_ceil(replicas)
    }

    /// Marks `run` trained here or not, in the run and in the metrics.
    fn trained_here(&self, run: &RunHandle, here: bool) {
        run.set_trained_here(here);
        self.core
            .metrics
            .trainer_lease(&run.id, &self.core.replica, here);
    }

    /// Gives the lease of `run` up, so another replica takes it at its next claim.
    async fn release(&self, run: &RunHandle) {
        if let Err(err) = self
            .store
            .release_trainer_lease(run.key, &self.core.replica)
            .await
        {
            tracing::warn!(run = %run.id, error = %err, "giving the trainer lease up failed; it runs out by itself");
        }
    }

    /// Claims the lease until it is held (when the claim that took it was asked, and whether
    /// it was taken past this replica's share), or the run finishes or the service shuts down
    /// (`None`): a claim every [`CLAIM_INTERVAL`], each bounded by it.
    async fn claim_until_held(&self, run: &RunHandle) -> Option<(Instant, bool)> {
        let mut refused_since: Option<Instant> = None;
        loop {
            if self.core.shutdown.is_cancelled() || run.state().status.is_finished() {
                return None;
            }
            let asked = Instant::now();
            let next = asked + CLAIM_INTERVAL;
            let force = refused_since.is_some_and(|since| since.elapsed() >= UNCLAIMED_GRACE);
            let claim = tokio::time::timeout_at(next, async {
                let _turn = self.spread.claiming.lock().await;
                self.store
                    .claim_fair_trainer_lease(
                        run.key,
                        &self.core.replica,
                        TRAINER_LEASE_TTL,
                        self.unfinished(),
                        force,
                    )
                    .await
            })
            .await;
            match claim {
                Ok(Ok(Claim::Held)) => {
                    if force {
                        tracing::info!(run = %run.id, "claimed a lease free for {UNCLAIMED_GRACE:?} past this replica's share");
                    }
                    return Some((asked, force));
                }
                Ok(Ok(Claim::HeldElsewhere)) => refused_since = None,
                Ok(Ok(Claim::OverShare)) => {
                    refused_since.get_or_insert_with(Instant::now);
                }
                Ok(Err(err)) => {
                    tracing::warn!(run = %run.id, error = %err, "claiming the trainer lease failed")
                }
                Err(_) => {
                    tracing::warn!(run = %run.id, "claiming the trainer lease took over {CLAIM_INTERVAL:?}; claiming again")
                }
            }
            tokio::select! {
                _ = tokio::time::sleep_until(next) => {}
                _ = self.core.shutdown.cancelled() => return None,
            }
        }
    }

    /// Renews the lease until a renewal is refused, or none succeeded before the lease could
    /// run out; says which. Each renewal is bounded by the time the lease has left, so a
    /// holder that lost the database stops within its lease. The lease's time is measured
    /// from before the call that claimed or renewed it (`claimed_at`): the database's `now()`
    /// that set it is later.
    async fn renew_until_lost(&self, run: &RunHandle, claimed_at: Instant) -> &'static str {
        let mut stop_at = claimed_at + TRAINER_LEASE_TTL - STOP_MARGIN;
        loop {
            tokio::time::sleep_until((Instant::now() + RENEW_INTERVAL).min(stop_at)).await;
            let asked = Instant::now();
            let renewal =
                self.store
                    .claim_trainer_lease(run.key, &self.core.replica, TRAINER_LEASE_TTL);
            match tokio::time::timeout_at(stop_at, renewal).await {
                Ok(Ok(true)) => stop_at = asked + TRAINER_LEASE_TTL - STOP_MARGIN,
                Ok(Ok(false)) => return "another replica holds it",
                Ok(Err(err)) => {
                    tracing::warn!(run = %run.id, error = %err, "renewing the trainer lease failed");
                }
                Err(_) => return "the database did not answer before the lease could run out",
            }
            if Instant::now() >= stop_at {
                return "the database did not answer before the lease could run out";
            }
        }
    }

    /// Returns once this replica holds more than its fair share and `run`, collecting (not
    /// fitting), is the one given up: counted off [`Spread::held`] here, so that of two runs
    /// looking at once only the excess goes.
    async fn until_given_way(&self, run: &RunHandle) {
        loop {
            tokio::time::sleep(GIVE_WAY_POLL).await;
            if run.state().status != RunStatus::Collecting {
                continue;
            }
            let share = self.fair_share();
            let gave = self
                .spread
                .held
                .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |held| {
                    (held > share).then(|| held - 1)
                })
                .is_ok();
            if gave {
                return;
            }
        }
    }

    /// Reads the run back from the store, as the replica that trained it before left it.
    async fn catch_up(&self, run: &RunHandle) -> anyhow::Result<()> {
        let epoch = run.count_epoch();
        if let Some(row) = self.store.load_run(run.key).await? {
            self.take_back(run, epoch, row).await?;
        }
        Ok(())
    }

    /// Takes `row`, the run as the store holds it, into `run` (its counters if `epoch`, read
    /// before the row, says no local commit came between).
    pub(super) async fn take_back(
        &self,
        run: &RunHandle,
        epoch: Option<u64>,
        row: crate::store::RunRow,
    ) -> anyhow::Result<()> {
        let fresh = self.load_run(row).await?;
        run.follow(epoch, fresh);
        Ok(())
    }
}
