//! What readers see: the published snapshot and its landmark and robot views, and the reads
//! that take the filter lock (covariance blocks, state copies, trajectory pages).

use std::collections::HashSet;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use nalgebra::{DMatrix, Matrix2, Matrix3, Vector2};
use serde::{Deserialize, Serialize};

use super::ordering::RobotProgress;
use super::Session;
use crate::sessions::error::SessionError;
use crate::slam::filter::local_area::{AreaView, Held};
use crate::slam::{FilterStats, LandmarkId, Pose2};

/// Confirmed (in the state) or provisional (held outside it until seen often enough).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LandmarkStatus {
    /// Part of the joint state.
    Confirmed,
    /// A candidate feature outside the state.
    Provisional,
}

/// A landmark as readers see it.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkView {
    /// Its name.
    pub id: LandmarkId,
    /// World position \[m\].
    pub position: Vector2<f64>,
    /// 2×2 position covariance.
    pub covariance: Matrix2<f64>,
    /// Confirmed or provisional.
    pub status: LandmarkStatus,
    /// Sightings that went into it.
    pub observations: u64,
}

/// Per-session counters and timings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SessionStats {
    /// The filter's lifetime counters.
    pub filter: FilterStats,
    /// Batches accepted (refused ones change nothing, not even this).
    pub batches: u64,
    /// Steps applied.
    pub steps_applied: u64,
    /// Steps skipped as duplicates.
    pub steps_duplicate: u64,
    /// Total time spent in the filter.
    pub apply_time_total: Duration,
    /// Longest single step.
    pub apply_time_max_step: Duration,
    /// State dimension `n`.
    pub state_dim: usize,
    /// Bytes held by P.
    pub covariance_bytes: usize,
    /// Confirmed landmarks (with tentative initiation the unconfirmed ones in the state are
    /// counted in `provisional`).
    pub landmarks: usize,
    /// Provisional features.
    pub provisional: usize,
    /// Refused sightings the gate consensus applied; `None` without the rule.
    pub gate_overrides: Option<u64>,
}

/// The landmarks of a published snapshot. Listed when published, except in the local-area
/// mode while an area lasts: there the snapshot holds the area's view
/// ([`crate::slam::filter::local_area::AreaView`], `O(n_A²)` to publish) and the list is
/// computed when first read, once per version whoever reads it ([`MapLandmarks::all`]); a
/// window or a few landmarks cost only what they hold ([`MapLandmarks::within`], [`MapLandmarks::named`]). Either way every
/// estimate is the dense filter's, and reading never takes the filter's lock.
#[derive(Debug, Clone, Default)]
pub struct MapLandmarks {
    /// The list, in state order (filled at once, or on the first read of an area's view).
    listed: OnceLock<Vec<LandmarkView>>,
    /// The area's view, while one lasts.
    area: Option<Arc<AreaView>>,
    /// Provisional features held outside the state, listed after the area's landmarks.
    held: Vec<LandmarkView>,
}

impl From<Vec<LandmarkView>> for MapLandmarks {
    fn from(list: Vec<LandmarkView>) -> Self {
        Self {
            listed: OnceLock::from(list),
            ..Self::default()
        }
    }
}

impl PartialEq for MapLandmarks {
    fn eq(&self, other: &Self) -> bool {
        self.all() == other.all()
    }
}

/// A landmark of an area's view as readers see it (the mode has no tentative landmarks).
fn area_landmark(
    view: &AreaView,
    h: Held,
    (position, covariance): (Vector2<f64>, Matrix2<f64>),
) -> LandmarkView {
    let l = view.landmark(h);
    LandmarkView {
        id: l.id.clone(),
        position,
        covariance,
        status: LandmarkStatus::Confirmed,
        observations: l.observations,
    }
}

impl MapLandmarks {
    /// The landmarks of an area's view, then the provisional features `held` outside the state.
    pub(super) fn of_area(view: AreaView, held: Vec<LandmarkView>) -> Self {
        Self {
            listed: OnceLock::new(),
            area: Some(Arc::new(view)),
            held,
        }
    }

