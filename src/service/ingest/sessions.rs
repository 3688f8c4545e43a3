//! Sessions: a worker's connection to a run, opened once and resumable after a reconnect or a
//! restart. The session's last committed sequence, kept in the store, tells a resuming worker
//! which batches it may drop.

use std::sync::Arc;

use super::Ingest;
use crate::clock::now_ms;
use crate::domain::error::{check_name, clip};
use crate::domain::limits::MAX_WORKER_CHARS;
use crate::domain::{ApiError, FieldError};
use crate::service::run::RunHandle;

pub use super::cache::{Session, SESSION_CACHE_CAPACITY};

impl Ingest {
    /// Opens a session on a run, or resumes `resume` (its last committed sequence tells the
    /// worker which batches it may drop).
    pub async fn open_session(
        &self,
        run_id: &str,
        worker: &str,
        resume: Option<&str>,
    ) -> Result<(Arc<Session>, u64), ApiError> {
        let run = self.runs.find_run(run_id).await?;
        if !worker.is_empty() {
            // Optional: a resuming worker may leave it out.
            check_name("worker", worker, MAX_WORKER_CHARS)?;
        }
        if let Some(id) = resume {
            // One read: the row gives both the session and its last committed sequence.
            let row = self.session_row(id).await?;
            let last_sequence = row.last_sequence;
            let session = match self.cached_session(id) {
                Some(session) => session,
                None => self.session_from_row(row)?,
            };
            if session.run.id != run.id {
                return Err(FieldError::new(
                    "session_id",
                    format!("session {} belongs to another run", clip(id)),
                )
                .into());
            }
            // Seen in memory only: the session's next committed batch writes it down.
            run.saw_worker(self.core.clock.now_ms());
            return Ok((session, last_sequence));
        }
        let id = format!("ses-{}", uuid::Uuid::new_v4().simple());
        let seen = self.core.clock.now_ms();
        let row = self
            .store
            .open_session(run.key, &id, worker, now_ms(), seen)
            .await?;
        run.saw_worker(seen);
        Ok((self.cache_session(row.key, id, run), 0))
    }

    /// Finds a session, also one opened before a restart; a session of a deleted run is
    /// NOT_FOUND, naming the run.
    pub async fn session(&self, id: &str) -> Result<Arc<Session>, ApiError> {
        let session = match self.cached_session(id) {
            Some(session) => session,
            None => {
                let row = self.session_row(id).await?;
                self.session_from_row(row)?
            }
        };
        if session.run.deleted() {
            return Err(ApiError::NotFound(format!(
                "run_id: run {} of session {} was deleted",
                session.run.id,
                clip(id)
            )));
        }
        Ok(session)
    }

    fn cached_session(&self, id: &str) -> Option<Arc<Session>> {
        self.sessions.get(id)
    }

    async fn session_row(&self, id: &str) -> Result<crate::store::SessionRow, ApiError> {
        self.store
            .session(id)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("session_id: no session {}", clip(id))))
    }

    fn session_from_row(&self, row: crate::store::SessionRow) -> Result<Arc<Session>, ApiError> {
        let run = self.runs.run_by_key(row.run_key).ok_or_else(|| {
            ApiError::NotFound(format!("session_id: session {:?} has no run", row.id))
        })?;
        Ok(self.cache_session(row.key, row.id, run))
    }

    fn cache_session(&self, key: i64, id: String, run: Arc<RunHandle>) -> Arc<Session> {
        let session = Arc::new(Session {
            key,
            id: id.clone(),
            run,
        });
        self.sessions.insert(id, session.clone());
        session
    }
}
