//! The EKF-SLAM filter (Thrun, Burgard & Fox, Table 10.1), at O(n) per prediction and O(n²)
//! per update.
//!
//! **Prediction.** Only the robot block moves: with `G = ∂g/∂x_r` and motion noise `R`,
//!
//! ```text
//! μ_r ← g(μ_r, u)      P_rr ← G P_rr Gᵀ + R      P_rm ← G P_rm      (P_mm unchanged)
//! ```
//!
//! which touches 3 rows and 3 columns: O(n), never the book's full `F_xᵀ G F_x` product.
//!
//! **Update.** A stacked measurement of `k` components has a Jacobian `H` whose only non-zero
//! columns are the robot's and the seen landmarks' (`c` of them: 5 for one sighting). With
//! `C` those columns and `H_C` the compact `k × c` Jacobian:
//!
//! ```text
//! PHᵀ = P[:, C] H_Cᵀ                 (n × k, O(n·c·k))
//! S   = H_C PHᵀ[C, :] + Q = L Lᵀ     (k × k, Cholesky: refused unless positive definite)
//! W   = PHᵀ L⁻ᵀ                      (so K = W L⁻¹ and K S Kᵀ = W Wᵀ)
//! μ  ← μ + W (L⁻¹ ν)                  ν = z − h(μ), bearings wrapped
//! P  ← P − W Wᵀ                      (one rank-k pass over P: O(n²·k))
//! ```
//!
//! The NIS `νᵀ S⁻¹ ν = |L⁻¹ ν|²` comes for free and is reported for every sighting.
//!
//! **Several robots.** The state is `[pose_0 … pose_{R−1} | landmarks]`, 3 components per pose
//! and every cross-covariance kept. Robot `r`'s prediction touches its own 3 rows and columns
//! (O(n), as above, with the rows of the poses before it read across the lower triangle); its
//! sightings have `H` non-zero in its 3 columns and the landmark's, so the same sparse-row update
//! serves every robot. A robot-to-robot sighting by `a` of the marker `μ` on `b`
//! (`m_b = p_b + R(θ_b) μ`) is a landmark sighting of `m_b`:
//!
//! ```text
//! z = h(x_a, m_b)      H_a = ∂h/∂x_a      H_b = [∂h/∂m · I₂ | ∂h/∂m · ∂m_b/∂θ_b]
//! ∂m_b/∂θ_b = (−μ_x sin θ_b − μ_y cos θ_b,  μ_x cos θ_b − μ_y sin θ_b)
//! ```
//!
//! so it updates both poses (6 columns of H) and, through P, everything correlated with them.
//!
//! **Options.** `UpdateOrder::Iterated` repeats the linearisation of one sighting at the
//! updated robot and landmark estimate (Gauss-Newton on the 5×5 block, see
//! `prepare_iterated`) before the one O(n²) downdate; `Linearization::FirstEstimate` takes each
//! landmark's Jacobian at the position it was initialised at; the sensor's σr may grow with the
//! predicted range.
//!
//! **New landmarks** come from the inverse sensor model `m = f(μ_r, z)` with Jacobians `G_r`,
//! `G_z`: `P_mm = G_r P_rr G_rᵀ + G_z Q G_zᵀ`, `P_m· = G_r P_r·`. The initialising sighting is not
//! used again as an update.

use std::collections::HashMap;

use nalgebra::{DMatrix, DVector, Matrix2, Matrix2x3, Matrix3, Vector2, Vector5};
use serde::{Deserialize, Serialize};

use super::chi2;
use super::config::{
    AssociationMode, FilterConfig, Linearization, RobotModel, SignatureMode, UpdateOrder,
    IEKF_MAX_ITERATIONS, IEKF_TOLERANCE, KEYFRAME_TOLERANCE,
};
use super::geometry::{wrap_angle, Pose2};
use super::measurement::{Observation, Predicted};
use super::motion::{Control, MotionError};
use super::state::GaussianState;

/// Largest magnitude accepted for a sighting's range, bearing or signature: far beyond any
/// sensor, and small enough that its square cannot overflow.
pub const MAX_MEASUREMENT: f64 = 1e6;

/// Largest magnitude of a mean or covariance entry below which a batch is applied without a
/// trial run (see [`EkfSlam::may_overflow`]): 150 orders of magnitude short of overflow.
pub const SAFE_MAGNITUDE: f64 = 1e150;

/// A control component times `max(dt, 1)`, or a `dt` [s], above which a batch gets a trial run
/// (see [`EkfSlam::may_overflow`]): no robot moves a kilometre or a kiloradian in one step.
pub const SAFE_CONTROL: f64 = 1e3;

/// Longest landmark name, in characters (Unicode scalar values, as session names are
/// counted): at most 512 bytes of UTF-8.
pub const MAX_LANDMARK_NAME_CHARS: usize = 128;

/// Whether `name` may name a landmark: 1 to [`MAX_LANDMARK_NAME_CHARS`] characters.
pub fn is_valid_landmark_name(name: &str) -> bool {
    !name.is_empty() && name.chars().count() <= MAX_LANDMARK_NAME_CHARS
}

/// A landmark in the state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Landmark {
    /// The client's name for it, or one the filter assigned (`"L<k>"` in unknown modes).
    pub id: String,
    /// Sightings that updated or created it.
    pub observations: u64,
    /// Evidence counter for pruning.
    pub evidence: f64,
    /// Its label when signatures are labels.
    pub label: Option<f64>,
    /// The position it was initialised at, where first-estimates Jacobians linearise its
    /// sightings; `None` in state restored from before it was kept.
    #[serde(default)]
    pub first_estimate: Option<[f64; 2]>,
}

/// What happened to one sighting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum SightingStatus {
    /// It updated an existing landmark.
    Updated,
    /// It created a landmark in the state.
    Created,
    /// It is held as (or added to) a provisional feature outside the state.
    Provisional,
    /// It was refused; see the reason.
    Rejected,
    /// It lay between the match and new-landmark gates of some landmark and was dropped.
    Ambiguous,
}

/// Why a sighting was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RejectReason {
    /// Its NIS exceeded the outlier gate.
    OutlierGate,
    /// The innovation covariance was not positive definite (numerical breakdown).
    NotPositiveDefinite,
    /// The landmark estimate sits on the sensor, where the bearing is undefined.
    Degenerate,
    /// Its label differs from the landmark's.
    SignatureMismatch,
    /// The state already holds `max_landmarks`.
    MapFull,
    /// With status `Ambiguous`: the step's association work budget ran out before this
    /// sighting was decided (see [`super::association`]), so it neither updated nor created
    /// a landmark.
    AssociationBudget,
}

/// The per-sighting result reported back to clients.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SightingOutcome {
    /// What happened.
    pub status: SightingStatus,
    /// The landmark it was applied to or created, if any.
    pub landmark: Option<String>,
    /// Its NIS against the landmark it was tested with, if any.
    pub nis: Option<f64>,
    /// Why it was refused, for `Rejected`; for `Ambiguous`, `AssociationBudget` when the
    /// work budget left it undecided.
    pub reason: Option<RejectReason>,
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// One outcome per sighting, in input order.
    pub outcomes: Vec<SightingOutcome>,
    /// One outcome per robot-to-robot sighting, in input order (applied after the landmarks).
    pub robot_outcomes: Vec<SightingOutcome>,
    /// NIS of the stacked update in joint mode (with its degrees of freedom).
    pub joint_nis: Option<(f64, usize)>,
    /// Landmarks removed by pruning during this step.
    pub pruned: Vec<String>,
    /// The keyframe this step's pose was cloned into, with a smoother.
    pub keyframe: Option<KeyframeTaken>,
    /// An operation of the step (its prediction, a landmark's creation) was refused because
    /// it would have made the state non-finite: the state is as before that operation, never
    /// non-finite, but the step is not what the client asked for (see
    /// [`EkfSlam::may_overflow`]).
    pub non_finite: bool,
}

/// A step's pose cloned into a keyframe slot (see [`super::SmootherConfig`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeTaken {
    /// The slot, `0..slots`, of the stepping robot.
    pub slot: usize,
    /// The final estimate of the keyframe that slot held before (marginalised now); `None` when
    /// the slot held no keyframe yet.
    pub retired: Option<Pose2>,
}

