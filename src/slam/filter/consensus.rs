//! The outlier gate's refusals weighed together ([`GateConsensus`]): when one robot's named
//! sightings of several distinct landmarks are refused within a short window, the robot's
//! estimate is taken to be what is wrong, and the refused sightings are applied.
//!
//! The gate is the right answer to a misread: one barcode read as another names one landmark,
//! and its sighting lies far from where that landmark is. It is the wrong answer to a filter
//! that is confident and wrong about its own pose (an odometry that over-turns beyond its
//! noise model, a heading burst while only new landmarks are in view): then every landmark in
//! view is refused, nothing corrects the pose, and the filter stays confident and wrong for
//! good. What tells the two apart is how many landmarks disagree: a misread is one name, a
//! lost pose is all of them.

use serde::{Deserialize, Serialize};

use super::{EkfSlam, LandmarkId, RejectReason, SightingOutcome, SightingStatus};
use crate::slam::config::GateConsensus;
use crate::slam::measurement::Observation;

/// One robot's recent refusals: its control clock and the named sightings the gate refused
/// since the last scan most of whose sightings passed it, within the window.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GateRecord {
    /// Seconds of control time this robot has moved so far.
    pub clock: f64,
    /// `(clock, landmark)` of each landmark's latest refusal in the window.
    pub refused: Vec<(f64, LandmarkId)>,
    /// Refused sightings applied so far.
    pub overrides: u64,
}

impl GateRecord {
    /// Notes one scan: `refused` the names the gate refused in it, `passed` how many of its
    /// sightings passed. A scan most of whose sightings pass agrees with the map, whatever it
    /// refused (a misread beside its true reading): it clears the record. Returns whether the
    /// scan's refused sightings are to be applied.
    fn scan(&mut self, rule: &GateConsensus, refused: &[LandmarkId], passed: usize) -> bool {
        if passed > 0 && passed >= refused.len() {
            self.refused.clear();
            return false;
        }
        if refused.is_empty() {
            return false;
        }
        let now = self.clock;
        // One entry per landmark, at its latest refusal: a landmark counts once however often
        // it is refused, and the record stays as small as the map whatever a client sends
        // (even with no control time passing).
        for name in refused {
            match self.refused.iter_mut().find(|(_, n)| n == name) {
                Some(entry) => entry.0 = now,
                None => self.refused.push((now, name.clone())),
            }
        }
        self.refused.retain(|(t, _)| now - t <= rule.window_s);
        self.refused.len() >= rule.landmarks as usize
    }
}

impl EkfSlam {
    /// Refused sightings the gate consensus has applied, over every robot; `None` with the
    /// rule off.
    pub fn gate_overrides(&self) -> Option<u64> {
        self.config
            .gate_consensus
            .map(|_| self.gate_records.iter().map(|g| g.overrides).sum())
    }

    /// Advances robot `r`'s control clock by `dt` (only with [`GateConsensus`] on).
    pub(super) fn gate_clock(&mut self, r: usize, dt: f64) {
        if let Some(record) = self.gate_records.get_mut(r) {
            record.clock += dt;
        }
    }

    /// After the gate has been applied to robot `r`'s scan one sighting at a time: the
    /// sightings (indices into `obs`) it refused that are to be applied after all, each
    /// outcome rewritten as an update. Only sightings the client named count; none with the
    /// rule off.
    pub(super) fn overrides_for_scan(
        &mut self,
        r: usize,
        obs: &[Observation],
        outcomes: &mut [Option<SightingOutcome>],
        passed: usize,
    ) -> Vec<usize> {
        let Some(rule) = self.config.gate_consensus else {
            return Vec::new();
        };
        let refused: Vec<usize> = (0..obs.len())
            .filter(|&i| obs[i].landmark.is_some())
            .filter(|&i| {
                outcomes[i]
                    .as_ref()
                    .is_some_and(|o| o.reason == Some(RejectReason::OutlierGate))
            })
            .collect();
        let names: Vec<LandmarkId> = refused
            .iter()
            .filter_map(|&i| outcomes[i].as_ref().and_then(|o| o.landmark.clone()))
            .collect();
        let Some(record) = self.gate_records.get_mut(r) else {
            return Vec::new();
        };
        if !record.scan(&rule, &names, passed) {
            return Vec::new();
        }
        for &i in &refused {
            if let Some(o) = outcomes[i].as_mut() {
                o.status = SightingStatus::Updated;
                o.reason = None;
            }
        }
        record.overrides += refused.len() as u64;
        self.stats.rejected -= refused.len() as u64;
        self.stats.rejected_outlier -= refused.len() as u64;
        refused
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<LandmarkId> {
        v.iter().map(|n| LandmarkId::from(*n)).collect()
    }

    #[test]
    fn one_landmark_refused_over_and_over_never_overrides() {
        let rule = GateConsensus::default();
        let mut g = GateRecord::default();
        for _ in 0..50 {
            g.clock += 0.05;
            assert!(!g.scan(&rule, &names(&["L20"]), 0));
        }
    }

    #[test]
    fn three_landmarks_refused_within_the_window_override() {
        let rule = GateConsensus::default();
        let mut g = GateRecord::default();
        assert!(!g.scan(&rule, &names(&["a"]), 0));
        g.clock += 0.4;
        // One passed, two refused: the scan disagrees with the map.
        assert!(!g.scan(&rule, &names(&["b", "a"]), 1));
        g.clock += 0.4;
        assert!(g.scan(&rule, &names(&["c"]), 0));
        // Overriding lasts while scans keep refusing within the window.
        g.clock += 0.3;
        assert!(g.scan(&rule, &names(&["a"]), 0));
    }

    #[test]
    fn refusals_older_than_the_window_or_before_an_agreeing_scan_do_not_count() {
        let rule = GateConsensus::default();
        let mut g = GateRecord::default();
        g.scan(&rule, &names(&["a", "b"]), 0);
        g.clock += 1.5;
        assert!(!g.scan(&rule, &names(&["c"]), 0), "a and b are 1.5 s old");
        g.clock += 0.1;
        g.scan(&rule, &names(&["d"]), 0);
        // c and d are in the window; a scan that mostly passes clears them, its own misread
        // included.
        g.clock += 0.1;
        assert!(!g.scan(&rule, &names(&["x"]), 1));
        g.clock += 0.1;
        assert!(!g.scan(&rule, &names(&["e"]), 0));
        // A scan without sightings (nothing seen) clears nothing.
        g.clock += 0.1;
        assert!(!g.scan(&rule, &[], 0));
        g.clock += 0.1;
        assert!(g.scan(&rule, &names(&["f", "g"]), 0));
    }

    #[test]
    fn a_misread_beside_its_true_reading_never_counts() {
        let rule = GateConsensus::default();
        let mut g = GateRecord::default();
        for k in 0..40 {
            g.clock += 0.05;
            let name = format!("L{}", k % 7);
            assert!(!g.scan(&rule, &names(&[name.as_str()]), 1));
        }
        assert!(g.refused.is_empty());
    }

    #[test]
    fn a_landmark_refused_again_and_again_is_one_entry() {
        let rule = GateConsensus::default();
        let mut g = GateRecord::default();
        // No control time passes: nothing ages out, and the record still does not grow.
        for _ in 0..1000 {
            assert!(!g.scan(&rule, &names(&["L1", "L1", "L2"]), 0));
        }
        assert_eq!(g.refused.len(), 2);
    }
}
