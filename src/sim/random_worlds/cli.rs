//! `slamd eval random-worlds`: its arguments, the levers they set, and its report.

use super::{diagnose, evaluate_all_with, summary, trace, Matching, WorldResult, WorldSpec};
use crate::filter_args::{InitiationArg, LinearizationArg, UpdateOrderArg};
use crate::slam::{
    AssociationMode, FilterConfig, Initiation, LandmarkPolicy, Linearization, MotionModel,
    UpdateOrder,
};

/// `slamd eval random-worlds`: the distribution over many seeds.
#[derive(Debug, Clone, clap::Args)]
pub struct RandomWorldsArgs {
    /// Worlds (seeds) to run.
    #[arg(long, default_value_t = 50)]
    pub worlds: u64,
    /// The first seed; the worlds are seeds first, first + 1, ….
    #[arg(long, default_value_t = 1)]
    pub first_seed: u64,
    /// Association modes to score (`nearest`, `jcbb`); repeat or comma-separate.
    #[arg(long, value_delimiter = ',', default_value = "nearest,jcbb")]
    pub mode: Vec<String>,
    /// Mean false sightings per scan; the 1 when not given.
    #[arg(long)]
    pub clutter: Option<f64>,
    /// Probability that a visible landmark is not reported; the 0.05 when not given.
    #[arg(long)]
    pub miss: Option<f64>,
    /// Landmarks in the square; the 40 when not given.
    #[arg(long)]
    pub landmarks: Option<usize>,
    /// Laps of the loop each world drives (the same 400 steps a lap); the 1 when not
    /// given. Long sessions are where the state's growth shows.
    #[arg(long)]
    pub laps: Option<f64>,
    /// A systematic odometry error: each world's odometry reports its velocities scaled by
    /// `1 + ε`, `ε_v` and `ε_ω` uniform in ±this (0.05: 5 %); the 0 when not given.
    /// Real odometry has one (MRCLAM's: 3-8 % in distance, 0-9 % in turn); the online
    /// calibration is what it tests.
    #[arg(long)]
    pub odometry_error: Option<f64>,
    /// Sensor range \[m\]; the 8 when not given.
    #[arg(long)]
    pub max_range: Option<f64>,
    /// Full field of view \[degrees\]; the 180 when not given.
    #[arg(long)]
    pub fov: Option<f64>,
    /// Print one line per world as well.
    #[arg(long)]
    pub per_world: bool,
    /// Print, per world, what association did with the sightings (wrong updates, doubles,
    /// clutter, merges, the spurious landmarks' kinds) against the answer key.
    #[arg(long)]
    pub diagnose: bool,
    /// Print world `SEED` step by step (every 10 steps) instead: both runs' pose errors and σ
    /// and what association did.
    #[arg(long, value_name = "SEED")]
    pub trace: Option<u64>,
    /// Steps per row of `--trace`.
    #[arg(long, default_value_t = 10)]
    pub trace_every: usize,
    /// With `--trace-every 1`: also print every sighting of these true landmarks (`L23`;
    /// repeat or comma-separate), whatever association did with it.
    #[arg(long, value_delimiter = ',')]
    pub follow: Vec<String>,
    /// Where new features wait for confirmation; the session default when not given.
    #[arg(long, value_enum)]
    pub initiation: Option<InitiationArg>,
    /// The association's match gate (a χ² probability); the session default when not given.
    #[arg(long)]
    pub match_gate: Option<f64>,
    /// The new-landmark gate (a χ² probability; between it and the match gate a sighting is
    /// ambiguous and dropped); the session default when not given.
    #[arg(long)]
    pub new_gate: Option<f64>,
    /// Sightings a feature needs to be confirmed; the session default when not given.
    #[arg(long)]
    pub confirm_after: Option<u32>,
    /// Steps a feature waiting for confirmation may go unseen before it is forgotten; the
    /// session default when not given.
    #[arg(long)]
    pub provisional_timeout: Option<u64>,
    /// Scans a waiting feature may be missed in (while it should have been seen) before it is
    /// forgotten; the session default when not given.
    #[arg(long)]
    pub max_misses: Option<u32>,
    /// Online odometry calibration of the unknown runs (`on`, `off`); the session default
    /// (on) when not given.
    #[arg(
        long,
        value_name = "on|off",
        hide_possible_values = true,
        value_parser = clap::builder::BoolishValueParser::new()
    )]
    pub calibration: Option<bool>,
    /// Landmark linearisation of the unknown runs; with `--linearization-known` the known
    /// run's too. The session default when not given.
    #[arg(long, value_enum)]
    pub linearization: Option<LinearizationArg>,
    /// Apply `--linearization` to the known run as well (a `known` session with the option:
    /// what it does to the book's EKF with the right names).
    #[arg(long)]
    pub linearization_known: bool,
    /// Update order of the unknown runs; with `--update-order-known` the known run's too.
    /// The session default when not given.
    #[arg(long, value_enum)]
    pub update_order: Option<UpdateOrderArg>,
    /// Apply `--update-order` to the known run as well.
    #[arg(long)]
    pub update_order_known: bool,
    /// How true and map landmarks are paired for scoring.
    #[arg(long, value_enum, default_value_t = Matching::Closest)]
    pub matching: Matching,
}

