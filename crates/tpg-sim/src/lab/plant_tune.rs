//! Tuning one finger on a fitted plant (`tpg-sim tune --plant plant.toml`): the robust tuner
//! ([`super::tune`]) scored on an ensemble centred on the plant that `tpg-sim fit` identified
//! from the finger's own recording, validated on other plants of the same distribution, with the
//! predicted step and sine response and the daemon's config fragment.
//!
//! **The ensemble.** Plant j (seed S) is the fitted plant with every fitted parameter drawn from
//! its N(value, (k·σ)²), clipped to its valid range ([`FittedPlant::sample_with_sensors`]),
//! k = [`FittedEnsemble::sigma_scale`]; the parameters the fit says nothing about keep the robust
//! ensemble's usual spread (`[tune.ensemble]` of the base preset: supply, friction, mass, load,
//! valve null, sensor noise ×[1, max], extra delay ticks), each dimension the fit covers set to
//! zero there. The plant's sensor noise seed is drawn from the same per-plant stream, so the same
//! (S, j) always gives the same plant, whatever the count (common random numbers, as the robust
//! tuner's own ensemble).
//!
//! **Scoring.** One controller entry, the finger's current controller from the daemon's config
//! (its kind, its gains as the swarm's starting particle, so the result is never worse on the
//! tuning plants), runs every selected scenario (default the paper's step `step-0s` and 0.25 Hz
//! sine `sine-0s` of the `tpgd-default` preset): one gain set per finger must do both, as the
//! daemon runs one set for steps and sines alike.
//!
//! **Validation.** The chosen gains run on [`Budget::validation_plants`] plants drawn with
//! another seed. A plant passes when in every scenario the finger does not fault, does not limit
//! cycle ([`super::robustness::limit_cycle`]), stays inside its bound at ≥ 99 % of the samples
//! and keeps its IAE within 3× the IAE predicted on the fitted plant itself (the robustness
//! report's rule, [`super::robustness`], without its pass-by-fault: a commissioned finger that
//! faults has not been commissioned). Below [`PlantTuneOptions::min_pass`] no fragment is
//! written ([`PlantTuneError::Refused`], naming the plants and why they failed).
//!
//! **The fragment** ([`fragment_toml`]): a TOML document of `[[finger]]` tables in finger order
//! (the daemon's schema), the tuned finger's carrying only the `controller` keys whose value
//! changed, every other finger's table empty.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rayon::prelude::*;
use serde::Serialize;

use super::ensemble::EnsembleConfig;
use super::robustness::{limit_cycle, IAE_FACTOR, INSIDE_SHARE};
use super::tune::{apply, kind_name, read, tune_entry_on, TuneResult};
use super::{run_one, ControllerEntry, LabError, Preset};
use crate::fitted::FittedPlant;
use tpg_control::finger::FingerConfig;
use tpg_control::record::SampleRecord;
use tpg_control::{ControllerParams, Metrics};
use tpg_protocol::FINGERS;

/// The scenarios of the base preset scored by default: the paper's step and 0.25 Hz sine.
pub const DEFAULT_SCENARIOS: [&str; 2] = ["step-0s", "sine-0s"];

/// The base preset by default: the daemon's default controller in the paper's scenarios.
pub const DEFAULT_BASE_PRESET: &str = "tpgd-default";

/// Why tuning on a fitted plant failed, naming the option, key or file.
#[derive(Debug, thiserror::Error)]
pub enum PlantTuneError {
    /// A preset, plant or tuning problem (names the key or file).
    #[error(transparent)]
    Lab(#[from] LabError),
    /// The gains failed validation: no fragment.
    #[error(
        "refusing to write a config fragment for finger {finger}: the tuned gains pass on \
         {passed} of {plants} validation plants ({pass_pct:.0} %, seed {seed}), below the \
         required {min_pct:.0} % (--min-pass {min_pass}). Failures: {reasons}. Try a larger \
         budget (--budget rig), check the fit's quality (its rms errors and sigmas), or \
         re-identify the finger",
        pass_pct = *passed as f64 / (*plants).max(1) as f64 * 100.0,
        min_pct = min_pass * 100.0
    )]
    Refused {
        /// The finger.
        finger: usize,
        /// Plants that passed.
        passed: usize,
        /// Plants run.
        plants: usize,
        /// The validation seed.
        seed: u64,
        /// The required share.
        min_pass: f64,
        /// The first failures, `plant 3: sine-0s faulted oscillation at 2.41 s; ...`.
        reasons: String,
    },
}

