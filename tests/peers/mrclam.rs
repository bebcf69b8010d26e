//! The first 120 s of robot 1 of MRCLAM Dataset 6 (committed under tests/data/mrclam6-slice),
//! replayed through a real server on 127.0.0.1:0 with the documented default settings.
//!
//! Bounds, from the measured run (docs/mrclam.md): ATE 0.152 m, landmark RMSE 0.204 m, mean
//! pose NEES 2.3 over 16 samples, and 0.373 m for dead reckoning from the same start (without
//! the default's odometry calibration 0.138 m, 0.192 m and 3.2: two minutes are too short for
//! the scale to settle, which it does over the whole run; the previous default, without
//! first-estimates Jacobians and with sequential updates, measured 0.137 m, 0.190 m and 3.2:
//! the slice's short loop gives FEJ nothing to fix, so the bounds stay). The bounds sit 1.5-2× above what was measured: room for floating-point differences
//! between machines, little for a regression (a few misread sightings let through take ATE to
//! 2 m, see below).

use std::f64::consts::PI;
use std::path::PathBuf;

use slamd::http::dto::{ObservationDto, SessionSpecDto, StepDto};
use slamd::replay::cli::{replay_robot, Report};
use slamd::replay::mrclam::{default_config, Dataset};
use slamd::replay::{replay, score, LocalServer};
use slamd::server::ServerConfig;
use slamd::slam::wrap_angle;

fn slice() -> Dataset {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/mrclam6-slice");
    Dataset::load(&dir, 1).expect("the committed slice loads")
}

fn config(d: &Dataset) -> SessionSpecDto {
    default_config(
        d.initial_pose()
            .expect("the slice's truth covers its start"),
    )
}

async fn run(d: &Dataset, max_range: Option<f64>) -> Report {
    let server = LocalServer::start(ServerConfig::default()).await.unwrap();
    let (report, _) = replay_robot(server.client(), d, &config(d), 500, None, max_range)
        .await
        .unwrap();
    server.stop().await.unwrap();
    report
}

#[tokio::test]
async fn slice_replays_within_measured_bounds() {
    let d = slice();
    let r = run(&d, None).await;
    let s = &r.score;
    assert_eq!(r.sightings.landmark, 183, "barcodes map to landmarks");
    assert_eq!(r.sightings.robot, 31, "sightings of robots are dropped");
    assert!(s.ate_seconds > 119.0, "truth covers the whole slice");
    let ate = s.ate.unwrap();
    assert!(ate < 0.20, "ATE {ate} m (measured 0.152)");
    let lm = s.landmark_rmse.unwrap();
    assert!(lm < 0.30, "landmark RMSE {lm} m (measured 0.204)");
    assert_eq!(s.landmarks.len(), 6, "the six landmarks seen are mapped");
    let nees = s.nees_mean.unwrap();
    assert!(
        nees < 6.0,
        "mean NEES {nees} (measured 2.3; 3 is consistent)"
    );
    // The default's fixed-lag smoother (30 s) is read back and scored. On these first two
    // minutes it does not help (measured 0.190 m against the filtered 0.152 m; over the whole
    // run of robot 1 it does, 0.263 against 0.289 m): the bound is on the measured figure.
    let smoothed = s.smoothed_ate.expect("the default smooths");
    assert!(
        smoothed < 0.25,
        "smoothed ATE {smoothed} m (measured 0.190)"
    );

    // The map must earn its keep: dead reckoning from the same start drifts much further.
    let dr = run(&d, Some(0.0)).await;
    assert_eq!(dr.filter.updated, 0);
    let dr_ate = dr.score.ate.unwrap();
    assert!(
        ate < 0.5 * dr_ate,
        "SLAM {ate} m vs dead reckoning {dr_ate} m"
    );
}

/// Misread barcodes: the same sighting named right but seen half a turn away (as robots 3
/// and 5 of Dataset 6 record a few times). The gate must refuse them and keep the estimate.
#[tokio::test]
async fn outlier_gate_refuses_misread_barcodes() {
    let d = slice();
    let mut steps = d.steps(None, None).steps;
    // Corrupt the first sighting of each step with sightings between 40 s and 50 s.
    let t_from = d.start() + 40.0;
    let mut corrupted = Vec::new();
    for st in steps.iter_mut() {
        let t = st.stamp.unwrap();
        if t < t_from || t > t_from + 10.0 || st.observations.is_empty() {
            continue;
        }
        let o = &st.observations[0];
        st.observations.push(ObservationDto {
            bearing: wrap_angle(o.bearing + PI),
            ..o.clone()
        });
        corrupted.push(t);
    }
    assert!(corrupted.len() >= 3, "{} misreads planted", corrupted.len());
    let server = LocalServer::start(ServerConfig::default()).await.unwrap();
    let c = server.client();
    let score_of = |run: &slamd::replay::Replayed| {
        score::score(
            &run.path,
            &run.samples,
            &run.map,
            d.truth.as_ref(),
            &d.landmarks,
        )
    };
    let gated = replay(c, &config(&d), &steps, 500).await.unwrap();
    let refused: Vec<f64> = gated.refused.iter().map(|r| r.stamp).collect();
    for t in &corrupted {
        assert!(refused.contains(t), "misread at {t} was applied");
    }
    assert!(gated
        .refused
        .iter()
        .all(|r| r.reason.as_deref() == Some("outlier_gate")));
    let ate_gated = score_of(&gated).ate.unwrap();
    assert!(ate_gated < 0.20, "gated ATE {ate_gated} m");

    let mut open = config(&d);
    open.association.as_mut().unwrap().outlier_gate = Some(1.0);
    let ungated = replay(c, &open, &steps, 500).await.unwrap();
    assert!(ungated.refused.is_empty());
    let ate_ungated = score_of(&ungated).ate.unwrap();
    eprintln!(
        "{} misreads: ATE {ate_gated:.3} m gated, {ate_ungated:.3} m without the gate",
        corrupted.len()
    );
    assert!(
        ate_ungated > 1.5 * ate_gated,
        "without the gate {ate_ungated} m, with it {ate_gated} m"
    );
    server.stop().await.unwrap();
}

/// Batching is transport only: the same steps in batches of 137 and 500 give the same path.
#[tokio::test]
async fn batch_size_does_not_change_the_estimate() {
    let d = slice();
    let steps: Vec<StepDto> = d.steps(Some(40.0), None).steps;
    let server = LocalServer::start(ServerConfig::default()).await.unwrap();
    let a = replay(server.client(), &config(&d), &steps, 137)
        .await
        .unwrap();
    let b = replay(server.client(), &config(&d), &steps, 500)
        .await
        .unwrap();
    assert_eq!(a.path.len(), steps.len());
    assert_eq!(a.batches, steps.len().div_ceil(137));
    for (p, q) in a.path.iter().zip(&b.path) {
        assert_eq!(p.0, q.0);
        assert!((p.1.x - q.1.x).abs() < 1e-12 && (p.1.y - q.1.y).abs() < 1e-12);
    }
    server.stop().await.unwrap();
}
