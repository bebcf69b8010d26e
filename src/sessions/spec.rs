//! What a session is created from. A [`SessionSpec`] that passed [`SessionSpec::validate`] can
//! build a filter that never sees a non-finite noise or a non-PSD covariance.

use nalgebra::Matrix3;

use crate::slam::{
    FilterConfig, Linearization, MotionModel, Pose2, RobotModel, SignatureMode, StateLayout,
    UpdateOrder, MAX_CLONE_SLOTS,
};

/// Everything a session is created from, in domain types.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    /// A human label for dashboards; not unique.
    pub name: Option<String>,
    /// The estimator's fixed configuration.
    pub filter: FilterConfig,
    /// How the robot moves and senses: the one robot's in a single-robot session; in a fleet,
    /// the model each robot takes where it gives none of its own ([`RobotSpec::model`]).
    pub robot: RobotModel,
    /// Where the robot starts.
    pub initial_pose: Pose2,
    /// How sure we are of that start (3×3 over x, y, θ).
    pub initial_covariance: Matrix3<f64>,
}

/// The robots of a multi-robot session and how their asynchronous posts are ordered. The
/// default (no robots) is a single-robot session: the spec's own pose and models, one implicit
/// robot, steps applied in arrival order exactly as before.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Fleet {
    /// The robots in state order; empty for a single-robot session.
    pub robots: Vec<RobotSpec>,
    /// The reorder window \[s\]: a step is held until the newest stamp seen is at least this
    /// much later than its own (or every robot has reported past it), then applied in stamp
    /// order. `0` applies each step on arrival, still refusing any older than the last applied.
    pub reorder_window: f64,
}

/// One named robot of a [`Fleet`].
#[derive(Debug, Clone, PartialEq)]
pub struct RobotSpec {
    /// Its name in paths and labels (`/robots/{name}/…`, `robot:{name}`).
    pub name: String,
    /// How it moves and senses, and where its marker is.
    pub model: RobotModel,
    /// Where it starts.
    pub initial_pose: Pose2,
    /// How sure we are of that start (3×3 over x, y, θ).
    pub initial_covariance: Matrix3<f64>,
}

/// Most robots a session may hold.
pub const MAX_ROBOTS: usize = 64;

impl Fleet {
    /// True for a session with named robots.
    pub fn is_multi(&self) -> bool {
        !self.robots.is_empty()
    }

    /// The index of a robot by name.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.robots.iter().position(|r| r.name == name)
    }

    /// Refuses robots the filter cannot work with.
    pub fn validate(&self) -> Result<(), SpecError> {
        require(
            (0.0..=bounds::SECONDS).contains(&self.reorder_window),
            "reorder_window: must be in [0, 1e6] s",
        )?;
        require(
            self.robots.len() <= MAX_ROBOTS,
            "robots: at most 64 per session",
        )?;
        for (i, r) in self.robots.iter().enumerate() {
            let valid = !r.name.is_empty()
                && r.name.len() <= 64
                && r.name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
            require(
                valid,
                "robots.name: 1 to 64 characters from A-Z a-z 0-9 - _ .",
            )?;
            if self.robots[..i].iter().any(|o| o.name == r.name) {
                return Err(config_err(format!("robots: {:?} appears twice", r.name)));
            }
            require(
                pose_within(&r.initial_pose),
                "robots.initial_pose: x, y and theta must be finite and at most 1e9 in magnitude",
            )?;
            require(
                r.model.marker.iter().all(|v| within(*v, bounds::MOUNT)),
                "robots.marker: must be at most 1e3 m in magnitude",
            )?;
            require(
                entries_within(&r.initial_covariance, bounds::INITIAL_COVARIANCE),
                "robots.initial_covariance: entries must be finite and at most 1e12 in magnitude",
            )?;
            check_psd("robots.initial_covariance", &r.initial_covariance)?;
            validate_model(&r.model).map_err(|e| match e {
                SpecError::InvalidConfig(m) => config_err(format!("robots[{}]: {m}", r.name)),
                SpecError::InvalidCovariance(m) => {
                    SpecError::InvalidCovariance(format!("robots[{}]: {m}", r.name))
                }
                other @ SpecError::Unsupported { .. } => other,
            })?;
        }
        Ok(())
    }
}

