//! Step 1 of the group commit, the same on both backends: each batch checked in arrival
//! order against its session's cursor, and each of its steps against its iteration's quota
//! and label budget, as the group's earlier batches leave them, before anything is written.
//! What the checks read of the database each backend supplies ([`Lookup`]). Once the group
//! has committed, what they decided becomes each batch's answer ([`answers`]).
//!
//! **The cut.** A step whose iteration already has what its quota asks is surplus: stored,
//! marked, outside D, with no label request ([`Cut`]). With a step bound alone, the step that
//! brings the iteration's count to N is the last of D, so D grows by exactly N. With an
//! episode bound, episodes join D whole: each session's episode under way is tracked
//! (`open_episodes`), and one its session leaves unfinished, or one under way elsewhere when
//! an episode's end closes the iteration, is set aside: its rows in the group are marked here,
//! its rows committed before by the backend ([`SetAside`]), in the same transaction.

use std::collections::HashMap;

use super::batch::{AppendOutcome, Cut, EncodedBatch};
use crate::domain::step::{check_order, BatchDigest};
use crate::domain::{FieldError, IterationStats};
use crate::store::StoreError;

/// A session's cursor as the group's batches move it.
pub(super) struct Cursor {
    pub(super) last_sequence: i64,
    pub(super) last: Option<(u64, u32)>,
    /// Steps the group's accepted batches add; `moved` once one was accepted.
    pub(super) added_steps: u64,
    pub(super) moved: bool,
    /// Under an episode quota: the session's episode under way, and whether the group
    /// changed it (its `open_episodes` row is then written again, or removed).
    pub(super) open: Option<OpenEpisode>,
    pub(super) open_changed: bool,
}

/// An episode under way in an iteration with an episode quota.
#[derive(Debug, Clone)]
pub(super) struct OpenEpisode {
    pub(super) run_key: i64,
    pub(super) iteration: u32,
    pub(super) episode: u64,
    /// The id of its first committed row; `None` while its rows are all in this group, the
    /// first of them `first_row` (batch, step).
    pub(super) first_step_id: Option<i64>,
    pub(super) first_row: (usize, usize),
    /// Its steps that count toward the step bound, committed or in this group.
    pub(super) counted: u64,
    /// Its rows in this group: (batch, step).
    pub(super) rows: Vec<(usize, usize)>,
}

/// Rows committed before this group that leave D: an episode's, from `from_id` on.
#[derive(Debug, Clone, Copy)]
pub(super) struct SetAside {
    /// The batch whose steps set them aside (its answer reports them).
    pub(super) batch: usize,
    pub(super) run_key: i64,
    pub(super) session_key: i64,
    pub(super) iteration: u32,
    pub(super) episode: u64,
    pub(super) from_id: i64,
}

/// What the checks decided for a batch.
pub(super) enum Decision {
    Accept {
        /// Which steps are surplus (stored outside D, their label kept aside; empty: none).
        surplus: Vec<bool>,
        by_iteration: Vec<IterationStats>,
    },
    Duplicate,
    Refuse(StoreError),
}

/// What the checks decided for a group.
pub(super) struct Decided {
    pub(super) decisions: Vec<Decision>,
    pub(super) cursors: HashMap<i64, Cursor>,
    /// Rows committed before that leave D.
    pub(super) set_aside: Vec<SetAside>,
    /// Sessions outside the group whose episode under way was set aside.
    pub(super) ended_elsewhere: Vec<i64>,
}

/// What the checks read of the database besides the cursors: the rusqlite connection asks
/// as it goes, PostgreSQL's commit reads it all beforehand (`commit/postgres.rs`).
pub(super) trait Lookup {
    /// The counters of (run, iteration), if they have a row.
    fn counters(
        &mut self,
        run_key: i64,
        iteration: u32,
    ) -> Result<Option<IterationStats>, StoreError>;
    /// The episodes under way in (run, iteration), by session.
    fn open_episodes(
        &mut self,
        run_key: i64,
        iteration: u32,
    ) -> Result<Vec<(i64, OpenEpisode)>, StoreError>;
    /// The digest kept of a session's batch, if one was.
    fn stored_digest(
        &mut self,
        session_key: i64,
        sequence: u64,
    ) -> Result<Option<Vec<u8>>, StoreError>;
}

