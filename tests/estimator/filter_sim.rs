//! The filter on simulated worlds: loop closure, consistency, and numerical health.

use nalgebra::{DMatrix, Matrix3};
use slamd::sim::{Run, Scenario};
use slamd::slam::*;

fn filter_for(run: &Run, mode: AssociationMode) -> EkfSlam {
    let config = run.config.filter_config(mode);
    let model = run.config.robot_model();
    EkfSlam::new(config, &[(model, run.initial, Matrix3::identity() * 1e-10)])
}

/// Trace of each landmark's 2×2 covariance, by id.
fn variances(f: &EkfSlam) -> Vec<(String, f64)> {
    (0..f.landmarks().len())
        .map(|s| {
            let c = f.landmark_covariance(s);
            (f.landmarks()[s].id.to_string(), c[(0, 0)] + c[(1, 1)])
        })
        .collect()
}

#[test]
fn loop_closure_shrinks_every_landmark_seen_along_the_way() {
    let scenario = Scenario {
        laps: 1.2,
        ..Scenario::loop_world(3)
    };
    let run = scenario.run();
    let mut f = filter_for(&run, AssociationMode::Known);
    let mut first_seen: std::collections::HashMap<String, usize> = Default::default();
    let mut last_seen: std::collections::HashMap<String, usize> = Default::default();
    let mut closure = None;
    for (i, st) in run.steps.iter().enumerate() {
        let obs = st.observations_known();
        // Loop closure: a landmark first seen early, unseen for over half the run, seen again.
        let closing = obs.iter().find_map(|o| {
            let id = o.landmark.as_ref().unwrap();
            let last = *last_seen.get(id)?;
            (first_seen[id] < run.len() / 8 && i - last > run.len() / 2).then(|| id.clone())
        });
        let before = variances(&f);
        f.step(0, Some(&st.control), &obs, &[]).unwrap();
        if let (Some(id), None) = (closing, &closure) {
            closure = Some((i, id, before, variances(&f)));
        }
        for o in &obs {
            let id = o.landmark.clone().unwrap();
            first_seen.entry(id.clone()).or_insert(i);
            last_seen.insert(id, i);
        }
    }
    let (step, id, before, after) = closure.expect("the run closes its loop");
    let mut shrink = Vec::new();
    for ((a, va), (b, vb)) in before.iter().zip(&after) {
        assert_eq!(a, b);
        // Every landmark, not just the one re-observed, loses variance through correlation.
        assert!(
            vb < va,
            "{a}: variance {va:e} -> {vb:e} at closure step {step} (on {id})"
        );
        shrink.push(1.0 - vb / va);
    }
    let mean = shrink.iter().sum::<f64>() / shrink.len() as f64;
    let min = shrink.iter().cloned().fold(f64::INFINITY, f64::min);
    eprintln!(
        "loop closure at step {step} on {id}: {} landmarks, variance shrink mean {:.1} %, min {:.2} %",
        shrink.len(),
        100.0 * mean,
        100.0 * min
    );
    assert!(shrink.len() >= 20);
    assert!(
        mean > 0.05,
        "the closure tightens the map noticeably: mean shrink {mean}"
    );
}

#[test]
fn pose_nees_is_consistent_over_monte_carlo_runs() {
    let runs = 30;
    let mut sum: Vec<f64> = Vec::new();
    for seed in 0..runs {
        let run = Scenario {
            world_seed: Some(7),
            ..Scenario::loop_world(1000 + seed)
        }
        .run();
        let mut f = filter_for(&run, AssociationMode::Known);
        sum.resize(run.len(), 0.0);
        for (i, st) in run.steps.iter().enumerate() {
            f.step(0, Some(&st.control), &st.observations_known(), &[])
                .unwrap();
            sum[i] += f.pose_nees(0, &run.truth[i]);
        }
    }
    // The average of `runs` NEES values of a 3-dof consistent estimator is χ²(3·runs)/runs.
    let k = 3 * runs as usize;
    let lo = chi2::quantile(0.025, k) / runs as f64;
    let hi = chi2::quantile(0.975, k) / runs as f64;
    let avg: Vec<f64> = sum.iter().map(|s| s / runs as f64).collect();
    let inside = avg.iter().filter(|&&a| a >= lo && a <= hi).count() as f64 / avg.len() as f64;
    let overall = avg.iter().sum::<f64>() / avg.len() as f64;
    eprintln!(
        "pose NEES over {runs} runs: band [{lo:.2}, {hi:.2}], {:.1} % of {} steps inside, mean {overall:.2}",
        100.0 * inside,
        avg.len()
    );
    assert!(
        inside >= 0.8,
        "only {:.1} % inside the band",
        100.0 * inside
    );
    assert!(overall > lo && overall < hi);
}

