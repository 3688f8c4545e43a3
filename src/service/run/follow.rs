//! A run as replicas share it: whether its trainer runs here, the counters read back from the
//! store against the commits made here, and the archived flag (`service::follow`).

use super::*;

impl RunHandle {
    /// Archived or brought back here (an `ArchiveRun` this replica committed).
    pub(crate) fn set_archived(&self, archived: bool) {
        let mut flag = self.archived.lock().unwrap_or_else(|p| p.into_inner());
        *flag = (archived, flag.1 + 1);
    }

    /// Where the changes made here stand, before a head is read from the store.
    pub(crate) fn archive_epoch(&self) -> u64 {
        self.archived.lock().unwrap_or_else(|p| p.into_inner()).1
    }

    /// The flag as a head read after [`archive_epoch`](Self::archive_epoch) said `epoch`
    /// holds it: taken only if no change was made here since (which the head may lack).
    pub(crate) fn follow_archived(&self, epoch: u64, archived: bool) {
        let mut flag = self.archived.lock().unwrap_or_else(|p| p.into_inner());
        if flag.1 == epoch {
            flag.0 = archived;
        }
    }

    /// Whether this replica trains the run now.
    pub fn trained_here(&self) -> bool {
        *self.trainer_here.borrow()
    }

    pub(crate) fn set_trained_here(&self, here: bool) {
        self.trainer_here.send_replace(here);
    }

    /// Waits until this replica trains the run.
    pub async fn until_trained_here(&self) {
        let mut here = self.trainer_here.subscribe();
        // The sender lives as long as the run: this waits, or returns once it is here.
        let _ = here.wait_for(|here| *here).await;
    }

    /// Steps and labels the counters in memory hold, as [`RunHead::counted`] counts them in
    /// the store.
    ///
    /// [`RunHead::counted`]: crate::store::RunHead::counted
    pub(crate) fn counted(&self) -> u64 {
        self.counts
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .map(|c| c.steps + c.labeled_steps + c.surplus)
            .sum()
    }

    /// Marks a commit of this replica under way until the guard is dropped, after its counts
    /// are in memory.
    pub(crate) fn counting(self: &Arc<Self>) -> LocalCount {
        let mut counts = self.local_counts.lock().unwrap_or_else(|p| p.into_inner());
        counts.0 += 1;
        counts.1 += 1;
        LocalCount(self.clone())
    }

    /// Where the local commits stand, before the counters are read back from the store;
    /// `None` while one is under way.
    pub(crate) fn count_epoch(&self) -> Option<u64> {
        let counts = self.local_counts.lock().unwrap_or_else(|p| p.into_inner());
        (counts.0 == 0).then_some(counts.1)
    }

    /// The counters as the store holds them, committed by any replica, read after
    /// [`count_epoch`](Self::count_epoch) said `epoch`: taken only if no local commit came
    /// since (whose counts the read may or may not hold).
    pub(crate) fn replace_counts(&self, epoch: u64, counts: Vec<IterationStats>) {
        let local = self.local_counts.lock().unwrap_or_else(|p| p.into_inner());
        if *local != (0, epoch) {
            return;
        }
        *self.counts.lock().unwrap_or_else(|p| p.into_inner()) =
            counts.into_iter().map(|c| (c.iteration, c)).collect();
    }

    /// Takes the state, versions and rewards of `fresh`, the run as another replica left it
    /// in the store, and its counters if `epoch` (read before it) says no local commit came
    /// between; watchers see the new state, and new versions' watchers the new version.
    pub(crate) fn follow(&self, epoch: Option<u64>, fresh: RunHandle) {
        *self.history.lock().unwrap_or_else(|p| p.into_inner()) = fresh.history();
        *self.failed_reason.lock().unwrap_or_else(|p| p.into_inner()) = fresh.failed_reason();
        self.saw_worker(fresh.last_worker_seen_ms.load(Ordering::Relaxed));
        if let Some(epoch) = epoch {
            self.replace_counts(
                epoch,
                fresh
                    .counts
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .values()
                    .copied()
                    .collect(),
            );
        }
        *self.newest.write().unwrap_or_else(|p| p.into_inner()) = fresh.newest_policy();
        let reward_version = {
            let fresh_versions = fresh
                .discriminators
                .read()
                .unwrap_or_else(|p| p.into_inner())
                .clone();
            let version = fresh_versions.newest.version;
            *self
                .discriminators
                .write()
                .unwrap_or_else(|p| p.into_inner()) = fresh_versions;
            version
        };
        self.discriminator_watch
            .send_if_modified(|v| std::mem::replace(v, reward_version) != reward_version);
        let mut state = fresh.state();
        self.state.send_if_modified(|s| {
            // A cancellation is for good: a row read before it was committed does not undo it.
            if s.status == RunStatus::Cancelled {
                state.status = RunStatus::Cancelled;
            }
            std::mem::replace(s, state) != state
        });
    }
}
