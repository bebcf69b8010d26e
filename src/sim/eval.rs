//! Scoring a filter run against the simulator's ground truth.
//!
//! With unknown correspondences the filter names its own landmarks, so each filter landmark is
//! tied to the true landmark of the sighting that created it (that confirmed it, on the
//! provisional list; that started it, with tentative initiation; clutter creates none: such a
//! landmark is *spurious*); the map is the confirmed landmarks. Then:
//!
//! - **association error rate**: of the sightings of a true landmark that updated a map
//!   landmark, the share that updated the wrong one;
//! - **spurious landmarks**: map landmarks created by clutter, plus duplicates (a second map
//!   landmark for a true landmark that already has one);
//! - **missed landmarks**: true landmarks seen at least `min_sightings` times that have no map
//!   landmark;
//! - **map RMSE**: over true landmarks with a map landmark (the first one tied to it), after
//!   the rigid (SE(2)) alignment of the map to the truth that minimises it;
//! - **pose RMSE**: position error along the path, under the same alignment.
//!
//! Why aligned: the map's frame is a gauge — it is wherever the robot believed itself when the
//! first landmarks entered the state — so a heading error of 0.01 rad at that moment rotates
//! the whole map and costs 0.2 m at 20 m without any mapping error. Filters that start their map
//! a few scans apart (delayed initialisation does) differ by that gauge alone; aligning first
//! compares what they mapped. The unaligned figures are kept (`*_raw`) for completeness.

use std::collections::HashMap;

use nalgebra::{Matrix2, Matrix3, Vector2};
use serde::Serialize;

use super::run::Run;
use crate::slam::{EkfSlam, FilterConfig, LandmarkId, SightingOutcome, SightingStatus};

/// Scores of one run.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Score {
    /// Sightings of true landmarks that updated a map landmark.
    pub matched: u64,
    /// Of those, updates of the wrong landmark.
    pub wrong: u64,
    /// Updates that disagree with the true landmark supplying most of their map landmark's
    /// updates (a purity view that forgives a landmark born of one stray sighting).
    pub wrong_majority: u64,
    /// Clutter sightings that updated a map landmark.
    pub clutter_matched: u64,
    /// Map landmarks at the end.
    pub landmarks: usize,
    /// Spurious map landmarks (clutter-born or duplicates) at the end.
    pub spurious: usize,
    /// Of the spurious, those created by clutter.
    pub clutter_born: usize,
    /// Sightings dropped as ambiguous (between the gates).
    pub ambiguous: u64,
    /// Sightings rejected by the outlier gate.
    pub rejected: u64,
    /// True landmarks seen often enough but absent from the map.
    pub missed: usize,
    /// True landmarks seen at least `min_sightings` times.
    pub seen: usize,
    /// Map RMSE \[m\] over true landmarks that have a map landmark.
    pub map_rmse: f64,
    /// Position RMSE along the path \[m\], under the map's alignment.
    pub pose_rmse: f64,
    /// Map RMSE without alignment \[m\].
    pub map_rmse_raw: f64,
    /// Pose RMSE without alignment \[m\].
    pub pose_rmse_raw: f64,
    /// Wall time of the filter per step \[s\].
    pub seconds_per_step: f64,
}

impl Score {
    /// `wrong / matched`.
    pub fn error_rate(&self) -> f64 {
        if self.matched == 0 {
            0.0
        } else {
            self.wrong as f64 / self.matched as f64
        }
    }

    /// `spurious / landmarks`.
    pub fn spurious_rate(&self) -> f64 {
        if self.landmarks == 0 {
            0.0
        } else {
            self.spurious as f64 / self.landmarks as f64
        }
    }
}

/// What became of the sightings of a run, by the truth behind each: which true landmark
/// (or clutter) created each map name, and whom each name's updates came from.
#[derive(Default)]
struct Provenance {
    /// Map name → the true landmark whose sighting created it (`None`: clutter).
    creator: HashMap<LandmarkId, Option<String>>,
    /// Map name → true landmark → updates it gave that name.
    updates_by: HashMap<LandmarkId, HashMap<String, u64>>,
    /// True landmark → its sightings.
    sightings_of: HashMap<String, u64>,
}

impl Provenance {
    /// Books one sighting's outcome against its truth; counts matches and wrong updates in `s`.
    fn record(&mut self, out: &SightingOutcome, truth: Option<&String>, s: &mut Score) {
        if let Some(t) = truth {
            *self.sightings_of.entry(t.clone()).or_default() += 1;
        }
        match out.status {
            SightingStatus::Created => {
                let id = out.landmark.clone().expect("created landmark has an id");
                self.creator.insert(id, truth.cloned());
            }
            // A tentative landmark is born with the sighting that starts it (a name on the
            // provisional list is tied again by the sighting that confirms it).
            SightingStatus::Provisional => {
                if let Some(id) = out.landmark.clone() {
                    self.creator.entry(id).or_insert_with(|| truth.cloned());
                }
            }
            SightingStatus::Updated => {
                let id = out.landmark.as_ref().expect("updated landmark has an id");
                let Some(t) = truth else {
                    s.clutter_matched += 1;
                    return;
                };
                s.matched += 1;
                *self
                    .updates_by
                    .entry(id.clone())
                    .or_default()
                    .entry(t.clone())
                    .or_default() += 1;
                if self.creator.get(id).and_then(|c| c.as_ref()) != Some(t) {
                    s.wrong += 1;
                }
            }
            _ => {}
        }
    }
}

