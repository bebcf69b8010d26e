//! The local-area mode (compressed EKF) on the simulated city (`sim::city`, 9,984 landmarks by
//! default; `SLAMD_CITY_INTERSECTIONS` makes it smaller), against baselines measured in the
//! same run:
//!
//! - `pass`: one streaming read+write pass over a buffer the size of P (`n²` doubles);
//! - `la_step`: one scan (10–20 named sightings) inside an area — target ≤ 1 % of `pass`;
//! - `area_change`: the global update and the next area's set-up — target ≤ 1.2 × a dense
//!   joint update of the same rank as the area, measured two ways: `dense_joint`, the
//!   covariance kernel alone (`P ← P − W Wᵀ` with `W` given), and `dense_joint_update`, the
//!   dense filter's own joint update of `⌈rank / 2⌉` named sightings (rank `2⌈rank / 2⌉ ≥`
//!   the area's): gain `W = P Hᵀ L⁻ᵀ` gathered from P's columns, then the kernel — what a
//!   dense filter pays for an update of that rank, as the area change pays its gather;
//! - `la_run` (timed once, printed): the amortized cost per step over 200 steps of the drive,
//!   area changes included — target ≤ 5 % of `dense_step`, one dense step of the same drive
//!   at the same N.
//!
//! - `map_read`: every landmark's position and 2×2 covariance computed on the side (what a
//!   session publishes after each batch in the mode).
//!
//! Memory (P, the mode's extra) is printed to stderr. Run in release:
//! `cargo bench --bench local_area -- --noplot`; `SLAMD_LA_CELL` sets the cell side (m).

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
fn city_filter(
    spec: &CitySpec,
    city: &City,
    local: Option<LocalAreaConfig>,
    update: UpdateOrder,
) -> EkfSlam {
    let mut cfg = spec.filter_config(AssociationMode::Known);
    cfg.local_area = local;
    cfg.update = update;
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

    let mut local = LocalAreaConfig::default();
    if let Some(cell) = std::env::var("SLAMD_LA_CELL")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        local.cell = cell;
    }
    let mut la = city_filter(&spec, &city, Some(local), UpdateOrder::Sequential);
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
    let (mut ranks, mut changes) = (0, 0);
    let t0 = std::time::Instant::now();
    for s in &city.steps[next..next + RUN] {
        let (active, _) = la.area_size();
        let areas = la.area_changes();
        la.step(0, Some(&s.control), &s.observations_known(), &[])
            .expect("valid");
        if la.area_changes() != areas {
            ranks += active;
            changes += 1;
        }
    }
    let per_step = t0.elapsed().as_secs_f64() / RUN as f64;
    eprintln!(
        "la_run: {RUN} steps, {} area changes (mean rank {:.0}), {:.3} ms per step amortized",
        la.area_changes() - before,
        ranks as f64 / changes.max(1) as f64,
        per_step * 1e3
    );
    drop(la);

    // The dense joint update of the area's rank: the filter's own (gain from P's columns, then
    // the kernel), and the kernel alone on a copy of its state.
    let mut joint = city_filter(&spec, &city, None, UpdateOrder::Joint);
    let mut nearest: Vec<usize> = (0..n_lm).collect();
    let d =
        |i: usize| (city.landmarks[i] - nalgebra::Vector2::new(city.start.x, city.start.y)).norm();
    nearest.sort_by(|&a, &b| d(a).total_cmp(&d(b)));
    let sensor = spec.robot_model().sensor;
    let joint_scan: Vec<Observation> = nearest[..rank.div_ceil(2)]
        .iter()
        .map(|&i| {
            let z = sensor
                .predict(&city.start, &city.landmarks[i])
                .expect("apart")
                .z;
            Observation::known(z[0], z[1], format!("c{i}"))
        })
        .collect();
    let w: Vec<f64> = (0..n * rank).map(|i| 1e-9 * ((i % 7) as f64)).collect();
    let mut st = joint.state().clone();
    g.bench_with_input(BenchmarkId::new("dense_joint", n_lm), &n_lm, |b, _| {
        b.iter(|| {
            st.downdate(&w, rank);
            black_box(st.p(0, 0))
        })
    });
    drop(st);
    g.bench_with_input(
        BenchmarkId::new("dense_joint_update", n_lm),
        &n_lm,
        |b, _| {
            b.iter(|| {
                let r = joint.step(0, None, &joint_scan, &[]).expect("valid");
                assert!(r.joint_nis.is_some(), "one joint update");
                black_box(r)
            })
        },
    );
    drop(joint);

    let mut dense = city_filter(&spec, &city, None, UpdateOrder::Sequential);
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
