//! `slamd demo` end to end: the real server on a free port, simulated robots posting over
//! HTTP, and the sessions and maps they produce read back through the public API.

use std::collections::BTreeMap;
use std::time::Duration;

use slamd::client::SlamClient;
use slamd::demo::{run, DemoOptions};
use slamd::http::dto::{AssociationModeDto, LandmarkStatusDto};
use slamd::sim::Scenario;
use slamd::slam::AssociationMode;
use tokio::net::TcpListener;

/// Three robots for ~3 s at 10× real time: every session exists under its name, is
/// configured exactly as its scenario, has applied steps and has confirmed landmarks on its
/// map; then the demo stops by itself at `duration`, cleanly, and the server is gone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_robots_create_sessions_whose_maps_fill_then_it_stops_cleanly() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let options = DemoOptions {
        robots: 3,
        speed: 10.0,
        duration: Some(Duration::from_secs(4)),
        status_every: Duration::from_secs(1),
        ..DemoOptions::default()
    };
    let demo = tokio::spawn(run(listener, options, std::future::pending()));
    tokio::time::sleep(Duration::from_secs(3)).await;

    let c = SlamClient::new(format!("http://{addr}"));
    let list = c.list_sessions().await.expect("the demo serves the API");
    let by_name: BTreeMap<String, _> = list
        .sessions
        .iter()
        .map(|s| (s.name.clone().unwrap_or_default(), s.clone()))
        .collect();
    let names: Vec<&str> = by_name.keys().map(String::as_str).collect();
    assert_eq!(names, ["demo-clusters", "demo-clutter", "demo-loop"]);
    for (name, s) in &by_name {
        assert!(
            s.steps >= 50,
            "{name}: only {} steps in 3 s at 10×",
            s.steps
        );
        let map = c.get_map(&s.id).await.unwrap();
        let confirmed = map
            .landmarks
            .iter()
            .filter(|l| l.status == LandmarkStatusDto::Confirmed)
            .count();
        assert!(confirmed > 0, "{name}: no confirmed landmark on the map");
        assert!(
            confirmed >= s.landmarks,
            "{name}: the map only grows between reads"
        );
    }

    // Each session runs its scenario's exact filter configuration, in its association mode.
    let expect = [
        (
            "demo-loop",
            Scenario::loop_world(0),
            AssociationMode::Known,
            AssociationModeDto::Known,
        ),
        (
            "demo-clutter",
            Scenario::loop_with_clutter(1000),
            AssociationMode::Nearest,
            AssociationModeDto::Nearest,
        ),
        (
            "demo-clusters",
            Scenario::dense_clusters(2000),
            AssociationMode::Jcbb,
            AssociationModeDto::Jcbb,
        ),
    ];
    for (name, scenario, mode, wire_mode) in expect {
        let info = c.get_session(&by_name[name].id).await.unwrap();
        assert_eq!(
            info.config.association.and_then(|a| a.mode),
            Some(wire_mode),
            "{name}"
        );
        let spec = info.config.to_spec().unwrap();
        assert_eq!(spec.filter, scenario.filter_config(mode), "{name}");
        assert_eq!(spec.initial_pose, scenario.run().initial, "{name}");
    }

    let summary = tokio::time::timeout(Duration::from_secs(10), demo)
        .await
        .expect("the demo stops at its duration")
        .unwrap()
        .expect("the demo ends without error");
    assert_eq!(summary.addr, addr);
    assert_eq!(summary.errors, 0);
    assert_eq!(summary.sessions_created, 3);
    assert!(summary.steps >= 150 && summary.batches > 0, "{summary:?}");
    assert!(c.health().await.is_err(), "the server is shut down");
}

/// The demo also ends when its shutdown future completes (Ctrl-C in `slamd demo`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demo_stops_on_its_shutdown_future() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let options = DemoOptions {
        robots: 1,
        ..DemoOptions::default()
    };
    let stop = tokio::time::sleep(Duration::from_millis(700));
    let summary = tokio::time::timeout(Duration::from_secs(10), run(listener, options, stop))
        .await
        .expect("the demo stops on its shutdown future")
        .unwrap();
    assert_eq!(summary.sessions_created, 1);
    assert_eq!(summary.errors, 0);
}

/// Options out of their domain are refused before anything is served.
#[tokio::test]
async fn demo_refuses_bad_options() {
    for options in [
        DemoOptions {
            robots: 0,
            ..DemoOptions::default()
        },
        DemoOptions {
            speed: -1.0,
            ..DemoOptions::default()
        },
    ] {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let r = run(listener, options, std::future::pending()).await;
        assert!(
            matches!(r, Err(slamd::demo::DemoError::Invalid(_))),
            "{r:?}"
        );
    }
}
