//! A session's reader views as Foxglove well-known schema messages, for the MCAP export and the
//! live Foxglove endpoint alike: pure functions, one per message, no I/O.
//!
//! Names follow ROS conventions so that a ROS 2 bridge maps them one to one:
//!
//! | what | topic | schema | frame |
//! |---|---|---|---|
//! | the pose | `/slamd/<id>/pose` (fleet: `/slamd/<id>/robot_<k>/pose`) | `foxglove.PoseInFrame` | `map` |
//! | map → robot | `/tf` | `foxglove.FrameTransforms` | `map` → `base_link` (fleet: `robot_<k>/base_link`) |
//! | the map | `/slamd/<id>/map` | `foxglove.SceneUpdate` | `map` |
//! | the last step's sightings | `/slamd/<id>/sightings` | `foxglove.SceneUpdate` | `map` |
//! | the trajectory | `/slamd/<id>/trajectory` | `foxglove.SceneUpdate` | `map` |
//!
//! `k` is the robot's index in state order (a fleet's robot names are free text, a frame id
//! is not); each robot entity carries its name in its metadata. The planar state is drawn at
//! z = 0 with yaw-only orientations. Ellipses are 95 % confidence regions
//! ([`Ellipse::of`], the same figures `/map` reports) drawn as flattened spheres.
//!
//! Times: a step's time is its stamp, or for a step without one the sum of the `dt` of every
//! step from the start (the trajectory point's `elapsed`): [`step_time`], the one place of that
//! rule; [`timestamp`] makes the message time of it.

use foxglove::messages::{
    scene_entity_deletion, ArrowPrimitive, Color, FrameTransform, FrameTransforms, KeyValuePair,
    LinePrimitive, Point3, Pose, PoseInFrame, Quaternion, SceneEntity, SceneEntityDeletion,
    SceneUpdate, SpherePrimitive, Timestamp, Vector3,
};
use nalgebra::{Matrix2, Matrix3};

use crate::sessions::{LandmarkStatus, LandmarkView, MapSnapshot, TrajectoryPoint};
use crate::slam::geometry::Ellipse;
use crate::slam::{Observation, Pose2};

/// The fixed world frame.
pub const MAP_FRAME: &str = "map";
/// The transforms topic (ROS `/tf`).
pub const TF_TOPIC: &str = "/tf";
/// Thickness of the ellipses (flattened spheres) along z \[m\].
pub const ELLIPSE_THICKNESS: f64 = 0.01;
/// Diameter of a landmark's marker sphere \[m\].
pub const LANDMARK_DIAMETER: f64 = 0.15;
/// Width of trajectory and sighting lines \[m\].
pub const LINE_THICKNESS: f64 = 0.03;
/// Length of the arrow drawn along a robot's heading \[m\].
pub const HEADING_ARROW: f64 = 0.5;

/// Confirmed landmarks: opaque blue; their ellipses translucent blue.
pub const CONFIRMED: Color = rgba(0.12, 0.47, 0.71, 1.0);
/// Provisional landmarks: translucent orange; their ellipses fainter still.
pub const PROVISIONAL: Color = rgba(1.0, 0.5, 0.05, 0.6);
/// Robots, their pose ellipses and trajectories: green.
pub const ROBOT: Color = rgba(0.17, 0.63, 0.17, 1.0);
/// Sighting lines: red.
pub const SIGHTING: Color = rgba(0.84, 0.15, 0.16, 0.8);

const fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

/// The topics of one session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    /// `/slamd/<id>/map`.
    pub map: String,
    /// `/slamd/<id>/sightings`.
    pub sightings: String,
    /// `/slamd/<id>/trajectory`.
    pub trajectory: String,
}

impl Topics {
    /// The topics of session `id`.
    pub fn of(id: &str) -> Self {
        Self {
            map: format!("/slamd/{id}/map"),
            sightings: format!("/slamd/{id}/sightings"),
            trajectory: format!("/slamd/{id}/trajectory"),
        }
    }
}

/// The pose topic of robot `robot` of session `id`: `/slamd/<id>/pose` in a single-robot
/// session (`fleet = false`), `/slamd/<id>/robot_<k>/pose` in a fleet.
pub fn pose_topic(id: &str, robot: usize, fleet: bool) -> String {
    if fleet {
        format!("/slamd/{id}/robot_{robot}/pose")
    } else {
        format!("/slamd/{id}/pose")
    }
}

