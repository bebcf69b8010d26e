//! The fixed-lag smoother (stochastic clones) against independent references:
//!
//! - a naive dense EKF over the augmented state, where a keyframe is the linear map
//!   `x ← J x` whose clone rows copy the pose (`J = [I; I]` on the pose) and `P ← J P Jᵀ`,
//!   with full-width Jacobians and the Joseph form: mean and covariance agree to 1e-9;
//! - the batch MAP (Gauss-Newton over every pose and landmark, finite-difference Jacobians) of
//!   a run with noise so small that the models are linear to within round-off: each clone in
//!   the window is the batch estimate of its pose given every sighting so far, which the
//!   filtered pose of that moment is not.

use crate::support;

use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Vector2};
use slamd::slam::*;
use support::TestRng;

/// A smoothing filter's configuration and its robot's model.
fn config(
    slots: usize,
    pose_q: f64,
    range_std: f64,
    bearing_std: f64,
) -> (FilterConfig, RobotModel) {
    let robot = RobotModel {
        motion_noise: MotionNoise {
            alphas: [0.0; 4],
            pose_noise: Matrix3::from_diagonal(&nalgebra::Vector3::new(pose_q, pose_q, pose_q)),
        },
        sensor: SensorModel {
            range_std,
            range_std_per_m: 0.0,
            bearing_std,
            offset: Pose2::new(0.2, 0.05, 0.03),
        },
        ..RobotModel::default()
    };
    let filter = FilterConfig {
        association: AssociationConfig {
            outlier_gate: 1.0,
            ..Default::default()
        },
        smoother: Some(SmootherConfig {
            keyframe_every: 1.0,
            slots,
            on_time: true,
        }),
        ..Default::default()
    };
    (filter, robot)
}

const LANDMARKS: [(f64, f64); 4] = [(4.0, 1.0), (2.0, 5.0), (-1.0, 3.0), (6.0, 4.0)];

/// A drive past the landmarks: per step a control and the sightings of it.
fn drive(steps: usize, seed: u64, z_noise: (f64, f64)) -> Vec<(Control, Vec<Observation>)> {
    let mut rng = TestRng::seeded(seed);
    let sensor = config(1, 0.0, 1.0, 1.0).1.sensor;
    let mut truth = Pose2::default();
    (0..steps)
        .map(|k| {
            let u = Control::Velocity {
                v: rng.range(0.5, 1.0),
                w: rng.range(-0.3, 0.4),
                dt: 0.5,
            };
            truth = MotionModel::Velocity.step(&truth, &u).unwrap().pose;
            let obs = LANDMARKS
                .iter()
                .enumerate()
                .filter(|(i, _)| (k + i) % 3 != 0)
                .map(|(i, &(x, y))| {
                    let z = sensor.predict(&truth, &Vector2::new(x, y)).unwrap().z;
                    Observation::known(
                        z[0] + z_noise.0 * rng.normal(),
                        z[1] + z_noise.1 * rng.normal(),
                        format!("L{i}"),
                    )
                })
                .collect();
            (u, obs)
        })
        .collect()
}

/// The dense reference: mean and full covariance over `[pose | clones | landmarks]`.
struct Dense {
    mu: DVector<f64>,
    p: DMatrix<f64>,
    names: Vec<String>,
    slots: usize,
}

