//! What a run holds of its learned reward: the reset pools, version 0, the newest and a few
//! recent versions with their weights, and what every version measured.

use super::*;

impl RunHandle {
    /// The reset pools `SampleResets` holds for the run, if it holds them now (and is not
    /// reading them).
    pub fn cached_reset_pools(&self) -> Option<Arc<ResetPools>> {
        self.reset_pools
            .try_lock()
            .ok()
            .and_then(|pools| pools.clone())
    }

    pub fn newest_discriminator(&self) -> Arc<Discriminator> {
        self.discriminators
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .newest
            .clone()
    }

    /// Version 0, the zero reward.
    pub fn initial_discriminator(&self) -> Arc<Discriminator> {
        self.discriminators
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .initial
            .clone()
    }

    /// A version of the reward that the run holds in memory (0 asks for the newest); `None`
    /// for one that only the store may have ([`Service::discriminator`](super::Service)
    /// reads it).
    pub fn held_discriminator(&self, version: u32) -> Option<Arc<Discriminator>> {
        let versions = self
            .discriminators
            .read()
            .unwrap_or_else(|p| p.into_inner());
        if version == 0 {
            return Some(versions.newest.clone());
        }
        versions.held(version)
    }

    /// Keeps an older version read back from the store among the few held.
    pub(crate) fn remember_discriminator(&self, discriminator: Arc<Discriminator>) {
        let mut versions = self
            .discriminators
            .write()
            .unwrap_or_else(|p| p.into_inner());
        if versions.held(discriminator.version).is_some() {
            return;
        }
        if versions.recent.len() == RECENT_DISCRIMINATORS {
            versions.recent.pop_front();
        }
        versions.recent.push_back(discriminator);
    }

    /// What every version after 0 measured, oldest first.
    pub fn reward_reports(&self) -> Vec<RewardReport> {
        self.discriminators
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .reports
            .clone()
    }

    pub fn subscribe_discriminator(&self) -> watch::Receiver<u32> {
        self.discriminator_watch.subscribe()
    }

    pub(crate) fn install_discriminator(&self, discriminator: Discriminator) {
        let version = discriminator.version;
        {
            let mut versions = self
                .discriminators
                .write()
                .unwrap_or_else(|p| p.into_inner());
            versions.reports.push(RewardReport {
                version,
                iteration: discriminator.iteration,
                report: discriminator.report,
            });
            versions.newest = Arc::new(discriminator);
        }
        self.discriminator_watch.send_replace(version);
    }
}
