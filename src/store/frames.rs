//! Frames: the pictures workers send with the steps people label, in their own table beside
//! the label requests. They are written after their batch commits (a frame is context for a
//! person, not part of the dataset: a batch stays acked without them if their write fails),
//! and each write keeps only the newest `keep` frames of the run, so the table is bounded by
//! `keep × MAX_FRAME_BYTES` per run whatever the run's length.
//!
//! A request's *context* is the frames of its episode up to it: the same session, the same
//! episode, earlier steps. Pixel runs store no frames; their context is read from `steps`,
//! whose rows hold the image observation itself.

use crate::domain::frame::FrameRef;
use sqlx::QueryBuilder;

use super::backend::{Columns, RunLock, RunLocks};

use super::{Store, StoreError};

/// A frame to store, with where its step is.
#[derive(Debug, Clone)]
pub struct NewFrame {
    pub step_id: i64,
    pub episode: i64,
    pub t: u32,
    pub media_type: &'static str,
    pub data: Vec<u8>,
}

/// Rows per INSERT: 7 parameters each, well under SQLite's 32766.
const ROWS_PER_INSERT: usize = 512;

/// Where a step is: its run, session, episode and time, and its observation's stored bytes.
#[derive(Debug, Clone)]
pub struct StepPlace {
    pub step_id: i64,
    pub session_key: i64,
    pub episode: i64,
    pub t: u32,
    pub observation: Vec<u8>,
}

impl Store {
    /// Stores the frames of a session's committed batch and deletes the run's frames older
    /// than its newest `keep`, in one transaction.
    pub async fn put_frames(
        &self,
        run_key: i64,
        session_key: i64,
        frames: &[NewFrame],
        keep: u32,
    ) -> Result<(), StoreError> {
        if frames.is_empty() {
            return Ok(());
        }
        transaction!(self, |tx| {
            tx.lock_run(RunLock::Frames, run_key).await?;
            for rows in frames.chunks(ROWS_PER_INSERT) {
                let mut insert = QueryBuilder::new(
                "INSERT INTO frames (step_id, run_key, session_key, episode, t, media_type, data) ",
            );
                insert.push_values(rows, |mut row, frame| {
                    row.push_bind(frame.step_id)
                        .push_bind(run_key)
                        .push_bind(session_key)
                        .push_bind(frame.episode)
                        .push_bind(i64::from(frame.t))
                        .push_bind(frame.media_type)
                        .push_bind(&frame.data);
                });
                insert.push(
                " ON CONFLICT (step_id) DO UPDATE SET run_key = excluded.run_key, session_key = excluded.session_key,
                   episode = excluded.episode, t = excluded.t, media_type = excluded.media_type, data = excluded.data",
            );
                insert.build().execute(&mut *tx).await?;
            }
            sqlx::query(
            "DELETE FROM frames WHERE run_key = $1 AND step_id < (
                 SELECT step_id FROM frames WHERE run_key = $1 ORDER BY step_id DESC LIMIT 1 OFFSET $2)",
        )
        .bind(run_key)
        .bind(i64::from(keep.max(1)) - 1)
        .execute(&mut *tx)
        .await?;
            tx.commit().await?;
        });
        Ok(())
    }

    /// The frame stored for a step of the run: its media type and bytes.
    pub async fn frame(
        &self,
        run_key: i64,
        step_id: i64,
    ) -> Result<Option<(String, Vec<u8>)>, StoreError> {
        Ok(read!(self, |db| {
            sqlx::query_as(
                "SELECT media_type, data FROM frames WHERE run_key = $1 AND step_id = $2",
            )
            .bind(run_key)
            .bind(step_id)
            .fetch_optional(db)
            .await?
        }))
    }

    /// Where a step of the run is, or `None` when the run has no such step.
    pub async fn step_place(
        &self,
        run_key: i64,
        step_id: i64,
    ) -> Result<Option<StepPlace>, StoreError> {
        read!(self, |db| {
            let row = sqlx::query(
                "SELECT id, session_key, episode, t, observation FROM steps WHERE id = $1 AND run_key = $2",
            )
            .bind(step_id)
            .bind(run_key)
            .fetch_optional(db)
            .await?;
            row.map(|r| {
                Ok(StepPlace {
                    step_id: r.column("id")?,
                    session_key: r.column("session_key")?,
                    episode: r.column("episode")?,
                    t: r.small("t")?,
                    observation: r.column("observation")?,
                })
            })
            .transpose()
        })
    }

    /// The stored frames of the step's episode up to and including it, the newest
    /// `before + 1`, oldest first.
    pub async fn frame_context(
        &self,
        run_key: i64,
        place: &StepPlace,
        before: u32,
    ) -> Result<Vec<FrameRef>, StoreError> {
        read!(self, |db| {
            let rows = sqlx::query(
                "SELECT step_id, t FROM frames
             WHERE run_key = $1 AND session_key = $2 AND episode = $3 AND step_id <= $4
             ORDER BY step_id DESC LIMIT $5",
            )
            .bind(run_key)
            .bind(place.session_key)
            .bind(place.episode)
            .bind(place.step_id)
            .bind(i64::from(before) + 1)
            .fetch_all(db)
            .await?;
            refs(&rows)
        })
    }

    /// The steps of the step's episode up to and including it, the newest `before + 1`,
    /// oldest first: the context of a pixel run, whose observations are the frames. Steps of
    /// one session are written in runs of a batch, so the earlier ones of an episode lie
    /// within a window of ids below the step.
    pub async fn step_context(
        &self,
        run_key: i64,
        place: &StepPlace,
        before: u32,
    ) -> Result<Vec<FrameRef>, StoreError> {
        let window = 64 * (i64::from(before) + 1);
        read!(self, |db| {
            let rows = sqlx::query(
                "SELECT id AS step_id, t FROM steps
             WHERE id BETWEEN $1 AND $2 AND run_key = $3 AND session_key = $4 AND episode = $5
             ORDER BY id DESC LIMIT $6",
            )
            .bind(place.step_id - window)
            .bind(place.step_id)
            .bind(run_key)
            .bind(place.session_key)
            .bind(place.episode)
            .bind(i64::from(before) + 1)
            .fetch_all(db)
            .await?;
            refs(&rows)
        })
    }

    /// Whether the run holds any frame.
    pub async fn has_frames(&self, run_key: i64) -> Result<bool, StoreError> {
        let any: Option<i32> = read!(self, |db| {
            sqlx::query_scalar("SELECT 1 FROM frames WHERE run_key = $1 LIMIT 1")
                .bind(run_key)
                .fetch_optional(db)
                .await?
        });
        Ok(any.is_some())
    }

    /// How many frames the run holds (for tests and the dashboard).
    pub async fn frame_count(&self, run_key: i64) -> Result<u64, StoreError> {
        let n: i64 = read!(self, |db| {
            sqlx::query_scalar("SELECT COUNT(*) FROM frames WHERE run_key = $1")
                .bind(run_key)
                .fetch_one(db)
                .await?
        });
        Ok(n as u64)
    }
}

fn refs(rows: &[impl Columns]) -> Result<Vec<FrameRef>, StoreError> {
    let mut refs = rows
        .iter()
        .map(|r| {
            Ok(FrameRef {
                step_id: r.column("step_id")?,
                t: r.small("t")?,
            })
        })
        .collect::<Result<Vec<_>, sqlx::Error>>()?;
    refs.reverse();
    Ok(refs)
}
