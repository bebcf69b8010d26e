//! Which client sequence numbers a session has applied, so that a retry (a duplicate, skipped)
//! is told apart from a step that arrives after a later one (out of order, refused).
//!
//! A session remembers its applied seqs as runs of consecutive numbers, the newest
//! [`SEQ_RUNS`] of them: a client numbering its steps 1, 2, 3, … is one run, remembered exactly
//! for ever; every gap in the numbering starts a new run. A seq is
//! - a **duplicate** when it lies in a remembered run: it was applied, and a retry of it is
//!   skipped;
//! - **fresh** when it is above the last applied one, by at most the server's seq gap
//!   ([`super::Limits::max_seq_gap`]);
//! - otherwise **out of order**: at or below the last applied seq but never applied (or older
//!   than the oldest remembered run, so not known to be applied), and its batch is refused.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Most runs of consecutive applied seqs a session (or one robot of a fleet) remembers; the
/// oldest is forgotten first. 16 bytes each.
pub const SEQ_RUNS: usize = 1024;

/// The default bound on how far one step may move a seq past the last applied one (and the
/// largest first seq): `2³²`, so `u64::MAX` cannot end a session's numbering.
pub const DEFAULT_MAX_SEQ_GAP: u64 = 1 << 32;

/// What a seq is to a session (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqClass {
    /// Above the last applied seq.
    Fresh,
    /// Applied before: a retry.
    Duplicate,
    /// At or below the last applied seq and not (known to be) applied.
    OutOfOrder,
}

/// The remembered applied seqs: disjoint, non-adjacent runs `[first, last]`, oldest first.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SeqRuns {
    /// The runs, ascending.
    pub runs: VecDeque<(u64, u64)>,
}

impl SeqRuns {
    /// What a state stored before seqs were remembered means: every seq up to the last
    /// applied one counts as applied, as the old rule had it.
    pub fn upto(last: Option<u64>) -> Self {
        Self {
            runs: last.map(|l| (0, l)).into_iter().collect(),
        }
    }

    /// The highest applied seq.
    pub fn last(&self) -> Option<u64> {
        self.runs.back().map(|r| r.1)
    }

    /// Whether `seq` lies in a remembered run.
    pub fn contains(&self, seq: u64) -> bool {
        let i = self.runs.partition_point(|r| r.1 < seq);
        self.runs.get(i).is_some_and(|r| r.0 <= seq)
    }

    /// What `seq` is, given `batch`: the seqs earlier steps of the same batch will apply
    /// (ascending, all above [`SeqRuns::last`]).
    pub fn classify(&self, seq: u64, batch: &[u64]) -> SeqClass {
        let last = batch.last().copied().or(self.last());
        match last {
            None => SeqClass::Fresh,
            Some(l) if seq > l => SeqClass::Fresh,
            _ if self.contains(seq) || batch.binary_search(&seq).is_ok() => SeqClass::Duplicate,
            _ => SeqClass::OutOfOrder,
        }
    }

    /// Records `seq`, which must be above [`SeqRuns::last`] (a fresh seq).
    pub fn push(&mut self, seq: u64) {
        match self.runs.back_mut() {
            Some(r) if r.1.checked_add(1) == Some(seq) => r.1 = seq,
            Some(r) if r.1 >= seq => {}
            _ => {
                self.runs.push_back((seq, seq));
                if self.runs.len() > SEQ_RUNS {
                    self.runs.pop_front();
                }
            }
        }
    }

    /// Whether the runs are ascending, disjoint and at most [`SEQ_RUNS`] (an imported state).
    pub fn is_valid(&self) -> bool {
        self.runs.len() <= SEQ_RUNS
            && self.runs.iter().all(|r| r.0 <= r.1)
            && self
                .runs
                .iter()
                .zip(self.runs.iter().skip(1))
                .all(|(a, b)| a.1.checked_add(1).is_some_and(|n| n < b.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consecutive_seqs_are_one_run_and_gaps_are_not_duplicates() {
        let mut m = SeqRuns::default();
        assert_eq!(m.classify(7, &[]), SeqClass::Fresh);
        for s in [1, 2, 3, 10, 11] {
            m.push(s);
        }
        assert_eq!(m.runs, VecDeque::from([(1, 3), (10, 11)]));
        assert_eq!(m.classify(2, &[]), SeqClass::Duplicate);
        assert_eq!(m.classify(11, &[]), SeqClass::Duplicate);
        assert_eq!(m.classify(5, &[]), SeqClass::OutOfOrder);
        assert_eq!(m.classify(0, &[]), SeqClass::OutOfOrder);
        assert_eq!(m.classify(12, &[]), SeqClass::Fresh);
        // Within a batch: 14 is applied by an earlier step, 13 never will be.
        assert_eq!(m.classify(14, &[12, 14]), SeqClass::Duplicate);
        assert_eq!(m.classify(13, &[12, 14]), SeqClass::OutOfOrder);
        assert!(m.is_valid());
    }

    #[test]
    fn the_oldest_runs_are_forgotten_and_then_out_of_order() {
        let mut m = SeqRuns::default();
        for k in 0..(SEQ_RUNS as u64 + 5) {
            m.push(2 * k);
        }
        assert_eq!(m.runs.len(), SEQ_RUNS);
        assert_eq!(m.classify(0, &[]), SeqClass::OutOfOrder);
        assert_eq!(m.classify(20, &[]), SeqClass::Duplicate);
        assert_eq!(SeqRuns::upto(Some(9)).classify(4, &[]), SeqClass::Duplicate);
        m.push(u64::MAX);
        assert!(m.is_valid());
    }
}
