use super::assignment::{assign, hungarian};
use super::gating::{innovation, Candidate};
use super::jcbb::{joint_rows, Jcbb, JointRow};
use super::*;
use crate::slam::config::SignatureMode;
use crate::slam::config::{AssociationConfig, FilterConfig, LandmarkPolicy};
use crate::slam::geometry::Pose2;
use nalgebra::{DMatrix, DVector, Matrix3};

fn brute(n: usize, m: usize, a: &[f64]) -> f64 {
    fn rec(r: usize, n: usize, m: usize, a: &[f64], used: &mut Vec<bool>) -> f64 {
        if r == n {
            return 0.0;
        }
        let mut best = f64::INFINITY;
        for j in 0..m {
            if !used[j] {
                used[j] = true;
                best = best.min(a[r * m + j] + rec(r + 1, n, m, a, used));
                used[j] = false;
            }
        }
        best
    }
    rec(0, n, m, a, &mut vec![false; m])
}

fn unlimited() -> Budget {
    Budget::new(u64::MAX)
}

#[test]
fn hungarian_is_optimal_against_brute_force() {
    let mut s = 7u64;
    for trial in 0..200 {
        let n = 1 + trial % 5;
        let m = n + trial % 3;
        let a: Vec<f64> = (0..n * m)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                ((s >> 33) % 1000) as f64 / 10.0
            })
            .collect();
        let ans = hungarian(n, m, &a);
        let total: f64 = ans.iter().enumerate().map(|(i, &j)| a[i * m + j]).sum();
        let mut cols = ans.clone();
        cols.sort_unstable();
        cols.dedup();
        assert_eq!(cols.len(), n, "each column once");
        assert!((total - brute(n, m, &a)).abs() < 1e-9);
    }
}

#[test]
fn assignment_prefers_the_joint_optimum_over_greedy() {
    // Sighting 0 is closest to landmark 5 (1.0 vs 2.0), but sighting 1 can only take 5:
    // greedy would strand sighting 1; the joint optimum gives 0→6, 1→5.
    let pairs = [(0, 5, 1.0), (0, 6, 2.0), (1, 5, 1.5)];
    let (a, undecided) = optimal_assignment(2, &pairs, 9.21, &mut unlimited());
    assert_eq!(a, vec![Some(6), Some(5)]);
    assert_eq!(undecided, vec![false, false]);
}

#[test]
fn assignment_by_components_is_the_whole_assignment() {
    // Random sparse gate graphs: solving component by component gives exactly what one
    // Hungarian run over the whole matrix gives.
    let mut s = 11u64;
    let mut next = |k: u64| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) % k
    };
    for _ in 0..300 {
        let m = 1 + next(12) as usize;
        let mut pairs = Vec::new();
        for i in 0..m {
            for _ in 0..next(3) {
                let t = 100 + next(10) as usize;
                if !pairs
                    .iter()
                    .any(|p: &(usize, usize, f64)| p.0 == i && p.1 == t)
                {
                    pairs.push((i, t, next(900) as f64 / 100.0 - 2.0));
                }
            }
        }
        let (split, undecided) = optimal_assignment(m, &pairs, 9.21, &mut unlimited());
        assert!(undecided.iter().all(|&u| !u));
        let mut targets: Vec<usize> = pairs.iter().map(|p| p.1).collect();
        targets.sort_unstable();
        targets.dedup();
        let whole = if targets.is_empty() {
            vec![None; m]
        } else {
            let max_cost = pairs.iter().map(|p| p.2.abs()).fold(0.0f64, f64::max);
            assign(m, &targets, &pairs, 9.21 + max_cost + 1.0)
        };
        assert_eq!(split, whole, "pairs {pairs:?}");
    }
}

#[test]
fn an_assignment_too_large_for_the_budget_is_left_undecided() {
    // Two components: {0, 1} compete for 5, {2} alone with 7. Budget for the small one
    // only (it comes second): the large one is undecided, never guessed.
    let pairs = [(0, 5, 1.0), (1, 5, 1.5), (2, 7, 1.0)];
    let mut budget = Budget::new(assignment_cost(1, 1));
    let (a, undecided) = optimal_assignment(3, &pairs, 9.21, &mut budget);
    assert_eq!(a, vec![None, None, Some(7)]);
    assert_eq!(undecided, vec![true, true, false]);
}

