//! Filter configuration: everything a session chooses once, at creation.

use nalgebra::{Matrix3, Vector2};
use serde::{Deserialize, Serialize};

use super::measurement::SensorModel;
use super::motion::{MotionModel, MotionNoise};

/// The order in which one step's sightings update the state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum UpdateOrder {
    /// The book's Table 10.1: one sighting at a time, each relinearised at the current mean.
    #[default]
    Sequential,
    /// All matched sightings of a step stacked into one update: one sweep over P per step.
    Joint,
    /// One sighting at a time, each an iterated EKF update (Bell & Cathey 1993): Gauss-Newton
    /// on the sighting, relinearised at the updated estimate of the robot and the landmark
    /// until the step is below [`IEKF_TOLERANCE`] or after [`IEKF_MAX_ITERATIONS`], each step
    /// damped by a line search on the MAP cost. The iterations use the 5×5 block of P; P itself
    /// is downdated once, with the final Jacobian. The sighting is gated on the cost at the
    /// answer (the iterated NIS). With signatures as state the update is the plain EKF's.
    Iterated,
}

/// Most Gauss-Newton iterations of an [`UpdateOrder::Iterated`] update.
pub const IEKF_MAX_ITERATIONS: usize = 5;

/// Most halvings of an [`UpdateOrder::Iterated`] update's step in search of a lower cost: a
/// step a 256th of Gauss-Newton's that still raises the cost ends the iteration.
pub const IEKF_MAX_HALVINGS: usize = 8;

/// An iterated update stops when its step in the robot and landmark estimates is below this
/// (in metres and radians, largest component).
pub const IEKF_TOLERANCE: f64 = 1e-6;

/// Where the measurement Jacobian of a landmark is evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Linearization {
    /// At the current estimate (the textbook EKF).
    #[default]
    Current,
    /// At the landmark's first estimate, the position it was initialised at, with the robot's
    /// current estimate (first-estimates Jacobians for landmarks; Huang, Mourikis & Roumeliotis
    /// 2008). The innovation still uses the current estimate. Every sighting of a landmark then
    /// linearises at the same landmark point, so the filter cannot gain information about the
    /// global heading from the drift of its own linearisation points.
    FirstEstimate,
    /// At the current estimate, then projected so that it cannot see a rotation of the whole
    /// world: the observability-constrained EKF (Huang, Mourikis & Roumeliotis 2010). Each
    /// robot's and landmark's *anchor* is where the linearised system's unobservable rotation
    /// moves it: a robot's follows the prediction Jacobians and no update; a landmark's is set
    /// from its robot's at initialisation. `H` is replaced by the nearest `H*` (Frobenius) with
    /// `H* N = 0` for the rotation and translations `N` at the anchors, so the filter gains no
    /// heading information the sightings do not hold, while every Jacobian is still taken at
    /// the best estimate.
    ObservabilityConstrained,
}

/// How sightings are matched to landmarks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum AssociationMode {
    /// The client names the landmark of every sighting.
    #[default]
    Known,
    /// Maximum likelihood per sighting, with mutual exclusion solved as an optimal assignment.
    Nearest,
    /// Joint compatibility branch and bound (Neira & Tardós 2001).
    Jcbb,
}

/// What a sighting's signature means.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub enum SignatureMode {
    /// Signatures are ignored.
    #[default]
    Ignore,
    /// A label that must match for association (a barcode, a class id).
    Label,
    /// A third landmark state component observed directly (the book's `s` in eq. 10.6); the
    /// state is then `3 + 3N`.
    State {
        /// The signature's measurement noise σ.
        std: f64,
    },
}

/// Gates and modes for association and outlier rejection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AssociationConfig {
    /// How sightings find their landmarks.
    pub mode: AssociationMode,
    /// χ² probability beyond which a matched sighting is rejected as an outlier; `1` disables.
    pub outlier_gate: f64,
    /// χ² probability inside which a sighting may match a landmark (unknown modes).
    pub match_gate: f64,
    /// χ² probability beyond which (for every landmark) a sighting starts a new landmark;
    /// between the two gates a sighting is ambiguous and dropped.
    pub new_landmark_gate: f64,
}

