use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use slamd::sim::random_worlds::{score_map, MapLandmark, WorldSpec};
use slamd::slam::{AssociationMode, EkfSlam};
fn rmse(seed: u64, drop: f64) -> f64 {
    let spec = WorldSpec::default();
    let scenario = spec.scenario(seed);
    let run = scenario.run();
    let cfg = scenario.filter_config(AssociationMode::Known);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed * 7919 + 1);
    let mut f = EkfSlam::new(
        cfg,
        &[(
            run.config.robot_model(),
            run.initial,
            spec.start_covariance(),
        )],
    );
    for st in &run.steps {
        let mut obs = st.observations(true, false);
        obs.retain(|_| rng.gen::<f64>() >= drop);
        f.step(0, Some(&st.control), &obs, &[]).unwrap();
    }
    let tent = f.tentative_slots();
    let lms: Vec<MapLandmark> = (0..f.landmarks().len())
        .filter(|&s| !tent[s])
        .map(|slot| MapLandmark {
            position: f.landmark_position(slot),
            slot,
        })
        .collect();
    score_map(
        &run.world,
        &lms,
        Default::default(),
        |s, t: &Vector2<f64>| f.landmark_nees(s, t),
    )
    .rmse_raw
}
fn main() {
    for drop in [0.01, 0.03, 0.05, 0.10] {
        let mut over = 0;
        let mut ratios = Vec::new();
        for seed in 1..=100 {
            let r = rmse(seed, drop) / rmse(seed, 0.0);
            if r > 1.25 {
                over += 1;
            }
            ratios.push(r);
        }
        ratios.sort_by(f64::total_cmp);
        println!(
            "drop {drop}: ratio > 1.25 in {over} of 100; median {:.2} p90 {:.2}",
            ratios[49], ratios[89]
        );
    }
}