    /// Whether [`MapLandmarks::all`] is ready without computing (else it costs `O(n·n_A²)`:
    /// 40 ms at 10,000 landmarks, to be run off the async workers).
    pub fn is_listed(&self) -> bool {
        self.listed.get().is_some()
    }

    /// How many there are, without computing them.
    pub fn len(&self) -> usize {
        match (self.listed.get(), &self.area) {
            (Some(l), _) => l.len(),
            (None, Some(a)) => a.len() + self.held.len(),
            (None, None) => 0,
        }
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every landmark in state order, then provisional ones: computed once, on the first call
    /// (concurrent first callers wait for the one computing).
    pub fn all(&self) -> &[LandmarkView] {
        self.listed.get_or_init(|| {
            let Some(view) = &self.area else {
                return Vec::new();
            };
            let order = view.order();
            let estimates = view.estimates(&order);
            let mut out: Vec<LandmarkView> = order
                .iter()
                .zip(estimates)
                .map(|(&h, e)| area_landmark(view, h, e))
                .collect();
            out.extend(self.held.iter().cloned());
            out
        })
    }

    /// The landmarks whose position `keep` accepts, in the order of [`MapLandmarks::all`]:
    /// from the list once it is there, else the positions in one `O(n·n_A)` product and the
    /// covariances of the kept ones only (`O(n_A²)` each).
    pub fn within(&self, keep: impl Fn(&Vector2<f64>) -> bool) -> Vec<LandmarkView> {
        let (Some(view), false) = (&self.area, self.is_listed()) else {
            let all = self.all().iter();
            return all.filter(|l| keep(&l.position)).cloned().collect();
        };
        let order = view.order();
        let positions = view.positions(&order);
        let mut out: Vec<LandmarkView> = order
            .iter()
            .zip(&positions)
            .filter(|(_, p)| keep(p))
            .map(|(&h, _)| area_landmark(view, h, view.estimate(h)))
            .collect();
        out.extend(self.held.iter().filter(|l| keep(&l.position)).cloned());
        out
    }

    /// The landmarks named in `ids` that the map has, in the order of [`MapLandmarks::all`]:
    /// `O(n_A²)` each when not listed yet (what a batch's event lists).
    pub fn named(&self, ids: &HashSet<LandmarkId>) -> Vec<LandmarkView> {
        let (Some(view), false) = (&self.area, self.is_listed()) else {
            let all = self.all().iter();
            return all.filter(|l| ids.contains(&l.id)).cloned().collect();
        };
        let mut found: Vec<(usize, Held)> = ids
            .iter()
            .filter_map(|id| view.find(id).map(|(h, key)| (key, h)))
            .collect();
        found.sort_by_key(|&(key, _)| key);
        let mut out: Vec<LandmarkView> = found
            .into_iter()
            .map(|(_, h)| area_landmark(view, h, view.estimate(h)))
            .collect();
        out.extend(self.held.iter().filter(|l| ids.contains(&l.id)).cloned());
        out
    }
}

/// The cheap published view: pose, map and stats after the last batch.
#[derive(Debug, Clone, PartialEq)]
pub struct MapSnapshot {
    /// Bumped by every batch that applied a step; ETags and SSE ids derive from it.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Stamp of the last applied step that had one.
    pub stamp: Option<f64>,
    /// Current pose.
    pub pose: Pose2,
    /// Its 3×3 covariance.
    pub pose_covariance: Matrix3<f64>,
    /// Landmarks of the state in state order (with tentative initiation the unconfirmed ones
    /// marked provisional), then provisional features held outside the state.
    pub landmarks: MapLandmarks,
    /// Counters and timings.
    pub stats: SessionStats,
    /// Every robot of a multi-robot session, in state order; empty for a single robot.
    pub robots: Vec<RobotView>,
    /// Steps held in the reorder buffer.
    pub queued: usize,
    /// The sightings of the last applied step that had any.
    pub sightings: Option<Arc<LastSightings>>,
}

/// One step's sightings, where they were taken from.
#[derive(Debug, Clone, PartialEq)]
pub struct LastSightings {
    /// The robot that took them.
    pub robot: usize,
    /// Its sensor's pose after the step \[m, m, rad\].
    pub sensor: Pose2,
    /// The sightings as posted.
    pub sightings: Vec<crate::slam::Observation>,
}

/// One robot of a multi-robot session as readers see it.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotView {
    /// Its name.
    pub name: String,
    /// Current pose.
    pub pose: Pose2,
    /// Its 3×3 covariance.
    pub covariance: Matrix3<f64>,
    /// Accepted and applied progress.
    pub progress: RobotProgress,
}