/// Why a spec cannot make a session.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[allow(missing_docs)] // a variant's fields are the values its message names
pub enum SpecError {
    /// A scalar setting is out of its domain.
    #[error("{0}")]
    InvalidConfig(String),
    /// A covariance matrix is not symmetric positive semi-definite.
    #[error("{0}")]
    InvalidCovariance(String),
    /// Valid settings that do not go together (a stable code per combination).
    #[error("{detail}")]
    Unsupported { code: &'static str, detail: String },
}

/// Longest accepted session name, so listings stay small.
pub const MAX_NAME_LEN: usize = 256;

/// The bounds of every numeric setting: far beyond any real robot, and tight enough that
/// nothing the filter computes from them and from bounded controls and sightings
/// ([`crate::slam::MAX_CONTROL`], [`crate::slam::MAX_MEASUREMENT`]) overflows in a step. A value
/// outside them is refused with `invalid_config` (or `invalid_covariance`) naming the field.
pub mod bounds {
    /// `initial_pose` (and a robot's) `x`, `y` \[m\] and `theta` \[rad\]: `|v| ≤` this.
    pub const POSE: f64 = 1e9;
    /// Entries of `initial_covariance` (and a robot's) [m², rad²]: `|v| ≤` this (σ ≤ 10⁶ m).
    pub const INITIAL_COVARIANCE: f64 = 1e12;
    /// Entries of `motion.pose_noise` [m²/s, rad²/s]: `|v| ≤` this.
    pub const POSE_NOISE: f64 = 1e6;
    /// Each of `motion.alphas`: `0 ≤ α ≤` this.
    pub const ALPHA: f64 = 1e3;
    /// `motion.wheelbase` \[m\]: in `[WHEELBASE_MIN, WHEELBASE_MAX]`.
    pub const WHEELBASE_MIN: f64 = 1e-3;
    /// See [`WHEELBASE_MIN`].
    pub const WHEELBASE_MAX: f64 = 1e3;
    /// `motion.encoder_offset`, `sensor.offset` x and y, a robot's `marker` \[m\]: `|v| ≤` this.
    pub const MOUNT: f64 = 1e3;
    /// `sensor.range_std` \[m\] and `sensor.bearing_std` \[rad\]: at least this.
    pub const STD_MIN: f64 = 1e-6;
    /// `sensor.range_std` \[m\]: at most this.
    pub const RANGE_STD_MAX: f64 = 1e4;
    /// `sensor.range_std_per_m` [m/m]: `0 ≤ v ≤` this.
    pub const RANGE_STD_PER_M_MAX: f64 = 10.0;
    /// `sensor.bearing_std` \[rad\]: at most this.
    pub const BEARING_STD_MAX: f64 = 10.0;
    /// `sensor.max_range` \[m\]: positive, at most this, or unlimited.
    pub const MAX_RANGE: f64 = 1e6;
    /// `sensor.signature.std`: in `[STD_MIN, SIGNATURE_STD_MAX]`.
    pub const SIGNATURE_STD_MAX: f64 = 1e6;
    /// `smoother.keyframe_every_s` \[s\] and `reorder_window` \[s\]: at most this.
    pub const SECONDS: f64 = 1e6;
    /// `landmarks.prune` hit, miss, threshold and max: `|v| ≤` this.
    pub const EVIDENCE: f64 = 1e6;
}

/// Whether `v` is finite and `|v| ≤ bound`.
fn within(v: f64, bound: f64) -> bool {
    v.abs() <= bound
}

/// Whether every entry of `m` is within `bound` (a NaN is not).
fn entries_within(m: &Matrix3<f64>, bound: f64) -> bool {
    m.iter().all(|v| within(*v, bound))
}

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
    /// Each robot's model, initial pose and covariance, in state order: a single-robot session
    /// is a fleet of one, its robot the spec's own.
    pub fn robot_starts(&self, fleet: &Fleet) -> Vec<(RobotModel, Pose2, Matrix3<f64>)> {
        if fleet.is_multi() {
            let starts = fleet.robots.iter();
            starts
                .map(|r| (r.model, r.initial_pose, r.initial_covariance))
                .collect()
        } else {
            vec![(self.robot, self.initial_pose, self.initial_covariance)]
        }
    }

