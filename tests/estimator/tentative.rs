//! Tentative initiation (issue #16): a feature is in the state from its first sighting,
//! marginalised out when evidence does not come, merged when it turns out to be a second name
//! of a landmark.

use nalgebra::Matrix3;
use slamd::slam::{
    AssociationConfig, AssociationMode, Control, EkfSlam, FilterConfig, Initiation, LandmarkPolicy,
    Observation, Pose2, RobotModel, SensorRegion,
};

fn config() -> FilterConfig {
    FilterConfig {
        association: AssociationConfig {
            mode: AssociationMode::Nearest,
            ..Default::default()
        },
        landmarks: LandmarkPolicy {
            confirm_after: 3,
            initiation: Initiation::Tentative,
            ..Default::default()
        },
        ..Default::default()
    }
}

/// The robot: the default model, seeing 10 m ahead over a half circle.
fn robot() -> RobotModel {
    RobotModel {
        region: SensorRegion {
            max_range: 10.0,
            fov: std::f64::consts::PI,
        },
        ..RobotModel::default()
    }
}

fn filter() -> EkfSlam {
    EkfSlam::new(
        config(),
        &[(robot(), Pose2::default(), Matrix3::identity() * 1e-4)],
    )
}

fn creep() -> Control {
    Control::Velocity {
        v: 0.1,
        w: 0.0,
        dt: 0.1,
    }
}

/// A clutter return enters the state, is never seen again, and leaves it after
/// `provisional_max_misses` + 1 scans that should have seen it; the rest of the state is then
/// exactly what a filter that never had the clutter holds (marginalising a Gaussian is
/// dropping rows and columns, and an unobserved landmark changes no other entry).
#[test]
fn a_feature_not_seen_again_is_marginalised_out_exactly() {
    let (mut clean, mut cluttered) = (filter(), filter());
    let real = |k: usize| Observation::unknown(5.0 - 0.01 * k as f64, 0.3);
    clean.step(0, Some(&creep()), &[real(0)], &[]).unwrap();
    let first = cluttered
        .step(
            0,
            Some(&creep()),
            &[real(0), Observation::unknown(4.0, -0.8)],
            &[],
        )
        .unwrap();
    let clutter = first.outcomes[1]
        .landmark
        .clone()
        .expect("a tentative name");
    let mut removed = Vec::new();
    assert_eq!(
        cluttered.landmarks().len(),
        2,
        "the clutter is in the state"
    );
    assert_eq!(cluttered.provisional().len(), 2, "and tentative");
    for k in 1..6 {
        clean.step(0, Some(&creep()), &[real(k)], &[]).unwrap();
        let report = cluttered.step(0, Some(&creep()), &[real(k)], &[]).unwrap();
        removed.extend(report.pruned);
    }
    assert_eq!(removed, vec![clutter], "the step that forgot it says so");
    assert_eq!(cluttered.landmarks().len(), 1, "the clutter is gone");
    assert!(
        clean.provisional().is_empty(),
        "the real feature was confirmed"
    );
    assert!(cluttered.provisional().is_empty());
    let (a, b) = (clean.state(), cluttered.state());
    assert_eq!(a.dim(), b.dim());
    for i in 0..a.dim() {
        assert!((a.mean()[i] - b.mean()[i]).abs() <= 1e-12, "mean {i}");
        for j in 0..=i {
            assert!((a.p(i, j) - b.p(i, j)).abs() <= 1e-12, "P[{i},{j}]");
        }
    }
}

/// Every sighting of a tentative feature updates the state: after three sightings (the
/// confirmation) its covariance is that of three fused sightings, not of the last one alone,
/// as the provisional list would leave it.
#[test]
fn a_tentative_features_sightings_all_count() {
    let mut provisional = {
        let mut c = config();
        c.landmarks.initiation = Initiation::Provisional;
        EkfSlam::new(
            c,
            &[(robot(), Pose2::default(), Matrix3::identity() * 1e-4)],
        )
    };
    let mut tentative = filter();
    for _ in 0..3 {
        let o = [Observation::unknown(5.0, 0.3)];
        provisional.step(0, None, &o, &[]).unwrap();
        tentative.step(0, None, &o, &[]).unwrap();
    }
    assert_eq!(tentative.landmarks().len(), 1);
    assert_eq!(provisional.landmarks().len(), 1);
    assert!(tentative.provisional().is_empty() && provisional.provisional().is_empty());
    let (t, p) = (
        tentative.landmark_covariance(0),
        provisional.landmark_covariance(0),
    );
    // Three sightings from one pose: the sensor's share of the variance falls to about a third.
    assert!(
        t.trace() < 0.6 * p.trace(),
        "tentative {t}, provisional {p}"
    );
}

