//! Step 1 of the group commit, the same on both backends: each batch checked in arrival
//! order against its session's cursor and its iteration's label budget, as the group's
//! earlier batches leave them, before anything is written. What the checks read of the
//! database each backend supplies ([`Lookup`]). Once the group has committed, what they
//! decided becomes each batch's answer ([`answers`]).

use std::collections::HashMap;

use super::batch::{AppendOutcome, EncodedBatch};
use crate::domain::step::{check_order, BatchDigest};
use crate::domain::{FieldError, IterationStats, Step};
use crate::store::StoreError;

/// A session's cursor as the group's batches move it.
pub(super) struct Cursor {
    pub(super) last_sequence: i64,
    pub(super) last: Option<(u64, u32)>,
    /// Steps the group's accepted batches add; `moved` once one was accepted.
    pub(super) added_steps: u64,
    pub(super) moved: bool,
}

/// What the checks decided for a batch.
pub(super) enum Decision {
    Accept {
        /// Steps whose label the budget takes off (empty: none).
        capped: Vec<bool>,
        by_iteration: Vec<IterationStats>,
    },
    Duplicate,
    Refuse(StoreError),
}

/// What the checks read of the database besides the cursors: the rusqlite connection asks
/// as it goes, PostgreSQL's commit reads it all beforehand (`commit/postgres.rs`).
pub(super) trait Lookup {
    /// The labeled steps the counters of (run, iteration) hold, if they have a row.
    fn labeled_steps(&mut self, run_key: i64, iteration: u32) -> Result<Option<i64>, StoreError>;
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
    mut cursors: HashMap<i64, Cursor>,
    entries: &[EncodedBatch],
) -> Result<(Vec<Decision>, HashMap<i64, Cursor>), StoreError> {
    let mut digests: HashMap<(i64, u64), BatchDigest> = HashMap::new();
    let mut labels = LabelCount::default();
    let mut decisions = Vec::with_capacity(entries.len());
    for EncodedBatch { batch, .. } in entries {
        let Some(cursor) = cursors.get_mut(&batch.session_key) else {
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
        let capped = match batch.label_budget {
            Some(budget) if batch.steps.iter().any(|s| s.expert_label.is_some()) => {
                labels.cap(lookup, batch.run_key, &batch.steps, budget)?
            }
            _ => Vec::new(),
        };
        let by_iteration = count_by_iteration(&batch.steps, &capped);
        labels.add(batch.run_key, &by_iteration);
        cursor.last_sequence = batch.sequence as i64;
        if let Some(step) = batch.steps.last() {
            cursor.last = Some((step.episode, step.t));
        }
        cursor.added_steps += batch.steps.len() as u64;
        cursor.moved = true;
        digests.insert((batch.session_key, batch.sequence), batch.digest);
        decisions.push(Decision::Accept {
            capped,
            by_iteration,
        });
    }
    Ok((decisions, cursors))
}

/// The labeled steps each (run, iteration) holds: read from the counters once per group,
/// plus what the group's accepted batches add.
#[derive(Default)]
struct LabelCount {
    /// As the counters stored before the group say.
    stored: HashMap<(i64, u32), u64>,
    /// Added by the group's accepted batches.
    added: HashMap<(i64, u32), u64>,
}

impl LabelCount {
    fn held(
        &mut self,
        lookup: &mut impl Lookup,
        run_key: i64,
        iteration: u32,
    ) -> Result<u64, StoreError> {
        let added = self.added.get(&(run_key, iteration)).copied().unwrap_or(0);
        if let Some(&stored) = self.stored.get(&(run_key, iteration)) {
            return Ok(stored + added);
        }
        let stored = lookup.labeled_steps(run_key, iteration)?;
        let stored = stored.unwrap_or(0) as u64;
        self.stored.insert((run_key, iteration), stored);
        Ok(stored + added)
    }

    /// Which labels of `steps` the iteration's `budget` takes off, in order.
    fn cap(
        &mut self,
        lookup: &mut impl Lookup,
        run_key: i64,
        steps: &[Step],
        budget: u32,
    ) -> Result<Vec<bool>, StoreError> {
        // Counted here as the batch goes, then handed back so that `add` counts the batch
        // once, whichever way it is accepted.
        let mut taken: HashMap<u32, u64> = HashMap::new();
        let mut capped = Vec::with_capacity(steps.len());
        for step in steps {
            let over = match step.expert_label {
                Some(_) => {
                    let held = self.held(lookup, run_key, step.policy_version)?;
                    let taken = taken.entry(step.policy_version).or_default();
                    let over = held + *taken >= u64::from(budget);
                    *taken += u64::from(!over);
                    over
                }
                None => false,
            };
            capped.push(over);
        }
        Ok(capped)
    }

    /// Counts an accepted batch's labels toward the budgets of later batches in the group.
    fn add(&mut self, run_key: i64, by_iteration: &[IterationStats]) {
        for stats in by_iteration {
            *self.added.entry((run_key, stats.iteration)).or_default() += stats.labeled_steps;
        }
    }
}

/// Per-iteration counters of a batch, with the `capped` steps' labels taken off.
fn count_by_iteration(steps: &[Step], capped: &[bool]) -> Vec<IterationStats> {
    let mut counts: Vec<IterationStats> = Vec::new();
    for (k, step) in steps.iter().enumerate() {
        let capped = capped.get(k).copied().unwrap_or(false);
        let index = match counts
            .iter()
            .position(|c| c.iteration == step.policy_version)
        {
            Some(index) => index,
            None => {
                counts.push(IterationStats {
                    iteration: step.policy_version,
                    ..Default::default()
                });
                counts.len() - 1
            }
        };
        let entry = &mut counts[index];
        entry.steps += 1;
        entry.labeled_steps += u64::from(step.expert_label.is_some() && !capped);
        entry.episodes += u64::from(step.done);
        entry.aggregated += u64::from(step.aggregate && !capped);
        entry.takeovers += u64::from(step.takeover);
    }
    counts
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

/// The answer to each batch of a committed group: an accepted batch's steps as stored (the
/// labels its budget took off removed), with its counters and last row id.
pub(super) fn answers(
    entries: &mut [EncodedBatch],
    decisions: Vec<Decision>,
    last_ids: Vec<i64>,
) -> Vec<Answer> {
    entries
        .iter_mut()
        .zip(decisions)
        .zip(last_ids)
        .map(|((entry, decision), last_step_id)| match decision {
            Decision::Accept {
                capped,
                by_iteration,
            } => {
                let mut steps = std::mem::take(&mut entry.batch.steps);
                for (step, _) in steps.iter_mut().zip(&capped).filter(|(_, &c)| c) {
                    step.expert_label = None;
                    step.aggregate = false;
                }
                Ok(AppendOutcome::Committed {
                    steps,
                    by_iteration,
                    last_step_id,
                })
            }
            Decision::Duplicate => Ok(AppendOutcome::Duplicate),
            Decision::Refuse(err) => Err(err),
        })
        .collect()
}