#[test]
fn covariance_stays_positive_definite_over_long_runs() {
    for (update, motion) in [
        (UpdateOrder::Sequential, MotionModel::Velocity),
        (UpdateOrder::Joint, MotionModel::Odometry),
    ] {
        let run = Scenario {
            laps: 3.0,
            motion,
            ..Scenario::loop_world(11)
        }
        .run();
        let mut cfg = run.config.filter_config(AssociationMode::Known);
        cfg.update = update;
        let mut f = EkfSlam::new(
            cfg.clone(),
            &[(run.config.robot_model(), run.initial, Matrix3::zeros())],
        );
        for (i, st) in run.steps.iter().enumerate() {
            f.step(0, Some(&st.control), &st.observations_known(), &[])
                .unwrap();
            if i % 50 == 0 || i + 1 == run.len() {
                let p: DMatrix<f64> = f.state().to_matrix();
                assert!(
                    p.clone().cholesky().is_some(),
                    "P not positive definite at step {i}"
                );
                assert_eq!(p, p.transpose());
            }
        }
        assert_eq!(f.landmarks().len(), run.world.landmarks.len());
        // The map ends close to the truth: a few centimetres on this world.
        let mut se = 0.0;
        for (slot, lm) in f.landmarks().iter().enumerate() {
            let t = run.world.get(&lm.id).unwrap();
            se += (f.landmark_position(slot) - t.position()).norm_squared();
        }
        let rmse = (se / f.landmarks().len() as f64).sqrt();
        eprintln!("{update:?}/{motion:?}: 3-lap map RMSE {rmse:.3} m");
        assert!(rmse < 0.5, "map RMSE {rmse}");
    }
}

#[test]
fn sequential_and_joint_agree_closely_on_a_run() {
    let run = Scenario::loop_world(5).run();
    let mut fs = filter_for(&run, AssociationMode::Known);
    let mut fj = filter_for(&run, AssociationMode::Known);
    fj.set_update_order(UpdateOrder::Joint);
    for st in &run.steps {
        let obs = st.observations_known();
        fs.step(0, Some(&st.control), &obs, &[]).unwrap();
        fj.step(0, Some(&st.control), &obs, &[]).unwrap();
    }
    // Different linearisation points, same information: poses agree to a few millimetres.
    let (a, b) = (fs.robot_pose(0), fj.robot_pose(0));
    assert!((a.x - b.x).hypot(a.y - b.y) < 0.01, "{a:?} vs {b:?}");
}

/// On the chapter's provisional list (a tentative feature is in the state from its first
/// sighting, so it is created at a `provisional` outcome and may leave the map again).
#[test]
fn stats_count_every_outcome_once() {
    let run = Scenario::loop_with_clutter(4).run();
    let mut config = run.config.filter_config(AssociationMode::Nearest);
    config.landmarks.initiation = slamd::slam::Initiation::Provisional;
    config.landmarks.confirm_after = slamd::slam::LandmarkPolicy::default_confirm_after(
        AssociationMode::Nearest,
        slamd::slam::Initiation::Provisional,
    );
    let mut f = EkfSlam::new(
        config,
        &[(
            run.config.robot_model(),
            run.initial,
            Matrix3::identity() * 1e-10,
        )],
    );
    let mut tally = std::collections::HashMap::<SightingStatus, u64>::new();
    for st in &run.steps {
        let rep = f
            .step(0, Some(&st.control), &st.observations_unknown(), &[])
            .unwrap();
        for o in rep.outcomes {
            *tally.entry(o.status).or_default() += 1;
        }
    }
    let s = f.stats();
    let get = |k| tally.get(&k).copied().unwrap_or(0);
    assert_eq!(s.created, get(SightingStatus::Created));
    assert_eq!(
        s.created as usize,
        f.landmarks().len(),
        "no pruning: every creation is in the map"
    );
    assert_eq!(s.updates, get(SightingStatus::Updated));
    assert_eq!(s.provisional, get(SightingStatus::Provisional));
    assert_eq!(s.ambiguous, get(SightingStatus::Ambiguous));
    assert_eq!(s.rejected, get(SightingStatus::Rejected));
}