/// Runs a filter with `config` over `run` (anonymous sightings unless the mode is known) and
/// scores it. A landmark counts as seen when its sightings reach `min_sightings`.
pub fn score(run: &Run, config: FilterConfig, min_sightings: u64) -> Score {
    let known = config.association.mode == crate::slam::AssociationMode::Known;
    let mut f = EkfSlam::new(
        config.clone(),
        &[(
            run.config.robot_model(),
            run.initial,
            Matrix3::identity() * 1e-10,
        )],
    );
    let mut book = Provenance::default();
    let mut s = Score::default();
    let mut path = Vec::with_capacity(run.len());
    let start = std::time::Instant::now();
    for (i, st) in run.steps.iter().enumerate() {
        let obs = st.observations(known, false);
        let truths = st
            .sightings
            .iter()
            .filter(|x| !known || x.truth.is_some())
            .map(|x| x.truth.as_ref());
        let rep = f
            .step(0, Some(&st.control), &obs, &[])
            .expect("simulated input is valid");
        for (out, truth) in rep.outcomes.iter().zip(truths) {
            book.record(out, truth, &mut s);
        }
        let p = f.robot_pose(0);
        path.push((
            Vector2::new(p.x, p.y),
            Vector2::new(run.truth[i].x, run.truth[i].y),
        ));
    }
    s.seconds_per_step = start.elapsed().as_secs_f64() / run.len().max(1) as f64;
    score_map(run, &f, &book, &path, min_sightings, &mut s);
    s
}

/// The map and path part of [`score`]: each true landmark's first name, spurious and missed
/// landmarks, and the RMSEs raw and after alignment.
fn score_map(
    run: &Run,
    f: &EkfSlam,
    book: &Provenance,
    path: &[(Vector2<f64>, Vector2<f64>)],
    min_sightings: u64,
    s: &mut Score,
) {
    let majority: u64 = book
        .updates_by
        .values()
        .map(|m| m.values().max().copied().unwrap_or(0))
        .sum();
    s.wrong_majority = s.matched - majority;
    // The map is its confirmed landmarks (a tentative one is not part of it yet).
    let tentative = f.tentative_slots();
    s.landmarks = tentative.iter().filter(|&&t| !t).count();
    s.ambiguous = f.stats().ambiguous;
    s.rejected = f.stats().rejected;
    let mut first_for_truth: HashMap<&str, usize> = HashMap::new();
    for (slot, lm) in f.landmarks().iter().enumerate() {
        if tentative[slot] {
            continue;
        }
        match book.creator.get(&lm.id).and_then(|c| c.as_deref()) {
            None => {
                s.spurious += 1;
                s.clutter_born += 1;
            }
            Some(t) => {
                if first_for_truth.contains_key(t) {
                    s.spurious += 1;
                } else {
                    first_for_truth.insert(t, slot);
                }
            }
        }
    }
    let pairs: Vec<(Vector2<f64>, Vector2<f64>)> = first_for_truth
        .iter()
        .map(|(t, slot)| {
            let truth = run.world.get(t).expect("creator is a true landmark");
            (f.landmark_position(*slot), truth.position())
        })
        .collect();
    let align = align_se2(&pairs);
    let identity = (Matrix2::identity(), Vector2::zeros());
    s.map_rmse = rmse(&pairs, &align);
    s.map_rmse_raw = rmse(&pairs, &identity);
    s.pose_rmse = rmse(path, &align);
    s.pose_rmse_raw = rmse(path, &identity);
    for (t, n) in &book.sightings_of {
        if *n >= min_sightings {
            s.seen += 1;
            if !first_for_truth.contains_key(t.as_str()) {
                s.missed += 1;
            }
        }
    }
}

/// The rotation and translation `(R, t)` minimising `Σ |R e + t − g|²` over `(e, g)` pairs
/// (the 2-D Kabsch/Umeyama solution without scale); identity with fewer than two pairs.
pub fn align_se2(pairs: &[(Vector2<f64>, Vector2<f64>)]) -> (Matrix2<f64>, Vector2<f64>) {
    if pairs.len() < 2 {
        return (Matrix2::identity(), Vector2::zeros());
    }
    let n = pairs.len() as f64;
    let ce = pairs.iter().map(|p| p.0).sum::<Vector2<f64>>() / n;
    let cg = pairs.iter().map(|p| p.1).sum::<Vector2<f64>>() / n;
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (e, g) in pairs {
        let (a, b) = (e - ce, g - cg);
        sxx += a.dot(&b);
        sxy += a.x * b.y - a.y * b.x;
    }
    let th = sxy.atan2(sxx);
    let r = Matrix2::new(th.cos(), -th.sin(), th.sin(), th.cos());
    (r, cg - r * ce)
}

/// RMSE of `R e + t` against `g` over the pairs.
pub(crate) fn rmse(
    pairs: &[(Vector2<f64>, Vector2<f64>)],
    (r, t): &(Matrix2<f64>, Vector2<f64>),
) -> f64 {
    if pairs.is_empty() {
        return 0.0;
    }
    let se: f64 = pairs
        .iter()
        .map(|(e, g)| (r * e + t - g).norm_squared())
        .sum();
    (se / pairs.len() as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_recovers_a_rigid_motion() {
        let th: f64 = 0.3;
        let r = Matrix2::new(th.cos(), -th.sin(), th.sin(), th.cos());
        let t = Vector2::new(1.5, -2.0);
        let pts = [(0.0, 0.0), (3.0, 1.0), (-2.0, 4.0), (5.0, -1.0)];
        let pairs: Vec<_> = pts
            .iter()
            .map(|&(x, y)| {
                let e = Vector2::new(x, y);
                (e, r * e + t)
            })
            .collect();
        let a = align_se2(&pairs);
        assert!((a.0 - r).abs().max() < 1e-12);
        assert!((a.1 - t).abs().max() < 1e-12);
        assert!(rmse(&pairs, &a) < 1e-12);
        assert!(rmse(&pairs, &(Matrix2::identity(), Vector2::zeros())) > 1.0);
    }
}
