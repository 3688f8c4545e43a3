//! Step 2 of the group commit (`commit.rs`): the accepted batches' rows (a surplus step's
//! label kept aside, in `surplus_label`), and the labeling requests of their unlabeled steps
//! of D, in multi-row INSERTs of a few fixed shapes
//! ([`SHAPES`]), so the prepared statements are reused whatever the batch lengths. Each
//! statement is prepared once per run of the same shape and its values bound from the batches
//! where they are.

use std::sync::OnceLock;

use rusqlite::types::ToSql;
use rusqlite::{Connection, Statement};

use super::batch::EncodedBatch;
use super::checks::Decision;
use crate::store::{codec, StoreError};

/// The row counts of the INSERT statements: a run of rows goes in as the largest shapes
/// that fit, greedily. 1,024 rows of 19 parameters stay below SQLite's 32,766.
const SHAPES: [usize; 6] = [1024, 256, 64, 16, 4, 1];

/// The columns of a step's row, and of a labeling request's.
const STEP_COLUMNS: usize = 19;
const REQUEST_COLUMNS: usize = 5;

/// A row to insert: batch `batch`, step `step`.
#[derive(Clone, Copy)]
struct RowRef {
    batch: usize,
    step: usize,
}

/// Step 2: the rows of the accepted batches, in order, in statements of the fixed shapes,
/// and the labeling requests of their unlabeled dataset steps. Returns each batch's last row
/// id (0 for none).
pub(super) fn insert_rows(
    conn: &Connection,
    entries: &[EncodedBatch],
    decisions: &[Decision],
) -> Result<Vec<i64>, StoreError> {
    let mut rows: Vec<RowRef> = Vec::new();
    for (b, (entry, decision)) in entries.iter().zip(decisions).enumerate() {
        if matches!(decision, Decision::Accept { .. }) {
            rows.extend((0..entry.batch.steps.len()).map(|step| RowRef { batch: b, step }));
        }
    }
    let surplus = |row: RowRef| match &decisions[row.batch] {
        Decision::Accept { surplus, .. } => surplus.get(row.step).copied().unwrap_or(false),
        _ => false,
    };
    let mut last_ids = vec![0i64; entries.len()];
    let mut requests: Vec<(i64, RowRef)> = Vec::new();
    let mut done = 0;
    for (shape, times) in runs_of(&shapes_of(rows.len())) {
        let mut insert = conn.prepare_cached(steps_sql(shape))?;
        for _ in 0..times {
            let chunk = &rows[done..done + shape];
            for (k, &row) in chunk.iter().enumerate() {
                bind_step(&mut insert, k, &entries[row.batch], row.step, surplus(row))?;
            }
            insert.raw_execute()?;
            // One writer and an INTEGER PRIMARY KEY: a statement's rows take consecutive ids.
            let first = conn.last_insert_rowid() - shape as i64 + 1;
            for (k, &row) in chunk.iter().enumerate() {
                let id = first + k as i64;
                last_ids[row.batch] = id;
                let step = &entries[row.batch].batch.steps[row.step];
                if step.expert_label.is_none() && step.aggregate && !surplus(row) {
                    requests.push((id, row));
                }
            }
            done += shape;
        }
    }
    let mut done = 0;
    for (shape, times) in runs_of(&shapes_of(requests.len())) {
        let mut insert = conn.prepare_cached(requests_sql(shape))?;
        for _ in 0..times {
            for (k, &(id, row)) in requests[done..done + shape].iter().enumerate() {
                let batch = &entries[row.batch].batch;
                let values: [&dyn ToSql; REQUEST_COLUMNS] = [
                    &id,
                    &batch.run_key,
                    &batch.steps[row.step].policy_version,
                    &batch.now_ms,
                    &batch.uncertainty.get(row.step).copied().flatten(),
                ];
                bind(&mut insert, k * REQUEST_COLUMNS, &values)?;
            }
            insert.raw_execute()?;
            done += shape;
        }
    }
    Ok(last_ids)
}

