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
