//! The exact local-area mode: Guivant & Nebot's compressed EKF (IEEE T-RA 17(3), 2001).
//!
//! **The split.** Order the state as `x = [x_A; x_B]`: the *active* part `A` is the robot's
//! pose and the landmarks of the current area, the *passive* part `B` the rest of the map.
//! While the robot stays in its cell, no sighting touches `B` (the area holds every landmark
//! within sensor range of anywhere in the cell), so every Jacobian is `H = [H_A 0]` and every
//! motion Jacobian is `F = diag(F_A, I)`. Write `P_AB(0)`, `P_BB(0)`, `x_B(0)` for the blocks
//! at the moment the area was entered.
//!
//! **The accumulation.** Claim: at every later time
//!
//! ```text
//! P_AB = Φ P_AB(0)      P_BB = P_BB(0) − P_BA(0) ψ P_AB(0)      x_B = x_B(0) + P_BA(0) θ
//! ```
//!
//! with `Φ = I`, `ψ = 0`, `θ = 0` at entry (`Φ`: `n_A × n_A(0)`, `ψ`: `n_A(0) × n_A(0)`
//! symmetric, `θ`: `n_A(0)`). It holds after each operation of the filter:
//!
//! - *Prediction* `P_AB ← F_A P_AB`: `Φ ← F_A Φ` (only the robot's three rows change).
//! - *Update* with whitened gain `W = P Hᵀ L⁻ᵀ` (`S = L Lᵀ`) and whitened innovation
//!   `w = L⁻¹ ν`, as the dense filter computes them (see [`super`]). The passive rows of `W`
//!   are `W_B = P_BA H_Aᵀ L⁻ᵀ = P_BA(0) Mᵀ` with `M = L⁻¹ H_A Φ` (`k × n_A(0)`), so the dense
//!   update `P ← P − W Wᵀ`, `x ← x + W w` is, block by block,
//!
//!   ```text
//!   P_AA ← P_AA − W_A W_Aᵀ                       (what the active filter does)
//!   P_AB ← P_AB − W_A W_Bᵀ = (Φ − W_A M) P_AB(0)   ⇒  Φ ← Φ − W_A M
//!   P_BB ← P_BB − W_B W_Bᵀ                        ⇒  ψ ← ψ + Mᵀ M
//!   x_B  ← x_B + W_B w                            ⇒  θ ← θ + Mᵀ w
//!   ```
//!
//!   O(n_A·n_A(0)·k) per update: what the active update costs, not what the map costs.
//! - *A new landmark* `m = f(x_r, z)` gets `P_mB = G_r P_rB = (G_r Φ_r) P_AB(0)`: a new row
//!   `G_r Φ_r` of `Φ` (zero for a signature component, which starts uncorrelated).
//! - *A removed landmark* (pruning, merging) is marginalised out: its rows of `Φ` go.
//!
//! **The global update.** When the robot leaves its cell (or a named sighting is of a passive
//! landmark) the three formulas are applied once: `P_BB` by one rank-`n_A(0)` product over the
//! lower triangle (the kernel a dense joint update of that rank uses), `P_AB` and `x_B` by
//! `O(n·n_A²)` products; then a new area is chosen ahead of the robot. Nothing is approximated
//! beyond the EKF's own linearisation: each step is the dense step's algebra regrouped, so the
//! two differ by rounding only (`tests/estimator/local_area.rs`).
//!
//! **Storage.** The full state stays in one buffer, as it was at entry (its active block goes
//! stale); the filter's own state is the active part `[x_A, P_AA]`, gathered from it, so the
//! whole filter (prediction, association, updates, augmentation, pruning) runs unchanged on
//! `n_A` components. P is never copied: at the global update the active block and the
//! `n_A × n_B` cross block are written back in place, removed landmarks are compacted out
//! and new ones appended, in the dense filter's order.
//!
//! **Reads on the side.** [`EkfSlam::dense`] (a copy brought current) and
//! [`EkfSlam::dense_mean`] / [`EkfSlam::dense_block`] (the formulas above, evaluated without
//! writing anything) give what the dense filter would hold now, so the filter's state never
//! depends on when reads came. [`EkfSlam::area_view`] gives the map as a reader can evaluate
//! it without the filter ([`AreaView`]): what is constant while the area lasts is gathered
//! once when it begins and shared, `U = P_BA(0)` among it, which the global update reads too.

