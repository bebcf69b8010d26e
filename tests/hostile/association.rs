//! Item 5: the association work budget. One step of many sightings, all inside each other's
//! gates, once took JCBB minutes (K = 40: 14 s, K = 200: over 3 minutes), and since the batch
//! is journaled before it is applied, every restart replayed those minutes before listening.
//! Now each step's association does a bounded amount of work, counted in operations, and the
//! sightings it cannot decide are `ambiguous` with reason `association_budget`.

use std::time::{Duration, Instant};

use slamd::http::dto::*;

use crate::bin::*;
use crate::support::{assert_same_state, diag, test_motion, test_sensor, TempDir};

/// Sightings in one step: far more than JCBB's joint search can pair within the budget.
const K: usize = 300;

/// `K` unnamed sightings on a grid 5 mm apart, 3 m ahead: with 5 cm and 0.01 rad of sensor
/// noise every one lies inside the match gate of every landmark the first step creates.
fn crowd() -> Vec<ObservationDto> {
    (0..K)
        .map(|k| ObservationDto {
            range: 3.0 + 0.005 * (k / 20) as f64,
            bearing: 0.005 / 3.0 * ((k % 20) as f64 - 10.0),
            landmark: None,
            signature: None,
            robot: None,
        })
        .collect()
}

fn session(mode: AssociationModeDto) -> SessionSpecDto {
    SessionSpecDto {
        name: Some(format!("crowd-{mode:?}")),
        initial_covariance: Some(diag(1e-6, 1e-6, 1e-7)),
        motion: Some(test_motion()),
        sensor: Some(test_sensor()),
        association: Some(AssociationConfigDto {
            mode: Some(mode),
            ..Default::default()
        }),
        // Every new sighting joins the map at once.
        landmarks: Some(LandmarkPolicyDto {
            confirm_after: Some(1),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn step(seq: u64) -> StepDto {
    StepDto {
        seq: Some(seq),
        stamp: None,
        control: None,
        observations: crowd(),
    }
}

/// The value of an unlabelled counter in a `/metrics` exposition.
fn counter(metrics: &str, name: &str) -> u64 {
    metrics
        .lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or_else(|| panic!("{name} missing from /metrics:\n{metrics}"))
}

/// One session's crowd: the first step creates `K` landmarks, the second sees them all again.
/// Returns the second step's results, checked: every sighting updated its own landmark or is
/// `ambiguous` for the budget; nothing was created and nothing matched wrongly.
async fn crowd_step(s: &Slamd, id: &str) -> Vec<SightingResultDto> {
    let first = s
        .client
        .post_steps(id, &[step(1)])
        .await
        .expect("first step");
    let names: Vec<slamd::slam::LandmarkId> = first.steps[0]
        .observations
        .iter()
        .map(|o| {
            assert_eq!(o.status, SightingStatusDto::Created, "{o:?}");
            o.landmark.clone().expect("created landmark's name")
        })
        .collect();
    let t0 = Instant::now();
    let second = s
        .client
        .post_steps(id, &[step(2)])
        .await
        .expect("second step");
    // The old search took minutes for K = 200; the budget is milliseconds in release. The
    // bound is for a debug binary on a loaded 2-core machine.
    assert!(
        t0.elapsed() < Duration::from_secs(20),
        "a step of {K} crowded sightings took {:?}",
        t0.elapsed()
    );
    let results = second.steps[0].observations.clone();
    for (k, o) in results.iter().enumerate() {
        match o.status {
            SightingStatusDto::Updated => {
                assert_eq!(o.landmark.as_ref(), Some(&names[k]), "sighting {k}: {o:?}")
            }
            SightingStatusDto::Ambiguous => {
                assert_eq!(o.reason, Some(RejectReasonDto::AssociationBudget), "{o:?}");
                assert_eq!(o.landmark, None);
            }
            _ => panic!("sighting {k}: {o:?}"),
        }
    }
    results
}

fn over_budget(results: &[SightingResultDto]) -> u64 {
    results
        .iter()
        .filter(|o| o.reason == Some(RejectReasonDto::AssociationBudget))
        .count() as u64
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crowded_step_is_associated_within_its_budget_and_replays_the_same() {
    let dir = TempDir::new("hostile-association");
    let s = Slamd::start(&dir, &[]).await;
    let jcbb = s
        .client
        .create_session(&session(AssociationModeDto::Jcbb))
        .await
        .expect("jcbb session")
        .id;
    let nearest = s
        .client
        .create_session(&session(AssociationModeDto::Nearest))
        .await
        .expect("nearest session")
        .id;

    // JCBB pairs a prefix of the crowd jointly, each sighting with its own landmark, and
    // leaves the rest to the budget's answer.
    let j = crowd_step(&s, &jcbb).await;
    let j_over = over_budget(&j);
    assert!(
        j_over > 0 && j_over < K as u64,
        "jcbb: {j_over} of {K} over budget"
    );
    // Nearest: all K sightings compete for the same K landmarks, one assignment far too
    // large for the budget; none is guessed.
    let n = crowd_step(&s, &nearest).await;
    assert_eq!(over_budget(&n), K as u64, "nearest");

    let metrics = s.client.metrics().await.expect("metrics");
    assert_eq!(
        counter(&metrics, "slamd_sightings_over_budget_total"),
        j_over + K as u64
    );

    // The batches were journaled; a restart replays them and must decide exactly as before.
    let before_j = s.client.get_state(&jcbb, None).await.expect("state");
    let before_n = s.client.get_state(&nearest, None).await.expect("state");
    s.kill();
    let t0 = Instant::now();
    let s = Slamd::start(&dir, &[]).await;
    assert!(
        t0.elapsed() < Duration::from_secs(30),
        "replaying took {:?}",
        t0.elapsed()
    );
    let after_j = s.client.get_state(&jcbb, None).await.expect("state");
    let after_n = s.client.get_state(&nearest, None).await.expect("state");
    assert_same_state(&before_j, &after_j, "jcbb after replay");
    assert_same_state(&before_n, &after_n, "nearest after replay");
}
