//! The observability-constrained linearisation (Huang, Mourikis & Roumeliotis 2010) against a
//! dense reference, and the property it exists for: the filter gains no information about a
//! rotation of the whole world, which no sighting can tell, where the textbook EKF does.
//!
//! The reference builds the world's unobservable directions `N` (two translations and the
//! rotation about the origin, at each robot's and landmark's anchor) over the full state and
//! projects `H` with a dense pseudo-inverse, independent of the filter's closed form.

use crate::filter_reference::dense_update_at;
use crate::support;

use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen};
use slamd::slam::*;
use support::TestRng;

/// The dense reference's robot (a velocity model, a mounted sensor) and filter (no outlier
/// gate), with `linearization`.
fn model(linearization: Linearization) -> (FilterConfig, RobotModel) {
    let (mut cfg, robot) = crate::filter_reference::config(
        MotionModel::Velocity,
        SignatureMode::Ignore,
        UpdateOrder::Sequential,
    );
    cfg.linearization = linearization;
    (cfg, robot)
}

/// A sighting of `name` at a random range and bearing: far from what the filter predicts, so
/// every update moves the estimates, and with them the textbook EKF's linearisation points.
fn sighting(rng: &mut TestRng, name: &str) -> Observation {
    Observation::known(rng.range(1.0, 8.0), rng.range(-3.0, 3.0), name)
}

fn control(rng: &mut TestRng) -> Control {
    Control::Velocity {
        v: rng.range(0.2, 1.5),
        w: rng.range(-0.5, 0.5),
        dt: 0.5,
    }
}

/// The world's unobservable directions at the anchors, over the full state: columns `x`, `y`
/// translation and the rotation about the origin (`−q_y, q_x` in each position, 1 in the
/// heading).
fn nullspace(f: &EkfSlam) -> DMatrix<f64> {
    nullspace_at(
        f,
        |r| f.robot_anchor(r).expect("anchored"),
        |slot| {
            let [x, y] = f.landmarks()[slot].anchor.expect("anchored");
            nalgebra::Vector2::new(x, y)
        },
    )
}

/// [`nullspace`] with each robot's and landmark's position given by `robot` and `landmark`
/// (the anchors, or the estimates where the textbook filter linearises).
fn nullspace_at(
    f: &EkfSlam,
    robot: impl Fn(usize) -> nalgebra::Vector2<f64>,
    landmark: impl Fn(usize) -> nalgebra::Vector2<f64>,
) -> DMatrix<f64> {
    let mut nm = DMatrix::zeros(f.state().dim(), 3);
    let mut point = |at: usize, q: nalgebra::Vector2<f64>| {
        nm[(at, 0)] = 1.0;
        nm[(at + 1, 1)] = 1.0;
        nm[(at, 2)] = -q.y;
        nm[(at + 1, 2)] = q.x;
    };
    for r in 0..f.robot_count() {
        point(f.layout().robot(r), robot(r));
    }
    for slot in 0..f.landmarks().len() {
        point(f.layout().landmark(slot), landmark(slot));
    }
    for r in 0..f.robot_count() {
        nm[(f.layout().robot(r) + 2, 2)] = 1.0;
    }
    nm
}

/// Information along `N` does not grow from `prev` to `now` (Loewner order, to rounding).
fn assert_no_gain(prev: &DMatrix<f64>, now: &DMatrix<f64>, what: &str) {
    let growth = SymmetricEigen::new(now - prev).eigenvalues.max();
    assert!(
        growth <= 1e-6 * prev.norm(),
        "{what}: gained {growth} (of {}) along N",
        prev.norm()
    );
}

fn cov(f: &EkfSlam) -> DMatrix<f64> {
    f.state().to_matrix()
}

/// One observability-constrained update, dense: `H` by finite differences at the current
/// estimate, projected over the sighting's columns `C` as `H_C − H_C N_C (N_Cᵀ N_C)⁺ N_Cᵀ`,
/// then the Joseph form over the full state.
fn dense_oc_update(f: &EkfSlam, o: &Observation) -> (DVector<f64>, DMatrix<f64>) {
    dense_update(f, o, true)
}

