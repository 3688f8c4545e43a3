//! The labeling queue's SQL: leases, label submissions, releases and skips, listings, and the
//! trainer's consistent read of everything labeled since its last fit.
//!
//! A request's *effective* state counts an expired lease as no lease: a request leased until
//! a time already past is offered again as if it were pending. Nothing needs to sweep.
//!
//! A lease and a submission are each one transaction on the single writer, the trainer's read
//! one transaction on a reader; the free functions below are their steps and take that
//! transaction's connection.

use sqlx::QueryBuilder;

use super::backend::{for_update, Columns, Dialect, RunLock, RunLocks};
use super::{Store, StoreError};
use crate::domain::error::clip;
use crate::domain::{Action, ActionSpace, QueueEntry, QueueOrder, QueueStats};
use crate::learn::linear::Sample;

/// The SQL for "this request may be leased now", with `now` the placeholder of the time.
fn available(now: &str) -> String {
    format!("(state = 'pending' OR (state = 'leased' AND lease_expires_at_ms <= {now}))")
}

/// A request handed to a labeler, with what the labeler needs to see.
#[derive(Debug, Clone)]
pub struct LeasedRequest {
    pub step_id: i64,
    pub iteration: u32,
    pub episode: i64,
    pub t: u32,
    pub created_at_ms: i64,
    pub uncertainty: Option<f64>,
    pub observation: Vec<u8>,
    pub learner_action: Option<Vec<u8>>,
    pub simulator_state: Option<Vec<u8>>,
}

/// What a lease asks for.
#[derive(Debug, Clone, Copy)]
pub struct NewLease<'a> {
    pub lease_id: &'a str,
    pub labeler: &'a str,
    /// How many requests at most.
    pub max: u32,
    pub now_ms: i64,
    pub expires_at_ms: i64,
    pub order: QueueOrder,
    /// At most this many requests of one iteration are labeled or under a live lease.
    pub budget_per_iteration: Option<u32>,
}

/// One label of a submission.
#[derive(Debug, Clone)]
pub struct LabelItem {
    pub step_id: i64,
    pub label: Vec<u8>,
    /// Replace a label the step already has (the old one stays in the history).
    pub allow_override: bool,
}

/// Why a submission was refused as a whole.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    #[error("labels[{index}].request_id: no labeling request {step_id} in this run")]
    NotFound { index: usize, step_id: i64 },
    #[error("labels[{index}].request_id: {message}")]
    Conflict { index: usize, message: String },
    /// The submission names a lease the run never handed out.
    #[error("lease_id: this run has no lease {0}")]
    UnknownLease(String),
    /// The submission names a lease handed out to another labeler.
    #[error("lease_id: lease {lease} is held by {holder}, not {labeler}")]
    NotYourLease {
        lease: String,
        holder: String,
        labeler: String,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl super::error::StoreFailure for SubmitError {
    fn store_error(&self) -> Option<&StoreError> {
        match self {
            SubmitError::Store(err) => Some(err),
            _ => None,
        }
    }
}

impl From<sqlx::Error> for SubmitError {
    fn from(err: sqlx::Error) -> Self {
        SubmitError::Store(err.into())
    }
}

/// What a submission did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SubmitOutcome {
    /// Labels stored (first labels and overrides).
    pub accepted: u32,
    /// Resubmissions of the label the step already had: nothing changed.
    pub unchanged: u32,
    /// Steps that had no label before, by iteration: the quota counters moved by these.
    pub newly_labeled: Vec<(u32, u64)>,
}

/// A label given after the trainer had passed over its step.
#[derive(Debug, Clone)]
pub struct LateLabel {
    pub label_id: i64,
    pub step_id: i64,
    pub observation: Vec<u8>,
    pub label: Vec<u8>,
    /// The label the step held before, already in the trainer's statistics.
    pub previous_label: Option<Vec<u8>>,
}

impl LateLabel {
    /// The label the step held before, decoded; an error when it is malformed.
    pub fn previous(&self, space: &ActionSpace) -> anyhow::Result<Option<Action>> {
        self.previous_label
            .as_ref()
            .map(|bytes| {
                super::codec::decode_action(bytes, space).ok_or_else(|| {
                    anyhow::anyhow!("label {} replaces a malformed label", self.label_id)
                })
            })
            .transpose()
    }

    /// The step with its new label as a learner's sample.
    pub fn decode(&self, input_dim: usize, space: &ActionSpace) -> anyhow::Result<Sample> {
        super::codec::decode_sample(
            self.step_id,
            &self.observation,
            &self.label,
            input_dim,
            space,
        )
    }
}