impl Default for AssociationConfig {
    fn default() -> Self {
        Self {
            mode: AssociationMode::Known,
            outlier_gate: 0.9999,
            match_gate: 0.99,
            new_landmark_gate: 0.9999,
        }
    }
}

/// Provisional landmarks and pruning (Thrun §10.3.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LandmarkPolicy {
    /// Consistent sightings a new feature needs before it joins the state; `1` adds it at once.
    pub confirm_after: u32,
    /// A provisional feature not seen again within this many steps is forgotten.
    pub provisional_timeout: u64,
    /// A provisional feature missed in more than this many scans in which it should have
    /// been seen is forgotten: real features recur scan after scan, clutter does not.
    pub provisional_max_misses: u32,
    /// Evidence-counter pruning; `None` keeps every landmark.
    pub prune: Option<PrunePolicy>,
    /// Where a feature waits for its confirmation (when `confirm_after` > 1): outside the state
    /// (the chapter's provisional list, whose sightings before the confirming one are not
    /// used) or tentatively inside it, from its first sighting.
    #[serde(default)]
    pub initiation: Initiation,
    /// Most landmarks the state may hold.
    pub max_landmarks: usize,
}

/// Where a feature waits for its confirmation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Initiation {
    /// In the provisional list, outside the state (Thrun §10.3.3): its position is averaged
    /// there, and it joins the state from the confirming sighting alone.
    #[default]
    Provisional,
    /// In the state from its first sighting, so that every sighting of it updates the map and
    /// the robot; confirmed after `confirm_after` sightings, and marginalised out (its rows and
    /// columns dropped, which is exact) when it is not seen again within
    /// `provisional_timeout` steps or is missed more than `provisional_max_misses` times.
    Tentative,
}

/// Thrun's evidence counter: +`hit` when seen, −`miss` when it should have been seen but was
/// not; a landmark whose counter falls below `threshold` is removed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrunePolicy {
    /// Added per sighting.
    pub hit: f64,
    /// Subtracted per scan in which the landmark was expected but not seen.
    pub miss: f64,
    /// Removal threshold.
    pub threshold: f64,
    /// Upper bound of the counter, so that a long-seen landmark can still be pruned.
    pub max: f64,
}

impl Default for PrunePolicy {
    fn default() -> Self {
        Self {
            hit: 1.0,
            miss: 1.0,
            threshold: -4.0,
            max: 10.0,
        }
    }
}

impl LandmarkPolicy {
    /// The policy of a session associating by `mode` that does not say: where its new
    /// features wait ([`LandmarkPolicy::default_initiation`]) and how many sightings confirm
    /// them ([`LandmarkPolicy::default_confirm_after`]); the rest is [`LandmarkPolicy::default`].
    pub fn session_default(mode: AssociationMode, local_area: bool) -> Self {
        let initiation = Self::default_initiation(mode, local_area);
        Self {
            confirm_after: Self::default_confirm_after(mode, initiation),
            initiation,
            ..Self::default()
        }
    }

    /// Where a session's new features wait when it does not say: tentatively in the state for
    /// `nearest` and `jcbb` (every sighting of a new feature counts: over 50 random worlds it
    /// maps closer to the named run than the chapter's list, `slamd eval random-worlds`), in
    /// the provisional list for `known` (a named landmark is confirmed at once, so there is
    /// nothing to wait for) and in the local-area mode (which does not run tentative features,
    /// see [`LocalAreaConfig::refusal`]).
    pub fn default_initiation(mode: AssociationMode, local_area: bool) -> Initiation {
        if mode == AssociationMode::Known || local_area {
            Initiation::Provisional
        } else {
            Initiation::Tentative
        }
    }

