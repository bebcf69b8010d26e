//! The local-area mode through the service: a session with `"local_area"` answers as a dense
//! one does (to rounding), comes back bit for bit after a crash and a graceful restart (its
//! checkpoints hold the area as it stands), and the combinations it does not run are refused
//! with stable codes.

use crate::support;

use slamd::client::SlamClient;
use slamd::http::dto::*;
use slamd::http::spec::{CalibrationDto, LocalAreaDto, SmootherConfigDto};
use slamd::server::{ServerConfig, Storage};
use slamd::sessions::{Durability, Limits, StoreConfig};
use support::*;

/// Small cells, so the robot circling the ring of landmarks changes area every few steps.
fn local(kind: usize) -> SessionSpecDto {
    SessionSpecDto {
        local_area: Some(LocalAreaDto {
            cell_m: Some(2.0),
            margin_m: None,
        }),
        ..config(kind)
    }
}

/// The same session without the local-area mode: the dense filter it must agree with. A
/// `nearest` session calibrates its odometry and starts features tentatively by default unless
/// it is in the local-area mode, so the twin says calibration is off and initiation
/// provisional.
fn dense(kind: usize) -> SessionSpecDto {
    let mut spec = config(kind);
    let mut motion = spec.motion.clone().unwrap_or_default();
    motion.calibration = Some(CalibrationDto {
        enabled: Some(false),
        ..CalibrationDto::default()
    });
    spec.motion = Some(motion);
    let mut landmarks = spec.landmarks.unwrap_or_default();
    landmarks.initiation = landmarks.initiation.or(Some(InitiationDto::Provisional));
    spec.landmarks = Some(landmarks);
    spec
}

async fn start(storage: Storage) -> Server {
    Server::start(ServerConfig {
        storage,
        limits: Limits::default(),
        ..ServerConfig::default()
    })
    .await
}

fn durable(dir: &TempDir) -> Storage {
    Storage::Sqlite(StoreConfig {
        dir: dir.path().to_path_buf(),
        durability: Durability::Os,
        snapshot_every: 4,
        log_span: slamd::sessions::store::DEFAULT_LOG_SPAN,
    })
}

/// A session's state and map (its trajectory is not compared here).
async fn state_and_map(c: &SlamClient, id: &str) -> (StateResponse, MapResponse) {
    (
        c.get_state(id, Some(4003)).await.expect("state"),
        c.get_map(id).await.expect("map"),
    )
}

