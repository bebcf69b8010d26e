//! The dashboard on a big map: read by window (`GET /map?bbox=` around what is in view, with
//! its ETag), drawn from what the window holds, and the redraw's cost at 10,000 landmarks
//! against 100 in the same page (headless Chromium; the harness and what it needs:
//! [`super::browser`]).
//!
//! The session holds 2,400 landmarks (the dashboard windows maps of more than 2,000): enough
//! to window, small enough for a test (P is 190 MB). The redraw at 10,000 is timed on a map of
//! that size put in the page in place of the session's ([`slamdDebug.benchmarkMap`] in
//! `assets/dashboard/app.js`): what a redraw costs depends on the landmarks drawn, not on
//! where they came from, and a 10,000-landmark session is a 3 GB P.

use serde_json::Value;
use slamd::http::dto::*;

use super::browser::*;
use super::dashboard::post;

const LANDMARKS: usize = 2_400;

/// The landmarks of a map read through `?bbox=` (the window the page asked for).
async fn api_window(base: &str, id: &str, bbox: &str) -> Vec<LandmarkDto> {
    let url = format!("{base}/v1/sessions/{id}/map?bbox={bbox}");
    let m: MapResponse = http()
        .get(&url)
        .send()
        .await
        .expect("GET map")
        .json()
        .await
        .expect("map json");
    m.landmarks
}