mod global;
mod reads;
mod view;

use std::collections::HashSet;
use std::sync::Arc;

use nalgebra::{DMatrix, DVector, Matrix3};

use super::{EkfSlam, Landmark};
use crate::slam::config::LocalAreaConfig;
use crate::slam::layout::POSE_DIM as POSE_ROWS;
use crate::slam::state::GaussianState;

pub use reads::DenseSource;
pub use view::{AreaView, Held};

/// How far ahead of the robot a new cell is centred, along its heading, as a fraction of half
/// the cell: the robot starts 0.8 of the way from the centre to the cell's back edge (inside
/// it at any heading, the cell being a square of that half-side per axis).
const CELL_LEAD: f64 = 0.8;

/// What the filter keeps beside its active state while an area lasts.
#[derive(Debug, Clone)]
pub(crate) struct LocalArea {
    /// The full state as it was when the area was entered (its active block stale).
    full: GaussianState,
    /// Every landmark's metadata in full order (the active ones' stale).
    full_landmarks: Vec<Landmark>,
    /// Full-state index of each component active at entry, increasing (`n_A(0)` of them).
    entry_rows: Vec<usize>,
    /// Full slot of each landmark active at entry, increasing.
    entry_slots: Vec<usize>,
    /// Per component of the active state: its full-state index if it was active at entry,
    /// `None` if it joined since.
    origin: Vec<Option<usize>>,
    /// Per active landmark: its full slot, `None` if it joined since.
    slot_origin: Vec<Option<usize>>,
    /// `P_AB = Φ P_AB(0)`: `n_A × n_A(0)`.
    phi: DMatrix<f64>,
    /// `P_BB = P_BB(0) − P_BA(0) ψ P_AB(0)`: `n_A(0) × n_A(0)`, symmetric.
    psi: DMatrix<f64>,
    /// `x_B = x_B(0) + P_BA(0) θ`: `n_A(0)`.
    theta: DVector<f64>,
    /// Centre of the cell the robot must stay in.
    center: [f64; 2],
    /// What stays constant while the area lasts (`U = P_BA(0)` among it), shared with the
    /// views readers hold (see [`view`]).
    basis: Arc<view::AreaBasis>,
}

/// A local area as plain data, for checkpoints: with it a restored filter continues bit for
/// bit as the one it was taken of (see [`super::FilterSnapshot::local_area`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LocalAreaSnapshot {
    /// The full state's mean at entry.
    pub full_mean: Vec<f64>,
    /// The full state's covariance at entry: its lower triangle column by column.
    pub full_covariance_lower: Vec<f64>,
    /// Every landmark's metadata in full order.
    pub full_landmarks: Vec<Landmark>,
    /// Full-state index of each component active at entry.
    pub entry_rows: Vec<usize>,
    /// Full slot of each landmark active at entry.
    pub entry_slots: Vec<usize>,
    /// Per active component, its full-state index (`None`: joined since).
    pub origin: Vec<Option<usize>>,
    /// Per active landmark, its full slot (`None`: joined since).
    pub slot_origin: Vec<Option<usize>>,
    /// `Φ`, column-major (`origin.len() × entry_rows.len()`).
    pub phi: Vec<f64>,
    /// `ψ`, column-major.
    pub psi: Vec<f64>,
    /// `θ`.
    pub theta: Vec<f64>,
    /// Centre of the cell.
    pub center: [f64; 2],
}

/// The sparse rows of `H` and `L⁻¹` of an update, kept for the local-area accumulation.
#[derive(Debug, Clone)]
pub(crate) struct Tracked {
    pub(crate) rows: Vec<Vec<(usize, f64)>>,
    pub(crate) linv: DMatrix<f64>,
}

