//! Step 3 of the group commit: the rows its accepted batches leave besides their steps (each
//! moved session's cursor, each batch's digest, the counters of each run and iteration),
//! gathered once for either backend to write.

use std::collections::HashMap;

use super::batch::EncodedBatch;
use super::checks::{Cursor, Decision};
use crate::domain::IterationStats;

/// Step 3's rows: each moved session's cursor, each accepted batch's digest, and the
/// counters of each (run, iteration) the group touched.
pub(super) struct Bookkeeping {
    pub(super) moved: Vec<CursorRow>,
    pub(super) digests: Vec<(i64, i64, [u8; 16])>,
    pub(super) counters: Vec<(i64, IterationStats)>,
    /// When the group's newest accepted batch arrived: the moved sessions' `last_seen_ms`.
    pub(super) seen_ms: i64,
}

impl Bookkeeping {
    /// The group's bookkeeping; `None` when no batch was accepted.
    pub(super) fn of(
        entries: &[EncodedBatch],
        decisions: &[Decision],
        cursors: &HashMap<i64, Cursor>,
    ) -> Option<Bookkeeping> {
        let mut digests = Vec::new();
        let mut counters: Vec<(i64, IterationStats)> = Vec::new();
        let mut seen_ms = 0;
        for (entry, decision) in entries.iter().zip(decisions) {
            let Decision::Accept { by_iteration, .. } = decision else {
                continue;
            };
            let batch = &entry.batch;
            seen_ms = seen_ms.max(batch.now_ms);
            digests.push((batch.session_key, batch.sequence as i64, batch.digest.0));
            for stats in by_iteration {
                let same = |(run_key, total): &&mut (i64, IterationStats)| {
                    *run_key == batch.run_key && total.iteration == stats.iteration
                };
                match counters.iter_mut().find(same) {
                    Some((_, total)) => {
                        total.steps += stats.steps;
                        total.labeled_steps += stats.labeled_steps;
                        total.episodes += stats.episodes;
                        total.aggregated += stats.aggregated;
                        total.takeovers += stats.takeovers;
                    }
                    None => counters.push((batch.run_key, *stats)),
                }
            }
        }
        if digests.is_empty() {
            return None;
        }
        let moved = cursors
            .iter()
            .filter(|(_, c)| c.moved)
            .map(|(&key, c)| {
                let (episode, t) = c.last.unzip();
                (key, c.last_sequence, episode, t, c.added_steps)
            })
            .collect();
        Some(Bookkeeping {
            moved,
            digests,
            counters,
            seen_ms,
        })
    }
}

/// A session's cursor as the UPDATE reads it: key, sequence, episode, t, steps added.
pub(super) type CursorRow = (i64, i64, Option<u64>, Option<u32>, u64);
