//! Saving and restoring a filter: everything but its configuration as plain data, and the
//! filter rebuilt from it bit for bit.

use std::collections::HashMap;

use nalgebra::{DMatrix, Matrix3, Vector2};
use serde::{Deserialize, Serialize};

use super::{CloneRing, EkfSlam, FilterStats, Landmark};
use crate::slam::config::{FilterConfig, RobotModel};
use crate::slam::geometry::Pose2;
use crate::slam::landmarks::Provisional;
use crate::slam::layout::StateLayout;
use crate::slam::state::GaussianState;

impl EkfSlam {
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
            local_area: self.area.as_ref().map(|a| Box::new(a.to_snapshot())),
            gate_records: self.gate_records.clone(),
            held_closures: self.held_closures.clone(),
            anchors: self.anchors.iter().map(|q| [q.x, q.y]).collect(),
        }
    }

    /// The filter a [`FilterSnapshot`] was taken of, given the configuration it ran with: every
    /// later step gives bit for bit what the original would have (derived data, the name index
    /// and the gate thresholds, are recomputed deterministically). Checks only the shape; the
    /// values are trusted as the filter's own.
    pub fn restore(
        config: FilterConfig,
        robots: &[RobotModel],
        snap: FilterSnapshot,
    ) -> Result<Self, SnapshotError> {
        let n = StateLayout::new(&config, robots.len()).dim(snap.landmarks.len());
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
                return Err(SnapshotError::DuplicateLandmark(lm.id.to_string()));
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
        let mut f = Self::new(config, &init);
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
        // A snapshot taken before the rule existed (or without it) starts the records afresh.
        if !snap.gate_records.is_empty() {
            if snap.gate_records.len() != f.gate_records.len() {
                return Err(SnapshotError::Robots);
            }
            f.gate_records = snap.gate_records;
        }
        for h in &snap.held_closures {
            if h.robot >= f.robots.len() || !f.index.contains_key(&h.landmark) {
                return Err(SnapshotError::HeldClosure);
            }
        }
        f.held_closures = snap.held_closures;
        if !f.anchors.is_empty() {
            f.anchors = match snap.anchors.len() {
                0 => (0..f.robots.len())
                    .map(|r| {
                        let p = f.robot_pose(r);
                        Vector2::new(p.x, p.y)
                    })
                    .collect(),
                k if k == f.robots.len() => snap
                    .anchors
                    .iter()
                    .map(|&[x, y]| Vector2::new(x, y))
                    .collect(),
                _ => return Err(SnapshotError::Robots),
            };
        }
        if let Some(area) = snap.local_area {
            let (active, slots) = (f.state.dim(), f.landmarks.len());
            let layout = (f.layout.landmarks_start(), f.layout.landmark_dim());
            let area = super::local_area::LocalArea::from_snapshot(*area, (active, slots), layout)
                .ok_or(SnapshotError::LocalArea)?;
            f.area = Some(Box::new(area));
        }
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
    pub provisional: Vec<Provisional>,
    /// Lifetime counters.
    pub stats: FilterStats,
    /// Per robot, its keyframe ring (empty without a smoother).
    #[serde(default)]
    pub clones: Vec<CloneRing>,
    /// In the local-area mode, the area as it stands: `mean`, `covariance_lower` and
    /// `landmarks` are then its active part (the dense state is
    /// [`EkfSlam::dense`]`().snapshot()`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub local_area: Option<Box<super::local_area::LocalAreaSnapshot>>,
    /// Per robot, its recent gate refusals (empty without
    /// [`GateConsensus`](crate::slam::config::GateConsensus)).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gate_records: Vec<super::GateRecord>,
    /// Sightings held back as unconfirmed loop closures; empty in snapshots from before the
    /// rule and while none is held.
    #[serde(default)]
    pub held_closures: Vec<super::HeldClosure>,
    /// Per robot, its anchor (observability-constrained linearisation only; empty otherwise
    /// and in snapshots from before it was kept, when the robots' poses stand in).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub anchors: Vec<[f64; 2]>,
}

/// Why a [`FilterSnapshot`] cannot be restored with a configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[allow(missing_docs)] // a variant's fields are the values its message names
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
    /// The snapshot's local area does not fit its state.
    #[error("the snapshot's local area does not fit its state")]
    LocalArea,
    /// A held loop closure names a robot or a landmark the snapshot does not have.
    #[error("a held loop closure names a robot or landmark the snapshot does not have")]
    HeldClosure,
}