impl LocalArea {
    /// The area as plain data.
    pub(crate) fn to_snapshot(&self) -> LocalAreaSnapshot {
        LocalAreaSnapshot {
            full_mean: self.full.mean().to_vec(),
            full_covariance_lower: self.full.lower_triangle(),
            full_landmarks: self.full_landmarks.clone(),
            entry_rows: self.entry_rows.clone(),
            entry_slots: self.entry_slots.clone(),
            origin: self.origin.clone(),
            slot_origin: self.slot_origin.clone(),
            phi: self.phi.as_slice().to_vec(),
            psi: self.psi.as_slice().to_vec(),
            theta: self.theta.as_slice().to_vec(),
            center: self.center,
        }
    }

    /// The area of a snapshot, for an active state of `active` components and `slots`
    /// landmarks, landmark slot 0 at state index `head` and `dim` components a landmark;
    /// `None` when its shapes do not fit together.
    pub(crate) fn from_snapshot(
        s: LocalAreaSnapshot,
        (active, slots): (usize, usize),
        (head, dim): (usize, usize),
    ) -> Option<Self> {
        let n = s.full_mean.len();
        let (a, a0) = (s.origin.len(), s.entry_rows.len());
        let fits = s.full_covariance_lower.len() == n * (n + 1) / 2
            && s.full_landmarks
                .len()
                .checked_mul(dim)
                .and_then(|c| c.checked_add(head))
                == Some(n)
            && s.entry_rows.windows(2).all(|w| w[0] < w[1])
            && a == active
            && s.slot_origin.len() == slots
            && s.phi.len() == a * a0
            && s.psi.len() == a0 * a0
            && s.theta.len() == a0
            && s.entry_rows
                .iter()
                .chain(s.origin.iter().flatten())
                .all(|&i| i < n)
            && s.entry_slots
                .iter()
                .chain(s.slot_origin.iter().flatten())
                .all(|&i| i < s.full_landmarks.len());
        if !fits {
            return None;
        }
        let full = GaussianState::from_lower(s.full_mean, &s.full_covariance_lower);
        let basis = view::AreaBasis::gather(
            &full,
            &s.full_landmarks,
            (&s.entry_rows, &s.entry_slots),
            (head, dim),
        );
        Some(Self {
            full,
            basis: Arc::new(basis),
            full_landmarks: s.full_landmarks,
            entry_rows: s.entry_rows,
            entry_slots: s.entry_slots,
            origin: s.origin,
            slot_origin: s.slot_origin,
            phi: DMatrix::from_vec(a, a0, s.phi),
            psi: DMatrix::from_vec(a0, a0, s.psi),
            theta: DVector::from_vec(s.theta),
            center: s.center,
        })
    }

    /// `Φ ← F Φ` on robot rows `o..o+3` after a prediction with Jacobian `g`.
    pub(crate) fn predicted(&mut self, o: usize, g: &Matrix3<f64>) {
        let a0 = self.phi.ncols();
        for c in 0..a0 {
            let v = [self.phi[(o, c)], self.phi[(o + 1, c)], self.phi[(o + 2, c)]];
            for k in 0..POSE_ROWS {
                self.phi[(o + k, c)] = g[(k, 0)] * v[0] + g[(k, 1)] * v[1] + g[(k, 2)] * v[2];
            }
        }
    }

    /// The accumulation of one update with whitened gain `w` (`n_A × k`) and whitened
    /// innovation `white`.
    pub(crate) fn updated(&mut self, t: &Tracked, w: &DMatrix<f64>, white: &DVector<f64>) {
        let (k, a0) = (t.rows.len(), self.phi.ncols());
        // H Φ from H's sparse rows, then M = L⁻¹ H Φ.
        let mut hphi = DMatrix::<f64>::zeros(k, a0);
        for (r, row) in t.rows.iter().enumerate() {
            for &(c, h) in row {
                for j in 0..a0 {
                    hphi[(r, j)] += h * self.phi[(c, j)];
                }
            }
        }
        let m = &t.linv * hphi;
        self.psi.gemm_tr(1.0, &m, &m, 1.0);
        self.theta.gemv_tr(1.0, &m, white, 1.0);
        self.phi.gemm(-1.0, w, &m, 1.0);
    }

