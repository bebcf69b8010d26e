//! The local-area mode (compressed EKF) against the dense filter on the same inputs: a city of
//! a few hundred landmarks, cells small enough that the robot changes area every few metres,
//! several seeds. With known correspondences the dense state brought current on the side
//! matches the dense filter's to `1e-9·max|P|` (covariance) and `1e-9·max|x|` (mean); with
//! unknown ones every decision is the same too, on a world whose landmarks are far apart
//! against the noise (no decision near a gate).
//!
//! The two differ by rounding only, but rounding is amplified where the filter itself is
//! sensitive: after a loop closure (about step 256 of seed 11) a difference of `5e-14` of the
//! mean grows ten-thousandfold within 40 steps, as a `1e-14` m nudge to the dense filter's own
//! state does. The drives are long enough to close loops and change area ~100 times.

use slamd::sim::city::{City, CitySpec};
use slamd::slam::{
    AssociationMode, EkfSlam, FilterConfig, Landmark, LocalAreaConfig, Observation,
    SightingOutcome, UpdateOrder,
};

fn city(seed: u64, steps: usize) -> (CitySpec, City) {
    let spec = CitySpec {
        intersections: 3,
        block: 40.0,
        spacing: 4.0,
        setback: 5.0,
        max_range: 12.0,
        speed: 4.0,
        dt: 0.25,
        steps,
        seed,
    };
    (spec, spec.run())
}

fn pair(config: FilterConfig, cell: f64, city: &City) -> (EkfSlam, EkfSlam) {
    let start = nalgebra::Matrix3::from_diagonal_element(1e-6);
    // Every configuration here is `CitySpec::default()`'s, so its robot is too.
    let robot = CitySpec::default().robot_model();
    let make = |c: FilterConfig| EkfSlam::new(c, &[(robot, city.start, start)]);
    let mut la = config.clone();
    la.local_area = Some(LocalAreaConfig { cell, margin: None });
    (make(config), make(la))
}