/// Two returns of one scan closer than the sensor can separate start two tentative features,
/// which are one point within their noise: they are merged by the exact constraint update,
/// leaving one landmark under the older name at the fused estimate (from one pose with equal
/// noise: the point at the mean bearing) with the covariance of two sightings, not one.
#[test]
fn two_names_of_one_point_merge_into_one() {
    let mut single = filter();
    single
        .step(0, None, &[Observation::unknown(5.0, 0.301)], &[])
        .unwrap();
    let one = single.landmark_covariance(0);
    let mut f = filter();
    let report = f
        .step(
            0,
            None,
            &[
                Observation::unknown(5.0, 0.300),
                Observation::unknown(5.0, 0.302),
            ],
            &[],
        )
        .unwrap();
    let names: Vec<_> = report
        .outcomes
        .iter()
        .map(|o| o.landmark.clone().unwrap())
        .collect();
    assert_eq!(report.pruned, vec![names[1].clone()]);
    assert_eq!(f.landmarks().len(), 1);
    assert_eq!(f.landmarks()[0].id, names[0]);
    assert_eq!(f.state().dim(), 5);
    assert_eq!(
        f.provisional().len(),
        1,
        "still tentative, with two sightings"
    );
    assert_eq!(f.provisional()[0].sightings, 2);
    let expected = nalgebra::Vector2::new(5.0 * 0.301f64.cos(), 5.0 * 0.301f64.sin());
    let at = f.landmark_position(0);
    assert!((at - expected).norm() < 1e-3, "{at} vs {expected}");
    let fused = f.landmark_covariance(0);
    assert!(
        fused.trace() < 0.6 * one.trace(),
        "fused {fused}, one sighting {one}"
    );
}

/// Landmarks the client named are never merged away, however close.
#[test]
fn client_names_are_never_merged() {
    let mut f = filter();
    let report = f
        .step(
            0,
            None,
            &[
                Observation::known(5.0, 0.300, "a"),
                Observation::known(5.0, 0.302, "b"),
            ],
            &[],
        )
        .unwrap();
    assert!(report.pruned.is_empty());
    let report = f
        .step(0, None, &[Observation::unknown(5.0, 0.301)], &[])
        .unwrap();
    assert!(report.pruned.is_empty(), "{report:?}");
    assert_eq!(f.landmarks().len(), 2);
}

/// A landmark the map does not have, seen where its sightings fall between the match and
/// new-landmark gates of a mapped neighbour, is dropped as ambiguous; the third drop at that
/// place starts a tentative feature from its sighting, whose later sightings update it (the
/// neighbour, claimed first, cannot take them), so it is confirmed and mapped. A one-off
/// drop starts nothing.
#[test]
fn repeated_ambiguous_drops_at_one_place_start_a_feature() {
    // A new-landmark gate at χ²₂(1 − 10⁻⁶) = 27.6: the match gate widens where clutter is thin
    // (here to ~17, this sensor being sharp against its area), and the sightings below fall
    // between the two.
    let filter = || {
        let mut c = config();
        c.association.new_landmark_gate = 0.999_999;
        EkfSlam::new(
            c,
            &[(robot(), Pose2::default(), Matrix3::identity() * 1e-4)],
        )
    };
    let mut f = filter();
    let mapped = Observation::unknown(5.0, 0.3);
    for _ in 0..3 {
        f.step(0, None, std::slice::from_ref(&mapped), &[]).unwrap();
    }
    assert_eq!(f.landmarks().len(), 1);
    assert!(f.provisional().is_empty(), "the neighbour is confirmed");
    // d² ≈ 22 from the neighbour, in bearing (its σ² there: σφ² (1 + 1/3)).
    let nearby = Observation::unknown(5.0, 0.3 + (22.0 * 0.0004 * 4.0f64 / 3.0).sqrt());
    let mut statuses = Vec::new();
    let mut names = Vec::new();
    for _ in 0..6 {
        let report = f.step(0, None, std::slice::from_ref(&nearby), &[]).unwrap();
        statuses.push(report.outcomes[0].status);
        names.push(report.outcomes[0].landmark.clone());
    }
    use slamd::slam::SightingStatus::{Ambiguous, Provisional, Updated};
    assert_eq!(
        statuses,
        [Ambiguous, Ambiguous, Provisional, Updated, Updated, Updated],
        "{names:?}"
    );
    let name = names[2].clone().expect("a tentative name");
    assert!(names[3..].iter().all(|n| n.as_ref() == Some(&name)));
    assert_eq!(f.landmarks().len(), 2);
    assert!(
        f.provisional().is_empty(),
        "confirmed after three sightings"
    );

    // A sighting of the neighbour thrown once past its gate is forgotten.
    let mut g = filter();
    for _ in 0..3 {
        g.step(0, None, std::slice::from_ref(&mapped), &[]).unwrap();
    }
    g.step(0, None, std::slice::from_ref(&nearby), &[]).unwrap();
    for _ in 0..12 {
        g.step(0, None, std::slice::from_ref(&mapped), &[]).unwrap();
    }
    assert_eq!(g.landmarks().len(), 1);
    assert!(g.provisional().is_empty(), "{:?}", g.provisional());
}