/// The dense update with `H` projected (`project`) or as it is (the textbook EKF).
fn dense_update(f: &EkfSlam, o: &Observation, project: bool) -> (DVector<f64>, DMatrix<f64>) {
    let slot = f.slot(o.landmark.as_deref().unwrap()).unwrap();
    let off = f.layout().landmark(slot);
    let full = nullspace(f);
    let cols = [0, 1, 2, off, off + 1];
    let nc = DMatrix::from_fn(5, 3, |r, c| full[(cols[r], c)]);
    let ntn = (nc.transpose() * &nc).pseudo_inverse(1e-12).unwrap();
    let projection = &nc * ntn * nc.transpose();
    dense_update_at(f, o, f.landmark_position(slot), |h| {
        if project {
            &h - &h * &projection
        } else {
            h
        }
    })
}

/// A filter of one robot, at the drives' start.
fn start(linearization: Linearization) -> EkfSlam {
    let (cfg, robot) = model(linearization);
    EkfSlam::new(
        cfg,
        &[(
            robot,
            Pose2::new(0.5, -0.2, 0.3),
            Matrix3::identity() * 0.01,
        )],
    )
}

/// A filter that has driven `steps` steps, creating a landmark and re-sighting an older one in
/// each.
fn driven(linearization: Linearization, steps: usize, seed: u64) -> (EkfSlam, TestRng) {
    let mut rng = TestRng::seeded(seed);
    let mut f = start(linearization);
    for k in 0..steps {
        let u = control(&mut rng);
        let mut seen = vec![sighting(&mut rng, &format!("L{k}"))];
        if k > 0 {
            seen.push(sighting(&mut rng, &format!("L{}", k / 2)));
        }
        f.step(0, Some(&u), &seen, &[]).unwrap();
    }
    (f, rng)
}

#[test]
fn observability_constrained_update_matches_dense_reference() {
    for seed in 0..10 {
        let (mut f, mut rng) = driven(Linearization::ObservabilityConstrained, 7, 300 + seed);
        let name = format!("L{}", seed % 7);
        let o = sighting(&mut rng, &name);
        let (x_ref, p_ref) = dense_oc_update(&f, &o);
        f.step(0, None, &[o], &[]).unwrap();
        let dx = (DVector::from_column_slice(f.state().mean()) - &x_ref)
            .abs()
            .max();
        let dp = (cov(&f) - &p_ref).abs().max();
        assert!(
            dx < 1e-6 && dp < 1e-6,
            "seed {seed}: mean off {dx}, P off {dp}"
        );
    }
}

/// The anchors differ from the estimates after a few updates, so the projection does
/// something: the constrained update is not the textbook one.
#[test]
fn the_projection_moves_h_once_the_estimates_have_moved() {
    let (f, mut rng) = driven(Linearization::ObservabilityConstrained, 7, 41);
    let o = sighting(&mut rng, "L3");
    let (x_oc, p_oc) = dense_update(&f, &o, true);
    let (x_ekf, p_ekf) = dense_update(&f, &o, false);
    let (dx, dp) = ((x_ekf - x_oc).abs().max(), (p_ekf - p_oc).abs().max());
    assert!(
        dx > 1e-4 && dp > 1e-6,
        "the constrained and textbook updates agree to {dx} (mean), {dp} (P)"
    );
}

/// `Nᵀ P⁻¹ N`: the information the filter holds about moving the whole world along `N` (its
/// `(2, 2)` entry: rotating it about the origin).
fn rotation_information(f: &EkfSlam, nm: &DMatrix<f64>) -> DMatrix<f64> {
    let info = cov(f).try_inverse().expect("P is positive definite");
    nm.transpose() * info * nm
}

/// The information about the world's translations and rotation never grows: a prediction
/// only adds noise, a new landmark enters along `N`, and a sighting's `H* N = 0`. The
/// textbook EKF, on the same sightings, gains rotation information it was never given.
#[test]
fn the_constrained_filter_learns_nothing_about_the_world_rotation() {
    let mut rng = TestRng::seeded(7);
    let mut oc = start(Linearization::ObservabilityConstrained);
    let mut textbook = start(Linearization::Current);
    let first = rotation_information(&oc, &nullspace(&oc));
    let mut prev = first.clone();
    let mut textbook_gain = 0.0f64;
    for k in 0..40 {
        let u = control(&mut rng);
        let mut seen = vec![sighting(&mut rng, &format!("L{}", k % 8))];
        if k > 0 {
            seen.push(sighting(&mut rng, &format!("L{}", k / 5)));
        }
        oc.step(0, Some(&u), &seen, &[]).unwrap();
        textbook.step(0, Some(&u), &seen, &[]).unwrap();
        let now = rotation_information(&oc, &nullspace(&oc));
        assert_no_gain(&prev, &now, &format!("step {k}, the constrained filter"));
        prev = now;
        // The textbook filter, with N at its own current estimates (where its Jacobians are).
        let nt = nullspace_at(
            &textbook,
            |r| {
                let p = textbook.robot_pose(r);
                nalgebra::Vector2::new(p.x, p.y)
            },
            |slot| textbook.landmark_position(slot),
        );
        let info = rotation_information(&textbook, &nt);
        textbook_gain = textbook_gain.max(info[(2, 2)] / first[(2, 2)]);
    }
    assert!(
        textbook_gain > 2.0,
        "the textbook EKF's rotation information grew only {textbook_gain}×: the test would \
         not tell the two apart"
    );
    assert!(
        prev[(2, 2)] <= first[(2, 2)] * (1.0 + 1e-6),
        "rotation information {} from {}",
        prev[(2, 2)],
        first[(2, 2)]
    );
}

