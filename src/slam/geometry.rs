//! Planar poses and angle arithmetic.
//!
//! Frames follow the robotics convention: right-handed, x forward, y left, angles
//! counter-clockwise, every heading and bearing wrapped to (−π, π].

use std::f64::consts::PI;

/// Wraps an angle to (−π, π].
///
/// Bearings of landmarks behind the robot sit at ±π; the half-open interval makes the
/// representation unique so that innovations of +π−ε and −π+ε come out small, not ≈ 2π.
pub fn wrap_angle(a: f64) -> f64 {
    if a > -PI && a <= PI {
        return a;
    }
    let mut w = a.rem_euclid(2.0 * PI); // [0, 2π)
    if w > PI {
        w -= 2.0 * PI;
    }
    w
}

/// A planar pose: position in metres, heading in radians.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Pose2 {
    /// Position along the world x axis \[m\].
    pub x: f64,
    /// Position along the world y axis \[m\].
    pub y: f64,
    /// Heading, counter-clockwise from the world x axis, in (−π, π] \[rad\].
    pub theta: f64,
}

impl Pose2 {
    /// A pose from its three components; the heading is wrapped.
    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Self {
            x,
            y,
            theta: wrap_angle(theta),
        }
    }

    /// Composition `self ⊕ local`: the pose `local`, given in this pose's frame, in the world.
    pub fn compose(&self, local: &Pose2) -> Pose2 {
        let (s, c) = self.theta.sin_cos();
        Pose2::new(
            self.x + c * local.x - s * local.y,
            self.y + s * local.x + c * local.y,
            self.theta + local.theta,
        )
    }

    /// `self⁻¹ ⊕ other`: the pose `other` in this pose's frame.
    pub fn between(&self, other: &Pose2) -> Pose2 {
        let (s, c) = self.theta.sin_cos();
        let (dx, dy) = (other.x - self.x, other.y - self.y);
        Pose2::new(c * dx + s * dy, -s * dx + c * dy, other.theta - self.theta)
    }

    /// The point `p_in_local`, given in this pose's frame, in the world.
    pub fn transform_point(&self, px: f64, py: f64) -> (f64, f64) {
        let (s, c) = self.theta.sin_cos();
        (self.x + c * px - s * py, self.y + s * px + c * py)
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }
}

/// The confidence ellipse of a 2×2 position covariance: where the true position lies with
/// probability `confidence` under the Gaussian.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ellipse {
    /// The probability the ellipse holds (0.95).
    pub confidence: f64,
    /// `√(χ²₂(confidence) λ_max)` \[m\].
    pub semi_major: f64,
    /// `√(χ²₂(confidence) λ_min)` \[m\].
    pub semi_minor: f64,
    /// Angle of the major axis from world x \[rad\], in (−π/2, π/2].
    pub angle: f64,
}

impl Ellipse {
    /// The 95 % ellipse of `c`, from its closed-form eigen decomposition. Finite for every
    /// finite covariance (the filter keeps every covariance finite): no squared differences
    /// that could overflow, square roots of clamped values.
    pub fn of(c: &nalgebra::Matrix2<f64>) -> Self {
        let confidence = 0.95;
        let k = super::chi2::quantile(confidence, 2);
        let (a, b, d) = (c[(0, 0)], 0.5 * c[(0, 1)] + 0.5 * c[(1, 0)], c[(1, 1)]);
        let mid = 0.5 * a + 0.5 * d;
        let rad = (0.5 * a - 0.5 * d).hypot(b);
        let axis = |l: f64| k.sqrt() * l.max(0.0).sqrt();
        Self {
            confidence,
            semi_major: axis(mid + rad),
            semi_minor: axis(mid - rad),
            angle: 0.5 * b.atan2(0.5 * a - 0.5 * d),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_is_half_open_at_pi() {
        assert_eq!(wrap_angle(PI), PI);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-3.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert!((wrap_angle(7.0) - (7.0 - 2.0 * PI)).abs() < 1e-12);
        assert_eq!(wrap_angle(0.5), 0.5);
    }

    #[test]
    fn compose_then_transform_agree() {
        let a = Pose2::new(1.0, 2.0, 0.7);
        let b = Pose2::new(0.3, -0.4, 2.9);
        let ab = a.compose(&b);
        let (px, py) = a.transform_point(b.x, b.y);
        assert!((ab.x - px).abs() < 1e-12 && (ab.y - py).abs() < 1e-12);
        assert!((ab.theta - wrap_angle(3.6)).abs() < 1e-12);
        let back = a.between(&ab);
        assert!((back.x - b.x).abs() < 1e-12 && (back.y - b.y).abs() < 1e-12);
        assert!((back.theta - b.theta).abs() < 1e-12);
    }
}
