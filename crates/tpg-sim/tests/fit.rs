//! `tpg-sim fit` against plants whose parameters it is not told: identification records from the
//! lab (the daemon's finger running the identification experiment on a hidden plant, with the
//! simulator's sensor noise and quantisation), fitted from the default plant, compared with the
//! truth key by key.
//!
//! The three hidden plants are far from the defaults the fit starts from (issue 12: supply 450
//! and 700 kPa, friction ×2 and ×0.5, moving mass ×2, load ±40 N, valve null off 5 V, and a
//! slower sensor, a leakier valve and a wider dead zone), so a fitter that does not move, or
//! moves the wrong way, fails the tolerances: `the_start_is_outside_the_tolerances` checks that
//! the defaults themselves fail them on every plant.

use std::time::Instant;

use tpg_control::finger::FingerConfig;
use tpg_sim::fit::ident::{identification_record, IdentPlan};
use tpg_sim::fit::{fit_records, replay_error, FitOptions, FitReport};
use tpg_sim::{FitKey, PlantParams, SensorParams};

/// The hidden plants (name, plant, sensors).
fn far_plants() -> Vec<(&'static str, PlantParams, SensorParams)> {
    let mut a = PlantParams::default();
    a.gas.supply_gauge_kpa = 450.0;
    a.piston.static_friction_n = 120.0;
    a.piston.coulomb_friction_n = 90.0;
    a.load.external_push_n = 40.0;
    a.valve.null_offset_v = 0.15;
    let mut b = PlantParams::default();
    b.gas.supply_gauge_kpa = 700.0;
    b.piston.static_friction_n = 30.0;
    b.piston.coulomb_friction_n = 22.5;
    b.piston.moving_mass_kg = 2.0;
    b.piston.viscous_n_s_m = 100.0;
    b.load.external_push_n = -40.0;
    b.valve.null_offset_v = -0.2;
    let mut c = PlantParams::default();
    c.piston.moving_mass_kg = 2.0;
    c.piston.static_friction_n = 90.0;
    c.piston.coulomb_friction_n = 67.5;
    c.load.external_push_n = 20.0;
    c.valve.null_offset_v = 0.3;
    c.valve.leak_conductance_l_s_bar = 0.05;
    c.valve.opening.offset_v[1] = 0.5;
    let slow = SensorParams {
        pressure_rise_ms: 5.0,
        ..SensorParams::default()
    };
    vec![
        (
            "supply 450, friction x2, load +40 N, null +0.15 V",
            a,
            SensorParams::default(),
        ),
        (
            "supply 700, friction x0.5, mass x2, load -40 N, null -0.2 V",
            b,
            SensorParams::default(),
        ),
        (
            "mass x2, friction x1.5, load +20 N, null +0.3 V, leak x1.7, dead zone 0.5 V, lag 5 ms",
            c,
            slow,
        ),
    ]
}

/// The identification experiment with pulses small enough to stay off the end stops on all
/// three plants.
fn plan() -> IdentPlan {
    IdentPlan::default()
}

/// The net load along +x at mid-stroke (gravity is at its full lever there), N: what the fit
/// can see of gravity and the external force together (module docs of `fit`).
fn net_load_n(p: &PlantParams) -> f64 {
    p.load.gravity_push_n + p.load.external_push_n
}

/// One tolerance: (what, |fitted − true| allowed, why).
struct Tolerance {
    key: &'static str,
    value: fn(&PlantParams, &SensorParams) -> f64,
    /// Allowed error as (absolute, relative to the truth): the larger applies.
    abs: f64,
    rel: f64,
}

fn key_value(k: FitKey) -> fn(&PlantParams, &SensorParams) -> f64 {
    match k {
        FitKey::Supply => |p, s| FitKey::Supply.get(p, s),
        FitKey::StaticFriction => |p, s| FitKey::StaticFriction.get(p, s),
        FitKey::CoulombFriction => |p, s| FitKey::CoulombFriction.get(p, s),
        FitKey::Viscous => |p, s| FitKey::Viscous.get(p, s),
        FitKey::StribeckVelocity => |p, s| FitKey::StribeckVelocity.get(p, s),
        FitKey::MovingMass => |p, s| FitKey::MovingMass.get(p, s),
        FitKey::Gravity => |p, s| FitKey::Gravity.get(p, s),
        FitKey::ExternalLoad => |p, s| FitKey::ExternalLoad.get(p, s),
        FitKey::NullOffset => |p, s| FitKey::NullOffset.get(p, s),
        FitKey::DeadZone => |p, s| FitKey::DeadZone.get(p, s),
        FitKey::Leakage => |p, s| FitKey::Leakage.get(p, s),
        FitKey::SensorLag => |p, s| FitKey::SensorLag.get(p, s),
    }
}