/// A snapshot keeps the anchors: the restored filter continues bit for bit. One taken before
/// anchors were kept restores with the robots' poses as anchors, and its landmarks
/// unconstrained until new ones come.
#[test]
fn a_restored_constrained_filter_continues_bit_for_bit() {
    let (f, mut rng) = driven(Linearization::ObservabilityConstrained, 9, 77);
    let snap = f.snapshot();
    assert_eq!(snap.anchors.len(), 1);
    assert!(snap.landmarks.iter().all(|l| l.anchor.is_some()));
    let mut back =
        EkfSlam::restore(f.config().clone(), f.robot_models(), snap.clone()).expect("restores");
    let mut f = f;
    for k in 0..5 {
        let u = control(&mut rng);
        let seen = [sighting(&mut rng, &format!("L{k}"))];
        f.step(0, Some(&u), &seen, &[]).unwrap();
        back.step(0, Some(&u), &seen, &[]).unwrap();
    }
    assert_eq!(f.state().mean(), back.state().mean());
    assert_eq!(f.snapshot(), back.snapshot());

    let mut old = snap;
    old.anchors.clear();
    for l in &mut old.landmarks {
        l.anchor = None;
    }
    let pose = f.robot_pose(0);
    let back = EkfSlam::restore(f.config().clone(), f.robot_models(), old.clone()).unwrap();
    let p = back.robot_pose(0);
    assert_eq!(back.robot_anchor(0), Some(nalgebra::Vector2::new(p.x, p.y)));
    assert_ne!(
        (p.x, p.y),
        (pose.x, pose.y),
        "the restore is of the earlier snapshot"
    );
    // A textbook filter keeps no anchors, whatever the snapshot holds.
    let textbook = EkfSlam::restore(model(Linearization::Current).0, f.robot_models(), old);
    assert_eq!(textbook.unwrap().robot_anchor(0), None);
    assert!(driven(Linearization::Current, 3, 1)
        .0
        .landmarks()
        .iter()
        .all(|l| l.anchor.is_none()));
}

/// A fleet too: robots sighting each other (a marker off the centre) as well as landmarks
/// gain no information along `N` either, each robot's anchor moved by its own predictions.
#[test]
fn a_constrained_fleet_learns_nothing_about_the_world_rotation() {
    let (cfg, mut robot) = model(Linearization::ObservabilityConstrained);
    robot.marker = nalgebra::Vector2::new(0.2, -0.1);
    let init: Vec<_> = [Pose2::new(0.5, -0.2, 0.3), Pose2::new(-2.0, 1.0, -1.0)]
        .into_iter()
        .map(|p| (robot, p, Matrix3::identity() * 0.01))
        .collect();
    let mut f = EkfSlam::new(cfg, &init);
    let mut rng = TestRng::seeded(11);
    let mut prev = rotation_information(&f, &nullspace(&f));
    let mut robot_sightings = 0;
    for k in 0..30 {
        let r = k % 2;
        let u = control(&mut rng);
        let seen = [sighting(&mut rng, &format!("L{}", k % 6))];
        let other = RobotSighting {
            robot: 1 - r,
            range: rng.range(1.0, 5.0),
            bearing: rng.range(-3.0, 3.0),
        };
        let report = f.step(r, Some(&u), &seen, &[other]).unwrap();
        robot_sightings += (report.robot_outcomes.iter())
            .filter(|o| o.status == SightingStatus::Updated)
            .count();
        let now = rotation_information(&f, &nullspace(&f));
        assert_no_gain(&prev, &now, &format!("step {k}, the fleet"));
        prev = now;
    }
    assert!(
        robot_sightings > 10,
        "{robot_sightings} robot sightings applied"
    );
}