/// Turning in place by `w` rad/s for one 0.1 s step.
fn turn(w: f64) -> Control {
    Control::Velocity { v: 0.0, w, dt: 0.1 }
}

/// One step of turning by `w` with a scan: a beacon 5 m away on the x axis (every scan holds a
/// sighting, so every scan ages the waiting features), and `also` at the bearing it would be
/// seen at from the predicted heading.
fn scan(f: &mut EkfSlam, w: f64, also: Option<(f64, f64)>) -> Vec<Option<String>> {
    let heading = f.robot_pose(0).theta + 0.1 * w;
    let mut obs = vec![Observation::unknown(5.0, -heading)];
    if let Some((r, b)) = also {
        obs.push(Observation::unknown(r, b - heading));
    }
    let out = f.step(0, Some(&turn(w)), &obs, &[]).unwrap();
    out.outcomes
        .into_iter()
        .map(|o| o.landmark.map(|id| id.to_string()))
        .collect()
}

/// A tentative feature sighted twice that times out while it is out of the field of view is
/// kept as a dormant anchor: in the state, taking no sightings, counting misses only once back
/// in view. Seen again,
/// its landmark starts a new name, and once that name has three sightings it is merged into
/// the anchor (the exact constraint update), which wakes: a loop closed on a feature seen
/// twice. One seen once is forgotten, as before.
#[test]
fn a_feature_out_of_view_at_its_timeout_waits_dormant_for_a_new_name_to_merge_into_it() {
    let mut f = patient_filter();
    // Seen twice (once is as often clutter), near the left edge of the half circle in view,
    // 3 m away.
    let place = (3.0, 1.3);
    let anchor = make_dormant(&mut f, place);
    let entry = |f: &EkfSlam, id: &str| f.provisional().iter().find(|p| p.id == id).cloned();
    let landmarks = f.landmarks().len();
    // Back: its sightings start a new name instead of updating the anchor.
    for _ in 0..3 {
        scan(&mut f, 1.5, None);
    }
    let fresh = scan(&mut f, 0.0, Some(place))[1]
        .clone()
        .expect("a new name");
    assert_ne!(fresh, anchor);
    assert_eq!(f.landmarks().len(), landmarks + 1);
    let still = entry(&f, &anchor).unwrap();
    assert!(
        still.dormant && still.sightings == 2 && still.misses <= 4,
        "takes no sighting, and has counted only the scans back in view: {still:?}"
    );
    // Its third sighting merges it into the anchor, which is awake again.
    for _ in 0..2 {
        scan(&mut f, 0.0, Some(place));
    }
    assert_eq!(f.landmarks().len(), landmarks, "merged");
    // The anchor keeps its name, and with the new name's three sightings beside its own two it
    // has the five that confirm it.
    assert!(f.slot(&anchor).is_some() && f.slot(&fresh).is_none());
    assert!(entry(&f, &anchor).is_none(), "confirmed, no longer waiting");

    // Seen once, the same feature is forgotten at its timeout.
    let mut g = EkfSlam::new(
        config(),
        &[(robot(), Pose2::default(), Matrix3::identity() * 1e-4)],
    );
    let once = scan(&mut g, 0.0, Some(place))[1]
        .clone()
        .expect("a tentative name");
    for _ in 0..3 {
        scan(&mut g, -1.5, None);
    }
    for _ in 0..15 {
        scan(&mut g, 0.0, None);
    }
    assert!(g.slot(&once).is_none() && entry(&g, &once).is_none());
}