impl Dense {
    fn pose(&self) -> Pose2 {
        Pose2::new(self.mu[0], self.mu[1], self.mu[2])
    }
    fn lm(&self, i: usize) -> usize {
        3 + 3 * self.slots + 2 * i
    }
    fn predict(&mut self, cfg: &RobotModel, u: &Control) {
        let n = self.mu.len();
        let step = cfg.motion.step(&self.pose(), u).unwrap();
        let q = cfg.motion.noise(&step, u, &cfg.motion_noise);
        let mut f = DMatrix::identity(n, n);
        f.view_mut((0, 0), (3, 3)).copy_from(&step.g);
        let mut r = DMatrix::zeros(n, n);
        r.view_mut((0, 0), (3, 3)).copy_from(&q);
        self.p = &f * &self.p * f.transpose() + r;
        self.mu[0] = step.pose.x;
        self.mu[1] = step.pose.y;
        self.mu[2] = step.pose.theta;
    }
    fn sight(&mut self, cfg: &RobotModel, o: &Observation) {
        let n = self.mu.len();
        let name = o.landmark.clone().unwrap();
        let qz = cfg.sensor.noise(o.range);
        match self.names.iter().position(|x| *x == name) {
            None => {
                let pl = cfg.sensor.place(&self.pose(), o.range, o.bearing);
                let mut g = DMatrix::zeros(2, n);
                g.view_mut((0, 0), (2, 3)).copy_from(&pl.g_robot);
                let gz = pl.g_z * qz * pl.g_z.transpose();
                let cross = &g * &self.p;
                let own = &cross * g.transpose() + DMatrix::from_fn(2, 2, |a, b| gz[(a, b)]);
                let mut p = DMatrix::zeros(n + 2, n + 2);
                p.view_mut((0, 0), (n, n)).copy_from(&self.p);
                p.view_mut((n, 0), (2, n)).copy_from(&cross);
                p.view_mut((0, n), (n, 2)).copy_from(&cross.transpose());
                p.view_mut((n, n), (2, 2)).copy_from(&own);
                self.p = p;
                self.mu = self.mu.clone().insert_rows(n, 2, 0.0);
                self.mu[n] = pl.m.x;
                self.mu[n + 1] = pl.m.y;
                self.names.push(name);
            }
            Some(i) => {
                let o_l = self.lm(i);
                let m = Vector2::new(self.mu[o_l], self.mu[o_l + 1]);
                let pr = cfg.sensor.predict(&self.pose(), &m).unwrap();
                let mut h = DMatrix::zeros(2, n);
                h.view_mut((0, 0), (2, 3)).copy_from(&pr.h_robot);
                h.view_mut((0, o_l), (2, 2)).copy_from(&pr.h_landmark);
                let nu =
                    DVector::from_vec(vec![o.range - pr.z[0], wrap_angle(o.bearing - pr.z[1])]);
                let q = DMatrix::from_fn(2, 2, |a, b| qz[(a, b)]);
                let s = &h * &self.p * h.transpose() + &q;
                let k = &self.p * h.transpose() * s.try_inverse().unwrap();
                self.mu += &k * nu;
                let ikh = DMatrix::identity(n, n) - &k * &h;
                self.p = &ikh * &self.p * ikh.transpose() + &k * q * k.transpose();
                for r in 0..=self.slots {
                    self.mu[3 * r + 2] = wrap_angle(self.mu[3 * r + 2]);
                }
            }
        }
    }
    /// `x ← J x`: slot `k`'s rows become copies of the pose's.
    fn clone_into(&mut self, k: usize) {
        let n = self.mu.len();
        let mut j = DMatrix::identity(n, n);
        let c = 3 + 3 * k;
        j.view_mut((c, c), (3, 3)).fill(0.0);
        j.view_mut((c, 0), (3, 3)).copy_from(&Matrix3::identity());
        self.mu = &j * &self.mu;
        self.p = &j * &self.p * j.transpose();
    }
}

#[test]
fn clones_match_a_dense_ekf_over_the_augmented_state() {
    let slots = 3;
    let (cfg, robot) = config(slots, 0.01, 0.2, 0.05);
    let p0 = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.01, 0.02, 0.005));
    let mut f = EkfSlam::new(cfg.clone(), &[(robot, Pose2::default(), p0)]);
    let n0 = 3 + 3 * slots;
    let mut d = Dense {
        mu: DVector::zeros(n0),
        p: DMatrix::from_fn(n0, n0, |a, b| p0[(a % 3, b % 3)]),
        names: Vec::new(),
        slots,
    };
    let (mut clock, mut last, mut next) = (0.0, 0.0, 1 % slots);
    let mut keyframes = 0;
    for (u, obs) in drive(24, 7, (0.05, 0.01)) {
        let rep = f.step(0, Some(&u), &obs, &[]).unwrap();
        d.predict(&robot, &u);
        for o in &obs {
            d.sight(&robot, o);
        }
        clock += u.dt();
        if clock - last >= 1.0 {
            d.clone_into(next);
            assert_eq!(rep.keyframe.map(|k| k.slot), Some(next));
            (last, next) = (clock, (next + 1) % slots);
            keyframes += 1;
        } else {
            assert!(rep.keyframe.is_none());
        }
        let (mu, p) = (f.state().mean(), f.state().to_matrix());
        assert_eq!(mu.len(), d.mu.len());
        for (i, (a, b)) in mu.iter().zip(d.mu.iter()).enumerate() {
            let e = a - b;
            let e = if i < n0 && i % 3 == 2 {
                wrap_angle(e)
            } else {
                e
            };
            assert!(e.abs() < 1e-9, "mean[{i}] differs by {e:e}");
        }
        let dp = (&p - &d.p).amax();
        assert!(dp < 1e-9, "covariance differs by {dp:e}");
    }
    assert!(keyframes > slots, "the ring was recycled");
    // The clones are real pose blocks: correlated with the landmarks, not copies of the pose.
    let oldest = f.clone_pose(0, f.clone_ring(0).unwrap().next);
    assert!((oldest.x - f.robot_pose(0).x).hypot(oldest.y - f.robot_pose(0).y) > 0.3);
}