/// Step 1: every batch checked in arrival order against the cursors and counters as the
/// earlier batches of the group leave them. Only database errors end the group.
pub(super) fn decide(
    lookup: &mut impl Lookup,
    cursors: HashMap<i64, Cursor>,
    entries: &[EncodedBatch],
) -> Result<Decided, StoreError> {
    let mut group = Group {
        tally: HashMap::new(),
        decided: Decided {
            decisions: Vec::with_capacity(entries.len()),
            cursors,
            set_aside: Vec::new(),
            ended_elsewhere: Vec::new(),
        },
    };
    let mut digests: HashMap<(i64, u64), BatchDigest> = HashMap::new();
    for (b, EncodedBatch { batch, .. }) in entries.iter().enumerate() {
        let decisions = &mut group.decided.decisions;
        let Some(cursor) = group.decided.cursors.get_mut(&batch.session_key) else {
            decisions.push(Decision::Refuse(StoreError::UnknownSession(
                batch.session_key,
            )));
            continue;
        };
        match is_resend(batch.sequence, cursor.last_sequence) {
            Err(err) => {
                decisions.push(Decision::Refuse(err));
                continue;
            }
            Ok(true) => {
                let checked = match digests.get(&(batch.session_key, batch.sequence)) {
                    Some(stored) if *stored != batch.digest => Err(resend_differs(batch.sequence)),
                    Some(_) => Ok(()),
                    None => same_digest(
                        lookup.stored_digest(batch.session_key, batch.sequence)?,
                        batch.sequence,
                        batch.digest,
                    ),
                };
                decisions.push(match checked {
                    Ok(()) => Decision::Duplicate,
                    Err(err @ StoreError::Order(_)) => Decision::Refuse(err),
                    Err(err) => return Err(err),
                });
                continue;
            }
            Ok(false) => {}
        }
        if let Err(err) = check_order(&batch.steps, cursor.last) {
            decisions.push(Decision::Refuse(err.into()));
            continue;
        }
        cursor.last_sequence = batch.sequence as i64;
        if let Some(step) = batch.steps.last() {
            cursor.last = Some((step.episode, step.t));
        }
        cursor.added_steps += batch.steps.len() as u64;
        cursor.moved = true;
        digests.insert((batch.session_key, batch.sequence), batch.digest);
        decisions.push(Decision::Accept {
            surplus: vec![false; batch.steps.len()],
            by_iteration: Vec::new(),
        });
        group.cut_batch(lookup, entries, b)?;
    }
    for (entry, decision) in entries.iter().zip(&mut group.decided.decisions) {
        if let Decision::Accept {
            surplus,
            by_iteration,
        } = decision
        {
            count_by_iteration(&entry.batch.steps, surplus, by_iteration);
        }
    }
    Ok(group.decided)
}

/// What an iteration holds as the group goes: its counters as stored before the group, plus
/// what the group's accepted steps added (less what they set aside).
#[derive(Debug, Clone, Copy, Default)]
struct Held {
    /// Steps of D that count toward the step bound.
    counted: i64,
    labeled: i64,
    /// Whole episodes (an episode bound), or episodes that ended in D.
    episodes: u64,
    closed: bool,
}

/// The group as the checks go: the iterations' counts, and what was decided so far.
struct Group {
    tally: HashMap<(i64, u32), Held>,
    decided: Decided,
}

