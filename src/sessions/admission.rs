//! [`Admission`]: whether a batch still waiting for its turn may be applied, or its request's
//! time ran out first.
//!
//! A request's deadline and a batch's application must not both win: a request answered
//! `408` whose batch is applied anyway invites a retry that applies it twice. So the two race
//! on one atomic, once: the batch is *admitted* when it gets its turn in the session's queue
//! ([`Admission::admit`]), after which the deadline no longer applies and the request is
//! answered when the batch is done; or the deadline *expires* first ([`Admission::expire`]),
//! and the batch is never applied.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

const WAITING: u8 = 0;
const ADMITTED: u8 = 1;
const EXPIRED: u8 = 2;

/// One request's admission, shared by its deadline and the session it posts to. A fresh one
/// that nothing expires is always admitted (callers without a deadline).
#[derive(Debug, Clone, Default)]
pub struct Admission(Arc<AtomicU8>);

impl Admission {
    /// Waiting: neither admitted nor expired.
    pub fn new() -> Self {
        Self::default()
    }

    /// The batch got its turn: true unless the deadline expired first (then it must not be
    /// applied). Idempotent.
    pub fn admit(&self) -> bool {
        self.settle(ADMITTED)
    }

    /// The deadline passed: true unless the batch was admitted first (then the request must be
    /// answered when the batch is done). Idempotent.
    pub fn expire(&self) -> bool {
        self.settle(EXPIRED)
    }

    fn settle(&self, to: u8) -> bool {
        match self
            .0
            .compare_exchange(WAITING, to, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => true,
            Err(now) => now == to,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_to_settle_wins_for_good() {
        let a = Admission::new();
        assert!(a.admit());
        assert!(!a.expire());
        assert!(a.admit());
        let b = Admission::new();
        assert!(b.expire());
        assert!(!b.admit());
        assert!(b.expire());
    }
}