/// One trajectory entry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryPoint {
    /// 0 for the initial pose, then 1, 2, … per applied step (in a multi-robot session the
    /// initial poses take 0..R and the index counts every robot's steps).
    pub index: u64,
    /// The robot whose pose this is (0 in a single-robot session).
    #[serde(default)]
    pub robot: usize,
    /// The step's seq.
    pub seq: Option<u64>,
    /// The step's stamp.
    pub stamp: Option<f64>,
    /// The sum of the `dt` of every step applied in the session up to this one, this one
    /// included \[s\]: the time of a step without a stamp (see
    /// [`crate::interop::scene::step_time`]); 0 for the initial poses.
    #[serde(default)]
    pub elapsed: f64,
    /// The pose estimate right after that step (not smoothed later).
    pub pose: Pose2,
}

/// Which trajectory points a read returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrajectoryRange {
    /// One robot's points (its index; 0 in a single-robot session), or every robot's,
    /// interleaved in application order.
    pub robot: Option<usize>,
    /// Only points with `index > since`.
    pub since: Option<u64>,
    /// At most this many.
    pub limit: usize,
    /// Each point's smoothed pose instead of its filtered one.
    pub smoothed: bool,
}

impl TrajectoryRange {
    /// Every robot's filtered points, from the oldest kept, up to `limit`.
    pub fn all(limit: usize) -> Self {
        Self {
            robot: None,
            since: None,
            limit,
            smoothed: false,
        }
    }
}

/// An entity of a covariance query.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Entity {
    /// x, y, θ (of the first robot in a multi-robot session).
    Robot,
    /// x, y, θ of a named robot of a multi-robot session.
    NamedRobot(String),
    /// x, y of a named landmark in the state.
    Landmark(String),
}

/// A joint covariance block.
#[derive(Debug, Clone, PartialEq)]
pub struct CovarianceBlock {
    /// Session version it was read at.
    pub version: u64,
    /// Row (and column) labels, e.g. `robot.theta`, `L3.x`.
    pub labels: Vec<String>,
    /// The block, `labels.len()` square.
    pub matrix: DMatrix<f64>,
}

/// A copy of the full state.
#[derive(Debug, Clone, PartialEq)]
pub struct StateCopy {
    /// Session version it was read at.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Component labels.
    pub labels: Vec<String>,
    /// The mean.
    pub mean: Vec<f64>,
    /// The covariance.
    pub covariance: DMatrix<f64>,
}

