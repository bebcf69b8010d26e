//! The measurement Jacobians: the one place a sighting is linearised, for every update (dense
//! gating, the sparse stacked update, the iterated update, robot-to-robot sightings) and for
//! association (the gates and JCBB's joint compatibility).
//!
//! A landmark sighting by robot `r` has `H` non-zero in `r`'s 3 pose columns and the landmark's
//! 2 position columns, plus, with the signature as state, a third row that is 1 in the
//! landmark's signature column:
//!
//! ```text
//! H = ⎡ ∂h/∂x_r  ∂h/∂m  0 ⎤      Q = diag(σr², σφ², σs²)      ν = (z − h(μ), s − μ_s)
//!     ⎣   0        0    1 ⎦
//! ```
//!
//! with `∂h` at the current estimate or, for first-estimates Jacobians, at the landmark's first
//! estimate (and the robot's current pose), and `σr` at the predicted range. A robot-to-robot
//! sighting has `H` non-zero in both robots' pose columns (see [`super`]).
//!
//! With the observability-constrained linearisation each row of `H` (at the current estimate)
//! is then projected over its columns `C` so that it cannot see the world move:
//!
//! ```text
//! H_C ← H_C − H_C N_C (N_Cᵀ N_C)⁻¹ N_Cᵀ      N_C = ⎡ 1 0 −q_y ⎤ per position (anchor q)
//!                                                  ⎢ 0 1  q_x ⎥
//!                                                  ⎣ 0 0   1  ⎦ per heading
//! ```
//!
//! the nearest `H` (Frobenius) with `H N = 0` for both translations and the rotation about the
//! origin, at the anchors `predict` and `augment` keep.

use nalgebra::{DMatrix, DVector, Matrix2, Matrix2x3, Vector2};

use super::{EkfSlam, RobotSighting, UpdateError};
use crate::slam::config::{Linearization, SignatureMode};
use crate::slam::geometry::{wrap_angle, Pose2};
use crate::slam::layout::POSE_DIM;
use crate::slam::measurement::Observation;
use crate::slam::state::GaussianState;

/// Projects one row `h` of a Jacobian over `points` (each a position, then a heading when the
/// flag says so: a robot's `x, y, θ` or a landmark's `x, y`) onto the rows that do not see the
/// world's unobservable motions at the points' anchors: `h ← h − N (NᵀN)⁻¹ Nᵀ h` with `N`'s
/// columns the two translations (1 in every `x`, resp. `y`) and the rotation about the origin
/// (`−q_y`, `q_x` and 1 in every heading). The nearest row to `h` with `h N = 0`.
fn constrain_row(h: &mut [f64], points: &[(Vector2<f64>, bool)]) {
    let mut tx = [0.0; 6];
    let mut ty = [0.0; 6];
    let mut rot = [0.0; 6];
    let mut c = 0;
    for (q, heading) in points {
        (tx[c], ty[c]) = (1.0, 0.0);
        (tx[c + 1], ty[c + 1]) = (0.0, 1.0);
        (rot[c], rot[c + 1]) = (-q.y, q.x);
        c += 2;
        if *heading {
            rot[c] = 1.0;
            c += 1;
        }
    }
    debug_assert_eq!(c, h.len());
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    // The translations are orthogonal to each other; take them out of the rotation so the
    // three columns are orthogonal and the projection is a sum of three.
    let (nx, ny) = (dot(&tx[..c], &tx[..c]), dot(&ty[..c], &ty[..c]));
    let (rx, ry) = (dot(&rot[..c], &tx[..c]) / nx, dot(&rot[..c], &ty[..c]) / ny);
    for k in 0..c {
        rot[k] -= rx * tx[k] + ry * ty[k];
    }
    let nr = dot(&rot[..c], &rot[..c]);
    let (ax, ay, ar) = (
        dot(h, &tx[..c]) / nx,
        dot(h, &ty[..c]) / ny,
        dot(h, &rot[..c]) / nr,
    );
    for k in 0..c {
        h[k] -= ax * tx[k] + ay * ty[k] + ar * rot[k];
    }
}