    /// Sightings a feature needs to be confirmed when the session does not say: 1 with known
    /// correspondences (a name is evidence enough), 3 on the provisional list, 5 for a
    /// tentative feature. A tentative feature's early sightings are used whatever this is, so
    /// it only sets how much evidence clutter must fake (5: measured over 50 random worlds,
    /// `slamd eval random-worlds`).
    pub fn default_confirm_after(mode: AssociationMode, initiation: Initiation) -> u32 {
        match (mode, initiation) {
            (AssociationMode::Known, _) => 1,
            (_, Initiation::Tentative) => 5,
            _ => 3,
        }
    }
}

impl Default for LandmarkPolicy {
    fn default() -> Self {
        Self {
            confirm_after: 1,
            provisional_timeout: 10,
            provisional_max_misses: 2,
            prune: None,
            initiation: Initiation::Provisional,
            max_landmarks: 10_000,
        }
    }
}

/// The sensor's visibility region, used to decide which landmarks could be seen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorRegion {
    /// Largest range the sensor reports \[m\]; `f64::INFINITY` when unlimited.
    pub max_range: f64,
    /// Full field-of-view angle centred on the sensor axis \[rad\]; `2π` sees all around.
    pub fov: f64,
}

impl Default for SensorRegion {
    fn default() -> Self {
        Self {
            max_range: f64::INFINITY,
            fov: std::f64::consts::TAU,
        }
    }
}

/// Everything that defines one filter except its robots: how it updates, associates, keeps
/// landmarks and what extra states it carries. The robots' models ([`RobotModel`]) are given to
/// [`crate::slam::EkfSlam::new`] beside it, one per robot, so one robot and many take the same
/// path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterConfig {
    /// Signature handling.
    pub signature: SignatureMode,
    /// Sequential, joint or iterated updates.
    pub update: UpdateOrder,
    /// Where landmark Jacobians are evaluated.
    #[serde(default)]
    pub linearization: Linearization,
    /// Association and gates.
    pub association: AssociationConfig,
    /// Provisional landmarks, pruning and limits.
    pub landmarks: LandmarkPolicy,
    /// Stochastic clones of past poses for a fixed-lag smoother; `None` keeps none.
    #[serde(default)]
    pub smoother: Option<SmootherConfig>,
    /// Online odometry calibration states for every robot; `None` keeps none (the book's
    /// EKF).
    #[serde(default)]
    pub calibration: Option<OdometryCalibration>,
    /// The exact local-area (compressed EKF) mode; `None` runs the dense filter.
    #[serde(default)]
    pub local_area: Option<LocalAreaConfig>,
    /// When the outlier gate refusing many named landmarks at once is taken to mean that the
    /// robot's estimate is wrong, not the names; `None` refuses every sighting past the gate
    /// (the book's EKF).
    #[serde(default)]
    pub gate_consensus: Option<GateConsensus>,
}

/// The outlier gate's refusals weighed together (joint updates, sightings named by the
/// client). One named sighting past the gate is a misread barcode or a wrong name, and is
/// refused. When sightings of `landmarks` distinct landmarks have been refused within
/// `window_s` seconds of a robot's control time, with no scan of that robot in between most of
/// whose sightings passed the gate, the names are not what is wrong: a filter that is confident and wrong about
/// its own pose refuses every landmark it sees, and refusing them is what keeps it wrong. Its
/// refused sightings are then applied with the ones that passed, scan by scan, until most of a
/// scan passes. A single landmark refused over and over (a misread, or a landmark mapped
/// wrong) counts once, and a misread beside its true reading does not count at all.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GateConsensus {
    /// Distinct landmarks whose refusals together mean the pose is lost (at least 2).
    pub landmarks: u32,
    /// Seconds of control time over which refusals are counted together.
    pub window_s: f64,
}

