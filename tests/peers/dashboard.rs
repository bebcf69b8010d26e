//! The dashboard, checked the way a person would check it: a real server on 127.0.0.1 with
//! simulated sessions, and headless Chromium driven over the W3C WebDriver protocol (the
//! harness, and what it needs installed: [`super::browser`]).

use std::time::Duration;

use std::sync::Arc;

use serde_json::json;
use slamd::client::SlamClient;
use slamd::http::auth::Tokens;
use slamd::http::dto::*;
use slamd::server::ServerConfig;
use slamd::sim::{Run, Scenario};

use super::browser::*;

// ---------------------------------------------------------------------------- simulated data

/// Session settings matching the simulator's models and noise.
pub(super) fn session_config(
    sc: &Scenario,
    name: &str,
    association: Option<AssociationModeDto>,
) -> SessionSpecDto {
    SessionSpecDto {
        name: Some(name.into()),
        motion: Some(MotionDto {
            alphas: Some(sc.noise.alphas.to_vec()),
            pose_noise: Some(rows(&sc.noise.pose_noise)),
            ..Default::default()
        }),
        sensor: Some(SensorDto {
            range_std: Some(sc.sensor.range_std),
            bearing_std: Some(sc.sensor.bearing_std),
            max_range: sc.max_range,
            ..Default::default()
        }),
        association: association.map(|mode| AssociationConfigDto {
            mode: Some(mode),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// Steps `range` of a run on the wire, seq = index + 1.
pub(super) fn wire_steps(run: &Run, range: std::ops::Range<usize>, known: bool) -> Vec<StepDto> {
    run.steps[range.clone()]
        .iter()
        .zip(range)
        .map(|(st, i)| {
            let obs = if known {
                st.observations_known()
            } else {
                st.observations_unknown()
            };
            StepDto {
                seq: Some(i as u64 + 1),
                stamp: Some(st.stamp),
                control: Some((&st.control).into()),
                observations: obs.into_iter().map(ObservationDto::from).collect(),
            }
        })
        .collect()
}

pub(super) async fn post(c: &SlamClient, id: &str, steps: &[StepDto]) {
    for chunk in steps.chunks(500) {
        c.post_steps(id, chunk).await.expect("post steps");
    }
}

/// (confirmed, provisional) in the API's map.
pub(super) async fn api_counts(c: &SlamClient, id: &str) -> (usize, usize) {
    let m = c.get_map(id).await.expect("map");
    let conf = m
        .landmarks
        .iter()
        .filter(|l| l.status == LandmarkStatusDto::Confirmed)
        .count();
    (conf, m.landmarks.len() - conf)
}

// ---------------------------------------------------------------------------- the tests

/// JS: the page shows `session`'s map with exactly `n` landmarks, `p` of them provisional,
/// and its trajectory, drawn up to `seq` (steps are numbered 1, 2, …: `seq` + 1 poses).
fn shows(session: &str, n: usize, p: usize, seq: u64) -> String {
    format!(
        "const d = window.slamdDebug, q = (t) => document.querySelector(`[data-testid=${{t}}]`).textContent;
         return d.session === '{session}' && d.lastSeq === {seq} && d.trajectoryPoints === {seq} + 1
             && d.drawnLandmarks === {n}
             && d.drawnProvisional === {p} && q('landmark-count') === '{n}'
             && q('provisional-count') === '{p}' && q('confirmed-count') === '{c}';",
        c = n - p
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_assets_are_served_embedded() {
    let server = start_server("127.0.0.1:0".parse().unwrap()).await;
    let http = http();
    for (path, ctype, needle) in [
        ("/", "text/html", "data-testid=\"landmark-count\""),
        ("/dashboard/app.js", "text/javascript", "slamdDebug"),
        ("/dashboard/style.css", "text/css", "--provisional"),
    ] {
        let res = http
            .get(format!("{}{path}", server.url()))
            .send()
            .await
            .expect(path);
        assert_eq!(res.status(), 200, "{path}");
        let h = res.headers();
        assert!(
            h["content-type"].to_str().unwrap().starts_with(ctype),
            "{path}: {:?}",
            h["content-type"]
        );
        assert_eq!(h["cache-control"], "no-cache", "{path}");
        let body = res.text().await.unwrap();
        assert!(body.contains(needle), "{path} lacks {needle}");
        // No external resources: the page must work offline.
        for external in ["http://", "https://", "//cdn", "@import"] {
            let hits: Vec<&str> = body
                .lines()
                .filter(|l| l.contains(external) && !l.trim_start().starts_with("//"))
                .collect();
            assert!(hits.is_empty(), "{path} references {external}: {hits:?}");
        }
    }
    // The API is untouched by the merge.
    let list = client(&server).list_sessions().await.unwrap();
    assert_eq!(list.count, 0);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_in_headless_chromium() {
    let Some((chromium, chromedriver)) = browser_binaries() else {
        return;
    };
    let server = start_server("127.0.0.1:0".parse().unwrap()).await;
    let addr = server.addr;
    let c = client(&server);
    let sc = Scenario::loop_world(1);
    let run = sc.run();
    let n_steps = run.steps.len();
    assert!(n_steps > 400, "loop run of {n_steps} steps");

    // A known-correspondence robot part way round its loop…
    let a = c
        .create_session(&session_config(&sc, "loop-known", None))
        .await
        .expect("create")
        .id;
    post(&c, &a, &wire_steps(&run, 0..150, true)).await;
    // …and a nearest-neighbour one (confirm_after 3) that has seen its landmarks only twice:
    // all of them are provisional.
    let mut cfg = session_config(
        &sc,
        "nearest-provisional",
        Some(AssociationModeDto::Nearest),
    );
    cfg.landmarks = Some(LandmarkPolicyDto {
        confirm_after: Some(3),
        ..Default::default()
    });
    let b = c.create_session(&cfg).await.expect("create").id;
    post(&c, &b, &wire_steps(&run, 0..2, false)).await;
    let (b_conf, b_prov) = api_counts(&c, &b).await;
    assert!(
        b_prov >= 1 && b_conf == 0,
        "nearest session: {b_conf} confirmed, {b_prov} provisional"
    );

    let browser = Browser::launch(&chromium, &chromedriver).await;
    let base = server.url();
    browser.goto(&format!("{base}/")).await;

    // The sessions appear in the list, with the API's counts.
    browser
        .wait_for(
            "both sessions listed",
            &format!("return !!document.querySelector('[data-session-id=\"{a}\"]') && !!document.querySelector('[data-session-id=\"{b}\"]');"),
        )
        .await;
    // The landing page opens the newest session, and its link carries the name.
    browser
        .wait_for(
            "the newest session opened",
            &format!("return location.hash.includes('session={b}') && location.hash.includes('name=nearest-provisional');"),
        )
        .await;
    let (a_conf, a_prov) = api_counts(&c, &a).await;
    assert_eq!(a_prov, 0);
    let item =
        |id: &str, field: &str| format!("[data-session-id=\"{id}\"] [data-field=\"{field}\"]");
    browser
        .assert_text(&item(&a, "landmarks"), &a_conf.to_string())
        .await;
    browser
        .assert_text(&item(&b, "provisional"), &b_prov.to_string())
        .await;
    browser.assert_text(&item(&a, "steps"), "150").await;
    assert!(browser
        .text(&format!("[data-session-id=\"{a}\"] .name"))
        .await
        .contains("loop-known"));

    // A bookmarked link whose session was replaced follows the newest one of its name.
    browser
        .goto(&format!(
            "{base}/#session=00000000-0000-4000-8000-000000000000&name=loop-known"
        ))
        .await;
    browser
        .wait_for(
            "the link followed its name",
            &format!("return location.hash.includes('session={a}');"),
        )
        .await;

    // Choosing one shows its map: the count shown is the API's.
    browser.open_session(&a).await;
    browser
        .wait_for("session A drawn at seq 150", &shows(&a, a_conf, 0, 150))
        .await;
    browser
        .assert_text("[data-testid=landmark-count]", &a_conf.to_string())
        .await;
    let d = browser.debug().await;
    assert_eq!(d["transport"], "sse", "live over SSE: {d}");
    assert_eq!(d["trajectoryPoints"], 151, "initial pose + 150 steps: {d}");
    assert_no_page_errors(&d);

    // The 95 % pose ellipse is the API covariance's xy block, semi-axes √(5.991 λ).
    let pose = c.get_pose(&a).await.unwrap();
    let (p00, p01, p11) = (
        pose.covariance[0][0],
        pose.covariance[0][1],
        pose.covariance[1][1],
    );
    let (mid, rad) = (
        0.5 * (p00 + p11),
        (0.25 * (p00 - p11).powi(2) + p01 * p01).sqrt(),
    );
    let major = (5.991464547107979 * (mid + rad)).sqrt();
    let minor = (5.991464547107979 * (mid - rad).max(0.0)).sqrt();
    let shown = (
        d["poseEllipse"]["major"].as_f64().unwrap(),
        d["poseEllipse"]["minor"].as_f64().unwrap(),
    );
    assert!(
        (shown.0 - major).abs() <= 1e-9 * major.max(1e-12)
            && (shown.1 - minor).abs() <= 1e-6 * major,
        "pose ellipse {shown:?} vs ({major}, {minor})"
    );

    // Posting a new batch updates the drawing: new frames, the new seq, more landmarks.
    let frames0 = d["frames"].as_u64().unwrap();
    post(&c, &a, &wire_steps(&run, 150..300, true)).await;
    let (a_conf2, _) = api_counts(&c, &a).await;
    assert!(
        a_conf2 > a_conf,
        "the second batch should discover landmarks ({a_conf} → {a_conf2})"
    );
    browser
        .wait_for("session A redrawn at seq 300", &shows(&a, a_conf2, 0, 300))
        .await;
    let d = browser.debug().await;
    assert!(d["frames"].as_u64().unwrap() > frames0, "no new frame: {d}");
    assert_eq!(d["trajectoryPoints"], 301, "{d}");
    assert!(
        d["rays"].as_u64().unwrap() >= 1,
        "the last update's sightings are drawn as rays: {d}"
    );
    browser.assert_text("[data-testid=seq]", "300").await;

    // The polling fallback (as when SSE is unavailable) follows the rest of the lap.
    browser.goto(&format!("{base}/?poll#session={a}")).await;
    browser
        .wait_for("polling page shows A", &shows(&a, a_conf2, 0, 300))
        .await;
    assert_eq!(browser.debug().await["transport"], "poll");
    let mid = 450;
    post(&c, &a, &wire_steps(&run, 300..mid, true)).await;
    let (a_conf_mid, _) = api_counts(&c, &a).await;
    browser
        .wait_for(
            "polling page follows",
            &shows(&a, a_conf_mid, 0, mid as u64),
        )
        .await;
    let d = browser.debug().await;
    assert_eq!(d["trajectoryPoints"].as_u64(), Some(mid as u64 + 1), "{d}");
    assert_no_page_errors(&d);
    // Confirmed landmarks are drawn in the confirmed colour (cyan: blue over red).
    let m = c.get_map(&a).await.unwrap();
    let l = &m.landmarks[0];
    let px = browser
        .js(&format!("return slamdDebug.pixelAt({}, {});", l.x, l.y))
        .await;
    assert!(
        px[2].as_u64() > px[0].as_u64(),
        "confirmed landmark pixel {px}"
    );

    // Live over SSE again, the robot closes its loop in small batches, as a robot would post.
    browser.goto(&format!("{base}/#session={a}")).await;
    browser
        .wait_for(
            "A over SSE",
            &format!("return slamdDebug.transport === 'sse' && slamdDebug.lastSeq === {mid};"),
        )
        .await;
    // Map reads' answers are held back so that events keep arriving while one is in flight (as
    // on a slow link): a read older than the events applied must not put its landmarks (and no
    // rays) over theirs.
    browser
        .js("const f = (window.slamdFetch = window.fetch); window.fetch = async (u, o) => { const res = await f(u, o); \
             if (String(u).includes('/map')) await new Promise((r) => setTimeout(r, 250)); \
             return res; }; return true;")
        .await;
    let before_closure = n_steps as u64 - 70;
    let mut shot = false;
    let all = wire_steps(&run, mid..n_steps, true);
    for chunk in all.chunks(10) {
        post(&c, &a, chunk).await;
        tokio::time::sleep(Duration::from_millis(40)).await;
        let seq = chunk.last().and_then(|st| st.seq).unwrap_or(0);
        if !shot && seq >= before_closure {
            let (n, _) = api_counts(&c, &a).await;
            browser
                .wait_for("live page before the loop closes", &shows(&a, n, 0, seq))
                .await;
            browser.screenshot("dashboard-open-loop.png").await;
            shot = true;
        }
    }
    let (a_conf3, _) = api_counts(&c, &a).await;
    browser
        .wait_for(
            "live page follows the loop closure",
            &shows(&a, a_conf3, 0, n_steps as u64),
        )
        .await;
    // The events' map is the final one; the page still reads it (and the pose's covariance)
    // once more, held back as the others were.
    let m = c.get_map(&a).await.unwrap();
    browser
        .wait_for(
            "the final map read applied",
            &format!("return slamdDebug.mapVersion === {};", m.version),
        )
        .await;
    browser
        .js("window.fetch = window.slamdFetch || window.fetch; return true;")
        .await;
    // The pose read can bring the last seq before the event with the last sightings is drawn
    // (seen once under a loaded full test run): wait for the rays rather than read them once.
    browser
        .wait_for(
            "the last update's sightings drawn as rays",
            "return slamdDebug.rays >= 1;",
        )
        .await;
    let d = browser.debug().await;
    assert_eq!(
        d["trajectoryPoints"].as_u64(),
        Some(n_steps as u64 + 1),
        "{d}"
    );
    assert!(d["rays"].as_u64().unwrap() >= 1, "{d}");
    assert!(
        d["staleReads"].as_u64().unwrap() >= 1,
        "no map read was stale: {d}"
    );
    // What the page holds is the final map, landmark for landmark.
    let held = browser.js("return slamdDebug.heldObservations();").await;
    for l in &m.landmarks {
        assert_eq!(
            held[l.id.as_str()].as_u64(),
            Some(l.observations),
            "landmark {} held by the page: {held}",
            l.id
        );
    }
    assert_eq!(held.as_object().map(|o| o.len()), Some(m.landmarks.len()));
    browser.screenshot("dashboard.png").await;

    // Pan (drag) and zoom (wheel) move the view; auto-fit brings the whole map back.
    let p0 = browser.js("return slamdDebug.project(0, 0);").await;
    let scale0 = d["scale"].as_f64().unwrap();
    browser
        .drag_and_wheel("[data-testid=map-canvas]", 120, 60, 0)
        .await;
    let p1 = browser
        .wait_for(
            "panned",
            "return slamdDebug.auto === false && slamdDebug.project(0, 0);",
        )
        .await;
    let moved = (
        p1[0].as_f64().unwrap() - p0[0].as_f64().unwrap(),
        p1[1].as_f64().unwrap() - p0[1].as_f64().unwrap(),
    );
    assert!(
        (moved.0 - 120.0).abs() < 3.0 && (moved.1 - 60.0).abs() < 3.0,
        "drag by (120, 60) moved the map by {moved:?}"
    );
    browser
        .drag_and_wheel("[data-testid=map-canvas]", 0, 0, -240)
        .await;
    browser
        .wait_for(
            "zoomed in",
            &format!("return slamdDebug.scale > {scale0} * 1.3;"),
        )
        .await;
    browser.click("[data-testid=fit]").await;
    browser
        .wait_for("auto-fit again", &format!("return slamdDebug.auto === true && Math.abs(slamdDebug.scale - {scale0}) < 1e-6 * {scale0} && slamdDebug.drawnLandmarks === {a_conf3};"))
        .await;

    // Back to SSE; the provisional landmarks of the nearest session are drawn differently.
    browser.goto(&format!("{base}/#session={b}")).await;
    browser
        .wait_for("session B drawn", &shows(&b, b_prov, b_prov, 2))
        .await;
    let d = browser.debug().await;
    assert!(d["drawnProvisional"].as_u64().unwrap() >= 1, "{d}");
    assert_ne!(d["styles"]["provisional"], d["styles"]["confirmed"]);
    let m = c.get_map(&b).await.unwrap();
    let l = m
        .landmarks
        .iter()
        .find(|l| l.status == LandmarkStatusDto::Provisional)
        .unwrap();
    let px = browser
        .js(&format!("return slamdDebug.pixelAt({}, {});", l.x, l.y))
        .await;
    let (r, g, bl) = (
        px[0].as_u64().unwrap(),
        px[1].as_u64().unwrap(),
        px[2].as_u64().unwrap(),
    );
    assert!(
        r > 180 && r > g && g > bl,
        "provisional landmark pixel should be orange, got {px}"
    );
    browser.screenshot("dashboard-provisional.png").await;

    // The fleet view: every session side by side.
    browser.click("[data-testid=mode-fleet]").await;
    browser
        .wait_for(
            "two fleet tiles drawn",
            &format!(
                "const f = slamdDebug.fleet; return f.length === 2 && document.querySelectorAll('[data-testid=fleet-tile] canvas').length === 2
                   && f.some(t => t.id === '{a}' && t.drawnLandmarks === {a_conf3})
                   && f.some(t => t.id === '{b}' && t.drawnProvisional === {b_prov});"
            ),
        )
        .await;
    browser.screenshot("dashboard-fleet.png").await;
    // Ticking one session narrows the fleet to it.
    browser
        .click(&format!("[data-session-id=\"{b}\"] input[type=checkbox]"))
        .await;
    browser
        .wait_for(
            "fleet narrowed to B",
            &format!("const f = slamdDebug.fleet; return f.length === 1 && f[0].id === '{b}' && document.querySelectorAll('[data-testid=fleet-tile]').length === 1;"),
        )
        .await;

    // 1000 landmarks: still drawn completely, and fast.
    let big = c
        .create_session(&SessionSpecDto {
            name: Some("thousand".into()),
            ..Default::default()
        })
        .await
        .expect("create")
        .id;
    let sightings: Vec<ObservationDto> = (0..1000)
        .map(|k| ObservationDto {
            range: 2.0 + 1.45 * (k as f64).sqrt(),
            bearing: slamd::slam::wrap_angle(k as f64 * 2.399963229728653),
            landmark: Some(format!("T{k}")),
            signature: None,
            robot: None,
        })
        .collect();
    let steps = [
        StepDto {
            seq: Some(1),
            observations: sightings,
            ..Default::default()
        },
        StepDto {
            seq: Some(2),
            control: Some(ControlDto {
                v: Some(1.0),
                w: Some(0.1),
                dt: Some(1.0),
                ..Default::default()
            }),
            ..Default::default()
        },
    ];
    post(&c, &big, &steps).await;
    assert_eq!(api_counts(&c, &big).await, (1000, 0));
    browser.open_session(&big).await;
    browser
        .wait_for("1000 landmarks drawn", &shows(&big, 1000, 0, 2))
        .await;
    // The best of five rounds of ten rasterised redraws: the page's own cost, not the noise
    // of a shared machine. About 12 ms on an idle core with software rendering; the bound
    // only catches a pathological slowdown (the machine may be busy with other work).
    let ms = browser
        .js("return Math.min(...[0, 1, 2, 3, 4].map(() => slamdDebug.benchmark(10)));")
        .await
        .as_f64()
        .unwrap();
    eprintln!("a full redraw of 1000 landmarks with ellipses takes {ms:.2} ms");
    assert!(ms < 250.0, "1000 landmarks take {ms:.1} ms per frame");
    browser.screenshot("dashboard-1000.png").await;

    // A multi-robot session: every robot drawn, in its own colour, with its own trajectory.
    let fleet_cfg = SessionSpecDto {
        name: Some("fleet".into()),
        robots: Some(
            ["r1", "r2", "r3"]
                .iter()
                .enumerate()
                .map(|(k, n)| slamd::http::robots::RobotSpecDto {
                    name: n.to_string(),
                    initial_pose: Some(PoseDto {
                        x: 0.0,
                        y: 3.0 * k as f64,
                        theta: 0.0,
                    }),
                    ..Default::default()
                })
                .collect(),
        ),
        ..Default::default()
    };
    let fleet = c.create_session(&fleet_cfg).await.expect("create").id;
    for k in 0..12u64 {
        for name in ["r1", "r2", "r3"] {
            let req = slamd::http::robots::RobotStepsRequest {
                steps: vec![slamd::http::dto::StepDto {
                    seq: Some(k + 1),
                    stamp: Some(k as f64),
                    control: Some(ControlDto {
                        v: Some(1.0),
                        w: Some(0.05),
                        dt: Some(1.0),
                        ..Default::default()
                    }),
                    observations: vec![slamd::http::dto::ObservationDto {
                        range: 4.0,
                        bearing: 0.5,
                        landmark: Some(format!("{name}-{}", k / 4)),
                        ..Default::default()
                    }],
                }],
                flush: false,
            };
            c.post_robot_steps(&fleet, name, &req)
                .await
                .expect("robot steps");
        }
    }
    browser.open_session(&fleet).await;
    let drawn = browser
        .wait_for(
            "three robots drawn with their trajectories",
            &format!(
                "const r = slamdDebug.robotsDrawn; return slamdDebug.session === '{fleet}' && r.length === 3
                   && r.every((x) => x.points === 13) && new Set(r.map((x) => x.colour)).size === 3 && r;"
            ),
        )
        .await;
    let names: Vec<&str> = drawn
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["r1", "r2", "r3"]);
    browser.screenshot("dashboard-robots.png").await;

    // Back to A's map, live; then the server restarts (sessions live in memory, so A is gone
    // and a new robot appears): the page notices both by itself, without a reload.
    browser.open_session(&a).await;
    browser.wait_for("A live again", &format!("return slamdDebug.session === '{a}' && slamdDebug.transport === 'sse' && slamdDebug.drawnLandmarks === {a_conf3};")).await;
    server.stop().await;
    browser
        .wait_for("server seen down", "return slamdDebug.serverOk === false;")
        .await;
    let server = start_server(addr).await;
    let c = client(&server);
    let new = c
        .create_session(&session_config(&sc, "after-restart", None))
        .await
        .expect("create")
        .id;
    post(&c, &new, &wire_steps(&run, 0..100, true)).await;
    let (n_conf, _) = api_counts(&c, &new).await;
    browser
        .wait_for(
            "list refreshed after the restart",
            &format!(
                "return slamdDebug.serverOk === true && !!document.querySelector('[data-session-id=\"{new}\"]')
                   && !document.querySelector('[data-session-id=\"{a}\"]') && slamdDebug.transport === 'gone';"
            ),
        )
        .await;
    // A robot that starts over under the same name (as the demo's robots do) is followed.
    let a2 = c
        .create_session(&session_config(&sc, "loop-known", None))
        .await
        .expect("create")
        .id;
    post(&c, &a2, &wire_steps(&run, 0..50, true)).await;
    let (a2_conf, _) = api_counts(&c, &a2).await;
    browser
        .wait_for("the successor of A followed", &shows(&a2, a2_conf, 0, 50))
        .await;
    assert!(browser
        .js("return location.hash;")
        .await
        .as_str()
        .unwrap()
        .contains(&a2));

    browser.open_session(&new).await;
    browser
        .wait_for("new session drawn", &shows(&new, n_conf, 0, 100))
        .await;
    browser
        .wait_for(
            "new session live over SSE",
            "return slamdDebug.transport === 'sse';",
        )
        .await;
    post(&c, &new, &wire_steps(&run, 100..200, true)).await;
    let (n_conf2, _) = api_counts(&c, &new).await;
    browser
        .wait_for("new session follows", &shows(&new, n_conf2, 0, 200))
        .await;
    let d = browser.debug().await;
    assert_no_page_errors(&d);

    browser.quit().await;
    server.stop().await;
}

const A_READ: &str = "a-read-0123456789abcdef";
const A_WRITE: &str = "a-write-0123456789abcdef";
const B_READ: &str = "b-read-0123456789abcdef";
const B_WRITE: &str = "b-write-0123456789abcdef";

/// JS: how many sessions the list shows.
const LISTED: &str = "return document.querySelectorAll('[data-session-id]').length;";

/// A server with a tokens file: the page asks for a token on the 401, shows only the token
/// owner's sessions, and follows them live over SSE, whose `EventSource` cannot send a header
/// (the token goes as `?access_token=`). A `#token=` link works too, and keeps the rest of its
/// fragment while the token leaves the address bar.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_with_tokens_in_headless_chromium() {
    let Some((chromium, chromedriver)) = browser_binaries() else {
        return;
    };
    let doc = json!({"tokens": [
        {"token": A_READ, "role": "read", "owner": "lab-a", "name": "wall display"},
        {"token": A_WRITE, "role": "write", "owner": "lab-a"},
        {"token": B_READ, "role": "read", "owner": "lab-b"},
        {"token": B_WRITE, "role": "write", "owner": "lab-b"},
    ]});
    let config = ServerConfig {
        tokens: Some(Arc::new(Tokens::parse(&doc.to_string()).expect("tokens"))),
        ..ServerConfig::default()
    };
    let server = start_server_with("127.0.0.1:0".parse().unwrap(), config).await;
    let base = server.url();
    let (ca, cb) = (
        client(&server).with_token(A_WRITE),
        client(&server).with_token(B_WRITE),
    );
    let sc = Scenario::loop_world(1);
    let run = sc.run();
    let a = ca
        .create_session(&session_config(&sc, "lab-a-loop", None))
        .await
        .expect("create A")
        .id;
    post(&ca, &a, &wire_steps(&run, 0..150, true)).await;
    let b = cb
        .create_session(&session_config(&sc, "lab-b-loop", None))
        .await
        .expect("create B")
        .id;
    post(&cb, &b, &wire_steps(&run, 0..60, true)).await;
    // Without a token the API refuses, so the page has nothing to show.
    let e = client(&server).list_sessions().await.expect_err("no token");
    assert_eq!(e.status(), Some(401), "{e}");

    let browser = Browser::launch(&chromium, &chromedriver).await;
    browser.goto(&format!("{base}/")).await;
    browser
        .wait_for(
            "the token form shown on the 401",
            "const f = document.getElementById('token-form'); return !!f && !f.hidden;",
        )
        .await;
    assert_eq!(
        browser.js(LISTED).await,
        0,
        "nothing listed without a token"
    );
    // It says why, rather than "server unreachable" or "no sessions yet".
    browser
        .wait_for(
            "the page says a token is needed",
            "return slamdDebug.authProblem === 'missing' && slamdDebug.serverOk === true
               && !document.getElementById('sessions-auth').hidden
               && document.getElementById('sessions-empty').hidden;",
        )
        .await;
    browser
        .assert_text("[data-testid=server-status] .text", "token needed")
        .await;

    // A person types lab-a's read token and submits it: the page reloads with it.
    browser.type_into("#token-input", A_READ).await;
    browser.click("#token-form button[type=submit]").await;
    browser
        .wait_for(
            "lab-a's session listed once the token is in",
            &format!(
                "return document.getElementById('token-form').hidden
                   && !!document.querySelector('[data-session-id=\"{a}\"]');"
            ),
        )
        .await;
    assert_eq!(
        browser.js(LISTED).await,
        1,
        "only lab-a's session is listed"
    );
    assert!(browser
        .js("return document.getElementById('sessions-auth').hidden && slamdDebug.authProblem === null;")
        .await
        .as_bool()
        .unwrap());
    browser.open_session(&a).await;
    let (n, _) = api_counts(&ca, &a).await;
    browser
        .wait_for("A drawn with the token", &shows(&a, n, 0, 150))
        .await;
    browser
        .wait_for("A live over SSE", "return slamdDebug.transport === 'sse';")
        .await;
    // A new batch reaches the page over the token-authenticated event stream.
    post(&ca, &a, &wire_steps(&run, 150..250, true)).await;
    let (n2, _) = api_counts(&ca, &a).await;
    browser
        .wait_for("A follows over SSE", &shows(&a, n2, 0, 250))
        .await;
    assert_eq!(browser.debug().await["transport"], "sse");
    // The token is kept for the tab, never in the address bar.
    let href = browser.js("return location.href;").await;
    assert!(!href.as_str().unwrap().contains(A_READ), "{href}");

    // A link with another owner's token and a session to show: both are honoured, and only
    // the token leaves the fragment.
    browser
        .goto(&format!("{base}/#token={B_READ}&session={b}"))
        .await;
    let (nb, _) = api_counts(&cb, &b).await;
    browser
        .wait_for("B drawn from a #token link", &shows(&b, nb, 0, 60))
        .await;
    let hash = browser.js("return location.hash;").await;
    let hash = hash.as_str().unwrap();
    assert!(
        !hash.contains("token"),
        "the token stays in the address bar: {hash}"
    );
    assert!(hash.contains(&b), "the session left the fragment: {hash}");
    assert_eq!(
        browser.js(LISTED).await,
        1,
        "only lab-b's session is listed"
    );
    assert!(browser
        .js(&format!(
            "return !document.querySelector('[data-session-id=\"{a}\"]');"
        ))
        .await
        .as_bool()
        .unwrap());
    let d = browser.debug().await;
    assert_no_page_errors(&d);

    // A token the server does not know brings the form back.
    browser
        .goto(&format!("{base}/#token=not-a-token-0123456789"))
        .await;
    browser
        .wait_for(
            "the form again for an unknown token",
            "return !document.getElementById('token-form').hidden
               && slamdDebug.authProblem === 'rejected';",
        )
        .await;
    assert_eq!(browser.js(LISTED).await, 0);
    browser
        .assert_text("[data-testid=server-status] .text", "token not accepted")
        .await;
    browser.screenshot("dashboard-token.png").await;

    browser.quit().await;
    server.stop().await;
}
