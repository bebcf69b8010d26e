//! The range-bearing sensor: prediction, Jacobians and the inverse model.
//!
//! The sensor sits at `offset = (a, b, ψ)` in the robot frame. For robot pose `(x, y, θ)` the
//! sensor is at `s = (x + a cos θ − b sin θ, y + a sin θ + b cos θ)` looking along `θ + ψ`.
//! A landmark `m = (m_x, m_y)` is seen at
//!
//! ```text
//! δ = m − s,  q = δᵀδ,  r = √q,  φ = wrap(atan2(δ_y, δ_x) − θ − ψ)
//! ```
//!
//! with Jacobians (Thrun eq. 10.14 generalised to the mounting offset)
//!
//! ```text
//! ∂(r, φ)/∂m = [ δ_x/r   δ_y/r ; −δ_y/q  δ_x/q ]
//! ∂(r, φ)/∂(x, y) = −∂(r, φ)/∂m
//! ∂(r, φ)/∂θ = ∂(r, φ)/∂m · (−∂s/∂θ) − (0, 1),   ∂s/∂θ = (−a sin θ − b cos θ, a cos θ − b sin θ)
//! ```
//!
//! The inverse model places a landmark from a sighting: `m = s + r (cos(θ+ψ+φ), sin(θ+ψ+φ))`,
//! with Jacobians `G_r = ∂m/∂(x, y, θ)` and `G_z = ∂m/∂(r, φ)` used to initialise its covariance.

use nalgebra::{Matrix2, Matrix2x3, Vector2};
use serde::{Deserialize, Serialize};

use super::geometry::{wrap_angle, Pose2};

/// The sensor's noise and mounting.
///
/// The range noise may grow with range: `σr(r) = range_std + range_std_per_m · r` (cameras that
/// range by apparent size, stereo). Updates evaluate it at the predicted range, the inverse model
/// at the measured one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorModel {
    /// Range standard deviation σr \[m\] (at zero range when `range_std_per_m` is set).
    pub range_std: f64,
    /// Growth of σr with range [m/m]; `0` keeps σr constant.
    #[serde(default)]
    pub range_std_per_m: f64,
    /// Bearing standard deviation σφ \[rad\].
    pub bearing_std: f64,
    /// Pose of the sensor in the robot frame.
    pub offset: Pose2,
}

impl Default for SensorModel {
    fn default() -> Self {
        Self {
            range_std: 0.1,
            range_std_per_m: 0.0,
            bearing_std: 0.02,
            offset: Pose2::default(),
        }
    }
}

/// A predicted range-bearing measurement and its Jacobians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Predicted {
    /// `(r, φ)`, φ wrapped.
    pub z: Vector2<f64>,
    /// `∂z/∂(x, y, θ)`.
    pub h_robot: Matrix2x3<f64>,
    /// `∂z/∂(m_x, m_y)`.
    pub h_landmark: Matrix2<f64>,
}

/// A landmark placed by the inverse model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    /// The landmark position in the world.
    pub m: Vector2<f64>,
    /// `∂m/∂(x, y, θ)`.
    pub g_robot: Matrix2x3<f64>,
    /// `∂m/∂(r, φ)`.
    pub g_z: Matrix2<f64>,
}

/// Smallest squared sensor-landmark distance for which the bearing is defined \[m²\].
pub const MIN_RANGE_SQ: f64 = 1e-12;

impl SensorModel {
    /// Range σ at range `range` \[m\].
    pub fn range_std_at(&self, range: f64) -> f64 {
        if self.range_std_per_m == 0.0 {
            // Exactly the constant model's figure, bit for bit.
            self.range_std
        } else {
            self.range_std + self.range_std_per_m * range
        }
    }

    /// The measurement noise `diag(σr(r)², σφ²)` of a sighting at range `range`.
    pub fn noise(&self, range: f64) -> Matrix2<f64> {
        let sr = self.range_std_at(range);
        Matrix2::new(sr * sr, 0.0, 0.0, self.bearing_std * self.bearing_std)
    }