impl Default for GateConsensus {
    /// Three landmarks within one second: a misread names one landmark, and a robot whose
    /// camera sees one to three landmarks a scan (MRCLAM) takes about a second to refuse
    /// three; measured on Dataset 6 with `slamd replay mrclam --turn-scale` (docs/mrclam.md).
    fn default() -> Self {
        Self {
            landmarks: 3,
            window_s: 1.0,
        }
    }
}

/// Components of a robot's odometry calibration block.
pub const CALIBRATION_DIM: usize = 3;

/// Online odometry calibration: each robot carries `c = [ε_v, ε_ω, b_ω]` in the state, a
/// linear scale error, an angular scale error and an angular bias, and moves by the corrected
/// control (velocity model: `v·(1 + ε_v)`, `ω·(1 + ε_ω) + b_ω`; odometry model: the
/// translation scaled, both rotations scaled and `b_ω·dt/2` added to each; Ackermann: the speed
/// scaled, the steering angle scaled and `b_ω` added, in radians of steering). The block starts
/// at zero with `prior_std` and walks with `random_walk` (variance per second), so a scale that
/// drifts (a tyre, the floor) is followed. It is observable through the landmarks: a scale
/// error makes the path bend away from what the sightings say, and the correlation the
/// prediction builds between the block and the pose carries each update's correction into it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OdometryCalibration {
    /// Prior σ of `[ε_v, ε_ω, b_ω]` (dimensionless, dimensionless, rad/s); 0 pins one at 0.
    pub prior_std: [f64; CALIBRATION_DIM],
    /// Random-walk variance densities of the same, per second of control time.
    pub random_walk: [f64; CALIBRATION_DIM],
}

impl Default for OdometryCalibration {
    /// The linear scale with a prior of 5 % and a small angular bias (1 mrad/s); the angular
    /// scale pinned at 0. `slamd replay mrclam DIR --analyze` shows every MRCLAM robot's
    /// odometry overstating distance by 3-8 % and turn by 0-7 % with a bias of 1-5 mrad/s;
    /// estimating the linear scale and the bias helps every robot of Dataset 6 and an angular
    /// scale state hurts them all (docs/mrclam.md has the measurements: the start-from-standstill
    /// turn bursts, which are not a scale, are what it learns). A walk slow enough that a scale
    /// stays a scale over minutes.
    fn default() -> Self {
        Self {
            prior_std: [0.05, 0.0, 0.001],
            random_walk: [1e-6, 0.0, 1e-9],
        }
    }
}

/// The exact local-area mode (Guivant & Nebot's compressed EKF, see
/// `slam::filter::local_area`): steps touch only the robot and the landmarks of the current
/// area; the rest of the map is brought current exactly when the robot leaves it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LocalAreaConfig {
    /// Side of the square cell the robot stays in while an area lasts \[m\].
    pub cell: f64,
    /// How far beyond the cell the area's landmarks reach \[m\]; `None` takes the sensor's
    /// `max_range` plus a quarter of a cell (a cell when the range is unlimited). It must be
    /// at least the largest range a sighting can have, plus a slack for association's gate
    /// widening and for estimates moving while an area lasts, so that every landmark the
    /// robot can see (or consider) from inside the cell is active.
    pub margin: Option<f64>,
}

impl Default for LocalAreaConfig {
    fn default() -> Self {
        Self {
            cell: 20.0,
            margin: None,
        }
    }
}

impl OdometryCalibration {
    /// Whether a session associating by `mode` calibrates when it does not say, and with
    /// what: on (with [`OdometryCalibration::default_for`]) in `nearest` and `jcbb` sessions,
    /// off in `known` ones, which then stay exactly the book's EKF, and off in the local-area
    /// mode (`local_area`), which does not carry the calibration block's coupling in its
    /// accumulated terms (see [`LocalAreaConfig::refusal`]).
    pub fn session_default(
        mode: AssociationMode,
        model: &MotionModel,
        local_area: bool,
    ) -> Option<Self> {
        (mode != AssociationMode::Known && !local_area).then(|| Self::default_for(model))
    }

