//! Prediction: one robot moves, O(n) (see the equations in [`super`]).

use super::EkfSlam;
use crate::slam::motion::{Control, MotionError};

impl EkfSlam {
    /// Prediction of robot `r` with one control: O(n), only its rows and columns move.
    pub fn predict(&mut self, r: usize, control: &Control) -> Result<(), MotionError> {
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
}