    /// Each robot's model, in state order (see [`SessionSpec::robot_starts`]).
    pub fn robot_models(&self, fleet: &Fleet) -> Vec<RobotModel> {
        self.robot_starts(fleet).into_iter().map(|r| r.0).collect()
    }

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
            pose_within(&self.initial_pose),
            "initial_pose: x, y and theta must be finite and at most 1e9 in magnitude",
        )?;
        require(
            entries_within(&self.initial_covariance, bounds::INITIAL_COVARIANCE),
            "initial_covariance: entries must be finite and at most 1e12 in magnitude",
        )?;
        check_psd("initial_covariance", &self.initial_covariance)?;
        validate_model(&self.robot)?;
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if let SignatureMode::State { std } = f.signature {
            require(
                (bounds::STD_MIN..=bounds::SIGNATURE_STD_MAX).contains(&std),
                "sensor.signature.std: must be in [1e-6, 1e6]",
            )?;
        }
        require(
            !(f.update == UpdateOrder::Iterated && f.linearization == Linearization::FirstEstimate),
            "update: iterated relinearises at the updated estimate, which linearization \
             first_estimate forbids; choose one",
        )?;
        require(
            !(f.update == UpdateOrder::Iterated
                && f.linearization == Linearization::ObservabilityConstrained),
            "update: iterated takes Gauss-Newton steps on the true Jacobian, which linearization \
             observability_constrained replaces by its projection; choose one",
        )?;
        if let Some(c) = f.gate_consensus {
            require(
                f.update == UpdateOrder::Joint,
                "gate_consensus: weighs a scan's gate refusals together, which needs update: joint",
            )?;
            require(
                (2..=1000).contains(&c.landmarks)
                    && positive(c.window_s)
                    && c.window_s <= bounds::SECONDS,
                "gate_consensus: landmarks must be in [2, 1000] and window_s in (0, 1e6]",
            )?;
        }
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
        if let Some(sm) = f.smoother {
            require(
                positive(sm.keyframe_every)
                    && sm.keyframe_every <= bounds::SECONDS
                    && (1..=MAX_CLONE_SLOTS).contains(&sm.slots),
                "smoother: keyframe_every_s must be in (0, 1e6], and 1 to 256 keyframes kept",
            )?;
        }
        if let Some(c) = f.calibration {
            require(
                c.prior_std.iter().all(|v| (0.0..=1e3).contains(v))
                    && c.random_walk.iter().all(|v| (0.0..=1e3).contains(v)),
                "motion.calibration: prior_std and random_walk must each be in [0, 1e3]",
            )?;
        }
        if let Some(la) = f.local_area {
            require(
                positive(la.cell) && la.cell <= bounds::MAX_RANGE,
                "local_area: cell_m must be in (0, 1e6]",
            )?;
            require(
                la.margin
                    .is_none_or(|m| (0.0..=bounds::MAX_RANGE).contains(&m)),
                "local_area: margin_m must be in [0, 1e6]",
            )?;
        }
        if let Some(p) = l.prune {
            require(
                [p.hit, p.miss, p.threshold, p.max]
                    .iter()
                    .all(|v| within(*v, bounds::EVIDENCE))
                    && p.hit > 0.0
                    && p.miss >= 0.0,
                "landmarks.prune: values at most 1e6 in magnitude, hit > 0 and miss ≥ 0",
            )?;
        }
        Ok(())
    }
}

