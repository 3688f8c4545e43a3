//! Step 3 of the group commit: the rows its accepted batches leave besides their steps (each
//! moved session's cursor, each batch's digest, the counters of each run and iteration, the
//! episodes under way of an episode quota), gathered once for either backend to write.

use super::batch::EncodedBatch;
use super::checks::{Decided, Decision};
use crate::domain::IterationStats;

/// Step 3's rows: each moved session's cursor, each accepted batch's digest, the counters of
/// each (run, iteration) the group touched, and the `open_episodes` rows it ends or writes.
pub(super) struct Bookkeeping {
    pub(super) moved: Vec<CursorRow>,
    pub(super) digests: Vec<(i64, i64, [u8; 16])>,
    pub(super) counters: Vec<CounterRow>,
    /// Sessions whose episode under way ended (or changed): their rows go first.
    pub(super) open_ended: Vec<i64>,
    /// The episodes under way after the group, by session.
    pub(super) open_written: Vec<OpenRow>,
    /// When the group's newest accepted batch arrived: the moved sessions' `last_seen_ms`.
    pub(super) seen_ms: i64,
}

impl Bookkeeping {
    /// The group's bookkeeping; `None` when no batch was accepted. `removed[i]` is what the
    /// backend found in the rows of `decided.set_aside[i]`; `last_ids` each batch's last id.
    pub(super) fn of(
        entries: &[EncodedBatch],
        decided: &Decided,
        removed: &[IterationStats],
        last_ids: &[i64],
    ) -> Option<Bookkeeping> {
        let mut digests = Vec::new();
        let mut counters: Vec<CounterRow> = Vec::new();
        let mut row = |run_key: i64, iteration: u32| -> usize {
            match counters
                .iter()
                .position(|c| c.run_key == run_key && c.iteration == iteration)
            {
                Some(index) => index,
                None => {
                    counters.push(CounterRow {
                        run_key,
                        iteration,
                        ..Default::default()
                    });
                    counters.len() - 1
                }
            }
        };
        let mut rows = Vec::new();
        let mut seen_ms = 0;
        for (entry, decision) in entries.iter().zip(&decided.decisions) {
            let Decision::Accept { by_iteration, .. } = decision else {
                continue;
            };
            let batch = &entry.batch;
            seen_ms = seen_ms.max(batch.now_ms);
            digests.push((batch.session_key, batch.sequence as i64, batch.digest.0));
            for stats in by_iteration {
                rows.push((row(batch.run_key, stats.iteration), *stats, false));
            }
        }
        if digests.is_empty() {
            return None;
        }
        for (aside, removed) in decided.set_aside.iter().zip(removed) {
            rows.push((row(aside.run_key, aside.iteration), *removed, true));
        }
        for (index, stats, set_aside) in rows {
            counters[index].add(&stats, set_aside);
        }
        let moved = decided
            .cursors
            .iter()
            .filter(|(_, c)| c.moved)
            .map(|(&key, c)| {
                let (episode, t) = c.last.unzip();
                (key, c.last_sequence, episode, t, c.added_steps)
            })
            .collect();
        let first_id = |(b, k): (usize, usize)| {
            let steps = entries[b].batch.steps.len();
            last_ids[b] - (steps - 1 - k) as i64
        };
        let mut open_ended = decided.ended_elsewhere.clone();
        let mut open_written = Vec::new();
        for (&key, cursor) in &decided.cursors {
            let grew = cursor.open.as_ref().is_some_and(|o| !o.rows.is_empty());
            if !cursor.open_changed && !grew {
                continue;
            }
            match &cursor.open {
                Some(open) => open_written.push(OpenRow {
                    session_key: key,
                    run_key: open.run_key,
                    iteration: open.iteration,
                    episode: open.episode,
                    first_step_id: open
                        .first_step_id
                        .unwrap_or_else(|| first_id(open.first_row)),
                    counted: open.counted,
                }),
                None => open_ended.push(key),
            }
        }
        Some(Bookkeeping {
            moved,
            digests,
            counters,
            open_ended,
            open_written,
            seen_ms,
        })
    }
}

/// A session's cursor as the UPDATE reads it: key, sequence, episode, t, steps added.
pub(super) type CursorRow = (i64, i64, Option<u64>, Option<u32>, u64);

/// What the group adds to the counters of (run, iteration); the labeled and aggregated steps
/// may go down (an episode set aside).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct CounterRow {
    pub(super) run_key: i64,
    pub(super) iteration: u32,
    pub(super) steps: i64,
    pub(super) labeled_steps: i64,
    pub(super) episodes: i64,
    pub(super) aggregated: i64,
    pub(super) takeovers: i64,
    pub(super) surplus: i64,
    pub(super) episodes_started: i64,
    pub(super) episodes_ended: i64,
    pub(super) closed: bool,
}

impl CounterRow {
    /// Adds a batch's counts, or takes off what a set-aside episode's rows held (and counts
    /// them as surplus).
    fn add(&mut self, stats: &IterationStats, set_aside: bool) {
        if set_aside {
            self.labeled_steps -= stats.labeled_steps as i64;
            self.aggregated -= stats.aggregated as i64;
            self.surplus += stats.surplus as i64;
            return;
        }
        self.steps += stats.steps as i64;
        self.labeled_steps += stats.labeled_steps as i64;
        self.episodes += stats.episodes as i64;
        self.aggregated += stats.aggregated as i64;
        self.takeovers += stats.takeovers as i64;
        self.surplus += stats.surplus as i64;
        self.episodes_started += stats.episodes_started as i64;
        self.episodes_ended += stats.episodes_ended as i64;
        self.closed |= stats.closed;
    }
}

/// An episode under way, as `open_episodes` keeps it.
#[derive(Debug, Clone, Copy)]
pub(super) struct OpenRow {
    pub(super) session_key: i64,
    pub(super) run_key: i64,
    pub(super) iteration: u32,
    pub(super) episode: u64,
    pub(super) first_step_id: i64,
    pub(super) counted: u64,
}
