//! Wire types of the read routes' answers: the pose (plain and ROS layouts), the map, a
//! covariance block, the full state, the trajectory and the statistics. Re-exported by
//! [`super::dto`].

use nalgebra::Matrix2;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::dto::{rows, Matrix};
use crate::sessions::{LandmarkStatus, LandmarkView, MapSnapshot, SessionStats, StateCopy};
use crate::slam::{geometry::Ellipse, LandmarkId};

/// The pose estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PoseResponse {
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Stamp of the last applied step that had one.
    pub stamp: Option<f64>,
    /// Session version.
    pub version: u64,
    /// \[m\].
    pub x: f64,
    /// \[m\].
    pub y: f64,
    /// \[rad\].
    pub theta: f64,
    /// 3×3 over x, y, θ.
    pub covariance: Matrix,
}

/// A ROS `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosPoint {
    /// \[m\].
    pub x: f64,
    /// \[m\].
    pub y: f64,
    /// \[m\], always 0.
    pub z: f64,
}

/// A ROS `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosQuaternion {
    /// 0.
    pub x: f64,
    /// 0.
    pub y: f64,
    /// sin(θ/2).
    pub z: f64,
    /// cos(θ/2).
    pub w: f64,
}

/// A ROS `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosPose {
    /// Position.
    pub position: RosPoint,
    /// Yaw-only orientation.
    pub orientation: RosQuaternion,
}

/// The pose in ROS `PoseWithCovariance` layout (`?format=ros`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RosPoseResponse {
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Stamp of the last applied step that had one.
    pub stamp: Option<f64>,
    /// Session version.
    pub version: u64,
    /// Always `map`.
    pub frame_id: String,
    /// The pose.
    pub pose: RosPose,
    /// Row-major 6×6 over (x, y, z, roll, pitch, yaw); yaw is index 5. The planar filter does
    /// not estimate z, roll, pitch: their variances are [`ROS_UNESTIMATED_VARIANCE`] (1e6, the
    /// ROS convention for "unknown"), their cross terms 0.
    pub covariance: Vec<f64>,
}

/// Variance reported for z, roll and pitch in the ROS layout.
pub const ROS_UNESTIMATED_VARIANCE: f64 = 1e6;

/// `GET /pose` answers either layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum PoseReply {
    /// Default layout.
    Plain(PoseResponse),
    /// `?format=ros`.
    Ros(RosPoseResponse),
}

impl PoseResponse {
    /// From a snapshot.
    pub fn from_snapshot(s: &MapSnapshot) -> Self {
        Self {
            seq: s.seq,
            stamp: s.stamp,
            version: s.version,
            x: s.pose.x,
            y: s.pose.y,
            theta: s.pose.theta,
            covariance: rows(&s.pose_covariance),
        }
    }
}

impl RosPoseResponse {
    /// From a snapshot: (x, y, θ) map to indices (0, 1, 5).
    pub fn from_snapshot(s: &MapSnapshot) -> Self {
        let mut cov = vec![0.0; 36];
        let at = [0usize, 1, 5];
        for (r, &i) in at.iter().enumerate() {
            for (c, &j) in at.iter().enumerate() {
                cov[6 * i + j] = s.pose_covariance[(r, c)];
            }
        }
        for k in 2..5 {
            cov[6 * k + k] = ROS_UNESTIMATED_VARIANCE;
        }
        let (sh, ch) = (s.pose.theta / 2.0).sin_cos();
        Self {
            seq: s.seq,
            stamp: s.stamp,
            version: s.version,
            frame_id: "map".into(),
            pose: RosPose {
                position: RosPoint {
                    x: s.pose.x,
                    y: s.pose.y,
                    z: 0.0,
                },
                orientation: RosQuaternion {
                    x: 0.0,
                    y: 0.0,
                    z: sh,
                    w: ch,
                },
            },
            covariance: cov,
        }
    }
}

/// Confirmed or provisional.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum LandmarkStatusDto {
    /// In the joint state.
    Confirmed,
    /// A candidate outside the state (its covariance ignores correlations).
    Provisional,
}

/// The 95 % confidence ellipse of a landmark position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct EllipseDto {
    /// 0.95.
    pub confidence: f64,
    /// √(χ²₂(0.95) λ_max) \[m\], χ²₂(0.95) ≈ 5.991.
    pub semi_major: f64,
    /// √(χ²₂(0.95) λ_min) \[m\].
    pub semi_minor: f64,
    /// Angle of the major axis from world x \[rad\], in (−π/2, π/2].
    pub angle: f64,
}

