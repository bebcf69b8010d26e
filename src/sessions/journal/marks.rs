//! Per-session bookkeeping: which log records each session still needs.

/// Where each session stands in the log: what truncation needs.
#[derive(Debug, Default, Clone)]
pub(super) struct Marks {
    /// The session's first record in the journal.
    pub(super) first: Option<u64>,
    /// Its two newest checkpoints, older first: `(upto, its first record after it)`.
    pub(super) checkpoints: Vec<(u64, Option<u64>)>,
    /// The last batch logged.
    pub(super) last_n: u64,
}

impl Marks {
    /// The first record the session still needs; `None`: none of those in the journal.
    pub(super) fn need_from(&self) -> Option<u64> {
        match self.checkpoints.as_slice() {
            [(_, after), _] => *after,
            _ => self.first,
        }
    }

    pub(super) fn appended(&mut self, n: u64, seq: u64) {
        self.first.get_or_insert(seq);
        for (upto, after) in &mut self.checkpoints {
            if n > *upto && after.is_none() {
                *after = Some(seq);
            }
        }
        self.last_n = self.last_n.max(n);
    }

    pub(super) fn checkpointed(&mut self, upto: u64) {
        let after = if upto >= self.last_n {
            None
        } else {
            // Batches after `upto` were logged first (not the way sessions write, but safe):
            // a lower bound of the first of them.
            self.checkpoints
                .iter()
                .rev()
                .find(|(u, _)| *u <= upto)
                .and_then(|c| c.1)
                .or(self.first)
        };
        self.checkpoints.push((upto, after));
        if self.checkpoints.len() > 2 {
            self.checkpoints.remove(0);
        }
    }
}