impl From<crate::SimError> for PlantTuneError {
    fn from(e: crate::SimError) -> Self {
        PlantTuneError::Lab(LabError::Sim(e))
    }
}

fn invalid(path: &str, reason: String) -> PlantTuneError {
    PlantTuneError::Lab(LabError::Invalid {
        path: path.to_string(),
        reason,
    })
}

/// How much search and validation one finger gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Budget {
    /// Swarm size.
    pub particles: usize,
    /// Swarm iterations after the initial evaluation.
    pub iterations: u64,
    /// Plants each candidate is scored on.
    pub plants: usize,
    /// Plants the chosen gains are validated on (another seed).
    pub validation_plants: usize,
}

impl Budget {
    /// The default, sized for CI's end-to-end commissioning test (one finger in ≤ 3 min wall on
    /// 2 cores in release; docs/lab.md "Tuning on a fitted plant" has the measurement):
    /// 8 particles × (4 + 1) = 40 evaluations on 6 plants, validated on 16.
    pub const SMALL: Budget = Budget {
        particles: 8,
        iterations: 4,
        plants: 6,
        validation_plants: 16,
    };
    /// For a real rig, where an hour of tuning is cheap against a badly tuned finger:
    /// 24 particles × (30 + 1) = 744 evaluations on 16 plants, validated on 100.
    pub const RIG: Budget = Budget {
        particles: 24,
        iterations: 30,
        plants: 16,
        validation_plants: 100,
    };

    /// Evaluations of the search.
    pub fn evaluations(&self) -> usize {
        self.particles * (self.iterations as usize + 1)
    }
}

/// Where the ensemble's plants come from: the fitted plant with its σ scaled, and the spread
/// kept for what the fit does not cover.
#[derive(Debug, Clone, PartialEq)]
pub struct FittedEnsemble {
    /// The fitted plant, every `[[parameter]] sigma` multiplied by `sigma_scale`.
    pub fitted: FittedPlant,
    /// Factor on the fit's σ (1 = the fit's own).
    pub sigma_scale: f64,
}

impl FittedEnsemble {
    /// The ensemble around `fitted` with its σ × `sigma_scale` (finite, ≥ 0; `--sigma-scale`).
    pub fn new(fitted: &FittedPlant, sigma_scale: f64) -> Result<Self, PlantTuneError> {
        if !(sigma_scale.is_finite() && (0.0..=100.0).contains(&sigma_scale)) {
            return Err(invalid(
                "--sigma-scale",
                format!("{sigma_scale}: expected a factor in [0, 100] on the fit's sigmas"),
            ));
        }
        let mut fitted = fitted.clone();
        for p in &mut fitted.parameters {
            p.sigma *= sigma_scale;
        }
        Ok(Self {
            fitted,
            sigma_scale,
        })
    }

    /// The dotted keys the fit covers (`gas.supply_gauge_kpa`, `sensors.pressure_rise_ms`).
    pub fn fitted_keys(&self) -> BTreeSet<String> {
        self.fitted
            .parameters
            .iter()
            .map(|p| p.key.clone())
            .collect()
    }
}

/// The `[tune.ensemble]` dimension ↔ the plant key it varies (module docs of
/// [`super::ensemble`]).
const DIMENSIONS: [(&str, &str); 8] = [
    ("supply_rel", "gas.supply_gauge_kpa"),
    ("static_friction_rel", "piston.static_friction_n"),
    ("coulomb_friction_rel", "piston.coulomb_friction_n"),
    ("moving_mass_rel", "piston.moving_mass_kg"),
    ("external_load_n", "load.external_push_n"),
    ("valve_null_offset_v", "valve.null_offset_v"),
    ("noise_scale_max", "sensors.pressure_noise_kpa"),
    ("extra_delay_ticks", "sensors.delay_ticks"),
];

/// `spread` with every dimension the fit covers switched off (the fit's σ replaces it).
pub fn residual_spread(spread: &EnsembleConfig, fitted_keys: &BTreeSet<String>) -> EnsembleConfig {
    let mut e = spread.clone();
    for (dim, key) in DIMENSIONS {
        if !fitted_keys.contains(key) {
            continue;
        }
        match dim {
            "supply_rel" => e.supply_rel = 0.0,
            "static_friction_rel" => e.static_friction_rel = 0.0,
            "coulomb_friction_rel" => e.coulomb_friction_rel = 0.0,
            "moving_mass_rel" => e.moving_mass_rel = 0.0,
            "external_load_n" => e.external_load_n = 0.0,
            "valve_null_offset_v" => e.valve_null_offset_v = 0.0,
            "noise_scale_max" => e.noise_scale_max = 1.0,
            _ => e.extra_delay_ticks = 0,
        }
    }
    e
}

