//! Steps per second through the HTTP API in the local-area mode, at N ≈ 100 and N ≈ 10,000
//! landmarks (issue #21): a server in this process (in memory), one session of the simulated
//! city (`sim::city`) with `"local_area": {}` and known correspondences, driven one step per
//! request, each request awaited before the next (one robot).
//!
//! The session is built through the API as a client would: first every landmark of the city
//! named once from the start pose (2,000 sightings a step, each a creation: O(n) apiece, in
//! the session's first area, which holds the whole map), then the drive. The first area lasts
//! until the robot leaves its cell, and its steps cost what the whole map costs (nothing was
//! passive when it began); the figures are of the steps after it: overall (area changes
//! included) and inside areas (the steps that did not change area, told apart by their time:
//! an area change at 10,000 landmarks takes seconds, a step inside one a millisecond).
//!
//! Run in release: `cargo bench --bench local_area_api` (`SLAMD_CITY_STEPS`: steps driven
//! after the first area, default 300).

use std::time::{Duration, Instant};

use nalgebra::Matrix3;
use slamd::client::SlamClient;
use slamd::http::dto::{ObservationDto, SessionSpecDto, StepDto};
use slamd::server::ServerConfig;
use slamd::sessions::SessionSpec;
use slamd::sim::city::{City, CitySpec};
use slamd::slam::{AssociationMode, LocalAreaConfig};

/// Sightings per build step (the server's default `max_sightings_per_step`).
const BUILD_SIGHTINGS: usize = 2_000;

fn session(spec: &CitySpec, city: &City) -> SessionSpecDto {
    let mut filter = spec.filter_config(AssociationMode::Known);
    filter.local_area = Some(LocalAreaConfig::default());
    filter.landmarks.max_landmarks = city.landmarks.len();
    SessionSpecDto::resolved(&SessionSpec {
        name: Some("city".into()),
        filter,
        robot: spec.robot_model(),
        initial_pose: city.start,
        initial_covariance: Matrix3::zeros(),
    })
}

/// Every landmark named once from the start pose, noise-free, in steps of at most
/// [`BUILD_SIGHTINGS`].
fn build_steps(spec: &CitySpec, city: &City) -> Vec<StepDto> {
    let sensor = spec.robot_model().sensor;
    let all: Vec<ObservationDto> = city
        .landmarks
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let z = sensor.predict(&city.start, m).expect("apart").z;
            ObservationDto {
                range: z[0],
                bearing: z[1],
                landmark: Some(format!("c{i}")),
                signature: None,
                robot: None,
            }
        })
        .collect();
    all.chunks(BUILD_SIGHTINGS)
        .map(|c| StepDto {
            seq: None,
            stamp: None,
            control: None,
            observations: c.to_vec(),
        })
        .collect()
}

fn drive_step(city: &City, k: usize) -> StepDto {
    let s = &city.steps[k];
    StepDto {
        seq: None,
        stamp: None,
        control: Some((&s.control).into()),
        observations: s
            .observations_known()
            .into_iter()
            .map(ObservationDto::from)
            .collect(),
    }
}

/// Drives one city through the API; prints its figures.
async fn run(c: &SlamClient, intersections: usize, steps: usize) {
    let spec = CitySpec {
        intersections,
        steps: steps + 400,
        ..CitySpec::default()
    };
    let city = spec.run();
    let id = c
        .create_session(&session(&spec, &city))
        .await
        .expect("create")
        .id;
    let t0 = Instant::now();
    for step in build_steps(&spec, &city) {
        c.post_steps(&id, &[step]).await.expect("build");
    }
    let built = t0.elapsed();
    // The first area (the whole map active) lasts until the robot leaves its cell: its steps
    // take what a dense step does, and it has ended at the first step ten times quicker than
    // the first (at N ≈ 100 no step is: then after 40 steps).
    let mut k = 0;
    let mut first: Vec<Duration> = Vec::new();
    loop {
        let t = Instant::now();
        c.post_steps(&id, &[drive_step(&city, k)])
            .await
            .expect("step");
        first.push(t.elapsed());
        k += 1;
        if k >= 40 || (k > 1 && first[k - 1] * 10 < first[0]) {
            break;
        }
    }
    let mut lat: Vec<Duration> = Vec::with_capacity(steps);
    let t1 = Instant::now();
    for j in k..k + steps {
        let t = Instant::now();
        c.post_steps(&id, &[drive_step(&city, j)])
            .await
            .expect("step");
        lat.push(t.elapsed());
    }
    let total = t1.elapsed();
    let mut sorted = lat.clone();
    sorted.sort();
    let median = sorted[sorted.len() / 2];
    // A step that changed area: far slower than the median step.
    let changes: Vec<Duration> = lat.iter().copied().filter(|d| *d > median * 20).collect();
    let inside: Vec<Duration> = lat.iter().copied().filter(|d| *d <= median * 20).collect();
    let inside_total: Duration = inside.iter().sum();
    let change_total: Duration = changes.iter().sum();
    let stats = c.get_stats(&id).await.expect("stats");
    eprintln!(
        "N = {} landmarks (n = {}): built in {:.1} s, first area {} steps in {:.1} s; then {steps} steps in {:.1} s: \
         {:.1} steps/s overall; {} inside areas at {:.0} steps/s (median {:.2} ms, p99 {:.2} ms); \
         {} area changes, {:.0} ms each on average",
        stats.landmarks,
        stats.memory.state_dim,
        built.as_secs_f64(),
        k,
        first.iter().sum::<Duration>().as_secs_f64(),
        total.as_secs_f64(),
        steps as f64 / total.as_secs_f64(),
        inside.len(),
        inside.len() as f64 / inside_total.as_secs_f64(),
        median.as_secs_f64() * 1e3,
        sorted[sorted.len() * 99 / 100].as_secs_f64() * 1e3,
        changes.len(),
        change_total.as_secs_f64() * 1e3 / changes.len().max(1) as f64,
    );
    c.delete_session(&id).await.expect("delete");
}

fn main() {
    let steps = std::env::var("SLAMD_CITY_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let url = format!("http://{}", listener.local_addr().expect("addr"));
        let (stop, mut stopped) = tokio::sync::watch::channel(false);
        let server = tokio::spawn(slamd::server::serve(
            listener,
            ServerConfig {
                request_timeout: Duration::from_secs(600),
                ..ServerConfig::default()
            },
            async move {
                let _ = stopped.wait_for(|s| *s).await;
            },
        ));
        let c = SlamClient::new(url);
        // 2 intersections: 128 landmarks; 13 (the default city): 9,984.
        for g in [2, 13] {
            run(&c, g, steps).await;
        }
        stop.send_replace(true);
        server.await.expect("join").expect("serve");
    });
}
