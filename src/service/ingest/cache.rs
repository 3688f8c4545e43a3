//! The sessions the ingest path holds in memory: what it needs of one ([`Session`]), and the
//! cache that keeps at most [`SESSION_CACHE_CAPACITY`] of them, the least recently used
//! dropped first.

use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex};

use lru::LruCache;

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
    pub(super) fn get(&self, id: &str) -> Option<V> {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(id)
            .cloned()
    }

    /// Caches `value`; when full, the least recently used entry is dropped.
    pub(super) fn insert(&self, id: String, value: V) {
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