/// The per-plant stream of the fitted draw (independent of the residual draw's).
fn plant_rng(seed: u64, index: usize) -> rand_pcg::Pcg64Mcg {
    let mut z = seed
        .wrapping_mul(0xD1B5_4A32_D192_ED03)
        .wrapping_add((index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(0x2545_F491_4F6C_DD1D);
    z = (z ^ (z >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z ^= z >> 29;
    rand_pcg::Pcg64Mcg::seed_from_u64(z)
}

/// `base` (scenarios, finger, tuner settings) on the fitted centre plant.
pub fn on_nominal(base: &Preset, ensemble: &FittedEnsemble) -> Result<Preset, LabError> {
    let mut p = base.clone();
    p.plant = ensemble.fitted.plant.clone();
    p.sensors = ensemble.fitted.sensors.clone();
    p.plant
        .validate()
        .map_err(|e| LabError::Sim(e.prefixed("plant")))?;
    p.sensors.validate().map_err(LabError::Sim)?;
    Ok(p)
}

/// Plants `0..count` of the fitted ensemble with `seed` (module docs), each a copy of `base`
/// with its plant, sensors and noise seed replaced. `spread` is the robust ensemble's
/// (`[tune.ensemble]`), applied only where the fit says nothing.
pub fn fitted_plants(
    base: &Preset,
    ensemble: &FittedEnsemble,
    spread: &EnsembleConfig,
    seed: u64,
    count: usize,
) -> Result<Vec<Preset>, LabError> {
    let rest = residual_spread(spread, &ensemble.fitted_keys());
    (0..count)
        .map(|j| {
            let mut rng = plant_rng(seed, j);
            let (plant, sensors) = ensemble.fitted.sample_with_sensors(&mut rng);
            let mut p = base.clone();
            p.plant = plant;
            p.sensors = sensors;
            // The residual spread (and the noise seed) on top of the sampled plant.
            rest.draw(seed, j).apply(&p)
        })
        .collect()
}

/// What `tpg-sim tune --plant` is asked to do.
#[derive(Debug, Clone)]
pub struct PlantTuneOptions {
    /// Which finger (0-based, wire order).
    pub finger: usize,
    /// Search and validation sizes.
    pub budget: Budget,
    /// Seed of the tuning plants (the validation plants use `validation_seed`).
    pub seed: u64,
    /// Seed of the validation plants; must differ from `seed`.
    pub validation_seed: u64,
    /// Share of validation plants that must pass for a fragment, in (0, 1].
    pub min_pass: f64,
    /// Scenarios of the base preset to score (empty: [`DEFAULT_SCENARIOS`]).
    pub scenarios: Vec<String>,
}

impl Default for PlantTuneOptions {
    fn default() -> Self {
        Self {
            finger: 0,
            budget: Budget::SMALL,
            seed: 1,
            validation_seed: 1001,
            min_pass: 0.9,
            scenarios: Vec::new(),
        }
    }
}

/// The tuning preset: `base`'s selected scenarios on the fitted centre plant, the finger's
/// daemon configuration (its calibration is also the simulated sensors'), and one controller
/// entry, the finger's current controller, running every scenario.
pub fn tuning_preset(
    base: &Preset,
    ensemble: &FittedEnsemble,
    finger: &FingerConfig,
    options: &PlantTuneOptions,
) -> Result<Preset, PlantTuneError> {
    let mut p = on_nominal(base, ensemble)?;
    let wanted: Vec<String> = if options.scenarios.is_empty() {
        DEFAULT_SCENARIOS.iter().map(|s| s.to_string()).collect()
    } else {
        options.scenarios.clone()
    };
    let mut scenarios = Vec::new();
    for name in &wanted {
        match base.scenario(name) {
            Some(s) => scenarios.push(s.clone()),
            None => {
                return Err(invalid(
                    "--scenario",
                    format!(
                        "{name:?} is not a scenario of preset {:?} (it has: {})",
                        base.name,
                        base.scenarios
                            .iter()
                            .map(|s| s.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ))
            }
        }
    }
    p.scenarios = scenarios;
    p.finger = FingerConfig {
        controller: ControllerParams::default(),
        ..finger.clone()
    };
    p.controllers = vec![ControllerEntry {
        name: format!("finger{}", options.finger),
        scenarios: Vec::new(),
        note: "the finger's controller".into(),
        params: finger.controller.clone(),
    }];
    let b = options.budget;
    p.tune.particles = b.particles;
    p.tune.iterations = b.iterations;
    p.tune.ensemble.count = b.plants;
    p.tune.ensemble.seed = options.seed;
    p.validate()?;
    Ok(p)
}

/// One validation plant's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ValidationPlant {
    /// Plant index.
    pub plant: usize,
    /// Passed every scenario.
    pub pass: bool,
    /// IAE per scenario, mm·s, in scenario order.
    pub iae: Vec<f64>,
    /// Why it failed (empty when it passed): `sine-0s faulted oscillation at 2.41 s`.
    pub failures: Vec<String>,
}

/// The chosen gains on the validation plants.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Validation {
    /// Seed of the plants.
    pub seed: u64,
    /// Per plant.
    pub plants: Vec<ValidationPlant>,
    /// Scenario names, in the order of [`ValidationPlant::iae`].
    pub scenarios: Vec<String>,
}

impl Validation {
    /// Plants that passed.
    pub fn passed(&self) -> usize {
        self.plants.iter().filter(|p| p.pass).count()
    }

    /// Share that passed, in [0, 1] (0 with no plants).
    pub fn pass_rate(&self) -> f64 {
        self.passed() as f64 / self.plants.len().max(1) as f64
    }

    /// The first `n` failures, one `plant J: why; why` each, joined with `; `.
    pub fn reasons(&self, n: usize) -> String {
        let failed: Vec<&ValidationPlant> = self.plants.iter().filter(|p| !p.pass).collect();
        let mut out: Vec<String> = failed
            .iter()
            .take(n)
            .map(|p| format!("plant {}: {}", p.plant, p.failures.join(", ")))
            .collect();
        if failed.len() > n {
            out.push(format!("and {} more", failed.len() - n));
        }
        out.join("; ")
    }
}

/// One run's IAE and why it fails the validation rule (module docs; empty: it passes).
fn run_failure(
    preset: &Preset,
    scenario: usize,
    entry: &ControllerEntry,
    nominal_iae: f64,
) -> Result<(f64, Vec<String>), LabError> {
    let r = run_one(preset, scenario, entry, true)?;
    let name = &preset.scenarios[scenario].name;
    let period_s = preset.period_s();
    let mut why = Vec::new();
    let until = r.fault.map_or(r.samples.len(), |(_, t)| {
        ((t / period_s).round() as usize).min(r.samples.len())
    });
    let f = &entry.params.fopid;
    if let Some(t) = limit_cycle(&r.samples[..until], f.u_min_v, f.u_max_v, period_s) {
        why.push(format!("{name} limit cycle from {t:.2} s"));
    }
    if let Some((reason, t)) = r.fault {
        why.push(format!("{name} faulted {} at {t:.2} s", reason.name()));
    }
    let m = &r.metrics;
    if m.inside_bounds < INSIDE_SHARE {
        why.push(format!(
            "{name} inside the bound at {:.1} % of samples (< {:.0} %)",
            m.inside_bounds * 100.0,
            INSIDE_SHARE * 100.0
        ));
    }
    // NaN (a run that never produced a finite IAE) fails too.
    if m.iae.is_nan() || m.iae > IAE_FACTOR * nominal_iae {
        why.push(format!(
            "{name} IAE {:.2} mm*s > {IAE_FACTOR} x {:.2} predicted",
            m.iae, nominal_iae
        ));
    }
    Ok((m.iae, why))
}

/// Runs `entry` on `plants` in every scenario of `preset` (the rule of the module docs; the IAE
/// limit is [`IAE_FACTOR`] × the IAE on `preset`'s own plant).
pub fn validate_gains(
    preset: &Preset,
    entry: &ControllerEntry,
    plants: &[Preset],
    seed: u64,
) -> Result<Validation, LabError> {
    let scenarios: Vec<usize> = (0..preset.scenarios.len()).collect();
    let nominal: Vec<f64> = scenarios
        .par_iter()
        .map(|&i| run_one(preset, i, entry, false).map(|r| r.metrics.iae))
        .collect::<Result<_, _>>()?;
    let jobs: Vec<(usize, usize)> = (0..plants.len())
        .flat_map(|j| scenarios.iter().map(move |&i| (j, i)))
        .collect();
    let runs: Vec<(f64, Vec<String>)> = jobs
        .par_iter()
        .map(|&(j, i)| run_failure(&plants[j], i, entry, nominal[i]))
        .collect::<Result<_, _>>()?;
    let n = scenarios.len();
    let plants = runs
        .chunks(n)
        .enumerate()
        .map(|(j, per)| {
            let failures: Vec<String> = per.iter().flat_map(|(_, w)| w.iter().cloned()).collect();
            ValidationPlant {
                plant: j,
                pass: failures.is_empty(),
                iae: per.iter().map(|(iae, _)| *iae).collect(),
                failures,
            }
        })
        .collect();
    Ok(Validation {
        seed,
        plants,
        scenarios: preset.scenarios.iter().map(|s| s.name.clone()).collect(),
    })
}

/// One predicted run on the fitted plant.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictedRun {
    /// Scenario name.
    pub scenario: String,
    /// `current` or `proposed`.
    pub label: String,
    /// The run's metrics (IAE, overshoot, settling, worst |e|/ρ = `peak_abs_z`, …).
    pub metrics: Metrics,
    /// The first fault, `oscillation at 2.41 s`.
    pub fault: Option<String>,
    /// When a limit cycle began, s.
    pub limit_cycle_t_s: Option<f64>,
    /// Every period's sample.
    pub samples: Vec<SampleRecord>,
}

/// The predicted step and sine response of one or more gain sets on the fitted plant.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// Scenario-major, then in the order the gain sets were given.
    pub runs: Vec<PredictedRun>,
    /// Scenario names and descriptions, in order.
    pub scenarios: Vec<(String, String)>,
}

/// Runs each `(label, params)` in every scenario of `preset` (normally [`tuning_preset`]: the
/// fitted centre plant), recording every period.
pub fn predict(
    preset: &Preset,
    gains: &[(&str, &ControllerParams)],
) -> Result<Prediction, LabError> {
    let period_s = preset.period_s();
    let jobs: Vec<(usize, usize)> = (0..preset.scenarios.len())
        .flat_map(|i| (0..gains.len()).map(move |g| (i, g)))
        .collect();
    let runs = jobs
        .par_iter()
        .map(|&(i, g)| {
            let (label, params) = gains[g];
            let entry = ControllerEntry {
                name: label.to_string(),
                scenarios: Vec::new(),
                note: String::new(),
                params: params.clone(),
            };
            let r = run_one(preset, i, &entry, true)?;
            let until = r.fault.map_or(r.samples.len(), |(_, t)| {
                ((t / period_s).round() as usize).min(r.samples.len())
            });
            let f = &params.fopid;
            Ok(PredictedRun {
                scenario: r.scenario.clone(),
                label: label.to_string(),
                limit_cycle_t_s: limit_cycle(&r.samples[..until], f.u_min_v, f.u_max_v, period_s),
                fault: r.fault.map(|(f, t)| format!("{} at {t:.2} s", f.name())),
                metrics: r.metrics,
                samples: r.samples,
            })
        })
        .collect::<Result<Vec<_>, LabError>>()?;
    Ok(Prediction {
        runs,
        scenarios: preset
            .scenarios
            .iter()
            .map(|s| (s.name.clone(), s.description.clone()))
            .collect(),
    })
}

impl Prediction {
    /// The run of `label` in `scenario`.
    pub fn run(&self, scenario: &str, label: &str) -> Option<&PredictedRun> {
        self.runs
            .iter()
            .find(|r| r.scenario == scenario && r.label == label)
    }

    /// A terminal table: per scenario and gain set IAE, overshoot, settling, worst |e|/ρ, share
    /// inside the bound, fault or limit cycle.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{:<10} {:<9} {:>9} {:>10} {:>9} {:>10} {:>8}  {}\n",
            "scenario",
            "gains",
            "IAE mm*s",
            "overshoot",
            "settle s",
            "max |e|/rho",
            "inside",
            "fault"
        );
        let opt =
            |v: Option<f64>, digits: usize| v.map_or("-".to_string(), |v| format!("{v:.digits$}"));
        for r in &self.runs {
            let m = &r.metrics;
            let fault = match (&r.fault, r.limit_cycle_t_s) {
                (Some(f), _) => f.clone(),
                (None, Some(t)) => format!("limit cycle from {t:.2} s"),
                (None, None) => "-".into(),
            };
            out.push_str(&format!(
                "{:<10} {:<9} {:>9.3} {:>10} {:>9} {:>10.3} {:>7.1}%  {}\n",
                r.scenario,
                r.label,
                m.iae,
                opt(m.overshoot_mm.map(|o| o.max(0.0)), 3),
                opt(m.settle_s, 3),
                m.peak_abs_z,
                m.inside_bounds * 100.0,
                fault
            ));
        }
        out
    }

    /// The lab's figures ([`crate::plots::figures`]) of every scenario into `dir` (created):
    /// `displacement-<scenario>.png`, `error-<scenario>.png` (with the bounds),
    /// `pressure-<scenario>.png`, `indices-<scenario>.png`, each gain set a line. Returns the
    /// files.
    pub fn write_plots(&self, dir: &Path, title: &str) -> Result<Vec<PathBuf>, LabError> {
        std::fs::create_dir_all(dir).map_err(|e| LabError::io(dir, e))?;
        let mut files = Vec::new();
        for (name, description) in &self.scenarios {
            let runs: Vec<&PredictedRun> =
                self.runs.iter().filter(|r| &r.scenario == name).collect();
            let labels: Vec<String> = runs.iter().map(|r| format!("{} gains", r.label)).collect();
            // No kind: the gain sets share one, and the colour tells them apart.
            let plot_runs: Vec<crate::plots::PlotRun<'_>> = runs
                .iter()
                .zip(&labels)
                .map(|(r, label)| crate::plots::PlotRun {
                    label,
                    kind: None,
                    records: &r.samples,
                    metrics: Some(&r.metrics),
                })
                .collect();
            let caption = format!("{title}, {name}: {description}");
            files.extend(
                crate::plots::figures(dir, name, &caption, &plot_runs).map_err(|e| {
                    LabError::Plot {
                        path: e.path,
                        message: e.message,
                    }
                })?,
            );
        }
        Ok(files)
    }
}