/// The stated tolerances (docs/lab.md, "Fitting", gives the reasons).
fn tolerances() -> Vec<Tolerance> {
    let t = |k: FitKey, abs: f64, rel: f64| Tolerance {
        key: k.key(),
        value: key_value(k),
        abs,
        rel,
    };
    vec![
        t(FitKey::Supply, 0.0, 0.03),
        t(FitKey::StaticFriction, 12.0, 0.15),
        t(FitKey::CoulombFriction, 4.0, 0.12),
        t(FitKey::Viscous, 15.0, 0.25),
        t(FitKey::MovingMass, 0.0, 0.20),
        Tolerance {
            key: "load.gravity_push_n + load.external_push_n",
            value: |p, _| net_load_n(p),
            abs: 8.0,
            rel: 0.0,
        },
        t(FitKey::NullOffset, 0.02, 0.0),
        t(FitKey::Leakage, 0.0, 0.35),
        t(FitKey::SensorLag, 1.5, 0.0),
    ]
}

/// The failures of `fitted` against `truth`, one line each.
fn failures(
    fitted: (&PlantParams, &SensorParams),
    truth: (&PlantParams, &SensorParams),
) -> Vec<String> {
    tolerances()
        .iter()
        .filter_map(|t| {
            let (f, v) = ((t.value)(fitted.0, fitted.1), (t.value)(truth.0, truth.1));
            let allowed = t.abs.max(t.rel * v.abs());
            ((f - v).abs() > allowed || !f.is_finite()).then(|| {
                format!(
                    "{}: fitted {f:.4}, true {v:.4}, allowed ±{allowed:.4}",
                    t.key
                )
            })
        })
        .collect()
}

fn fit(
    plant: &PlantParams,
    sensors: &SensorParams,
    seed: u64,
) -> (FitReport, Vec<tpg_control::record::SampleRecord>) {
    let rows = identification_record(plant, sensors, &FingerConfig::default(), &plan(), 0, seed)
        .expect("the identification experiment runs");
    let opts = FitOptions::default();
    let report = fit_records(&rows, std::path::Path::new("lab"), "lab", &opts).expect("fit");
    (report, rows)
}

#[test]
fn the_start_is_outside_the_tolerances() {
    let d = (PlantParams::default(), SensorParams::default());
    for (name, p, s) in far_plants() {
        let f = failures((&d.0, &d.1), (&p, &s));
        assert!(
            f.len() >= 3,
            "{name}: the defaults pass too many tolerances: {f:?}"
        );
    }
}

#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "three fits take ~2 min in release, far longer unoptimised: tools/test.sh runs it \
              with --release (cargo test --release -p tpg-sim --test fit)"
)]
fn fits_three_far_plants_within_tolerance() {
    let mut all = Vec::new();
    for (i, (name, p, s)) in far_plants().into_iter().enumerate() {
        let (r, rows) = fit(&p, &s, 11 + i as u64);
        let truth = replay_error(&rows, &FitOptions::default(), &p, &s).unwrap();
        eprintln!(
            "{name}\n{}\ntruth replay RMS {:.3} mm {:.2} kPa",
            r.table(),
            truth.1,
            truth.2
        );
        let f = failures((&r.fitted.plant, &r.fitted.sensors), (&p, &s));
        if !f.is_empty() {
            all.push(format!("{name}:\n  {}", f.join("\n  ")));
        }
        // The fit replays the record far better than its start did.
        assert!(
            r.rms_position_mm < 0.5 * r.start_rms.0,
            "{name}: {:?}",
            (r.rms_position_mm, r.start_rms)
        );
    }
    assert!(all.is_empty(), "{}", all.join("\n"));
}

/// The figures of the closing note: per-parameter fit error on the three plants, the replay's
/// RMS errors and the wall time on this machine. `tools/fit-bench.sh` runs it.
#[test]
#[ignore = "a measurement; run explicitly (tools/fit-bench.sh)"]
fn fit_bench() {
    println!("| plant | key | true | fitted | 1σ | error |");
    println!("|---|---|---|---|---|---|");
    let mut summary = Vec::new();
    for (i, (name, p, s)) in far_plants().into_iter().enumerate() {
        let t = Instant::now();
        let (r, rows) = fit(&p, &s, 11 + i as u64);
        let wall = t.elapsed().as_secs_f64();
        for q in &r.parameters {
            let v = q.key.get(&p, &s);
            println!(
                "| {} | {} | {v:.4} | {:.4} | {:.4} | {:+.4} |",
                i + 1,
                q.key.key(),
                q.value,
                q.sigma,
                q.value - v
            );
        }
        let truth = replay_error(&rows, &FitOptions::default(), &p, &s).unwrap();
        summary.push(format!(
            "plant {} ({name}): replay RMS {:.3} mm / {:.2} kPa (true plant {:.3} mm / {:.2} kPa, start {:.3} mm / {:.2} kPa), {} evaluations, fit {:.1} s wall on {} threads",
            i + 1,
            r.rms_position_mm,
            r.rms_pressure_kpa,
            truth.1,
            truth.2,
            r.start_rms.0,
            r.start_rms.1,
            r.evaluations,
            wall,
            rayon::current_num_threads()
        ));
    }
    for s in summary {
        println!("{s}");
    }
}
