//! Per-session events for Server-Sent Events: a broadcast of applied batches plus a bounded
//! replay ring, so a client that reconnects with `Last-Event-ID` misses nothing that is still
//! in the ring.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, PoisonError};

use tokio::sync::broadcast;

use super::session::LandmarkView;
use crate::slam::{LandmarkId, Pose2};

/// What one applied batch changed.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchEvent {
    /// The session version after the batch; the SSE event id.
    pub version: u64,
    /// Last applied seq after the batch.
    pub seq: Option<u64>,
    /// Stamp of the last applied step, if it had one.
    pub stamp: Option<f64>,
    /// Pose after the batch.
    pub pose: Pose2,
    /// Steps applied (duplicates excluded).
    pub steps_applied: usize,
    /// Landmarks (confirmed or provisional) a sighting of this batch touched, as they are now.
    pub changed: Vec<LandmarkView>,
    /// Landmarks pruned by this batch.
    pub removed: Vec<LandmarkId>,
}

/// An item on a session's broadcast.
#[derive(Debug, Clone)]
pub enum SessionEvent {
    /// A batch was applied.
    Batch(Arc<BatchEvent>),
    /// The session was deleted; streams end after this.
    Deleted,
}

/// Broadcast plus replay ring. The ring lock is held while publishing and while subscribing,
/// so a subscriber sees every event exactly once: either from the ring copy or live.
#[derive(Debug)]
pub struct EventHub {
    /// Live fan-out to connected streams.
    tx: broadcast::Sender<SessionEvent>,
    /// The last `capacity` batch events, oldest first.
    ring: Mutex<VecDeque<Arc<BatchEvent>>>,
    /// Bound of `ring`.
    capacity: usize,
}

impl EventHub {
    /// A hub remembering the last `capacity` events (and buffering as many per slow client).
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        let (tx, _) = broadcast::channel(capacity);
        Self {
            tx,
            ring: Mutex::new(VecDeque::with_capacity(capacity)),
            capacity,
        }
    }

    /// Publishes a batch event to the ring and to live subscribers.
    pub fn publish(&self, ev: Arc<BatchEvent>) {
        let mut ring = self.ring.lock().unwrap_or_else(PoisonError::into_inner);
        if ring.len() == self.capacity {
            ring.pop_front();
        }
        ring.push_back(ev.clone());
        // No receivers is not an error: nobody is listening.
        let _ = self.tx.send(SessionEvent::Batch(ev));
    }

    /// Tells live subscribers the session is gone.
    pub fn close(&self) {
        let _guard = self.ring.lock().unwrap_or_else(PoisonError::into_inner);
        let _ = self.tx.send(SessionEvent::Deleted);
    }

    /// Subscribes: the ring's events with a version above `after` and the live receiver. With
    /// `after = None` (a fresh client) nothing is replayed: it reads the map, then follows.
    /// `gap` is true when events after `after` have already left the ring.
    pub fn subscribe(&self, after: Option<u64>) -> Subscription {
        let ring = self.ring.lock().unwrap_or_else(PoisonError::into_inner);
        let rx = self.tx.subscribe();
        let (replay, gap) = match after {
            None => (Vec::new(), false),
            Some(a) => {
                let replay: Vec<_> = ring.iter().filter(|e| e.version > a).cloned().collect();
                let oldest = ring.front().map(|e| e.version);
                let newest = ring.back().map_or(0, |e| e.version);
                let gap = newest > a && oldest.is_some_and(|o| o > a + 1);
                (replay, gap)
            }
        };
        Subscription { replay, gap, rx }
    }

    /// Ring events with a version above `after`, for catching up after a lag.
    pub fn since(&self, after: u64) -> (Vec<Arc<BatchEvent>>, bool) {
        let ring = self.ring.lock().unwrap_or_else(PoisonError::into_inner);
        let gap = ring.front().is_some_and(|o| o.version > after + 1);
        (
            ring.iter().filter(|e| e.version > after).cloned().collect(),
            gap,
        )
    }
}

/// A new stream's starting point.
#[derive(Debug)]
pub struct Subscription {
    /// Events to send before live ones.
    pub replay: Vec<Arc<BatchEvent>>,
    /// Some requested events are no longer in the ring; the client should re-read the map.
    pub gap: bool,
    /// Live events.
    pub rx: broadcast::Receiver<SessionEvent>,
}