/// Everything one finger's tuning produced.
#[derive(Debug, Clone)]
pub struct PlantTuneOutcome {
    /// The finger.
    pub finger: usize,
    /// The finger's controller before (the daemon's config).
    pub current: ControllerParams,
    /// The proposed controller (searched parameters rounded to 6 significant digits).
    pub proposed: ControllerParams,
    /// The search.
    pub tune: TuneResult,
    /// The proposed gains on the validation plants.
    pub validation: Validation,
    /// When the searched gains failed validation and the current ones passed: the searched
    /// gains' validation (`proposed` is then the current controller).
    pub rejected_tuned: Option<Validation>,
    /// Current and proposed gains on the fitted plant.
    pub prediction: Prediction,
    /// The budget spent.
    pub budget: Budget,
    /// Seed of the tuning plants.
    pub seed: u64,
    /// Factor on the fit's σ.
    pub sigma_scale: f64,
    /// The share of validation plants that must pass for a fragment.
    pub min_pass: f64,
    /// Wall time of the whole run (search, validation, prediction), s.
    pub wall_s: f64,
}

/// `v` rounded to `digits` significant digits (a readable config; the rounded value is the one
/// validated).
fn round_sig(v: f64, digits: i32) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let scale = 10f64.powi(digits - 1 - v.abs().log10().floor() as i32);
    (v * scale).round() / scale
}

