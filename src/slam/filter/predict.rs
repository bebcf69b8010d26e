//! Prediction: one robot moves, O(n) (see the equations in [`super`]).
//!
//! With odometry calibration the robot moves by the corrected control `u' = u + D c` of its
//! calibration block `c` (see [`Control::calibrated`]), and the prediction is linearised over
//! the pose and the block together: with `G = ∂g/∂x_r` and `G_c = ∂g/∂c = V D` at `u'`,
//!
//! ```text
//! F = [G  G_c]      [P_rr P_rc]  ←  F [P_rr P_rc] Fᵀ + [R  0      ]      P_r· ← G P_r· + G_c P_c·
//!     [0  I  ]      [P_cr P_cc]       [P_cr P_cc]      [0  Q_c·dt]
//! ```
//!
//! (the block's own rows against the rest do not change: it only walks).

use nalgebra::{Matrix6, Vector3, Vector6};

use super::EkfSlam;
use crate::slam::motion::{Control, MotionError};

impl EkfSlam {
    /// Prediction of robot `r` with one control: O(n), only its rows and columns move.
    pub fn predict(&mut self, r: usize, control: &Control) -> Result<(), MotionError> {
        if self.layout.calibration_dim() > 0 {
            return self.predict_calibrated(r, control);
        }
        let model = self.robots[r];
        let pose = self.robot_pose(r);
        let step = model.motion.step(&pose, control)?;
        let noise = model.motion.noise(&step, control, &model.motion_noise);
        let g = step.g;
        let n = self.state.dim();
        let o = self.layout.robot(r);
        // Validate, then mutate: every value written below is a sum of three products of a G
        // entry and a P entry, so with `G` finite it is finite when `|G|·max|P_x·|` is.
        let prr = self.robot_covariance(r);
        let prr_new = g * prr * g.transpose() + noise;
        let cross_max = (0..n)
            .filter(|i| !(o..o + 3).contains(i))
            .flat_map(|i| (o..o + 3).map(move |k| (i, k)))
            .map(|(i, k)| self.state.p(i, k).abs())
            .fold(0.0, f64::max);
        let g_sum = (0..3)
            .map(|k| g.row(k).iter().map(|v| v.abs()).sum::<f64>())
            .fold(0.0, f64::max);
        if !(step.pose.is_finite()
            && prr_new.iter().all(|v| v.is_finite())
            && (g_sum * cross_max).is_finite())
        {
            self.refused_non_finite = true;
            return Err(MotionError::NonFinite);
        }
        self.move_anchor(r, &step.g);
        {
            let m = self.state.mean_mut();
            m[o] = step.pose.x;
            m[o + 1] = step.pose.y;
            m[o + 2] = step.pose.theta;
        }
        // P_rr ← G P_rr Gᵀ + R (computed above)
        // P_xr ← P_xr Gᵀ: the rows below the robot's three columns are contiguous in the lower
        // triangle; those above (earlier robots) are read across their columns.
        let [c0, c1, c2] = self.state.pose_columns_mut(o, o + 3);
        for ((a, b), c) in c0.iter_mut().zip(c1.iter_mut()).zip(c2.iter_mut()) {
            let (x, y, t) = (*a, *b, *c);
            *a = g[(0, 0)] * x + g[(0, 1)] * y + g[(0, 2)] * t;
            *b = g[(1, 0)] * x + g[(1, 1)] * y + g[(1, 2)] * t;
            *c = g[(2, 0)] * x + g[(2, 1)] * y + g[(2, 2)] * t;
        }
        debug_assert!(o + 3 <= n);
        for i in 0..o {
            let (x, y, t) = (
                self.state.p(o, i),
                self.state.p(o + 1, i),
                self.state.p(o + 2, i),
            );
            for k in 0..3 {
                let v = g[(k, 0)] * x + g[(k, 1)] * y + g[(k, 2)] * t;
                self.state.set_sym(o + k, i, v);
            }
        }
        for i in 0..3 {
            for j in 0..3 {
                let v = 0.5 * (prr_new[(i, j)] + prr_new[(j, i)]);
                self.state.set_sym(o + i, o + j, v);
            }
        }
        Ok(())
    }

    /// Moves robot `r`'s anchor as `G = [I J·Δ; 0 1]` moves the unobservable rotation: by the
    /// `Δ` in `G` itself, so that `G N_k = N_{k+1}` holds exactly whatever point `G` was
    /// taken at.
    fn move_anchor(&mut self, r: usize, g: &nalgebra::Matrix3<f64>) {
        if let Some(q) = self.anchors.get_mut(r) {
            *q += nalgebra::Vector2::new(g[(1, 2)], -g[(0, 2)]);
        }
    }

    /// [`EkfSlam::predict`] with robot `r`'s calibration block (the module's equations): O(n).
    fn predict_calibrated(&mut self, r: usize, control: &Control) -> Result<(), MotionError> {
        let model = self.robots[r];
        let walk = self.config.calibration.map_or([0.0; 3], |c| c.random_walk);
        let (o, a) = (self.layout.robot(r), self.layout.calibration(r));
        let m = self.state.mean();
        let (u, d) = control.calibrated(&Vector3::new(m[a], m[a + 1], m[a + 2]));
        let step = model.motion.step(&self.robot_pose(r), &u)?;
        let noise = model.motion.noise(&step, &u, &model.motion_noise);
        let mut f = Matrix6::identity();
        f.fixed_view_mut::<3, 3>(0, 0).copy_from(&step.g);
        f.fixed_view_mut::<3, 3>(0, 3).copy_from(&(step.v * d));
        let mut q = Matrix6::zeros();
        q.fixed_view_mut::<3, 3>(0, 0).copy_from(&noise);
        for (k, w) in walk.iter().enumerate() {
            q[(3 + k, 3 + k)] = w * u.dt();
        }
        let idx = [o, o + 1, o + 2, a, a + 1, a + 2];
        let block = Matrix6::from_fn(|i, j| self.state.p(idx[i], idx[j]));
        let block = f * block * f.transpose() + q;
        let f_pose = f.fixed_rows::<3>(0).into_owned();
        let rows: Vec<(usize, Vector3<f64>)> = (0..self.state.dim())
            .filter(|i| !idx.contains(i))
            .map(|i| {
                let col = Vector6::from_fn(|j, _| self.state.p(idx[j], i));
                (i, f_pose * col)
            })
            .collect();
        // Validate, then mutate.
        if !(step.pose.is_finite()
            && block.iter().all(|v| v.is_finite())
            && rows.iter().all(|(_, v)| v.iter().all(|x| x.is_finite())))
        {
            self.refused_non_finite = true;
            return Err(MotionError::NonFinite);
        }
        self.move_anchor(r, &step.g);
        {
            let m = self.state.mean_mut();
            m[o] = step.pose.x;
            m[o + 1] = step.pose.y;
            m[o + 2] = step.pose.theta;
        }
        for (i, v) in rows {
            for k in 0..3 {
                self.state.set_sym(o + k, i, v[k]);
            }
        }
        for i in 0..6 {
            for j in 0..=i {
                let v = 0.5 * (block[(i, j)] + block[(j, i)]);
                self.state.set_sym(idx[i], idx[j], v);
            }
        }
        Ok(())
    }
}
