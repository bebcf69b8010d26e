//! Draining a node of a cluster (`POST /v1/admin/drain`, and SIGTERM with a shared store):
//! it creates and takes over no more sessions, and hands each of its own to the other nodes —
//! out of memory here first (requests for it are then forwarded, or answered 503 until
//! another node holds it), then a checkpoint under its turn, so that what it acknowledged is
//! in the store, then its lease released, so another node's sweep takes it over at once
//! instead of after a TTL.

use std::sync::atomic::Ordering;
use std::sync::{Arc, PoisonError};

use super::{Registry, SessionError, SessionId};
use crate::sessions::store::StoreError;

impl Registry {
    /// Whether [`Registry::drain`] was called.
    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// A creation on a draining node: a retryable 503 (another node creates it).
    pub(super) fn refuse_if_draining(&self) -> Result<(), SessionError> {
        if self.is_draining() {
            return Err(SessionError::Storage(StoreError::Unavailable(
                "this node is draining; create the session through another node".into(),
            )));
        }
        Ok(())
    }

    /// Whether session `id` is in this node's memory (served here, or failed here).
    pub fn holds(&self, id: &SessionId) -> bool {
        self.sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .contains_key(id)
            || self
                .failed
                .read()
                .unwrap_or_else(PoisonError::into_inner)
                .contains_key(id)
    }

    /// Marks the node draining (no creations, no takeovers), before [`Registry::drain`]
    /// hands its sessions over; false with a store of one node (nothing to hand over to).
    pub fn begin_drain(&self) -> bool {
        if self.shared_store().is_none() {
            return false;
        }
        if !self.draining.swap(true, Ordering::SeqCst) {
            tracing::info!("draining: no new sessions here; handing this node's sessions over");
        }
        true
    }

    /// Hands every session of this node to the others (see the module docs); returns how
    /// many. Only with a shared store; the embedded store has no other node (0). Idempotent:
    /// a second call hands over what the first left (none, unless it failed part-way).
    pub async fn drain(self: &Arc<Self>) -> usize {
        let Some(store) = self.shared_store().cloned() else {
            return 0;
        };
        self.begin_drain();
        let mut moved = 0;
        loop {
            let next = {
                let mut map = self
                    .sessions
                    .write()
                    .unwrap_or_else(PoisonError::into_inner);
                let id = map.keys().next().copied();
                id.and_then(|id| map.remove(&id).map(|s| (id, s)))
            };
            let Some((id, s)) = next else { break };
            s.begin_move();
            // Under its turn: every batch admitted before is logged and in the checkpoint.
            if let Err(e) = s.refresh_checkpoint().await {
                tracing::warn!(session = %id, error = %e,
                    "no checkpoint before the handover; its log holds every acknowledged batch");
            }
            let st = store.clone();
            let _ = tokio::task::spawn_blocking(move || st.release(&id)).await;
            s.finish_delete();
            moved += 1;
        }
        tracing::info!(sessions = moved, "drained: this node holds no session");
        moved
    }
}