impl Store {
    /// Leases up to `max` available requests of a run to `labeler` until `expires_at_ms`.
    /// One transaction on the single writer: two labelers never get the same request.
    pub async fn lease(
        &self,
        run_key: i64,
        lease: &NewLease<'_>,
    ) -> Result<Vec<LeasedRequest>, StoreError> {
        let order_by = match lease.order {
            QueueOrder::OldestFirst => "step_id",
            QueueOrder::MostUncertainFirst => "uncertainty IS NULL, uncertainty DESC, step_id",
        };
        transaction!(self, |tx| {
            tx.mark_leased(run_key, lease, order_by).await?;
            let rows = tx.leased_rows(lease.lease_id, order_by).await?;
            if !rows.is_empty() {
                tx.record_lease(run_key, lease).await?;
            }
            tx.commit().await?;
            Ok(rows)
        })
    }

    /// Stores a submission of labels, all or nothing.
    ///
    /// Per label: a request that is pending, skipped, leased under `lease_id`, or whose lease
    /// has expired, takes the label; the same label again is harmless (`unchanged`); a request
    /// leased to someone else is a conflict; a request already labeled differently is a
    /// conflict unless `allow_override`, which stores the new label and keeps the old in the
    /// history. Every stored label records who gave it, when, under which lease, and what the
    /// learner had proposed.
    pub async fn submit_labels(
        &self,
        run_key: i64,
        lease_id: Option<&str>,
        labeler: &str,
        items: &[LabelItem],
        now_ms: i64,
    ) -> Result<SubmitOutcome, SubmitError> {
        transaction!(self, result, |tx| {
            tx.lock_run(RunLock::Labels, run_key).await?;
            if let Some(lease) = lease_id {
                tx.check_lease(run_key, lease, labeler).await?;
            }
            let mut outcome = SubmitOutcome::default();
            for (index, item) in items.iter().enumerate() {
                let request = tx.request_to_label(run_key, index, item.step_id).await?;
                if !request.takes(index, item, lease_id, now_ms)? {
                    outcome.unchanged += 1;
                    continue;
                }
                tx.store_label(run_key, lease_id, labeler, item, &request, now_ms)
                    .await?;
                outcome.accepted += 1;
                if request.previous.is_none() {
                    match outcome
                        .newly_labeled
                        .iter_mut()
                        .find(|(i, _)| *i == request.iteration)
                    {
                        Some((_, n)) => *n += 1,
                        None => outcome.newly_labeled.push((request.iteration, 1)),
                    }
                }
            }
            tx.add_labeled_steps(run_key, &outcome.newly_labeled)
                .await?;
            tx.commit().await?;
            Ok(outcome)
        })
    }

    /// Returns leased requests to the queue (`skip` = false) or sets them aside as skipped, so
    /// they are not offered again. `step_ids` empty means every request of the lease.
    pub async fn end_lease(
        &self,
        run_key: i64,
        lease_id: &str,
        step_ids: &[i64],
        skip: bool,
    ) -> Result<u64, StoreError> {
        let head = if skip {
            "UPDATE label_requests SET state = 'skipped', lease_expires_at_ms = NULL WHERE run_key = "
        } else {
            "UPDATE label_requests SET state = 'pending', lease_id = NULL, leased_by = NULL, lease_expires_at_ms = NULL WHERE run_key = "
        };
        Ok(writing!(self, |conn| {
            let mut update = QueryBuilder::new(head);
            update.push_bind(run_key);
            update.push(" AND state = 'leased' AND lease_id = ");
            update.push_bind(lease_id);
            if !step_ids.is_empty() {
                update.push(" AND step_id IN (");
                let mut ids = update.separated(", ");
                for id in step_ids {
                    ids.push_bind(*id);
                }
                update.push(")");
            }
            update.build().execute(&mut *conn).await?.rows_affected()
        }))
    }

    /// Extends a lease to `expires_at_ms`: the requests it still holds (leased to it and not
    /// yet expired) stay its own; the number renewed.
    pub async fn renew_lease(
        &self,
        run_key: i64,
        lease_id: &str,
        now_ms: i64,
        expires_at_ms: i64,
    ) -> Result<u64, StoreError> {
        Ok(writing!(self, |conn| {
            sqlx::query(
                "UPDATE label_requests SET lease_expires_at_ms = $1
                 WHERE run_key = $2 AND state = 'leased' AND lease_id = $3 AND lease_expires_at_ms > $4",
            )
            .bind(expires_at_ms)
            .bind(run_key)
            .bind(lease_id)
            .bind(now_ms)
            .execute(&mut *conn)
            .await?
            .rows_affected()
        }))
    }