/// `(max|ΔP| / max|P|, max|Δx| / max|x|)` of the local-area filter's dense state against the
/// dense filter's; the landmarks must be the same, in the same order.
fn difference(dense: &EkfSlam, la: &EkfSlam) -> (f64, f64) {
    let brought = la.dense();
    let ids = |f: &EkfSlam| {
        f.landmarks()
            .iter()
            .map(|l| l.id.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(
        ids(dense),
        ids(&brought),
        "the same landmarks in the same order"
    );
    assert_same_metadata(dense.landmarks(), brought.landmarks());
    let (p, q) = (dense.state().to_matrix(), brought.state().to_matrix());
    let (x, y) = (dense.state().mean(), brought.state().mean());
    let dp = (&p - &q).abs().max() / p.abs().max();

    let dx = x
        .iter()
        .zip(y)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
        / x.iter().map(|a| a.abs()).fold(0.0, f64::max);
    (dp, dx)
}

/// The same landmarks with the same counts; their first estimates (the pose they were
/// placed from) agree as the means do (`1e-9` of a map some 100 m across).
fn assert_same_metadata(a: &[Landmark], b: &[Landmark]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!(
            (&x.id, x.observations, x.evidence, x.label),
            (&y.id, y.observations, y.evidence, y.label)
        );
        let (p, q) = (x.first_estimate.unwrap(), y.first_estimate.unwrap());
        assert!(
            (p[0] - q[0]).abs().max((p[1] - q[1]).abs()) < 1e-7,
            "{} {p:?} {q:?}",
            x.id
        );
    }
}

fn decisions(out: &[SightingOutcome]) -> Vec<(String, Option<String>)> {
    out.iter()
        .map(|o| {
            (
                format!("{:?}", o.status),
                o.landmark.as_deref().map(String::from),
            )
        })
        .collect()
}

/// Runs both filters over the drive; checks the decisions step by step and the states every
/// `every` steps and at the end. Returns the worst differences and how often the area changed.
fn run(config: FilterConfig, cell: f64, seed: u64, steps: usize, every: usize) -> (f64, f64, u64) {
    let (_, city) = city(seed, steps);
    let (mut dense, mut la) = pair(config.clone(), cell, &city);
    let known = config.association.mode == AssociationMode::Known;
    let (mut worst_p, mut worst_x) = (0.0f64, 0.0f64);
    let mut smaller = 0;
    for (k, s) in city.steps.iter().enumerate() {
        let obs: Vec<Observation> = if known {
            s.observations_known()
        } else {
            s.observations_unknown()
        };
        let a = dense.step(0, Some(&s.control), &obs, &[]).expect("valid");
        let b = la.step(0, Some(&s.control), &obs, &[]).expect("valid");
        assert_eq!(decisions(&a.outcomes), decisions(&b.outcomes), "step {k}");
        assert_eq!(a.pruned, b.pruned, "step {k}");
        let (active, full) = la.area_size();
        assert_eq!(full, dense.state().dim(), "step {k}");
        if 2 * active < full {
            smaller += 1;
        }
        if (k + 1) % every == 0 || k + 1 == city.steps.len() {
            let (dp, dx) = difference(&dense, &la);
            worst_p = worst_p.max(dp);
            worst_x = worst_x.max(dx);
        }
    }
    assert!(
        smaller > steps / 2,
        "most steps ran on less than half the state ({smaller} of {steps})"
    );
    (worst_p, worst_x, la.area_changes())
}

#[test]
fn known_correspondences_match_the_dense_filter() {
    for seed in [11, 12, 13] {
        let config = CitySpec::default().filter_config(AssociationMode::Known);
        let (dp, dx, changes) = run(config, 6.0, seed, 350, 50);
        println!(
            "seed {seed}: max|ΔP|/max|P| = {dp:.2e}, max|Δx|/max|x| = {dx:.2e}, {changes} areas"
        );
        assert!(changes >= 40, "many area changes: {changes}");
        assert!(dp <= 1e-9, "seed {seed}: covariance {dp:e}");
        assert!(dx <= 1e-9, "seed {seed}: mean {dx:e}");
    }
}

#[test]
fn joint_and_iterated_updates_match_the_dense_filter() {
    // An iterated update stops at a threshold (IEKF_TOLERANCE, 1e-6), so rounding can change
    // how many iterations it takes: there the two agree to what the tolerance allows.
    for (seed, update, bound) in [
        (21, UpdateOrder::Joint, 1e-9),
        (22, UpdateOrder::Iterated, 1e-7),
    ] {
        let mut config = CitySpec::default().filter_config(AssociationMode::Known);
        config.update = update;
        let (dp, dx, changes) = run(config, 6.0, seed, 300, 100);
        println!("{update:?}: {dp:.2e} {dx:.2e}, {changes} areas");
        assert!(dp <= bound && dx <= bound, "{update:?}: {dp:e} {dx:e}");
    }
}

#[test]
fn unknown_correspondences_decide_the_same_and_match_the_dense_filter() {
    for (seed, mode) in [(31, AssociationMode::Nearest), (32, AssociationMode::Jcbb)] {
        let config = CitySpec::default().filter_config(mode);
        let (dp, dx, changes) = run(config, 6.0, seed, 300, 100);
        println!("{mode:?}: {dp:.2e} {dx:.2e}, {changes} areas");
        assert!(changes >= 20, "{changes}");
        assert!(dp <= 1e-9 && dx <= 1e-9, "{mode:?}: {dp:e} {dx:e}");
    }
}

/// The reads on the side give the dense answer and change nothing: the state after them is
/// bit for bit what it was, so it never depends on when reads came.
#[test]
fn reads_on_the_side_are_dense_and_change_nothing() {
    let (_, city) = city(41, 120);
    let config = CitySpec::default().filter_config(AssociationMode::Known);
    let (_, mut la) = pair(config.clone(), 6.0, &city);
    let (_, mut twin) = pair(config, 6.0, &city);
    for (k, s) in city.steps.iter().enumerate() {
        let obs = s.observations_known();
        la.step(0, Some(&s.control), &obs, &[]).expect("valid");
        twin.step(0, Some(&s.control), &obs, &[]).expect("valid");
        if k % 7 != 3 || !la.in_local_area() {
            continue;
        }
        let brought = la.dense();
        let mean = la.dense_mean();
        let n = mean.len();
        assert_eq!(n, brought.state().dim());
        for (a, b) in mean.iter().zip(brought.state().mean()) {
            assert!((a - b).abs() <= 1e-12 * (1.0 + b.abs()), "{a} {b}");
        }
        let idx: Vec<usize> = (0..n).step_by(5).chain([0, 1, 2, n - 1]).collect();
        let block = la.dense_block(&idx);
        let want = brought.state().block(&idx);
        let scale = want.abs().max();
        // `P_BB(0) − U ψ Uᵀ` cancels terms far larger than the result (`ψ` sums the areas'
        // whitened information), so evaluated entry by entry and by the blocked product of the
        // global update the two agree to some thousand ulps of the covariance, not fewer.
        let worst = (&block - &want).abs().max();
        assert!(worst <= 1e-11 * scale, "step {k}: {worst:e} of {scale:e}");
        assert_eq!(la.dense_landmarks(), brought.landmarks().to_vec());
        // The published view: each landmark on its own, and the positions alone, agree with
        // the whole map's one product.
        let view = la.area_view().expect("in an area");
        let order = view.order();
        let all = view.estimates(&order);
        let positions = view.positions(&order);
        assert_eq!(order.len(), view.len());
        for ((&h, (p, c)), q) in order.iter().zip(&all).zip(&positions) {
            let (p1, c1) = view.estimate(h);
            assert!(
                (p - p1).abs().max() <= 1e-12 * (1.0 + p.abs().max()),
                "step {k}"
            );
            assert!(
                (p - q).abs().max() <= 1e-12 * (1.0 + p.abs().max()),
                "step {k}"
            );
            assert!((c - c1).abs().max() <= 1e-11 * scale, "step {k}");
            let (found, _) = view.find(&view.landmark(h).id).expect("named");
            assert_eq!(found, h);
        }
        // The map view: every landmark's mean and 2×2 block.
        let estimates = la.dense_landmark_estimates();
        assert_eq!(estimates.len(), brought.landmarks().len());
        for (slot, (p, c)) in estimates.iter().enumerate() {
            let (bp, bc) = (
                brought.landmark_position(slot),
                brought.landmark_covariance(slot),
            );
            assert!(
                (p - bp).abs().max() <= 1e-12 * (1.0 + bp.abs().max()),
                "step {k}"
            );
            assert!((c - bc).abs().max() <= 1e-11 * scale, "step {k}");
        }
    }
    let bits = |f: &EkfSlam| {
        let s = f.snapshot();
        (
            s.mean.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            s.covariance_lower
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
        )
    };
    assert_eq!(bits(&la), bits(&twin), "reads changed nothing");
    assert_eq!(bits(&la.dense()), bits(&twin.dense()));
}

/// A named sighting far beyond the margin (of a passive landmark, seen from afar) forces an
/// area change, and the next area holds it: it is updated, as the dense filter updates it,
/// not created a second time.
#[test]
fn a_named_sighting_beyond_the_margin_updates_its_landmark() {
    let (spec, city) = city(61, 120);
    let config = CitySpec::default().filter_config(AssociationMode::Known);
    let (mut dense, mut la) = pair(config, 6.0, &city);
    let sensor = spec.robot_model().sensor;
    for (k, s) in city.steps.iter().enumerate() {
        let mut obs = s.observations_known();
        if k >= 60 && k % 20 == 0 {
            // The landmark the map has that lies farthest from the robot.
            let far = (0..city.landmarks.len())
                .filter(|i| dense.slot(&format!("c{i}")).is_some())
                .max_by(|&a, &b| {
                    let at = nalgebra::Vector2::new(s.truth.x, s.truth.y);
                    let d = |i: usize| (city.landmarks[i] - at).norm();
                    d(a).total_cmp(&d(b))
                })
                .expect("a map");
            let z = sensor
                .predict(&s.truth, &city.landmarks[far])
                .expect("apart")
                .z;
            assert!(z[0] > 30.0, "far beyond the margin: {}", z[0]);
            obs.push(Observation::known(z[0], z[1], format!("c{far}")));
        }
        let a = dense.step(0, Some(&s.control), &obs, &[]).expect("valid");
        let b = la.step(0, Some(&s.control), &obs, &[]).expect("valid");
        assert_eq!(decisions(&a.outcomes), decisions(&b.outcomes), "step {k}");
        assert_eq!(dense.landmark_count(), la.landmark_count(), "step {k}");
    }
    let (dp, dx) = difference(&dense, &la);
    assert!(dp <= 1e-9 && dx <= 1e-9, "{dp:e} {dx:e}");
}

/// A filter restored from a snapshot taken inside an area (what a checkpoint holds) continues
/// bit for bit as the one it was taken of, through later area changes.
#[test]
fn a_snapshot_inside_an_area_restores_bit_for_bit() {
    let (_, city) = city(51, 160);
    let config = CitySpec::default().filter_config(AssociationMode::Nearest);
    let (_, mut la) = pair(config, 6.0, &city);
    let bits = |f: &EkfSlam| {
        let s = f.dense().snapshot();
        (
            s.mean.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            s.covariance_lower
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            s.landmarks,
        )
    };
    let mut restored: Option<EkfSlam> = None;
    for (k, s) in city.steps.iter().enumerate() {
        let obs = s.observations_unknown();
        let a = la.step(0, Some(&s.control), &obs, &[]).expect("valid");
        if let Some(r) = restored.as_mut() {
            let b = r.step(0, Some(&s.control), &obs, &[]).expect("valid");
            assert_eq!(decisions(&a.outcomes), decisions(&b.outcomes), "step {k}");
        }
        if k == 57 {
            assert!(la.in_local_area());
            let snap = la.snapshot();
            assert!(snap.local_area.is_some(), "the snapshot holds the area");
            let models = la.robot_models().to_vec();
            restored =
                Some(EkfSlam::restore(la.config().clone(), &models, snap).expect("restores"));
        }
    }
    let r = restored.expect("restored");
    assert!(la.area_changes() > 10);
    assert_eq!(bits(&la), bits(&r), "bit for bit after 100 more steps");
    assert_eq!(la.snapshot(), r.snapshot());
}