/// The configuration the levers of `args` make of a scenario's matched one (the unknown runs'
/// and, for `--initiation`, `--match-gate` and `--new-gate`, the known run's too, where they do
/// nothing).
fn levers(
    args: &RandomWorldsArgs,
) -> impl Fn(AssociationMode, FilterConfig) -> FilterConfig + Sync + Copy {
    let initiation = args.initiation.map(Initiation::from);
    let match_gate = args.match_gate;
    let new_gate = args.new_gate;
    let confirm_after = args.confirm_after;
    let provisional_timeout = args.provisional_timeout;
    let max_misses = args.max_misses;
    let calibration = args.calibration;
    let linearization = args.linearization.map(Linearization::from);
    let update_order = args.update_order.map(UpdateOrder::from);
    let update_order_known = args.update_order_known;
    let linearization_known = args.linearization_known;
    move |m: AssociationMode, mut c: FilterConfig| {
        if let Some(u) = update_order.filter(|_| m != AssociationMode::Known || update_order_known)
        {
            c.update = u;
        }
        if m != AssociationMode::Known {
            if let Some(on) = calibration {
                // Every random world drives the velocity model (see `WorldSpec::scenario`).
                c.calibration = on
                    .then(|| crate::slam::OdometryCalibration::default_for(&MotionModel::Velocity));
            }
        }
        if let Some(l) =
            linearization.filter(|_| m != AssociationMode::Known || linearization_known)
        {
            c.linearization = l;
        }
        if let Some(i) = initiation {
            c.landmarks.initiation = i;
            c.landmarks.confirm_after = LandmarkPolicy::default_confirm_after(m, i);
        }
        if let Some(n) = confirm_after.filter(|_| m != AssociationMode::Known) {
            c.landmarks.confirm_after = n;
        }
        if let Some(t) = provisional_timeout.filter(|_| m != AssociationMode::Known) {
            c.landmarks.provisional_timeout = t;
        }
        if let Some(n) = max_misses.filter(|_| m != AssociationMode::Known) {
            c.landmarks.provisional_max_misses = n;
        }
        if let Some(g) = match_gate {
            c.association.match_gate = g;
        }
        if let Some(g) = new_gate {
            c.association.new_landmark_gate = g;
        }
        c
    }
}

/// The most laps `--laps` takes (20 000 steps a world).
const MAX_LAPS: f64 = 50.0;