    /// A page of a run's requests in id order after `after`, optionally in one effective
    /// state.
    pub async fn list_requests(
        &self,
        run_key: i64,
        state: Option<&str>,
        after: i64,
        limit: u32,
        now_ms: i64,
    ) -> Result<Vec<QueueEntry>, StoreError> {
        let effective = "CASE WHEN state = 'leased' AND lease_expires_at_ms <= $1 THEN 'pending' ELSE state END";
        let sql = format!(
            "SELECT step_id, iteration, created_at_ms, uncertainty, {effective} AS effective, leased_by, lease_expires_at_ms
             FROM label_requests WHERE run_key = $2 AND step_id > $3 AND ($4 IS NULL OR {effective} = $4)
             ORDER BY step_id LIMIT $5"
        );
        read!(self, |db| {
            let rows = sqlx::query(&sql)
                .bind(now_ms)
                .bind(run_key)
                .bind(after)
                .bind(state)
                .bind(i64::from(limit))
                .fetch_all(db)
                .await?;
            rows.iter()
                .map(|row| {
                    let state: String = row.column("effective")?;
                    let leased = state == "leased";
                    Ok(QueueEntry {
                        request_id: row.column("step_id")?,
                        iteration: row.small("iteration")?,
                        created_at_ms: row.column("created_at_ms")?,
                        uncertainty: row.column("uncertainty")?,
                        leased_by: if leased {
                            row.column("leased_by")?
                        } else {
                            None
                        },
                        lease_expires_at_ms: if leased {
                            row.column("lease_expires_at_ms")?
                        } else {
                            None
                        },
                        state,
                    })
                })
                .collect()
        })
    }

    pub async fn queue_stats(&self, run_key: i64, now_ms: i64) -> Result<QueueStats, StoreError> {
        let (pending, leased, labeled, skipped, oldest): (i64, i64, i64, i64, Option<i64>) = read!(
            self,
            |db| {
                sqlx::query_as(
            "SELECT
               COUNT(*) FILTER (WHERE state = 'pending' OR (state = 'leased' AND lease_expires_at_ms <= $1)) AS pending,
               COUNT(*) FILTER (WHERE state = 'leased' AND lease_expires_at_ms > $1) AS leased,
               COUNT(*) FILTER (WHERE state = 'labeled') AS labeled,
               COUNT(*) FILTER (WHERE state = 'skipped') AS skipped,
               MIN(created_at_ms) FILTER (WHERE state IN ('pending', 'leased')) AS oldest
             FROM label_requests WHERE run_key = $2",
        )
        .bind(now_ms)
        .bind(run_key)
        .fetch_one(db)
        .await?
            }
        );
        let by_labeler: Vec<(String, i64)> = read!(self, |db| {
            sqlx::query_as(
            "SELECT labeler, COUNT(*) AS n FROM labels WHERE run_key = $1 GROUP BY labeler ORDER BY labeler",
        )
        .bind(run_key)
        .fetch_all(db)
        .await?
        });
        let last_hour = self.labels_since(run_key, now_ms - 3_600_000).await?;
        Ok(QueueStats {
            labels_last_hour_by_labeler: last_hour,
            pending: pending as u64,
            leased: leased as u64,
            labeled: labeled as u64,
            skipped: skipped as u64,
            oldest_waiting_age_ms: oldest.map(|t| (now_ms - t).max(0)),
            labels_by_labeler: by_labeler
                .into_iter()
                .map(|(labeler, n)| (labeler, n as u64))
                .collect(),
        })
    }
}