/// `max|a − b| / max|b|` over the state's mean and covariance.
fn relative(a: &StateResponse, b: &StateResponse) -> (f64, f64) {
    assert_eq!(a.labels, b.labels);
    let max = |v: &mut dyn Iterator<Item = f64>| v.fold(0.0f64, |m, x| m.max(x.abs()));
    let dx =
        max(&mut a.mean.iter().zip(&b.mean).map(|(x, y)| x - y)) / max(&mut b.mean.iter().copied());
    let dp = max(&mut a
        .covariance
        .iter()
        .zip(&b.covariance)
        .flat_map(|(r, s)| r.iter().zip(s).map(|(x, y)| x - y)))
        / max(&mut b.covariance.iter().flatten().copied());
    (dp, dx)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn local_area_sessions_answer_densely_and_recover_bit_for_bit() {
    let dir = TempDir::new("local-area");
    let reference = start(Storage::Memory).await;
    let mut s = start(durable(&dir)).await;
    for kind in [0, 1] {
        let inputs = batches(kind, 5, 30, 3);
        let id = s
            .client
            .create_session(&local(kind))
            .await
            .expect("create")
            .id;
        let dense = reference
            .client
            .create_session(&dense(kind))
            .await
            .expect("dense")
            .id;
        let twin = reference
            .client
            .create_session(&local(kind))
            .await
            .expect("twin")
            .id;
        for (phase, end) in [(0, 10), (10, 21), (21, 30)] {
            post_all(&s.client, &id, &inputs[phase..end]).await;
            let before = state_and_map(&s.client, &id).await;
            if phase == 0 {
                s.crash().await;
            } else {
                s.stop().await;
            }
            s = start(durable(&dir)).await;
            let after = state_and_map(&s.client, &id).await;
            let what = format!("kind {kind} after phase {phase}");
            assert_same_state(&before.0, &after.0, &what);
            assert_same_map(&before.1, &after.1, &what);
        }
        post_all(&reference.client, &dense, &inputs).await;
        post_all(&reference.client, &twin, &inputs).await;
        let got = state_and_map(&s.client, &id).await;
        let uninterrupted = state_and_map(&reference.client, &twin).await;
        assert_same_state(&got.0, &uninterrupted.0, "against the uninterrupted run");
        assert_same_map(&got.1, &uninterrupted.1, "against the uninterrupted run");
        let dense = state_and_map(&reference.client, &dense).await;
        let (dp, dx) = relative(&got.0, &dense.0);
        assert!(dp <= 1e-9 && dx <= 1e-9, "kind {kind}: {dp:e} {dx:e}");
        assert_eq!(got.1.landmarks.len(), dense.1.landmarks.len());
        for (a, b) in got.1.landmarks.iter().zip(&dense.1.landmarks) {
            assert_eq!((&a.id, a.observations), (&b.id, b.observations));
            assert!(
                (a.x - b.x).abs() < 1e-8 && (a.y - b.y).abs() < 1e-8,
                "{}",
                a.id
            );
        }
        assert!(!got.1.landmarks.is_empty());
    }
    s.stop().await;
    reference.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn combinations_the_mode_does_not_run_are_refused_with_stable_codes() {
    let s = start(Storage::Memory).await;
    let unbounded = SessionSpecDto {
        sensor: Some(SensorDto {
            max_range: None,
            ..test_sensor()
        }),
        ..local(1)
    };
    let smoother = SessionSpecDto {
        smoother: Some(SmootherConfigDto {
            lag_s: 2.0,
            keyframe_every_s: None,
        }),
        ..local(0)
    };
    let bad_cell = SessionSpecDto {
        local_area: Some(LocalAreaDto {
            cell_m: Some(-1.0),
            margin_m: None,
        }),
        ..config(0)
    };
    for (spec, code) in [
        (local(2), "local_area_tentative"),
        (unbounded, "local_area_unbounded_range"),
        (smoother, "local_area_smoother"),
        (bad_cell, "invalid_config"),
    ] {
        let e = s.client.create_session(&spec).await.expect_err(code);
        assert_eq!(e.code(), Some(code), "{e:?}");
    }
    s.stop().await;
}

/// `GET /map?bbox=` lists the landmarks inside the window (and answers 304 to its ETag); a
/// malformed window is 422 `invalid_bbox`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_map_window_lists_what_is_inside_it() {
    let s = start(Storage::Memory).await;
    let c = &s.client;
    let id = c.create_session(&local(0)).await.expect("create").id;
    post_all(c, &id, &batches(0, 5, 20, 3)).await;
    let all = c.get_map(&id).await.expect("map");
    assert!(all.landmarks.len() > 3);
    let get = |q: String| {
        let path = format!("/v1/sessions/{id}/map{q}");
        async move {
            c.request(reqwest::Method::GET, &path)
                .send()
                .await
                .expect("send")
        }
    };
    // The window's lower edge halfway through the map's landmarks (by y).
    let mut ys: Vec<f64> = all.landmarks.iter().map(|l| l.y).collect();
    ys.sort_by(f64::total_cmp);
    let cut = ys[ys.len() / 2];
    let window_q = format!("?bbox=-100,{cut},100,100");
    let res = get(window_q.clone()).await;
    assert_eq!(res.status().as_u16(), 200);
    let etag = res.headers()["etag"].to_str().expect("etag").to_string();
    let window: MapResponse = res.json().await.expect("json");
    let inside: Vec<&str> = all
        .landmarks
        .iter()
        .filter(|l| l.y >= cut)
        .map(|l| l.id.as_str())
        .collect();
    let got: Vec<&str> = window.landmarks.iter().map(|l| l.id.as_str()).collect();
    assert_eq!(got, inside);
    assert!(!inside.is_empty() && inside.len() < all.landmarks.len());
    let again = c
        .request(
            reqwest::Method::GET,
            &format!("/v1/sessions/{id}/map?bbox=-100,5,100,100"),
        )
        .header("if-none-match", etag)
        .send()
        .await
        .expect("send");
    assert_eq!(again.status().as_u16(), 304);
    for bad in ["1,2,3", "0,0,-1,1", "0,0,1,nan", "a,b,c,d", "0,0,1,1,2"] {
        let res = get(format!("?bbox={bad}")).await;
        assert_eq!(res.status().as_u16(), 422, "{bad}");
        let p: Problem = res.json().await.expect("problem");
        assert_eq!(p.code, "invalid_bbox", "{bad}");
    }
    s.stop().await;
}