/// Runs `args.worlds` worlds of the [`WorldSpec`] the arguments describe (the where
/// they say nothing) for each mode, on every core, and returns the report; arguments that
/// describe no world are refused with the reason.
pub fn run_cli(args: &RandomWorldsArgs) -> Result<String, String> {
    let d = WorldSpec::default();
    let spec = WorldSpec {
        clutter_rate: args.clutter.unwrap_or(d.clutter_rate),
        miss_prob: args.miss.unwrap_or(d.miss_prob),
        landmarks: args.landmarks.unwrap_or(d.landmarks),
        laps: args.laps.unwrap_or(d.laps),
        max_range: args.max_range.unwrap_or(d.max_range),
        fov: args.fov.map_or(d.fov, f64::to_radians),
        matching: args.matching,
        odometry_error: args.odometry_error.unwrap_or(d.odometry_error),
        ..d
    };
    if !(0.0..=0.5).contains(&spec.odometry_error) {
        return Err(format!(
            "--odometry-error {}: between 0 and 0.5",
            spec.odometry_error
        ));
    }
    if spec.landmarks == 0 {
        return Err("--landmarks 0: a world needs a landmark".into());
    }
    if spec.laps > MAX_LAPS {
        return Err(format!("--laps {}: at most {MAX_LAPS}", spec.laps));
    }
    if spec.fov > std::f64::consts::TAU {
        return Err(format!(
            "--fov {}: at most 360 degrees",
            spec.fov.to_degrees()
        ));
    }
    spec.scenario(args.first_seed)
        .validate()
        .map_err(|e| e.to_string())?;
    let mut out = format!(
        "random worlds: {} landmarks in a {:.0} m square, {:.0} m circle of {} steps × {} laps, clutter {}/scan, \
         miss {:.0} %, {:.0}° fov, {} m range{}; scored raw in the start frame ({} matching)\n",
        spec.landmarks,
        2.0 * spec.half_extent,
        spec.radius,
        spec.steps,
        spec.laps,
        spec.clutter_rate,
        100.0 * spec.miss_prob,
        spec.fov.to_degrees(),
        spec.max_range,
        if spec.odometry_error > 0.0 {
            format!(", odometry ±{} %", (1000.0 * spec.odometry_error).round() / 10.0)
        } else {
            String::new()
        },
        clap::ValueEnum::to_possible_value(&args.matching)
            .map_or_else(String::new, |v| v.get_name().to_owned()),
    );
    let configure = levers(args);
    for name in &args.mode {
        let mode = match name.as_str() {
            "nearest" => AssociationMode::Nearest,
            "jcbb" => AssociationMode::Jcbb,
            other => return Err(format!("--mode {other}: expected nearest or jcbb")),
        };
        if let Some(seed) = args.trace {
            out.push_str(&format!("{name}, seed {seed}\n"));
            out.push_str(&trace(
                &spec,
                seed,
                mode,
                configure,
                args.trace_every.max(1),
                &args.follow,
            ));
            continue;
        }
        let seeds: Vec<u64> =
            (args.first_seed..args.first_seed.saturating_add(args.worlds)).collect();
        let results = evaluate_all_with(&spec, &seeds, mode, &configure);
        if args.per_world {
            out.push_str(&per_world_lines(&results));
        }
        if args.diagnose {
            out.push_str(&diagnosis_lines(&spec, &results, mode, &configure));
        }
        out.push_str(&format!("{name:>8}: {}\n", summary(&results)));
    }
    Ok(out)
}

fn per_world_lines(results: &[WorldResult]) -> String {
    let mut out = String::from(
        "    seed  pair[m]  map  spur  miss  rmse known/raw/aligned [m]  ratio  in95 known/unk  chance  NEES known/unk  thin  pass\n",
    );
    for r in results {
        out.push_str(&format!(
            "{:>8}  {:>7.2}  {:>3}  {:>4}  {:>4}  {:>6.3} {:>6.3} {:>6.3}        {:>5.2}  {:>5.0}% {:>5.0}%  {:>5.0}%   {:>5.1} {:>6.1}  {:>4.2}  {}\n",
            r.seed,
            r.closest_pair,
            r.unknown.confirmed,
            r.unknown.spurious,
            r.missed,
            r.known.rmse_raw,
            r.unknown.rmse_raw,
            r.unknown.rmse_aligned,
            r.rmse_ratio(),
            100.0 * r.known.in_ellipse,
            100.0 * r.unknown.in_ellipse,
            100.0 * r.unknown.ellipse_miss_chance,
            r.known.pose_nees,
            r.unknown.pose_nees,
            r.thinned_ratio(),
            if r.passes() { "yes" } else { "no" },
        ));
    }
    out
}