/// A filter whose features wait for five sightings, so that a new name sighted three times
/// can still wake a dormant anchor.
fn patient_filter() -> EkfSlam {
    let mut cfg = config();
    cfg.landmarks.confirm_after = 5;
    EkfSlam::new(
        cfg,
        &[(robot(), Pose2::default(), Matrix3::identity() * 1e-4)],
    )
}

/// Two sightings of a feature at `place`, then a turn right that puts it out of view, held past
/// the timeout: returns the name of the dormant anchor it is then.
fn make_dormant(f: &mut EkfSlam, place: (f64, f64)) -> String {
    let anchor = scan(f, 0.0, Some(place))[1]
        .clone()
        .expect("a tentative name");
    assert_eq!(scan(f, 0.0, Some(place))[1].as_ref(), Some(&anchor));
    for _ in 0..3 {
        scan(f, -1.5, None);
    }
    for _ in 0..15 {
        scan(f, 0.0, None);
    }
    let p = f.provisional().iter().find(|p| p.id == anchor);
    let p = p.expect("kept past the timeout");
    assert!(p.dormant && p.misses == 0, "{p:?}");
    anchor
}

/// Negative information: a dormant anchor the robot comes back to and finds nothing at (no new
/// name merged into it) counts the scans that should have seen it, and is marginalised out at
/// the first past `DORMANT_MAX_MISSES`. Clutter does not come back; a landmark would have.
#[test]
fn a_dormant_anchor_revisited_and_not_found_is_forgotten() {
    use slamd::slam::landmarks::DORMANT_MAX_MISSES;
    let mut f = patient_filter();
    let anchor = make_dormant(&mut f, (3.0, 1.3));
    let landmarks = f.landmarks().len();
    for _ in 0..3 {
        scan(&mut f, 1.5, None);
    }
    let mut misses = f
        .provisional()
        .iter()
        .find(|p| p.id == anchor)
        .map(|p| p.misses)
        .unwrap();
    assert!(misses >= 1, "back in view");
    while misses < DORMANT_MAX_MISSES {
        scan(&mut f, 0.0, None);
        let p = f.provisional().iter().find(|p| p.id == anchor).unwrap();
        assert!(p.dormant && p.misses == misses + 1, "{p:?}");
        misses = p.misses;
    }
    assert!(
        f.slot(&anchor).is_some(),
        "kept through {DORMANT_MAX_MISSES} scans in view"
    );
    scan(&mut f, 0.0, None);
    assert!(f.slot(&anchor).is_none(), "forgotten at the next");
    assert!(f.provisional().iter().all(|p| p.id != anchor));
    assert_eq!(f.landmarks().len(), landmarks - 1);
}

/// However much clutter leaves the view, dormant anchors never outnumber
/// `dormant_limit(confirmed)`: past it the least precise go (here the farthest from the robot
/// when they were seen, their bearing error spread widest).
#[test]
fn dormant_anchors_are_bounded_and_the_least_precise_go_first() {
    use slamd::slam::landmarks::{dormant_limit, DORMANT_MIN_LIMIT};
    let mut f = patient_filter();
    // Two rows of ten at 2.0, 2.7, …, 8.3 m, on the left edge of the view.
    let places: Vec<(f64, f64)> = (0..20)
        .map(|i| (2.0 + 0.7 * (i % 10) as f64, if i < 10 { 1.0 } else { 1.3 }))
        .collect();
    let sighting = |f: &EkfSlam, (r, b): (f64, f64)| {
        let heading = f.robot_pose(0).theta;
        Observation::unknown(r, b - heading)
    };
    let mut names = Vec::new();
    for k in 0..2 {
        let mut obs = vec![sighting(&f, (5.0, 0.0))];
        obs.extend(places.iter().map(|&p| sighting(&f, p)));
        let out = f.step(0, Some(&turn(0.0)), &obs, &[]).unwrap();
        let these: Vec<String> = out.outcomes[1..]
            .iter()
            .map(|o| o.landmark.clone().expect("a tentative name").to_string())
            .collect();
        if k == 0 {
            names = these;
        } else {
            assert_eq!(names, these, "each place keeps its name");
        }
    }
    for _ in 0..5 {
        scan(&mut f, -1.5, None);
    }
    for _ in 0..15 {
        scan(&mut f, 0.0, None);
    }
    let confirmed = f.landmarks().len() - f.provisional().len();
    assert_eq!(confirmed, 1, "the beacon");
    assert_eq!(dormant_limit(confirmed), DORMANT_MIN_LIMIT);
    let dormant: Vec<&str> = f
        .provisional()
        .iter()
        .filter(|p| p.dormant)
        .map(|p| p.id.as_str())
        .collect();
    assert_eq!(dormant.len(), DORMANT_MIN_LIMIT, "{dormant:?}");
    // The four evicted are the two farthest of each row.
    for (i, name) in names.iter().enumerate() {
        let far = i % 10 >= 8;
        assert_eq!(f.slot(name).is_none(), far, "{name} at {:?}", places[i]);
    }
    assert_eq!(f.landmarks().len(), 1 + DORMANT_MIN_LIMIT);
}

