//! Robots 1 and 3 of the committed MRCLAM Dataset 6 slice (first 120 s; see its README) in one
//! multi-robot session, their barcodes used as robot-to-robot sightings, against each alone.
//!
//! Measured on the slice (see docs/multi-robot.md): alone, ATE 0.138 m (robot 1) and 0.117 m
//! (robot 3), landmark RMSE 0.192 and 0.377 m; together ATE 0.095 and 0.088 m, landmark RMSE
//! 0.090 m for the shared map. The test asserts the fleet beats each robot alone and the shared map
//! beats both single maps.

use std::path::PathBuf;

use slamd::http::robots::RobotSpecDto;
use slamd::replay::cli::replay_robot;
use slamd::replay::mrclam::{default_config, Dataset};
use slamd::replay::mrclam_multi::{replay_fleet, robot_name, robot_steps};
use slamd::replay::{score, LocalServer};
use slamd::server::ServerConfig;

fn slice(robot: u32) -> Dataset {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/mrclam6-slice");
    Dataset::load(&dir, robot).expect("the committed slice loads")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_robots_together_beat_each_alone() {
    let robots = [1, 3];
    let ds: Vec<Dataset> = robots.iter().map(|&k| slice(k)).collect();
    let server = LocalServer::start(ServerConfig::default()).await.unwrap();
    let c = server.client();

    let mut alone = Vec::new();
    for d in &ds {
        let cfg = default_config(d.initial_pose().expect("truth at the start"));
        let (r, _) = replay_robot(c, d, &cfg, 500, None, None).await.unwrap();
        alone.push(r.score);
    }

    let steps: Vec<_> = ds
        .iter()
        .map(|d| robot_steps(d, &robots, None, None))
        .collect();
    // Robot 1 sees robot 3 and robot 3 sees robot 1 in the slice (robot 1 also sees robot 2,
    // which is not in this session: those sightings are left out).
    assert!(steps.iter().all(|s| s.robot_sightings > 10));
    let mut cfg = default_config(ds[0].initial_pose().unwrap());
    cfg.robots = Some(
        ds.iter()
            .map(|d| RobotSpecDto {
                name: robot_name(d.robot),
                initial_pose: Some(d.initial_pose().unwrap().into()),
                initial_covariance: cfg.initial_covariance.clone(),
                ..RobotSpecDto::default()
            })
            .collect(),
    );
    cfg.reorder_window = Some(1.0);
    let run = replay_fleet(c, &cfg, &steps, 1.0).await.unwrap();
    // Every posted step was applied, in stamp order, and is in the trajectories.
    for (s, p) in steps.iter().zip(&run.paths) {
        assert_eq!(p.len(), s.steps.len());
        assert!(p.windows(2).all(|w| w[0].0 <= w[1].0));
    }
    let together: Vec<_> = ds
        .iter()
        .enumerate()
        .map(|(r, d)| {
            score::score(
                &run.paths[r],
                &run.samples[r],
                &run.map,
                d.truth.as_ref(),
                &d.landmarks,
            )
        })
        .collect();
    for ((d, a), t) in ds.iter().zip(&alone).zip(&together) {
        let (a_ate, t_ate) = (a.ate.unwrap(), t.ate.unwrap());
        assert!(
            t_ate < 0.9 * a_ate,
            "robot {}: ATE together {t_ate:.3} m, alone {a_ate:.3} m",
            d.robot
        );
        assert!(t.nees_mean.unwrap() < 8.0, "robot {} NEES", d.robot);
    }
    let shared = together[0].landmark_rmse.unwrap();
    for (d, a) in ds.iter().zip(&alone) {
        let single = a.landmark_rmse.unwrap();
        assert!(
            shared < single,
            "shared map {shared:.3} m vs robot {} alone {single:.3} m",
            d.robot
        );
    }
    eprintln!(
        "alone: ATE {:.3} / {:.3} m, landmarks {:.3} / {:.3} m; together: ATE {:.3} / {:.3} m, landmarks {shared:.3} m",
        alone[0].ate.unwrap(),
        alone[1].ate.unwrap(),
        alone[0].landmark_rmse.unwrap(),
        alone[1].landmark_rmse.unwrap(),
        together[0].ate.unwrap(),
        together[1].ate.unwrap(),
    );
    server.stop().await.unwrap();
}