    /// The default for a robot moving by `model`: [`OdometryCalibration::default`], except
    /// that a car's bias (a steering offset, not a turn rate) is pinned at 0: nothing measured
    /// it, and on Victoria Park a free one costs 0.2 m (docs/mrclam.md).
    pub fn default_for(model: &MotionModel) -> Self {
        let d = Self::default();
        match model {
            MotionModel::Ackermann(_) => Self {
                prior_std: [d.prior_std[0], d.prior_std[1], 0.0],
                random_walk: [d.random_walk[0], d.random_walk[1], 0.0],
            },
            MotionModel::Velocity | MotionModel::Odometry => d,
        }
    }
}

impl LocalAreaConfig {
    /// The margin in effect for a sensor reaching `max_range`.
    pub fn margin_for(&self, max_range: f64) -> f64 {
        match self.margin {
            Some(m) => m,
            None if max_range.is_finite() => max_range + 0.25 * self.cell,
            None => self.cell,
        }
    }

    /// Why this configuration cannot run in the local-area mode with these robots: a stable
    /// code and the reason, or `None` when it can.
    pub fn refusal(
        config: &FilterConfig,
        robots: &[RobotModel],
    ) -> Option<(&'static str, &'static str)> {
        config.local_area?;
        if robots.len() > 1 {
            return Some((
                "local_area_multi_robot",
                "local_area: one robot only (every robot's pose would need its own area)",
            ));
        }
        if config.smoother.is_some() {
            return Some((
                "local_area_smoother",
                "local_area: not with a smoother (its keyframe clones are not tracked yet)",
            ));
        }
        if config.calibration.is_some() {
            return Some((
                "local_area_calibration",
                "local_area: not with motion.calibration (the accumulated terms do not yet carry \
                 the calibration block's coupling to the pose; turn calibration off)",
            ));
        }
        if config.landmarks.initiation == Initiation::Tentative {
            return Some((
                "local_area_tentative",
                "local_area: not with tentative initiation (a tentative landmark may be \
                 forgotten after the robot left its area)",
            ));
        }
        let bounded = robots.iter().all(|r| r.region.max_range.is_finite());
        let needs_range =
            config.association.mode != AssociationMode::Known || config.landmarks.prune.is_some();
        if needs_range && !bounded {
            return Some((
                "local_area_unbounded_range",
                "local_area: association and pruning need a finite sensor max_range",
            ));
        }
        None
    }
}

/// Most keyframe slots a robot may keep: each adds 3 components to the state.
pub const MAX_CLONE_SLOTS: usize = 256;

/// A fixed-lag smoother by stochastic cloning (Roumeliotis & Burdick 2002): each robot keeps
/// its last `slots` keyframe poses as extra 3-blocks of the one Gaussian, taken every
/// `keyframe_every` seconds of control time, so every later update corrects them through their
/// cross-covariances. The lag is `slots · keyframe_every`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SmootherConfig {
    /// Control time between keyframes \[s\], summed over the robot's controls' `dt`.
    pub keyframe_every: f64,
    /// Keyframe poses kept per robot.
    pub slots: usize,
    /// How a keyframe's time is judged. `true` for every session created since this rule: a
    /// keyframe is due once the control time since the last one comes within a relative
    /// [`KEYFRAME_TOLERANCE`] of `keyframe_every`, so ten steps of 0.1 s make one keyframe a
    /// second (summed in floating point they come to just under 1 s). `false` only for sessions
    /// stored before it, whose logs must replay as they ran: a strict comparison, which takes
    /// such a keyframe one step late.
    #[serde(default = "on_time")]
    pub on_time: bool,
}

/// Relative slack in the keyframe clock: far above the rounding of summed `dt`s (and of a
/// clock that has run for months), far below any keyframe spacing a user would notice.
pub const KEYFRAME_TOLERANCE: f64 = 1e-6;

fn on_time() -> bool {
    true
}