impl EllipseDto {
    /// The 95 % ellipse of a 2×2 covariance ([`Ellipse::of`]).
    pub fn of(c: &Matrix2<f64>) -> Self {
        let e = Ellipse::of(c);
        Self {
            confidence: e.confidence,
            semi_major: e.semi_major,
            semi_minor: e.semi_minor,
            angle: e.angle,
        }
    }
}

/// A landmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LandmarkDto {
    /// Its name.
    #[schema(value_type = String)]
    pub id: LandmarkId,
    /// \[m\].
    pub x: f64,
    /// \[m\].
    pub y: f64,
    /// 2×2 over x, y.
    pub covariance: Matrix,
    /// Confirmed or provisional.
    pub status: LandmarkStatusDto,
    /// Sightings that went into it.
    pub observations: u64,
    /// 95 % ellipse.
    pub ellipse: EllipseDto,
}

impl From<&LandmarkView> for LandmarkDto {
    fn from(l: &LandmarkView) -> Self {
        Self {
            id: l.id.clone(),
            x: l.position.x,
            y: l.position.y,
            covariance: rows(&l.covariance),
            status: match l.status {
                LandmarkStatus::Confirmed => LandmarkStatusDto::Confirmed,
                LandmarkStatus::Provisional => LandmarkStatusDto::Provisional,
            },
            observations: l.observations,
            ellipse: EllipseDto::of(&l.covariance),
        }
    }
}

/// The map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct MapResponse {
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Session version.
    pub version: u64,
    /// Confirmed landmarks in state order, then provisional ones.
    pub landmarks: Vec<LandmarkDto>,
    /// Multi-robot sessions: every robot's pose with its 95 % position ellipse.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub robots: Vec<super::robots::RobotPoseDto>,
}

impl From<&MapSnapshot> for MapResponse {
    fn from(s: &MapSnapshot) -> Self {
        Self::with(s, s.landmarks.all().iter().map(LandmarkDto::from).collect())
    }
}

impl MapResponse {
    /// The map with the landmarks whose position `keep` accepts (a window of a big map: only
    /// those are converted, and in the local-area mode only those are computed).
    pub fn of(s: &MapSnapshot, keep: impl Fn(&nalgebra::Vector2<f64>) -> bool) -> Self {
        let kept = s.landmarks.within(keep);
        Self::with(s, kept.iter().map(LandmarkDto::from).collect())
    }

    fn with(s: &MapSnapshot, landmarks: Vec<LandmarkDto>) -> Self {
        Self {
            seq: s.seq,
            version: s.version,
            landmarks,
            robots: s
                .robots
                .iter()
                .map(|r| super::robots::RobotPoseDto::of(r, s))
                .collect(),
        }
    }
}

/// A joint covariance block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CovarianceResponse {
    /// Session version.
    pub version: u64,
    /// The entities asked for, in order.
    pub of: Vec<String>,
    /// Row (and column) labels: `robot.x`, `robot.y`, `robot.theta`, `<id>.x`, `<id>.y`.
    pub labels: Vec<String>,
    /// The block, row-major.
    pub matrix: Matrix,
}

/// The full state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StateResponse {
    /// Session version.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Component labels (`<id>.s` for estimated signatures).
    pub labels: Vec<String>,
    /// The mean.
    pub mean: Vec<f64>,
    /// The covariance, row-major.
    pub covariance: Matrix,
}

impl StateResponse {
    /// The JSON of the [`StateResponse`] of `st`, byte for byte, in chunks of about
    /// `chunk` bytes: the head, then the covariance a few rows at a time, written as they are
    /// asked for. A reader of a large state thus holds its copy of P and one chunk, not P
    /// again as rows plus its whole text (9× the copy at 1000 landmarks).
    pub fn json_chunks(st: StateCopy, chunk: usize) -> impl Iterator<Item = Vec<u8>> + Send {
        #[derive(Serialize)]
        struct Head<'a> {
            version: u64,
            seq: Option<u64>,
            labels: &'a [String],
            mean: &'a [f64],
        }
        let mut head = serde_json::to_vec(&Head {
            version: st.version,
            seq: st.seq,
            labels: &st.labels,
            mean: &st.mean,
        })
        .expect("numbers and strings serialise");
        head.pop(); // the closing brace
        head.extend_from_slice(b",\"covariance\":[");
        let p = st.covariance;
        let n = p.nrows();
        let mut row = 0;
        let mut first = Some(head);
        std::iter::from_fn(move || {
            if row > n {
                return None;
            }
            let mut out = first.take().unwrap_or_default();
            let mut values = Vec::with_capacity(p.ncols());
            while row < n && out.len() < chunk {
                if row > 0 {
                    out.push(b',');
                }
                values.clear();
                values.extend(p.row(row).iter().copied());
                serde_json::to_writer(&mut out, &values).expect("numbers serialise");
                row += 1;
            }
            if row == n {
                out.extend_from_slice(b"]}");
                row += 1;
            }
            Some(out)
        })
    }
}