/// Refuses a session whose state would be larger than the server allows one robot with
/// `max_landmarks_cap` landmarks (of the session's kind: 2 or, with signatures as state, 3
/// components each): robots and keyframe clones count too, and the dense covariance is `8·D²`
/// bytes (64 robots keeping 256 keyframes each would be about 49,000 components, 19 GB, from a
/// single request).
pub fn validate_size(
    spec: &SessionSpec,
    fleet: &Fleet,
    max_landmarks_cap: usize,
) -> Result<(), SpecError> {
    let layout = StateLayout::new(&spec.filter, fleet.robots.len().max(1));
    let dim = layout.dim(spec.filter.landmarks.max_landmarks);
    let single = FilterConfig {
        smoother: None,
        ..spec.filter.clone()
    };
    let cap = StateLayout::new(&single, 1).dim(max_landmarks_cap);
    if dim > cap {
        return Err(config_err(format!(
            "the state would have {dim} components (robots × (3 + 3 × keyframes kept) + {} × \
             max_landmarks); at most {cap} on this server: fewer robots, keyframes or landmarks",
            layout.landmark_dim()
        )));
    }
    Ok(())
}

/// Refuses the local-area mode where it does not run (see
/// [`crate::slam::LocalAreaConfig::refusal`]): several robots, a smoother, tentative
/// initiation, association or pruning with an unlimited sensor range.
pub fn validate_local_area(spec: &SessionSpec, fleet: &Fleet) -> Result<(), SpecError> {
    match crate::slam::LocalAreaConfig::refusal(&spec.filter, &spec.robot_models(fleet)) {
        Some((code, detail)) => Err(SpecError::Unsupported {
            code,
            detail: detail.to_string(),
        }),
        None => Ok(()),
    }
}

/// The checks on a robot's motion and sensor (the session's, and each of a fleet's).
fn validate_model(f: &RobotModel) -> Result<(), SpecError> {
    require(
        entries_within(&f.motion_noise.pose_noise, bounds::POSE_NOISE),
        "motion.pose_noise: entries must be finite and at most 1e6 in magnitude",
    )?;
    check_psd("motion.pose_noise", &f.motion_noise.pose_noise)?;
    require(
        f.motion_noise
            .alphas
            .iter()
            .all(|a| (0.0..=bounds::ALPHA).contains(a)),
        "motion.alphas: each must be in [0, 1e3]",
    )?;
    if let MotionModel::Ackermann(g) = f.motion {
        require(
            (bounds::WHEELBASE_MIN..=bounds::WHEELBASE_MAX).contains(&g.wheelbase),
            "motion.wheelbase: must be in [1e-3, 1e3] m",
        )?;
        require(
            within(g.encoder_offset, bounds::MOUNT),
            "motion.encoder_offset: must be at most 1e3 m in magnitude",
        )?;
    }
    require(
        (bounds::STD_MIN..=bounds::RANGE_STD_MAX).contains(&f.sensor.range_std),
        "sensor.range_std: must be in [1e-6, 1e4] m",
    )?;
    require(
        (0.0..=bounds::RANGE_STD_PER_M_MAX).contains(&f.sensor.range_std_per_m),
        "sensor.range_std_per_m: must be in [0, 10]",
    )?;
    require(
        (bounds::STD_MIN..=bounds::BEARING_STD_MAX).contains(&f.sensor.bearing_std),
        "sensor.bearing_std: must be in [1e-6, 10] rad",
    )?;
    let o = &f.sensor.offset;
    require(
        within(o.x, bounds::MOUNT) && within(o.y, bounds::MOUNT) && within(o.theta, bounds::POSE),
        "sensor.offset: x and y must be at most 1e3 m in magnitude, theta finite",
    )?;
    require(
        f.region.max_range > 0.0
            && (f.region.max_range <= bounds::MAX_RANGE || f.region.max_range == f64::INFINITY),
        "sensor.max_range: must be in (0, 1e6] m, or unlimited",
    )?;
    require(
        f.region.fov > 0.0 && f.region.fov <= std::f64::consts::TAU,
        "sensor.fov: must be in (0, 2π]",
    )?;
    Ok(())
}

/// Whether a pose is finite and within [`bounds::POSE`].
fn pose_within(p: &Pose2) -> bool {
    [p.x, p.y, p.theta].iter().all(|v| within(*v, bounds::POSE))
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