/// One robot's ring of keyframe slots: which slot is oldest and when the next keyframe is due.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct CloneRing {
    /// Control time since the start: the sum of the robot's controls' `dt` [s].
    pub clock: f64,
    /// `clock` at the newest keyframe.
    pub last: f64,
    /// The slot the next keyframe goes to: the oldest one once all are filled.
    pub next: usize,
    /// Slots holding a keyframe. Slot 0 holds the initial pose; the others start as copies of
    /// it that stand for no keyframe.
    pub filled: usize,
}

/// Input that cannot be applied; nothing was changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    /// The control is malformed or of the wrong kind.
    #[error(transparent)]
    Motion(#[from] MotionError),
    /// A sighting component is NaN or infinite.
    #[error("sighting {index}: range, bearing and signature must be finite")]
    NonFinite { index: usize },
    /// A sighting's range, bearing or signature exceeds [`MAX_MEASUREMENT`].
    #[error("sighting {index}: range, bearing and signature must be at most {MAX_MEASUREMENT:e} in magnitude")]
    OutOfRange { index: usize },
    /// A sighting has a negative or zero range.
    #[error("sighting {index}: range must be positive (got {range})")]
    NonPositiveRange { index: usize, range: f64 },
    /// In known mode every sighting must name its landmark.
    #[error("sighting {index}: known-correspondence sessions need a landmark name")]
    MissingLandmark { index: usize },
    /// A landmark name is empty or too long.
    #[error("sighting {index}: landmark names must be 1 to 128 characters")]
    BadLandmarkName { index: usize },
    /// With signatures as state, every sighting needs one.
    #[error("sighting {index}: this session estimates signatures, so each sighting needs one")]
    MissingSignature { index: usize },
    /// A robot-to-robot sighting names a robot the filter does not have, or the observer.
    #[error("robot sighting {index}: robot {robot} is not another robot of this filter")]
    BadRobot { index: usize, robot: usize },
    /// The batch would create more landmarks than the session allows.
    #[error("the map would hold {would} landmarks; the limit is {limit}")]
    TooManyLandmarks { would: usize, limit: usize },
}

/// A typed refusal of one update; the state is untouched.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum UpdateError {
    /// `S` failed its Cholesky factorisation.
    #[error("innovation covariance is not positive definite")]
    NotPositiveDefinite,
    /// A landmark estimate coincides with the sensor.
    #[error("landmark estimate coincides with the sensor")]
    Degenerate,
}

/// A range-bearing sighting of another robot's marker (see [`RobotModel::marker`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotSighting {
    /// The robot seen (its index in the filter).
    pub robot: usize,
    /// Range from the observer's sensor [m].
    pub range: f64,
    /// Bearing in the observer's sensor frame [rad].
    pub bearing: f64,
}

/// Running counters over the filter's life.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FilterStats {
    /// Steps applied.
    pub steps: u64,
    /// Sightings that updated a landmark.
    pub updates: u64,
    /// Landmarks created in the state.
    pub created: u64,
    /// Sightings held provisional.
    pub provisional: u64,
    /// Sightings rejected, any reason.
    pub rejected: u64,
    /// Of those, by the outlier gate.
    pub rejected_outlier: u64,
    /// Sightings dropped as ambiguous.
    pub ambiguous: u64,
    /// Landmarks removed by pruning.
    pub pruned: u64,
    /// Validated controls whose prediction overflowed and was skipped.
    pub refused_controls: u64,
    /// Sum of the NIS of applied sightings.
    pub nis_sum: f64,
    /// Number of NIS values in `nis_sum`.
    pub nis_count: u64,
}

/// A single stacked update, computed but not yet applied.
pub(crate) struct Prepared {
    /// `W = PHᵀ L⁻ᵀ`, `n × k`, column-major.
    w: DMatrix<f64>,
    /// `L⁻¹ ν`.
    white: DVector<f64>,
    /// `νᵀ S⁻¹ ν`.
    pub(crate) nis: f64,
    /// Measurement dimension `k`.
    pub(crate) dof: usize,
}

/// One sighting's linearisation: the innovation `ν`, the compact Jacobian over the robot and
/// the landmark, and the measurement noise.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Linearized {
    nu: Vector2<f64>,
    h_robot: Matrix2x3<f64>,
    h_landmark: Matrix2<f64>,
    r: Matrix2<f64>,
}

/// One sighting matched to landmark slot `slot`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Matched<'a> {
    pub(crate) slot: usize,
    pub(crate) obs: &'a Observation,
}

/// The EKF-SLAM filter of one or more robots and their shared map.
#[derive(Debug, Clone)]
pub struct EkfSlam {
    /// Fixed at creation. Its motion and sensor are robot 0's in a filter made by
    /// [`EkfSlam::new`]; each robot's own are in `robots`.
    config: FilterConfig,
    /// Per robot, in state order: how it moves and senses.
    robots: Vec<RobotModel>,
    /// Mean and covariance: the robots' poses (3 each), then landmarks in `landmarks` order.
    state: GaussianState,
    /// Landmark metadata, parallel to the state's landmark blocks.
    landmarks: Vec<Landmark>,
    /// Name → slot in `landmarks`.
    index: HashMap<String, usize>,
    /// Counter behind assigned names, so names are never reused after pruning.
    next_auto_id: u64,
    /// Features seen but not yet in the state.
    provisional: Vec<super::landmarks::Provisional>,
    /// Per robot, its keyframe ring; empty without a smoother.
    clones: Vec<CloneRing>,

    /// Lifetime counters.
    stats: FilterStats,
    /// `χ²⁻¹(outlier_gate, k)` cached per `k` ≤ 3.
    outlier_threshold: [f64; 4],
    /// Set when an operation was refused because its result would not have been finite;
    /// cleared at the start of each step (see [`StepReport::non_finite`]).
    refused_non_finite: bool,
}

impl EkfSlam {
    /// A filter at `pose` with pose covariance `pose_cov` and an empty map.
    pub fn new(config: FilterConfig, pose: Pose2, pose_cov: Matrix3<f64>) -> Self {
        let model = config.robot_model();
        Self::with_robots(config, &[(model, pose, pose_cov)])
    }

    /// A filter of several robots, each with its model, initial pose and pose covariance (the
    /// robots start uncorrelated), and an empty map. `robots` must not be empty.
    pub fn with_robots(config: FilterConfig, robots: &[(RobotModel, Pose2, Matrix3<f64>)]) -> Self {
        assert!(!robots.is_empty(), "a filter needs a robot");
        let nr = robots.len();
        let slots = config.clone_slots();
        let n = 3 * nr * (1 + slots);
        let mut p = DMatrix::zeros(n, n);
        let mut mean = Vec::with_capacity(n);
        for (r, (_, pose, cov)) in robots.iter().enumerate() {
            mean.extend([pose.x, pose.y, pose.theta]);
            p.view_mut((3 * r, 3 * r), (3, 3)).copy_from(cov);
        }
        // Every clone starts as an exact copy of its robot's initial pose (J = [I; I]).
        for (r, (_, pose, cov)) in robots.iter().enumerate() {
            for k in 0..slots {
                mean.extend([pose.x, pose.y, pose.theta]);
                let c = 3 * nr + 3 * (r * slots + k);
                for (a, b) in [(c, 3 * r), (3 * r, c)] {
                    p.view_mut((a, b), (3, 3)).copy_from(cov);
                }
                for k2 in 0..slots {
                    let c2 = 3 * nr + 3 * (r * slots + k2);
                    p.view_mut((c, c2), (3, 3)).copy_from(cov);
                }
            }
        }
        let ring = CloneRing {
            next: 1 % slots.max(1),
            filled: 1,
            ..CloneRing::default()
        };
        let clones = if slots > 0 {
            vec![ring; nr]
        } else {
            Vec::new()
        };
        let state = GaussianState::new(mean, &p);
        let g = config.association.outlier_gate;
        let outlier_threshold = [
            0.0,
            chi2::quantile(g, 1),
            chi2::quantile(g, 2),
            chi2::quantile(g, 3),
        ];
        Self {
            config,
            robots: robots.iter().map(|r| r.0).collect(),
            state,
            landmarks: Vec::new(),
            index: HashMap::new(),
            next_auto_id: 0,
            provisional: Vec::new(),
            clones,
            stats: FilterStats::default(),
            outlier_threshold,
            refused_non_finite: false,
        }
    }

