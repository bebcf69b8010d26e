//! Augmentation and removal: a landmark joins the state through the inverse sensor model and
//! leaves it by compaction (see the equations in [`super`]).

use super::{EkfSlam, Landmark, LandmarkId, RejectReason};
use crate::slam::config::SignatureMode;
use crate::slam::measurement::Observation;

impl EkfSlam {
    /// Adds a landmark from robot `r`'s sighting through the inverse model at `r`'s pose. O(n).
    pub fn add_landmark(
        &mut self,
        r: usize,
        id: Option<LandmarkId>,
        obs: &Observation,
    ) -> Result<LandmarkId, RejectReason> {
        if self.landmark_count() >= self.config.landmarks.max_landmarks {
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
        let d = self.layout.landmark_dim();
        let mut cross = vec![0.0; d * n];
        let ro = self.layout.robot(r);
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
        if let Some(area) = self.area.as_mut() {
            area.added(ro, &gr, d);
        }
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
            anchor: self.anchors.get(r).map(|q| {
                let q = q + placed.m - nalgebra::Vector2::new(pose.x, pose.y);
                [q.x, q.y]
            }),
        });
        self.stats.created += 1;
        Ok(id)
    }

    pub(crate) fn fresh_id(&mut self) -> LandmarkId {
        loop {
            let id = LandmarkId::from(format!("L{}", self.next_auto_id));
            self.next_auto_id += 1;
            let passive = self.area.as_ref().is_some_and(|a| a.is_passive(&id));
            if !self.index.contains_key(&id) && !passive {
                return id;
            }
        }
    }

    /// Removes a landmark, compacting the state. O(n²).
    pub fn remove_landmark(&mut self, id: &str) -> bool {
        self.held_closures.retain(|h| h.landmark != id);
        let Some(slot) = self.index.remove(id) else {
            return false;
        };
        let d = self.layout.landmark_dim();
        self.state.remove(self.layout.landmark(slot), d);
        if let Some(area) = self.area.as_mut() {
            area.removed(slot, self.layout.landmark(slot), d);
        }
        self.landmarks.remove(slot);
        for lm in &self.landmarks[slot..] {
            *self.index.get_mut(&lm.id).expect("indexed") -= 1;
        }
        true
    }

    /// Merges landmark `drop` into `keep`, as two names of one point: the exact EKF update by
    /// the constraint `m_keep − m_drop = 0` (noise-free but for a `1e-12` m² floor), after
    /// which both carry the same mean and the same rows of P, and `drop` is marginalised out.
    /// O(n²). Nothing changes (and `false` is returned) when the update is degenerate.
    pub(crate) fn merge_landmarks(&mut self, keep: usize, drop: usize) -> bool {
        let (a, b) = (self.layout.landmark(keep), self.layout.landmark(drop));
        let m = self.state.mean();
        let mut stack = super::jacobian::Stacked::default();
        for k in 0..2 {
            stack.rows.push(vec![(a + k, 1.0), (b + k, -1.0)]);
            stack.nu.push(m[b + k] - m[a + k]);
            stack.q.push(1e-12);
        }
        let Ok(prepared) = self.prepare_rows(&stack) else {
            return false;
        };
        self.correct(prepared);
        let id = self.landmarks[drop].id.clone();
        let seen = self.landmarks[drop].observations;
        self.landmarks[keep].observations += seen;
        self.remove_landmark(&id)
    }

    /// A name for a new provisional feature; it keeps the name when confirmed, so names
    /// come from the same counter as the map's.
    pub(crate) fn fresh_provisional_id(&mut self) -> LandmarkId {
        loop {
            let id = self.fresh_id();
            if !self.provisional.iter().any(|p| p.id == id) {
                return id;
            }
        }
    }
}
