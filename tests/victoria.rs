//! The first 140 s of Victoria Park (committed under tests/data/victoria-park-slice), replayed
//! without landmark ids through a real server on 127.0.0.1:0 with the documented default
//! settings, the laser's path scored against GPS (docs/victoria-park.md).
//!
//! Measured on the slice: laser-vs-GPS RMSE 1.57 m over 406 fixes (no faults in this span),
//! 2.07 m at the last fix, 77 confirmed trunks and no singletons, with `nearest` and `jcbb`
//! alike; odometry alone reaches 19.7 m. The GPS itself moves by a metre while the car stands
//! still (t = 15-23 s), so no filter scores far below ~1 m here. The RMSE bound, 2.0 m, is
//! 1.3× the measured value: room for floating-point differences between machines, none for a
//! real regression. Measured on the same slice: without the laser offset the RMSE is 5.6 m;
//! with the rear axle (not the laser) put on the first fix it is 2.9 m; confirming trunks at
//! their first sighting leaves 109 of them, 16 singletons.

use std::path::PathBuf;

use slamd::http::dto::AssociationModeDto;
use slamd::replay::victoria::{
    default_config, laser_in_world, replay_dataset, Dataset, Report, StepOptions,
};
use slamd::replay::LocalServer;
use slamd::server::ServerConfig;

fn slice() -> Dataset {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/victoria-park-slice");
    Dataset::load(&dir).expect("the committed slice loads")
}

async fn run(d: &Dataset, mode: AssociationModeDto, dead_reckoning: bool) -> Report {
    let server = LocalServer::start(ServerConfig::default()).await.unwrap();
    let config = default_config(mode, d.initial_pose());
    let (report, run) = replay_dataset(
        server.client(),
        d,
        &config,
        &StepOptions::default(),
        1000,
        dead_reckoning,
    )
    .await
    .unwrap();
    // The pose history read back covers every step, and starts with the laser on the first fix.
    let (t0, t1) = run.path.span().unwrap();
    assert_eq!(t0, d.start());
    assert!((t1 - d.start() - report.data_seconds).abs() < 1e-9);
    let p0 = run.path.at(t0).unwrap();
    assert!((laser_in_world(&p0) - d.gps[0].position()).norm() < 1e-9);
    server.stop().await.unwrap();
    report
}

fn check(r: &Report, mode: &str) {
    assert_eq!(r.steps, 6191, "one step per distinct input or scan time");
    assert_eq!(r.scans, 652);
    assert_eq!(r.detections.used + r.detections.beyond_range, 5766);
    let g = &r.gps;
    assert_eq!(g.fixes, 406, "every fix of the slice is scored");
    assert_eq!(g.faults, 0, "the slice has no gross GPS fault");
    let rmse = g.rmse.unwrap();
    assert!(
        rmse < 2.0,
        "{mode}: laser vs GPS RMSE {rmse} m (measured 1.57)"
    );
    assert_eq!(g.rmse_all, g.rmse);
    let last = g.final_error.unwrap();
    assert!(
        last < 3.0,
        "{mode}: {last} m at the last fix (measured 2.07)"
    );
    // The GPS antenna sits above the laser, not the rear axle: scoring the axle is far worse.
    assert!(g.rear_axle_rmse.unwrap() > rmse + 1.0);
    let m = &r.map;
    assert_eq!(
        m.singletons, 0,
        "{mode}: provisional landmarks keep one-off sightings out"
    );
    assert!(
        (60..=95).contains(&m.confirmed),
        "{mode}: {} trunks (measured 77): duplicates or lost trees",
        m.confirmed
    );
    assert!(m.median_sightings >= 10, "trunks are seen scan after scan");
}

#[tokio::test]
async fn nearest_tracks_gps_on_the_slice_and_beats_odometry() {
    let d = slice();
    let r = run(&d, AssociationModeDto::Nearest, true).await;
    check(&r, "nearest");
    // The map earns its keep: the same steps without scans drift an order of magnitude more.
    let dr = r.dead_reckoning.as_ref().unwrap().rmse.unwrap();
    assert!(dr > 10.0, "dead reckoning {dr} m (measured 19.7)");
    assert!(r.gps.rmse.unwrap() < 0.2 * dr);
}

#[tokio::test]
async fn jcbb_tracks_gps_on_the_slice() {
    let d = slice();
    let r = run(&d, AssociationModeDto::Jcbb, false).await;
    check(&r, "jcbb");
}