impl Group {
    /// The counts of (run, iteration), read from the counters the first time.
    fn held(
        &mut self,
        lookup: &mut impl Lookup,
        run_key: i64,
        iteration: u32,
        cut: Option<Cut>,
    ) -> Result<&mut Held, StoreError> {
        use std::collections::hash_map::Entry;
        match self.tally.entry((run_key, iteration)) {
            Entry::Occupied(held) => Ok(held.into_mut()),
            Entry::Vacant(vacant) => {
                let stored = lookup.counters(run_key, iteration)?.unwrap_or_default();
                let counted = if cut.is_none_or(|c| c.counts_labels) {
                    stored.labeled_steps
                } else {
                    stored.aggregated
                };
                Ok(vacant.insert(Held {
                    counted: counted as i64,
                    labeled: stored.labeled_steps as i64,
                    episodes: stored.episodes,
                    closed: stored.closed,
                }))
            }
        }
    }

    /// Batch `b` (accepted, its decision pushed) cut step by step at its iterations' quotas
    /// and label budget.
    fn cut_batch(
        &mut self,
        lookup: &mut impl Lookup,
        entries: &[EncodedBatch],
        b: usize,
    ) -> Result<(), StoreError> {
        let batch = &entries[b].batch;
        let (cut, budget) = (batch.cut, batch.label_budget);
        let whole = cut.filter(|c| c.episodes > 0);
        // The session's cursor is held out of the map while its batch is cut, so that an
        // iteration's close reaches every other session's.
        let mut cursor = self
            .decided
            .cursors
            .remove(&batch.session_key)
            .expect("an accepted batch has its cursor");
        for (k, step) in batch.steps.iter().enumerate() {
            let iteration = step.policy_version;
            if cut.is_none() && (budget.is_none() || step.expert_label.is_none()) {
                if step.done {
                    counts_of(self.by_iteration(b), iteration).episodes += 1;
                }
                continue;
            }
            let run_key = batch.run_key;
            let closed_before = self.held(lookup, run_key, iteration, cut)?.closed;
            if whole.is_some() {
                let continues = cursor
                    .open
                    .as_ref()
                    .is_some_and(|o| o.episode == step.episode && o.iteration == iteration);
                if !continues {
                    if let Some(left) = cursor.open.take() {
                        // Left unfinished: not a whole episode.
                        cursor.open_changed = true;
                        self.set_aside(lookup, b, batch.session_key, left, cut)?;
                    }
                    if !closed_before {
                        cursor.open = Some(OpenEpisode {
                            run_key,
                            iteration,
                            episode: step.episode,
                            first_step_id: None,
                            first_row: (b, k),
                            counted: 0,
                            rows: Vec::new(),
                        });
                        cursor.open_changed = true;
                        counts_of(self.by_iteration(b), iteration).episodes_started += 1;
                    }
                }
            }
            let held = *self.held(lookup, run_key, iteration, cut)?;
            let closed = match cut {
                Some(c) if c.episodes > 0 => held.closed,
                Some(c) => c.steps > 0 && held.counted >= i64::from(c.steps),
                None => false,
            };
            let over_budget = budget.is_some_and(|budget| {
                step.expert_label.is_some() && held.labeled >= i64::from(budget)
            });
            if closed || over_budget {
                self.surplus_mut(b)[k] = true;
            } else {
                let counted = cut.is_some_and(|c| c.counts(step));
                let held = self.held(lookup, run_key, iteration, cut)?;
                held.counted += i64::from(counted);
                held.labeled += i64::from(step.expert_label.is_some());
                if let Some(open) = cursor.open.as_mut() {
                    open.rows.push((b, k));
                    open.counted += u64::from(counted);
                }
            }
            if !step.done {
                continue;
            }
            match whole {
                None => {
                    if !closed {
                        self.held(lookup, run_key, iteration, cut)?.episodes += 1;
                        counts_of(self.by_iteration(b), iteration).episodes += 1;
                    }
                }
                Some(c) => {
                    // Without an episode under way the step was surplus: nothing ends in D.
                    if cursor.open.take().is_none() {
                        continue;
                    }
                    cursor.open_changed = true;
                    let held = self.held(lookup, run_key, iteration, cut)?;
                    held.episodes += 1;
                    let close = !held.closed && held.episodes >= u64::from(c.episodes);
                    let counts = counts_of(self.by_iteration(b), iteration);
                    counts.episodes += 1;
                    counts.episodes_ended += 1;
                    if close {
                        self.try_close(lookup, b, batch.session_key, run_key, iteration, c)?;
                    }
                }
            }
        }
        self.decided.cursors.insert(batch.session_key, cursor);
        Ok(())
    }

