//! Tuning one finger on a fitted plant (`tpg-sim tune --plant`, `lab::plant_tune`): the ensemble
//! is centred on the fitted plant with the fit's spread (and the robust ensemble's only where the
//! fit says nothing), gains that fail validation are refused with the reasons, and the
//! prediction and fragment say what the gains do and change.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use tpg_control::finger::FingerConfig;
use tpg_sim::fitted::FittedPlant;
use tpg_sim::lab::plant_tune::{
    fitted_plants, residual_spread, tune_on_fitted, Budget, FittedEnsemble, PlantTuneError,
    PlantTuneOptions, PlantTuneOutcome,
};
use tpg_sim::lab::{Preset, DEFAULT_PRESET_DIR};

fn fixture() -> FittedPlant {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/fitted-plant.toml");
    FittedPlant::load(&path).unwrap()
}

fn base() -> Preset {
    Preset::load(&PathBuf::from(DEFAULT_PRESET_DIR).join("tpgd-default.toml")).unwrap()
}

/// The daemon's default finger (the tpgd-default preset's controller is config/tpgd.toml's).
fn finger(base: &Preset) -> FingerConfig {
    FingerConfig {
        controller: base.controllers[0].params.clone(),
        ..FingerConfig::default()
    }
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

#[test]
fn the_ensemble_is_centred_on_the_fitted_plant_with_the_fits_spread() {
    let fitted = fixture();
    let base = base();
    let n = 600;
    for scale in [1.0, 2.0] {
        let e = FittedEnsemble::new(&fitted, scale).unwrap();
        let plants = fitted_plants(&base, &e, &base.tune.ensemble, 5, n).unwrap();
        let sigma = |key: &str| {
            fitted
                .parameters
                .iter()
                .find(|p| p.key == key)
                .map(|p| (p.value, p.sigma * scale))
                .unwrap()
        };
        for (key, get) in [
            (
                "gas.supply_gauge_kpa",
                (|p: &Preset| p.plant.gas.supply_gauge_kpa) as fn(&Preset) -> f64,
            ),
            ("piston.moving_mass_kg", |p| p.plant.piston.moving_mass_kg),
            ("load.gravity_push_n", |p| p.plant.load.gravity_push_n),
            ("sensors.pressure_rise_ms", |p| p.sensors.pressure_rise_ms),
            ("valve.leak_conductance_l_s_bar", |p| {
                p.plant.valve.leak_conductance_l_s_bar
            }),
        ] {
            let (value, s) = sigma(key);
            let (m, sd) = mean_sd(&plants.iter().map(get).collect::<Vec<_>>());
            // The mean within 4 standard errors, the spread within 15 % of k·σ: the robust
            // ensemble's uniform ±10 % supply (±61 kPa) on top would put the supply's sd at
            // ≈ 47 kPa instead of 30.6 (scale 1).
            assert!(
                (m - value).abs() < 4.0 * s / (n as f64).sqrt(),
                "{key} x{scale}: mean {m} vs fitted {value} (sigma {s})"
            );
            assert!(
                (sd / s - 1.0).abs() < 0.15,
                "{key} x{scale}: sd {sd} vs sigma {s}"
            );
        }
        // A fitted key with sigma 0 is the fitted value on every plant: the robust ensemble's
        // ±30 N load and ±0.2 V null are off because the fit covers them.
        for p in &plants {
            assert_eq!(p.plant.load.external_push_n, 0.0);
            assert_eq!(p.plant.valve.null_offset_v, 0.0);
        }
        // What the fit says nothing about keeps the robust ensemble's spread: sensor noise
        // ×[1, 2] and one extra tick of delay.
        let noise: Vec<f64> = plants
            .iter()
            .map(|p| p.sensors.pressure_noise_kpa)
            .collect();
        let base_noise = fitted.sensors.pressure_noise_kpa;
        assert!(noise
            .iter()
            .all(|v| (base_noise..=2.0 * base_noise).contains(v)));
        assert!(noise.iter().any(|v| *v > 1.8 * base_noise));
        let delays: BTreeSet<u32> = plants.iter().map(|p| p.sensors.delay_ticks).collect();
        assert_eq!(
            delays,
            [fitted.sensors.delay_ticks, fitted.sensors.delay_ticks + 1].into(),
        );
        // Each plant has its own sensor noise.
        let seeds: BTreeSet<u64> = plants.iter().map(|p| p.seed).collect();
        assert_eq!(seeds.len(), n);
    }
}

#[test]
fn plants_depend_on_seed_and_index_only() {
    let fitted = fixture();
    let base = base();
    let e = FittedEnsemble::new(&fitted, 2.0).unwrap();
    let a = fitted_plants(&base, &e, &base.tune.ensemble, 9, 12).unwrap();
    let b = fitted_plants(&base, &e, &base.tune.ensemble, 9, 4).unwrap();
    assert_eq!(&a[..4], &b[..], "a plant does not depend on the count");
    let c = fitted_plants(&base, &e, &base.tune.ensemble, 10, 4).unwrap();
    assert_ne!(b, c, "another seed draws other plants");
}

#[test]
fn the_fitted_keys_switch_off_their_robust_spread_only() {
    let fitted = fixture();
    let e = FittedEnsemble::new(&fitted, 1.0).unwrap();
    let spread = base().tune.ensemble;
    let rest = residual_spread(&spread, &e.fitted_keys());
    assert_eq!(rest.supply_rel, 0.0);
    assert_eq!(rest.static_friction_rel, 0.0);
    assert_eq!(rest.coulomb_friction_rel, 0.0);
    assert_eq!(rest.moving_mass_rel, 0.0);
    assert_eq!(rest.external_load_n, 0.0);
    assert_eq!(rest.valve_null_offset_v, 0.0);
    assert_eq!(rest.noise_scale_max, spread.noise_scale_max);
    assert_eq!(rest.extra_delay_ticks, spread.extra_delay_ticks);
    // A fit without the supply keeps the supply's ±10 %.
    let mut partial = fitted.clone();
    partial
        .parameters
        .retain(|p| p.key != "gas.supply_gauge_kpa");
    let e = FittedEnsemble::new(&partial, 1.0).unwrap();
    assert_eq!(
        residual_spread(&spread, &e.fitted_keys()).supply_rel,
        spread.supply_rel
    );
}

#[test]
fn bad_options_are_refused_naming_the_option() {
    let fitted = fixture();
    let base = base();
    let finger = finger(&base);
    let e = FittedEnsemble::new(&fitted, 1.0).unwrap();
    let quiet = |_: usize| {};
    for (options, what) in [
        (
            PlantTuneOptions {
                finger: 3,
                ..PlantTuneOptions::default()
            },
            "--finger: 3: expected 0..=2",
        ),
        (
            PlantTuneOptions {
                validation_seed: 1,
                ..PlantTuneOptions::default()
            },
            "--validation-seed: 1",
        ),
        (
            PlantTuneOptions {
                scenarios: vec!["nope".into()],
                ..PlantTuneOptions::default()
            },
            "--scenario: \"nope\" is not a scenario of preset \"tpgd-default\"",
        ),
        (
            PlantTuneOptions {
                min_pass: 0.0,
                ..PlantTuneOptions::default()
            },
            "--min-pass",
        ),
    ] {
        let err = tune_on_fitted(&base, &e, &finger, &options, &quiet)
            .err()
            .unwrap()
            .to_string();
        assert!(err.starts_with(what), "{err}");
    }
    let err = FittedEnsemble::new(&fitted, -1.0)
        .err()
        .unwrap()
        .to_string();
    assert!(err.starts_with("--sigma-scale: -1"), "{err}");
}

const TINY: Budget = Budget {
    particles: 2,
    iterations: 0,
    plants: 1,
    validation_plants: 3,
};

/// A base whose every candidate gets Kp >= 15 on ε with ρ∞ < 0.6 mm: far past the edge where
/// ACRPPC limit-cycles on this valve (the tuner's default bounds document ~3).
fn failing_bounds() -> Preset {
    let mut base = base();
    let b = &mut base.tune.bounds.acrppc;
    b.insert("kp".into(), [15.0, 20.0]);
    b.insert("rho_inf_mm".into(), [0.5, 0.6]);
    base
}

/// `finger` tuned on `fitted` with the [`TINY`] budget and the default options.
fn tune_tiny(fitted: &FittedPlant, base: &Preset, finger: &FingerConfig) -> PlantTuneOutcome {
    let e = FittedEnsemble::new(fitted, 1.0).unwrap();
    let options = PlantTuneOptions {
        budget: TINY,
        ..PlantTuneOptions::default()
    };
    tune_on_fitted(base, &e, finger, &options, &|_| {}).unwrap()
}

#[test]
fn gains_that_fail_validation_are_refused_with_the_reasons() {
    let fitted = fixture();
    let base = failing_bounds();
    // The running gains are as bad (inside those bounds), so they cannot be kept instead.
    let mut finger = finger(&base);
    let names = ["kp".to_string(), "rho_inf_mm".to_string()];
    finger.controller = tpg_sim::lab::tune::apply(&finger.controller, &names, &[15.0, 0.5]);
    let outcome = tune_tiny(&fitted, &base, &finger);
    assert!(
        outcome.validation.pass_rate() < 0.9,
        "{:?}",
        outcome.validation
    );
    assert!(outcome.rejected_tuned.is_none());
    let err = outcome.fragment("plant.toml").err().unwrap();
    assert!(matches!(err, PlantTuneError::Refused { .. }), "{err}");
    let text = err.to_string();
    assert!(
        text.starts_with(
            "refusing to write a config fragment for finger 0: the tuned gains pass on"
        ),
        "{text}"
    );
    // The reasons name the plant and the scenario (a fault, a limit cycle or the bound).
    assert!(
        text.contains("plant 0: step-0s") || text.contains("plant 0: sine-0s"),
        "{text}"
    );
    assert!(outcome.accept().is_err());
}

#[test]
fn tuned_gains_that_fail_validation_give_way_to_running_gains_that_pass() {
    let fitted = fixture();
    let base = failing_bounds();
    // The daemon's default gains, outside those bounds, pass on this plant's ensemble.
    let finger = finger(&base);
    let outcome = tune_tiny(&fitted, &base, &finger);
    let rejected = outcome
        .rejected_tuned
        .as_ref()
        .expect("the searched gains must have failed validation");
    assert!(rejected.pass_rate() < 0.9, "{rejected:?}");
    assert!(
        outcome.validation.pass_rate() >= 0.9,
        "{:?}",
        outcome.validation
    );
    assert_eq!(outcome.proposed, finger.controller);
    outcome.accept().unwrap();
    assert!(outcome.changes().unwrap().is_empty());
    let text = outcome.fragment("plant.toml").unwrap();
    assert!(
        text.contains("the current gains are kept"),
        "the fragment's header says why: {text}"
    );
}

#[test]
fn passing_gains_give_a_fragment_of_their_changes_and_a_prediction_of_both_sets() {
    let fitted = fixture();
    let base = base();
    let finger = finger(&base);
    let e = FittedEnsemble::new(&fitted, 1.0).unwrap();
    let options = PlantTuneOptions {
        budget: TINY,
        finger: 1,
        min_pass: 0.5,
        ..PlantTuneOptions::default()
    };
    let outcome = tune_on_fitted(&base, &e, &finger, &options, &|_| {}).unwrap();
    outcome.accept().unwrap();
    // The prediction: both gain sets in both scenarios, with the step's metrics.
    let p = &outcome.prediction;
    assert_eq!(p.runs.len(), 4);
    for label in ["current", "proposed"] {
        let step = p.run("step-0s", label).unwrap();
        assert!(step.metrics.iae > 0.0 && step.metrics.settle_s.is_some());
        assert!(step.metrics.peak_abs_z > 0.0 && step.metrics.peak_abs_z < 1.0);
        assert!(!step.samples.is_empty());
        assert!(p.run("sine-0s", label).is_some());
    }
    let table = p.table();
    assert!(table.contains("step-0s    proposed"), "{table}");
    let dir = tempfile::tempdir().unwrap();
    let files = p.write_plots(dir.path(), "finger 1").unwrap();
    for name in ["displacement-step-0s.png", "error-sine-0s.png"] {
        let f = dir.path().join(name);
        assert!(files.contains(&f), "{files:?}");
        assert!(std::fs::metadata(&f).unwrap().len() > 1000);
    }
    // The fragment: three [[finger]] tables, only finger 1's with keys, only controller keys,
    // exactly the changed ones.
    let text = outcome.fragment("plant.toml").unwrap();
    let doc: toml::Table = text.parse().unwrap();
    assert_eq!(doc.keys().collect::<Vec<_>>(), ["finger"]);
    let fingers = doc["finger"].as_array().unwrap();
    assert_eq!(fingers.len(), 3);
    assert!(fingers[0].as_table().unwrap().is_empty());
    assert!(fingers[2].as_table().unwrap().is_empty());
    let changes = outcome.changes().unwrap();
    let mine = fingers[1].as_table().unwrap();
    if changes.is_empty() {
        assert!(mine.is_empty());
    } else {
        assert_eq!(mine.keys().collect::<Vec<_>>(), ["controller"]);
    }
    for (key, value) in &changes {
        let mut at = &mine["controller"];
        for part in key.split('.') {
            at = &at[part];
        }
        assert_eq!(at, value, "{key}");
    }
    assert!(text.starts_with("# Proposed by `tpg-sim tune --plant plant.toml --finger 1`"));
}
