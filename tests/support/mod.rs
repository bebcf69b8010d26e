//! Shared by the API, durability, crash, multi-robot and reference tests: a real server on a
//! loopback port, the tests' random numbers ([`TestRng`], ChaCha8), deterministic robot inputs, session
//! settings that exercise every association mode, bit-for-bit comparisons and scratch data
//! directories.
#![allow(dead_code)]

use std::f64::consts::TAU;
use std::path::{Path, PathBuf};

use std::sync::Arc;

use slamd::client::SlamClient;
use slamd::http::dto::*;
use slamd::server::{serve_state, ServerConfig};
use slamd::sessions::Registry;
use slamd::slam::{wrap_angle, Control, MotionModel, Pose2};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

pub mod pg;
mod rng;
pub use rng::TestRng;

/// A real server on 127.0.0.1:0 (durable or in memory, as `config` says), with a handle on its
/// registry.
pub struct Server {
    pub client: SlamClient,
    pub registry: Arc<Registry>,
    stop: oneshot::Sender<()>,
    handle: JoinHandle<std::io::Result<()>>,
}

impl Server {
    /// Opens the store (recovering every session) and serves.
    pub async fn start(config: ServerConfig) -> Server {
        let state = tokio::task::spawn_blocking(move || config.open_state())
            .await
            .expect("join")
            .expect("open the store");
        let registry = state.registry.clone();
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let (stop, rx) = oneshot::channel::<()>();
        let handle = tokio::spawn(serve_state(listener, state, async {
            let _ = rx.await;
        }));
        Server {
            client: SlamClient::new(format!("http://{addr}")),
            registry,
            stop,
            handle,
        }
    }

    /// Graceful: in-flight requests finish, every session is checkpointed, the store closes.
    pub async fn stop(self) {
        let _ = self.stop.send(());
        self.handle.await.expect("join").expect("serve");
    }

    /// Abrupt: the server stops without its shutdown checkpoint, as after a crash (every
    /// acknowledged batch is committed; only the log holds the newest ones). The store is
    /// closed so the directory can be opened again.
    pub async fn crash(self) {
        self.handle.abort();
        let _ = self.handle.await;
        if let Some(store) = self.registry.store() {
            store.close();
        } else if let Some(store) = self.registry.durable_store() {
            // A shared store stops writing and renewing, its leases left to lapse.
            store.halt();
        }
    }
}

/// A 3×3 diagonal matrix on the wire.
pub fn diag(a: f64, b: f64, c: f64) -> Vec<Vec<f64>> {
    vec![vec![a, 0.0, 0.0], vec![0.0, b, 0.0], vec![0.0, 0.0, c]]
}

/// The tests' motion noise (odometry).
pub fn test_motion() -> MotionDto {
    MotionDto {
        pose_noise: Some(diag(1e-3, 1e-3, 1e-4)),
        ..Default::default()
    }
}

/// The tests' range-bearing sensor: 5 cm, 0.01 rad, 6 m.
pub fn test_sensor() -> SensorDto {
    SensorDto {
        range_std: Some(0.05),
        bearing_std: Some(0.01),
        max_range: Some(6.0),
        ..Default::default()
    }
}

/// provisional features, 2 JCBB with joint updates, pruning and tentative initiation.
/// provisional features, 2 JCBB with joint updates and pruning.
pub fn config(kind: usize) -> SessionSpecDto {
    let mut c = SessionSpecDto {
        name: Some(format!("robot-{kind}")),
        initial_covariance: Some(diag(1e-4, 1e-4, 1e-5)),
        motion: Some(test_motion()),
        sensor: Some(test_sensor()),
        ..Default::default()
    };
    match kind % 3 {
        0 => {}
        1 => {
            c.association = Some(AssociationConfigDto {
                mode: Some(AssociationModeDto::Nearest),
                ..Default::default()
            });
            c.landmarks = Some(LandmarkPolicyDto {
                confirm_after: Some(2),
                ..Default::default()
            });
        }
        _ => {
            c.association = Some(AssociationConfigDto {
                mode: Some(AssociationModeDto::Jcbb),
                ..Default::default()
            });
            c.update = Some(UpdateOrderDto::Joint);
            // The observability-constrained linearisation, so that crash, restart and export
            // tests carry its anchors.
            c.linearization = Some(slamd::http::spec::LinearizationDto::ObservabilityConstrained);
            // Tentative initiation too, so that crash and restart tests cover features that
            // are in the state before they are confirmed, their merging and removal.
            c.landmarks = Some(LandmarkPolicyDto {
                prune: Some(PrunePolicyDto::default()),
                initiation: Some(slamd::http::spec::InitiationDto::Tentative),
                ..Default::default()
            });
        }
    }
    c
}