impl Default for FilterConfig {
    fn default() -> Self {
        Self {
            signature: SignatureMode::Ignore,
            update: UpdateOrder::Sequential,
            linearization: Linearization::Current,
            association: AssociationConfig::default(),
            landmarks: LandmarkPolicy::default(),
            smoother: None,
            calibration: None,
            local_area: None,
            gate_consensus: None,
        }
    }
}

/// What differs between the robots of one filter: how each moves, what it senses, and where
/// the marker other robots see on it sits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RobotModel {
    /// The kinematic model.
    pub motion: MotionModel,
    /// Control-space and pose-space motion noise.
    pub motion_noise: MotionNoise,
    /// Sensor noise and mounting.
    pub sensor: SensorModel,
    /// Range and field of view.
    pub region: SensorRegion,
    /// Where, in this robot's frame, other robots' sensors see it (a barcode, a beacon):
    /// the point a robot-to-robot sighting measures.
    pub marker: Vector2<f64>,
}

impl Default for RobotModel {
    /// A velocity-model robot with small control noise and the default sensor, seeing all
    /// around without a range limit, its marker at its origin.
    fn default() -> Self {
        Self {
            motion: MotionModel::Velocity,
            motion_noise: MotionNoise {
                alphas: [0.01, 0.001, 0.001, 0.01],
                pose_noise: Matrix3::zeros(),
            },
            sensor: SensorModel::default(),
            region: SensorRegion::default(),
            marker: Vector2::zeros(),
        }
    }
}

impl FilterConfig {
    /// Clone slots per robot (0 without a smoother).
    pub fn clone_slots(&self) -> usize {
        self.smoother.map_or(0, |s| s.slots)
    }

    /// Calibration components per robot (0 without calibration).
    pub fn calibration_dim(&self) -> usize {
        if self.calibration.is_some() {
            CALIBRATION_DIM
        } else {
            0
        }
    }

    /// State components per landmark.
    pub fn landmark_dim(&self) -> usize {
        match self.signature {
            SignatureMode::State { .. } => 3,
            _ => 2,
        }
    }
}

#[cfg(test)]
mod local_area_tests {
    use super::*;

    /// Each combination the local-area mode does not run has its own code; a plain known
    /// session with an unlimited range runs.
    #[test]
    fn refusals_name_the_combination() {
        let on = FilterConfig {
            local_area: Some(LocalAreaConfig::default()),
            ..FilterConfig::default()
        };
        let one = [RobotModel::default()];
        let two = [RobotModel::default(); 2];
        assert_eq!(LocalAreaConfig::refusal(&on, &one), None);
        assert_eq!(
            LocalAreaConfig::refusal(&FilterConfig::default(), &two),
            None
        );
        let code = |c: &FilterConfig, robots: &[RobotModel]| {
            LocalAreaConfig::refusal(c, robots).map(|r| r.0)
        };
        assert_eq!(code(&on, &two), Some("local_area_multi_robot"));
        let mut c = on.clone();
        c.smoother = Some(SmootherConfig {
            keyframe_every: 1.0,
            slots: 2,
            on_time: true,
        });
        assert_eq!(code(&c, &one), Some("local_area_smoother"));
        let mut c = on.clone();
        c.landmarks.initiation = Initiation::Tentative;
        assert_eq!(code(&c, &one), Some("local_area_tentative"));
        let mut c = on.clone();
        c.calibration = Some(OdometryCalibration::default());
        assert_eq!(code(&c, &one), Some("local_area_calibration"));
        let mut c = on.clone();
        c.association.mode = AssociationMode::Nearest;
        assert_eq!(code(&c, &one), Some("local_area_unbounded_range"));
        let mut ranged = RobotModel::default();
        ranged.region.max_range = 30.0;
        assert_eq!(code(&c, &[ranged]), None);
        assert_eq!(LocalAreaConfig::default().margin_for(30.0), 35.0);
        assert_eq!(LocalAreaConfig::default().margin_for(f64::INFINITY), 20.0);
    }
}
