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
//! **Several robots.** A single-robot filter is a fleet of one: the state is
//! `[pose_0 … pose_{R−1} | clones | landmarks]` (see [`super::layout`]), 3 components per pose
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
//! `update::prepare_iterated`) before the one O(n²) downdate; `Linearization::FirstEstimate` takes each
//! landmark's Jacobian at the position it was initialised at; `Linearization::ObservabilityConstrained`
//! projects each Jacobian so that it cannot see a rotation of the whole world, at anchors that
//! predictions move and updates do not (see `jacobian`); the sensor's σr may grow with the
//! predicted range.
//!
//! **New landmarks** come from the inverse sensor model `m = f(μ_r, z)` with Jacobians `G_r`,
//! `G_z`: `P_mm = G_r P_rr G_rᵀ + G_z Q G_zᵀ`, `P_m· = G_r P_r·`. The initialising sighting is not
//! used again as an update.
//!
//! **Where things are.** `input` checks a step before anything changes; `predict` moves a
//! robot; `jacobian` linearises every kind of sighting, the one place a measurement Jacobian
//! is assembled; `update` turns linearisations into gated EKF updates; `augment` adds and
//! removes landmarks; `keyframes` clones poses for the smoother; `snapshot` saves and
//! restores a filter; `outcome` holds what a step reports. This file holds the filter and the
//! step that runs them in order.

mod augment;
mod closure;
mod consensus;
mod input;
pub(crate) mod jacobian;
mod keyframes;
pub mod local_area;
mod outcome;
mod predict;
mod snapshot;
pub(crate) mod update;

use std::collections::HashMap;

use nalgebra::{DMatrix, Matrix2, Matrix3, Vector2, Vector3};

use super::chi2;
use super::config::{AssociationMode, FilterConfig, Linearization, RobotModel, UpdateOrder};
use super::geometry::{wrap_angle, Pose2};
use super::layout::StateLayout;
use super::measurement::Observation;
use super::motion::Control;
use super::state::GaussianState;

pub use closure::{HeldClosure, CLOSURE_CONFIRM_SCANS, CLOSURE_PRECISION_RATIO};
pub use consensus::GateRecord;
pub use input::{
    is_valid_landmark_name, InputError, RobotSighting, MAX_LANDMARK_NAME_CHARS, MAX_MEASUREMENT,
};
pub use keyframes::CloneRing;
pub use outcome::{
    FilterStats, KeyframeTaken, Landmark, LandmarkId, RejectReason, SightingOutcome,
    SightingStatus, StepReport, UpdateError,
};
pub use snapshot::{FilterSnapshot, SnapshotError};
use update::Matched;

/// Largest magnitude of a mean or covariance entry below which a batch is applied without a
/// trial run (see [`EkfSlam::may_overflow`]): 150 orders of magnitude short of overflow.
pub const SAFE_MAGNITUDE: f64 = 1e150;

/// A control component times `max(dt, 1)`, or a `dt` \[s\], above which a batch gets a trial run
/// (see [`EkfSlam::may_overflow`]): no robot moves a kilometre or a kiloradian in one step.
pub const SAFE_CONTROL: f64 = 1e3;

/// The EKF-SLAM filter of one or more robots and their shared map.
#[derive(Debug, Clone)]
pub struct EkfSlam {
    /// Fixed at creation: what every robot shares (signatures, updates, association, map
    /// policy, smoother).
    config: FilterConfig,
    /// Per robot, in state order: how it moves and senses.
    robots: Vec<RobotModel>,
    /// Where each component sits in `state`.
    layout: StateLayout,
    /// Mean and covariance, laid out by `layout`; landmarks in `landmarks` order.
    state: GaussianState,
    /// Landmark metadata, parallel to the state's landmark blocks.
    landmarks: Vec<Landmark>,
    /// Name → slot in `landmarks`.
    index: HashMap<LandmarkId, usize>,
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
    /// The local-area mode's passive part and accumulated terms while an area lasts; `state`,
    /// `landmarks` and `index` then hold the active part only (see [`local_area`]).
    area: Option<Box<local_area::LocalArea>>,
    /// Areas entered so far (the local-area mode's global updates, plus its first entry).
    area_changes: u64,
    /// Per robot, its recent gate refusals, with [`GateConsensus`](super::config::GateConsensus)
    /// on; empty without it.
    gate_records: Vec<GateRecord>,
    /// Sightings held back as unconfirmed loop closures (tentative initiation; see
    /// [`closure`]).
    held_closures: Vec<HeldClosure>,
    /// Per robot, its anchor: the position the unobservable rotation of the linearised system
    /// is taken about, moved by each prediction's Jacobian and by no update (see
    /// [`Linearization::ObservabilityConstrained`]); empty with any other linearisation.
    anchors: Vec<Vector2<f64>>,
}