impl Session {
    /// Runs `read`, which takes the filter lock (a state copy, a covariance block, a
    /// trajectory page, an export), on the blocking pool, and whatever it then builds from the
    /// copy (serialising it) with it: a batch holds that lock while it applies, and a reader
    /// waiting for it on an async worker would stall every request that worker serves. At
    /// most `READERS_PER_SESSION` (4) of one session's reads hold a thread; later ones wait for
    /// a turn without one.
    pub async fn read<R: Send + 'static>(
        self: &Arc<Self>,
        read: impl FnOnce(&Session) -> R + Send + 'static,
    ) -> Result<R, SessionError> {
        let internal = |e: String| SessionError::Internal(e);
        let permit = self
            .readers
            .clone()
            .acquire_owned()
            .await
            .map_err(|e| internal(e.to_string()))?;
        let me = self.clone();
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            read(&me)
        })
        .await
        .map_err(|e| internal(e.to_string()))
    }

    /// The joint covariance block of `of`, in that order, under the short lock.
    pub fn covariance(
        &self,
        of: &[Entity],
        max_dim: usize,
    ) -> Result<CovarianceBlock, SessionError> {
        let st = self.lock()?;
        // Indices and the block are the dense filter's (in the local-area mode computed on the
        // side, without changing the filter).
        let f = &st.filter;
        let mut idx = Vec::new();
        let mut labels = Vec::new();
        for e in of {
            match e {
                Entity::Robot => {
                    let o = f.layout().robot(0);
                    idx.extend([o, o + 1, o + 2]);
                    labels.extend(["robot.x", "robot.y", "robot.theta"].map(String::from));
                }
                Entity::NamedRobot(name) => {
                    let r = self
                        .fleet
                        .index(name)
                        .ok_or_else(|| SessionError::UnknownRobot(name.clone()))?;
                    let o = f.layout().robot(r);
                    idx.extend([o, o + 1, o + 2]);
                    labels.extend(["x", "y", "theta"].map(|c| format!("robot:{name}.{c}")));
                }
                Entity::Landmark(id) => {
                    let slot = f
                        .dense_slot(id)
                        .ok_or_else(|| SessionError::UnknownLandmark(id.clone()))?;
                    let o = f.layout().landmark(slot);
                    idx.extend([o, o + 1]);
                    labels.extend([format!("{id}.x"), format!("{id}.y")]);
                }
            }
            if idx.len() > max_dim {
                return Err(SessionError::StateTooLarge {
                    dim: idx.len(),
                    max: max_dim,
                });
            }
        }
        Ok(CovarianceBlock {
            version: st.version,
            labels,
            matrix: f.dense_block(&idx),
        })
    }

    /// A copy of the full mean and covariance, refused when `n > max_dim`.
    pub fn state_copy(&self, max_dim: usize) -> Result<StateCopy, SessionError> {
        let st = self.lock()?;
        let dim = st.filter.area_size().1;
        if dim > max_dim {
            return Err(SessionError::StateTooLarge { dim, max: max_dim });
        }
        let dense = st.filter.dense();
        let f = &*dense;
        let labels = f.layout().labels(
            &self.robot_prefixes(),
            f.landmarks().iter().map(|l| l.id.as_str()),
        );
        Ok(StateCopy {
            version: st.version,
            seq: st.ordering.last_seq(),
            labels,
            mean: f.state().mean().to_vec(),
            covariance: f.state().to_matrix(),
        })
    }

    /// The label prefix of each robot's state components: `robot` for the one robot of a
    /// single-robot session, `robot:{name}` in a fleet.
    fn robot_prefixes(&self) -> Vec<String> {
        if self.fleet.is_multi() {
            let names = self.fleet.robots.iter();
            names.map(|r| format!("robot:{}", r.name)).collect()
        } else {
            vec!["robot".into()]
        }
    }

    /// The trajectory points `range` asks for, oldest first, and the session version they
    /// were read at; smoothed (see [`crate::slam::smoother`]) when it asks, each point as the
    /// fixed-lag smoother has it now, final once its keyframes have left the window. Smoothed
    /// points are refused for a session without a smoother.
    pub fn trajectory(
        &self,
        range: TrajectoryRange,
    ) -> Result<(u64, Vec<TrajectoryPoint>), SessionError> {
        let TrajectoryRange {
            robot,
            since,
            limit,
            smoothed,
        } = range;
        if smoothed && self.spec.filter.smoother.is_none() {
            return Err(SessionError::NoSmoother);
        }
        let st = self.lock()?;
        let start = since.map_or(0, |s| s.saturating_add(1));
        let first = st.trajectory.front().map_or(0, |p| p.index);
        let skip = usize::try_from(start.saturating_sub(first)).unwrap_or(usize::MAX);
        let pts = st
            .trajectory
            .iter()
            .skip(skip)
            .filter(|p| robot.is_none_or(|r| p.robot == r))
            .take(limit)
            .copied()
            .collect();
        let mut pts: Vec<TrajectoryPoint> = pts;
        if smoothed {
            for r in 0..st.filter.robot_count() {
                let mut mine: Vec<TrajectoryPoint> =
                    pts.iter().filter(|p| p.robot == r).copied().collect();
                st.smoothed(r, &mut mine);
                let mut it = mine.into_iter();
                for p in pts.iter_mut().filter(|p| p.robot == r) {
                    *p = it.next().expect("same points");
                }
            }
        }
        Ok((st.version, pts))
    }
}