/// One landmark sighting's measurement model, linearised.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Linearized {
    /// The predicted range and bearing `h(μ)`, at the estimate linearised at.
    pub(crate) z: Vector2<f64>,
    /// `∂h/∂x_r`.
    pub(crate) h_robot: Matrix2x3<f64>,
    /// `∂h/∂m`.
    pub(crate) h_landmark: Matrix2<f64>,
    /// The range-bearing noise `R` (diagonal), at the predicted range.
    pub(crate) noise: Matrix2<f64>,
    /// State index of the robot's `x`.
    robot: usize,
    /// State index of the landmark's `x`.
    landmark: usize,
    /// With the signature as state, its noise σs: the third row of `H`.
    signature: Option<f64>,
}

impl Linearized {
    /// Rows of `H`: 2, or 3 with the signature as state.
    pub(crate) fn dim(&self) -> usize {
        if self.signature.is_some() {
            3
        } else {
            2
        }
    }

    /// The range-bearing innovation `z − h`, bearing wrapped.
    pub(crate) fn innovation(&self, obs: &Observation) -> Vector2<f64> {
        Vector2::new(obs.range - self.z[0], wrap_angle(obs.bearing - self.z[1]))
    }

    /// The signature innovation `s − μ_s` (0 for a sighting without one).
    pub(crate) fn signature_innovation(&self, obs: &Observation, mean: &[f64]) -> f64 {
        let s = mean[self.landmark + 2];
        obs.signature.unwrap_or(s) - s
    }

    /// The rows of `H` as (state column, value) pairs.
    fn rows(&self) -> impl Iterator<Item = Vec<(usize, f64)>> + '_ {
        let (ro, o) = (self.robot, self.landmark);
        let planar = (0..2).map(move |r| {
            vec![
                (ro, self.h_robot[(r, 0)]),
                (ro + 1, self.h_robot[(r, 1)]),
                (ro + 2, self.h_robot[(r, 2)]),
                (o, self.h_landmark[(r, 0)]),
                (o + 1, self.h_landmark[(r, 1)]),
            ]
        });
        planar.chain(self.signature.map(|_| vec![(o + 2, 1.0)]))
    }

    /// `S = H P[C,C] Hᵀ + Q` from the small block of P over the robot and the landmark: O(1),
    /// no pass over P.
    pub(crate) fn covariance(&self, state: &GaussianState) -> DMatrix<f64> {
        let d = self.dim();
        let (ro, o) = (self.robot, self.landmark);
        let mut idx = vec![ro, ro + 1, ro + 2];
        idx.extend(o..o + d);
        let pb = state.block(&idx);
        // Column of the block of each state index H touches.
        let local = |c: usize| {
            if c < ro + POSE_DIM && c >= ro {
                c - ro
            } else {
                3 + c - o
            }
        };
        let mut h = DMatrix::<f64>::zeros(d, 3 + d);
        for (a, row) in self.rows().enumerate() {
            for (c, v) in row {
                h[(a, local(c))] = v;
            }
        }
        let mut q = DMatrix::<f64>::zeros(d, d);
        q[(0, 0)] = self.noise[(0, 0)];
        q[(1, 1)] = self.noise[(1, 1)];
        if let Some(std) = self.signature {
            q[(2, 2)] = std * std;
        }
        let s = &h * pb * h.transpose();
        (&s + s.transpose()) * 0.5 + q
    }
}

/// A stacked measurement for one EKF update: sparse rows of `H`, the innovation and the
/// diagonal noise, one entry per row.
#[derive(Debug, Default)]
pub(crate) struct Stacked {
    /// Per row, its non-zero (state column, value) pairs.
    pub(crate) rows: Vec<Vec<(usize, f64)>>,
    /// `ν`, one entry per row.
    pub(crate) nu: Vec<f64>,
    /// The noise variance of each row.
    pub(crate) q: Vec<f64>,
}

impl Stacked {
    /// An empty stack with room for `rows` rows, so a joint update of many sightings does not
    /// grow its buffers sighting by sighting.
    pub(crate) fn with_rows(rows: usize) -> Self {
        Self {
            rows: Vec::with_capacity(rows),
            nu: Vec::with_capacity(rows),
            q: Vec::with_capacity(rows),
        }
    }

