//! Updates: a linearised measurement (see [`super::jacobian`]) turned into a gated EKF update,
//! prepared in O(n·k) and applied in one O(n²·k) pass (see the equations in [`super`]).

use nalgebra::{DMatrix, DVector, Vector2, Vector5};

use super::jacobian::{Linearized, Stacked};
use super::{
    EkfSlam, LandmarkId, RejectReason, RobotSighting, SightingOutcome, SightingStatus, UpdateError,
};
use crate::slam::chi2;
use crate::slam::config::{
    SignatureMode, UpdateOrder, IEKF_MAX_HALVINGS, IEKF_MAX_ITERATIONS, IEKF_TOLERANCE,
};
use crate::slam::geometry::{wrap_angle, Pose2};
use crate::slam::measurement::Observation;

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
    /// `H` and `L⁻¹`, kept only while a local area lasts (its accumulation needs them).
    tracked: Option<super::local_area::Tracked>,
}

/// One sighting matched to landmark slot `slot`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Matched<'a> {
    pub(crate) slot: usize,
    pub(crate) obs: &'a Observation,
}

impl EkfSlam {
    /// Builds the stacked update for robot `r`'s sightings `items` at the current mean.
    /// O(n·k·c).
    pub(crate) fn prepare(&self, r: usize, items: &[Matched<'_>]) -> Result<Prepared, UpdateError> {
        let mut stack = Stacked::with_rows(items.len() * self.layout.landmark_dim());
        for it in items {
            let lin = self.linearize(r, it.slot).ok_or(UpdateError::Degenerate)?;
            let ds = match lin.dim() {
                3 => lin.signature_innovation(it.obs, self.state.mean()),
                _ => 0.0,
            };
            stack.push(&lin, lin.innovation(it.obs), ds);
        }
        self.prepare_rows(&stack)
    }

    /// The update for robot `a`'s sighting of robot `b`: `H` over both poses' 6 columns.
    fn prepare_robot(&self, a: usize, s: &RobotSighting) -> Result<Prepared, UpdateError> {
        let stack = self
            .linearize_robot_sighting(a, s)
            .ok_or(UpdateError::Degenerate)?;
        self.prepare_rows(&stack)
    }

    /// The update for a stacked measurement (sparse rows of `H`, innovation, diagonal noise):
    /// the kernel every update shares.
    pub(crate) fn prepare_rows(&self, stack: &Stacked) -> Result<Prepared, UpdateError> {
        let rows = &stack.rows;
        let (nu, q) = (stack.nu(), stack.q());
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
        let s = (&s + s.transpose()) * 0.5 + DMatrix::from_diagonal(&q);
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
        let tracked = self.area.is_some().then(|| super::local_area::Tracked {
            rows: rows.clone(),
            linv,
        });
        Ok(Prepared {
            w,
            white,
            nis,
            dof: k,
            tracked,
        })
    }

    /// Applies a prepared update: O(n²·k).
    pub(crate) fn apply(&mut self, p: Prepared) {
        self.stats.nis_sum += p.nis;
        self.stats.nis_count += 1;
        self.correct(p);
    }

    /// The state change of a prepared update, without counting it as a sighting's: O(n²·k).
    pub(crate) fn correct(&mut self, p: Prepared) {
        let dx = &p.w * &p.white;
        let m = self.state.mean_mut();
        for (mi, d) in m.iter_mut().zip(dx.iter()) {
            *mi += d;
        }
        for i in self.layout.headings() {
            m[i] = wrap_angle(m[i]);
        }
        if let (Some(area), Some(t)) = (self.area.as_mut(), &p.tracked) {
            area.updated(t, &p.w, &p.white);
        }
        self.state.downdate(p.w.as_slice(), p.dof);
    }

    /// The outlier threshold for a `k`-dimensional innovation.
    pub(super) fn outlier_threshold(&self, k: usize) -> f64 {
        if k < self.outlier_threshold.len() {
            self.outlier_threshold[k]
        } else {
            chi2::quantile(self.config.association.outlier_gate, k)
        }
    }

    /// Updates both poses with robot `a`'s sighting of another robot, gated.
    pub(super) fn update_robot(&mut self, a: usize, s: &RobotSighting) -> SightingOutcome {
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
            UpdateOrder::Iterated if self.layout.landmark_dim() == 2 => {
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
    /// Gauss-Newton on the cost `J(x) = |z − h(x)|²_R + |x − x̄|²_P` over the robot and
    /// landmark block `x_C` only, with `P_CC` (5×5) and `R` fixed at the prior's predicted
    /// range. The Gauss-Newton point from `xᵢ` is
    ///
    /// ```text
    /// x_gn = x̄ + P_CC Hᵢᵀ Sᵢ⁻¹ νᵢ,   νᵢ = z − h(xᵢ) − Hᵢ (x̄ − xᵢ),   Sᵢ = Hᵢ P_CC Hᵢᵀ + R
    /// ```
    ///
    /// and from `x₀ = x̄` it is the EKF update.
    ///
    /// Undamped (the book's iteration), Gauss-Newton diverges where `h` bends sharply over the
    /// prior: a landmark a few decimetres from the robot, whose bearing Jacobian goes as `1/r`.
    /// On random worlds one such sighting threw the robot 5 m. So each step is damped (the
    /// line-search IEKF of Skoglund, Hendeby & Axehill 2015): `xᵢ₊₁ = xᵢ + α (x_gn − xᵢ)` with
    /// the largest `α` of 1, ½, ¼, … ([`IEKF_MAX_HALVINGS`]) that lowers `J`. It stops when the
    /// step is below [`IEKF_TOLERANCE`], when no `α` lowers `J`, or after
    /// [`IEKF_MAX_ITERATIONS`]. The sighting is gated, and its NIS reported, as `J(x*)` at the
    /// answer: the NIS itself for a linear `h`, and for a nonlinear one what the EKF's NIS at
    /// the prior cannot see (a clutter return the prior's linearisation let through, which
    /// the iteration would then fit by dragging the robot 8 m). Where there is no `J`, it is
    /// the EKF's NIS.
    ///
    /// The whole state then takes one update with `H` at the answer `x*` and the innovation
    /// `ν* = S (H P_CC Hᵀ)⁻¹ H (x* − x̄)`, whose gain moves `x_C` to the point of its range
    /// nearest `x*` in `P_CC`'s metric (exactly `x*` at a stationary point of `J`, where
    /// `ν*` is the `νᵢ` above) and the rest of the mean by the same gain; P is downdated once:
    /// O(n²) as the EKF. Where `P_CC` is not positive definite there is no `J` to judge a step
    /// by, and the iteration runs undamped.
    fn prepare_iterated(
        &self,
        robot: usize,
        slot: usize,
        obs: &Observation,
    ) -> Result<Prepared, UpdateError> {
        let o = self.layout.landmark(slot);
        let ro = self.layout.robot(robot);
        let idx = [ro, ro + 1, ro + 2, o, o + 1];
        let pcc = self.state.block(&idx);
        let pcc = nalgebra::Matrix5::from_fn(|r, c| pcc[(r, c)]);
        let prior = Vector5::from_fn(|r, _| self.state.mean()[idx[r]]);
        let r = self
            .linearize(robot, slot)
            .ok_or(UpdateError::Degenerate)?
            .noise;
        let diff = |a: &Vector5<f64>, b: &Vector5<f64>| {
            let mut d = a - b;
            d[2] = wrap_angle(d[2]);
            d
        };
        // The linearisation at x, with R kept at the prior's, and ν = z − h(x) − H (x̄ − x).
        let at = |x: &Vector5<f64>| -> Result<(Linearized, Vector2<f64>), UpdateError> {
            let pose = Pose2::new(x[0], x[1], x[2]);
            let mut lin = self
                .linearize_at(robot, slot, &pose, &Vector2::new(x[3], x[4]))
                .ok_or(UpdateError::Degenerate)?;
            lin.noise = r;
            let dx = diff(&prior, x);
            let h = lin.h_robot * dx.fixed_rows::<3>(0) + lin.h_landmark * dx.fixed_rows::<2>(3);
            let nu = lin.innovation(obs) - h;
            Ok((lin, Vector2::new(nu[0], wrap_angle(nu[1]))))
        };
        let h_of = |lin: &Linearized| {
            let mut h = nalgebra::Matrix2x5::zeros();
            h.fixed_view_mut::<2, 3>(0, 0).copy_from(&lin.h_robot);
            h.fixed_view_mut::<2, 2>(0, 3).copy_from(&lin.h_landmark);
            h
        };
        let (p_inv, r_inv) = (pcc.cholesky().map(|c| c.inverse()), r.try_inverse());
        // J at x, from the prediction there; `None` without a metric to judge by.
        let cost = |x: &Vector5<f64>, lin: &Linearized| -> Option<f64> {
            let (p_inv, r_inv) = (p_inv.as_ref()?, r_inv.as_ref()?);
            let (dx, dz) = (diff(x, &prior), lin.innovation(obs));
            Some(dx.dot(&(p_inv * dx)) + dz.dot(&(r_inv * dz)))
        };
        let (mut x, mut lin_x) = (prior, at(&prior)?);
        let mut j_x = cost(&x, &lin_x.0);
        let mut nis0 = None;
        for _ in 0..IEKF_MAX_ITERATIONS {
            let (lin, nu) = &lin_x;
            let h = h_of(lin);
            let pht = pcc * h.transpose();
            let s_inv = (h * pht + lin.noise)
                .try_inverse()
                .ok_or(UpdateError::NotPositiveDefinite)?;
            let nis = nu.dot(&(s_inv * nu));
            if !nis.is_finite() {
                return Err(UpdateError::NotPositiveDefinite);
            }
            nis0.get_or_insert(nis);
            let gn = prior + pht * (s_inv * nu);
            let step = diff(&gn, &x);
            let mut taken = None;
            let mut alpha = 1.0;
            for _ in 0..=IEKF_MAX_HALVINGS {
                let mut next = x + step * alpha;
                next[2] = wrap_angle(next[2]);
                // A trial point with the landmark on the sensor has no h: a shorter step.
                let Ok(lin_next) = at(&next) else {
                    alpha *= 0.5;
                    continue;
                };
                let j_next = cost(&next, &lin_next.0);
                match (j_next, j_x) {
                    (Some(jn), Some(j)) if jn >= j => alpha *= 0.5,
                    _ => {
                        taken = Some((next, lin_next, j_next));
                        break;
                    }
                }
            }
            let Some((next, lin_next, j_next)) = taken else {
                break;
            };
            let moved = (step * alpha).amax();
            (x, lin_x, j_x) = (next, lin_next, j_next);
            if moved < IEKF_TOLERANCE {
                break;
            }
        }
        // The innovation whose gain brings x_C nearest x* (see above).
        let (lin, _) = lin_x;
        let h = h_of(&lin);
        let hph = h * pcc * h.transpose();
        let s = hph + lin.noise;
        let nu = hph
            .try_inverse()
            .map(|hph_inv| s * hph_inv * (h * diff(&x, &prior)))
            .ok_or(UpdateError::NotPositiveDefinite)?;
        let mut stack = Stacked::default();
        stack.push(&lin, nu, 0.0);
        let mut p = self.prepare_rows(&stack)?;
        // Gated and reported: J at the answer (see above), or the EKF's NIS without a J.
        p.nis = j_x.or(nis0).expect("at least one iteration");
        Ok(p)
    }

    pub(super) fn label_mismatch(
        &mut self,
        slot: usize,
        obs: &Observation,
    ) -> Option<SightingOutcome> {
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

    pub(super) fn seen(&mut self, slot: usize) {
        self.stats.updates += 1;
        let lm = &mut self.landmarks[slot];
        lm.observations += 1;
        if let Some(p) = self.config.landmarks.prune {
            lm.evidence = (lm.evidence + p.hit).min(p.max);
        }
    }

    pub(crate) fn rejected(
        &mut self,
        landmark: Option<LandmarkId>,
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
}
