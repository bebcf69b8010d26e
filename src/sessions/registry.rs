//! The map of live sessions, the server-wide limits they are created under, and the counters
//! `/metrics` reports.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, PoisonError, RwLock};

use super::error::SessionError;
use super::session::{BatchResult, Session, StepStatus};
use super::spec::SessionSpec;
use crate::slam::FilterStats;

/// A session's id.
pub type SessionId = uuid::Uuid;

/// Server-wide limits. Defaults are generous enough for real robots and batch uploads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Most live sessions.
    pub max_sessions: usize,
    /// Most steps in one batch.
    pub max_steps_per_batch: usize,
    /// Most sightings in one step.
    pub max_sightings_per_step: usize,
    /// Largest `max_landmarks` a session may ask for (P grows as `8·(3+2N)²` bytes).
    pub max_landmarks_cap: usize,
    /// Poses kept per session's trajectory (oldest dropped first).
    pub trajectory_capacity: usize,
    /// Batch events kept per session for `Last-Event-ID` resume.
    pub event_replay: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 1024,
            max_steps_per_batch: 5000,
            max_sightings_per_step: 2000,
            max_landmarks_cap: 10_000,
            trajectory_capacity: 100_000,
            event_replay: 1024,
        }
    }
}

/// Lifetime counters over every session, for `/metrics`.
#[derive(Debug, Default)]
pub struct Counters {
    /// Sessions created.
    pub sessions_created: AtomicU64,
    /// Sessions deleted.
    pub sessions_deleted: AtomicU64,
    /// Batches accepted.
    pub batches: AtomicU64,
    /// Batches refused by validation.
    pub batches_refused: AtomicU64,
    /// Steps applied.
    pub steps_applied: AtomicU64,
    /// Steps skipped as duplicates.
    pub steps_duplicate: AtomicU64,
    /// Sightings that updated a landmark.
    pub sightings_updated: AtomicU64,
    /// Sightings that created one.
    pub sightings_created: AtomicU64,
    /// Sightings held provisional.
    pub sightings_provisional: AtomicU64,
    /// Sightings rejected.
    pub sightings_rejected: AtomicU64,
    /// Sightings dropped as ambiguous.
    pub sightings_ambiguous: AtomicU64,
}

impl Counters {
    pub(crate) fn record_batch(&self, r: &BatchResult, before: &FilterStats, after: &FilterStats) {
        let add = |c: &AtomicU64, v: u64| {
            c.fetch_add(v, Ordering::Relaxed);
        };
        add(&self.batches, 1);
        let applied = r
            .steps
            .iter()
            .filter(|s| s.status == StepStatus::Applied)
            .count() as u64;
        add(&self.steps_applied, applied);
        add(&self.steps_duplicate, r.steps.len() as u64 - applied);
        add(&self.sightings_updated, after.updates - before.updates);
        add(&self.sightings_created, after.created - before.created);
        add(
            &self.sightings_provisional,
            after.provisional - before.provisional,
        );
        add(&self.sightings_rejected, after.rejected - before.rejected);
        add(
            &self.sightings_ambiguous,
            after.ambiguous - before.ambiguous,
        );
    }
}

/// All live sessions.
#[derive(Debug, Default)]
pub struct Registry {
    /// Writers (create, delete) are rare; every request takes a read lock for a map lookup.
    sessions: RwLock<HashMap<SessionId, Arc<Session>>>,
    /// Limits applied to new sessions and batches.
    limits: Limits,
    /// Shared with every session.
    counters: Arc<Counters>,
}

impl Registry {
    /// An empty registry.
    pub fn new(limits: Limits) -> Self {
        Self {
            sessions: RwLock::default(),
            limits,
            counters: Arc::default(),
        }
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The lifetime counters.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Validates `spec` and creates a session from it.
    pub fn create(&self, spec: SessionSpec) -> Result<Arc<Session>, SessionError> {
        spec.validate(self.limits.max_landmarks_cap)?;
        let mut map = self
            .sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner);
        if map.len() >= self.limits.max_sessions {
            return Err(SessionError::TooManySessions {
                limit: self.limits.max_sessions,
            });
        }
        let id = uuid::Uuid::new_v4();
        let s = Arc::new(Session::new(id, spec, self.limits, self.counters.clone()));
        map.insert(id, s.clone());
        self.counters
            .sessions_created
            .fetch_add(1, Ordering::Relaxed);
        Ok(s)
    }

    /// The session with this id (as text, so a malformed id is simply not found).
    pub fn get(&self, id: &str) -> Result<Arc<Session>, SessionError> {
        let not_found = || SessionError::NotFound(id.to_string());
        let key: SessionId = id.parse().map_err(|_| not_found())?;
        let map = self.sessions.read().unwrap_or_else(PoisonError::into_inner);
        map.get(&key).cloned().ok_or_else(not_found)
    }

    /// Removes a session; its event streams end and batches still queued for it are refused.
    pub fn remove(&self, id: &str) -> Result<(), SessionError> {
        let s = self.get(id)?;
        let removed = self
            .sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .remove(&s.id());
        let s = removed.ok_or_else(|| SessionError::NotFound(id.to_string()))?;
        s.mark_deleted();
        self.counters
            .sessions_deleted
            .fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    /// Every live session, oldest first.
    pub fn list(&self) -> Vec<Arc<Session>> {
        let map = self.sessions.read().unwrap_or_else(PoisonError::into_inner);
        let mut v: Vec<_> = map.values().cloned().collect();
        v.sort_by_key(|s| (s.created_at(), s.id()));
        v
    }

    /// Number of live sessions.
    pub fn len(&self) -> usize {
        self.sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    /// True when no session is live.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
