//! What an iteration still takes from a worker, as the server's acks say it.

use crate::domain::RunSpec;
use crate::proto as pb;

/// What the iteration still takes from this worker, as far as it knows: the server's `wants`
/// of the last ack less the steps sent since. `None`: no such bound.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Credit {
    pub(super) steps: Option<i64>,
    pub(super) episodes: Option<i64>,
}

impl Credit {
    /// The whole quota, for an iteration nothing is known of yet.
    pub(super) fn full(spec: &RunSpec) -> Credit {
        let quota = spec.labeled_quota();
        Credit {
            steps: (quota.steps > 0).then_some(i64::from(quota.steps)),
            episodes: (quota.episodes > 0).then_some(i64::from(quota.episodes)),
        }
    }

    /// The server's `wants`, less `in_flight` steps that count and it has not committed.
    pub(super) fn of(wants: &pb::IterationWants, in_flight: u64) -> Credit {
        Credit {
            steps: wants.steps.map(|w| w as i64 - in_flight as i64),
            episodes: wants.episodes.map(|e| e as i64),
        }
    }

    /// Whether a new episode is wanted (a hint: others may take it first).
    pub(super) fn episode_wanted(&self) -> bool {
        match (self.steps, self.episodes) {
            (_, Some(e)) if e > 0 => true,
            (Some(s), _) => s > 0,
            (None, Some(_)) => false,
            (None, None) => true,
        }
    }

    /// Under a step quota alone: the steps wanted are out, so the worker stops mid-episode.
    pub(super) fn steps_spent(&self) -> bool {
        self.episodes.is_none() && self.steps.is_some_and(|s| s <= 0)
    }
}