/// A session of `LANDMARKS` landmarks on a disc some 70 m across, placed from the start pose
/// in two steps, then a 20 m drive east (the trajectory the view fits to).
async fn big_session(c: &slamd::client::SlamClient) -> String {
    let id = c
        .create_session(&SessionSpecDto {
            name: Some("big".into()),
            max_landmarks: Some(3_000),
            ..Default::default()
        })
        .await
        .expect("create")
        .id;
    let sighting = |k: usize| ObservationDto {
        range: 2.0 + 1.45 * (k as f64).sqrt(),
        bearing: slamd::slam::wrap_angle(k as f64 * 2.399963229728653),
        landmark: Some(format!("W{k}")),
        signature: None,
        robot: None,
    };
    let half = LANDMARKS / 2;
    let mut steps = vec![
        StepDto {
            seq: Some(1),
            observations: (0..half).map(sighting).collect(),
            ..Default::default()
        },
        StepDto {
            seq: Some(2),
            observations: (half..LANDMARKS).map(sighting).collect(),
            ..Default::default()
        },
    ];
    steps.extend((3..23).map(|seq| StepDto {
        seq: Some(seq),
        control: Some(ControlDto {
            v: Some(1.0),
            w: Some(0.0),
            dt: Some(1.0),
            ..Default::default()
        }),
        ..Default::default()
    }));
    post(c, &id, &steps).await;
    id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_reads_a_big_map_by_window() {
    let Some((chromium, chromedriver)) = browser_binaries() else {
        return;
    };
    let server = start_server("127.0.0.1:0".parse().unwrap()).await;
    let c = client(&server);
    let base = server.url();
    let id = big_session(&c).await;
    assert_eq!(
        c.get_map(&id).await.expect("map").landmarks.len(),
        LANDMARKS
    );

    let browser = Browser::launch(&chromium, &chromedriver).await;
    // Polling, so that unchanged reads show as 304s.
    browser.goto(&format!("{base}/?poll#session={id}")).await;
    // Settled: a poll of the same window answered 304 (the first read may be of a window
    // chosen before the view fitted the trajectory, and is replaced by a smaller one).
    browser
        .wait_for(
            "the big map read by window, drawn and re-read unchanged",
            &format!(
                "const d = slamdDebug; return d.session === '{id}' && d.lastSeq === 22
                 && d.window !== null && d.drawnLandmarks > 0 && d.mapNotModified >= 1;"
            ),
        )
        .await;
    // The window and what is held, read together.
    let d: Value = serde_json::from_str(
        browser
            .js("return JSON.stringify({ ...slamdDebug, bbox: slamdDebug.window.join(',') });")
            .await
            .as_str()
            .unwrap(),
    )
    .unwrap();
    let bbox = d["bbox"].as_str().unwrap().to_string();
    assert_no_page_errors(&d);
    // Every map read of this session was a window: the whole map was never pulled.
    let reads: Vec<&str> = d["mapReads"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(reads.iter().all(|u| u.contains("?bbox=")), "{reads:?}");
    // The page holds what the API's window holds, and the count says of how many.
    let window = api_window(&base, &id, &bbox).await;
    assert!(
        !window.is_empty() && window.len() < LANDMARKS,
        "the window {bbox} holds {} of {LANDMARKS}",
        window.len()
    );
    assert_eq!(d["heldLandmarks"], window.len(), "{d}");
    let drawn = d["drawnLandmarks"].as_u64().unwrap() as usize;
    assert!(
        drawn > 0 && drawn <= window.len(),
        "{drawn} drawn of {}",
        window.len()
    );
    assert_eq!(
        browser.text("[data-testid=landmark-count]").await,
        format!("{} of {LANDMARKS}", window.len())
    );
    // Polls of an unchanged session send the window's ETag and get 304s.
    browser
        .wait_for(
            "unchanged window reads answered 304",
            "return slamdDebug.mapNotModified >= 2;",
        )
        .await;
    browser.screenshot("dashboard-window.png").await;

    // A pan west by three widths of the window's padding: the view leaves the window, and the next window is read around it.
    for _ in 0..3 {
        browser.drag_and_wheel("#map", 500, 0, 0).await;
    }
    let moved = browser
        .wait_for(
            "a new window after the pan",
            &format!(
                "const d = slamdDebug, w = d.window && d.window.join(',');
                 return w !== '{bbox}' && !d.auto && d.heldLandmarks > 0 && w;"
            ),
        )
        .await;
    let bbox2 = moved.as_str().unwrap().to_string();
    let parse = |b: &str| -> Vec<f64> { b.split(',').map(|v| v.parse().unwrap()).collect() };
    let (w, before) = (parse(&bbox2), parse(&bbox));
    assert!(
        w[0] < before[0],
        "the window moved west: {w:?} from {before:?}"
    );
    let d = browser.debug().await;
    assert_eq!(
        d["heldLandmarks"],
        api_window(&base, &id, &bbox2).await.len(),
        "{d}"
    );
    assert_no_page_errors(&d);

    // The redraw at 10,000 landmarks against 100, in the same page: the best of five rounds
    // of ten rasterised redraws each (the page's own cost, not the noise of the machine).
    let time = |count: usize| {
        format!(
            "const r = [0, 1, 2, 3, 4].map(() => slamdDebug.benchmarkMap({count}, 10));
             return {{ ms: Math.min(...r.map((x) => x.ms)), drawn: r[0].drawn }};"
        )
    };
    let small = browser.js(&time(100)).await;
    let big = browser.js(&time(10_000)).await;
    assert_eq!(small["drawn"], 100, "{small}");
    assert_eq!(big["drawn"], 10_000, "{big}");
    let (ms100, ms10k) = (small["ms"].as_f64().unwrap(), big["ms"].as_f64().unwrap());
    eprintln!(
        "dashboard redraw with ellipses: 100 landmarks {ms100:.2} ms, 10,000 landmarks {ms10k:.2} ms"
    );
    // The target is 50 ms; five times that only catches a pathological slowdown on a busy
    // machine (a canvas path per landmark, say, instead of one per layer).
    assert!(
        ms10k < 250.0,
        "10,000 landmarks take {ms10k:.1} ms per redraw"
    );
    // The session's own map is back after the measurement.
    browser
        .wait_for(
            "the session's map drawn again",
            &format!(
                "return slamdDebug.heldLandmarks === {} && slamdDebug.drawnLandmarks <= {0};",
                d["heldLandmarks"]
            ),
        )
        .await;
    assert_no_page_errors(&browser.debug().await);
    browser.quit().await;
    server.stop().await;
}