/// The queue's statements inside a lease's or a submission's transaction, for either
/// backend's connection.
trait QueueSql {
    /// Marks the lease's requests: up to `max` available ones in queue order, within the
    /// iteration budget when there is one.
    async fn mark_leased(
        &mut self,
        run_key: i64,
        lease: &NewLease<'_>,
        order_by: &str,
    ) -> Result<(), StoreError>;
    /// Remembers a lease that was handed out, for the submissions that will name it.
    async fn record_lease(&mut self, run_key: i64, lease: &NewLease<'_>) -> Result<(), StoreError>;
    /// The requests of a lease with their steps, in queue order.
    async fn leased_rows(
        &mut self,
        lease_id: &str,
        order_by: &str,
    ) -> Result<Vec<LeasedRequest>, StoreError>;
    /// The available requests to lease, in queue order, skipping iterations whose budget is
    /// spent (their labels plus the requests under a live lease).
    async fn within_budget(
        &mut self,
        run_key: i64,
        now_ms: i64,
        max: u32,
        budget: u32,
        order_by: &str,
    ) -> Result<Vec<i64>, StoreError>;
    /// A submission's lease was handed out by this run to this labeler (its requests may
    /// since have been labeled under it, or have expired into another lease); any other
    /// lease id is refused.
    async fn check_lease(
        &mut self,
        run_key: i64,
        lease: &str,
        labeler: &str,
    ) -> Result<(), SubmitError>;
    /// The request for `step_id` in the run with its step's label (locked until the
    /// submission commits), or `NotFound` for `labels[index]`.
    async fn request_to_label(
        &mut self,
        run_key: i64,
        index: usize,
        step_id: i64,
    ) -> Result<RequestToLabel, SubmitError>;
    /// Writes one label: the step's new label, its row in the label history, and the request
    /// marked labeled.
    async fn store_label(
        &mut self,
        run_key: i64,
        lease_id: Option<&str>,
        labeler: &str,
        item: &LabelItem,
        request: &RequestToLabel,
        now_ms: i64,
    ) -> Result<(), SubmitError>;
    /// Adds the steps a submission labeled for the first time to the iterations' counters.
    async fn add_labeled_steps(
        &mut self,
        run_key: i64,
        newly_labeled: &[(u32, u64)],
    ) -> Result<(), SubmitError>;
}

macro_rules! queue_sql {
    ($conn:ty) => {
        impl QueueSql for $conn {
            async fn mark_leased(
                &mut self,
                run_key: i64,
                lease: &NewLease<'_>,
                order_by: &str,
            ) -> Result<(), StoreError> {
                let NewLease {
                    lease_id,
                    labeler,
                    max,
                    now_ms,
                    expires_at_ms,
                    order: _,
                    budget_per_iteration,
                } = *lease;
                match budget_per_iteration {
                    None => {
                        // Requests another replica's lease is taking are passed over, not
                        // waited for.
                        let skip_locked = if <$conn as Dialect>::POSTGRES {
                            " FOR UPDATE SKIP LOCKED"
                        } else {
                            ""
                        };
                        let sql = format!(
                            "UPDATE label_requests SET state = 'leased', lease_id = $1, leased_by = $2, lease_expires_at_ms = $3
                             WHERE step_id IN (SELECT step_id FROM label_requests WHERE run_key = $4 AND {}
                                               ORDER BY {order_by} LIMIT $6{skip_locked})",
                            available("$5")
                        );
                        sqlx::query(&sql)
                            .bind(lease_id)
                            .bind(labeler)
                            .bind(expires_at_ms)
                            .bind(run_key)
                            .bind(now_ms)
                            .bind(i64::from(max))
                            .execute(&mut *self)
                            .await?;
                    }
                    Some(budget) => {
                        // What the budget has left is counted over every live lease: one
                        // budgeted lease of the run at a time, on any replica.
                        let lock = format!("SELECT key FROM runs WHERE key = $1{}", for_update(self));
                        sqlx::query(&lock).bind(run_key).execute(&mut *self).await?;
                        let chosen = self
                            .within_budget(run_key, now_ms, max, budget, order_by)
                            .await?;
                        if !chosen.is_empty() {
                            let mut update = QueryBuilder::new(
                                "UPDATE label_requests SET state = 'leased', lease_id = ",
                            );
                            update.push_bind(lease_id);
                            update.push(", leased_by = ");
                            update.push_bind(labeler);
                            update.push(", lease_expires_at_ms = ");
                            update.push_bind(expires_at_ms);
                            update.push(" WHERE step_id IN (");
                            let mut ids = update.separated(", ");
                            for id in &chosen {
                                ids.push_bind(*id);
                            }
                            update.push(")");
                            update.build().execute(&mut *self).await?;
                        }
                    }
                }
                Ok(())
            }

            async fn record_lease(
                &mut self,
                run_key: i64,
                lease: &NewLease<'_>,
            ) -> Result<(), StoreError> {
                sqlx::query(
                    "INSERT INTO leases (lease_id, run_key, labeler, created_at_ms, expires_at_ms) VALUES ($1, $2, $3, $4, $5)",
                )
                .bind(lease.lease_id)
                .bind(run_key)
                .bind(lease.labeler)
                .bind(lease.now_ms)
                .bind(lease.expires_at_ms)
                .execute(&mut *self)
                .await?;
                Ok(())
            }

            async fn leased_rows(
                &mut self,
                lease_id: &str,
                order_by: &str,
            ) -> Result<Vec<LeasedRequest>, StoreError> {
                let sql = format!(
                    "SELECT r.step_id, r.iteration, r.created_at_ms, r.uncertainty, s.episode, s.t, s.observation, s.learner_action,
                            s.simulator_state
                     FROM label_requests r JOIN steps s ON s.id = r.step_id
                     WHERE r.lease_id = $1 ORDER BY {}",
                    order_by
                        .replace("step_id", "r.step_id")
                        .replace("uncertainty", "r.uncertainty")
                );
                let rows = sqlx::query(&sql)
                    .bind(lease_id)
                    .fetch_all(&mut *self)
                    .await?;
                rows.iter().map(leased_request).collect()
            }

            async fn within_budget(
                &mut self,
                run_key: i64,
                now_ms: i64,
                max: u32,
                budget: u32,
                order_by: &str,
            ) -> Result<Vec<i64>, StoreError> {
                let spent_rows: Vec<(i64, i64)> = sqlx::query_as(
                    "SELECT iteration, COUNT(*) AS n FROM label_requests
                     WHERE run_key = $1 AND (state = 'labeled' OR (state = 'leased' AND lease_expires_at_ms > $2))
                     GROUP BY iteration",
                )
                .bind(run_key)
                .bind(now_ms)
                .fetch_all(&mut *self)
                .await?;
                let mut spent: std::collections::HashMap<i64, u64> =
                    spent_rows.into_iter().map(|(i, n)| (i, n as u64)).collect();
                let mut chosen = Vec::new();
                let page: i64 = 1000;
                let mut offset: i64 = 0;
                let sql = format!(
                    "SELECT step_id, iteration FROM label_requests WHERE run_key = $1 AND {}
                     ORDER BY {order_by} LIMIT $3 OFFSET $4",
                    available("$2")
                );
                while chosen.len() < max as usize {
                    let rows: Vec<(i64, i64)> = sqlx::query_as(&sql)
                        .bind(run_key)
                        .bind(now_ms)
                        .bind(page)
                        .bind(offset)
                        .fetch_all(&mut *self)
                        .await?;
                    if rows.is_empty() {
                        break;
                    }
                    offset += page;
                    for (step_id, iteration) in rows {
                        let used = spent.entry(iteration).or_insert(0);
                        if *used < u64::from(budget) {
                            *used += 1;
                            chosen.push(step_id);
                            if chosen.len() == max as usize {
                                break;
                            }
                        }
                    }
                }
                Ok(chosen)
            }

            async fn check_lease(
                &mut self,
                run_key: i64,
                lease: &str,
                labeler: &str,
            ) -> Result<(), SubmitError> {
                let holder: Option<String> = sqlx::query_scalar(
                    "SELECT labeler FROM leases WHERE lease_id = $1 AND run_key = $2",
                )
                .bind(lease)
                .bind(run_key)
                .fetch_optional(&mut *self)
                .await?;
                match holder {
                    None => Err(SubmitError::UnknownLease(clip(lease))),
                    Some(holder) if holder != labeler => Err(SubmitError::NotYourLease {
                        lease: clip(lease),
                        holder: clip(&holder),
                        labeler: clip(labeler),
                    }),
                    Some(_) => Ok(()),
                }
            }

            async fn request_to_label(
                &mut self,
                run_key: i64,
                index: usize,
                step_id: i64,
            ) -> Result<RequestToLabel, SubmitError> {
                let sql = format!(
                    "SELECT r.state, r.lease_id, r.leased_by, r.lease_expires_at_ms, r.iteration, s.expert_label, s.learner_action
                     FROM label_requests r JOIN steps s ON s.id = r.step_id
                     WHERE r.step_id = $1 AND r.run_key = $2{}",
                    for_update(self)
                );
                let row = sqlx::query(&sql)
                    .bind(step_id)
                    .bind(run_key)
                    .fetch_optional(&mut *self)
                    .await?
                    .ok_or(SubmitError::NotFound { index, step_id })?;
                Ok(RequestToLabel {
                    state: row.column("state")?,
                    holder: row.column("lease_id")?,
                    holder_name: row.column("leased_by")?,
                    expires: row.column("lease_expires_at_ms")?,
                    iteration: row.small("iteration")?,
                    previous: row.column("expert_label")?,
                    learner_action: row.column("learner_action")?,
                })
            }

            async fn store_label(
                &mut self,
                run_key: i64,
                lease_id: Option<&str>,
                labeler: &str,
                item: &LabelItem,
                request: &RequestToLabel,
                now_ms: i64,
            ) -> Result<(), SubmitError> {
                sqlx::query("UPDATE steps SET expert_label = $1 WHERE id = $2")
                    .bind(&item.label)
                    .bind(item.step_id)
                    .execute(&mut *self)
                    .await?;
                sqlx::query(
                    "INSERT INTO labels (step_id, run_key, labeler, lease_id, given_at_ms, label, previous_label, learner_action)
                     VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
                )
                .bind(item.step_id)
                .bind(run_key)
                .bind(labeler)
                .bind(lease_id)
                .bind(now_ms)
                .bind(&item.label)
                .bind(&request.previous)
                .bind(&request.learner_action)
                .execute(&mut *self)
                .await?;
                sqlx::query(
                    "UPDATE label_requests SET state = 'labeled', lease_id = $1, leased_by = $2, lease_expires_at_ms = NULL WHERE step_id = $3",
                )
                .bind(lease_id)
                .bind(labeler)
                .bind(item.step_id)
                .execute(&mut *self)
                .await?;
                Ok(())
            }

            async fn add_labeled_steps(
                &mut self,
                run_key: i64,
                newly_labeled: &[(u32, u64)],
            ) -> Result<(), SubmitError> {
                for (iteration, n) in newly_labeled {
                    sqlx::query(
                        "UPDATE iteration_stats SET labeled_steps = labeled_steps + $1 WHERE run_key = $2 AND iteration = $3",
                    )
                    .bind(*n as i64)
                    .bind(run_key)
                    .bind(i64::from(*iteration))
                    .execute(&mut *self)
                    .await?;
                }
                Ok(())
            }
        }
    };
}

queue_sql!(sqlx::SqliteConnection);
queue_sql!(sqlx::PgConnection);

fn leased_request(row: &impl Columns) -> Result<LeasedRequest, StoreError> {
    Ok(LeasedRequest {
        step_id: row.column("step_id")?,
        iteration: row.small("iteration")?,
        episode: row.column("episode")?,
        t: row.small("t")?,
        created_at_ms: row.column("created_at_ms")?,
        uncertainty: row.column("uncertainty")?,
        observation: row.column("observation")?,
        learner_action: row.column("learner_action")?,
        simulator_state: row.column("simulator_state")?,
    })
}

/// A request a submission labels, as its transaction finds it.
struct RequestToLabel {
    state: String,
    /// The lease holding it, and who holds that lease, until when.
    holder: Option<String>,
    holder_name: Option<String>,
    expires: Option<i64>,
    iteration: u32,
    /// The step's label before this submission.
    previous: Option<Vec<u8>>,
    learner_action: Option<Vec<u8>>,
}

impl RequestToLabel {
    /// Whether `labels[index]` stores its label: not when the step holds that label already
    /// (unchanged); a conflict when the step holds another label without `allow_override`,
    /// or when someone else's lease on the request is still live.
    fn takes(
        &self,
        index: usize,
        item: &LabelItem,
        lease_id: Option<&str>,
        now_ms: i64,
    ) -> Result<bool, SubmitError> {
        if let Some(previous) = &self.previous {
            if *previous == item.label {
                return Ok(false);
            }
            if !item.allow_override {
                return Err(SubmitError::Conflict {
                    index,
                    message: format!(
                        "request {} is already labeled with another action; set override to replace it",
                        item.step_id
                    ),
                });
            }
        } else if self.state == "leased"
            && self.expires.is_some_and(|t| t > now_ms)
            && self.holder.as_deref() != lease_id
        {
            return Err(SubmitError::Conflict {
                index,
                message: format!(
                    "request {} is leased to {} until {} ms",
                    item.step_id,
                    self.holder_name.as_deref().unwrap_or_default(),
                    self.expires.unwrap_or_default()
                ),
            });
        } else if let Some(lease) = lease_id.filter(|&l| self.holder.as_deref() != Some(l)) {
            // Leases are how labelers share the queue: under one, only its requests.
            return Err(SubmitError::Conflict {
                index,
                message: format!(
                    "request {} is not in lease {lease}; lease it first (or submit as an admin without a lease)",
                    item.step_id
                ),
            });
        }
        Ok(true)
    }
}