    /// A landmark of `d` components joined the active state from robot rows `o..o+3` with
    /// `∂m/∂x_r = g_r` (2×3).
    pub(crate) fn added(&mut self, o: usize, g_r: &nalgebra::Matrix2x3<f64>, d: usize) {
        let (a, a0) = self.phi.shape();
        let mut phi = std::mem::replace(&mut self.phi, DMatrix::zeros(0, 0)).insert_rows(a, d, 0.0);
        for c in 0..a0 {
            for r in 0..2 {
                phi[(a + r, c)] = (0..POSE_ROWS).map(|k| g_r[(r, k)] * phi[(o + k, c)]).sum();
            }
        }
        self.phi = phi;
        self.origin.extend(std::iter::repeat_n(None, d));
        self.slot_origin.push(None);
    }

    /// Active landmark `slot` (components `start..start + d`) was marginalised out.
    pub(crate) fn removed(&mut self, slot: usize, start: usize, d: usize) {
        let phi = std::mem::replace(&mut self.phi, DMatrix::zeros(0, 0));
        self.phi = phi.remove_rows(start, d);
        self.origin.drain(start..start + d);
        self.slot_origin.remove(slot);
    }

    /// Whether the name is a passive landmark's (a sighting naming one forces an area change).
    pub(crate) fn is_passive(&self, name: &str) -> bool {
        self.basis.is_passive(name)
    }

    /// Passive landmarks.
    pub(crate) fn passive_count(&self) -> usize {
        self.full_landmarks.len() - self.entry_slots.len()
    }
}

impl EkfSlam {
    /// Whether the local-area mode runs for this filter (configured, and not refused).
    pub(crate) fn local_area_config(&self) -> Option<LocalAreaConfig> {
        let c = self.config.local_area?;
        LocalAreaConfig::refusal(&self.config, &self.robots)
            .is_none()
            .then_some(c)
    }

