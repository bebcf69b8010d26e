//! Why a random world fails: the unknown run replayed with the answer key beside it.
//!
//! Every map name (provisional, tentative or confirmed) is tied to the truth of the sighting
//! that started it; each later sighting given to that name is then right (same truth), wrong
//! (another landmark's sighting), clutter, or a clutter-born name taking a real sighting. A
//! sighting of a landmark that already has a live name and starts another is a **double**. At
//! the end each spurious map landmark is classified: born of clutter, the second name of a
//! landmark matched elsewhere, or a name of a landmark displaced beyond the match radius.

use std::collections::HashMap;

use nalgebra::Vector2;
use serde::Serialize;

use super::{score_map, WorldSpec};
use crate::slam::{AssociationMode, EkfSlam, FilterConfig, LandmarkId, SightingStatus};

/// What the unknown run of one world did with its sightings.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Diagnosis {
    /// The world's seed.
    pub seed: u64,
    /// Sightings of a landmark given to a name another landmark started.
    pub wrong: usize,
    /// Clutter sightings that updated a name.
    pub clutter_updates: usize,
    /// Real sightings given to a name clutter started.
    pub to_clutter_names: usize,
    /// Names started from a landmark that already had a live name.
    pub doubles: usize,
    /// Real sightings dropped as ambiguous (neither update nor new).
    pub ambiguous: usize,
    /// Names removed from the state (merged or forgotten) while another name of their
    /// landmark lived: a double undone.
    pub removed_doubles: usize,
    /// Names of a real landmark removed while it had no other name.
    pub removed_real: usize,
    /// Clutter-born names removed.
    pub removed_clutter: usize,
    /// The first wrong update, if any: its step, the path's position error then \[m\] and
    /// the distance between the two landmarks it confused \[m\].
    pub first_wrong: Option<(usize, f64, f64)>,
    /// The largest position error of the path and its step \[m\].
    pub worst_pose: (f64, usize),
    /// Spurious map landmarks started by clutter.
    pub spurious_clutter: usize,
    /// Spurious map landmarks whose landmark is matched to another name of it.
    pub spurious_double: usize,
    /// Spurious map landmarks whose landmark is matched to a name another landmark started:
    /// two neighbours both named, displaced so that the matching gave one truth the other's
    /// name (with [`super::Matching::Closest`]).
    pub spurious_swapped: usize,
    /// Spurious map landmarks whose landmark is not matched: more than the match radius off.
    pub spurious_displaced: usize,
}

/// Replays world `seed`'s unknown run under `mode` (configured as in
/// [`super::evaluate`]) and classifies what its association did.
pub fn diagnose(
    spec: &WorldSpec,
    seed: u64,
    mode: AssociationMode,
    configure: impl Fn(AssociationMode, FilterConfig) -> FilterConfig,
) -> Diagnosis {
    let scenario = spec.scenario(seed);
    let run = spec.run(seed);
    let config = configure(mode, scenario.filter_config(mode));
    let robot = scenario.robot_model();
    let mut f = EkfSlam::new(config, &[(robot, run.initial, spec.start_covariance())]);
    let mut d = Diagnosis {
        seed,
        ..Diagnosis::default()
    };
    // Map name → the truth of the sighting that started it (`None`: clutter).
    let mut born: HashMap<LandmarkId, Option<String>> = HashMap::new();
    for (k, (st, truth)) in run.steps.iter().zip(&run.truth).enumerate() {
        let obs = st.observations(false, false);
        let report = f
            .step(0, Some(&st.control), &obs, &[])
            .expect("simulated input is valid");
        for name in &report.pruned {
            match born.remove(name) {
                None | Some(None) => d.removed_clutter += 1,
                Some(t) if born.values().any(|b| *b == t) => d.removed_doubles += 1,
                Some(_) => d.removed_real += 1,
            }
        }
        for (s, o) in st.sightings.iter().zip(&report.outcomes) {
            let Some(name) = o.landmark.as_ref() else {
                if o.status == SightingStatus::Ambiguous && s.truth.is_some() {
                    d.ambiguous += 1;
                }
                continue;
            };
            match born.get(name) {
                None => {
                    if s.truth.is_some() && born.values().any(|b| *b == s.truth) {
                        d.doubles += 1;
                    }
                    born.insert(name.clone(), s.truth.clone());
                }
                Some(b) => match (b, &s.truth) {
                    (_, None) => d.clutter_updates += 1,
                    (None, Some(_)) => d.to_clutter_names += 1,
                    (Some(b), Some(t)) if b != t => {
                        d.wrong += 1;
                        let p = f.robot_pose(0);
                        let at = |id: &str| {
                            run.world
                                .landmarks
                                .iter()
                                .find(|l| l.id == id)
                                .map_or(Vector2::zeros(), |l| l.position())
                        };
                        let apart = (at(b) - at(t)).norm();
                        let e = ((p.x - truth.x).powi(2) + (p.y - truth.y).powi(2)).sqrt();
                        d.first_wrong.get_or_insert((k, e, apart));
                    }
                    _ => {}
                },
            }
        }
        let p = f.robot_pose(0);
        let e = ((p.x - truth.x).powi(2) + (p.y - truth.y).powi(2)).sqrt();
        if e > d.worst_pose.0 {
            d.worst_pose = (e, k);
        }
    }
    let landmarks = super::confirmed_map(&f);
    let score = score_map(&run.world, &landmarks, spec.matching, |slot, t| {
        f.landmark_nees(slot, t)
    });
    let matched_slots: Vec<usize> = score.matches.iter().map(|&(_, s)| s).collect();
    for lm in &landmarks {
        if matched_slots.contains(&lm.slot) {
            continue;
        }
        let name = &f.landmarks()[lm.slot].id;
        match born.get(name).cloned().flatten() {
            None => d.spurious_clutter += 1,
            Some(t) => {
                let index = run.world.landmarks.iter().position(|l| l.id == t);
                let taker = index
                    .and_then(|i| score.matches.iter().find(|&&(ti, _)| ti == i))
                    .map(|&(_, slot)| born.get(&f.landmarks()[slot].id).cloned().flatten());
                match taker {
                    None => d.spurious_displaced += 1,
                    Some(b) if b.as_deref() == Some(t.as_str()) => d.spurious_double += 1,
                    Some(_) => d.spurious_swapped += 1,
                }
            }
        }
    }
    d
}