/// A robot at the origin and `n` landmarks on a grid `spacing` apart ahead of it, each
/// well known, in `mode`.
fn grid(n: usize, spacing: f64, mode: AssociationMode) -> EkfSlam {
    let cfg = FilterConfig {
        association: AssociationConfig {
            mode,
            ..Default::default()
        },
        landmarks: LandmarkPolicy {
            max_landmarks: usize::MAX,
            ..Default::default()
        },
        ..Default::default()
    };
    let mut f = EkfSlam::new(
        cfg.clone(),
        &[(
            crate::slam::RobotModel::default(),
            Pose2::default(),
            Matrix3::identity() * 1e-4,
        )],
    );
    let side = (n as f64).sqrt().ceil() as usize;
    for k in 0..n {
        let (x, y) = (
            5.0 + spacing * (k / side) as f64,
            spacing * (k % side) as f64 - 0.5 * spacing * side as f64,
        );
        let o = Observation::unknown(x.hypot(y), y.atan2(x));
        f.add_landmark(0, Some(format!("L{k}").into()), &o).unwrap();
    }
    f
}

/// One pair per candidate (sighting `c` with candidate `c`), for building the joint rows of
/// every candidate at once.
fn one_pair_each(cands: &[Candidate]) -> Vec<Vec<Pair>> {
    (0..cands.len())
        .map(|c| {
            vec![Pair {
                cand: c,
                slot: cands[c].slot,
                d2: 0.0,
                cost: 0.0,
                gate: 0.0,
            }]
        })
        .collect()
}

/// Sightings exactly where each landmark is predicted: sighting `k` is of slot `k`.
fn perfect(f: &EkfSlam) -> Vec<Observation> {
    (0..f.landmarks().len())
        .map(|slot| {
            let z = f
                .robot_model(0)
                .sensor
                .predict(&f.robot_pose(0), &f.landmark_position(slot))
                .unwrap()
                .z;
            Observation::unknown(z[0], z[1])
        })
        .collect()
}

#[test]
fn jcbb_over_budget_decides_the_same_every_time_and_never_guesses() {
    // 300 landmarks 2 cm apart, each in every other's gate, and a perfect sighting of
    // each: far more joint work than one step's budget.
    let f = grid(300, 0.02, AssociationMode::Jcbb);
    let obs = perfect(&f);
    let unnamed: Vec<usize> = (0..obs.len()).collect();
    let first = decide(&f, 0, &obs, &unnamed);
    // Counted in operations, so any machine, any load, decides the same.
    assert_eq!(first, decide(&f, 0, &obs, &unnamed));
    let over = first.iter().filter(|d| **d == Decision::OverBudget).count();
    let matched = first
        .iter()
        .filter(|d| matches!(d, Decision::Match(_)))
        .count();
    assert!(over > 0, "the budget ran out: {first:?}");
    assert!(matched > 0, "the search decided a prefix");
    for (k, d) in first.iter().enumerate() {
        match d {
            Decision::Match(slot) => assert_eq!(*slot, k, "sighting {k} matched wrongly"),
            Decision::OverBudget => {}
            other => panic!("sighting {k}: {other:?}"),
        }
    }
}

#[test]
fn nearest_over_budget_leaves_the_crowd_undecided() {
    let f = grid(300, 0.02, AssociationMode::Nearest);
    let obs = perfect(&f);
    let unnamed: Vec<usize> = (0..obs.len()).collect();
    let d = decide(&f, 0, &obs, &unnamed);
    assert_eq!(d, decide(&f, 0, &obs, &unnamed));
    // One component of 300 sightings and 300 landmarks: too large to solve, none guessed.
    assert!(d.iter().all(|d| *d == Decision::OverBudget), "{d:?}");
}

#[test]
fn gating_stops_at_its_budget_in_input_order() {
    // 2000 sightings against 1000 landmarks all in each other's gates: 2M pairs, more than
    // the gating allowance pays for. The sightings it reached come first.
    let f = grid(1000, 0.002, AssociationMode::Nearest);
    let mut obs = perfect(&f);
    obs.extend(perfect(&f));
    let unnamed: Vec<usize> = (0..obs.len()).collect();
    let cands = candidates(&f, 0, chi2::quantile(0.9999, 2), None);
    let mut budget = Budget::new(GATE_BUDGET);
    let g = gate(
        &f,
        &obs,
        &unnamed,
        &cands,
        Thresholds {
            match_t: chi2::quantile(0.99, 2),
            new_t: chi2::quantile(0.9999, 2),
            clutter: None,
            nis_scale: 1.0,
        },
        &mut budget,
    );
    assert!(g.complete > 0 && g.complete < obs.len(), "{}", g.complete);
    assert!(g.matches.iter().all(|m| m.len() == 1000));
}

