//! EKF-SLAM costs against two baselines measured in the same run:
//!
//! - `pass`: one streaming read+write pass over a buffer the size of P (`n²` doubles) — the
//!   memory-bandwidth floor of any update that must touch every covariance entry;
//! - `dense`: the naive update with a full-width `H` and `P ← (I − K H) P` as an `n × n` product,
//!   O(n³) — what the sparse algebra avoids.
//!
//! Then, for N landmarks (n = 3 + 2N): one single-sighting update (also with the
//! observability-constrained linearisation, whose projection is O(1)), one 10-sighting step in
//! sequential and in joint mode, and one prediction. Ratios are read off the report:
//! `update / pass`, `update_oc / update`, `joint / pass`, `predict / pass`, `dense / update`.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::{DMatrix, Matrix3};
use slamd::slam::*;

fn filter_with(n_landmarks: usize, update: UpdateOrder) -> EkfSlam {
    filter_linearised(n_landmarks, update, Linearization::Current)
}

fn filter_linearised(
    n_landmarks: usize,
    update: UpdateOrder,
    linearization: Linearization,
) -> EkfSlam {
    let cfg = FilterConfig {
        update,
        linearization,
        association: AssociationConfig {
            outlier_gate: 1.0,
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
        &[(
            RobotModel::default(),
            Pose2::default(),
            Matrix3::identity() * 0.01,
        )],
    );
    for k in 0..n_landmarks {
        let bearing = (k as f64 * 2.399_963) % std::f64::consts::TAU - std::f64::consts::PI;
        let o = Observation::known(2.0 + (k % 17) as f64 * 0.5, bearing, format!("L{k}"));
        f.add_landmark(0, o.landmark.clone().map(Into::into), &o)
            .unwrap();
    }
    // A few updates make P dense in the landmark-landmark blocks too.
    for k in 0..5 {
        let o = sighting(&f, k * 7 % n_landmarks);
        f.step(0, None, &[o], &[]).unwrap();
    }
    f
}

/// A sighting that agrees with landmark `slot`'s current estimate.
fn sighting(f: &EkfSlam, slot: usize) -> Observation {
    let pred = f
        .robot_model(0)
        .sensor
        .predict(&f.robot_pose(0), &f.landmark_position(slot))
        .unwrap();
    Observation::known(
        pred.z[0] + 0.01,
        pred.z[1] - 0.002,
        f.landmarks()[slot].id.clone(),
    )
}

fn sizes() -> Vec<usize> {
    match std::env::var("SLAMD_BENCH_SIZES") {
        Ok(s) => s.split(',').filter_map(|v| v.trim().parse().ok()).collect(),
        Err(_) => vec![100, 500, 1000, 2000],
    }
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("ekf");
    g.sample_size(20);
    for n_lm in sizes() {
        let n = 3 + 2 * n_lm;
        let mut buf = vec![1.0f64; n * n];
        g.bench_with_input(BenchmarkId::new("pass", n_lm), &n_lm, |b, _| {
            b.iter(|| {
                for v in buf.iter_mut() {
                    *v = *v * 0.999_999 + 1e-9;
                }
                black_box(&buf);
            })
        });
        drop(buf);

        let mut f = filter_with(n_lm, UpdateOrder::Sequential);
        let mut k = 0usize;
        g.bench_with_input(BenchmarkId::new("update1", n_lm), &n_lm, |b, _| {
            b.iter(|| {
                k = (k + 13) % n_lm;
                let o = sighting(&f, k);
                black_box(f.step(0, None, &[o], &[]).unwrap());
            })
        });
        let mut oc = filter_linearised(
            n_lm,
            UpdateOrder::Sequential,
            Linearization::ObservabilityConstrained,
        );
        g.bench_with_input(
            BenchmarkId::new("update1_observability_constrained", n_lm),
            &n_lm,
            |b, _| {
                b.iter(|| {
                    k = (k + 13) % n_lm;
                    let o = sighting(&oc, k);
                    black_box(oc.step(0, None, &[o], &[]).unwrap());
                })
            },
        );
        drop(oc);
        let ten = |f: &EkfSlam, k: usize| -> Vec<Observation> {
            (0..10).map(|i| sighting(f, (k + i * 31) % n_lm)).collect()
        };
        g.bench_with_input(
            BenchmarkId::new("step10_sequential", n_lm),
            &n_lm,
            |b, _| {
                b.iter(|| {
                    k = (k + 13) % n_lm;
                    let obs = ten(&f, k);
                    black_box(f.step(0, None, &obs, &[]).unwrap());
                })
            },
        );
        let mut fj = filter_with(n_lm, UpdateOrder::Joint);
        g.bench_with_input(BenchmarkId::new("step10_joint", n_lm), &n_lm, |b, _| {
            b.iter(|| {
                k = (k + 13) % n_lm;
                let obs = ten(&fj, k);
                black_box(fj.step(0, None, &obs, &[]).unwrap());
            })
        });
        let u = Control::Velocity {
            v: 1.0,
            w: 0.1,
            dt: 0.01,
        };
        g.bench_with_input(BenchmarkId::new("predict", n_lm), &n_lm, |b, _| {
            b.iter(|| {
                f.predict(0, black_box(&u)).unwrap();
                black_box(f.robot_pose(0))
            })
        });

        if n_lm <= 1000 {
            let p = f.state().to_matrix();
            let o = sighting(&f, 3);
            let slot = f.slot(o.landmark.as_deref().unwrap()).unwrap();
            let off = f.layout().landmark(slot);
            let pred = f
                .robot_model(0)
                .sensor
                .predict(&f.robot_pose(0), &f.landmark_position(slot))
                .unwrap();
            let q = f.robot_model(0).sensor.noise(pred.z[0]);
            g.sample_size(10);
            g.bench_with_input(BenchmarkId::new("dense", n_lm), &n_lm, |b, _| {
                b.iter(|| {
                    let mut h = DMatrix::<f64>::zeros(2, n);
                    for r in 0..2 {
                        for c in 0..3 {
                            h[(r, c)] = pred.h_robot[(r, c)];
                        }
                        for c in 0..2 {
                            h[(r, off + c)] = pred.h_landmark[(r, c)];
                        }
                    }
                    let s = &h * &p * h.transpose() + DMatrix::from_fn(2, 2, |r, c| q[(r, c)]);
                    let k = &p * h.transpose() * s.try_inverse().unwrap();
                    let ikh = DMatrix::<f64>::identity(n, n) - &k * &h;
                    black_box(&ikh * &p)
                })
            });
            g.sample_size(20);
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
