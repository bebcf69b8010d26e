//! The map as a reader sees it while an area lasts, without the filter: what is constant while
//! the area lasts is gathered once when it begins and shared ([`AreaBasis`]: `U = P_BA(0)`,
//! the mean at entry, each landmark's 2×2 block of `P(0)` and its metadata); what the area's
//! updates change is copied per view ([`AreaView`]: `ψ`, `θ` and the active landmarks,
//! `O(n_A²)`). A landmark's dense estimate is computed when it is read: for a passive `b`,
//! `x_b = x_b(0) + U_b θ` and `P_bb = P_bb(0) − U_b ψ U_bᵀ`, `O(n_A²)`; the whole map in one
//! `O(n·n_A²)` product. P itself is not referenced, so the global update may write it in place
//! while views of the old area are still being read.

use std::collections::HashMap;
use std::sync::Arc;

use nalgebra::{DMatrix, DVector, Matrix2, Vector2};

use crate::slam::filter::{EkfSlam, Landmark, LandmarkId};
use crate::slam::state::GaussianState;

/// What stays constant while an area lasts, gathered from the full state when it begins.
#[derive(Debug)]
pub(crate) struct AreaBasis {
    /// `U = P(0)[·, A(0)]` in full order (`n × n_A(0)`): row `q` is component `q`'s
    /// cross-covariance with the area at entry; the rows of `A(0)` are zero.
    pub(super) u: DMatrix<f64>,
    /// The full mean at entry.
    mean: Vec<f64>,
    /// Per full landmark slot, its position block of `P(0)`: `[P_xx, P_yx, P_yy]`.
    blocks: Vec<[f64; 3]>,
    /// Every landmark's metadata at entry, in full order.
    landmarks: Vec<Landmark>,
    /// Full slot by name.
    slot_of: HashMap<LandmarkId, usize>,
    /// Per full slot: whether it was active at entry.
    is_entry: Vec<bool>,
    /// State index of landmark slot 0, and components per landmark.
    head: usize,
    dim: usize,
}

impl AreaBasis {
    /// Gathers the basis of an area entered with the full state `full` (its landmarks
    /// `landmarks`), the full indices `entry_rows` and the slots `entry_slots` active.
    /// `U` is read in memory order: for `q < i` down column `q` (contiguous in `i`), for
    /// `q > i` from column `i` at rows `q`, column by column, so each column's pages are walked
    /// once.
    pub(super) fn gather(
        full: &GaussianState,
        landmarks: &[Landmark],
        (entry_rows, entry_slots): (&[usize], &[usize]),
        (head, dim): (usize, usize),
    ) -> Self {
        let n = full.dim();
        let mut row_is_entry = vec![false; n];
        for &q in entry_rows {
            row_is_entry[q] = true;
        }
        let mut u = DMatrix::<f64>::zeros(n, entry_rows.len());
        for (c, &q) in entry_rows.iter().enumerate() {
            for i in (q + 1..n).filter(|&i| !row_is_entry[i]) {
                u[(i, c)] = full.p(i, q);
            }
        }
        for i in (0..n).filter(|&i| !row_is_entry[i]) {
            let first = entry_rows.partition_point(|&q| q <= i);
            for (c, &q) in entry_rows.iter().enumerate().skip(first) {
                u[(i, c)] = full.p(i, q);
            }
        }
        let blocks = (0..landmarks.len())
            .map(|s| {
                let o = head + dim * s;
                [full.p(o, o), full.p(o + 1, o), full.p(o + 1, o + 1)]
            })
            .collect();
        let mut is_entry = vec![false; landmarks.len()];
        for &s in entry_slots {
            is_entry[s] = true;
        }
        Self {
            u,
            mean: full.mean().to_vec(),
            blocks,
            slot_of: landmarks
                .iter()
                .enumerate()
                .map(|(s, l)| (l.id.clone(), s))
                .collect(),
            landmarks: landmarks.to_vec(),
            is_entry,
            head,
            dim,
        }
    }

    /// Whether `name` is a landmark's that was passive at entry (it still is: a landmark
    /// becomes active only when an area begins).
    pub(super) fn is_passive(&self, name: &str) -> bool {
        self.slot_of.get(name).is_some_and(|&s| !self.is_entry[s])
    }

    /// Bytes it holds (for the memory budget): `U` and the per-landmark arrays.
    pub(super) fn bytes(&self) -> usize {
        let f = std::mem::size_of::<f64>();
        f * (self.u.len() + self.mean.len() + 3 * self.blocks.len())
            + self.landmarks.len() * std::mem::size_of::<Landmark>()
    }
}

/// Where a landmark of the dense map is held while an area lasts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Held {
    /// Active: its slot in the active state.
    Active(usize),
    /// Passive: its slot in the full state at entry.
    Passive(usize),
}

/// An active landmark as a view holds it: current, copied from the active state.
#[derive(Debug, Clone)]
struct ActiveLandmark {
    landmark: Landmark,
    position: Vector2<f64>,
    covariance: Matrix2<f64>,
    /// Its full slot if it was active at entry (`None`: it joined since).
    origin: Option<usize>,
}

/// The dense map at one moment of an area: the area's shared basis (what stays constant while
/// it lasts), plus `ψ`, `θ` and the active landmarks as they were then. Every estimate it gives is the dense filter's (to
/// rounding), and reading it touches neither the filter nor its lock.
#[derive(Debug, Clone)]
pub struct AreaView {
    basis: Arc<AreaBasis>,
    psi: DMatrix<f64>,
    theta: DVector<f64>,
    active: Vec<ActiveLandmark>,
}

impl AreaView {
    /// Landmarks in the dense map.
    pub fn len(&self) -> usize {
        let b = &self.basis;
        b.landmarks.len() - b.is_entry.iter().filter(|&&e| e).count() + self.active.len()
    }