#[test]
fn jcbb_decides_ordinary_scans_as_the_full_search() {
    // Well-separated landmarks, noisy sightings of some, plus clutter: the whole search
    // runs within the budget and pairs every true sighting.
    let mut f = grid(36, 1.0, AssociationMode::Jcbb);
    let mut obs = perfect(&f);
    obs.truncate(30);
    for (k, o) in obs.iter_mut().enumerate() {
        o.range += 0.003 * ((k % 5) as f64 - 2.0);
        o.bearing += 0.0005 * ((k % 3) as f64 - 1.0);
    }
    obs.push(Observation::unknown(40.0, 0.3));
    let unnamed: Vec<usize> = (0..obs.len()).collect();
    let d = decide(&f, 0, &obs, &unnamed);
    for (k, d) in d.iter().take(30).enumerate() {
        assert_eq!(*d, Decision::Match(k));
    }
    assert_eq!(d[30], Decision::New);
    // And the step applies them.
    let rep = f.step(0, None, &obs, &[]).unwrap();
    assert_eq!(rep.outcomes[30].status, SightingStatus::Created);
}

/// A pairing individually compatible only past the fixed gate (the clutter-aware gate widened
/// its own) is jointly compatible on its own within the same widening, and not without it.
#[test]
fn jcbb_joint_gate_carries_the_individual_widening() {
    let f = grid(1, 1.0, AssociationMode::Jcbb);
    let mut obs = perfect(&f);
    let cands = candidates(&f, 0, 1e9, None);
    let match_t = chi2::quantile(0.99, 2);
    // Push the sighting out in range until its d² is past the fixed gate (by a fifth).
    let unnamed = [0usize];
    let d2_of = |o: &Observation| {
        let (ch, _) = cands[0].gate.as_ref().unwrap();
        ch.d2(&innovation(&cands[0], o), || 0.0)
    };
    let mut k = 0.0;
    while d2_of(&obs[0]) <= 1.2 * match_t {
        k += 1.0;
        obs[0].range = perfect(&f)[0].range + 0.001 * k;
    }
    let d2 = d2_of(&obs[0]);
    assert!(d2 > match_t && d2 < 1.5 * match_t, "{d2}");
    for (gate, compatible) in [(1.5 * match_t, true), (match_t, false)] {
        let matches = vec![vec![Pair {
            cand: 0,
            slot: cands[0].slot,
            d2,
            cost: d2,
            gate,
        }]];
        let (chosen, undecided) = jcbb(&f, 0, &obs, &unnamed, &matches, &cands, &mut unlimited());
        assert_eq!(undecided, vec![false]);
        let expected = compatible.then_some(cands[0].slot);
        assert_eq!(chosen, vec![expected], "gate {gate}, d² {d2}");
    }
}

/// The joint distance of a hypothesis from a fresh factorisation of the whole stacked
/// innovation covariance (the textbook definition).
fn joint_d2_direct(
    f: &EkfSlam,
    cands: &[Candidate],
    obs: &[Observation],
    hyp: &[(usize, usize)],
) -> f64 {
    let k = 2 * hyp.len();
    let mut idx = vec![0, 1, 2];
    for &(_, c) in hyp {
        let o = f.layout().landmark(cands[c].slot);
        idx.extend([o, o + 1]);
    }
    let pc = f.state().block(&idx);
    let mut h = DMatrix::<f64>::zeros(k, idx.len());
    let mut nu = DVector::<f64>::zeros(k);
    for (r, &(i, c)) in hyp.iter().enumerate() {
        let cand = &cands[c];
        let e = innovation(cand, &obs[i]);
        nu[2 * r] = e[0];
        nu[2 * r + 1] = e[1];
        for a in 0..2 {
            for b in 0..3 {
                h[(2 * r + a, b)] = cand.h_r[(a, b)];
            }
            for b in 0..2 {
                h[(2 * r + a, 3 + 2 * r + b)] = cand.h_m[(a, b)];
            }
        }
    }
    let mut s = &h * pc * h.transpose();
    for (r, &(_, c)) in hyp.iter().enumerate() {
        let q = f.robot_model(0).sensor.noise(cands[c].z[0]);
        s[(2 * r, 2 * r)] += q[(0, 0)];
        s[(2 * r + 1, 2 * r + 1)] += q[(1, 1)];
    }
    nu.dot(&s.cholesky().unwrap().solve(&nu))
}

