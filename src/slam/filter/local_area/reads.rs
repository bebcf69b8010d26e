//! Reads on the side: what the dense filter would hold now, computed from the active state,
//! the full state at entry and the accumulated `Φ`, `ψ`, `θ`, without writing anything.

use nalgebra::{DMatrix, DVector, Matrix2, Vector2};

use super::{area_sources, LocalArea};
use crate::slam::filter::{EkfSlam, Landmark};

/// Where a component of the dense state is held while an area lasts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DenseSource {
    /// Component `i` of the active state (current).
    Active(usize),
    /// Component `q` of the full state at entry (current through the accumulated terms).
    Passive(usize),
}

impl LocalArea {
    /// Per component of the dense state, where it is held.
    fn sources(&self) -> Vec<DenseSource> {
        area_sources(&self.entry_rows, &self.origin, self.full.dim())
    }

    /// Per component of the dense state (`sources`), its row of `P(0)[·, A(0)]` if it is
    /// passive, zero if active: `U` (`n × n_A(0)`), gathered in memory order. Half of it
    /// (`P[q, a]`, `a > q`) lies one entry per column `a` at row `q`: read column by column
    /// down `a` it is a scattered pass across all of P, so it is read row `q` at a time from
    /// column `q` instead, where those entries are `P[a, q]`, contiguous in `a`.
    fn passive_rows(&self, sources: &[DenseSource]) -> DMatrix<f64> {
        let cols = &self.entry_rows;
        let mut u = DMatrix::<f64>::zeros(sources.len(), cols.len());
        for (c, &a) in cols.iter().enumerate() {
            for (k, s) in sources.iter().enumerate() {
                if let DenseSource::Passive(q) = *s {
                    if q > a {
                        u[(k, c)] = self.full.p(q, a);
                    }
                }
            }
        }
        for (k, s) in sources.iter().enumerate() {
            if let DenseSource::Passive(q) = *s {
                let first = cols.partition_point(|&a| a < q);
                for (c, &a) in cols.iter().enumerate().skip(first) {
                    u[(k, c)] = self.full.p(q, a);
                }
            }
        }
        u
    }

    /// `P(0)[q, A(0)]`: passive component `q`'s row of the entry cross-covariance.
    fn entry_row(&self, q: usize) -> DVector<f64> {
        DVector::from_iterator(
            self.entry_rows.len(),
            self.entry_rows.iter().map(|&a| self.full.p(q, a)),
        )
    }
}