/// One pose of the trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrajectoryPointDto {
    /// 0 for the initial pose, then one per applied step; pass as `since` to page.
    pub index: u64,
    /// The step's seq.
    pub seq: Option<u64>,
    /// The step's stamp.
    pub stamp: Option<f64>,
    /// \[m\].
    pub x: f64,
    /// \[m\].
    pub y: f64,
    /// \[rad\].
    pub theta: f64,
}

impl From<&crate::sessions::TrajectoryPoint> for TrajectoryPointDto {
    fn from(p: &crate::sessions::TrajectoryPoint) -> Self {
        Self {
            index: p.index,
            seq: p.seq,
            stamp: p.stamp,
            x: p.pose.x,
            y: p.pose.y,
            theta: p.pose.theta,
        }
    }
}

/// The pose history (filtered estimates, as they were after each step).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrajectoryResponse {
    /// Session version.
    pub version: u64,
    /// Oldest first.
    pub poses: Vec<TrajectoryPointDto>,
}

/// Sightings by outcome.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SightingCounts {
    /// Updated a landmark.
    pub updated: u64,
    /// Created one.
    pub created: u64,
    /// Held provisional.
    pub provisional: u64,
    /// Rejected, any reason.
    pub rejected: u64,
    /// Of those, by the outlier gate.
    pub rejected_outlier: u64,
    /// Dropped as ambiguous.
    pub ambiguous: u64,
    /// Landmarks pruned.
    pub pruned: u64,
    /// Of the updated, how many the outlier gate refused and the gate consensus applied (the
    /// robot's estimate was wrong, not the names); absent without `gate_consensus`. A filter
    /// that needs it often is one whose noise model its robot does not meet.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate_overrides: Option<u64>,
}

/// Time spent in the filter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Timings {
    /// Mean per applied step \[µs\].
    pub apply_mean_us: f64,
    /// Longest single step \[µs\].
    pub apply_max_us: f64,
    /// Total \[ms\].
    pub apply_total_ms: f64,
}

/// Memory held by the state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct MemoryDto {
    /// State dimension n.
    pub state_dim: usize,
    /// Bytes of the covariance buffer.
    pub covariance_bytes: usize,
}

/// Counters, NIS and timings of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StatsResponse {
    /// Session version.
    pub version: u64,
    /// Last applied seq.
    pub seq: Option<u64>,
    /// Batches accepted.
    pub batches: u64,
    /// Steps applied.
    pub steps_applied: u64,
    /// Steps skipped as duplicates.
    pub steps_duplicate: u64,
    /// Sightings by outcome.
    pub sightings: SightingCounts,
    /// Mean NIS of applied sightings (≈ 2 for a consistent filter); null before any.
    pub nis_mean: Option<f64>,
    /// NIS values averaged.
    pub nis_count: u64,
    /// Filter time.
    pub timings: Timings,
    /// State size.
    pub memory: MemoryDto,
    /// Confirmed landmarks.
    pub landmarks: usize,
    /// Provisional features.
    pub provisional: usize,
}

