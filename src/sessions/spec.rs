//! What a session is created from. A [`SessionSpec`] that passed [`SessionSpec::validate`] can
//! build a filter that never sees a non-finite noise or a non-PSD covariance.

use nalgebra::Matrix3;

use crate::slam::{FilterConfig, Linearization, MotionModel, Pose2, SignatureMode, UpdateOrder};

/// Everything a session is created from, in domain types.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    /// A human label for dashboards; not unique.
    pub name: Option<String>,
    /// The estimator's fixed configuration.
    pub filter: FilterConfig,
    /// Where the robot starts.
    pub initial_pose: Pose2,
    /// How sure we are of that start (3×3 over x, y, θ).
    pub initial_covariance: Matrix3<f64>,
}

/// Why a spec cannot make a session.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SpecError {
    /// A scalar setting is out of its domain.
    #[error("{0}")]
    InvalidConfig(String),
    /// A covariance matrix is not symmetric positive semi-definite.
    #[error("{0}")]
    InvalidCovariance(String),
}

/// Longest accepted session name, so listings stay small.
pub const MAX_NAME_LEN: usize = 256;

fn config_err(msg: impl Into<String>) -> SpecError {
    SpecError::InvalidConfig(msg.into())
}

fn require(ok: bool, msg: &str) -> Result<(), SpecError> {
    if ok {
        Ok(())
    } else {
        Err(config_err(msg))
    }
}

/// Checks that `m` is finite, symmetric and positive semi-definite, with tolerances relative
/// to its largest entry (round-off in client-side products should not be refused).
pub fn check_psd(what: &str, m: &Matrix3<f64>) -> Result<(), SpecError> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(SpecError::InvalidCovariance(format!(
            "{what}: entries must be finite"
        )));
    }
    let scale = m.amax().max(f64::MIN_POSITIVE);
    if (m - m.transpose()).amax() > 1e-9 * scale {
        return Err(SpecError::InvalidCovariance(format!(
            "{what}: must be symmetric"
        )));
    }
    let sym = (m + m.transpose()) * 0.5;
    let min_eig = sym.symmetric_eigenvalues().min();
    if min_eig < -1e-12 * scale {
        return Err(SpecError::InvalidCovariance(format!(
            "{what}: must be positive semi-definite (smallest eigenvalue {min_eig:e})"
        )));
    }
    Ok(())
}

impl SessionSpec {
    /// Refuses settings the filter cannot work with; `max_landmarks_cap` is the server's bound.
    pub fn validate(&self, max_landmarks_cap: usize) -> Result<(), SpecError> {
        let f = &self.filter;
        if let Some(n) = &self.name {
            require(
                n.chars().count() <= MAX_NAME_LEN,
                "name: at most 256 characters",
            )?;
        }
        require(
            self.initial_pose.is_finite(),
            "initial_pose: must be finite",
        )?;
        check_psd("initial_covariance", &self.initial_covariance)?;
        check_psd("motion.pose_noise", &f.motion_noise.pose_noise)?;
        require(
            f.motion_noise
                .alphas
                .iter()
                .all(|a| a.is_finite() && *a >= 0.0),
            "motion.alphas: must be finite and non-negative",
        )?;
        if let MotionModel::Ackermann(g) = f.motion {
            require(
                g.wheelbase.is_finite() && g.wheelbase > 0.0,
                "motion.wheelbase: must be positive",
            )?;
            require(
                g.encoder_offset.is_finite(),
                "motion.encoder_offset: must be finite",
            )?;
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        require(
            positive(f.sensor.range_std),
            "sensor.range_std: must be positive",
        )?;
        require(
            f.sensor.range_std_per_m.is_finite() && f.sensor.range_std_per_m >= 0.0,
            "sensor.range_std_per_m: must be finite and non-negative",
        )?;
        require(
            positive(f.sensor.bearing_std),
            "sensor.bearing_std: must be positive",
        )?;
        require(f.sensor.offset.is_finite(), "sensor.offset: must be finite")?;
        require(
            !f.region.max_range.is_nan() && f.region.max_range > 0.0,
            "sensor.max_range: must be positive",
        )?;
        require(
            f.region.fov > 0.0 && f.region.fov <= std::f64::consts::TAU,
            "sensor.fov: must be in (0, 2π]",
        )?;
        if let SignatureMode::State { std } = f.signature {
            require(positive(std), "sensor.signature.std: must be positive")?;
        }
        require(
            !(f.update == UpdateOrder::Iterated && f.linearization == Linearization::FirstEstimate),
            "update: iterated relinearises at the updated estimate, which linearization \
             first_estimate forbids; choose one",
        )?;
        let a = &f.association;
        for (name, g) in [
            ("association.outlier_gate", a.outlier_gate),
            ("association.match_gate", a.match_gate),
            ("association.new_landmark_gate", a.new_landmark_gate),
        ] {
            require(
                g > 0.0 && g <= 1.0,
                &format!("{name}: a χ² probability in (0, 1]"),
            )?;
        }
        require(
            a.match_gate <= a.new_landmark_gate,
            "association.match_gate: must not exceed new_landmark_gate",
        )?;
        let l = &f.landmarks;
        require(l.confirm_after >= 1, "landmarks.confirm_after: at least 1")?;
        if l.max_landmarks > max_landmarks_cap {
            return Err(config_err(format!(
                "landmarks.max_landmarks: at most {max_landmarks_cap} on this server"
            )));
        }
        if let Some(p) = l.prune {
            require(
                [p.hit, p.miss, p.threshold, p.max]
                    .iter()
                    .all(|v| v.is_finite())
                    && p.hit > 0.0
                    && p.miss >= 0.0,
                "landmarks.prune: finite values, hit > 0 and miss ≥ 0",
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn psd_check_refuses_asymmetric_and_indefinite() {
        assert!(check_psd("m", &Matrix3::identity()).is_ok());
        assert!(check_psd("m", &Matrix3::zeros()).is_ok());
        let mut a = Matrix3::identity();
        a[(0, 1)] = 0.5;
        assert!(check_psd("m", &a).is_err());
        let b = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -0.1, 1.0));
        assert!(check_psd("m", &b).is_err());
    }
}
