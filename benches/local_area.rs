//! The local-area mode (compressed EKF) on the simulated city (`sim::city`, 9,984 landmarks by
//! default; `SLAMD_CITY_INTERSECTIONS` makes it smaller), against baselines measured in the
//! same run:
//!
//! - `pass`: one streaming read+write pass over a buffer the size of P (`n²` doubles);
//! - `la_step`: one scan (10–20 named sightings) inside an area — target ≤ 1 % of `pass`;
//! - `area_change`: the global update and the next area's set-up — target ≤ 1.2 × `dense_joint`,
//!   a dense joint update (`P ← P − W Wᵀ`) of the same rank as the area;
//! - `la_run` (timed once, printed): the amortized cost per step over 200 steps of the drive,
//!   area changes included — target ≤ 5 % of `dense_step`, one dense step of the same drive
//!   at the same N.
//!
//! - `map_read`: every landmark's position and 2×2 covariance computed on the side (what a
//!   session publishes after each batch in the mode).
//!
//! Memory (P, the mode's extra) is printed to stderr. Run in release:
//! `cargo bench --bench local_area -- --noplot`.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::Matrix3;
use slamd::sim::city::{City, CitySpec};
use slamd::slam::*;

const RUN: usize = 200;

fn spec() -> CitySpec {
    let mut spec = CitySpec {
        steps: 2_000,
        ..CitySpec::default()
    };
    if let Some(g) = std::env::var("SLAMD_CITY_INTERSECTIONS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        spec.intersections = g;
    }
    spec
}

/// A filter holding the whole city, every landmark placed from the start pose (one O(n)
/// augmentation each): the dense, fully correlated P a long drive leaves behind.
fn city_filter(spec: &CitySpec, city: &City, local: Option<LocalAreaConfig>) -> EkfSlam {
    let mut cfg = spec.filter_config(AssociationMode::Known);
    cfg.local_area = local;
    let start = Matrix3::from_diagonal_element(1e-4);
    let robot = spec.robot_model();
    let mut f = EkfSlam::new(cfg, &[(robot, city.start, start)]);
    for (i, m) in city.landmarks.iter().enumerate() {
        let z = robot
            .sensor
            .predict(&city.start, m)
            .expect("not at the robot")
            .z;
        let o = Observation::known(z[0], z[1], format!("c{i}"));
        f.add_landmark(0, o.landmark.clone().map(Into::into), &o)
            .expect("room");
    }
    f
}

fn bench(c: &mut Criterion) {
    let spec = spec();
    let city = spec.run();
    let n_lm = city.landmarks.len();
    let n = 3 + 2 * n_lm;
    let mut g = c.benchmark_group("local_area");
    g.sample_size(10);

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

    let mut la = city_filter(&spec, &city, Some(LocalAreaConfig::default()));
    // Into the drive, then one scan repeated in place (no control: the robot stays put).
    let mut next = 0;
    for s in &city.steps[..20] {
        la.step(0, Some(&s.control), &s.observations_known(), &[])
            .expect("valid");
        next += 1;
    }
    let scan = city.steps[next - 1].observations_known();
    let (active, full) = la.area_size();
    eprintln!(
        "city: {n_lm} landmarks, n = {full}, area {active} components, scan {} sightings",
        scan.len()
    );
    g.bench_with_input(BenchmarkId::new("la_step", n_lm), &n_lm, |b, _| {
        b.iter(|| black_box(la.step(0, None, &scan, &[]).expect("valid")))
    });
    // What a session publishes after each batch in the mode: every landmark's position and
    // 2×2 covariance as the dense filter holds them, computed on the side.
    g.bench_with_input(BenchmarkId::new("map_read", n_lm), &n_lm, |b, _| {
        b.iter(|| black_box(la.dense_landmark_estimates().len()))
    });
    let rank = la.area_size().0;
    g.bench_with_input(BenchmarkId::new("area_change", n_lm), &n_lm, |b, _| {
        b.iter(|| {
            la.refresh_area(0);
            black_box(la.area_size())
        })
    });
    eprintln!(
        "memory: dense P {} MB; local-area mode: full state {} MB + active P {} KB",
        8 * n * n / (1 << 20),
        la.local_area_bytes() / (1 << 20),
        la.state().covariance_bytes() / 1024
    );
    // The amortized cost: the drive itself, area changes included, timed once (an iteration
    // is minutes at this size; criterion's ten samples would be an hour).
    let before = la.area_changes();
    let t0 = std::time::Instant::now();
    for s in &city.steps[next..next + RUN] {
        la.step(0, Some(&s.control), &s.observations_known(), &[])
            .expect("valid");
    }
    let per_step = t0.elapsed().as_secs_f64() / RUN as f64;
    eprintln!(
        "la_run: {RUN} steps, {} area changes, {:.3} ms per step amortized",
        la.area_changes() - before,
        per_step * 1e3
    );
    drop(la);

    let mut dense = city_filter(&spec, &city, None);
    let w: Vec<f64> = (0..n * rank).map(|i| 1e-9 * ((i % 7) as f64)).collect();
    let mut st = dense.state().clone();
    g.bench_with_input(BenchmarkId::new("dense_joint", n_lm), &n_lm, |b, _| {
        b.iter(|| {
            st.downdate(&w, rank);
            black_box(st.p(0, 0))
        })
    });
    drop(st);
    let mut k = 0;
    g.bench_with_input(BenchmarkId::new("dense_step", n_lm), &n_lm, |b, _| {
        b.iter(|| {
            let s = &city.steps[k % city.steps.len()];
            k += 1;
            black_box(
                dense
                    .step(0, Some(&s.control), &s.observations_known(), &[])
                    .expect("valid"),
            )
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