/// The batch MAP over every pose and landmark: Gauss-Newton with finite-difference Jacobians.
fn batch(
    cfg: &RobotModel,
    p0: &Matrix3<f64>,
    run: &[(Control, Vec<Observation>)],
    init: &DVector<f64>,
) -> DVector<f64> {
    let t = run.len();
    let lm = |i: usize| 3 * (t + 1) + 2 * i;
    let pose = |x: &DVector<f64>, k: usize| Pose2::new(x[3 * k], x[3 * k + 1], x[3 * k + 2]);
    // Whitened residuals.
    let residual = |x: &DVector<f64>| -> DVector<f64> {
        let mut r = Vec::new();
        let l0 = p0.cholesky().unwrap().l().try_inverse().unwrap();
        let e0 = l0 * nalgebra::Vector3::new(x[0], x[1], x[2]);
        r.extend(e0.iter());
        for (k, (u, obs)) in run.iter().enumerate() {
            let pred = cfg.motion.step(&pose(x, k), u).unwrap();
            let q = cfg.motion.noise(&pred, u, &cfg.motion_noise);
            let lq = q.cholesky().unwrap().l().try_inverse().unwrap();
            let next = pose(x, k + 1);
            let e = nalgebra::Vector3::new(
                next.x - pred.pose.x,
                next.y - pred.pose.y,
                wrap_angle(next.theta - pred.pose.theta),
            );
            r.extend((lq * e).iter());
            for o in obs {
                let i: usize = o.landmark.as_ref().unwrap()[1..].parse().unwrap();
                let m = Vector2::new(x[lm(i)], x[lm(i) + 1]);
                let z = cfg.sensor.predict(&next, &m).unwrap().z;
                let n: Matrix2<f64> = cfg.sensor.noise(o.range);
                r.push((o.range - z[0]) / n[(0, 0)].sqrt());
                r.push(wrap_angle(o.bearing - z[1]) / n[(1, 1)].sqrt());
            }
        }
        DVector::from_vec(r)
    };
    let mut x = init.clone();
    for _ in 0..8 {
        let r = residual(&x);
        let mut jac = DMatrix::zeros(r.len(), x.len());
        for c in 0..x.len() {
            let h = 1e-7;
            let (mut a, mut b) = (x.clone(), x.clone());
            a[c] += h;
            b[c] -= h;
            jac.set_column(c, &((residual(&a) - residual(&b)) / (2.0 * h)));
        }
        let jt = jac.transpose();
        let dx = (&jt * &jac).cholesky().unwrap().solve(&(-(&jt * r)));
        x += dx;
    }
    x
}

