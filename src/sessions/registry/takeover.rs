//! A registry over a shared store (several nodes, one PostgreSQL): dropping the sessions
//! another node took over (fenced), and taking over the sessions whose owner's lease lapsed,
//! on a request for one and in the background sweep.

use std::sync::{Arc, PoisonError};
use std::time::SystemTime;

use super::{FailedSession, Registry, Scope, SessionError, SessionId};
use crate::sessions::recovery;
use crate::sessions::storage::SessionStore;
use crate::sessions::store::StoreError;

impl Registry {
    /// The store, when several nodes share it.
    pub(super) fn shared_store(&self) -> Option<&Arc<dyn SessionStore>> {
        self.store.as_ref().filter(|s| s.shared())
    }

    /// Forgets a session another node took over: this node's writes for it are refused
    /// (fenced), so it must not serve it from memory either.
    pub(super) fn drop_fenced(&self, id: &SessionId) {
        let gone = self
            .sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner)
            .remove(id);
        if let Some(s) = gone {
            s.begin_move();
            s.finish_delete();
            tracing::warn!(session = %id,
                "another node took this session over (this node's lease lapsed); dropped from memory here, its new owner serves it");
        }
        if let Some(store) = &self.store {
            store.forget(id);
        }
    }

    /// A request for a session this node does not hold: not found, or where it is (a
    /// retryable 503 naming the node that serves it), or taken over here shortly.
    pub(super) fn elsewhere(
        &self,
        id: &str,
        key: &SessionId,
        scope: &Scope,
    ) -> Result<Arc<crate::sessions::Session>, SessionError> {
        let not_found = || SessionError::NotFound(id.to_string());
        let Some(store) = self.shared_store() else {
            return Err(not_found());
        };
        let at = store.locate(key).map_err(SessionError::Storage)?;
        let Some(at) = at.filter(|at| scope.sees(at.owner.as_deref())) else {
            return Err(not_found());
        };
        let busy = |why: String| Err(SessionError::Storage(StoreError::Unavailable(why)));
        match (&at.node, at.live) {
            (Some(node), true) if Some(node.as_str()) != store.node() => busy(format!(
                "session {id} is served by node {node}{}; send the request there",
                at.advertise
                    .as_deref()
                    .map_or(String::new(), |u| format!(" ({u})"))
            )),
            _ if self.is_draining() => busy(format!(
                "this node is draining; session {id} is being taken over by another node; retry shortly"
            )),
            _ => {
                self.takeovers.notify_one();
                busy(format!(
                    "session {id} is being taken over by this node; retry shortly"
                ))
            }
        }
    }

    /// The sweep (blocking): drops the sessions another node took, and takes over those
    /// whose lease lapsed.
    pub(super) fn sweep(&self) {
        let Some(store) = self.shared_store().cloned() else {
            return;
        };
        let held: Vec<SessionId> = self
            .sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .keys()
            .copied()
            .collect();
        for id in &held {
            if let Err(StoreError::Fenced { .. }) = store.still_owns(id) {
                self.drop_fenced(id);
            }
        }
        let lapsed = match store.lapsed(&held) {
            Ok(l) => l,
            Err(e) => {
                tracing::debug!(error = %e, "no takeover sweep: the store is unreachable");
                return;
            }
        };
        if self.is_draining() {
            return;
        }
        for id in lapsed {
            let here = self
                .sessions
                .read()
                .unwrap_or_else(PoisonError::into_inner)
                .contains_key(&id)
                || self
                    .failed
                    .read()
                    .unwrap_or_else(PoisonError::into_inner)
                    .contains_key(&id);
            if !here {
                self.adopt(&store, id);
            }
        }
    }

    /// Takes session `id` over: its lease (a new epoch), then its newest checkpoint and the
    /// log after it, as at start. Refused, and the lease given back, when this node's memory
    /// budget cannot hold it.
    fn adopt(&self, store: &Arc<dyn SessionStore>, id: SessionId) {
        if store.claim(id).is_err() {
            return;
        }
        let t0 = std::time::Instant::now();
        match recovery::recover_one(store, &id, self.limits, &self.counters) {
            Ok(Some((s, _))) => {
                if let Err(e) = s.charge_new() {
                    tracing::warn!(session = %id, error = %e,
                        "not taken over: this node's memory budget cannot hold it; its lease is given back");
                    store.release(&id);
                    return;
                }
                {
                    // Checked under the lock the drain takes its sessions out under: a
                    // session is either drained or never inserted.
                    let mut map = self
                        .sessions
                        .write()
                        .unwrap_or_else(PoisonError::into_inner);
                    if !self.is_draining() {
                        map.insert(id, s.clone());
                    }
                }
                if self.is_draining() && !self.holds(&id) {
                    s.uncharge();
                    store.release(&id);
                    return;
                }
                tracing::info!(session = %id, ms = t0.elapsed().as_secs_f64() * 1e3,
                    "session taken over (its owner's lease lapsed)");
            }
            Ok(None) => store.release(&id),
            Err(reason) => {
                tracing::error!(session = %id, %reason,
                    "session could not be taken over; its data are kept, it is not served");
                let failed = FailedSession {
                    id,
                    name: None,
                    created_at: SystemTime::now(),
                    reason,
                    owner: None,
                };
                self.failed
                    .write()
                    .unwrap_or_else(PoisonError::into_inner)
                    .insert(id, failed);
            }
        }
    }
}