/// World `seed` step by step, every `every` steps: the known and unknown runs' position
/// errors and σ, and what the unknown run's association did with the scan since the last row;
/// with `every` 1, also every sighting of the true landmarks `follow` (by world name), however
/// it went.
pub fn trace(
    spec: &WorldSpec,
    seed: u64,
    mode: AssociationMode,
    configure: impl Fn(AssociationMode, FilterConfig) -> FilterConfig,
    every: usize,
    follow: &[String],
) -> String {
    let scenario = spec.scenario(seed);
    let run = spec.run(seed);
    let start = spec.start_covariance();
    let make = |m: AssociationMode| {
        let config = configure(m, scenario.filter_config(m));
        let robot = scenario.robot_model();
        EkfSlam::new(config, &[(robot, run.initial, start)])
    };
    let (mut known, mut unknown) = (make(AssociationMode::Known), make(mode));
    let mut out = String::from(
        " step  known err/σ [m] θerr/σ [rad]  unknown err/σ [m] θerr/σ [rad]  seen upd new amb clut→ wrong rm map\n",
    );
    let mut counts = TraceCounts::default();
    let mut born: HashMap<LandmarkId, Option<String>> = HashMap::new();
    for (k, (st, truth)) in run.steps.iter().zip(&run.truth).enumerate() {
        known
            .step(0, Some(&st.control), &st.observations(true, false), &[])
            .expect("simulated input is valid");
        let mut before = unknown.clone();
        before
            .step(0, Some(&st.control), &[], &[])
            .expect("simulated input is valid");
        let report = unknown
            .step(0, Some(&st.control), &st.observations(false, false), &[])
            .expect("simulated input is valid");
        counts.removed += report.pruned.len();
        let mut removals = String::new();
        for name in &report.pruned {
            if let Some(Some(t)) = born.get(name).filter(|_| every == 1) {
                removals.push_str(&format!("        removed {name}, a name of {t}\n"));
            }
            born.remove(name);
        }
        let mut events = removals;
        for (s, o) in st.sightings.iter().zip(&report.outcomes) {
            let mut bad = o.status == SightingStatus::Ambiguous && s.truth.is_some();
            // A double: a real sighting starting a name while its landmark has a live one.
            if matches!(
                o.status,
                SightingStatus::Created | SightingStatus::Provisional
            ) && s.truth.is_some()
                && o.landmark.as_ref().is_some_and(|n| !born.contains_key(n))
                && born.values().any(|b| *b == s.truth)
            {
                bad = true;
            }
            if let Some(name) = &o.landmark {
                let b = born.entry(name.clone()).or_insert_with(|| s.truth.clone());
                if b.is_some() && s.truth.is_some() && *b != s.truth {
                    counts.wrong += 1;
                    bad = true;
                }
            }
            if s.truth.as_ref().is_some_and(|t| follow.contains(t)) {
                bad = true;
            }
            if bad {
                events.push_str(&sighting_event(&before, &born, s, o));
            }
            counts.seen += usize::from(s.truth.is_some());
            match o.status {
                SightingStatus::Updated if s.truth.is_none() => counts.clutter += 1,
                SightingStatus::Updated => counts.updated += 1,
                SightingStatus::Created | SightingStatus::Provisional => counts.new += 1,
                SightingStatus::Ambiguous => counts.ambiguous += 1,
                _ => {}
            }
        }
        if (k + 1) % every == 0 || k + 1 == run.steps.len() {
            let (a, b) = (pose_errors(&known, truth), pose_errors(&unknown, truth));
            out.push_str(&trace_row(k + 1, a, b, &counts, unknown.landmarks().len()));
            counts = TraceCounts::default();
        }
        if every == 1 {
            out.push_str(&events);
        }
    }
    out
}