/// `batches` batches of `per_batch` steps for a session of `kind` (see [`config`]): a robot
/// circling inside a ring of 12 landmarks; seqs run 1, 2, … over all steps. Kinds 1 and 2 get
/// unnamed sightings plus an occasional clutter sighting.
pub fn batches(kind: usize, seed: u64, batches: usize, per_batch: usize) -> Vec<Vec<StepDto>> {
    let mut rng = TestRng::seeded(seed.wrapping_mul(7919).wrapping_add(kind as u64));
    let phase = seed as f64 * 0.1;
    let lms: Vec<(f64, f64)> = (0..12)
        .map(|k| {
            let a = k as f64 * TAU / 12.0 + phase;
            let r = 8.0 + 0.5 * rng.next();
            (r * a.cos(), 5.0 + r * a.sin())
        })
        .collect();
    let named = kind.is_multiple_of(3);
    let mut truth = Pose2::default();
    let mut seq = 0u64;
    let mut out = Vec::with_capacity(batches);
    for _ in 0..batches {
        let mut batch = Vec::with_capacity(per_batch);
        for _ in 0..per_batch {
            seq += 1;
            let (v, w, dt) = (1.0, 0.2, 0.1);
            truth = MotionModel::Velocity
                .step(&truth, &Control::Velocity { v, w, dt })
                .expect("valid")
                .pose;
            let mut obs = Vec::new();
            for (k, (mx, my)) in lms.iter().enumerate() {
                let (dx, dy) = (mx - truth.x, my - truth.y);
                let r = dx.hypot(dy);
                if r < 6.0 {
                    let b = wrap_angle(dy.atan2(dx) - truth.theta);
                    obs.push(ObservationDto {
                        range: r + 0.05 * rng.next(),
                        bearing: wrap_angle(b + 0.01 * rng.next()),
                        landmark: named.then(|| format!("L{k}")),
                        signature: None,
                        robot: None,
                    });
                }
            }
            if !named && seq.is_multiple_of(7) {
                obs.push(ObservationDto {
                    range: 3.0 + rng.next(),
                    bearing: rng.next() * 2.0,
                    landmark: None,
                    signature: None,
                    robot: None,
                });
            }
            batch.push(StepDto {
                seq: Some(seq),
                stamp: Some(seq as f64 * 0.1),
                control: Some(ControlDto {
                    v: Some(v + 0.05 * rng.next()),
                    w: Some(w + 0.01 * rng.next()),
                    dt: Some(dt),
                    ..Default::default()
                }),
                observations: obs,
            });
        }
        out.push(batch);
    }
    out
}

/// Asserts two full states are equal bit for bit (`==` would let -0.0 pass for 0.0).
pub fn assert_same_state(a: &StateResponse, b: &StateResponse, what: &str) {
    assert_eq!(a.version, b.version, "{what}: version");
    assert_eq!(a.seq, b.seq, "{what}: seq");
    assert_eq!(a.labels, b.labels, "{what}: labels");
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.mean), bits(&b.mean), "{what}: mean");
    assert_eq!(a.covariance.len(), b.covariance.len(), "{what}: dimension");
    for (r, (ra, rb)) in a.covariance.iter().zip(&b.covariance).enumerate() {
        assert_eq!(bits(ra), bits(rb), "{what}: covariance row {r}");
    }
}

/// Asserts two maps are equal bit for bit.
pub fn assert_same_map(a: &MapResponse, b: &MapResponse, what: &str) {
    assert_eq!(a.version, b.version, "{what}: version");
    assert_eq!(
        a.landmarks.len(),
        b.landmarks.len(),
        "{what}: landmark count"
    );
    for (la, lb) in a.landmarks.iter().zip(&b.landmarks) {
        assert_eq!(la.id, lb.id, "{what}: landmark order");
        assert_eq!(la.status, lb.status, "{what}: {}", la.id);
        assert_eq!(la.observations, lb.observations, "{what}: {}", la.id);
        assert_eq!(la.x.to_bits(), lb.x.to_bits(), "{what}: {} x", la.id);
        assert_eq!(la.y.to_bits(), lb.y.to_bits(), "{what}: {} y", la.id);
    }
}

/// A session's full state, map and trajectory, for bit-for-bit comparisons.
pub type View = (StateResponse, MapResponse, TrajectoryResponse);

/// Reads a session's [`View`] (the state with up to 2,000 landmarks).
pub async fn view(c: &SlamClient, id: &str) -> View {
    (
        c.get_state(id, Some(4003)).await.expect("state"),
        c.get_map(id).await.expect("map"),
        c.get_trajectory(id, None, None).await.expect("trajectory"),
    )
}

/// Asserts two views are equal bit for bit: state, map and every trajectory point.
pub fn assert_same_view(a: &View, b: &View, what: &str) {
    assert_same_state(&a.0, &b.0, what);
    assert_same_map(&a.1, &b.1, what);
    let pts = |t: &TrajectoryResponse| {
        t.poses
            .iter()
            .map(|p| {
                (
                    p.index,
                    p.seq,
                    p.x.to_bits(),
                    p.y.to_bits(),
                    p.theta.to_bits(),
                )
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(pts(&a.2), pts(&b.2), "{what}: trajectory");
}

/// Posts every batch in order, each acknowledged.
pub async fn post_all(c: &SlamClient, id: &str, batches: &[Vec<StepDto>]) {
    for b in batches {
        c.post_steps(id, b).await.expect("batch accepted");
    }
}

/// A scratch directory removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let p = std::env::temp_dir().join(format!("slamd-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&p).expect("temp dir");
        Self(p)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
