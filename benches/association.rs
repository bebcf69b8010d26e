//! Association of one step of 2000 unnamed sightings at N = 1000 landmarks in view, within the
//! per-step work budget (`src/slam/association.rs`), against a baseline measured in the same
//! run: `pass`, one streaming read+write pass over a buffer the size of P (`n²` doubles), what
//! any single update of that map costs at least.
//!
//! - `sparse`: 1000 landmarks 1.4 m apart all around the robot, one sighting of each and 1000
//!   clutter sightings between them — a big scan as it should look;
//! - `crowded`: 1000 landmarks on a 2 mm grid and two sightings of each, every sighting inside
//!   every landmark's gate — the worst case, where the budget ends the work.
//!
//! Each in `nearest` and `jcbb` mode; the decisions are printed once per case.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::Matrix3;
use slamd::slam::association::{decide, Decision};
use slamd::slam::*;

fn filter(mode: AssociationMode, positions: &[(f64, f64)]) -> EkfSlam {
    let robot = RobotModel {
        sensor: SensorModel {
            range_std: 0.05,
            bearing_std: 0.003,
            ..Default::default()
        },
        ..Default::default()
    };
    let cfg = FilterConfig {
        association: AssociationConfig {
            mode,
            ..Default::default()
        },
        landmarks: LandmarkPolicy {
            max_landmarks: usize::MAX,
            ..Default::default()
        },
        ..Default::default()
    };
    let mut f = EkfSlam::new(
        cfg,
        &[(robot, Pose2::default(), Matrix3::identity() * 1e-4)],
    );
    for (k, &(x, y)) in positions.iter().enumerate() {
        let o = Observation::unknown(x.hypot(y), y.atan2(x));
        f.add_landmark(0, Some(format!("L{k}").into()), &o).unwrap();
    }
    f
}

fn sighting(x: f64, y: f64) -> Observation {
    Observation::unknown(x.hypot(y), y.atan2(x))
}

/// Landmarks and sightings of each world.
fn world(name: &str) -> (Vec<(f64, f64)>, Vec<Observation>) {
    match name {
        "sparse" => {
            let lms: Vec<(f64, f64)> = (0..32 * 32)
                .map(|k| {
                    (
                        1.4 * ((k / 32) as f64 - 15.5),
                        1.4 * ((k % 32) as f64 - 15.5),
                    )
                })
                .filter(|&(x, y)| x.hypot(y) > 2.0)
                .take(1000)
                .collect();
            let mut obs: Vec<Observation> = lms.iter().map(|&(x, y)| sighting(x, y)).collect();
            obs.extend(lms.iter().map(|&(x, y)| sighting(x + 0.7, y + 0.7)));
            (lms, obs)
        }
        _ => {
            let lms: Vec<(f64, f64)> = (0..1000)
                .map(|k| {
                    (
                        5.0 + 0.002 * (k / 32) as f64,
                        0.002 * ((k % 32) as f64 - 16.0),
                    )
                })
                .collect();
            let mut obs: Vec<Observation> = lms.iter().map(|&(x, y)| sighting(x, y)).collect();
            obs.extend(lms.iter().map(|&(x, y)| sighting(x, y)));
            (lms, obs)
        }
    }
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("association");
    g.sample_size(20);
    let n = 3 + 2 * 1000;
    let mut buf = vec![1.0f64; n * n];
    g.bench_function("pass/1000", |b| {
        b.iter(|| {
            for v in buf.iter_mut() {
                *v = *v * 0.999_999 + 1e-9;
            }
            black_box(&buf);
        })
    });
    drop(buf);
    for name in ["sparse", "crowded"] {
        let (lms, obs) = world(name);
        let unnamed: Vec<usize> = (0..obs.len()).collect();
        for (mode, label) in [
            (AssociationMode::Nearest, "nearest"),
            (AssociationMode::Jcbb, "jcbb"),
        ] {
            let f = filter(mode, &lms);
            let d = decide(&f, 0, &obs, &unnamed);
            let count = |p: fn(&Decision) -> bool| d.iter().filter(|x| p(x)).count();
            eprintln!(
                "{name} {label}: {} sightings at {} landmarks: {} matched, {} new, {} ambiguous, {} over budget",
                obs.len(),
                lms.len(),
                count(|x| matches!(x, Decision::Match(_))),
                count(|x| matches!(x, Decision::New)),
                count(|x| matches!(x, Decision::Ambiguous { .. })),
                count(|x| matches!(x, Decision::OverBudget)),
            );
            g.bench_with_input(
                BenchmarkId::new(format!("{name}_{label}"), obs.len()),
                &obs,
                |b, obs| b.iter(|| black_box(decide(&f, 0, obs, &unnamed))),
            );
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