#[test]
fn clones_in_the_window_are_the_batch_smoother_estimates() {
    // σ ~ 1e-5: corrections are of that size, linearisation errors of its square. Measured:
    // clones 3.6e-9 from the batch, the filtered poses of the same moments 3.5e-6 or more
    // (at σ ~ 1e-4: 3.6e-7 and 3.5e-5, the first shrinking as σ², the second as σ).
    let (slots, sr, sb, q) = (4, 2e-5, 1e-5, 1e-10);
    let (cfg, robot) = config(slots, q, sr, sb);
    let p0 = Matrix3::from_diagonal(&nalgebra::Vector3::new(1e-10, 1e-10, 1e-10));
    let run = drive(16, 11, (sr, sb));
    let mut f = EkfSlam::new(cfg.clone(), &[(robot, Pose2::default(), p0)]);
    let mut at_step = Vec::new();
    let mut filtered = Vec::new();
    let mut init = vec![0.0; 3];
    for (u, obs) in &run {
        let rep = f.step(0, Some(u), obs, &[]).unwrap();
        let p = f.robot_pose(0);
        init.extend([p.x, p.y, p.theta]);
        filtered.push(p);
        if let Some(k) = rep.keyframe {
            at_step.push((k.slot, filtered.len()));
        }
    }
    for slot in 0..f.landmarks().len() {
        let m = f.landmark_position(slot);
        init.extend([m.x, m.y]);
    }
    // The landmarks were created in name order L0..L3 (the first step sees L1, L2; the
    // second L0, L2, L3); the batch indexes them by name.
    let order: Vec<usize> = f
        .landmarks()
        .iter()
        .map(|l| l.id[1..].parse().unwrap())
        .collect();
    let t = run.len();
    let mut init_v = DVector::from_vec(init.clone());
    for (slot, &i) in order.iter().enumerate() {
        let m = f.landmark_position(slot);
        init_v[3 * (t + 1) + 2 * i] = m.x;
        init_v[3 * (t + 1) + 2 * i + 1] = m.y;
    }
    let x = batch(&robot, &p0, &run, &init_v);
    let mut checked = 0;
    let (mut worst_clone, mut best_filtered) = (0.0f64, f64::INFINITY);
    for slot in 0..slots {
        // The newest keyframe of this slot, and the step it was taken at.
        let Some(&(_, step)) = at_step.iter().rev().find(|k| k.0 == slot) else {
            continue;
        };
        let c = f.clone_pose(0, slot);
        let b = Pose2::new(x[3 * step], x[3 * step + 1], x[3 * step + 2]);
        let fp = filtered[step - 1];
        let e = (c.x - b.x).hypot(c.y - b.y) + wrap_angle(c.theta - b.theta).abs();
        let ef = (fp.x - b.x).hypot(fp.y - b.y) + wrap_angle(fp.theta - b.theta).abs();
        worst_clone = worst_clone.max(e);
        if step < t {
            best_filtered = best_filtered.min(ef);
        }
        checked += 1;
    }
    assert_eq!(checked, slots);
    // The live pose is the batch's last pose too.
    let live = f.robot_pose(0);
    let b = Pose2::new(x[3 * t], x[3 * t + 1], x[3 * t + 2]);
    assert!((live.x - b.x).hypot(live.y - b.y) < 1e-8);
    assert!(
        worst_clone < 1e-8,
        "a clone is {worst_clone:e} from the batch estimate"
    );
    assert!(
        best_filtered > 100.0 * worst_clone,
        "filtered poses ({best_filtered:e}) should differ from the batch more than the clones"
    );
}

/// Keyframes come every `keyframe_every` seconds of control time, counted in steps: ten steps
/// of 0.1 s are one second, although their floating-point sum is just under 1. Sessions stored
/// before this rule keep the strict clock they ran with (one step late here), so their logs
/// replay as they did.
#[test]
fn keyframes_come_on_time() {
    assert!((0..10).map(|_| 0.1).sum::<f64>() < 1.0, "the premise");
    let taken = |on_time: bool, dt: f64, steps: usize| -> Vec<usize> {
        let (mut cfg, robot) = config(4, 0.01, 0.2, 0.05);
        cfg.smoother = cfg.smoother.map(|s| SmootherConfig { on_time, ..s });
        let mut f = EkfSlam::new(
            cfg.clone(),
            &[(robot, Pose2::default(), Matrix3::identity() * 0.01)],
        );
        let u = Control::Velocity { v: 1.0, w: 0.1, dt };
        (1..=steps)
            .filter(|_| f.step(0, Some(&u), &[], &[]).unwrap().keyframe.is_some())
            .collect()
    };
    assert_eq!(taken(true, 0.1, 60), [10, 20, 30, 40, 50, 60]);
    assert_eq!(taken(false, 0.1, 25), [11, 21]);
    // Where the sum is exact both clocks agree.
    assert_eq!(taken(true, 0.25, 12), [4, 8, 12]);
    assert_eq!(taken(false, 0.25, 12), [4, 8, 12]);
    // A step longer than the spacing takes one keyframe, not several.
    assert_eq!(taken(true, 2.5, 3), [1, 2, 3]);
}
