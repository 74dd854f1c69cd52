//! Benchmark of `tpg-sim tune --plant` (issue 12's target: commissioned gains within 20 % of the
//! IAE of gains tuned with the true plant). For three plants far from the simulator's defaults
//! (those of config/examples/commission-sim.toml: supply 450 / 700 / 560 kPa, friction ×2 / ×0.5,
//! moving mass ×2, load ±40 N, gravity 20 N, valve null offset +0.25 / −0.3 / +0.15 V, slower
//! pressure sensors), each finger is tuned twice with the same budget and seeds:
//! (a) on an ensemble around the TRUE plant with a small σ (1 % of every fitted parameter);
//! (b) on an ensemble around a FITTED plant: the true values with a realistic fit error drawn from
//!     N(0, s) per parameter and reported with that σ = s (supply 2 %, friction and mass 8 %,
//!     viscous friction and Stribeck velocity 15 %, load and gravity 2–3 N, null 0.02 V,
//!     dead zone 5 %, leakage and sensor lag 10 %), the tuner's default σ × 2.
//! Both are then run on the true plant (the paper's step and 0.25 Hz sine), next to the daemon's
//! default gains. Prints the IAE of each, the ratio (b)/(a), validation pass rates and wall time.
//!
//! With `--fitted DIR`, (b) is instead the real fit that `tpgctl commission` wrote for each
//! finger (`DIR/plant-finger{0,1,2}.toml`, from the identification experiment on the hidden-plant
//! gripper: `E2E_COMMISSION_KEEP=DIR cargo test --release --test e2e_commission` keeps them), as
//! the wizard uses it (σ × 2).
//!
//! `cargo run --release --example tune_plant_bench -- [--budget small|rig] [--particles P
//! --iterations I] [--plants N] [--validation-plants N] [--fitted DIR]`; tools/tune-plant-bench.sh
//! wraps it.

use std::path::PathBuf;

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use tpgd::config::Config;
use tpgd::sim::fitted::{FitInfo, FitKey, FittedParameter, FittedPlant};
use tpgd::sim::lab::plant_tune::{
    predict, tune_on_fitted, tuning_preset, Budget, FittedEnsemble, PlantTuneOptions,
};
use tpgd::sim::lab::{Preset, DEFAULT_PRESET_DIR};
use tpgd::sim::{PlantParams, SensorParams};

/// The hidden plants (config/examples/commission-sim.toml's [[sim.fingers]]).
fn true_plants() -> Vec<(&'static str, PlantParams, SensorParams)> {
    let mut out = Vec::new();
    let (mut p, mut s) = (PlantParams::default(), SensorParams::default());
    p.gas.supply_gauge_kpa = 450.0;
    p.valve.null_offset_v = 0.25;
    p.piston.static_friction_n = 120.0;
    p.piston.coulomb_friction_n = 90.0;
    p.piston.viscous_n_s_m = 300.0;
    p.load.external_push_n = 40.0;
    s.pressure_offset_a_kpa = 6.0;
    s.pressure_offset_b_kpa = -4.0;
    out.push(("450kPa-friction-x2-load+40", p, s));
    let (mut p, mut s) = (PlantParams::default(), SensorParams::default());
    p.gas.supply_gauge_kpa = 700.0;
    p.valve.null_offset_v = -0.3;
    p.piston.static_friction_n = 30.0;
    p.piston.coulomb_friction_n = 22.5;
    p.piston.viscous_n_s_m = 75.0;
    p.load.external_push_n = -40.0;
    s.pressure_rise_ms = 6.0;
    out.push(("700kPa-friction-x0.5-load-40", p, s));
    let (mut p, mut s) = (PlantParams::default(), SensorParams::default());
    p.gas.supply_gauge_kpa = 560.0;
    p.valve.null_offset_v = 0.15;
    p.piston.moving_mass_kg = 2.0;
    p.load.gravity_push_n = 20.0;
    s.pressure_rise_ms = 5.0;
    s.pressure_offset_a_kpa = -5.0;
    out.push(("560kPa-mass-x2-gravity20", p, s));
    out
}

/// The realistic 1σ fit error of each key: (relative, absolute floor).
fn fit_error(k: FitKey) -> (f64, f64) {
    match k {
        FitKey::Supply => (0.02, 0.0),
        FitKey::StaticFriction | FitKey::CoulombFriction | FitKey::MovingMass => (0.08, 0.0),
        FitKey::Viscous | FitKey::StribeckVelocity => (0.15, 0.0),
        FitKey::Gravity => (0.0, 2.0),
        FitKey::ExternalLoad => (0.0, 3.0),
        FitKey::NullOffset => (0.0, 0.02),
        FitKey::DeadZone => (0.05, 0.0),
        FitKey::Leakage | FitKey::SensorLag => (0.10, 0.0),
    }
}