/// The body frame of robot `robot`: `base_link` in a single-robot session, `robot_<k>/base_link`
/// in a fleet.
pub fn base_link(robot: usize, fleet: bool) -> String {
    if fleet {
        format!("robot_{robot}/base_link")
    } else {
        "base_link".into()
    }
}

/// The one rule for a step's time \[s\]: its stamp, or for a step without one `elapsed`, the sum
/// of `dt` from the start up to and including it (the initial poses are at 0 unless stamped).
pub fn step_time(stamp: Option<f64>, elapsed: f64) -> f64 {
    stamp.unwrap_or(elapsed)
}

/// The time of a trajectory point ([`step_time`] of its stamp and elapsed time).
pub fn point_time(p: &TrajectoryPoint) -> f64 {
    step_time(p.stamp, p.elapsed)
}

/// A message time from a step's time \[s\] (negative times saturate to 0).
pub fn timestamp(secs: f64) -> Timestamp {
    Timestamp::saturating_from_epoch_secs_f64(secs)
}

/// The rotation by `yaw` about z.
pub fn yaw_quaternion(yaw: f64) -> Quaternion {
    let (s, c) = (0.5 * yaw).sin_cos();
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: s,
        w: c,
    }
}

fn point(x: f64, y: f64) -> Point3 {
    Point3 { x, y, z: 0.0 }
}

fn planar_pose(x: f64, y: f64, yaw: f64) -> Pose {
    Pose {
        position: Some(Vector3 { x, y, z: 0.0 }),
        orientation: Some(yaw_quaternion(yaw)),
    }
}

/// The 3D pose of a planar one.
pub fn pose(p: &Pose2) -> Pose {
    planar_pose(p.x, p.y, p.theta)
}

/// The flattened sphere of the 95 % ellipse of a position covariance centred at (x, y): diameters
/// twice the semi-axes, rotated to the major axis.
pub fn ellipse_sphere(x: f64, y: f64, covariance: &Matrix2<f64>, color: Color) -> SpherePrimitive {
    let e = Ellipse::of(covariance);
    SpherePrimitive {
        pose: Some(planar_pose(x, y, e.angle)),
        size: Some(Vector3 {
            x: 2.0 * e.semi_major,
            y: 2.0 * e.semi_minor,
            z: ELLIPSE_THICKNESS,
        }),
        color: Some(color),
    }
}

fn translucent(c: Color, alpha: f64) -> Color {
    Color {
        a: c.a * alpha,
        ..c
    }
}

fn meta(pairs: &[(&str, String)]) -> Vec<KeyValuePair> {
    let kv = |(k, v): &(&str, String)| KeyValuePair {
        key: (*k).into(),
        value: v.clone(),
    };
    pairs.iter().map(kv).collect()
}

/// Robot `k`'s pose on `/slamd/<id>/pose`: a `PoseInFrame` in `map`.
pub fn pose_in_frame(p: &Pose2, t: Timestamp) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(t),
        frame_id: MAP_FRAME.into(),
        pose: Some(pose(p)),
    }
}

/// The poses of a snapshot's robots, in state order: the one pose of a single-robot session, or
/// each robot of a fleet, with its name (`None` for the single robot) and 3×3 covariance.
pub fn robots(s: &MapSnapshot) -> Vec<(Option<&str>, Pose2, Matrix3<f64>)> {
    if s.robots.is_empty() {
        vec![(None, s.pose, s.pose_covariance)]
    } else {
        let robots = s.robots.iter();
        robots
            .map(|r| (Some(r.name.as_str()), r.pose, r.covariance))
            .collect()
    }
}

/// The transform `map` → [`base_link`] of robot `robot` at `p`.
pub fn frame_transform(robot: usize, fleet: bool, p: &Pose2, t: Timestamp) -> FrameTransform {
    FrameTransform {
        timestamp: Some(t),
        parent_frame_id: MAP_FRAME.into(),
        child_frame_id: base_link(robot, fleet),
        translation: Some(Vector3 {
            x: p.x,
            y: p.y,
            z: 0.0,
        }),
        rotation: Some(yaw_quaternion(p.theta)),
    }
}

/// `/tf`: one transform `map` → [`base_link`] per robot of the snapshot.
pub fn frame_transforms(s: &MapSnapshot, t: Timestamp) -> FrameTransforms {
    let fleet = !s.robots.is_empty();
    let all = robots(s).into_iter().enumerate();
    FrameTransforms {
        transforms: all
            .map(|(k, (_, p, _))| frame_transform(k, fleet, &p, t))
            .collect(),
    }
}