    /// In a step of robot `r` with sightings naming `names`, after its prediction and before
    /// its sightings: enters an area if none is active, or changes it when the predicted pose
    /// has left the cell or a name is a passive landmark's. Changes how the state is stored,
    /// never what it is. Checked after the prediction, every sighting is taken from inside
    /// the cell, so the margin needs to cover the sensor's range (and a slack), not a step.
    pub(crate) fn keep_area<'a>(&mut self, r: usize, names: impl Iterator<Item = &'a str>) {
        let Some(cfg) = self.local_area_config() else {
            return;
        };
        let names: Vec<&str> = names.collect();
        let pose = self.robot_pose(r);
        let change = match &self.area {
            None => true,
            Some(a) => {
                let half = 0.5 * cfg.cell;
                (pose.x - a.center[0]).abs() > half
                    || (pose.y - a.center[1]).abs() > half
                    || names.iter().any(|n| a.is_passive(n))
            }
        };
        if change {
            self.leave_area();
            self.enter_area(r, &cfg, &names);
            self.area_changes += 1;
        }
    }

    /// Makes the landmarks within the cell ahead of robot `r` (widened by the margin) active,
    /// and those `named` (the step's sightings may reach beyond the margin: a name is
    /// sighted in the area it is named in). The cell is placed ahead of the robot along its
    /// heading ([`CELL_LEAD`]), so that driving on it crosses most of the cell before it
    /// leaves, not half of it.
    fn enter_area(&mut self, r: usize, cfg: &LocalAreaConfig, named: &[&str]) {
        debug_assert!(self.area.is_none());
        let pose = self.robot_pose(r);
        let lead = CELL_LEAD * 0.5 * cfg.cell;
        let center = [
            pose.x + lead * pose.theta.cos(),
            pose.y + lead * pose.theta.sin(),
        ];
        let reach = 0.5 * cfg.cell + cfg.margin_for(self.robots[r].region.max_range);
        let d = self.layout.landmark_dim();
        let head = self.layout.landmarks_start();
        let mut entry_rows: Vec<usize> = (0..head).collect();
        let mut entry_slots = Vec::new();
        let named: HashSet<usize> = named.iter().filter_map(|n| self.slot(n)).collect();
        for slot in 0..self.landmarks.len() {
            let p = self.landmark_position(slot);
            let near = (p.x - center[0]).abs() <= reach && (p.y - center[1]).abs() <= reach;
            if near || named.contains(&slot) {
                entry_slots.push(slot);
                let o = self.layout.landmark(slot);
                entry_rows.extend(o..o + d);
            }
        }
        let basis = view::AreaBasis::gather(
            &self.state,
            &self.landmarks,
            (&entry_rows, &entry_slots),
            (head, d),
        );
        let mean: Vec<f64> = entry_rows.iter().map(|&i| self.state.mean()[i]).collect();
        let active = GaussianState::new(mean, &self.state.block(&entry_rows));
        let full = std::mem::replace(&mut self.state, active);
        let active_landmarks: Vec<Landmark> = entry_slots
            .iter()
            .map(|&s| self.landmarks[s].clone())
            .collect();
        let full_landmarks = std::mem::replace(&mut self.landmarks, active_landmarks);
        self.reindex();
        let a0 = entry_rows.len();
        self.area = Some(Box::new(LocalArea {
            full,
            full_landmarks,
            origin: entry_rows.iter().map(|&i| Some(i)).collect(),
            slot_origin: entry_slots.iter().map(|&s| Some(s)).collect(),
            entry_rows,
            entry_slots,
            phi: DMatrix::identity(a0, a0),
            psi: DMatrix::zeros(a0, a0),
            theta: DVector::zeros(a0),
            center,
            basis: Arc::new(basis),
        }));
    }

    /// The global update: brings the full state current, writes the active part back and
    /// makes the filter dense again. Nothing to do without an area.
    pub(crate) fn leave_area(&mut self) {
        let Some(area) = self.area.take() else {
            return;
        };
        let LocalArea {
            mut full,
            mut full_landmarks,
            entry_rows,
            entry_slots,
            origin,
            slot_origin,
            phi,
            psi,
            theta,
            basis,
            ..
        } = *area;
        let active = std::mem::replace(
            &mut self.state,
            GaussianState::new(vec![], &DMatrix::zeros(0, 0)),
        );
        let n = full.dim();
        if entry_rows.len() == n {
            // Nothing was passive: the active state is the dense state, in its order (the
            // entry's components in full order, removed ones compacted out, new ones
            // appended), so it is kept as it is instead of written into the full state (the
            // first area of a session that names its whole map at once grows it there).
            self.state = active;
            self.reindex();
            return;
        }
        let mut is_entry = vec![false; n];
        for &i in &entry_rows {
            is_entry[i] = true;
        }
        let survivors: Vec<(usize, usize)> = origin
            .iter()
            .enumerate()
            .filter_map(|(i, o)| o.map(|q| (i, q)))
            .collect();
        let cross = global::global_update(
            &mut full,
            &basis.u,
            &global::Accumulated {
                entry_rows: &entry_rows,
                is_entry: &is_entry,
                survivors: &survivors,
                phi: &phi,
                psi: &psi,
                theta: &theta,
            },
        );
        // The active components that were there at entry, back in place.
        for &(i, q) in &survivors {
            full.mean_mut()[q] = active.mean()[i];
            for &(j, qj) in &survivors {
                full.set_sym(q, qj, active.p(i, j));
            }
        }
        // Landmarks removed while in the area, compacted out (last first); new ones appended
        // in creation order, as the dense filter did.
        let sources = area_sources(&entry_rows, &origin, n);
        let kept: HashSet<usize> = slot_origin.iter().flatten().copied().collect();
        let d = self.layout.landmark_dim();
        let removed: Vec<usize> = entry_slots
            .iter()
            .copied()
            .filter(|s| !kept.contains(s))
            .collect();
        for &s in removed.iter().rev() {
            full.remove(self.layout.landmark(s), d);
            full_landmarks.remove(s);
        }
        let active_landmarks = std::mem::take(&mut self.landmarks);
        for (lm, origin) in active_landmarks.iter().zip(&slot_origin) {
            match origin {
                Some(s) => {
                    let shift = removed.iter().filter(|&&x| x < *s).count();
                    full_landmarks[s - shift] = lm.clone();
                }
                None => {
                    let cur = full.dim();
                    let DenseSource::Active(first) = sources[cur] else {
                        unreachable!("new components come last");
                    };
                    let rows: Vec<usize> = (first..first + d).collect();
                    let mut cross_row = vec![0.0; d * cur];
                    for (r, &i) in rows.iter().enumerate() {
                        for (c, src) in sources[..cur].iter().enumerate() {
                            cross_row[r * cur + c] = match *src {
                                DenseSource::Passive(q) => cross[(q, i)],
                                DenseSource::Active(j) => active.p(i, j),
                            };
                        }
                    }
                    let own: Vec<f64> = rows
                        .iter()
                        .flat_map(|&i| rows.iter().map(move |&j| (i, j)))
                        .map(|(i, j)| active.p(i, j))
                        .collect();
                    let mean: Vec<f64> = rows.iter().map(|&i| active.mean()[i]).collect();
                    full.push(&mean, &cross_row, &own);
                    full_landmarks.push(lm.clone());
                }
            }
        }
        self.state = full;
        self.landmarks = full_landmarks;
        self.reindex();
    }

    /// Rebuilds the name → slot index from the landmark list.
    fn reindex(&mut self) {
        self.index = self
            .landmarks
            .iter()
            .enumerate()
            .map(|(s, l)| (l.id.clone(), s))
            .collect();
    }

    /// Brings the whole state current (the global update) and starts a new area around robot
    /// `r`: what leaving the cell does. Changes how the state is stored, never what it is.
    /// Nothing happens outside the local-area mode.
    pub fn refresh_area(&mut self, r: usize) {
        let Some(cfg) = self.local_area_config() else {
            return;
        };
        self.leave_area();
        self.enter_area(r, &cfg, &[]);
        self.area_changes += 1;
    }

    /// Bytes the local-area mode holds beside the active state: the full state at entry, the
    /// area's basis (`U` and the entry blocks) and the accumulated `Φ`, `ψ`, `θ`.
    pub fn local_area_bytes(&self) -> usize {
        self.area.as_ref().map_or(0, |a| {
            let f = std::mem::size_of::<f64>();
            a.full.covariance_bytes()
                + a.basis.bytes()
                + f * (a.full.dim() + a.phi.len() + a.psi.len() + a.theta.len())
        })
    }

    /// The full state's covariance capacity while an area lasts (`None` without one).
    pub fn local_area_capacity(&self) -> Option<usize> {
        self.area.as_ref().map(|a| a.full.capacity())
    }

    /// Areas entered so far.
    pub fn area_changes(&self) -> u64 {
        self.area_changes
    }

    /// Landmarks in the map, active and passive.
    pub fn landmark_count(&self) -> usize {
        self.landmarks.len() + self.area.as_ref().map_or(0, |a| a.passive_count())
    }

    /// Components in the active state and in the whole state (equal without an area).
    pub fn area_size(&self) -> (usize, usize) {
        let n = match &self.area {
            None => self.state.dim(),
            Some(_) => self.layout.dim(self.landmark_count()),
        };
        (self.state.dim(), n)
    }
}

/// Where each component of the dense state comes from, in the dense filter's order: the full
/// state's components that were passive or survive from the entry, then those that joined
/// the area since. `entry_rows`: the full indices active at entry; `origin`: per active
/// component, its full index if it was there at entry; `n`: the full state's size.
fn area_sources(entry_rows: &[usize], origin: &[Option<usize>], n: usize) -> Vec<DenseSource> {
    let mut at = vec![None; n];
    for (i, o) in origin.iter().enumerate() {
        if let Some(q) = o {
            at[*q] = Some(i);
        }
    }
    let mut is_entry = vec![false; n];
    for &q in entry_rows {
        is_entry[q] = true;
    }
    let mut out: Vec<DenseSource> = (0..n)
        .filter_map(|q| match (at[q], is_entry[q]) {
            (Some(i), _) => Some(DenseSource::Active(i)),
            (None, true) => None,
            (None, false) => Some(DenseSource::Passive(q)),
        })
        .collect();
    out.extend(
        origin
            .iter()
            .enumerate()
            .filter(|(_, o)| o.is_none())
            .map(|(i, _)| DenseSource::Active(i)),
    );
    out
}
