//! Unknown correspondences on simulated worlds, scored against ground truth over many seeds.

use slamd::sim::eval::{score, Score};
use slamd::sim::Scenario;
use slamd::slam::{AssociationMode, FilterConfig, Initiation, LandmarkPolicy};

struct Totals {
    matched: u64,
    wrong: u64,
    wrong_majority: u64,
    landmarks: usize,
    spurious: usize,
    missed: usize,
    map_rmse: f64,
    pose_rmse: f64,
    runs: usize,
}

impl Totals {
    fn new() -> Self {
        Totals {
            matched: 0,
            wrong: 0,
            wrong_majority: 0,
            landmarks: 0,
            spurious: 0,
            missed: 0,
            map_rmse: 0.0,
            pose_rmse: 0.0,
            runs: 0,
        }
    }
    fn add(&mut self, s: &Score) {
        self.matched += s.matched;
        self.wrong += s.wrong;
        self.wrong_majority += s.wrong_majority;
        self.landmarks += s.landmarks;
        self.spurious += s.spurious;
        self.missed += s.missed;
        self.map_rmse += s.map_rmse;
        self.pose_rmse += s.pose_rmse;
        self.runs += 1;
    }
    fn error_rate(&self) -> f64 {
        self.wrong as f64 / self.matched.max(1) as f64
    }
    fn majority_error_rate(&self) -> f64 {
        self.wrong_majority as f64 / self.matched.max(1) as f64
    }
    fn spurious_rate(&self) -> f64 {
        self.spurious as f64 / self.landmarks.max(1) as f64
    }
    fn map(&self) -> f64 {
        self.map_rmse / self.runs as f64
    }
    fn pose(&self) -> f64 {
        self.pose_rmse / self.runs as f64
    }
}

/// The session defaults (tentative initiation where correspondences are unknown).
fn defaults(_: AssociationMode, c: FilterConfig) -> FilterConfig {
    c
}

/// The chapter's provisional list instead.
fn provisional(mode: AssociationMode, mut c: FilterConfig) -> FilterConfig {
    c.landmarks.initiation = Initiation::Provisional;
    c.landmarks.confirm_after =
        LandmarkPolicy::default_confirm_after(mode, Initiation::Provisional);
    c
}

fn evaluate(
    make: fn(u64) -> Scenario,
    seeds: u64,
    configure: fn(AssociationMode, FilterConfig) -> FilterConfig,
) -> [Totals; 3] {
    let mut t = [Totals::new(), Totals::new(), Totals::new()];
    for seed in 0..seeds {
        let run = make(seed).run();
        for (k, mode) in [
            AssociationMode::Known,
            AssociationMode::Nearest,
            AssociationMode::Jcbb,
        ]
        .into_iter()
        .enumerate()
        {
            t[k].add(&score(
                &run,
                configure(mode, run.config.filter_config(mode)),
                3,
            ));
        }
    }
    for (name, x) in ["known", "nearest", "jcbb"].iter().zip(&t) {
        eprintln!(
            "{name:>8}: assoc error {:.3} % ({} / {}; by majority {:.3} %), spurious {:.2} % ({} / {}), missed {}, aligned map RMSE {:.3} m, aligned pose RMSE {:.3} m",
            100.0 * x.error_rate(), x.wrong, x.matched, 100.0 * x.majority_error_rate(), 100.0 * x.spurious_rate(), x.spurious, x.landmarks, x.missed, x.map(), x.pose()
        );
    }
    t
}

#[test]
fn loop_with_clutter_meets_the_association_targets() {
    let [known, nearest, jcbb] = evaluate(Scenario::loop_with_clutter, 20, defaults);
    assert_eq!(known.wrong, 0);
    for (name, t) in [("nearest", &nearest), ("jcbb", &jcbb)] {
        assert!(
            t.error_rate() < 0.01,
            "{name}: association error {}",
            t.error_rate()
        );
        assert!(
            t.spurious_rate() < 0.02,
            "{name}: spurious {}",
            t.spurious_rate()
        );
        assert!(
            t.map() <= 1.25 * known.map(),
            "{name}: map RMSE {} vs known {}",
            t.map(),
            known.map()
        );
        assert!(t.missed <= t.runs, "{name}: missed {}", t.missed);
    }
}

/// On the provisional list, where the association alone decides what a cluster's sightings
/// become (with tentative initiation both modes do better and come within 6 % of each other:
/// 3.2 % and 3.0 % association errors, map RMSE 0.079 and 0.086 m, against 5.7 % and 4.5 %,
/// 0.165 and 0.134 m here; checked below).
#[test]
fn jcbb_beats_nearest_on_dense_clusters() {
    let [known, nearest, jcbb] = evaluate(Scenario::dense_clusters, 20, provisional);
    assert_eq!(known.wrong, 0);
    // Measurably better: lower on both error measures and on the map.
    assert!(
        jcbb.error_rate() < 0.9 * nearest.error_rate(),
        "jcbb {} vs nearest {}",
        jcbb.error_rate(),
        nearest.error_rate()
    );
    assert!(jcbb.majority_error_rate() < nearest.majority_error_rate());
    assert!(
        jcbb.map() < nearest.map(),
        "map: jcbb {} vs nearest {}",
        jcbb.map(),
        nearest.map()
    );
    let [_, tentative_nearest, tentative_jcbb] = evaluate(Scenario::dense_clusters, 20, defaults);
    for (t, p) in [(&tentative_nearest, &nearest), (&tentative_jcbb, &jcbb)] {
        assert!(t.error_rate() < p.error_rate() && t.map() < p.map());
    }
}