impl EkfSlam {
    /// A filter of one or more robots, each with its model, initial pose and pose covariance
    /// (the robots start uncorrelated), and an empty map. `robots` must not be empty; a
    /// single-robot filter is a fleet of one. The models are the only place the filter reads
    /// how a robot moves and senses: `config` says nothing about the robots.
    pub fn new(config: FilterConfig, robots: &[(RobotModel, Pose2, Matrix3<f64>)]) -> Self {
        assert!(!robots.is_empty(), "a filter needs a robot");
        let layout = StateLayout::new(&config, robots.len());
        let slots = layout.clone_slots();
        let n = layout.dim(0);
        let mut p = DMatrix::zeros(n, n);
        let mut mean = Vec::with_capacity(n);
        for (r, (_, pose, cov)) in robots.iter().enumerate() {
            mean.extend([pose.x, pose.y, pose.theta]);
            let o = layout.robot(r);
            p.view_mut((o, o), (3, 3)).copy_from(cov);
        }
        // Every clone starts as an exact copy of its robot's initial pose (J = [I; I]).
        for (r, (_, pose, cov)) in robots.iter().enumerate() {
            for k in 0..slots {
                mean.extend([pose.x, pose.y, pose.theta]);
                let (o, c) = (layout.robot(r), layout.clone(r, k));
                for (a, b) in [(c, o), (o, c)] {
                    p.view_mut((a, b), (3, 3)).copy_from(cov);
                }
                for k2 in 0..slots {
                    p.view_mut((c, layout.clone(r, k2)), (3, 3)).copy_from(cov);
                }
            }
        }
        // Every calibration block starts at zero (the odometry as it reports) with its prior.
        if let Some(cal) = config.calibration {
            for r in 0..robots.len() {
                let a = layout.calibration(r);
                mean.extend([0.0; super::config::CALIBRATION_DIM]);
                for (k, s) in cal.prior_std.iter().enumerate() {
                    p[(a + k, a + k)] = s * s;
                }
            }
        }
        let ring = CloneRing {
            next: 1 % slots.max(1),
            filled: 1,
            ..CloneRing::default()
        };
        let clones = if slots > 0 {
            vec![ring; robots.len()]
        } else {
            Vec::new()
        };
        let state = GaussianState::new(mean, &p);
        let gate_records = match config.gate_consensus {
            Some(_) => vec![GateRecord::default(); robots.len()],
            None => Vec::new(),
        };
        let anchors = match config.linearization {
            Linearization::ObservabilityConstrained => {
                robots.iter().map(|r| Vector2::new(r.1.x, r.1.y)).collect()
            }
            _ => Vec::new(),
        };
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
            layout,
            state,
            landmarks: Vec::new(),
            index: HashMap::new(),
            next_auto_id: 0,
            provisional: Vec::new(),
            clones,
            stats: FilterStats::default(),
            outlier_threshold,
            refused_non_finite: false,
            area: None,
            area_changes: 0,
            gate_records,
            held_closures: Vec::new(),
            anchors,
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

    /// Robot `r`'s anchor, where the linearised system's unobservable rotation moves it:
    /// `Some` only with [`Linearization::ObservabilityConstrained`].
    pub fn robot_anchor(&self, r: usize) -> Option<Vector2<f64>> {
        self.anchors.get(r).copied()
    }

    /// The configuration.
    pub fn config(&self) -> &FilterConfig {
        &self.config
    }

    /// Where each component of the state sits.
    pub fn layout(&self) -> &StateLayout {
        &self.layout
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

    /// Robot `r`'s pose estimate.
    pub fn robot_pose(&self, r: usize) -> Pose2 {
        let o = self.layout.robot(r);
        let m = self.state.mean();
        Pose2 {
            x: m[o],
            y: m[o + 1],
            theta: m[o + 2],
        }
    }

    /// Robot `r`'s 3×3 pose covariance.
    pub fn robot_covariance(&self, r: usize) -> Matrix3<f64> {
        let o = self.layout.robot(r);
        Matrix3::from_fn(|i, j| self.state.p(o + i, o + j))
    }

    /// Robot `r`'s odometry calibration `[ε_v, ε_ω, b_ω]` and its covariance; `None` without
    /// calibration.
    pub fn calibration(&self, r: usize) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        (self.layout.calibration_dim() > 0).then(|| {
            let a = self.layout.calibration(r);
            let m = self.state.mean();
            (
                Vector3::new(m[a], m[a + 1], m[a + 2]),
                Matrix3::from_fn(|i, j| self.state.p(a + i, a + j)),
            )
        })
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

    /// Mean position of landmark `slot`.
    pub fn landmark_position(&self, slot: usize) -> Vector2<f64> {
        let o = self.layout.landmark(slot);
        Vector2::new(self.state.mean()[o], self.state.mean()[o + 1])
    }

    /// 2×2 position covariance of landmark `slot`.
    pub fn landmark_covariance(&self, slot: usize) -> Matrix2<f64> {
        let o = self.layout.landmark(slot);
        Matrix2::new(
            self.state.p(o, o),
            self.state.p(o, o + 1),
            self.state.p(o + 1, o),
            self.state.p(o + 1, o + 1),
        )
    }

    /// One step of robot `r` (0 in a single-robot filter): predict it with `control` (if any),
    /// apply its landmark sightings (associated and augmented at its pose), then its
    /// robot-to-robot sightings in order. Validates first; on error nothing has changed.
    pub fn step(
        &mut self,
        r: usize,
        control: Option<&Control>,
        obs: &[Observation],
        robots: &[RobotSighting],
    ) -> Result<StepReport, InputError> {
        if r >= self.robots.len() {
            return Err(InputError::BadRobot { index: 0, robot: r });
        }
        self.validate(r, control, obs, robots)?;
        if self.config.association.mode == AssociationMode::Known {
            let would = self.landmark_count() + self.new_names(obs.iter());
            let limit = self.config.landmarks.max_landmarks;
            if would > limit {
                return Err(InputError::TooManyLandmarks { would, limit });
            }
        }
        Ok(self.step_unchecked(r, control, obs, robots))
    }

    /// [`EkfSlam::step`] for input that has passed [`EkfSlam::validate`].
    pub fn step_unchecked(
        &mut self,
        r: usize,
        control: Option<&Control>,
        obs: &[Observation],
        robots: &[RobotSighting],
    ) -> StepReport {
        self.refused_non_finite = false;
        if let Some(u) = control {
            self.gate_clock(r, u.dt());
            // Only a numerical overflow (absurd noise settings) can refuse a validated control;
            // the step then keeps its sightings and counts the refusal instead of panicking.
            let g = self.area.is_some().then(|| {
                let model = self.robots[r];
                model.motion.step(&self.robot_pose(r), u).map(|s| s.g)
            });
            match self.predict(r, u) {
                Err(_) => self.stats.refused_controls += 1,
                Ok(()) => {
                    if let (Some(area), Some(Ok(g))) = (self.area.as_mut(), g) {
                        area.predicted(self.layout.robot(r), &g);
                    }
                }
            }
        }
        // After the prediction: the sightings are taken from the predicted pose, which the
        // area's cell must hold.
        self.keep_area(r, obs.iter().filter_map(|o| o.landmark.as_deref()));
        self.stats.steps += 1;
        let mut outcomes: Vec<Option<SightingOutcome>> = vec![None; obs.len()];
        let plan = self.plan(r, obs, &mut outcomes);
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
        super::landmarks::settle_tentative(self, &outcomes);
        let merged = super::landmarks::merge_duplicates(self, &outcomes);
        let forgotten = if obs.is_empty() {
            Vec::new()
        } else {
            super::landmarks::age_provisional(self, r)
        };
        let mut pruned = if self.config.landmarks.prune.is_some() && !obs.is_empty() {
            super::landmarks::prune(self, r, &outcomes)
        } else {
            Vec::new()
        };
        pruned.extend(merged);
        pruned.extend(forgotten);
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

    /// What each of robot `r`'s sightings goes to, in input order: a named sighting to its
    /// landmark's slot or (`None`) a creation; unnamed ones through association, which decides
    /// some outright (their outcomes go to `outcomes`) and matches the others.
    fn plan(
        &mut self,
        r: usize,
        obs: &[Observation],
        outcomes: &mut [Option<SightingOutcome>],
    ) -> Vec<(usize, Option<usize>)> {
        let mut plan: Vec<(usize, Option<usize>)> = Vec::with_capacity(obs.len());
        let mut unnamed = Vec::new();
        for (i, o) in obs.iter().enumerate() {
            match &o.landmark {
                Some(name) => plan.push((i, self.slot(name))),
                None => unnamed.push(i),
            }
        }
        if !obs.is_empty() {
            // A step without sightings is no scan: it neither confirms nor ages a held one.
            self.age_held_closures(r);
        }
        if !unnamed.is_empty() {
            let assoc = super::association::associate(self, r, obs, &unnamed);
            for a in assoc {
                match a {
                    super::association::Assignment::Match { obs: i, slot } => {
                        match self.hold_closure(r, slot, &obs[i]) {
                            Some(held) => {
                                self.count(&held);
                                outcomes[i] = Some(held);
                            }
                            None => plan.push((i, Some(slot))),
                        }
                    }
                    super::association::Assignment::Outcome { obs: i, outcome } => {
                        self.count(&outcome);
                        outcomes[i] = Some(outcome)
                    }
                }
            }
            plan.sort_by_key(|p| p.0);
        }
        plan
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
            match self.nis(r, slot, o) {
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
        for i in self.overrides_for_scan(r, obs, outcomes, accepted.len()) {
            let slot = plan
                .iter()
                .find_map(|&(k, slot)| (k == i).then_some(slot).flatten())
                .expect("a refused sighting was matched");
            accepted.push(Matched { slot, obs: &obs[i] });
            accepted_idx.push(i);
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
        match self.add_landmark(r, obs.landmark.as_deref().map(LandmarkId::from), obs) {
            Ok(id) => SightingOutcome {
                status: SightingStatus::Created,
                landmark: Some(id),
                nis: None,
                reason: None,
            },
            Err(reason) => {
                self.rejected(obs.landmark.as_deref().map(LandmarkId::from), None, reason)
            }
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

    /// Features seen but not yet confirmed: outside the state, or (tentative initiation) landmarks
    /// of the state under the same names.
    pub fn provisional(&self) -> &[super::landmarks::Provisional] {
        &self.provisional
    }

    /// Per landmark slot, whether it is tentative: in the state, not yet confirmed.
    pub fn tentative_slots(&self) -> Vec<bool> {
        let mut out = vec![false; self.landmarks.len()];
        for p in &self.provisional {
            if let Some(&slot) = self.index.get(&p.id) {
                out[slot] = true;
            }
        }
        out
    }

    pub(crate) fn provisional_mut(&mut self) -> &mut Vec<super::landmarks::Provisional> {
        &mut self.provisional
    }

    pub(crate) fn stats_mut(&mut self) -> &mut FilterStats {
        &mut self.stats
    }

    pub(crate) fn landmarks_mut(&mut self) -> &mut [Landmark] {
        &mut self.landmarks
    }

    /// NEES of robot `r`'s pose against the truth: `eᵀ P_rr⁻¹ e`, heading error wrapped.
    pub fn pose_nees(&self, r: usize, truth: &Pose2) -> f64 {
        let p = self.robot_pose(r);
        let e = nalgebra::Vector3::new(
            p.x - truth.x,
            p.y - truth.y,
            wrap_angle(p.theta - truth.theta),
        );
        match self.robot_covariance(r).cholesky() {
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
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A prediction whose covariance would overflow is refused before anything is written:
    /// the state stays bit for bit and the step says so; a sane control still applies.
    #[test]
    fn an_overflowing_prediction_changes_nothing_and_is_reported() {
        let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, 1e290));
        let config = FilterConfig::default();
        let mut f = EkfSlam::new(
            config.clone(),
            &[(RobotModel::default(), Pose2::default(), cov)],
        );
        let huge = Control::Velocity {
            v: 1e6,
            w: 1e-6,
            dt: 1e6,
        };
        assert!(f.may_overflow([Some(&huge)]));
        let before = f.snapshot();
        let r = f.step_unchecked(0, Some(&huge), &[], &[]);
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
        let r = f.step_unchecked(0, Some(&sane), &[], &[]);
        assert!(!r.non_finite);
        assert!(f.snapshot().covariance_lower.iter().all(|v| v.is_finite()));
        let model = RobotModel::default();
        let small = EkfSlam::new(config, &[(model, Pose2::default(), Matrix3::identity())]);
        assert!(!small.may_overflow([Some(&sane)]));
    }
}
