//! Following the shared database: what replicas that share one PostgreSQL database learn of
//! each other's work.
//!
//! Each replica holds every run in memory (its state, newest policy, counters and reward
//! versions) and serves them from there. When others write to the same database, a
//! replica reads what changed every [`FOLLOW_INTERVAL`]: one statement over all runs
//! ([`Store::run_heads`](crate::store::Store::run_heads)), then, for a run that moved, what it
//! needs of it. So a run created on one replica is served by the others, and a version
//! published by one reaches `WatchPolicy`, `GetPolicy` and `Act` on the others within
//! about one interval. Steps and labels committed through other replicas wake the run's
//! trainer and webhook expert here, where they run.
//!
//! A run this replica trains is its own to move on: for it only the counters are read
//! back, since the state in memory (a fit under way) is newer than the store's; a cancellation
//! made elsewhere reaches it too. A run another replica deleted is forgotten here, and the
//! archived flag and the last worker seen are taken from every head.
//!
//! SQLite has one server per file, which has nothing to follow.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use super::Runs;
use crate::domain::{ApiError, RunStatus};
use crate::service::RunHandle;
use crate::store::RunHead;

/// How often a replica reads what the others changed: the bound on how late a version
/// published elsewhere reaches this replica's watchers.
pub const FOLLOW_INTERVAL: Duration = Duration::from_millis(500);

impl Runs {
    /// Follows the shared database until shutdown (a no-op on SQLite).
    pub(super) async fn follow(self: Arc<Self>) {
        if !self.store.is_shared() {
            return;
        }
        let mut seen: HashMap<i64, RunHead> = HashMap::new();
        loop {
            tokio::select! {
                _ = tokio::time::sleep(FOLLOW_INTERVAL) => {}
                _ = self.core.shutdown.cancelled() => return,
            }
            // A failure that was the database not answering is followed by the store's
            // health (the replica says NOT_SERVING), as every call's is.
            if let Err(err) = self.follow_once(&mut seen).await {
                tracing::warn!(error = %err, "reading what other replicas changed failed; trying again");
            }
        }
    }

    /// Reads `run` back from the shared database now, if the database holds a newer policy
    /// version than this replica does: a worker that failed over from the replica that
    /// published it may send steps of that version before the next look of [`Runs::follow`]
    /// brought it here. A no-op on SQLite, and when the store holds nothing newer.
    pub(crate) async fn read_back_if_behind(&self, run: &RunHandle) -> Result<(), ApiError> {
        if !self.store.is_shared() {
            return Ok(());
        }
        let epoch = run.count_epoch();
        let Some(row) = self.store.load_run(run.key).await? else {
            return Ok(());
        };
        if row.policy_version <= run.state().policy_version {
            return Ok(());
        }
        tracing::info!(run = %run.id, version = row.policy_version, "catching up with a version another replica published");
        self.take_back(run, epoch, row).await.map_err(|e| {
            ApiError::Internal(e.context("reading back a run another replica moved on"))
        })
    }

    /// One look at every run's head: new runs registered, moved runs read back, deleted runs
    /// forgotten.
    async fn follow_once(&self, seen: &mut HashMap<i64, RunHead>) -> anyhow::Result<()> {
        // Each run with where its local commits stood before the heads are read: a head read
        // before a local commit finished may lack it while the run's counters in memory
        // already hold it, which is no sign of another replica's commits.
        // So too the archived flag: a head read before an archive made here lacks it.
        let held: HashMap<i64, (Arc<RunHandle>, Option<u64>, u64)> = self
            .runs()
            .into_iter()
            .map(|run| {
                let epoch = run.count_epoch();
                let archive_epoch = run.archive_epoch();
                (run.key, (run, epoch, archive_epoch))
            })
            .collect();
        let heads = self.store.run_heads().await?;
        // A run held here that the database no longer has was deleted by another replica
        // (after this snapshot of the held runs was taken: a run is registered only once its
        // row is committed).
        let stored: std::collections::HashSet<i64> = heads.iter().map(|head| head.key).collect();
        for (run, ..) in held.values().filter(|(run, ..)| !stored.contains(&run.key)) {
            tracing::info!(run = %run.id, "following a run another replica deleted");
            self.forget(run);
            seen.remove(&run.key);
        }
        for head in heads {
            let Some((run, epoch_before, archive_epoch)) = held.get(&head.key).cloned() else {
                let Some(row) = self.store.load_run(head.key).await? else {
                    continue;
                };
                if self.run(&row.id).is_ok() {
                    continue;
                }
                let handle = self.load_run(row).await?;
                tracing::info!(run = %handle.id, "following a run another replica created");
                self.register(Arc::new(handle));
                seen.insert(head.key, head);
                continue;
            };
            let before = seen.get(&head.key).copied();
            // Archived or brought back in the database, here or elsewhere (a head read before a
            // change made here does not undo it).
            run.follow_archived(archive_epoch, head.archived);
            run.saw_worker(head.last_worker_seen_ms);
            if head.status == RunStatus::Cancelled && run.state().status != RunStatus::Cancelled {
                // Cancelled elsewhere: its tasks stop here too, the trainer's among them.
                run.mark_cancelled();
            }
            // Counters that differ from what this replica holds moved through another one:
            // this replica's own commits are counted (and woke its tasks) as they commit. Only
            // when no local commit was under way or came since the heads were read; else the
            // next look decides.
            let settled = epoch_before.is_some() && run.count_epoch() == epoch_before;
            let counted_elsewhere = settled && run.counted() != head.counted;
            if before == Some(head) && !counted_elsewhere {
                continue;
            }
            let state = run.state();
            let moved = state.policy_version != head.policy_version
                || state.iteration != head.iteration
                || state.best_version != head.best_version
                || (head.status.is_finished() && state.status != head.status)
                || run.newest_discriminator().version != head.reward_version;
            // A version newer than the one this replica trains from was published elsewhere:
            // the replica that held the trainer lease before committed it after this one took
            // the lease over (and read the run back). Training on would only fit that version
            // again, refused each time as published already; the run is read back instead.
            let behind = head.policy_version > state.policy_version;
            if moved && (!run.trained_here() || behind) {
                let epoch = run.count_epoch();
                if let Some(row) = self.store.load_run(head.key).await? {
                    self.take_back(&run, epoch, row).await?;
                    self.core
                        .metrics
                        .run_progress(&run.id, head.iteration, head.policy_version);
                }
            } else if counted_elsewhere {
                // Compared with what is held rather than with the last look, so that counts
                // a local commit held back are set right by the next look.
                if let Some(epoch) = run.count_epoch() {
                    run.replace_counts(epoch, self.store.iteration_stats(run.key).await?);
                }
            }
            if before.is_some() && counted_elsewhere {
                run.wake.notify_one();
                run.queue_wake.notify_one();
            }
            // Only now: a look that failed half way is done again at the next.
            seen.insert(head.key, head);
        }
        Ok(())
    }
}