fn diagnosis_lines(
    spec: &WorldSpec,
    results: &[WorldResult],
    mode: AssociationMode,
    configure: &(dyn Fn(AssociationMode, FilterConfig) -> FilterConfig + Sync),
) -> String {
    let mut out = String::from(
        "    seed  pass  wrong first@step/err/apart  clut→  →clut  dbl  amb  rm dbl/real/clut  spur clut/dbl/swap/off  worst pose [m]@step\n",
    );
    for r in results {
        let d = diagnose(spec, r.seed, mode, configure);
        out.push_str(&format!(
            "{:>8}  {:>4}  {:>5} {:>20}  {:>5}  {:>5}  {:>3}  {:>3}  {:>4} {:>4} {:>4}  {:>6} {:>4} {:>4} {:>4}  {:>6.2}@{}\n",
            r.seed,
            if r.passes() { "yes" } else { "no" },
            d.wrong,
            d.first_wrong.map_or("-".into(), |(k, e, a)| format!("{k}/{e:.2}/{a:.2}")),
            d.clutter_updates,
            d.to_clutter_names,
            d.doubles,
            d.ambiguous,
            d.removed_doubles,
            d.removed_real,
            d.removed_clutter,
            d.spurious_clutter,
            d.spurious_double,
            d.spurious_swapped,
            d.spurious_displaced,
            d.worst_pose.0,
            d.worst_pose.1,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A world the simulator cannot draw is refused with its reason, before any world runs
    /// (`--miss 2` panicked inside the worlds' threads).
    #[test]
    fn the_command_refuses_worlds_it_cannot_draw() {
        #[derive(Debug, clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: RandomWorldsArgs,
        }
        let run = |extra: &[&str]| {
            let argv = ["eval", "--worlds", "1", "--mode", "nearest"];
            let cli = <Cli as clap::Parser>::try_parse_from(argv.iter().chain(extra)).unwrap();
            run_cli(&cli.args)
        };
        for (bad, says) in [
            (&["--miss", "2"][..], "miss_prob"),
            (&["--clutter=-1"][..], "clutter_rate"),
            (&["--landmarks", "0"][..], "landmark"),
            (&["--max-range", "0.2"][..], "max_range"),
            (&["--fov", "0"][..], "fov"),
            (&["--fov", "400"][..], "360"),
            (&["--laps", "0"][..], "laps"),
            (&["--laps", "1e9"][..], "at most 50"),
            (&["--odometry-error=-0.1"][..], "between 0 and 0.5"),
            (&["--odometry-error", "NaN"][..], "between 0 and 0.5"),
            (&["--odometry-error", "0.9"][..], "between 0 and 0.5"),
        ] {
            let err = run(bad).expect_err(&format!("{bad:?} was accepted"));
            assert!(err.contains(says), "{bad:?}: {err}");
        }
        // The levers' values are the filter's own enums: a name they do not have is the
        // parser's to refuse, with the names it takes.
        for (bad, says) in [
            (&["--matching", "best"][..], "closest, maximal"),
            (&["--linearization", "fej"][..], "first-estimate"),
            (&["--update-order", "batch"][..], "iterated"),
            (&["--initiation", "eager"][..], "tentative"),
            (&["--calibration", "maybe"][..], "maybe"),
        ] {
            let argv = ["eval"].iter().chain(bad);
            let err = <Cli as clap::Parser>::try_parse_from(argv).expect_err(&format!("{bad:?}"));
            assert!(err.to_string().contains(says), "{bad:?}: {err}");
        }
        let cli = <Cli as clap::Parser>::try_parse_from([
            "eval",
            "--linearization",
            "observability-constrained",
            "--calibration",
            "off",
        ])
        .unwrap();
        assert_eq!(
            cli.args.linearization,
            Some(LinearizationArg::ObservabilityConstrained)
        );
        assert_eq!(cli.args.calibration, Some(false));
        let out = run(&["--landmarks", "12", "--max-range", "6", "--fov", "360"]).unwrap();
        assert!(
            out.contains("12 landmarks") && out.contains("360° fov"),
            "{out}"
        );
        assert!(!out.contains("odometry"), "{out}");
        let out = run(&["--odometry-error", "0.05"]).unwrap();
        assert!(out.contains("odometry ±5 %"), "{out}");
    }
}