    /// Appends a landmark sighting linearised as `lin` with range-bearing innovation `nu` and,
    /// with the signature as state, signature innovation `ds`.
    pub(crate) fn push(&mut self, lin: &Linearized, nu: Vector2<f64>, ds: f64) {
        self.rows.extend(lin.rows());
        self.nu.extend([nu[0], nu[1]]);
        self.q.extend([lin.noise[(0, 0)], lin.noise[(1, 1)]]);
        if let Some(std) = lin.signature {
            self.nu.push(ds);
            self.q.push(std * std);
        }
    }

    /// Appends robot `a`'s sighting of robot `b`: `H` over both poses' 3 columns.
    fn push_robot(&mut self, cols: [usize; 2], h: [Matrix2x3<f64>; 2], nu: Vector2<f64>) {
        for r in 0..2 {
            self.rows.push(
                (0..3)
                    .map(|c| (cols[0] + c, h[0][(r, c)]))
                    .chain((0..3).map(|c| (cols[1] + c, h[1][(r, c)])))
                    .collect(),
            );
        }
        self.nu.extend([nu[0], nu[1]]);
    }

    /// The innovation as a vector.
    pub(crate) fn nu(&self) -> DVector<f64> {
        DVector::from_column_slice(&self.nu)
    }

    /// The noise variances as a vector.
    pub(crate) fn q(&self) -> DVector<f64> {
        DVector::from_column_slice(&self.q)
    }
}

impl EkfSlam {
    /// Robot `r`'s sighting of landmark `slot` linearised at the current estimate. `None` when
    /// the landmark (or its first estimate) sits on the sensor.
    pub(crate) fn linearize(&self, r: usize, slot: usize) -> Option<Linearized> {
        self.linearize_at(r, slot, &self.robot_pose(r), &self.landmark_position(slot))
    }

    /// Robot `r`'s sighting of landmark `slot` linearised with the robot at `pose` and the
    /// landmark at `m`: `h` there, `∂h` there or, for first-estimates Jacobians, at the
    /// landmark's first estimate, and `R` at the range predicted there.
    pub(crate) fn linearize_at(
        &self,
        r: usize,
        slot: usize,
        pose: &Pose2,
        m: &Vector2<f64>,
    ) -> Option<Linearized> {
        let sensor = &self.robots[r].sensor;
        let pred = sensor.predict(pose, m)?;
        let jac = match (
            self.config.linearization,
            self.landmarks[slot].first_estimate,
        ) {
            (Linearization::FirstEstimate, Some([x, y])) => {
                sensor.predict(pose, &Vector2::new(x, y))?
            }
            _ => pred,
        };
        let (mut h_robot, mut h_landmark) = (jac.h_robot, jac.h_landmark);
        if let (Some(q), Some([x, y])) = (self.anchors.get(r), self.landmarks[slot].anchor) {
            let points = [(*q, true), (Vector2::new(x, y), false)];
            for row in 0..2 {
                let mut h = [
                    h_robot[(row, 0)],
                    h_robot[(row, 1)],
                    h_robot[(row, 2)],
                    h_landmark[(row, 0)],
                    h_landmark[(row, 1)],
                ];
                constrain_row(&mut h, &points);
                h_robot
                    .fixed_view_mut::<1, 3>(row, 0)
                    .copy_from_slice(&h[..3]);
                h_landmark
                    .fixed_view_mut::<1, 2>(row, 0)
                    .copy_from_slice(&h[3..]);
            }
        }
        Some(Linearized {
            z: pred.z,
            h_robot,
            h_landmark,
            noise: sensor.noise(pred.z[0]),
            robot: self.layout.robot(r),
            landmark: self.layout.landmark(slot),
            signature: match self.config.signature {
                SignatureMode::State { std } => Some(std),
                _ => None,
            },
        })
    }