    fn sensor_position(&self, robot: &Pose2) -> (Vector2<f64>, Vector2<f64>) {
        let (st, ct) = robot.theta.sin_cos();
        let (a, b) = (self.offset.x, self.offset.y);
        let s = Vector2::new(robot.x + a * ct - b * st, robot.y + a * st + b * ct);
        let ds_dtheta = Vector2::new(-a * st - b * ct, a * ct - b * st);
        (s, ds_dtheta)
    }

    /// Predicts the sighting of landmark `m` from `robot`; `None` when the landmark sits on the
    /// sensor, where the bearing is undefined.
    pub fn predict(&self, robot: &Pose2, m: &Vector2<f64>) -> Option<Predicted> {
        let (s, ds) = self.sensor_position(robot);
        let d = m - s;
        let q = d.norm_squared();
        if q < MIN_RANGE_SQ {
            return None;
        }
        let r = q.sqrt();
        let z = Vector2::new(
            r,
            wrap_angle(d.y.atan2(d.x) - robot.theta - self.offset.theta),
        );
        let h_landmark = Matrix2::new(d.x / r, d.y / r, -d.y / q, d.x / q);
        let dz_dtheta = h_landmark * (-ds) - Vector2::new(0.0, 1.0);
        let h_robot = Matrix2x3::new(
            -h_landmark[(0, 0)],
            -h_landmark[(0, 1)],
            dz_dtheta[0],
            -h_landmark[(1, 0)],
            -h_landmark[(1, 1)],
            dz_dtheta[1],
        );
        Some(Predicted {
            z,
            h_robot,
            h_landmark,
        })
    }

    /// Places a landmark from a sighting `(r, φ)` taken at `robot`.
    pub fn place(&self, robot: &Pose2, range: f64, bearing: f64) -> Placed {
        let (s, ds) = self.sensor_position(robot);
        let ang = robot.theta + self.offset.theta + bearing;
        let (sa, ca) = ang.sin_cos();
        let m = Vector2::new(s.x + range * ca, s.y + range * sa);
        let g_robot = Matrix2x3::new(1.0, 0.0, ds.x - range * sa, 0.0, 1.0, ds.y + range * ca);
        let g_z = Matrix2::new(ca, -range * sa, sa, range * ca);
        Placed { m, g_robot, g_z }
    }