    /// Whether applying steps (robot, control) to this state could come anywhere near a
    /// non-finite number: a state entry above [`SAFE_MAGNITUDE`] or a control above
    /// [`SAFE_CONTROL`]. O(n). Below both, with the configuration bounds of
    /// [`crate::sessions::spec`], a batch of any allowed length grows the covariance
    /// polynomially, by far less than the 150 orders of magnitude left; the session applies
    /// such a batch directly, and gives any other one a trial run on a copy first, so that a
    /// batch that would overflow is refused whole. Each operation also checks its own result
    /// before writing it, so even a wrong guess here never leaves a non-finite state.
    pub fn may_overflow<'a>(
        &self,
        controls: impl IntoIterator<Item = Option<&'a Control>>,
    ) -> bool {
        // Written as "not within" so that a NaN counts as big.
        let within = |v: f64, bound: f64| v.abs() <= bound;
        let st = &self.state;
        if st.mean().iter().any(|v| !within(*v, SAFE_MAGNITUDE))
            || (0..st.dim()).any(|i| !within(st.p(i, i), SAFE_MAGNITUDE))
        {
            return true;
        }
        controls.into_iter().flatten().any(|c| {
            let dt = c.dt();
            !within(dt, SAFE_CONTROL)
                || c.as_vector()
                    .iter()
                    .any(|u| !within(u * dt.max(1.0), SAFE_CONTROL))
        })
    }

    /// The configuration.
    pub fn config(&self) -> &FilterConfig {
        &self.config
    }

    /// The current pose estimate of robot 0 (the only one of a single-robot filter).
    pub fn pose(&self) -> Pose2 {
        self.robot_pose(0)
    }

    /// The 3×3 pose covariance of robot 0.
    pub fn pose_covariance(&self) -> Matrix3<f64> {
        self.robot_covariance(0)
    }

    /// Number of robots.
    pub fn robot_count(&self) -> usize {
        self.robots.len()
    }

    /// Robot `r`'s model.
    pub fn robot_model(&self, r: usize) -> &RobotModel {
        &self.robots[r]
    }

    /// The robots' models, in state order.
    pub fn robot_models(&self) -> &[RobotModel] {
        &self.robots
    }

    /// State index of robot `r`'s `x` (then `y`, `θ`).
    #[inline]
    pub fn robot_offset(&self, r: usize) -> usize {
        3 * r
    }

    /// Robot `r`'s pose estimate.
    pub fn robot_pose(&self, r: usize) -> Pose2 {
        let o = self.robot_offset(r);
        let m = self.state.mean();
        Pose2 {
            x: m[o],
            y: m[o + 1],
            theta: m[o + 2],
        }
    }

    /// Robot `r`'s 3×3 pose covariance.
    pub fn robot_covariance(&self, r: usize) -> Matrix3<f64> {
        let o = self.robot_offset(r);
        Matrix3::from_fn(|i, j| self.state.p(o + i, o + j))
    }

    /// The full state (mean and covariance views).
    pub fn state(&self) -> &GaussianState {
        &self.state
    }

    /// Replaces the mean and covariance, keeping the landmark registry: the dimension must
    /// match. For restoring snapshots and for tests against reference implementations.
    pub fn replace_state(&mut self, state: GaussianState) {
        assert_eq!(
            state.dim(),
            self.state.dim(),
            "state dimension must not change"
        );
        self.state = state;
    }

    /// Changes the update order (it does not affect the state, only how later steps update).
    pub fn set_update_order(&mut self, update: UpdateOrder) {
        self.config.update = update;
    }

    /// Landmarks in state order.
    pub fn landmarks(&self) -> &[Landmark] {
        &self.landmarks
    }

    /// Lifetime counters.
    pub fn stats(&self) -> &FilterStats {
        &self.stats
    }

    /// The slot of a landmark by name.
    pub fn slot(&self, id: &str) -> Option<usize> {
        self.index.get(id).copied()
    }

    /// State index of the first component of landmark `slot`.
    #[inline]
    pub fn landmark_offset(&self, slot: usize) -> usize {
        3 * self.robots.len() * (1 + self.config.clone_slots()) + self.config.landmark_dim() * slot
    }

    /// State index of the `x` of robot `r`'s clone slot `k` (then `y`, `θ`): the clones sit
    /// between the poses and the landmarks, robot by robot.
    #[inline]
    pub fn clone_offset(&self, r: usize, k: usize) -> usize {
        let slots = self.config.clone_slots();
        debug_assert!(k < slots);
        3 * self.robots.len() + 3 * (r * slots + k)
    }

    /// The estimate of robot `r`'s clone slot `k`: the pose the robot had when the keyframe
    /// was taken, as corrected by every update since.
    pub fn clone_pose(&self, r: usize, k: usize) -> Pose2 {
        let o = self.clone_offset(r, k);
        let m = self.state.mean();
        Pose2::new(m[o], m[o + 1], m[o + 2])
    }

    /// Robot `r`'s keyframe ring, with a smoother.
    pub fn clone_ring(&self, r: usize) -> Option<&CloneRing> {
        self.clones.get(r)
    }

    /// Clones robot `r`'s pose into its slot `k`, marginalising what the slot held: the slot's
    /// rows and columns become copies of the pose's (`P_cc = P_rr`, `P_cr = P_rr`,
    /// `P_cx = P_rx`). O(n).
    pub fn clone_into(&mut self, r: usize, k: usize) {
        let (o, c) = (self.robot_offset(r), self.clone_offset(r, k));
        let n = self.state.dim();
        for i in 0..3 {
            let v = self.state.mean()[o + i];
            self.state.mean_mut()[c + i] = v;
        }
        for i in (0..n).filter(|i| !(c..c + 3).contains(i)) {
            for a in 0..3 {
                let v = self.state.p(o + a, i);
                self.state.set_sym(c + a, i, v);
            }
        }
        for a in 0..3 {
            for b in 0..3 {
                let v = self.state.p(o + a, o + b);
                self.state.set_sym(c + a, c + b, v);
            }
        }
    }

    /// Advances robot `r`'s keyframe clock by `dt` and, once a keyframe is due, clones the pose
    /// into the oldest slot.
    fn keyframe(&mut self, r: usize, dt: f64) -> Option<KeyframeTaken> {
        let smoother = self.config.smoother?;
        let slots = self.config.clone_slots();
        let ring = self.clones.get_mut(r)?;
        ring.clock += dt;
        let every = if smoother.on_time {
            smoother.keyframe_every * (1.0 - KEYFRAME_TOLERANCE)
        } else {
            smoother.keyframe_every
        };
        if ring.clock - ring.last < every {
            return None;
        }
        let ring = *ring;
        let retired = (ring.filled == slots).then(|| self.clone_pose(r, ring.next));
        self.clone_into(r, ring.next);
        self.clones[r] = CloneRing {
            last: ring.clock,
            next: (ring.next + 1) % slots,
            filled: (ring.filled + 1).min(slots),
            ..ring
        };
        Some(KeyframeTaken {
            slot: ring.next,
            retired,
        })
    }

    /// Mean position of landmark `slot`.
    pub fn landmark_position(&self, slot: usize) -> Vector2<f64> {
        let o = self.landmark_offset(slot);
        Vector2::new(self.state.mean()[o], self.state.mean()[o + 1])
    }

    /// 2×2 position covariance of landmark `slot`.
    pub fn landmark_covariance(&self, slot: usize) -> Matrix2<f64> {
        let o = self.landmark_offset(slot);
        Matrix2::new(
            self.state.p(o, o),
            self.state.p(o, o + 1),
            self.state.p(o + 1, o),
            self.state.p(o + 1, o + 1),
        )
    }

    /// Checks a step's input without changing anything. After `Ok`, [`EkfSlam::step`] cannot
    /// fail on it.
    pub fn validate(
        &self,
        control: Option<&Control>,
        obs: &[Observation],
    ) -> Result<(), InputError> {
        self.validate_robot(0, control, obs, &[])
    }

    /// [`EkfSlam::validate`] for a step of robot `r` (which must exist) with its robot-to-robot
    /// sightings. After `Ok`, [`EkfSlam::step_robot`] cannot fail on it.
    pub fn validate_robot(
        &self,
        r: usize,
        control: Option<&Control>,
        obs: &[Observation],
        robots: &[RobotSighting],
    ) -> Result<(), InputError> {
        if let Some(u) = control {
            self.robots[r].motion.validate(u)?;
        }
        for (index, o) in robots.iter().enumerate() {
            if o.robot >= self.robots.len() || o.robot == r {
                return Err(InputError::BadRobot {
                    index,
                    robot: o.robot,
                });
            }
            if !(o.range.is_finite() && o.bearing.is_finite()) {
                return Err(InputError::NonFinite { index });
            }
            if o.range.abs() > MAX_MEASUREMENT || o.bearing.abs() > MAX_MEASUREMENT {
                return Err(InputError::OutOfRange { index });
            }
            if o.range <= 0.0 {
                return Err(InputError::NonPositiveRange {
                    index,
                    range: o.range,
                });
            }
        }
        for (index, o) in obs.iter().enumerate() {
            if !(o.range.is_finite() && o.bearing.is_finite())
                || o.signature.is_some_and(|s| !s.is_finite())
            {
                return Err(InputError::NonFinite { index });
            }
            if o.range.abs() > MAX_MEASUREMENT
                || o.bearing.abs() > MAX_MEASUREMENT
                || o.signature.is_some_and(|s| s.abs() > MAX_MEASUREMENT)
            {
                return Err(InputError::OutOfRange { index });
            }
            if o.range <= 0.0 {
                return Err(InputError::NonPositiveRange {
                    index,
                    range: o.range,
                });
            }
            match &o.landmark {
                None if self.config.association.mode == AssociationMode::Known => {
                    return Err(InputError::MissingLandmark { index })
                }
                Some(name) if !is_valid_landmark_name(name) => {
                    return Err(InputError::BadLandmarkName { index })
                }
                _ => {}
            }
            if matches!(self.config.signature, SignatureMode::State { .. }) && o.signature.is_none()
            {
                return Err(InputError::MissingSignature { index });
            }
        }
        Ok(())
    }

    /// Landmarks a batch of steps would add by name (known correspondences), for the
    /// whole-batch `max_landmarks` check.
    pub fn new_names<'a>(&self, obs: impl Iterator<Item = &'a Observation>) -> usize {
        let mut seen = std::collections::HashSet::new();
        obs.filter_map(|o| o.landmark.as_deref())
            .filter(|n| !self.index.contains_key(*n) && seen.insert(*n))
            .count()
    }

    /// Prediction of robot 0 with one control: O(n).
    pub fn predict(&mut self, control: &Control) -> Result<(), MotionError> {
        self.predict_robot(0, control)
    }

    /// Prediction of robot `r` with one control: O(n), only its rows and columns move.
    pub fn predict_robot(&mut self, r: usize, control: &Control) -> Result<(), MotionError> {
        let model = self.robots[r];
        let pose = self.robot_pose(r);
        let step = model.motion.step(&pose, control)?;
        let noise = model.motion.noise(&step, control, &model.motion_noise);
        let g = step.g;
        let n = self.state.dim();
        let o = self.robot_offset(r);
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

    /// The measurement robot `r`'s sighting of `slot` would produce, with its Jacobians.
    fn predict_sighting(&self, r: usize, slot: usize) -> Option<Predicted> {
        self.robots[r]
            .sensor
            .predict(&self.robot_pose(r), &self.landmark_position(slot))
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

    /// A sighting of `slot` linearised at the current estimate: `ν = z − h(μ)`, with the
    /// Jacobian at the current estimate or, for first-estimates Jacobians, at the landmark's
    /// first estimate (and the robot's current one), and `R` at the predicted range.
    fn linearize(&self, r: usize, slot: usize, obs: &Observation) -> Option<Linearized> {
        let (z, mut lin) = self.jacobians(r, slot)?;
        lin.nu = Vector2::new(obs.range - z[0], wrap_angle(obs.bearing - z[1]));
        Some(lin)
    }

    /// Everything of [`EkfSlam::linearize`] that does not depend on the sighting: the predicted
    /// measurement (at the current estimate), the Jacobians and `R`; `ν` is left zero.
    fn jacobians(&self, r: usize, slot: usize) -> Option<(Vector2<f64>, Linearized)> {
        let pred = self.predict_sighting(r, slot)?;
        let sensor = &self.robots[r].sensor;
        let jac = match (
            self.config.linearization,
            self.landmarks[slot].first_estimate,
        ) {
            (Linearization::FirstEstimate, Some([x, y])) => {
                sensor.predict(&self.robot_pose(r), &Vector2::new(x, y))?
            }
            _ => pred,
        };
        Some((
            pred.z,
            Linearized {
                nu: Vector2::zeros(),
                h_robot: jac.h_robot,
                h_landmark: jac.h_landmark,
                r: sensor.noise(pred.z[0]),
            },
        ))
    }

    /// Innovation `ν` and its covariance `S = H P[C,C] Hᵀ + Q` for one sighting of `slot`,
    /// from the small block of P over the robot and that landmark: O(1), no pass over P.
    /// Used to gate and to associate before any O(n) work.
    pub fn innovation(
        &self,
        slot: usize,
        obs: &Observation,
    ) -> Result<(DVector<f64>, DMatrix<f64>), UpdateError> {
        self.innovation_by(0, slot, obs)
    }

    /// [`EkfSlam::innovation`] of robot `r`'s sighting.
    pub fn innovation_by(
        &self,
        r: usize,
        slot: usize,
        obs: &Observation,
    ) -> Result<(DVector<f64>, DMatrix<f64>), UpdateError> {
        let lin = self
            .linearize(r, slot, obs)
            .ok_or(UpdateError::Degenerate)?;
        let d = self.config.landmark_dim();
        let mut nu = DVector::<f64>::zeros(d);
        nu[0] = lin.nu[0];
        nu[1] = lin.nu[1];
        if let SignatureMode::State { .. } = self.config.signature {
            let o = self.landmark_offset(slot);
            nu[2] = obs.signature.unwrap_or(self.state.mean()[o + 2]) - self.state.mean()[o + 2];
        }
        Ok((nu, self.innovation_covariance_of(r, slot, &lin)))
    }

    /// The innovation covariance `S` of any sighting of `slot` by robot `r`, with the
    /// measurement predicted at the current estimate. `S` does not depend on what was sighted,
    /// so association factors it once per landmark instead of once per (sighting, landmark)
    /// pair; [`EkfSlam::innovation_by`] computes the same `S`.
    pub(crate) fn innovation_covariance_by(
        &self,
        r: usize,
        slot: usize,
    ) -> Result<(Vector2<f64>, DMatrix<f64>), UpdateError> {
        let (z, lin) = self.jacobians(r, slot).ok_or(UpdateError::Degenerate)?;
        Ok((z, self.innovation_covariance_of(r, slot, &lin)))
    }

    /// `S = H P[C,C] Hᵀ + Q` from the small block of P over robot `r` and `slot`, in O(1).
    fn innovation_covariance_of(&self, r: usize, slot: usize, lin: &Linearized) -> DMatrix<f64> {
        let o = self.landmark_offset(slot);
        let d = self.config.landmark_dim();
        let kz = d; // 2, or 3 with the signature as state
        let ro = self.robot_offset(r);
        let mut idx = vec![ro, ro + 1, ro + 2];
        idx.extend(o..o + d);
        let pb = self.state.block(&idx);
        let mut h = DMatrix::<f64>::zeros(kz, 3 + d);
        let mut q = DMatrix::<f64>::zeros(kz, kz);
        for a in 0..2 {
            for b in 0..3 {
                h[(a, b)] = lin.h_robot[(a, b)];
            }
            for b in 0..2 {
                h[(a, 3 + b)] = lin.h_landmark[(a, b)];
            }
            q[(a, a)] = lin.r[(a, a)];
        }
        if let SignatureMode::State { std } = self.config.signature {
            h[(2, 5)] = 1.0;
            q[(2, 2)] = std * std;
        }
        let s = &h * pb * h.transpose();
        (&s + s.transpose()) * 0.5 + q
    }

    /// The NIS `νᵀ S⁻¹ ν` of one sighting of `slot` and its degrees of freedom, in O(1).
    pub fn nis(&self, slot: usize, obs: &Observation) -> Result<(f64, usize), UpdateError> {
        self.nis_by(0, slot, obs)
    }

    /// [`EkfSlam::nis`] of robot `r`'s sighting.
    pub fn nis_by(
        &self,
        r: usize,
        slot: usize,
        obs: &Observation,
    ) -> Result<(f64, usize), UpdateError> {
        let (nu, s) = self.innovation_by(r, slot, obs)?;
        let ch = s.cholesky().ok_or(UpdateError::NotPositiveDefinite)?;
        let nis = nu.dot(&ch.solve(&nu));
        if !nis.is_finite() {
            return Err(UpdateError::NotPositiveDefinite);
        }
        Ok((nis, nu.len()))
    }

    /// Builds the stacked update for robot `r`'s sightings `items` at the current mean.
    /// O(n·k·c).
    pub(crate) fn prepare(&self, r: usize, items: &[Matched<'_>]) -> Result<Prepared, UpdateError> {
        self.prepare_with(r, items, |it| self.linearize(r, it.slot, it.obs))
    }

    /// [`EkfSlam::prepare`] with each sighting's linearisation from `lin`.
    fn prepare_with(
        &self,
        r: usize,
        items: &[Matched<'_>],
        lin: impl Fn(&Matched<'_>) -> Option<Linearized>,
    ) -> Result<Prepared, UpdateError> {
        let sig_std = match self.config.signature {
            SignatureMode::State { std } => Some(std),
            _ => None,
        };
        let kz = if sig_std.is_some() { 3 } else { 2 };
        let k = kz * items.len();
        // Sparse rows of H: (state column, value) pairs.
        let mut nu = DVector::<f64>::zeros(k);
        let mut q = DVector::<f64>::zeros(k);
        let mut rows: Vec<Vec<(usize, f64)>> = Vec::with_capacity(k);
        let ro = self.robot_offset(r);
        for (i, it) in items.iter().enumerate() {
            let pred = lin(it).ok_or(UpdateError::Degenerate)?;
            let o = self.landmark_offset(it.slot);
            let base = kz * i;
            nu[base] = pred.nu[0];
            nu[base + 1] = pred.nu[1];
            q[base] = pred.r[(0, 0)];
            q[base + 1] = pred.r[(1, 1)];
            for r in 0..2 {
                rows.push(vec![
                    (ro, pred.h_robot[(r, 0)]),
                    (ro + 1, pred.h_robot[(r, 1)]),
                    (ro + 2, pred.h_robot[(r, 2)]),
                    (o, pred.h_landmark[(r, 0)]),
                    (o + 1, pred.h_landmark[(r, 1)]),
                ]);
            }
            if let Some(std) = sig_std {
                let s = it.obs.signature.unwrap_or(self.state.mean()[o + 2]);
                nu[base + 2] = s - self.state.mean()[o + 2];
                q[base + 2] = std * std;
                rows.push(vec![(o + 2, 1.0)]);
            }
        }
        self.prepare_rows(&rows, nu, &q)
    }

    /// The update for robot `a`'s sighting of robot `b`: `H` over both poses' 6 columns.
    fn prepare_robot(&self, a: usize, s: &RobotSighting) -> Result<Prepared, UpdateError> {
        let (z, h_a, h_b) = self
            .predict_robot_sighting(a, s.robot)
            .ok_or(UpdateError::Degenerate)?;
        let (oa, ob) = (self.robot_offset(a), self.robot_offset(s.robot));
        let rows: Vec<Vec<(usize, f64)>> = (0..2)
            .map(|r| {
                (0..3)
                    .map(|c| (oa + c, h_a[(r, c)]))
                    .chain((0..3).map(|c| (ob + c, h_b[(r, c)])))
                    .collect()
            })
            .collect();
        let nu = DVector::from_vec(vec![s.range - z[0], wrap_angle(s.bearing - z[1])]);
        let noise = self.robots[a].sensor.noise(z[0]);
        let q = DVector::from_vec(vec![noise[(0, 0)], noise[(1, 1)]]);
        self.prepare_rows(&rows, nu, &q)
    }

    /// The update for sparse Jacobian rows `rows` (`(state column, value)` pairs), innovation
    /// `nu` and diagonal noise `q`: the kernel every update shares.
    fn prepare_rows(
        &self,
        rows: &[Vec<(usize, f64)>],
        nu: DVector<f64>,
        q: &DVector<f64>,
    ) -> Result<Prepared, UpdateError> {
        let n = self.state.dim();
        let k = rows.len();
        // PHᵀ accumulated column by column from H's non-zero columns.
        let mut pht = DMatrix::<f64>::zeros(n, k);
        for (r, row) in rows.iter().enumerate() {
            let out = pht.column_mut(r);
            let out = out.data.into_slice_mut();
            for &(c, h) in row {
                self.state.axpy_col(c, h, out);
            }
        }
        // S = H PHᵀ + Q, from PHᵀ's rows at H's columns.
        let mut s = DMatrix::<f64>::zeros(k, k);
        for (a, row) in rows.iter().enumerate() {
            for b in 0..k {
                s[(a, b)] = row.iter().map(|&(c, h)| h * pht[(c, b)]).sum();
            }
        }
        let s = (&s + s.transpose()) * 0.5 + DMatrix::from_diagonal(q);
        let chol = s.cholesky().ok_or(UpdateError::NotPositiveDefinite)?;
        let l = chol.l();
        let linv = l
            .solve_lower_triangular(&DMatrix::identity(k, k))
            .ok_or(UpdateError::NotPositiveDefinite)?;
        let white = &linv * &nu;
        let nis = white.norm_squared();
        let w = pht * linv.transpose();
        // What `apply` writes must be finite too: P − WWᵀ (each entry within
        // `max|P| + k·max|W|²`, and `max|P|` is on P's diagonal) and the mean + W·white.
        let w_max = w.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let p_max = (0..n).map(|i| self.state.p(i, i)).fold(0.0, f64::max);
        let m_max = self.state.mean().iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let white_sum: f64 = white.iter().map(|v| v.abs()).sum();
        let bounded = (p_max + k as f64 * w_max * w_max).is_finite()
            && (m_max + w_max * white_sum).is_finite();
        if !nis.is_finite() || w.iter().any(|v| !v.is_finite()) || !bounded {
            return Err(UpdateError::NotPositiveDefinite);
        }
        Ok(Prepared {
            w,
            white,
            nis,
            dof: k,
        })
    }

    /// Applies a prepared update: O(n²·k).
    pub(crate) fn apply(&mut self, p: Prepared) {
        let dx = &p.w * &p.white;
        let m = self.state.mean_mut();
        for (mi, d) in m.iter_mut().zip(dx.iter()) {
            *mi += d;
        }
        for r in 0..self.robots.len() * (1 + self.config.clone_slots()) {
            m[3 * r + 2] = wrap_angle(m[3 * r + 2]);
        }
        self.state.downdate(p.w.as_slice(), p.dof);
        self.stats.nis_sum += p.nis;
        self.stats.nis_count += 1;
    }

    /// The outlier threshold for a `k`-dimensional innovation.
    fn outlier_threshold(&self, k: usize) -> f64 {
        if k < self.outlier_threshold.len() {
            self.outlier_threshold[k]
        } else {
            chi2::quantile(self.config.association.outlier_gate, k)
        }
    }

    /// Updates both poses with robot `a`'s sighting of another robot, gated.
    fn update_robot(&mut self, a: usize, s: &RobotSighting) -> SightingOutcome {
        match self.prepare_robot(a, s) {
            Err(e) => self.rejected(None, None, e.into()),
            Ok(p) if p.nis > self.outlier_threshold(p.dof) => {
                self.stats.rejected_outlier += 1;
                self.rejected(None, Some(p.nis), RejectReason::OutlierGate)
            }
            Ok(p) => {
                let nis = p.nis;
                self.apply(p);
                self.stats.updates += 1;
                SightingOutcome {
                    status: SightingStatus::Updated,
                    landmark: None,
                    nis: Some(nis),
                    reason: None,
                }
            }
        }
    }

    /// Updates landmark `slot` with robot `r`'s sighting, gated; returns the outcome.
    pub(crate) fn update_one(
        &mut self,
        r: usize,
        slot: usize,
        obs: &Observation,
    ) -> SightingOutcome {
        let id = self.landmarks[slot].id.clone();
        if let Some(out) = self.label_mismatch(slot, obs) {
            return out;
        }
        let prepared = match self.config.update {
            UpdateOrder::Iterated if self.config.landmark_dim() == 2 => {
                self.prepare_iterated(r, slot, obs)
            }
            _ => self.prepare(r, &[Matched { slot, obs }]),
        };
        match prepared {
            Err(e) => self.rejected(Some(id), None, e.into()),
            Ok(p) if p.nis > self.outlier_threshold(p.dof) => {
                self.stats.rejected_outlier += 1;
                self.rejected(Some(id), Some(p.nis), RejectReason::OutlierGate)
            }
            Ok(p) => {
                let nis = p.nis;
                self.apply(p);
                self.seen(slot);
                SightingOutcome {
                    status: SightingStatus::Updated,
                    landmark: Some(id),
                    nis: Some(nis),
                    reason: None,
                }
            }
        }
    }

    /// An iterated EKF update of one sighting (Bell & Cathey 1993), prepared but not applied.
    ///
    /// Gauss-Newton on `|z − h(x)|²_R + |x − x̄|²_P` over the robot and landmark block
    /// `x_C` only, with `P_CC` (5×5) and `R` fixed at the prior's predicted range:
    ///
    /// ```text
    /// xᵢ₊₁ = x̄ + P_CC Hᵢᵀ Sᵢ⁻¹ νᵢ,   νᵢ = z − h(xᵢ) − Hᵢ (x̄ − xᵢ),   Sᵢ = Hᵢ P_CC Hᵢᵀ + R
    /// ```
    ///
    /// from `x₀ = x̄`, until the step is below [`IEKF_TOLERANCE`] or [`IEKF_MAX_ITERATIONS`].
    /// The first iteration is the EKF update; its NIS is the one gated and reported. The whole
    /// state then takes one update with the last `Hᵢ` and `νᵢ`, which moves `x_C` to `xᵢ₊₁` and
    /// the rest of the mean by the same gain, and downdates P once: O(n²) as the EKF.
    fn prepare_iterated(
        &self,
        robot: usize,
        slot: usize,
        obs: &Observation,
    ) -> Result<Prepared, UpdateError> {
        let o = self.landmark_offset(slot);
        let ro = self.robot_offset(robot);
        let idx = [ro, ro + 1, ro + 2, o, o + 1];
        let pcc = self.state.block(&idx);
        let pcc = nalgebra::Matrix5::from_fn(|r, c| pcc[(r, c)]);
        let prior = Vector5::from_fn(|r, _| self.state.mean()[idx[r]]);
        let sensor = &self.robots[robot].sensor;
        let first = self.landmarks[slot].first_estimate;
        let fej = self.config.linearization == Linearization::FirstEstimate;
        let r = self
            .linearize(robot, slot, obs)
            .ok_or(UpdateError::Degenerate)?
            .r;
        // The linearisation at x: ν = z − h(x) − H (x̄ − x), and H.
        let at = |x: &Vector5<f64>| -> Option<Linearized> {
            let pose = Pose2::new(x[0], x[1], x[2]);
            let pred = sensor.predict(&pose, &Vector2::new(x[3], x[4]))?;
            let jac = match (fej, first) {
                (true, Some([mx, my])) => sensor.predict(&pose, &Vector2::new(mx, my))?,
                _ => pred,
            };
            let mut dx = prior - x;
            dx[2] = wrap_angle(dx[2]);
            let h = jac.h_robot * dx.fixed_rows::<3>(0) + jac.h_landmark * dx.fixed_rows::<2>(3);
            Some(Linearized {
                nu: Vector2::new(
                    obs.range - pred.z[0] - h[0],
                    wrap_angle(obs.bearing - pred.z[1] - h[1]),
                ),
                h_robot: jac.h_robot,
                h_landmark: jac.h_landmark,
                r,
            })
        };
        let mut x = prior;
        let (mut last, mut nis0) = (None, None);
        for _ in 0..IEKF_MAX_ITERATIONS {
            let lin = at(&x).ok_or(UpdateError::Degenerate)?;
            let mut h = nalgebra::Matrix2x5::zeros();
            h.fixed_view_mut::<2, 3>(0, 0).copy_from(&lin.h_robot);
            h.fixed_view_mut::<2, 2>(0, 3).copy_from(&lin.h_landmark);
            let pht = pcc * h.transpose();
            let s = h * pht + lin.r;
            let s_inv = s.try_inverse().ok_or(UpdateError::NotPositiveDefinite)?;
            let nis = lin.nu.dot(&(s_inv * lin.nu));
            if !nis.is_finite() {
                return Err(UpdateError::NotPositiveDefinite);
            }
            nis0.get_or_insert(nis);
            let mut next = prior + pht * (s_inv * lin.nu);
            next[2] = wrap_angle(next[2]);
            let mut step = next - x;
            step[2] = wrap_angle(step[2]);
            last = Some(lin);
            x = next;
            if step.amax() < IEKF_TOLERANCE {
                break;
            }
        }
        let mut p = self.prepare_with(robot, &[Matched { slot, obs }], |_| last)?;
        p.nis = nis0.expect("at least one iteration");
        Ok(p)
    }

    fn label_mismatch(&mut self, slot: usize, obs: &Observation) -> Option<SightingOutcome> {
        if self.config.signature != SignatureMode::Label {
            return None;
        }
        match (self.landmarks[slot].label, obs.signature) {
            (Some(a), Some(b)) if a != b => {
                let id = self.landmarks[slot].id.clone();
                Some(self.rejected(Some(id), None, RejectReason::SignatureMismatch))
            }
            _ => None,
        }
    }

    fn seen(&mut self, slot: usize) {
        self.stats.updates += 1;
        let lm = &mut self.landmarks[slot];
        lm.observations += 1;
        if let Some(p) = self.config.landmarks.prune {
            lm.evidence = (lm.evidence + p.hit).min(p.max);
        }
    }

    pub(crate) fn rejected(
        &mut self,
        landmark: Option<String>,
        nis: Option<f64>,
        reason: RejectReason,
    ) -> SightingOutcome {
        self.stats.rejected += 1;
        SightingOutcome {
            status: SightingStatus::Rejected,
            landmark,
            nis,
            reason: Some(reason),
        }
    }

    /// Adds a landmark from robot 0's sighting through the inverse model. O(n).
    pub fn add_landmark(
        &mut self,
        id: Option<String>,
        obs: &Observation,
    ) -> Result<String, RejectReason> {
        self.add_landmark_by(0, id, obs)
    }

    /// Adds a landmark from robot `r`'s sighting through the inverse model at `r`'s pose. O(n).
    pub fn add_landmark_by(
        &mut self,
        r: usize,
        id: Option<String>,
        obs: &Observation,
    ) -> Result<String, RejectReason> {
        if self.landmarks.len() >= self.config.landmarks.max_landmarks {
            return Err(RejectReason::MapFull);
        }
        let id = id.unwrap_or_else(|| self.fresh_id());
        let pose = self.robot_pose(r);
        let sensor = self.robots[r].sensor;
        let placed = sensor.place(&pose, obs.range, obs.bearing);
        let n = self.state.dim();
        let gr = placed.g_robot;
        let prr = self.robot_covariance(r);
        let pmm = gr * prr * gr.transpose()
            + placed.g_z * sensor.noise(obs.range) * placed.g_z.transpose();
        let d = self.config.landmark_dim();
        let mut cross = vec![0.0; d * n];
        let ro = self.robot_offset(r);
        // P_m· = G_r P_r·: each column's entries in robot r's rows.
        for c in 0..n {
            let (p0, p1, p2) = (
                self.state.p(ro, c),
                self.state.p(ro + 1, c),
                self.state.p(ro + 2, c),
            );
            for r in 0..2 {
                cross[r * n + c] = gr[(r, 0)] * p0 + gr[(r, 1)] * p1 + gr[(r, 2)] * p2;
            }
        }
        let finite = |v: &f64| v.is_finite();
        if !(placed.m.iter().all(finite) && pmm.iter().all(finite) && cross.iter().all(finite)) {
            // Validate, then mutate: nothing was written yet.
            self.refused_non_finite = true;
            return Err(RejectReason::Degenerate);
        }
        let sym = 0.5 * (pmm[(0, 1)] + pmm[(1, 0)]);
        let (mean, own) = match self.config.signature {
            SignatureMode::State { std } => (
                vec![placed.m.x, placed.m.y, obs.signature.unwrap_or(0.0)],
                vec![
                    pmm[(0, 0)],
                    sym,
                    0.0,
                    sym,
                    pmm[(1, 1)],
                    0.0,
                    0.0,
                    0.0,
                    std * std,
                ],
            ),
            _ => (
                vec![placed.m.x, placed.m.y],
                vec![pmm[(0, 0)], sym, sym, pmm[(1, 1)]],
            ),
        };
        self.state.push(&mean, &cross, &own);
        let label = match self.config.signature {
            SignatureMode::Label => obs.signature,
            _ => None,
        };
        self.index.insert(id.clone(), self.landmarks.len());
        self.landmarks.push(Landmark {
            id: id.clone(),
            observations: 1,
            evidence: self.config.landmarks.prune.map_or(0.0, |p| p.hit),
            label,
            first_estimate: Some([placed.m.x, placed.m.y]),
        });
        self.stats.created += 1;
        Ok(id)
    }

    pub(crate) fn fresh_id(&mut self) -> String {
        loop {
            let id = format!("L{}", self.next_auto_id);
            self.next_auto_id += 1;
            if !self.index.contains_key(&id) {
                return id;
            }
        }
    }

    /// Removes a landmark, compacting the state. O(n²).
    pub fn remove_landmark(&mut self, id: &str) -> bool {
        let Some(slot) = self.index.remove(id) else {
            return false;
        };
        let d = self.config.landmark_dim();
        self.state.remove(self.landmark_offset(slot), d);
        self.landmarks.remove(slot);
        for lm in &self.landmarks[slot..] {
            *self.index.get_mut(&lm.id).expect("indexed") -= 1;
        }
        true
    }

    /// One step: predict with `control` (if any), then apply the sightings. Validates first;
    /// on error nothing has changed.
    pub fn step(
        &mut self,
        control: Option<&Control>,
        obs: &[Observation],
    ) -> Result<StepReport, InputError> {
        self.step_robot(0, control, obs, &[])
    }

    /// One step of robot `r`: predict it with `control` (if any), apply its landmark sightings
    /// (associated and augmented at its pose), then its robot-to-robot sightings in order.
    /// Validates first; on error nothing has changed.
    pub fn step_robot(
        &mut self,
        r: usize,
        control: Option<&Control>,
        obs: &[Observation],
        robots: &[RobotSighting],
    ) -> Result<StepReport, InputError> {
        if r >= self.robots.len() {
            return Err(InputError::BadRobot { index: 0, robot: r });
        }
        self.validate_robot(r, control, obs, robots)?;
        if self.config.association.mode == AssociationMode::Known {
            let would = self.landmarks.len() + self.new_names(obs.iter());
            let limit = self.config.landmarks.max_landmarks;
            if would > limit {
                return Err(InputError::TooManyLandmarks { would, limit });
            }
        }
        Ok(self.step_robot_unchecked(r, control, obs, robots))
    }

    /// [`EkfSlam::step`] for input that has passed [`EkfSlam::validate`].
    pub fn step_unchecked(&mut self, control: Option<&Control>, obs: &[Observation]) -> StepReport {
        self.step_robot_unchecked(0, control, obs, &[])
    }

    /// [`EkfSlam::step_robot`] for input that has passed [`EkfSlam::validate_robot`].
    pub fn step_robot_unchecked(
        &mut self,
        r: usize,
        control: Option<&Control>,
        obs: &[Observation],
        robots: &[RobotSighting],
    ) -> StepReport {
        self.refused_non_finite = false;
        if let Some(u) = control {
            // Only a numerical overflow (absurd noise settings) can refuse a validated control;
            // the step then keeps its sightings and counts the refusal instead of panicking.
            if self.predict_robot(r, u).is_err() {
                self.stats.refused_controls += 1;
            }
        }
        self.stats.steps += 1;
        let mut outcomes: Vec<Option<SightingOutcome>> = vec![None; obs.len()];
        // Named sightings resolve to a slot or a creation; unnamed ones go to association.
        let mut plan: Vec<(usize, Option<usize>)> = Vec::with_capacity(obs.len());
        let mut unnamed = Vec::new();
        for (i, o) in obs.iter().enumerate() {
            match &o.landmark {
                Some(name) => plan.push((i, self.slot(name))),
                None => unnamed.push(i),
            }
        }
        if !unnamed.is_empty() {
            let assoc = super::association::associate(self, r, obs, &unnamed);
            for a in assoc {
                match a {
                    super::association::Assignment::Match { obs: i, slot } => {
                        plan.push((i, Some(slot)))
                    }
                    super::association::Assignment::Outcome { obs: i, outcome } => {
                        self.count(&outcome);
                        outcomes[i] = Some(outcome)
                    }
                }
            }
            plan.sort_by_key(|p| p.0);
        }
        let mut joint_nis = None;
        match self.config.update {
            UpdateOrder::Sequential | UpdateOrder::Iterated => {
                for &(i, slot) in &plan {
                    let out = match slot {
                        Some(s) => self.update_one(r, s, &obs[i]),
                        None => self.create_named(r, &obs[i]),
                    };
                    outcomes[i] = Some(out);
                }
            }
            UpdateOrder::Joint => {
                joint_nis = self.joint(r, obs, &plan, &mut outcomes);
                for &(i, slot) in &plan {
                    if slot.is_none() {
                        outcomes[i] = Some(self.create_named(r, &obs[i]));
                    }
                }
            }
        }
        let outcomes: Vec<SightingOutcome> = outcomes
            .into_iter()
            .map(|o| o.expect("every sighting has an outcome"))
            .collect();
        if !obs.is_empty() {
            super::landmarks::age_provisional(self, r);
        }
        let pruned = if self.config.landmarks.prune.is_some() && !obs.is_empty() {
            super::landmarks::prune(self, r, &outcomes)
        } else {
            Vec::new()
        };
        let robot_outcomes = robots.iter().map(|s| self.update_robot(r, s)).collect();
        let keyframe = self.keyframe(r, control.map_or(0.0, Control::dt));
        StepReport {
            outcomes,
            robot_outcomes,
            joint_nis,
            pruned,
            keyframe,
            non_finite: self.refused_non_finite,
        }
    }

    /// Gates each matched sighting individually at the predicted mean, then applies all that
    /// pass as one stacked update.
    fn joint(
        &mut self,
        r: usize,
        obs: &[Observation],
        plan: &[(usize, Option<usize>)],
        outcomes: &mut [Option<SightingOutcome>],
    ) -> Option<(f64, usize)> {
        let mut accepted: Vec<Matched<'_>> = Vec::new();
        let mut accepted_idx = Vec::new();
        for &(i, slot) in plan {
            let Some(slot) = slot else { continue };
            let o = &obs[i];
            if let Some(out) = self.label_mismatch(slot, o) {
                outcomes[i] = Some(out);
                continue;
            }
            let id = self.landmarks[slot].id.clone();
            match self.nis_by(r, slot, o) {
                Err(e) => outcomes[i] = Some(self.rejected(Some(id), None, e.into())),
                Ok((nis, dof)) if nis > self.outlier_threshold(dof) => {
                    self.stats.rejected_outlier += 1;
                    outcomes[i] =
                        Some(self.rejected(Some(id), Some(nis), RejectReason::OutlierGate));
                }
                Ok((nis, _)) => {
                    outcomes[i] = Some(SightingOutcome {
                        status: SightingStatus::Updated,
                        landmark: Some(id),
                        nis: Some(nis),
                        reason: None,
                    });
                    accepted.push(Matched { slot, obs: o });
                    accepted_idx.push(i);
                }
            }
        }
        if accepted.is_empty() {
            return None;
        }
        match self.prepare(r, &accepted) {
            Ok(p) => {
                let out = (p.nis, p.dof);
                self.apply(p);
                // `apply` counted one NIS for the stack; count the sightings instead.
                self.stats.nis_count -= 1;
                self.stats.nis_sum -= out.0;
                for (m, &i) in accepted.iter().zip(&accepted_idx) {
                    let nis = outcomes[i].as_ref().and_then(|o| o.nis).unwrap_or(0.0);
                    self.stats.nis_sum += nis;
                    self.stats.nis_count += 1;
                    self.seen(m.slot);
                }
                Some(out)
            }
            Err(e) => {
                for &i in &accepted_idx {
                    let id = outcomes[i].as_ref().and_then(|o| o.landmark.clone());
                    let nis = outcomes[i].as_ref().and_then(|o| o.nis);
                    outcomes[i] = Some(self.rejected(id, nis, e.into()));
                }
                None
            }
        }
    }

    /// Robot `r`'s sighting naming a landmark the map does not have yet.
    fn create_named(&mut self, r: usize, obs: &Observation) -> SightingOutcome {
        // A name can be created earlier in the same step; then this is an update.
        if let Some(slot) = obs.landmark.as_deref().and_then(|n| self.slot(n)) {
            return self.update_one(r, slot, obs);
        }
        match self.add_landmark_by(r, obs.landmark.clone(), obs) {
            Ok(id) => SightingOutcome {
                status: SightingStatus::Created,
                landmark: Some(id),
                nis: None,
                reason: None,
            },
            Err(reason) => self.rejected(obs.landmark.clone(), None, reason),
        }
    }

    /// Counts an outcome decided outside the update paths (association). Creations and
    /// rejections there went through `add_landmark` / `rejected`, which count themselves.
    pub(crate) fn count(&mut self, o: &SightingOutcome) {
        match o.status {
            SightingStatus::Provisional => self.stats.provisional += 1,
            SightingStatus::Ambiguous => self.stats.ambiguous += 1,
            SightingStatus::Rejected | SightingStatus::Created | SightingStatus::Updated => {}
        }
    }

    /// Features seen but not yet confirmed into the state.
    pub fn provisional(&self) -> &[super::landmarks::Provisional] {
        &self.provisional
    }

    pub(crate) fn provisional_mut(&mut self) -> &mut Vec<super::landmarks::Provisional> {
        &mut self.provisional
    }

    /// A name for a new provisional feature; it keeps the name when confirmed, so names
    /// come from the same counter as the map's.
    pub(crate) fn fresh_provisional_id(&mut self) -> String {
        loop {
            let id = self.fresh_id();
            if !self.provisional.iter().any(|p| p.id == id) {
                return id;
            }
        }
    }

    pub(crate) fn stats_mut(&mut self) -> &mut FilterStats {
        &mut self.stats
    }

    pub(crate) fn landmarks_mut(&mut self) -> &mut [Landmark] {
        &mut self.landmarks
    }

    /// NEES of the pose against the truth: `eᵀ P_rr⁻¹ e`, heading error wrapped.
    pub fn pose_nees(&self, truth: &Pose2) -> f64 {
        let p = self.pose();
        let e = nalgebra::Vector3::new(
            p.x - truth.x,
            p.y - truth.y,
            wrap_angle(p.theta - truth.theta),
        );
        match self.pose_covariance().cholesky() {
            Some(c) => e.dot(&c.solve(&e)),
            None => f64::INFINITY,
        }
    }

    /// NEES of one landmark's position against its true position.
    pub fn landmark_nees(&self, slot: usize, truth: &Vector2<f64>) -> f64 {
        let e = self.landmark_position(slot) - truth;
        match self.landmark_covariance(slot).cholesky() {
            Some(c) => e.dot(&c.solve(&e)),
            None => f64::INFINITY,
        }
    }

    /// Everything but the configuration, for durable snapshots and export. O(n²).
    pub fn snapshot(&self) -> FilterSnapshot {
        let n = self.state.dim();
        let mut covariance_lower = Vec::with_capacity(n * (n + 1) / 2);
        for j in 0..n {
            covariance_lower.extend((j..n).map(|i| self.state.p(i, j)));
        }
        FilterSnapshot {
            mean: self.state.mean().to_vec(),
            covariance_lower,
            landmarks: self.landmarks.clone(),
            next_auto_id: self.next_auto_id,
            provisional: self.provisional.clone(),
            stats: self.stats.clone(),
            clones: self.clones.clone(),
        }
    }

    /// The filter a [`FilterSnapshot`] was taken of, given the configuration it ran with: every
    /// later step gives bit for bit what the original would have (derived data, the name index
    /// and the gate thresholds, are recomputed deterministically). Checks only the shape; the
    /// values are trusted as the filter's own.
    pub fn restore(config: FilterConfig, snap: FilterSnapshot) -> Result<Self, SnapshotError> {
        let model = config.robot_model();
        Self::restore_robots(config, &[model], snap)
    }

    /// [`EkfSlam::restore`] of a filter made by [`EkfSlam::with_robots`] with these models.
    pub fn restore_robots(
        config: FilterConfig,
        robots: &[RobotModel],
        snap: FilterSnapshot,
    ) -> Result<Self, SnapshotError> {
        let n = 3 * robots.len() * (1 + config.clone_slots())
            + config.landmark_dim() * snap.landmarks.len();
        if snap.mean.len() != n {
            return Err(SnapshotError::MeanLength {
                got: snap.mean.len(),
                want: n,
            });
        }
        if snap.covariance_lower.len() != n * (n + 1) / 2 {
            return Err(SnapshotError::CovarianceLength {
                got: snap.covariance_lower.len(),
                want: n * (n + 1) / 2,
            });
        }
        let mut index = HashMap::with_capacity(snap.landmarks.len());
        for (slot, lm) in snap.landmarks.iter().enumerate() {
            if index.insert(lm.id.clone(), slot).is_some() {
                return Err(SnapshotError::DuplicateLandmark(lm.id.clone()));
            }
        }
        let mut p = DMatrix::zeros(n, n);
        let mut values = snap.covariance_lower.iter();
        for j in 0..n {
            for i in j..n {
                let v = *values.next().expect("length checked above");
                p[(i, j)] = v;
                p[(j, i)] = v;
            }
        }
        let init: Vec<_> = robots
            .iter()
            .map(|m| (*m, Pose2::default(), Matrix3::zeros()))
            .collect();
        let mut f = Self::with_robots(config, &init);
        f.state = GaussianState::new(snap.mean, &p);
        f.landmarks = snap.landmarks;
        f.index = index;
        f.next_auto_id = snap.next_auto_id;
        f.provisional = snap.provisional;
        f.stats = snap.stats;
        if snap.clones.len() != f.clones.len() {
            return Err(SnapshotError::Clones);
        }
        f.clones = snap.clones;
        Ok(f)
    }
}

/// An [`EkfSlam`] without its configuration: what [`EkfSlam::snapshot`] takes and
/// [`EkfSlam::restore`] rebuilds from. Plain data, so the sessions layer can store and export it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterSnapshot {
    /// The mean: the poses (3 per robot), then each landmark's components in state order.
    pub mean: Vec<f64>,
    /// The lower triangle of P column by column (`P[0,0], P[1,0], …, P[n-1,0], P[1,1], …`):
    /// `n(n+1)/2` values, the half the filter keeps current, in its memory order.
    pub covariance_lower: Vec<f64>,
    /// Landmark metadata in state order.
    pub landmarks: Vec<Landmark>,
    /// Counter behind assigned names, so names stay unique after a restore.
    pub next_auto_id: u64,
    /// Features seen but not yet in the state.
    pub provisional: Vec<super::landmarks::Provisional>,
    /// Lifetime counters.
    pub stats: FilterStats,
    /// Per robot, its keyframe ring (empty without a smoother).
    #[serde(default)]
    pub clones: Vec<CloneRing>,
}

/// Why a [`FilterSnapshot`] cannot be restored with a configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SnapshotError {
    /// The mean's length does not fit the landmark list.
    #[error("mean has {got} components; the map needs {want}")]
    MeanLength { got: usize, want: usize },
    /// The covariance is not a lower triangle of the mean's dimension.
    #[error("covariance has {got} values; the lower triangle of the state has {want}")]
    CovarianceLength { got: usize, want: usize },
    /// Two landmarks share a name.
    #[error("landmark {0:?} appears twice")]
    DuplicateLandmark(String),
    /// The snapshot's robots are not the ones it is restored with.
    #[error("the snapshot was taken with other robots")]
    Robots,
    /// The snapshot's keyframe rings do not fit the smoother it is restored with.
    #[error("the snapshot's keyframes do not fit the smoother")]
    Clones,
}

impl From<UpdateError> for RejectReason {
    fn from(e: UpdateError) -> Self {
        match e {
            UpdateError::NotPositiveDefinite => RejectReason::NotPositiveDefinite,
            UpdateError::Degenerate => RejectReason::Degenerate,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A prediction whose covariance would overflow is refused before anything is written:
    /// the state stays bit for bit and the step says so; a sane control still applies.
    #[test]
    fn an_overflowing_prediction_changes_nothing_and_is_reported() {
        let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, 1e290));
        let mut f = EkfSlam::new(FilterConfig::default(), Pose2::default(), cov);
        let huge = Control::Velocity {
            v: 1e6,
            w: 1e-6,
            dt: 1e6,
        };
        assert!(f.may_overflow([Some(&huge)]));
        let before = f.snapshot();
        let r = f.step_unchecked(Some(&huge), &[]);
        assert!(r.non_finite);
        let after = f.snapshot();
        assert_eq!(before.mean, after.mean);
        assert_eq!(
            before
                .covariance_lower
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            after
                .covariance_lower
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        );
        let sane = Control::Velocity {
            v: 1.0,
            w: 0.1,
            dt: 0.1,
        };
        let r = f.step_unchecked(Some(&sane), &[]);
        assert!(!r.non_finite);
        assert!(f.snapshot().covariance_lower.iter().all(|v| v.is_finite()));
        let small = EkfSlam::new(
            FilterConfig::default(),
            Pose2::default(),
            Matrix3::identity(),
        );
        assert!(!small.may_overflow([Some(&sane)]));
    }
}