/// Tunes the finger on the fitted ensemble, validates the result on other plants of the same
/// distribution and predicts current and proposed gains on the fitted plant (module docs).
/// `finger` is the finger's daemon configuration (its controller is the starting point and the
/// kind tuned). The outcome is returned whatever the validation says: [`PlantTuneOutcome::accept`]
/// and [`PlantTuneOutcome::fragment`] refuse ([`PlantTuneError::Refused`]) when it passes less
/// than `options.min_pass`.
pub fn tune_on_fitted(
    base: &Preset,
    ensemble: &FittedEnsemble,
    finger: &FingerConfig,
    options: &PlantTuneOptions,
    on_eval: &(dyn Fn(usize) + Sync),
) -> Result<PlantTuneOutcome, PlantTuneError> {
    let started = std::time::Instant::now();
    if options.finger >= FINGERS {
        return Err(invalid(
            "--finger",
            format!(
                "{}: expected 0..={} (the gripper has {FINGERS} fingers)",
                options.finger,
                FINGERS - 1
            ),
        ));
    }
    if !(options.min_pass > 0.0 && options.min_pass <= 1.0) {
        return Err(invalid(
            "--min-pass",
            format!("{}: expected a share in (0, 1]", options.min_pass),
        ));
    }
    if options.validation_seed == options.seed {
        return Err(invalid(
            "--validation-seed",
            format!(
                "{}: the tuning plants' seed; validation on the tuning plants says nothing about \
                 the real finger, pick another",
                options.seed
            ),
        ));
    }
    let b = options.budget;
    if b.plants == 0 || b.validation_plants == 0 {
        return Err(invalid(
            "--plants",
            "tuning and validation need at least one plant each".into(),
        ));
    }
    let preset = tuning_preset(base, ensemble, finger, options)?;
    let spread = &base.tune.ensemble;
    let plants = fitted_plants(&preset, ensemble, spread, options.seed, b.plants)?;
    let tune = tune_entry_on(&preset, 0, &plants, on_eval)?;
    let names: Vec<String> = tune.best.iter().map(|(n, _)| n.clone()).collect();
    // A value the search moved is rounded for a readable config; one it kept stays exact, so
    // the fragment does not "change" it.
    let rounded: Vec<f64> = read(&tune.entry.params, &names)
        .into_iter()
        .zip(read(&finger.controller, &names))
        .map(|(v, was)| if v == was { v } else { round_sig(v, 6) })
        .collect();
    let mut proposed = apply(&tune.entry.params, &names, &rounded);
    proposed
        .validate(preset.period_s())
        .map_err(|e| LabError::Finger {
            path: format!("finger[{}].controller (tuned)", options.finger),
            source: e.under("controller").into(),
        })?;
    let entry_of = |params: &ControllerParams| ControllerEntry {
        params: params.clone(),
        ..preset.controllers[0].clone()
    };
    let held_out = fitted_plants(
        &preset,
        ensemble,
        spread,
        options.validation_seed,
        b.validation_plants,
    )?;
    let mut validation = validate_gains(
        &preset,
        &entry_of(&proposed),
        &held_out,
        options.validation_seed,
    )?;
    let mut rejected_tuned = None;
    // Never propose gains that validate worse than the running ones: tuned gains below
    // `min_pass` give way to the current gains when those pass on the same plants (the fragment
    // then changes no gain). Only when both fail is the finger refused.
    if validation.pass_rate() < options.min_pass && proposed != finger.controller {
        let kept = validate_gains(
            &preset,
            &entry_of(&finger.controller),
            &held_out,
            options.validation_seed,
        )?;
        if kept.pass_rate() >= options.min_pass {
            rejected_tuned = Some(validation);
            validation = kept;
            proposed = finger.controller.clone();
        }
    }
    let prediction = predict(
        &preset,
        &[("current", &finger.controller), ("proposed", &proposed)],
    )?;
    Ok(PlantTuneOutcome {
        finger: options.finger,
        current: finger.controller.clone(),
        proposed,
        tune,
        validation,
        rejected_tuned,
        prediction,
        budget: b,
        seed: options.seed,
        sigma_scale: ensemble.sigma_scale,
        min_pass: options.min_pass,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Flattens a TOML value into dotted keys → leaf values.
fn flatten(prefix: &str, v: &toml::Value, out: &mut Vec<(String, toml::Value)>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&p, v, out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

fn to_value(p: &ControllerParams) -> Result<toml::Value, LabError> {
    toml::Value::try_from(p).map_err(|e| LabError::Invalid {
        path: "controller".into(),
        reason: format!("cannot write TOML: {e}"),
    })
}

/// The `controller` keys (dotted, below `controller`) whose value differs between `current` and
/// `proposed`, with the proposed value, in key order.
pub fn changed_keys(
    current: &ControllerParams,
    proposed: &ControllerParams,
) -> Result<Vec<(String, toml::Value)>, LabError> {
    let mut before = Vec::new();
    flatten("", &to_value(current)?, &mut before);
    let mut after = Vec::new();
    flatten("", &to_value(proposed)?, &mut after);
    Ok(after
        .into_iter()
        .filter(|(k, v)| !before.iter().any(|(bk, bv)| bk == k && bv == v))
        .collect())
}

/// The config fragment (module docs): `[[finger]]` tables for fingers 0..FINGERS, finger
/// `finger`'s with `controller.<key> = value` for each changed key, headed by `comment` lines.
pub fn fragment_toml(
    finger: usize,
    changes: &[(String, toml::Value)],
    comment: &str,
) -> Result<String, LabError> {
    let mut tables = vec![toml::Table::new(); FINGERS];
    let mine = tables.get_mut(finger).ok_or_else(|| LabError::Invalid {
        path: "--finger".into(),
        reason: format!("{finger}: expected 0..={}", FINGERS - 1),
    })?;
    let mut controller = toml::Table::new();
    for (key, value) in changes {
        let mut at = &mut controller;
        let parts: Vec<&str> = key.split('.').collect();
        for part in &parts[..parts.len() - 1] {
            at = at
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .ok_or_else(|| LabError::Invalid {
                    path: format!("controller.{key}"),
                    reason: "a key and a table of the same name".into(),
                })?;
        }
        at.insert(parts[parts.len() - 1].to_string(), value.clone());
    }
    if !controller.is_empty() {
        mine.insert("controller".into(), toml::Value::Table(controller));
    }
    let mut doc = toml::Table::new();
    doc.insert(
        "finger".into(),
        toml::Value::Array(tables.into_iter().map(toml::Value::Table).collect()),
    );
    let body = toml::to_string(&doc).map_err(|e| LabError::Invalid {
        path: "finger".into(),
        reason: format!("cannot write TOML: {e}"),
    })?;
    let head: String = comment
        .lines()
        .map(|l| {
            if l.is_empty() {
                "#\n".to_string()
            } else {
                format!("# {l}\n")
            }
        })
        .collect();
    Ok(format!("{head}{body}"))
}

impl PlantTuneOutcome {
    /// The keys the fragment changes (dotted, below `controller`).
    pub fn changes(&self) -> Result<Vec<(String, toml::Value)>, LabError> {
        changed_keys(&self.current, &self.proposed)
    }

    /// A summary of the run, one line each (the fragment's header and the CLI's report).
    pub fn summary(&self, plant_origin: &str) -> String {
        let b = &self.budget;
        let v = &self.validation;
        let mut s = format!(
            "Proposed by `tpg-sim tune --plant {plant_origin} --finger {}` ({} controller).\n\
             Tuned on {} plants drawn around the fitted plant (seed {}, fit sigma x {}; the \
             robust ensemble's spread where the fit says nothing): {} particles x {} iterations \
             (+1) = {} evaluations, J {:.2} -> {:.2} (worst plant {:.2} -> {:.2}).\n\
             Validated on {} other plants (seed {}): {} pass ({:.0} %) in {}.\n\
             Predicted on the fitted plant (current -> proposed):\n",
            self.finger,
            kind_name(self.proposed.kind),
            b.plants,
            self.seed,
            self.sigma_scale,
            b.particles,
            b.iterations,
            self.tune.evaluations,
            self.tune.start.total,
            self.tune.tuned.total,
            self.tune.start.worst,
            self.tune.tuned.worst,
            v.plants.len(),
            v.seed,
            v.passed(),
            v.pass_rate() * 100.0,
            v.scenarios.join(" + "),
        );
        if v.passed() < v.plants.len() {
            s.push_str(&format!("Validation failures: {}.\n", v.reasons(4)));
        }
        if let Some(r) = &self.rejected_tuned {
            s.push_str(&format!(
                "The searched gains passed on only {} of {} of those plants ({:.0} %, below \
                 --min-pass {}: {}), the current gains on {}: the current gains are kept.\n",
                r.passed(),
                r.plants.len(),
                r.pass_rate() * 100.0,
                self.min_pass,
                r.reasons(3),
                v.passed()
            ));
        }
        for (name, _) in &self.prediction.scenarios {
            let (Some(a), Some(b)) = (
                self.prediction.run(name, "current"),
                self.prediction.run(name, "proposed"),
            ) else {
                continue;
            };
            let opt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
            s.push_str(&format!(
                "  {name}: IAE {:.3} -> {:.3} mm*s, overshoot {} -> {} mm, settle {} -> {} s, \
                 max |e|/rho {:.3} -> {:.3}{}\n",
                a.metrics.iae,
                b.metrics.iae,
                opt(a.metrics.overshoot_mm.map(|o| o.max(0.0))),
                opt(b.metrics.overshoot_mm.map(|o| o.max(0.0))),
                opt(a.metrics.settle_s),
                opt(b.metrics.settle_s),
                a.metrics.peak_abs_z,
                b.metrics.peak_abs_z,
                match (&b.fault, b.limit_cycle_t_s) {
                    (Some(f), _) => format!(" (proposed faults {f})"),
                    (None, Some(t)) => format!(" (proposed limit-cycles from {t:.2} s)"),
                    _ => String::new(),
                }
            ));
        }
        s.push_str(&format!("{:.1} s wall.", self.wall_s));
        s
    }

    /// Ok when the proposed gains passed validation on at least `min_pass` of the plants, else
    /// [`PlantTuneError::Refused`] naming the failures.
    pub fn accept(&self) -> Result<(), PlantTuneError> {
        let v = &self.validation;
        if v.pass_rate() >= self.min_pass {
            return Ok(());
        }
        Err(PlantTuneError::Refused {
            finger: self.finger,
            passed: v.passed(),
            plants: v.plants.len(),
            seed: v.seed,
            min_pass: self.min_pass,
            reasons: v.reasons(4),
        })
    }

    /// The config fragment for the daemon ([`fragment_toml`]) headed by [`Self::summary`];
    /// refused unless [`Self::accept`].
    pub fn fragment(&self, plant_origin: &str) -> Result<String, PlantTuneError> {
        self.accept()?;
        Ok(fragment_toml(
            self.finger,
            &self.changes()?,
            &self.summary(plant_origin),
        )?)
    }
}