impl EkfSlam {
    /// The dense filter this one stands for: itself without an area, else a copy with the
    /// global update applied (O(n²·n_A) and a second P; for export and checks). `self` is
    /// not changed.
    pub fn dense(&self) -> std::borrow::Cow<'_, EkfSlam> {
        if self.area.is_none() {
            return std::borrow::Cow::Borrowed(self);
        }
        let mut copy = self.clone();
        copy.leave_area();
        std::borrow::Cow::Owned(copy)
    }

    /// Whether an area is active (the filter's own state is then its active part only).
    pub fn in_local_area(&self) -> bool {
        self.area.is_some()
    }

    /// The dense filter's mean, in its order. O(n·n_A).
    pub fn dense_mean(&self) -> Vec<f64> {
        let Some(a) = &self.area else {
            return self.state.mean().to_vec();
        };
        let sources = a.sources();
        let shift = a.passive_rows(&sources) * &a.theta;
        sources
            .iter()
            .zip(shift.iter())
            .map(|(s, d)| match *s {
                DenseSource::Active(i) => self.state.mean()[i],
                DenseSource::Passive(q) => a.full.mean()[q] + d,
            })
            .collect()
    }

    /// The slot of a landmark by name in the dense filter's order. O(N) in an area.
    pub fn dense_slot(&self, id: &str) -> Option<usize> {
        if self.area.is_none() {
            return self.slot(id);
        }
        self.dense_landmarks().iter().position(|l| l.id == id)
    }

    /// The dense filter's landmarks, in its order.
    pub fn dense_landmarks(&self) -> Vec<Landmark> {
        let Some(a) = &self.area else {
            return self.landmarks.clone();
        };
        let mut by_slot: Vec<Option<&Landmark>> = a.full_landmarks.iter().map(Some).collect();
        for &s in &a.entry_slots {
            by_slot[s] = None;
        }
        for (lm, o) in self.landmarks.iter().zip(&a.slot_origin) {
            if let Some(s) = o {
                by_slot[*s] = Some(lm);
            }
        }
        let mut out: Vec<Landmark> = by_slot.into_iter().flatten().cloned().collect();
        out.extend(
            self.landmarks
                .iter()
                .zip(&a.slot_origin)
                .filter(|(_, o)| o.is_none())
                .map(|(l, _)| l.clone()),
        );
        out
    }

    /// The block of the dense filter's covariance over dense indices `idx`, in that order.
    /// O(|idx|·n_A² + |idx|²·n_A).
    pub fn dense_block(&self, idx: &[usize]) -> DMatrix<f64> {
        let Some(a) = &self.area else {
            return self.state.block(idx);
        };
        let sources = a.sources();
        let src: Vec<DenseSource> = idx.iter().map(|&i| sources[i]).collect();
        // Per index: its row of P_·B(0) expressed over A(0) — Φ's row for an active
        // component, P(0)[q, A(0)] for a passive one — and, for a passive one, ψ times it.
        let rows: Vec<DVector<f64>> = src
            .iter()
            .map(|s| match *s {
                DenseSource::Active(i) => a.phi.row(i).transpose(),
                DenseSource::Passive(q) => a.entry_row(q),
            })
            .collect();
        let psi_rows: Vec<Option<DVector<f64>>> = src
            .iter()
            .zip(&rows)
            .map(|(s, r)| matches!(s, DenseSource::Passive(_)).then(|| &a.psi * r))
            .collect();
        DMatrix::from_fn(idx.len(), idx.len(), |r, c| match (src[r], src[c]) {
            (DenseSource::Active(i), DenseSource::Active(j)) => self.state.p(i, j),
            (DenseSource::Active(_), DenseSource::Passive(_)) => rows[r].dot(&rows[c]),
            (DenseSource::Passive(_), DenseSource::Active(_)) => rows[c].dot(&rows[r]),
            (DenseSource::Passive(q1), DenseSource::Passive(q2)) => {
                let psi_u = psi_rows[c].as_ref().expect("passive");
                a.full.p(q1, q2) - rows[r].dot(psi_u)
            }
        })
    }

    /// Every landmark's position and 2×2 covariance as the dense filter holds them, in its
    /// order (what a map view lists). O(n·n_A²) in one product, without writing anything.
    pub fn dense_landmark_estimates(&self) -> Vec<(Vector2<f64>, Matrix2<f64>)> {
        let Some(a) = &self.area else {
            return (0..self.landmarks.len())
                .map(|s| (self.landmark_position(s), self.landmark_covariance(s)))
                .collect();
        };
        let sources = a.sources();
        let n = sources.len();
        // U (passive rows of P(0)[·, A(0)]), U ψ and U θ; then per passive component k the
        // diagonal term Σ_c U[k,c] (Uψ)[k,c] and the term with the next component, column
        // by column (streaming): P_BB = P_BB(0) − U ψ Uᵀ on each landmark's 2×2 block.
        let u = a.passive_rows(&sources);
        let u_psi = &u * &a.psi;
        let shift = &u * &a.theta;
        let (mut diag, mut next) = (vec![0.0; n], vec![0.0; n]);
        for c in 0..u.ncols() {
            let (uc, vc) = (u.column(c), u_psi.column(c));
            for k in 0..n {
                diag[k] += uc[k] * vc[k];
            }
            for k in 0..n.saturating_sub(1) {
                next[k] += uc[k + 1] * vc[k];
            }
        }
        let head = self.layout.landmarks_start();
        let d = self.layout.landmark_dim();
        (0..(n - head) / d)
            .map(|s| {
                let o = head + d * s;
                match (sources[o], sources[o + 1]) {
                    (DenseSource::Active(i), DenseSource::Active(j)) => {
                        let st = self.state.mean();
                        let (c00, c01, c11) =
                            (self.state.p(i, i), self.state.p(j, i), self.state.p(j, j));
                        (Vector2::new(st[i], st[j]), Matrix2::new(c00, c01, c01, c11))
                    }
                    (DenseSource::Passive(q0), DenseSource::Passive(q1)) => {
                        let m = a.full.mean();
                        let c00 = a.full.p(q0, q0) - diag[o];
                        let c01 = a.full.p(q1, q0) - next[o];
                        let c11 = a.full.p(q1, q1) - diag[o + 1];
                        (
                            Vector2::new(m[q0] + shift[o], m[q1] + shift[o + 1]),
                            Matrix2::new(c00, c01, c01, c11),
                        )
                    }
                    _ => unreachable!("a landmark's components are active or passive together"),
                }
            })
            .collect()
    }
}
