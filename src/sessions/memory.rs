//! The server-wide memory budget (`--max-memory`): the bytes every session's state holds (its
//! covariance storage, mean and kept trajectory) and every large read in flight (a `/state`
//! copy), counted in one atomic against one limit. A session that would grow past it (a batch
//! that may add landmarks, a creation, an import) or a read that would not fit is refused with
//! `memory_budget_exceeded`, and nothing changes.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Bytes counted against the limit, shared by the registry, its sessions and the readers.
#[derive(Debug)]
pub struct MemoryBudget {
    /// The limit [bytes]; `u64::MAX` for none.
    limit: u64,
    /// Bytes counted now.
    used: AtomicU64,
}

impl Default for MemoryBudget {
    fn default() -> Self {
        Self::new(u64::MAX)
    }
}

impl MemoryBudget {
    /// A budget of `limit` bytes, nothing counted yet.
    pub fn new(limit: u64) -> Self {
        Self {
            limit,
            used: AtomicU64::new(0),
        }
    }

    /// The limit \[bytes\].
    pub fn limit(&self) -> u64 {
        self.limit
    }

    /// Bytes counted now.
    pub fn used(&self) -> u64 {
        self.used.load(Ordering::Relaxed)
    }

    /// Counts `bytes` more if they fit under the limit; false (and nothing counted) if not.
    pub fn try_add(&self, bytes: u64) -> bool {
        self.used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |u| {
                u.checked_add(bytes).filter(|&t| t <= self.limit)
            })
            .is_ok()
    }

    /// Counts `bytes` more whatever the limit (a session recovered at start must come back).
    pub fn add(&self, bytes: u64) {
        self.used.fetch_add(bytes, Ordering::AcqRel);
    }

    /// Stops counting `bytes`.
    pub fn sub(&self, bytes: u64) {
        let _ = self
            .used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |u| {
                Some(u.saturating_sub(bytes))
            });
    }

    /// Counts `bytes` for as long as the returned guard lives (a read in flight), if they fit.
    pub fn hold(self: &Arc<Self>, bytes: u64) -> Option<Held> {
        self.try_add(bytes).then(|| Held {
            budget: self.clone(),
            bytes,
        })
    }
}

/// Bytes counted until dropped (see [`MemoryBudget::hold`]).
#[derive(Debug)]
pub struct Held {
    budget: Arc<MemoryBudget>,
    bytes: u64,
}

impl Drop for Held {
    fn drop(&mut self) {
        self.budget.sub(self.bytes);
    }
}

/// The default `--max-memory`: half of the physical memory, or of the cgroup's limit (v2
/// `memory.max`, v1 `memory.limit_in_bytes`) when that is lower; `None` when neither can be
/// read (no limit then).
pub fn default_limit() -> Option<u64> {
    let physical = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| meminfo_total(&s));
    let cgroup = [
        "/sys/fs/cgroup/memory.max",
        "/sys/fs/cgroup/memory/memory.limit_in_bytes",
    ]
    .iter()
    .filter_map(|p| std::fs::read_to_string(p).ok())
    .filter_map(|s| s.trim().parse::<u64>().ok())
    .min();
    [physical, cgroup]
        .into_iter()
        .flatten()
        .min()
        .map(|m| m / 2)
}

/// `MemTotal` of `/proc/meminfo` [bytes].
fn meminfo_total(meminfo: &str) -> Option<u64> {
    let line = meminfo.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kb.checked_mul(1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reservations_stop_at_the_limit_and_holds_give_back() {
        let b = Arc::new(MemoryBudget::new(100));
        assert!(b.try_add(60));
        assert!(!b.try_add(41));
        assert_eq!(b.used(), 60);
        {
            let h = b.hold(40);
            assert!(h.is_some());
            assert!(b.hold(1).is_none());
        }
        assert_eq!(b.used(), 60);
        b.sub(100);
        assert_eq!(b.used(), 0);
        assert_eq!(
            meminfo_total("MemTotal:       16318720 kB\nMemFree: 1 kB\n"),
            Some(16318720 * 1024)
        );
        assert!(default_limit().is_some_and(|m| m > 0));
    }
}