    /// An episode's end has brought (run, iteration) to its episode bound: the iteration
    /// closes if its step bound is met too without the episodes still under way, which are
    /// then set aside.
    fn try_close(
        &mut self,
        lookup: &mut impl Lookup,
        b: usize,
        session_key: i64,
        run_key: i64,
        iteration: u32,
        cut: Cut,
    ) -> Result<(), StoreError> {
        let matches = |o: &OpenEpisode| o.run_key == run_key && o.iteration == iteration;
        let in_group: Vec<i64> = self
            .decided
            .cursors
            .iter()
            .filter(|(_, c)| c.open.as_ref().is_some_and(matches))
            .map(|(&key, _)| key)
            .collect();
        let elsewhere: Vec<(i64, OpenEpisode)> = lookup
            .open_episodes(run_key, iteration)?
            .into_iter()
            .filter(|(key, _)| *key != session_key && !self.decided.cursors.contains_key(key))
            .collect();
        let under_way: u64 = in_group
            .iter()
            .filter_map(|key| self.decided.cursors[key].open.as_ref())
            .chain(elsewhere.iter().map(|(_, o)| o))
            .map(|o| o.counted)
            .sum();
        let held = self.held(lookup, run_key, iteration, Some(cut))?;
        if held.counted - (under_way as i64) < i64::from(cut.steps) {
            return Ok(());
        }
        held.closed = true;
        counts_of(self.by_iteration(b), iteration).closed = true;
        for key in in_group {
            let cursor = self.decided.cursors.get_mut(&key).expect("listed above");
            let open = cursor.open.take().expect("listed above");
            cursor.open_changed = true;
            self.set_aside(lookup, b, key, open, Some(cut))?;
        }
        for (key, open) in elsewhere {
            self.decided.ended_elsewhere.push(key);
            self.set_aside(lookup, b, key, open, Some(cut))?;
        }
        Ok(())
    }

    /// Takes an unfinished episode out of D, on behalf of batch `b`: its rows in the group
    /// become surplus, its rows committed before are set aside by the backend.
    fn set_aside(
        &mut self,
        lookup: &mut impl Lookup,
        b: usize,
        session_key: i64,
        open: OpenEpisode,
        cut: Option<Cut>,
    ) -> Result<(), StoreError> {
        for &(batch, step) in &open.rows {
            self.surplus_mut(batch)[step] = true;
        }
        let held = self.held(lookup, open.run_key, open.iteration, cut)?;
        held.counted -= open.counted as i64;
        if cut.is_none_or(|c| c.counts_labels) {
            held.labeled -= open.counted as i64;
        }
        counts_of(self.by_iteration(b), open.iteration).episodes_ended += 1;
        if let Some(from_id) = open.first_step_id {
            self.decided.set_aside.push(SetAside {
                batch: b,
                run_key: open.run_key,
                session_key,
                iteration: open.iteration,
                episode: open.episode,
                from_id,
            });
        }
        Ok(())
    }

    fn surplus_mut(&mut self, b: usize) -> &mut Vec<bool> {
        match &mut self.decided.decisions[b] {
            Decision::Accept { surplus, .. } => surplus,
            _ => unreachable!("only accepted batches are cut"),
        }
    }

    fn by_iteration(&mut self, b: usize) -> &mut Vec<IterationStats> {
        match &mut self.decided.decisions[b] {
            Decision::Accept { by_iteration, .. } => by_iteration,
            _ => unreachable!("only accepted batches are cut"),
        }
    }
}

/// The counts of `iteration` among a batch's.
fn counts_of(counts: &mut Vec<IterationStats>, iteration: u32) -> &mut IterationStats {
    let index = match counts.iter().position(|c| c.iteration == iteration) {
        Some(index) => index,
        None => {
            counts.push(IterationStats {
                iteration,
                ..Default::default()
            });
            counts.len() - 1
        }
    };
    &mut counts[index]
}