/// A filter whose landmark `L` at `place` was mapped from a precise start, and whose robot has
/// then turned in place, unobserved, until the landmark is far more precise than the robot:
/// a sighting of it now would close a loop.
fn uncertain_robot_beside_a_precise_landmark(place: (f64, f64)) -> (EkfSlam, String) {
    let mut f = filter();
    let mut name = String::new();
    for _ in 0..4 {
        name = scan(&mut f, 0.0, Some(place))[1].clone().expect("a name");
    }
    assert!(f.provisional().iter().all(|p| p.id != name), "confirmed");
    let var = |f: &EkfSlam| {
        let p = f.state();
        let (l, r) = (
            f.layout().landmark(f.slot(&name).unwrap()),
            f.layout().robot(0),
        );
        (p.p(l, l) + p.p(l + 1, l + 1), p.p(r, r) + p.p(r + 1, r + 1))
    };
    let turn_back = |f: &mut EkfSlam, w: f64| {
        for _ in 0..200 {
            f.step(0, Some(&turn(w)), &[], &[]).unwrap();
        }
    };
    // Out and back: the heading returns, its variance (and through the landmark's lever arm
    // the position's) does not.
    let mut rounds = 0;
    while {
        let (l, r) = var(&f);
        l >= 0.05 * r
    } {
        turn_back(&mut f, 1.0);
        turn_back(&mut f, -1.0);
        rounds += 1;
        assert!(rounds < 50, "the robot never grew uncertain: {:?}", var(&f));
    }
    (f, name)
}

/// One step without motion: the landmark `name` sighted at `offset` from where the filter
/// holds it, from the robot's estimate.
fn sight_at(f: &mut EkfSlam, name: &str, offset: (f64, f64)) -> slamd::slam::SightingOutcome {
    let m = f.landmark_position(f.slot(name).unwrap());
    let pose = f.robot_pose(0);
    let (dx, dy) = (m.x + offset.0 - pose.x, m.y + offset.1 - pose.y);
    let o = Observation::unknown(dx.hypot(dy), dy.atan2(dx) - pose.theta);
    f.step(0, None, &[o], &[]).unwrap().outcomes.remove(0)
}

/// A held loop closure confirmed at the same place, but past the session's match gate (inside
/// the gate widened where clutter is thin), is not applied: held afresh, it changes nothing.
/// A landmark never mapped, first seen beside one mapped a lap before, is sighted twice at one
/// place too.
#[test]
fn a_loop_closure_past_the_match_gate_is_not_applied() {
    use slamd::slam::SightingStatus;
    let (mut f, name) = uncertain_robot_beside_a_precise_landmark((4.0, 0.8));
    let slot = f.slot(&name).unwrap();
    let match_t = slamd::slam::chi2::quantile(f.config().association.match_gate, 2);
    // Nearer than the landmark by `dr`, at its bearing: away from the other landmark (at 5 m).
    let sighting = |f: &EkfSlam, dr: f64| {
        let m = f.landmark_position(slot);
        let pose = f.robot_pose(0);
        let (x, y) = (m.x - pose.x, m.y - pose.y);
        Observation::unknown(x.hypot(y) - dr, y.atan2(x) - pose.theta)
    };
    // The offset at which the sighting's d² is a little past the match gate.
    let dr = (1..400)
        .map(|k| 0.005 * k as f64)
        .find(|&dr| f.nis(0, slot, &sighting(&f, dr)).unwrap().0 > 1.1 * match_t)
        .expect("an offset past the match gate");
    let before = f.state().mean().to_vec();
    for k in 0..3 {
        let o = sighting(&f, dr);
        let out = f.step(0, None, &[o], &[]).unwrap().outcomes.remove(0);
        assert_eq!(
            out.status,
            SightingStatus::Ambiguous,
            "sighting {k}: {out:?}"
        );
        assert_eq!(f.held_closures().len(), 1, "held as a closure, not new");
        assert_eq!(f.held_closures()[0].landmark.as_str(), name);
        assert_eq!(
            f.state().mean(),
            &before[..],
            "sighting {k} changed the state"
        );
    }
    // Inside the gate, at one place twice: applied.
    let inside = dr * 0.5;
    assert!(f.nis(0, slot, &sighting(&f, inside)).unwrap().0 < match_t);
    let o = sighting(&f, inside);
    let statuses: Vec<_> = (0..2)
        .map(|_| {
            f.step(0, None, std::slice::from_ref(&o), &[])
                .unwrap()
                .outcomes[0]
                .status
        })
        .collect();
    assert!(statuses.contains(&SightingStatus::Updated), "{statuses:?}");
    assert_ne!(f.state().mean(), &before[..]);
}