/// The entity of one landmark, id `landmark/<name>`: a marker sphere and its 95 % ellipse,
/// blue for a confirmed landmark, orange and translucent for a provisional one; metadata
/// `status` and `observations`.
pub fn landmark_entity(l: &LandmarkView, t: Timestamp) -> SceneEntity {
    let (color, status) = match l.status {
        LandmarkStatus::Confirmed => (CONFIRMED, "confirmed"),
        LandmarkStatus::Provisional => (PROVISIONAL, "provisional"),
    };
    let (x, y) = (l.position.x, l.position.y);
    let marker = SpherePrimitive {
        pose: Some(planar_pose(x, y, 0.0)),
        size: Some(Vector3 {
            x: LANDMARK_DIAMETER,
            y: LANDMARK_DIAMETER,
            z: LANDMARK_DIAMETER,
        }),
        color: Some(color),
    };
    let ellipse = ellipse_sphere(x, y, &l.covariance, translucent(color, 0.35));
    SceneEntity {
        timestamp: Some(t),
        frame_id: MAP_FRAME.into(),
        id: format!("landmark/{}", l.id),
        spheres: vec![marker, ellipse],
        metadata: meta(&[
            ("status", status.into()),
            ("observations", l.observations.to_string()),
        ]),
        ..SceneEntity::default()
    }
}

/// The entity of robot `k`, id `robot/<k>`: an arrow along its heading and the 95 % ellipse
/// of its position (no well-known schema carries a pose covariance); metadata `name` in a fleet
/// and `theta_std` (√ of the heading variance) \[rad\].
pub fn robot_entity(
    k: usize,
    name: Option<&str>,
    p: &Pose2,
    covariance: &Matrix3<f64>,
    t: Timestamp,
) -> SceneEntity {
    let xy = covariance.fixed_view::<2, 2>(0, 0).into_owned();
    let arrow = ArrowPrimitive {
        pose: Some(pose(p)),
        shaft_length: 0.7 * HEADING_ARROW,
        shaft_diameter: 0.05,
        head_length: 0.3 * HEADING_ARROW,
        head_diameter: 0.12,
        color: Some(ROBOT),
    };
    let mut metadata = vec![("theta_std", covariance[(2, 2)].max(0.0).sqrt().to_string())];
    if let Some(n) = name {
        metadata.push(("name", n.to_string()));
    }
    SceneEntity {
        timestamp: Some(t),
        frame_id: MAP_FRAME.into(),
        id: format!("robot/{k}"),
        arrows: vec![arrow],
        spheres: vec![ellipse_sphere(p.x, p.y, &xy, translucent(ROBOT, 0.35))],
        metadata: meta(&metadata),
        ..SceneEntity::default()
    }
}

/// Deletes every entity the topic showed before `t` (the first item of a whole-scene update,
/// so that pruned landmarks disappear).
fn clear_all(t: Timestamp) -> SceneEntityDeletion {
    SceneEntityDeletion {
        timestamp: Some(t),
        r#type: scene_entity_deletion::Type::All as i32,
        id: String::new(),
    }
}

/// `/slamd/<id>/map`: the whole map as a scene: earlier entities deleted, then every landmark
/// ([`landmark_entity`], in the snapshot's order: confirmed, then provisional) and every robot
/// ([`robot_entity`]).
pub fn map_scene(s: &MapSnapshot, t: Timestamp) -> SceneUpdate {
    let mut entities: Vec<SceneEntity> = s
        .landmarks
        .all()
        .iter()
        .map(|l| landmark_entity(l, t))
        .collect();
    for (k, (name, p, c)) in robots(s).into_iter().enumerate() {
        entities.push(robot_entity(k, name, &p, &c, t));
    }
    SceneUpdate {
        deletions: vec![clear_all(t)],
        entities,
    }
}