/// Adds the per-iteration counters of a batch's steps, its `surplus` steps outside D, to
/// `counts` (which holds its episodes already).
fn count_by_iteration(
    steps: &[crate::domain::Step],
    surplus: &[bool],
    counts: &mut Vec<IterationStats>,
) {
    for (k, step) in steps.iter().enumerate() {
        let surplus = surplus.get(k).copied().unwrap_or(false);
        let entry = counts_of(counts, step.policy_version);
        entry.steps += 1;
        entry.surplus += u64::from(surplus);
        entry.labeled_steps += u64::from(step.expert_label.is_some() && !surplus);
        entry.aggregated += u64::from(step.aggregate && !surplus);
        entry.takeovers += u64::from(step.takeover);
    }
}

/// Whether `sequence` was committed before (a resend); a gap after the session's
/// `last_sequence` is an order error.
fn is_resend(sequence: u64, last_sequence: i64) -> Result<bool, StoreError> {
    if sequence <= last_sequence as u64 {
        return Ok(true);
    }
    let expected = last_sequence as u64 + 1;
    if sequence != expected {
        return Err(StoreError::Order(FieldError::new(
            "sequence",
            format!(
                "is {sequence}, expected {expected}: a session numbers its batches 1, 2, 3, ... without gaps"
            ),
        )));
    }
    Ok(false)
}

/// A resend with the `stored` digest (if one was kept) of its sequence: the same steps, or an
/// order error.
pub(super) fn same_digest(
    stored: Option<Vec<u8>>,
    sequence: u64,
    digest: BatchDigest,
) -> Result<(), StoreError> {
    match stored {
        Some(stored) if stored[..] != digest.0[..] => Err(resend_differs(sequence)),
        _ => Ok(()),
    }
}

/// The order error of a resend whose steps differ from those committed under `sequence`.
fn resend_differs(sequence: u64) -> StoreError {
    StoreError::Order(FieldError::new(
        "sequence",
        format!(
            "batch {sequence} was committed before with other steps; a resend carries the same steps, new steps take the next sequence"
        ),
    ))
}

/// An answer to a batch.
pub(super) type Answer = Result<AppendOutcome, StoreError>;

/// The answer to each batch of a committed group: an accepted batch's steps as stored (a
/// surplus step without its label and outside D), with its counters, what it set aside of
/// the rows committed before (`removed[i]`: what `set_aside[i]` took off the counters) and
/// its last row id.
pub(super) fn answers(
    entries: &mut [EncodedBatch],
    decided: Decided,
    removed: &[IterationStats],
    last_ids: Vec<i64>,
) -> Vec<Answer> {
    let mut set_aside_by: Vec<Vec<IterationStats>> = vec![Vec::new(); entries.len()];
    for (aside, removed) in decided.set_aside.iter().zip(removed) {
        set_aside_by[aside.batch].push(*removed);
    }
    entries
        .iter_mut()
        .zip(decided.decisions)
        .zip(last_ids)
        .zip(set_aside_by)
        .map(
            |(((entry, decision), last_step_id), set_aside)| match decision {
                Decision::Accept {
                    surplus,
                    mut by_iteration,
                } => {
                    let mut steps = std::mem::take(&mut entry.batch.steps);
                    for (step, _) in steps.iter_mut().zip(&surplus).filter(|(_, &s)| s) {
                        step.expert_label = None;
                        step.aggregate = false;
                    }
                    // The rows it set aside are surplus now, counted with its own.
                    for removed in &set_aside {
                        counts_of(&mut by_iteration, removed.iteration).surplus += removed.surplus;
                    }
                    Ok(AppendOutcome::Committed {
                        steps,
                        by_iteration,
                        set_aside,
                        last_step_id,
                    })
                }
                Decision::Duplicate => Ok(AppendOutcome::Duplicate),
                Decision::Refuse(err) => Err(err),
            },
        )
        .collect()
}