/// A sighting matched to a landmark far more precise than the robot would close a loop alone;
/// it is held, changing nothing, until the robot's next scans match the same landmark again at
/// the same place. Two sightings at places the sensor tells apart (clutter, or clutter and the
/// landmark) confirm nothing, and a held sighting not seen again within its scans goes.
#[test]
fn a_loop_closure_waits_for_a_second_sighting_at_the_same_place() {
    use slamd::slam::filter::CLOSURE_CONFIRM_SCANS;
    use slamd::slam::SightingStatus;
    let (mut f, name) = uncertain_robot_beside_a_precise_landmark((4.0, 0.8));
    let before = f.state().mean().to_vec();
    // Off by 0.4 m: inside the wide gate of an uncertain robot, held.
    let first = sight_at(&mut f, &name, (0.4, 0.0));
    assert_eq!(first.status, SightingStatus::Ambiguous, "{first:?}");
    assert_eq!(f.held_closures().len(), 1);
    assert_eq!(f.held_closures()[0].landmark.as_str(), name);
    assert_eq!(
        f.state().mean(),
        &before[..],
        "a held sighting changes nothing"
    );
    // A second sighting 0.8 m from the first: not the same place, held in its stead.
    let other = sight_at(&mut f, &name, (-0.4, 0.0));
    assert_eq!(other.status, SightingStatus::Ambiguous, "{other:?}");
    assert_eq!(f.held_closures().len(), 1);
    assert_eq!(f.state().mean(), &before[..]);
    // Steps without sightings are no scans: the held sighting still waits through them.
    for _ in 0..3 {
        f.step(0, None, &[], &[]).unwrap();
    }
    assert_eq!(
        f.held_closures().len(),
        1,
        "still held after steps with no scan"
    );
    // The same place again: confirmed, applied, and the robot moves.
    let confirming = sight_at(&mut f, &name, (-0.4, 0.0));
    assert_eq!(confirming.status, SightingStatus::Updated, "{confirming:?}");
    assert!(f.held_closures().is_empty());
    assert_ne!(f.state().mean(), &before[..]);

    // Held, then scans without it: gone after CLOSURE_CONFIRM_SCANS of them.
    let (mut g, name) = uncertain_robot_beside_a_precise_landmark((4.0, 0.8));
    assert_eq!(
        sight_at(&mut g, &name, (0.3, 0.0)).status,
        SightingStatus::Ambiguous
    );
    // A feature a metre to the right, nowhere near a mapped landmark.
    let elsewhere = |g: &mut EkfSlam| {
        g.step(0, None, &[Observation::unknown(1.0, -1.4)], &[])
            .unwrap();
    };
    for _ in 0..CLOSURE_CONFIRM_SCANS {
        elsewhere(&mut g);
        assert_eq!(g.held_closures().len(), 1, "still waiting");
    }
    elsewhere(&mut g);
    assert!(g.held_closures().is_empty(), "expired");
    let late = sight_at(&mut g, &name, (0.3, 0.0));
    assert_eq!(
        late.status,
        SightingStatus::Ambiguous,
        "held afresh: {late:?}"
    );

    // Snapshots carry the held sighting, and refuse one naming no landmark.
    let snapshot = g.snapshot();
    assert_eq!(snapshot.held_closures.len(), 1);
    let restored = EkfSlam::restore(config(), &[robot()], snapshot.clone()).unwrap();
    assert_eq!(restored.held_closures(), g.held_closures());
    let mut bad = snapshot;
    bad.held_closures[0].landmark = "nowhere".into();
    assert!(EkfSlam::restore(config(), &[robot()], bad).is_err());
}