/// `/slamd/<id>/sightings`: one step's sightings from a sensor at `sensor` (its world pose,
/// [`crate::slam::SensorModel::sensor_pose`] of the robot's pose), as one entity `sightings`
/// (earlier ones deleted) with a line list: for sighting i, points 2i (the sensor) and 2i + 1
/// (range along bearing, `m = s + r (cos(θ_s + φ), sin(θ_s + φ))`); metadata `landmarks`, the
/// sightings' names (empty for unnamed ones) joined by commas.
pub fn sightings_scene(sensor: &Pose2, sightings: &[Observation], t: Timestamp) -> SceneUpdate {
    let mut points = Vec::with_capacity(2 * sightings.len());
    for o in sightings {
        let (s, c) = (sensor.theta + o.bearing).sin_cos();
        points.push(point(sensor.x, sensor.y));
        points.push(point(sensor.x + o.range * c, sensor.y + o.range * s));
    }
    let names: Vec<&str> = sightings
        .iter()
        .map(|o| o.landmark.as_deref().unwrap_or(""))
        .collect();
    let lines = LinePrimitive {
        r#type: foxglove::messages::line_primitive::Type::LineList as i32,
        thickness: LINE_THICKNESS,
        points,
        color: Some(SIGHTING),
        ..LinePrimitive::default()
    };
    SceneUpdate {
        deletions: vec![clear_all(t)],
        entities: vec![SceneEntity {
            timestamp: Some(t),
            frame_id: MAP_FRAME.into(),
            id: "sightings".into(),
            lines: vec![lines],
            metadata: meta(&[("landmarks", names.join(","))]),
            ..SceneEntity::default()
        }],
    }
}