#[test]
fn incremental_joint_distance_is_the_direct_one() {
    let mut f = grid(12, 0.5, AssociationMode::Jcbb);
    // Correlate the landmarks: a few updates through the robot.
    for k in 0..4 {
        let mut o = perfect(&f)[k].clone();
        o.landmark = Some(format!("L{k}"));
        o.range += 0.01;
        f.step(0, None, &[o], &[]).unwrap();
    }
    let mut obs = perfect(&f);
    for (k, o) in obs.iter_mut().enumerate() {
        o.range += 0.02 * ((k % 3) as f64 - 1.0);
        o.bearing -= 0.003 * ((k % 4) as f64 - 1.5);
    }
    let unnamed: Vec<usize> = (0..obs.len()).collect();
    let cands = candidates(&f, 0, 1e9, None);
    let rows_src = one_pair_each(&cands);
    let mut budget = unlimited();
    let rows = joint_rows(&f, 0, &rows_src, &cands);
    let mut search = search_for(&f, &obs, &unnamed, &cands, &rows, &mut budget);
    // Sighting i paired with candidate (i * 5) % 12: a hypothesis with wrong pairings too.
    let mut hyp = Vec::new();
    for i in 0..obs.len() {
        let c = (i * 5) % cands.len();
        assert!(search.extend(i, c, i + 1, 0.0));
        hyp.push((i, c));
        let direct = joint_d2_direct(&f, &cands, &obs, &hyp);
        let inc = *search.d2.last().unwrap();
        assert!(
            (inc - direct).abs() <= 1e-9 * direct.max(1.0),
            "{} pairings: incremental {inc} vs direct {direct}",
            hyp.len()
        );
    }
    // Undoing restores the previous distance.
    let before = search.d2[search.d2.len() - 2];
    let last = obs.len() - 1;
    search.retract(last);
    assert_eq!(*search.d2.last().unwrap(), before);
}

/// A JCBB search over `obs` with no gated pairs of its own, to drive by hand.
fn search_for<'a>(
    f: &'a EkfSlam,
    obs: &'a [Observation],
    unnamed: &'a [usize],
    cands: &'a [Candidate],
    rows: &'a [Option<JointRow>],
    budget: &'a mut Budget,
) -> Jcbb<'a> {
    Jcbb {
        f,
        obs,
        unnamed,
        matches: &[],
        per_obs: Vec::new(),
        cands,
        rows,
        kz: match f.config().signature {
            SignatureMode::State { .. } => 3,
            _ => 2,
        },
        budget,
        match_gate: 1.0,
        thresholds: vec![0.0],
        hyp: vec![None; obs.len()],
        on_path: vec![false; cands.len()],
        path: Vec::new(),
        l: Vec::new(),
        y: Vec::new(),
        d2: vec![0.0],
        slack: vec![0.0],
        match_t: 1.0,
        best: Vec::new(),
        best_pairs: 0,
        best_d2: f64::INFINITY,
        nodes: 0,
        leaf_found: false,
        exhausted: false,
        prefix: None,
    }
}