impl StatsResponse {
    /// From a snapshot.
    pub fn from_snapshot(s: &MapSnapshot) -> Self {
        let st: &SessionStats = &s.stats;
        let f = &st.filter;
        let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
        Self {
            version: s.version,
            seq: s.seq,
            batches: st.batches,
            steps_applied: st.steps_applied,
            steps_duplicate: st.steps_duplicate,
            sightings: SightingCounts {
                updated: f.updates,
                created: f.created,
                provisional: f.provisional,
                rejected: f.rejected,
                rejected_outlier: f.rejected_outlier,
                ambiguous: f.ambiguous,
                pruned: f.pruned,
                gate_overrides: st.gate_overrides,
            },
            nis_mean: (f.nis_count > 0).then(|| f.nis_sum / f.nis_count as f64),
            nis_count: f.nis_count,
            timings: Timings {
                apply_mean_us: if st.steps_applied > 0 {
                    us(st.apply_time_total) / st.steps_applied as f64
                } else {
                    0.0
                },
                apply_max_us: us(st.apply_time_max_step),
                apply_total_ms: st.apply_time_total.as_secs_f64() * 1e3,
            },
            memory: MemoryDto {
                state_dim: st.state_dim,
                covariance_bytes: st.covariance_bytes,
            },
            landmarks: st.landmarks,
            provisional: st.provisional,
        }
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Matrix2, Matrix3, Vector2};

    use super::*;
    use crate::sessions::SessionStats;
    use crate::slam::Pose2;

    fn snapshot(pose: Pose2, cov: Matrix3<f64>) -> MapSnapshot {
        MapSnapshot {
            version: 4,
            seq: Some(9),
            stamp: Some(1.5),
            pose,
            pose_covariance: cov,
            landmarks: vec![LandmarkView {
                id: "L1".into(),
                position: Vector2::new(2.0, -1.0),
                covariance: Matrix2::new(0.04, 0.01, 0.01, 0.09),
                status: LandmarkStatus::Confirmed,
                observations: 5,
            }]
            .into(),
            stats: SessionStats::default(),
            robots: Vec::new(),
            queued: 0,
            sightings: None,
        }
    }

    #[test]
    fn the_ros_layout_puts_x_y_theta_at_0_1_5_and_the_heading_in_a_unit_quaternion() {
        let cov = Matrix3::new(1.0, 0.1, 0.2, 0.1, 2.0, 0.3, 0.2, 0.3, 3.0);
        let theta = 2.5;
        let r = RosPoseResponse::from_snapshot(&snapshot(Pose2::new(1.0, 2.0, theta), cov));
        let at = |i: usize, j: usize| r.covariance[6 * i + j];
        assert_eq!((at(0, 0), at(1, 1), at(5, 5)), (1.0, 2.0, 3.0));
        assert_eq!(
            (at(0, 1), at(1, 0), at(0, 5), at(5, 1)),
            (0.1, 0.1, 0.2, 0.3)
        );
        for k in 2..5 {
            assert_eq!(at(k, k), ROS_UNESTIMATED_VARIANCE);
            assert_eq!(at(0, k), 0.0);
        }
        let q = &r.pose.orientation;
        assert!((q.x.powi(2) + q.y.powi(2) + q.z.powi(2) + q.w.powi(2) - 1.0).abs() < 1e-15);
        // The yaw of (0, 0, z, w) is 2·atan2(z, w).
        assert!((2.0 * q.z.atan2(q.w) - theta).abs() < 1e-12);
        assert_eq!(
            (r.pose.position.x, r.pose.position.y, r.pose.position.z),
            (1.0, 2.0, 0.0)
        );
        assert_eq!(r.frame_id, "map");
    }

    #[test]
    fn a_landmark_on_the_wire_carries_its_view_and_its_ellipse() {
        let snap = snapshot(Pose2::default(), Matrix3::identity());
        let l = LandmarkDto::from(&snap.landmarks.all()[0]);
        assert_eq!(
            (l.id.as_str(), l.x, l.y, l.observations),
            ("L1", 2.0, -1.0, 5)
        );
        assert_eq!(l.covariance, vec![vec![0.04, 0.01], vec![0.01, 0.09]]);
        assert_eq!(l.status, LandmarkStatusDto::Confirmed);
        // The ellipse's axes: √(χ²₂(0.95) λ) of the covariance's eigenvalues.
        let c = Matrix2::new(0.04, 0.01, 0.01, 0.09);
        let eig = c.symmetric_eigen().eigenvalues;
        let (lo, hi): (f64, f64) = (eig.min(), eig.max());
        assert!((l.ellipse.semi_major - (5.991_464_547 * hi).sqrt()).abs() < 1e-9);
        assert!((l.ellipse.semi_minor - (5.991_464_547 * lo).sqrt()).abs() < 1e-9);
        assert_eq!(l.ellipse.confidence, 0.95);
        let json = serde_json::to_value(&l).unwrap();
        assert_eq!(json["id"], "L1");
    }
}
