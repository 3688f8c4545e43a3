//! Sessions: a worker's connection to a run, opened once and resumable after a reconnect or a
//! restart. The session's last committed sequence, kept in the store, tells a resuming worker
//! which batches it may drop.

use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex};

use lru::LruCache;

use super::Ingest;
use crate::clock::now_ms;
use crate::domain::error::{check_name, clip};
use crate::domain::limits::MAX_WORKER_CHARS;
use crate::domain::{ApiError, FieldError};
use crate::service::run::RunHandle;

/// Sessions kept in memory at most; past that the least recently used is dropped from the
/// cache (not from the store: its worker's next call reads it back with one query).
pub const SESSION_CACHE_CAPACITY: usize = 4096;

/// A session as the ingest path needs it.
pub struct Session {
    pub key: i64,
    pub id: String,
    pub run: Arc<RunHandle>,
}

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
            return Ok((session, last_sequence));
        }
        let id = format!("ses-{}", uuid::Uuid::new_v4().simple());
        let row = self
            .store
            .open_session(run.key, &id, worker, now_ms())
            .await?;
        Ok((self.cache_session(row.key, id, run), 0))
    }

    /// Finds a session, also one opened before a restart.
    pub async fn session(&self, id: &str) -> Result<Arc<Session>, ApiError> {
        if let Some(session) = self.cached_session(id) {
            return Ok(session);
        }
        let row = self.session_row(id).await?;
        self.session_from_row(row)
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

/// The sessions kept in memory: at most `capacity`, the least recently used dropped first,
/// so the cache does not grow with the number of sessions ever opened. (Generic only so the
/// test below can cache plain numbers.)
pub(super) struct SessionCache<V = Arc<Session>>(Mutex<LruCache<String, V>>);

impl<V: Clone> SessionCache<V> {
    pub(super) fn new(capacity: usize) -> Self {
        let capacity = NonZeroUsize::new(capacity).unwrap_or(NonZeroUsize::MIN);
        SessionCache(Mutex::new(LruCache::new(capacity)))
    }

    /// The cached value, marked as just used.
    fn get(&self, id: &str) -> Option<V> {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(id)
            .cloned()
    }

    /// Caches `value`; when full, the least recently used entry is dropped.
    fn insert(&self, id: String, value: V) {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .put(id, value);
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cache_keeps_at_most_its_capacity_and_drops_the_least_recently_used() {
        let cache = SessionCache::new(3);
        for (id, v) in [("a", 1), ("b", 2), ("c", 3)] {
            cache.insert(id.into(), v);
        }
        // "a" is used again, so "b" is now the least recently used.
        assert_eq!(cache.get("a"), Some(1));
        cache.insert("d".into(), 4);
        assert_eq!(cache.len(), 3);
        assert_eq!(cache.get("b"), None);
        assert_eq!(
            (cache.get("a"), cache.get("c"), cache.get("d")),
            (Some(1), Some(3), Some(4))
        );
        // Replacing a cached id evicts nothing.
        cache.insert("c".into(), 30);
        assert_eq!(cache.len(), 3);
        assert_eq!(cache.get("c"), Some(30));
        for k in 0..1000 {
            cache.insert(format!("s{k}"), k);
        }
        assert_eq!(cache.len(), 3);
    }
}