    /// Where the sensor is and which way it looks, in the world.
    pub fn sensor_pose(&self, robot: &Pose2) -> Pose2 {
        robot.compose(&self.offset)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn sensor() -> SensorModel {
        SensorModel {
            range_std: 0.1,
            range_std_per_m: 0.0,
            bearing_std: 0.01,
            offset: Pose2::new(0.4, -0.2, 0.3),
        }
    }

    #[test]
    fn prediction_jacobians_match_finite_differences() {
        let s = sensor();
        let robot = Pose2::new(1.0, 2.0, 0.5);
        let m = Vector2::new(4.0, -1.0);
        let p = s.predict(&robot, &m).unwrap();
        let h = 1e-6;
        for k in 0..3 {
            let mut a = [robot.x, robot.y, robot.theta];
            let mut b = a;
            a[k] += h;
            b[k] -= h;
            let za = s.predict(&Pose2::new(a[0], a[1], a[2]), &m).unwrap().z;
            let zb = s.predict(&Pose2::new(b[0], b[1], b[2]), &m).unwrap().z;
            assert_relative_eq!(
                p.h_robot[(0, k)],
                (za[0] - zb[0]) / (2.0 * h),
                epsilon = 1e-7
            );
            assert_relative_eq!(
                p.h_robot[(1, k)],
                wrap_angle(za[1] - zb[1]) / (2.0 * h),
                epsilon = 1e-7
            );
        }
        for k in 0..2 {
            let mut ma = m;
            let mut mb = m;
            ma[k] += h;
            mb[k] -= h;
            let za = s.predict(&robot, &ma).unwrap().z;
            let zb = s.predict(&robot, &mb).unwrap().z;
            assert_relative_eq!(
                p.h_landmark[(0, k)],
                (za[0] - zb[0]) / (2.0 * h),
                epsilon = 1e-7
            );
            assert_relative_eq!(
                p.h_landmark[(1, k)],
                wrap_angle(za[1] - zb[1]) / (2.0 * h),
                epsilon = 1e-7
            );
        }
    }

    #[test]
    fn inverse_jacobians_match_finite_differences() {
        let s = sensor();
        let robot = Pose2::new(-1.0, 0.5, 2.5);
        let (r, phi) = (3.0, -0.7);
        let p = s.place(&robot, r, phi);
        let h = 1e-6;
        for k in 0..3 {
            let mut a = [robot.x, robot.y, robot.theta];
            let mut b = a;
            a[k] += h;
            b[k] -= h;
            let ma = s.place(&Pose2::new(a[0], a[1], a[2]), r, phi).m;
            let mb = s.place(&Pose2::new(b[0], b[1], b[2]), r, phi).m;
            let col = (ma - mb) / (2.0 * h);
            assert_relative_eq!(p.g_robot.column(k).into_owned(), col, epsilon = 1e-7);
        }
        let col_r = (s.place(&robot, r + h, phi).m - s.place(&robot, r - h, phi).m) / (2.0 * h);
        let col_p = (s.place(&robot, r, phi + h).m - s.place(&robot, r, phi - h).m) / (2.0 * h);
        assert_relative_eq!(p.g_z.column(0).into_owned(), col_r, epsilon = 1e-7);
        assert_relative_eq!(p.g_z.column(1).into_owned(), col_p, epsilon = 1e-7);
    }

    #[test]
    fn place_then_predict_roundtrips() {
        let s = sensor();
        let robot = Pose2::new(2.0, -3.0, -2.9);
        let p = s.place(&robot, 5.0, 3.1);
        let z = s.predict(&robot, &p.m).unwrap().z;
        assert_relative_eq!(z[0], 5.0, epsilon = 1e-12);
        assert_relative_eq!(z[1], 3.1, epsilon = 1e-12);
    }

    #[test]
    fn landmark_behind_robot_has_bearing_near_pi() {
        let s = SensorModel::default();
        let robot = Pose2::new(0.0, 0.0, 0.0);
        let above = s.predict(&robot, &Vector2::new(-5.0, 1e-9)).unwrap().z[1];
        let below = s.predict(&robot, &Vector2::new(-5.0, -1e-9)).unwrap().z[1];
        assert!(above > std::f64::consts::PI - 1e-6 && below < -std::f64::consts::PI + 1e-6);
        assert!(wrap_angle(above - below).abs() < 1e-9);
    }

    #[test]
    fn range_noise_grows_linearly_and_constant_model_is_unchanged() {
        let mut s = sensor();
        assert_eq!(s.noise(7.0), s.noise(0.5));
        assert_eq!(s.noise(3.0)[(0, 0)].to_bits(), (0.1f64 * 0.1).to_bits());
        s.range_std_per_m = 0.05;
        assert_relative_eq!(s.noise(4.0)[(0, 0)], 0.3 * 0.3, epsilon = 1e-15);
        assert_relative_eq!(s.noise(4.0)[(1, 1)], 0.01 * 0.01, epsilon = 1e-15);
        assert_relative_eq!(s.range_std_at(0.0), 0.1);
    }

    #[test]
    fn landmark_on_sensor_is_refused() {
        let s = SensorModel::default();
        assert!(s
            .predict(&Pose2::default(), &Vector2::new(0.0, 0.0))
            .is_none());
    }
}

/// One range-bearing sighting as a client reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Range from the sensor \[m\], non-negative.
    pub range: f64,
    /// Bearing in the sensor frame \[rad\], counter-clockwise from its forward axis.
    pub bearing: f64,
    /// The landmark's name when correspondences are known; `None` asks the filter to associate.
    pub landmark: Option<String>,
    /// An optional signature (a label or a measured feature such as a trunk diameter).
    pub signature: Option<f64>,
}

impl Observation {
    /// A sighting of a named landmark.
    pub fn known(range: f64, bearing: f64, landmark: impl Into<String>) -> Self {
        Self {
            range,
            bearing,
            landmark: Some(landmark.into()),
            signature: None,
        }
    }

    /// A sighting whose landmark the filter must find.
    pub fn unknown(range: f64, bearing: f64) -> Self {
        Self {
            range,
            bearing,
            landmark: None,
            signature: None,
        }
    }
}
