//! `GET /v1/sessions/{id}/export.mcap`: a session as an MCAP file, the topics and schemas of
//! [`super::scene`] in protobuf encoding (Foxglove's own SDK writes it, with its schemas'
//! descriptors, so any MCAP reader decodes it without slamd's help).
//!
//! Contents, every message's log and publish time its step's time ([`scene::point_time`]):
//! - per kept trajectory point, oldest first: its robot's pose (`/slamd/<id>/pose`, a fleet's
//!   `/slamd/<id>/robot_<k>/pose`) and the transform `map` → its `base_link` on `/tf`;
//! - at the last point's time: the current map (`/slamd/<id>/map`) and the kept trajectory as
//!   line strips (`/slamd/<id>/trajectory`);
//! - a metadata record `slamd` (`session_id`, `version`, `exported_by`).
//!
//! The session keeps no sightings, so the file has no `/slamd/<id>/sightings` channel.
//! Uncompressed (the SDK is built without lz4/zstd); chunked and indexed.

use std::collections::BTreeMap;
use std::io::Cursor;

use foxglove::messages::{FrameTransforms, PoseInFrame, SceneUpdate};
use foxglove::{Context, FoxgloveError, McapWriteOptions};

use super::scene::{self, Topics};
use crate::sessions::{MapSnapshot, TrajectoryPoint};

/// The media type of an MCAP file, as IANA registers it (older tools say `application/x-mcap`).
pub const MCAP_MEDIA_TYPE: &str = "application/vnd.mcap";

/// Bytes an export is budgeted per trajectory point (a pose and a transform message with
/// their record, index and chunk overhead, and its point in the trajectory scene) and per
/// landmark (its entity), for the memory budget; generous, so that the hold covers the file.
pub const BYTES_PER_POINT: u64 = 512;
/// See [`BYTES_PER_POINT`].
pub const BYTES_PER_LANDMARK: u64 = 1024;
/// The schemas, channels, metadata and summary of an export, whatever its size.
pub const BYTES_FIXED: u64 = 64 * 1024;

/// The most bytes [`write()`] produces for `points` trajectory points and `landmarks` landmarks.
pub fn budget(points: usize, landmarks: usize) -> u64 {
    BYTES_FIXED
        .saturating_add(BYTES_PER_POINT.saturating_mul(points as u64))
        .saturating_add(BYTES_PER_LANDMARK.saturating_mul(landmarks as u64 + 8))
}

/// What an export holds: which session, and its views read at one version.
#[derive(Debug, Clone, Copy)]
pub struct SessionViews<'a> {
    /// The session's id.
    pub id: &'a str,
    /// Whether it is a multi-robot session (names per robot).
    pub fleet: bool,
    /// Its published map and poses.
    pub snapshot: &'a MapSnapshot,
    /// Its kept trajectory, oldest first.
    pub trajectory: &'a [TrajectoryPoint],
}

/// The MCAP file of a session's views.
pub fn write(v: SessionViews<'_>) -> Result<Vec<u8>, FoxgloveError> {
    // A context of its own: nothing else logs to these channels, no other sink sees them.
    let ctx = Context::new();
    let writer = ctx
        .mcap_writer_with_options(McapWriteOptions::default())
        .create(Cursor::new(Vec::new()))?;
    let robots = v.trajectory.iter().map(|p| p.robot + 1).max().unwrap_or(1);
    let poses: Vec<_> = (0..robots)
        .map(|k| {
            let topic = scene::pose_topic(v.id, k, v.fleet);
            ctx.channel_builder(topic).build::<PoseInFrame>()
        })
        .collect();
    let tf = ctx
        .channel_builder(scene::TF_TOPIC)
        .build::<FrameTransforms>();
    let topics = Topics::of(v.id);
    let map = ctx.channel_builder(topics.map).build::<SceneUpdate>();
    let trajectory = ctx
        .channel_builder(topics.trajectory)
        .build::<SceneUpdate>();
    for p in v.trajectory {
        let t = scene::timestamp(scene::point_time(p));
        poses[p.robot].log_with_time(&scene::pose_in_frame(&p.pose, t), t);
        let one = FrameTransforms {
            transforms: vec![scene::frame_transform(p.robot, v.fleet, &p.pose, t)],
        };
        tf.log_with_time(&one, t);
    }
    let last = v.trajectory.last().map_or(0.0, scene::point_time);
    let t = scene::timestamp(last);
    map.log_with_time(&scene::map_scene(v.snapshot, t), t);
    trajectory.log_with_time(&scene::trajectory_scene(v.trajectory, t), t);
    let meta = BTreeMap::from([
        ("session_id".to_string(), v.id.to_string()),
        ("version".to_string(), v.snapshot.version.to_string()),
        (
            "exported_by".to_string(),
            concat!("slamd ", env!("CARGO_PKG_VERSION")).to_string(),
        ),
    ]);
    writer.write_metadata("slamd", meta)?;
    Ok(writer.close()?.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slam::Pose2;
    use nalgebra::Matrix3;

    /// An MCAP file begins and ends with these bytes.
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";

    #[test]
    fn a_file_is_framed_by_the_magic_and_names_its_topics_and_schemas() {
        let snapshot = MapSnapshot {
            version: 2,
            seq: None,
            stamp: None,
            pose: Pose2::new(1.0, 0.0, 0.0),
            pose_covariance: Matrix3::identity(),
            landmarks: Vec::new().into(),
            stats: Default::default(),
            robots: Vec::new(),
            queued: 0,
            sightings: None,
        };
        let pt = |index, x| TrajectoryPoint {
            index,
            robot: 0,
            seq: None,
            stamp: None,
            elapsed: x,
            pose: Pose2::new(x, 0.0, 0.0),
        };
        let file = write(SessionViews {
            id: "s1",
            fleet: false,
            snapshot: &snapshot,
            trajectory: &[pt(0, 0.0), pt(1, 1.0)],
        })
        .expect("writes");
        assert!(file.starts_with(MAGIC) && file.ends_with(MAGIC));
        let has = |s: &str| file.windows(s.len()).any(|w| w == s.as_bytes());
        for s in [
            "/slamd/s1/pose",
            "/tf",
            "/slamd/s1/map",
            "/slamd/s1/trajectory",
        ] {
            assert!(has(s), "{s}");
        }
        for s in [
            "foxglove.PoseInFrame",
            "foxglove.FrameTransforms",
            "foxglove.SceneUpdate",
        ] {
            assert!(has(s), "{s}");
        }
        assert!(!has("/slamd/s1/sightings"));
        assert!(file.len() as u64 <= budget(2, 0));
    }
}
