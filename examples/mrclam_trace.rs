//! A per-sighting trace of one MRCLAM robot, filtered in-process (no server) with the replay's
//! session settings: the evidence behind docs/mrclam.md's diagnosis of a run.
//!
//! `cargo run --release --example mrclam_trace -- DIR ROBOT [CONFIG.json] > trace.csv`
//!
//! One row per sighting sent to the filter, and one row per second of data without sightings
//! (`landmark` empty): time since the start, the pose error against the Vicon pose, the filter's
//! σ, the sighting's residual against the truth (true pose and landmark), the filter's NIS and
//! outcome, and the landmark estimate's error at that moment.

use std::path::PathBuf;

use slamd::http::dto::SessionSpecDto;
use slamd::replay::mrclam::{default_config, Dataset};
use slamd::slam::{wrap_angle, EkfSlam, SensorModel, SightingStatus};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: mrclam_trace DIR ROBOT [CONFIG.json]");
        std::process::exit(2);
    }
    let dir = PathBuf::from(&args[1]);
    let robot: u32 = args[2].parse().expect("robot 1-5");
    let d = Dataset::load(&dir, robot).expect("dataset loads");
    let truth = d.truth.as_ref().expect("ground truth");
    let initial = d.initial_pose().expect("truth at the start");
    let mut cfg = match args.get(3) {
        Some(p) => serde_json::from_str::<SessionSpecDto>(&std::fs::read_to_string(p).unwrap())
            .expect("a session config"),
        None => default_config(initial),
    };
    if cfg.initial_pose.is_none() {
        cfg.initial_pose = Some(initial.into());
    }
    let spec = cfg.to_spec().expect("valid settings");
    spec.validate(usize::MAX).expect("valid settings");
    let mut f = EkfSlam::new(
        spec.filter.clone(),
        &[(spec.robot, spec.initial_pose, spec.initial_covariance)],
    );
    let steps = d.steps(None, None);
    let sensor = SensorModel::default();
    println!(
        "t,ex,ey,eth,sx,sy,sth,landmark,range,bearing,res_r,res_b,true_r,nis,status,lm_err,lm_std"
    );
    let mut last_quiet = f64::NEG_INFINITY;
    for (k, s) in steps.steps.iter().enumerate() {
        let input = s
            .to_domain(&slamd::sessions::Fleet::default(), 0, &spec.robot.motion, k)
            .expect("valid step");
        let rep = f.step_unchecked(0, input.control.as_ref(), &input.observations, &[]);
        let t = s.stamp.unwrap();
        let Some(tp) = truth.at(t) else { continue };
        let p = f.robot_pose(0);
        let c = f.robot_covariance(0);
        let head = format!(
            "{:.3},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}",
            t - steps.start,
            p.x - tp.x,
            p.y - tp.y,
            wrap_angle(p.theta - tp.theta),
            c[(0, 0)].sqrt(),
            c[(1, 1)].sqrt(),
            c[(2, 2)].sqrt()
        );
        if input.observations.is_empty() {
            if t - last_quiet >= 1.0 {
                println!("{head},,,,,,,,,,");
                last_quiet = t;
            }
            continue;
        }
        for (o, out) in input.observations.iter().zip(&rep.outcomes) {
            let name = o.landmark.clone().unwrap_or_default();
            let (res_r, res_b, true_r) =
                match d.landmarks.get(&name).and_then(|m| sensor.predict(&tp, m)) {
                    Some(z) => (o.range - z.z[0], wrap_angle(o.bearing - z.z[1]), z.z[0]),
                    None => (f64::NAN, f64::NAN, f64::NAN),
                };
            let (lm_err, lm_std) = match (f.slot(&name), d.landmarks.get(&name)) {
                (Some(slot), Some(m)) => (
                    (f.landmark_position(slot) - m).norm(),
                    f.landmark_covariance(slot).trace().sqrt(),
                ),
                _ => (f64::NAN, f64::NAN),
            };
            let status = match out.status {
                SightingStatus::Updated => "updated",
                SightingStatus::Created => "created",
                SightingStatus::Rejected => "rejected",
                SightingStatus::Provisional => "provisional",
                SightingStatus::Ambiguous => "ambiguous",
            };
            println!(
                "{head},{name},{:.3},{:.4},{:.4},{:.4},{:.3},{:.3},{status},{:.4},{:.4}",
                o.range,
                o.bearing,
                res_r,
                res_b,
                true_r,
                out.nis.unwrap_or(f64::NAN),
                lm_err,
                lm_std
            );
        }
    }
}