    /// Where robot `b`'s marker is in the world and its derivative with respect to `θ_b`.
    fn marker(&self, b: usize) -> (Vector2<f64>, Vector2<f64>) {
        let p = self.robot_pose(b);
        let mu = self.robots[b].marker;
        let (s, c) = p.theta.sin_cos();
        let m = Vector2::new(p.x + mu.x * c - mu.y * s, p.y + mu.x * s + mu.y * c);
        let dm = Vector2::new(-mu.x * s - mu.y * c, mu.x * c - mu.y * s);
        (m, dm)
    }

    /// The sighting robot `a` would take of robot `b`'s marker: `(r, φ)`, `∂z/∂x_a`,
    /// `∂z/∂x_b`. `None` when the marker sits on `a`'s sensor.
    pub fn predict_robot_sighting(
        &self,
        a: usize,
        b: usize,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>, Matrix2x3<f64>)> {
        let (m, dm) = self.marker(b);
        let pred = self.robots[a].sensor.predict(&self.robot_pose(a), &m)?;
        let ht = pred.h_landmark * dm;
        let hl = pred.h_landmark;
        let h_b = Matrix2x3::new(hl[(0, 0)], hl[(0, 1)], ht[0], hl[(1, 0)], hl[(1, 1)], ht[1]);
        Some((pred.z, pred.h_robot, h_b))
    }

    /// Robot `a`'s sighting `s` of another robot as a stacked measurement.
    pub(crate) fn linearize_robot_sighting(&self, a: usize, s: &RobotSighting) -> Option<Stacked> {
        let (z, mut h_a, mut h_b) = self.predict_robot_sighting(a, s.robot)?;
        if let (Some(qa), Some(qb)) = (self.anchors.get(a), self.anchors.get(s.robot)) {
            let points = [(*qa, true), (*qb, true)];
            for row in 0..2 {
                let mut h = [0.0; 6];
                for c in 0..3 {
                    h[c] = h_a[(row, c)];
                    h[3 + c] = h_b[(row, c)];
                }
                constrain_row(&mut h, &points);
                for c in 0..3 {
                    h_a[(row, c)] = h[c];
                    h_b[(row, c)] = h[3 + c];
                }
            }
        }
        let cols = [self.layout.robot(a), self.layout.robot(s.robot)];
        let nu = Vector2::new(s.range - z[0], wrap_angle(s.bearing - z[1]));
        let noise = self.robots[a].sensor.noise(z[0]);
        let mut stack = Stacked::default();
        stack.push_robot(cols, [h_a, h_b], nu);
        stack.q.extend([noise[(0, 0)], noise[(1, 1)]]);
        Some(stack)
    }

    /// Innovation `ν` and its covariance `S = H P[C,C] Hᵀ + Q` for robot `r`'s sighting of
    /// `slot`, from the small block of P over the robot and that landmark: O(1), no pass over
    /// P. Used to gate before any O(n) work.
    pub fn innovation(
        &self,
        r: usize,
        slot: usize,
        obs: &Observation,
    ) -> Result<(DVector<f64>, DMatrix<f64>), UpdateError> {
        let lin = self.linearize(r, slot).ok_or(UpdateError::Degenerate)?;
        let e = lin.innovation(obs);
        let mut nu = DVector::<f64>::zeros(lin.dim());
        nu[0] = e[0];
        nu[1] = e[1];
        if lin.signature.is_some() {
            nu[2] = lin.signature_innovation(obs, self.state.mean());
        }
        Ok((nu, lin.covariance(&self.state)))
    }

