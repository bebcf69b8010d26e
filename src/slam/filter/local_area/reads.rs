//! Reads on the side: what the dense filter would hold now, computed from the active state,
//! the full state at entry (and the area's `U`) and the accumulated `Φ`, `ψ`, `θ`, without
//! writing anything. The map's reads go through the area's view ([`super::view`]).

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

    /// `P(0)[q, A(0)]`: passive component `q`'s row of the entry cross-covariance (a row of
    /// the area's `U`).
    fn entry_row(&self, q: usize) -> DVector<f64> {
        self.basis.u.row(q).transpose()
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
        let shift = &a.basis.u * &a.theta;
        a.sources()
            .iter()
            .map(|s| match *s {
                DenseSource::Active(i) => self.state.mean()[i],
                DenseSource::Passive(q) => a.full.mean()[q] + shift[q],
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
        let Some(view) = self.area_view() else {
            return self.landmarks.clone();
        };
        let order = view.order();
        order.iter().map(|&h| view.landmark(h).clone()).collect()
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
        let Some(view) = self.area_view() else {
            return (0..self.landmarks.len())
                .map(|s| (self.landmark_position(s), self.landmark_covariance(s)))
                .collect();
        };
        view.estimates(&view.order())
    }
}