/// The 19 values of row `k` of an INSERT of steps, in the column order of [`steps_sql`]: the
/// byte columns lent from the steps, not copied. A surplus step's label goes to
/// `surplus_label`, so that D (`expert_label IS NOT NULL`) leaves it out.
fn bind_step(
    insert: &mut Statement<'_>,
    k: usize,
    entry: &EncodedBatch,
    step: usize,
    surplus: bool,
) -> rusqlite::Result<()> {
    let batch = &entry.batch;
    let observation = entry.observation(step);
    let step = &batch.steps[step];
    let executed_action = codec::action_bytes(&step.executed_action);
    let learner_action = step.learner_action.as_ref().map(codec::action_bytes);
    let label = step.expert_label.as_ref().map(codec::action_bytes);
    let (expert_label, surplus_label) = if surplus {
        (None, label)
    } else {
        (label, None)
    };
    let simulator_state =
        (!step.simulator_state.is_empty()).then(|| codec::f32_bytes(&step.simulator_state));
    let values: [&dyn ToSql; STEP_COLUMNS] = [
        &batch.run_key,
        &batch.session_key,
        &step.policy_version,
        &(step.episode as i64),
        &step.t,
        &observation,
        &executed_action,
        &learner_action,
        &expert_label,
        &step.reward,
        &step.done,
        &step.policy_version,
        &step.beta,
        &step.expert_executed,
        &simulator_state,
        &(step.aggregate && !surplus),
        &step.takeover,
        &surplus,
        &surplus_label,
    ];
    bind(insert, k * STEP_COLUMNS, &values)
}

/// Binds `values` to the statement's parameters `offset + 1, offset + 2, ...`.
fn bind(insert: &mut Statement<'_>, offset: usize, values: &[&dyn ToSql]) -> rusqlite::Result<()> {
    for (k, value) in values.iter().enumerate() {
        insert.raw_bind_parameter(offset + k + 1, value)?;
    }
    Ok(())
}

/// The statement shapes that hold `rows` rows: the largest first, greedily.
fn shapes_of(mut rows: usize) -> Vec<usize> {
    let mut shapes = Vec::new();
    for shape in SHAPES {
        while rows >= shape {
            shapes.push(shape);
            rows -= shape;
        }
    }
    shapes
}

/// `shapes` as (shape, how many times in a row): one statement prepared per run.
fn runs_of(shapes: &[usize]) -> Vec<(usize, usize)> {
    shapes
        .chunk_by(|a, b| a == b)
        .map(|same| (same[0], same.len()))
        .collect()
}

/// The multi-row INSERT of `rows` steps (19 parameters a row), built once per shape.
fn steps_sql(rows: usize) -> &'static str {
    static SQL: OnceLock<Vec<String>> = OnceLock::new();
    shaped(
        &SQL,
        rows,
        || {
            "INSERT INTO steps (run_key, session_key, iteration, episode, t, observation, \
         executed_action, learner_action, expert_label, reward, done, policy_version, beta, \
         expert_executed, simulator_state, aggregated, takeover, surplus, surplus_label) VALUES "
                .to_string()
        },
        STEP_COLUMNS,
    )
}

/// The multi-row INSERT of `rows` labeling requests (5 parameters a row).
fn requests_sql(rows: usize) -> &'static str {
    static SQL: OnceLock<Vec<String>> = OnceLock::new();
    shaped(
        &SQL,
        rows,
        || {
            "INSERT INTO label_requests (step_id, run_key, iteration, created_at_ms, uncertainty) VALUES "
            .to_string()
        },
        REQUEST_COLUMNS,
    )
}

fn shaped(
    cache: &'static OnceLock<Vec<String>>,
    rows: usize,
    head: impl Fn() -> String,
    columns: usize,
) -> &'static str {
    let all = cache.get_or_init(|| {
        SHAPES
            .iter()
            .map(|&rows| {
                let tuple = format!("({})", vec!["?"; columns].join(", "));
                head() + &vec![tuple; rows].join(", ")
            })
            .collect()
    });
    let index = SHAPES
        .iter()
        .position(|&s| s == rows)
        .expect("rows is one of SHAPES");
    &all[index]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_row_count_is_covered_by_the_shapes_exactly() {
        for rows in 0..3000 {
            let shapes = shapes_of(rows);
            assert_eq!(shapes.iter().sum::<usize>(), rows);
            assert!(shapes.windows(2).all(|w| w[0] >= w[1]));
        }
        assert_eq!(shapes_of(2048), vec![1024, 1024]);
        assert_eq!(shapes_of(300), vec![256, 16, 16, 4, 4, 4]);
    }

    #[test]
    fn runs_of_counts_each_shape_in_a_row() {
        assert_eq!(
            runs_of(&shapes_of(2048 + 300)),
            vec![(1024, 2), (256, 1), (16, 2), (4, 3)]
        );
        assert!(runs_of(&[]).is_empty());
    }

    #[test]
    fn a_shape_has_as_many_placeholders_as_its_rows_need() {
        for shape in SHAPES {
            assert_eq!(steps_sql(shape).matches('?').count(), 19 * shape);
            assert_eq!(requests_sql(shape).matches('?').count(), 5 * shape);
        }
    }
}