/// JCBB's joint distance is built from the filter's one Jacobian builder: with
/// first-estimates Jacobians, one pairing's joint distance is the individual gate's
/// distance, both at the landmark's first estimate. (Before the builder, JCBB took `H` at
/// the current estimate while the gate took it at the first one, which this test catches:
/// the current-estimate distance below differs.)
#[test]
fn jcbb_linearises_as_the_gate_with_first_estimates() {
    let cfg = FilterConfig {
        association: AssociationConfig {
            mode: AssociationMode::Jcbb,
            ..Default::default()
        },
        linearization: crate::slam::Linearization::FirstEstimate,
        ..Default::default()
    };
    let model = crate::slam::RobotModel::default();
    let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.05, 0.05, 0.01));
    let mut f = EkfSlam::new(cfg, &[(model, Pose2::default(), cov)]);
    for (k, (x, y)) in [(4.0f64, 1.0f64), (5.0, -2.0), (6.0, 0.5)]
        .into_iter()
        .enumerate()
    {
        let o = Observation::known(x.hypot(y), y.atan2(x), format!("L{k}"));
        f.add_landmark(0, Some(format!("L{k}").into()), &o).unwrap();
    }
    // Move the estimates away from their first estimates.
    for k in 0..3 {
        let mut o = perfect(&f)[k].clone();
        o.landmark = Some(format!("L{k}"));
        o.range += 0.3;
        o.bearing += 0.05;
        f.step(0, None, &[o], &[]).unwrap();
    }
    let mut obs = perfect(&f);
    for o in &mut obs {
        o.range += 0.05;
        o.bearing -= 0.01;
    }
    let unnamed: Vec<usize> = (0..obs.len()).collect();
    let cands = candidates(&f, 0, 1e9, None);
    let pairs = one_pair_each(&cands);
    let rows = joint_rows(&f, 0, &pairs, &cands);
    for (c, cand) in cands.iter().enumerate() {
        let mut budget = unlimited();
        let mut search = search_for(&f, &obs, &unnamed, &cands, &rows, &mut budget);
        assert!(search.extend(c, c, 1, 0.0));
        let joint = search.d2[1];
        let (factor, _) = cand.gate.as_ref().expect("positive definite");
        let gate = factor.d2(&innovation(cand, &obs[c]), || 0.0);
        assert!(
            (joint - gate).abs() <= 1e-9 * gate.max(1.0),
            "{joint} vs {gate}"
        );
        // The current-estimate Jacobian gives another distance: the test can fail.
        let current = f
            .robot_model(0)
            .sensor
            .predict(&f.robot_pose(0), &f.landmark_position(cand.slot))
            .unwrap();
        let old = Candidate {
            slot: cand.slot,
            z: cand.z,
            h_r: current.h_robot,
            h_m: current.h_landmark,
            q: cand.q,
            gate: None,
            half_range: cand.half_range,
            half_bearing: cand.half_bearing,
        };
        let direct = joint_d2_direct(&f, std::slice::from_ref(&old), &obs[c..=c], &[(0, 0)]);
        assert!((direct - gate).abs() > 1e-6 * gate, "{direct} vs {gate}");
    }
}

/// With the signature as state, JCBB's joint distance carries each pairing's signature
/// row: the incremental distance of a hypothesis is the NIS of the stacked update the
/// filter would make of it (its `H`, innovation and noise from the one Jacobian builder).
#[test]
fn jcbb_joint_distance_has_the_signature_row() {
    let cfg = FilterConfig {
        association: AssociationConfig {
            mode: AssociationMode::Jcbb,
            ..Default::default()
        },
        signature: SignatureMode::State { std: 0.2 },
        ..Default::default()
    };
    let model = crate::slam::RobotModel::default();
    let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.05, 0.05, 0.01));
    let mut f = EkfSlam::new(cfg, &[(model, Pose2::default(), cov)]);
    for k in 0..6 {
        let (x, y) = (4.0 + k as f64, 1.5 * (k as f64 - 2.5));
        let mut o = Observation::known(x.hypot(y), y.atan2(x), format!("L{k}"));
        o.signature = Some(k as f64);
        f.add_landmark(0, Some(format!("L{k}").into()), &o).unwrap();
    }
    // Correlate the signatures with the rest through a few joint updates.
    f.set_update_order(crate::slam::UpdateOrder::Joint);
    for round in 0..3 {
        let obs: Vec<Observation> = (0..6)
            .map(|k| {
                let mut o = perfect(&f)[k].clone();
                o.landmark = Some(format!("L{k}"));
                o.range += 0.02 * (round as f64 - 1.0);
                o.signature = Some(k as f64 + 0.1 * round as f64);
                o
            })
            .collect();
        f.step(0, None, &obs, &[]).unwrap();
    }
    let mut obs = perfect(&f);
    for (k, o) in obs.iter_mut().enumerate() {
        o.range += 0.03 * ((k % 3) as f64 - 1.0);
        o.signature = Some(k as f64 + 0.15);
    }
    let unnamed: Vec<usize> = (0..obs.len()).collect();
    let cands = candidates(&f, 0, 1e9, None);
    let pairs = one_pair_each(&cands);
    let rows = joint_rows(&f, 0, &pairs, &cands);
    let mut budget = unlimited();
    let mut search = search_for(&f, &obs, &unnamed, &cands, &rows, &mut budget);
    let mut stack = crate::slam::filter::jacobian::Stacked::default();
    for (i, o) in obs.iter().enumerate() {
        let c = (i * 5) % cands.len();
        assert!(search.extend(i, c, i + 1, 0.0));
        let lin = f.linearize(0, cands[c].slot).unwrap();
        let ds = lin.signature_innovation(o, f.state().mean());
        stack.push(&lin, lin.innovation(o), ds);
        let n = f.state().dim();
        let h = DMatrix::from_fn(stack.rows.len(), n, |r, col| {
            stack.rows[r]
                .iter()
                .find(|e| e.0 == col)
                .map_or(0.0, |e| e.1)
        });
        let s = &h * f.state().to_matrix() * h.transpose() + DMatrix::from_diagonal(&stack.q());
        let nu = stack.nu();
        let direct = nu.dot(&s.cholesky().unwrap().solve(&nu));
        let inc = *search.d2.last().unwrap();
        assert!(
            (inc - direct).abs() <= 1e-9 * direct.max(1.0),
            "{} pairings: incremental {inc} vs the update's NIS {direct}",
            i + 1
        );
    }
    // The signature rows matter: the same hypothesis without them is another distance.
    let planar = joint_d2_direct(&f, &cands, &obs, &[(0, 0), (1, 5 % cands.len())]);
    assert!((planar - search.d2[2]).abs() > 1e-6 * planar, "{planar}");
}