/// What the unknown run's association did since the last row of a [`trace`].
#[derive(Default)]
struct TraceCounts {
    seen: usize,
    updated: usize,
    new: usize,
    ambiguous: usize,
    clutter: usize,
    wrong: usize,
    removed: usize,
}

/// Robot 0's position error and σ, heading error and σ against the truth `t`.
fn pose_errors(f: &EkfSlam, t: &crate::slam::Pose2) -> (f64, f64, f64, f64) {
    let p = f.robot_pose(0);
    let c = f.robot_covariance(0);
    (
        ((p.x - t.x).powi(2) + (p.y - t.y).powi(2)).sqrt(),
        (c[(0, 0)] + c[(1, 1)]).max(0.0).sqrt(),
        crate::slam::geometry::wrap_angle(p.theta - t.theta),
        c[(2, 2)].max(0.0).sqrt(),
    )
}

/// One row of a [`trace`]: step `step`, both runs' errors, the counts and the map's size.
fn trace_row(
    step: usize,
    a: (f64, f64, f64, f64),
    b: (f64, f64, f64, f64),
    c: &TraceCounts,
    map: usize,
) -> String {
    format!(
        "{:>5}  {:>6.2} {:>5.2} {:>6.3} {:>5.3}      {:>6.2} {:>5.2} {:>6.3} {:>5.3}      {:>4} {:>3} {:>3} {:>3} {:>5} {:>5} {:>2} {:>3}\n",
        step, a.0, a.1, a.2, a.3, b.0, b.1, b.2, b.3,
        c.seen, c.updated, c.new, c.ambiguous, c.clutter, c.wrong, c.removed, map,
    )
}

/// One line on a sighting association got wrong or dropped: its truth, what it was given, and
/// its `d²` (before the scan's updates) to every live name of its landmark and to the name it
/// went to.
fn sighting_event(
    before: &EkfSlam,
    born: &HashMap<LandmarkId, Option<String>>,
    s: &super::super::run::SimSighting,
    o: &crate::slam::SightingOutcome,
) -> String {
    let obs = crate::slam::Observation {
        range: s.range,
        bearing: s.bearing,
        landmark: None,
        signature: None,
    };
    let d2 = |name: &str| -> String {
        let Some(slot) = before.slot(name) else {
            return format!("{name}: new");
        };
        match before.innovation(0, slot, &obs) {
            Ok((nu, cov)) => match cov.clone().cholesky() {
                Some(ch) => format!("{name}: {:.1}", nu.dot(&ch.solve(&nu))),
                None => format!("{name}: ?"),
            },
            Err(_) => format!("{name}: ?"),
        }
    };
    let own: Vec<String> = born
        .iter()
        .filter(|(_, b)| **b == s.truth)
        .map(|(n, _)| d2(n))
        .collect();
    format!(
        "        {:?} of {} at r {:.1}: {:?} {}; d² to its names [{}], to the name given {}\n",
        o.status,
        s.truth.as_deref().unwrap_or("clutter"),
        s.range,
        o.landmark,
        o.nis.map_or(String::new(), |n| format!("nis {n:.1}")),
        own.join(", "),
        o.landmark.as_deref().map_or("-".into(), d2),
    )
}