    /// Whether the dense map has no landmark.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Where each landmark of the dense map is held, in the dense filter's order: the full
    /// order with the landmarks removed in the area left out, then those that joined since.
    pub fn order(&self) -> Vec<Held> {
        let b = &self.basis;
        let mut at: Vec<Option<usize>> = vec![None; b.landmarks.len()];
        for (i, a) in self.active.iter().enumerate() {
            if let Some(s) = a.origin {
                at[s] = Some(i);
            }
        }
        let mut out: Vec<Held> = (0..b.landmarks.len())
            .filter_map(|s| match (at[s], b.is_entry[s]) {
                (Some(i), _) => Some(Held::Active(i)),
                (None, true) => None,
                (None, false) => Some(Held::Passive(s)),
            })
            .collect();
        let joined = self.active.iter().enumerate();
        out.extend(
            joined
                .filter(|(_, a)| a.origin.is_none())
                .map(|(i, _)| Held::Active(i)),
        );
        out
    }

    /// Where the landmark named `id` is held, if the map has it, with its place in the dense
    /// order as a sort key (not an index: removed landmarks leave gaps).
    pub fn find(&self, id: &str) -> Option<(Held, usize)> {
        let b = &self.basis;
        if let Some(i) = self.active.iter().position(|a| a.landmark.id == id) {
            let key = self.active[i].origin.unwrap_or(b.landmarks.len() + i);
            return Some((Held::Active(i), key));
        }
        let s = *b.slot_of.get(id)?;
        b.is_passive(id).then_some((Held::Passive(s), s))
    }

    /// A landmark's metadata.
    pub fn landmark(&self, h: Held) -> &Landmark {
        match h {
            Held::Active(i) => &self.active[i].landmark,
            Held::Passive(s) => &self.basis.landmarks[s],
        }
    }

    /// A landmark's position and 2×2 covariance as the dense filter holds them: `O(n_A²)`.
    pub fn estimate(&self, h: Held) -> (Vector2<f64>, Matrix2<f64>) {
        let s = match h {
            Held::Active(i) => return (self.active[i].position, self.active[i].covariance),
            Held::Passive(s) => s,
        };
        let b = &self.basis;
        let q0 = b.head + b.dim * s;
        let u0 = b.u.row(q0).transpose();
        let u1 = b.u.row(q0 + 1).transpose();
        let (y0, y1) = (&self.psi * &u0, &self.psi * &u1);
        let [p00, p10, p11] = b.blocks[s];
        let c01 = p10 - u1.dot(&y0);
        (
            Vector2::new(
                b.mean[q0] + u0.dot(&self.theta),
                b.mean[q0 + 1] + u1.dot(&self.theta),
            ),
            Matrix2::new(p00 - u0.dot(&y0), c01, c01, p11 - u1.dot(&y1)),
        )
    }

    /// Every landmark's position, in the order of `order`: one `O(n·n_A)` product.
    pub fn positions(&self, order: &[Held]) -> Vec<Vector2<f64>> {
        let b = &self.basis;
        let shift = &b.u * &self.theta;
        let at = |q: usize| b.mean[q] + shift[q];
        order
            .iter()
            .map(|&h| match h {
                Held::Active(i) => self.active[i].position,
                Held::Passive(s) => {
                    let q0 = b.head + b.dim * s;
                    Vector2::new(at(q0), at(q0 + 1))
                }
            })
            .collect()
    }

    /// Every landmark's position and 2×2 covariance, in the order of `order`: `U ψ` in one
    /// `O(n·n_A²)` product, then per component the diagonal term `Σ_c U[q,c] (Uψ)[q,c]` and
    /// the term with the next component, by column sweeps (streaming).
    pub fn estimates(&self, order: &[Held]) -> Vec<(Vector2<f64>, Matrix2<f64>)> {
        let b = &self.basis;
        let u = &b.u;
        let v = u * &self.psi;
        let shift = u * &self.theta;
        let n = u.nrows();
        let (mut diag, mut next) = (vec![0.0; n], vec![0.0; n]);
        for c in 0..u.ncols() {
            let (uc, vc) = (u.column(c), v.column(c));
            for k in 0..n {
                diag[k] += uc[k] * vc[k];
            }
            for k in 0..n.saturating_sub(1) {
                next[k] += uc[k + 1] * vc[k];
            }
        }
        order
            .iter()
            .map(|&h| match h {
                Held::Active(i) => (self.active[i].position, self.active[i].covariance),
                Held::Passive(s) => {
                    let q0 = b.head + b.dim * s;
                    let [p00, p10, p11] = b.blocks[s];
                    let c01 = p10 - next[q0];
                    (
                        Vector2::new(b.mean[q0] + shift[q0], b.mean[q0 + 1] + shift[q0 + 1]),
                        Matrix2::new(p00 - diag[q0], c01, c01, p11 - diag[q0 + 1]),
                    )
                }
            })
            .collect()
    }
}

impl EkfSlam {
    /// The dense map as it stands, for readers that must not hold the filter: `None` without
    /// an area. `O(n_A²)`: the area's basis is shared, not copied.
    pub fn area_view(&self) -> Option<AreaView> {
        let a = self.area.as_ref()?;
        let active = self
            .landmarks
            .iter()
            .zip(&a.slot_origin)
            .enumerate()
            .map(|(slot, (l, &origin))| ActiveLandmark {
                landmark: l.clone(),
                position: self.landmark_position(slot),
                covariance: self.landmark_covariance(slot),
                origin,
            })
            .collect();
        Some(AreaView {
            basis: a.basis.clone(),
            psi: a.psi.clone(),
            theta: a.theta.clone(),
            active,
        })
    }
}