/// `/slamd/<id>/trajectory`: the points (oldest first) as one line strip per robot, entity
/// `trajectory/<k>` for each robot `k` that has points, in robot order.
pub fn trajectory_scene(points: &[TrajectoryPoint], t: Timestamp) -> SceneUpdate {
    let robots = points.iter().map(|p| p.robot + 1).max().unwrap_or(0);
    let entity = |k: usize| {
        let mine = points.iter().filter(|p| p.robot == k);
        let line = LinePrimitive {
            r#type: foxglove::messages::line_primitive::Type::LineStrip as i32,
            thickness: LINE_THICKNESS,
            points: mine.map(|p| point(p.pose.x, p.pose.y)).collect(),
            color: Some(ROBOT),
            ..LinePrimitive::default()
        };
        SceneEntity {
            timestamp: Some(t),
            frame_id: MAP_FRAME.into(),
            id: format!("trajectory/{k}"),
            lines: vec![line],
            ..SceneEntity::default()
        }
    };
    let entities = (0..robots)
        .filter(|&k| points.iter().any(|p| p.robot == k))
        .map(entity)
        .collect();
    SceneUpdate {
        deletions: Vec::new(),
        entities,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::Vector2;
    use std::f64::consts::{FRAC_1_SQRT_2, FRAC_PI_2, FRAC_PI_4};

    /// χ²₂(0.95) = −2 ln 0.05.
    const K95: f64 = 5.991_464_547_107_979;

    fn t() -> Timestamp {
        Timestamp::new(12, 500_000_000)
    }

    fn snapshot(landmarks: Vec<LandmarkView>) -> MapSnapshot {
        MapSnapshot {
            version: 3,
            seq: Some(2),
            stamp: Some(12.5),
            pose: Pose2::new(1.0, 2.0, FRAC_PI_2),
            pose_covariance: Matrix3::new(0.04, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0025),
            landmarks: landmarks.into(),
            stats: Default::default(),
            robots: Vec::new(),
            queued: 0,
            sightings: None,
        }
    }

    fn landmark(id: &str, status: LandmarkStatus, c: Matrix2<f64>) -> LandmarkView {
        LandmarkView {
            id: id.into(),
            position: Vector2::new(3.0, -4.0),
            covariance: c,
            status,
            observations: 7,
        }
    }

    #[test]
    fn yaw_is_a_rotation_about_z() {
        let q = yaw_quaternion(FRAC_PI_2);
        assert_relative_eq!(q.z, FRAC_1_SQRT_2, epsilon = 1e-15);
        assert_relative_eq!(q.w, FRAC_1_SQRT_2, epsilon = 1e-15);
        assert_eq!((q.x, q.y), (0.0, 0.0));
        let q = yaw_quaternion(-std::f64::consts::PI);
        assert_relative_eq!(q.z, -1.0, epsilon = 1e-15);
        assert_relative_eq!(q.w, 0.0, epsilon = 1e-15);
    }

    #[test]
    fn ellipse_of_a_rotated_covariance() {
        // [[2, 1], [1, 2]]: eigenvalues 3 (along (1, 1)/√2) and 1.
        let e = ellipse_sphere(3.0, -4.0, &Matrix2::new(2.0, 1.0, 1.0, 2.0), CONFIRMED);
        let size = e.size.unwrap();
        assert_relative_eq!(size.x, 2.0 * (K95 * 3.0).sqrt(), epsilon = 1e-12);
        assert_relative_eq!(size.y, 2.0 * K95.sqrt(), epsilon = 1e-12);
        assert_eq!(size.z, ELLIPSE_THICKNESS);
        let pose = e.pose.unwrap();
        let q = pose.orientation.unwrap();
        assert_relative_eq!(q.z, (FRAC_PI_4 / 2.0).sin(), epsilon = 1e-12);
        assert_relative_eq!(q.w, (FRAC_PI_4 / 2.0).cos(), epsilon = 1e-12);
        let at = pose.position.unwrap();
        assert_eq!((at.x, at.y, at.z), (3.0, -4.0, 0.0));
    }

    #[test]
    fn ellipse_of_an_axis_aligned_covariance_with_major_axis_along_y() {
        let e = ellipse_sphere(0.0, 0.0, &Matrix2::new(1.0, 0.0, 0.0, 4.0), ROBOT);
        let size = e.size.unwrap();
        assert_relative_eq!(size.x, 2.0 * (K95 * 4.0).sqrt(), epsilon = 1e-12);
        assert_relative_eq!(size.y, 2.0 * K95.sqrt(), epsilon = 1e-12);
        let q = e.pose.unwrap().orientation.unwrap();
        assert_relative_eq!(q.z, FRAC_1_SQRT_2, epsilon = 1e-12);
    }

    #[test]
    fn a_step_is_at_its_stamp_else_at_its_elapsed_time() {
        assert_eq!(step_time(Some(100.0), 0.75), 100.0);
        assert_eq!(step_time(None, 0.75), 0.75);
    }

    #[test]
    fn timestamps_split_seconds_and_saturate_below_zero() {
        let ts = timestamp(12.5);
        assert_eq!((ts.sec(), ts.nsec()), (12, 500_000_000));
        assert_eq!(timestamp(-3.0).total_nanos(), 0);
    }

    #[test]
    fn names_follow_ros_conventions() {
        let t = Topics::of("abc");
        assert_eq!(t.map, "/slamd/abc/map");
        assert_eq!(t.sightings, "/slamd/abc/sightings");
        assert_eq!(t.trajectory, "/slamd/abc/trajectory");
        assert_eq!(pose_topic("abc", 0, false), "/slamd/abc/pose");
        assert_eq!(pose_topic("abc", 2, true), "/slamd/abc/robot_2/pose");
        assert_eq!(base_link(0, false), "base_link");
        assert_eq!(base_link(1, true), "robot_1/base_link");
    }

    #[test]
    fn pose_and_transform_carry_the_planar_pose() {
        let s = snapshot(Vec::new());
        let m = pose_in_frame(&s.pose, t());
        assert_eq!(m.frame_id, "map");
        assert_eq!(m.timestamp, Some(t()));
        let p = m.pose.unwrap();
        let v = p.position.unwrap();
        assert_eq!((v.x, v.y, v.z), (1.0, 2.0, 0.0));
        assert_relative_eq!(p.orientation.unwrap().z, FRAC_1_SQRT_2, epsilon = 1e-15);
        let tf = frame_transforms(&s, t());
        assert_eq!(tf.transforms.len(), 1);
        let tr = &tf.transforms[0];
        assert_eq!(
            (tr.parent_frame_id.as_str(), tr.child_frame_id.as_str()),
            ("map", "base_link")
        );
        let v = tr.translation.unwrap();
        assert_eq!((v.x, v.y), (1.0, 2.0));
    }

    #[test]
    fn fleet_transforms_name_each_robot_frame() {
        let mut s = snapshot(Vec::new());
        let robot = |name: &str, x: f64| crate::sessions::RobotView {
            name: name.into(),
            pose: Pose2::new(x, 0.0, 0.0),
            covariance: Matrix3::identity(),
            progress: Default::default(),
        };
        s.robots = vec![robot("alpha", 1.0), robot("beta", 5.0)];
        let tf = frame_transforms(&s, t());
        let frames: Vec<&str> = tf
            .transforms
            .iter()
            .map(|t| t.child_frame_id.as_str())
            .collect();
        assert_eq!(frames, ["robot_0/base_link", "robot_1/base_link"]);
        assert_eq!(tf.transforms[1].translation.unwrap().x, 5.0);
        let scene = map_scene(&s, t());
        let ids: Vec<&str> = scene.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["robot/0", "robot/1"]);
        assert_eq!(scene.entities[1].metadata[1].value, "beta");
    }

    #[test]
    fn map_draws_confirmed_and_provisional_landmarks_differently_and_the_pose_ellipse() {
        let c = Matrix2::new(4.0, 0.0, 0.0, 1.0);
        let s = snapshot(vec![
            landmark("L1", LandmarkStatus::Confirmed, c),
            landmark("P1", LandmarkStatus::Provisional, c),
        ]);
        let scene = map_scene(&s, t());
        assert_eq!(scene.deletions.len(), 1);
        assert_eq!(
            scene.deletions[0].r#type,
            scene_entity_deletion::Type::All as i32
        );
        let ids: Vec<&str> = scene.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["landmark/L1", "landmark/P1", "robot/0"]);
        let (l1, p1, robot) = (&scene.entities[0], &scene.entities[1], &scene.entities[2]);
        assert_ne!(l1.spheres[0].color, p1.spheres[0].color);
        assert_eq!(l1.metadata[0].value, "confirmed");
        assert_eq!(p1.metadata[0].value, "provisional");
        assert_eq!(l1.metadata[1].value, "7");
        let at = l1.spheres[0].pose.unwrap().position.unwrap();
        assert_eq!((at.x, at.y), (3.0, -4.0));
        let size = l1.spheres[1].size.unwrap();
        assert_relative_eq!(size.x, 2.0 * (K95 * 4.0).sqrt(), epsilon = 1e-12);
        assert_relative_eq!(size.y, 2.0 * K95.sqrt(), epsilon = 1e-12);
        // Pose covariance: σx² = 0.04, σy² = 0.01, σθ² = 0.0025.
        let e = robot.spheres[0].size.unwrap();
        assert_relative_eq!(e.x, 2.0 * (K95 * 0.04).sqrt(), epsilon = 1e-12);
        assert_relative_eq!(e.y, 2.0 * (K95 * 0.01).sqrt(), epsilon = 1e-12);
        assert_eq!(robot.metadata[0].value, "0.05");
        let heading = robot.arrows[0].pose.unwrap().orientation.unwrap();
        assert_relative_eq!(heading.z, FRAC_1_SQRT_2, epsilon = 1e-15);
    }

    #[test]
    fn sightings_are_lines_from_the_sensor_to_range_along_bearing() {
        let sensor = Pose2::new(1.0, 1.0, FRAC_PI_2);
        let obs = [
            Observation::known(2.0, 0.0, "L1"),
            Observation::unknown(1.0, -FRAC_PI_2),
        ];
        let scene = sightings_scene(&sensor, &obs, t());
        let e = &scene.entities[0];
        let pts: Vec<(f64, f64)> = e.lines[0].points.iter().map(|p| (p.x, p.y)).collect();
        let want = [(1.0, 1.0), (1.0, 3.0), (1.0, 1.0), (2.0, 1.0)];
        for (got, want) in pts.iter().zip(want) {
            assert_relative_eq!(got.0, want.0, epsilon = 1e-12);
            assert_relative_eq!(got.1, want.1, epsilon = 1e-12);
        }
        assert_eq!(pts.len(), 4);
        assert_eq!(e.metadata[0].value, "L1,");
        let list = foxglove::messages::line_primitive::Type::LineList as i32;
        assert_eq!(e.lines[0].r#type, list);
    }

    #[test]
    fn trajectory_is_one_line_strip_per_robot() {
        let pt = |index: u64, robot: usize, x: f64| TrajectoryPoint {
            index,
            robot,
            seq: None,
            stamp: None,
            elapsed: 0.0,
            pose: Pose2::new(x, -x, 0.0),
        };
        let pts = [pt(0, 0, 0.0), pt(1, 1, 10.0), pt(2, 0, 1.0), pt(3, 1, 11.0)];
        let scene = trajectory_scene(&pts, t());
        let ids: Vec<&str> = scene.entities.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(ids, ["trajectory/0", "trajectory/1"]);
        let xs: Vec<(f64, f64)> = scene.entities[1].lines[0]
            .points
            .iter()
            .map(|p| (p.x, p.y))
            .collect();
        assert_eq!(xs, [(10.0, -10.0), (11.0, -11.0)]);
        assert!(trajectory_scene(&[], t()).entities.is_empty());
    }
}