    /// The NIS `νᵀ S⁻¹ ν` of robot `r`'s sighting of `slot` and its degrees of freedom, in
    /// O(1).
    pub fn nis(
        &self,
        r: usize,
        slot: usize,
        obs: &Observation,
    ) -> Result<(f64, usize), UpdateError> {
        let (nu, s) = self.innovation(r, slot, obs)?;
        let ch = s.cholesky().ok_or(UpdateError::NotPositiveDefinite)?;
        let nis = nu.dot(&ch.solve(&nu));
        if !nis.is_finite() {
            return Err(UpdateError::NotPositiveDefinite);
        }
        Ok((nis, nu.len()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slam::config::FilterConfig;
    use nalgebra::Matrix3;

    fn filter(config: FilterConfig) -> EkfSlam {
        let model = crate::slam::RobotModel::default();
        let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.1, 0.2, 0.01));
        let mut f = EkfSlam::new(config, &[(model, Pose2::new(1.0, 2.0, 0.3), cov)]);
        let obs = Observation {
            range: 4.0,
            bearing: 0.5,
            landmark: Some("a".into()),
            signature: Some(2.0),
        };
        f.add_landmark(0, Some("a".into()), &obs).expect("added");
        f
    }

    /// The dense `S` (gating) and the sparse rows (the update) are the same `H`: the rows'
    /// columns land where the dense block has them, with the signature row when it is state.
    #[test]
    fn dense_and_sparse_views_of_h_agree() {
        for signature in [SignatureMode::Ignore, SignatureMode::State { std: 0.3 }] {
            let f = filter(FilterConfig {
                signature,
                ..FilterConfig::default()
            });
            let lin = f.linearize(0, 0).expect("not degenerate");
            let s = lin.covariance(f.state());
            let mut stack = Stacked::default();
            stack.push(&lin, Vector2::zeros(), 0.0);
            let n = f.state().dim();
            let h = DMatrix::from_fn(stack.rows.len(), n, |r, c| {
                stack.rows[r].iter().find(|e| e.0 == c).map_or(0.0, |e| e.1)
            });
            let dense =
                &h * f.state().to_matrix() * h.transpose() + DMatrix::from_diagonal(&stack.q());
            assert_eq!(s.shape(), dense.shape());
            assert!((&s - &dense).abs().max() < 1e-12, "{signature:?}");
        }
    }

    /// With first-estimates Jacobians `H` is taken at the landmark's first estimate, while the
    /// predicted measurement stays at the current one.
    #[test]
    fn first_estimates_move_h_but_not_z() {
        let mut f = filter(FilterConfig {
            linearization: Linearization::FirstEstimate,
            ..FilterConfig::default()
        });
        let before = f.linearize(0, 0).expect("lin");
        let o = f.layout().landmark(0);
        f.state.mean_mut()[o] += 0.5;
        let after = f.linearize(0, 0).expect("lin");
        assert_eq!(before.h_landmark, after.h_landmark);
        assert_ne!(before.z, after.z);
    }

    /// The closed form is the dense projection `h − h N (NᵀN)⁻¹ Nᵀ` for both layouts (a
    /// robot and a landmark; two robots), and leaves a row blind to every column of `N`.
    #[test]
    fn constrain_row_is_the_dense_projection() {
        let layouts: [&[(Vector2<f64>, bool)]; 2] = [
            &[
                (Vector2::new(1.5, -2.0), true),
                (Vector2::new(4.0, 0.5), false),
            ],
            &[
                (Vector2::new(-3.0, 2.0), true),
                (Vector2::new(0.25, 7.0), true),
            ],
        ];
        for points in layouts {
            let k: usize = points.iter().map(|p| if p.1 { 3 } else { 2 }).sum();
            let mut n = DMatrix::<f64>::zeros(k, 3);
            let mut c = 0;
            for (q, heading) in points {
                n[(c, 0)] = 1.0;
                n[(c + 1, 1)] = 1.0;
                n[(c, 2)] = -q.y;
                n[(c + 1, 2)] = q.x;
                c += 2;
                if *heading {
                    n[(c, 2)] = 1.0;
                    c += 1;
                }
            }
            let h: Vec<f64> = (0..k).map(|i| (i as f64 * 0.7 - 1.3).sin()).collect();
            let mut projected = h.clone();
            constrain_row(&mut projected, points);
            let hd = DMatrix::from_row_slice(1, k, &h);
            let ntn = (n.transpose() * &n).try_inverse().expect("N has full rank");
            let dense = &hd - &hd * &n * ntn * n.transpose();
            for i in 0..k {
                assert!(
                    (projected[i] - dense[(0, i)]).abs() < 1e-12,
                    "{points:?} col {i}"
                );
            }
            let blind = DMatrix::from_row_slice(1, k, &projected) * &n;
            assert!(blind.abs().max() < 1e-12, "{points:?}: h N = {blind}");
        }
    }
}