/// A FittedPlant around the true plant: every key at true + error, reported with `sigma`.
fn fitted(
    plant: &PlantParams,
    sensors: &SensorParams,
    sigma: &dyn Fn(FitKey, f64) -> f64,
    error: &mut dyn FnMut(FitKey, f64, f64) -> f64,
) -> FittedPlant {
    let (mut p, mut s) = (plant.clone(), sensors.clone());
    let mut sigmas = Vec::new();
    for k in FitKey::ALL {
        let truth = k.get(plant, sensors);
        let sd = sigma(k, truth);
        k.set_clipped(&mut p, &mut s, truth + error(k, truth, sd));
        sigmas.push((k, sd));
    }
    let parameters = sigmas
        .into_iter()
        .map(|(k, sd)| FittedParameter {
            key: k.key().to_string(),
            value: k.get(&p, &s),
            sigma: sd,
            unit: k.unit().to_string(),
        })
        .collect();
    FittedPlant {
        fit: FitInfo {
            record: "(synthetic)".into(),
            finger: 0,
            rms_position_mm: 0.0,
            rms_pressure_kpa: 0.0,
        },
        plant: p,
        sensors: s,
        parameters,
    }
}

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut budget = match arg(&args, "--budget").as_deref() {
        None | Some("small") => Budget::SMALL,
        Some("rig") => Budget::RIG,
        Some(other) => anyhow::bail!("--budget {other}: expected small or rig"),
    };
    let num = |name: &str| -> anyhow::Result<Option<u64>> {
        arg(&args, name)
            .map(|v| v.parse().map_err(|e| anyhow::anyhow!("{name} {v}: {e}")))
            .transpose()
    };
    if let (Some(p), Some(i)) = (num("--particles")?, num("--iterations")?) {
        budget.particles = p as usize;
        budget.iterations = i;
    }
    if let Some(n) = num("--plants")? {
        budget.plants = n as usize;
    }
    if let Some(n) = num("--validation-plants")? {
        budget.validation_plants = n as usize;
    }
    let base = Preset::load(&PathBuf::from(DEFAULT_PRESET_DIR).join("tpgd-default.toml"))?;
    let config = Config::embedded()?;
    println!(
        "budget: {} particles x ({} + 1) on {} plants, validated on {}; {} threads",
        budget.particles,
        budget.iterations,
        budget.plants,
        budget.validation_plants,
        rayon::current_num_threads()
    );
    println!(
        "{:<30} {:>9} {:>9} {:>9} {:>7}  {:>7} {:>7}  {:>6} {:>6}",
        "true plant",
        "IAE dflt",
        "IAE (a)",
        "IAE (b)",
        "(b)/(a)",
        "pass a",
        "pass b",
        "wall a",
        "wall b"
    );
    let mut ratios = Vec::new();
    for (i, (name, plant, sensors)) in true_plants().into_iter().enumerate() {
        let finger = config.finger[i].clone();
        let options = PlantTuneOptions {
            finger: i,
            budget,
            min_pass: 1e-9,
            ..PlantTuneOptions::default()
        };
        let small = fitted(&plant, &sensors, &|_, v| 0.01 * v.abs(), &mut |_, _, _| 0.0);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1000 + i as u64);
        let real_fit = match arg(&args, "--fitted") {
            Some(dir) => {
                let path = PathBuf::from(dir).join(format!("plant-finger{i}.toml"));
                Some(
                    FittedPlant::load(&path)
                        .map_err(|e| anyhow::anyhow!("--fitted: {}: {e}", path.display()))?,
                )
            }
            None => None,
        };
        let fit = real_fit.unwrap_or_else(|| {
            fitted(
                &plant,
                &sensors,
                &|k, v| {
                    let (rel, abs) = fit_error(k);
                    (rel * v.abs()).max(abs)
                },
                &mut |_, _, sd| {
                    Normal::new(0.0, sd)
                        .map(|n| n.sample(&mut rng))
                        .unwrap_or(0.0)
                },
            )
        });
        let a = tune_on_fitted(
            &base,
            &FittedEnsemble::new(&small, 1.0)?,
            &finger,
            &options,
            &|_| {},
        )?;
        let b = tune_on_fitted(
            &base,
            &FittedEnsemble::new(&fit, 2.0)?,
            &finger,
            &options,
            &|_| {},
        )?;
        // The three gain sets on the true plant itself.
        let truth = tuning_preset(&base, &FittedEnsemble::new(&small, 0.0)?, &finger, &options)?;
        let p = predict(
            &truth,
            &[
                ("default", &finger.controller),
                ("a", &a.proposed),
                ("b", &b.proposed),
            ],
        )?;
        let iae = |label: &str| -> (f64, String) {
            let runs: Vec<_> = p.runs.iter().filter(|r| r.label == label).collect();
            let faults: Vec<String> = runs
                .iter()
                .filter_map(|r| r.fault.as_ref().map(|f| format!("{} {f}", r.scenario)))
                .collect();
            (runs.iter().map(|r| r.metrics.iae).sum(), faults.join(", "))
        };
        let ((d, df), (ia, fa), (ib, fb)) = (iae("default"), iae("a"), iae("b"));
        ratios.push(ib / ia);
        println!(
            "{:<30} {:>9.3} {:>9.3} {:>9.3} {:>7.3}  {:>6.0}% {:>6.0}%  {:>5.0}s {:>5.0}s{}",
            name,
            d,
            ia,
            ib,
            ib / ia,
            a.validation.pass_rate() * 100.0,
            b.validation.pass_rate() * 100.0,
            a.wall_s,
            b.wall_s,
            [("default", df), ("a", fa), ("b", fb)]
                .iter()
                .filter(|(_, f)| !f.is_empty())
                .map(|(l, f)| format!("  {l} faults: {f}"))
                .collect::<String>()
        );
        for (label, o) in [("a", &a), ("b", &b)] {
            let failures = o.validation.reasons(3);
            println!(
                "    ({label}) J {:.2} -> {:.2} ({} faulted runs on the tuning plants); step-0s / \
                 sine-0s IAE on the true plant {}{}",
                o.tune.start.total,
                o.tune.tuned.total,
                o.tune.tuned.faults,
                p.runs
                    .iter()
                    .filter(|r| r.label == label)
                    .map(|r| format!("{:.3}", r.metrics.iae))
                    .collect::<Vec<_>>()
                    .join(" / "),
                if failures.is_empty() {
                    String::new()
                } else {
                    format!("; validation failures: {failures}")
                }
            );
        }
    }
    let worst = ratios.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    println!(
        "IAE (b)/(a): {} (worst {worst:.3}; target <= 1.2)",
        ratios
            .iter()
            .map(|r| format!("{r:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}