/// The clutter-aware gate against its definition, solved numerically: the `d²` at which a
/// sighting's Gaussian density in range-bearing coordinates equals clutter's (uniform over the
/// sensor's area, so `λ·r/A` per unit of range and bearing), clamped between the two gates.
#[test]
fn the_clutter_aware_gate_is_where_a_sighting_is_as_likely_as_clutter() {
    use super::gating::Thresholds;
    let (rate, area) = (1.0, 0.5 * std::f64::consts::PI * 64.0);
    let clutter = -2.0 * (std::f64::consts::TAU * rate / area).ln();
    let t = Thresholds {
        match_t: chi2::quantile(0.99, 2),
        new_t: chi2::quantile(0.999_999, 2),
        clutter: Some(clutter),
        nis_scale: 1.0,
    };
    // With innovations running at `scale` times S, the density is N(ν; 0, scale·S), whose
    // d² under S is d²/scale.
    for (sr, sb, range, scale) in [
        (0.1_f64, 0.02_f64, 5.0_f64, 1.0_f64),
        (0.3, 0.05, 2.0, 1.0),
        (0.02, 0.004, 7.5, 1.0),
        (1.0, 0.3, 1.0, 1.0),
        (0.1, 0.02, 5.0, 0.5),
        (0.02, 0.004, 7.5, 0.2),
    ] {
        let t = Thresholds {
            nis_scale: scale,
            ..t
        };
        let s = nalgebra::Matrix2::new(sr * sr, 0.3 * sr * sb, 0.3 * sr * sb, sb * sb);
        let det: f64 = s.determinant();
        let density =
            |d2: f64| (-0.5 * d2 / scale).exp() / (std::f64::consts::TAU * scale * det.sqrt());
        let clutter_density = rate * range / area;
        // Bisection on density(d²) = clutter_density (density falls with d²).
        let (mut lo, mut hi) = (0.0, 400.0);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if density(mid) > clutter_density {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let expected = lo.clamp(t.match_t, t.new_t);
        let gate = t.match_gate(det.ln(), range, true);
        assert!(
            (gate - expected).abs() < 1e-9,
            "{sr} {sb} {range}: {gate} vs {expected}"
        );
        // With the signature as state (3-D innovations) the fixed gate is kept.
        assert_eq!(t.match_gate(det.ln(), range, false), t.match_t);
    }
    // A sharp sighting where clutter is thin gets a gate past the fixed one; a vague one does
    // not go below it.
    let sharp = nalgebra::Matrix2::<f64>::new(1e-4, 0.0, 0.0, 1e-5)
        .determinant()
        .ln();
    assert!(t.match_gate(sharp, 3.0, true) > t.match_t);
    assert_eq!(t.match_gate(10.0, 3.0, true), t.match_t);
    // Without a clutter estimate (provisional initiation) the gate is the fixed one.
    let fixed = Thresholds { clutter: None, ..t };
    assert_eq!(fixed.match_gate(sharp, 3.0, true), t.match_t);
}
