//! The tuner: searches one controller entry's parameters on the simulated plant with argmin's
//! particle swarm, the swarm's evaluations spread over both cores (argmin's `rayon` feature).
//!
//! The paper tuned by hand and notes that FOPID's five parameters make that hard; tuning all three
//! controllers with the same objective and the same budget (particles × (iterations + 1)
//! evaluations) makes the comparison fair. The objective of one parameter set is a sum over the
//! scenarios the entry runs in ([`ObjectiveWeights`]):
//!
//! J = Σ_s [ w_itae·ITAE + w_os·overshoot_mm + w_viol·(time outside the bound, s)
//!           + w_du·Σ|Δu| + w_fault·(the finger faulted) ]
//!
//! With `[tune.ensemble] count = n > 0` the candidate is scored on n plants drawn around the
//! nominal one ([`super::ensemble`]): J_j as above on plant j, and the candidate's cost is the
//! configured risk of (J_1 … J_n), CVaR at 85 % by default (the mean of the worst 15 % of the
//! plants) or mean + k·worst. The plants, and their sensor noise, are drawn once per run from the
//! ensemble seed, so every candidate sees the same plants (common random numbers) and the
//! particles' costs differ only by their parameters. The plants of one candidate run in parallel
//! (rayon), as do the particles.
//!
//! The bound term counts only for controllers that have a bound (CPPC, ACRPPC): the plain FOPID
//! knows no envelope, and penalising it for leaving one it never sees would shape it by a
//! constraint the paper does not impose on it. A parameter set the controller rejects (e.g.
//! ρ∞ ≥ ρ0) costs `w_fault` times ten.
//!
//! Which parameters are searched, and within which bounds, is configuration (`[tune.bounds.KIND]`
//! in the preset): any of `kp, ki, kd, lambda, mu` (the FOPID), `rho0_mm, rho_inf_mm` (the
//! envelope of CPPC/ACRPPC), `t0_s, beta1, beta2` (AC-PPF) and `decay_per_s` (exponential PPF).
//! The swarm starts from random positions plus the entry's current parameters, so the result is
//! never worse than the starting point.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

use argmin::core::{CostFunction, Executor, State};
use argmin::solver::particleswarm::{Particle, ParticleSwarm};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ensemble::EnsembleConfig;
use super::{run_one, ControllerEntry, LabError, Preset};
use tpg_control::{ControllerKind, ControllerParams};

/// Weights of the objective (module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjectiveWeights {
    /// Per mm·s² of ITAE. Default 1.
    pub itae: f64,
    /// Per mm of overshoot (step scenarios). Default 10: 0.1 mm of overshoot costs as much as
    /// 1 mm·s² of ITAE, about what a good 30 mm step accumulates in total.
    pub overshoot_per_mm: f64,
    /// Per second spent outside the prescribed bound (CPPC/ACRPPC only). Default 200: 10 ms
    /// outside costs 2, more than most ITAE differences between good sets.
    pub violation_per_s: f64,
    /// Per volt of Σ|Δu| (valve chatter). Default 0: not part of the objective; raise it to
    /// trade tracking for a calmer valve.
    pub u_variation_per_v: f64,
    /// For a run in which the finger faulted. Default 1e4.
    pub fault: f64,
}

impl Default for ObjectiveWeights {
    fn default() -> Self {
        Self {
            itae: 1.0,
            overshoot_per_mm: 10.0,
            violation_per_s: 200.0,
            u_variation_per_v: 0.0,
            fault: 1e4,
        }
    }
}

/// Search bounds per kind: parameter name → [low, high].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KindBounds {
    /// For `kind = "fopid"` (gains act on e in mm).
    pub fopid: BTreeMap<String, [f64; 2]>,
    /// For `kind = "cppc"` (gains act on ε).
    pub cppc: BTreeMap<String, [f64; 2]>,
    /// For `kind = "acrppc"` (gains act on ε).
    pub acrppc: BTreeMap<String, [f64; 2]>,
}

fn bounds(entries: &[(&str, f64, f64)]) -> BTreeMap<String, [f64; 2]> {
    entries
        .iter()
        .map(|&(k, lo, hi)| (k.to_string(), [lo, hi]))
        .collect()
}

impl Default for KindBounds {
    /// Wide boxes around what is stable on the default plant (tried by hand: FOPID Kp above
    /// ~0.3 V/mm and ACRPPC Kp above ~3 V per unit ε limit-cycle with small ρ∞ on this
    /// 1400 l/min valve), so the tuner finds the edge itself; widened once after a first
    /// tuning round left the sine optima on the Kp, Ki, μ, t0 and β2 edges. Orders span the
    /// fractional range.
    /// ρ∞ is capped at the paper's 4 mm (Table 3): it is the specification (the largest
    /// steady-state error allowed), and a tuner free to widen it would buy a smaller bound
    /// penalty by loosening the requirement.
    fn default() -> Self {
        let fopid_part = [("lambda", 0.05, 1.0), ("mu", 0.01, 1.0)];
        let mut fopid = bounds(&[("kp", 0.001, 2.0), ("ki", 0.0, 20.0), ("kd", 0.0, 0.1)]);
        fopid.extend(bounds(&fopid_part));
        let mut cppc = bounds(&[
            ("kp", 0.001, 20.0),
            ("ki", 0.0, 100.0),
            ("kd", 0.0, 2.0),
            ("rho_inf_mm", 0.5, 4.0),
            ("decay_per_s", 1.0, 30.0),
        ]);
        cppc.extend(bounds(&fopid_part));
        let mut acrppc = bounds(&[
            ("kp", 0.001, 20.0),
            ("ki", 0.0, 100.0),
            ("kd", 0.0, 2.0),
            ("rho_inf_mm", 0.5, 4.0),
            ("t0_s", 0.01, 1.0),
            ("beta2", 0.1, 6.0),
        ]);
        acrppc.extend(bounds(&fopid_part));
        Self {
            fopid,
            cppc,
            acrppc,
        }
    }
}

impl KindBounds {
    /// The bounds for `kind`.
    pub fn of(&self, kind: ControllerKind) -> &BTreeMap<String, [f64; 2]> {
        match kind {
            ControllerKind::Fopid => &self.fopid,
            ControllerKind::Cppc => &self.cppc,
            ControllerKind::Acrppc => &self.acrppc,
        }
    }
}

/// Tuner settings: budget, seed, objective, bounds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TuneConfig {
    /// Swarm size. Default 32.
    pub particles: usize,
    /// Swarm iterations after the initial evaluation. Default 40 (32 × 41 = 1312 evaluations).
    pub iterations: u64,
    /// Seed of the swarm's random numbers. Default 1.
    pub seed: u64,
    /// The objective's weights.
    pub objective: ObjectiveWeights,
    /// Search bounds per kind.
    pub bounds: KindBounds,
    /// The plant ensemble each candidate is scored on (count 0: the nominal plant alone).
    pub ensemble: EnsembleConfig,
}

impl Default for TuneConfig {
    fn default() -> Self {
        Self {
            particles: 32,
            iterations: 40,
            seed: 1,
            objective: ObjectiveWeights::default(),
            bounds: KindBounds::default(),
            ensemble: EnsembleConfig::default(),
        }
    }
}

/// Where a tunable parameter lives, and for which kinds.
fn param_slot<'a>(p: &'a mut ControllerParams, name: &str) -> Option<&'a mut f64> {
    let kind = p.kind;
    let envelope = kind != ControllerKind::Fopid;
    Some(match name {
        "kp" => &mut p.fopid.kp,
        "ki" => &mut p.fopid.ki,
        "kd" => &mut p.fopid.kd,
        "lambda" => &mut p.fopid.lambda,
        "mu" => &mut p.fopid.mu,
        "rho0_mm" if kind == ControllerKind::Acrppc => &mut p.ac_ppf.rho0_mm,
        "rho_inf_mm" if kind == ControllerKind::Acrppc => &mut p.ac_ppf.rho_inf_mm,
        "rho0_mm" if envelope => &mut p.conventional_ppf.rho0_mm,
        "rho_inf_mm" if envelope => &mut p.conventional_ppf.rho_inf_mm,
        "t0_s" if kind == ControllerKind::Acrppc => &mut p.ac_ppf.t0_s,
        "beta1" if kind == ControllerKind::Acrppc => &mut p.ac_ppf.beta1,
        "beta2" if kind == ControllerKind::Acrppc => &mut p.ac_ppf.beta2,
        "decay_per_s" if kind == ControllerKind::Cppc => &mut p.conventional_ppf.decay_per_s,
        _ => return None,
    })
}

/// `base` with the named parameters set to `x`.
pub fn apply(base: &ControllerParams, names: &[String], x: &[f64]) -> ControllerParams {
    let mut p = base.clone();
    for (n, v) in names.iter().zip(x) {
        if let Some(slot) = param_slot(&mut p, n) {
            *slot = *v;
        }
    }
    p
}

/// The current values of the named parameters in `p`.
pub fn read(p: &ControllerParams, names: &[String]) -> Vec<f64> {
    let mut p = p.clone();
    names
        .iter()
        .map(|n| param_slot(&mut p, n).map_or(f64::NAN, |v| *v))
        .collect()
}

impl TuneConfig {
    /// Checks budget and bounds (names known for the kind, low < high, and each end accepted by
    /// the controller's own validation); paths are `tune.…`.
    pub fn validate(&self, period_s: f64) -> Result<(), LabError> {
        let invalid = |path: String, reason: String| LabError::Invalid { path, reason };
        if !(2..=10_000).contains(&self.particles) {
            return Err(invalid(
                "tune.particles".into(),
                format!("{}: expected 2..=10000", self.particles),
            ));
        }
        if self.iterations > 100_000 {
            return Err(invalid(
                "tune.iterations".into(),
                format!("{}: expected at most 100000", self.iterations),
            ));
        }
        self.ensemble.validate("tune.ensemble")?;
        let o = &self.objective;
        for (k, v) in [
            ("itae", o.itae),
            ("overshoot_per_mm", o.overshoot_per_mm),
            ("violation_per_s", o.violation_per_s),
            ("u_variation_per_v", o.u_variation_per_v),
            ("fault", o.fault),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    format!("tune.objective.{k}"),
                    format!("{v}: expected a finite weight >= 0"),
                ));
            }
        }
        for kind in [
            ControllerKind::Fopid,
            ControllerKind::Cppc,
            ControllerKind::Acrppc,
        ] {
            let k = kind_name(kind);
            let base = ControllerParams {
                kind,
                ..ControllerParams::default()
            };
            for (name, [lo, hi]) in self.bounds.of(kind) {
                let path = format!("tune.bounds.{k}.{name}");
                let mut probe = base.clone();
                if param_slot(&mut probe, name).is_none() {
                    return Err(invalid(path, format!("not a tunable parameter of {k}")));
                }
                if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                    return Err(invalid(path, format!("[{lo}, {hi}]: expected low < high")));
                }
                for v in [*lo, *hi] {
                    let mut p = base.clone();
                    if let Some(slot) = param_slot(&mut p, name) {
                        *slot = v;
                    }
                    // Envelope sizes are checked against each other at evaluation time only.
                    if name.starts_with("rho") {
                        continue;
                    }
                    p.validate(period_s)
                        .map_err(|e| invalid(path.clone(), format!("{v} is not accepted: {e}")))?;
                }
            }
        }
        Ok(())
    }

    /// Evaluations one tuning run spends: particles × (iterations + 1).
    pub fn budget(&self) -> usize {
        self.particles * (self.iterations as usize + 1)
    }
}

/// The preset's name of a kind.
pub fn kind_name(kind: ControllerKind) -> &'static str {
    match kind {
        ControllerKind::Fopid => "fopid",
        ControllerKind::Cppc => "cppc",
        ControllerKind::Acrppc => "acrppc",
    }
}

/// The objective of one entry over its scenarios.
pub struct Objective<'a> {
    preset: &'a Preset,
    /// The presets of the ensemble's plants; empty: the nominal plant alone.
    plants: Vec<Preset>,
    entry: &'a ControllerEntry,
    names: Vec<String>,
    scenarios: Vec<usize>,
    evaluations: AtomicUsize,
    /// Control periods simulated (for the simulator's speed).
    ticks: AtomicU64,
    on_eval: &'a (dyn Fn(usize) + Sync),
}

/// The parts of J for one parameter set.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ObjectiveParts {
    /// Σ ITAE, mm·s².
    pub itae: f64,
    /// Σ overshoot, mm.
    pub overshoot_mm: f64,
    /// Σ time outside the bound, s (0 for FOPID by design).
    pub outside_s: f64,
    /// Σ Σ|Δu|, V.
    pub u_variation_v: f64,
    /// Runs that faulted (summed over the plants).
    pub faults: u32,
    /// The weighted total J (on an ensemble: the configured risk of the plants' J; the other
    /// fields are then means over the plants, except `faults`).
    pub total: f64,
    /// Plants scored (0: the nominal plant alone).
    pub plants: usize,
    /// The largest J of a single plant (J itself on the nominal plant).
    pub worst: f64,
}

impl<'a> Objective<'a> {
    /// The objective for `entry` of `preset`, over the bounds configured for its kind and the
    /// plants of `[tune.ensemble]`. Fails if a drawn plant is rejected by the simulator.
    pub fn new(
        preset: &'a Preset,
        entry: &'a ControllerEntry,
        on_eval: &'a (dyn Fn(usize) + Sync),
    ) -> Result<Self, LabError> {
        let e = &preset.tune.ensemble;
        let plants = e
            .draws(e.seed, e.count)
            .iter()
            .map(|d| d.apply(preset))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self::with_plants(preset, entry, plants, on_eval))
    }

    /// The objective for `entry` of `preset` scored on the given `plants` (presets differing from
    /// `preset` in their plant, sensors and noise seed) instead of the `[tune.ensemble]` draws:
    /// an ensemble from another source, e.g. the fitted plant's uncertainty
    /// ([`super::plant_tune`]). Empty: the nominal plant alone.
    pub fn with_plants(
        preset: &'a Preset,
        entry: &'a ControllerEntry,
        plants: Vec<Preset>,
        on_eval: &'a (dyn Fn(usize) + Sync),
    ) -> Self {
        let names = preset
            .tune
            .bounds
            .of(entry.kind())
            .keys()
            .cloned()
            .collect();
        let scenarios = preset
            .scenarios
            .iter()
            .enumerate()
            .filter(|(_, s)| entry.runs_in(&s.name))
            .map(|(i, _)| i)
            .collect();
        Self {
            preset,
            plants,
            entry,
            names,
            scenarios,
            evaluations: AtomicUsize::new(0),
            ticks: AtomicU64::new(0),
            on_eval,
        }
    }

    /// The searched parameter names, in vector order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// J and its parts for the parameter vector `x`.
    pub fn evaluate(&self, x: &[f64]) -> ObjectiveParts {
        let n = self.evaluations.fetch_add(1, Ordering::Relaxed) + 1;
        let parts = self.parts(x);
        (self.on_eval)(n);
        parts
    }

    fn parts(&self, x: &[f64]) -> ObjectiveParts {
        let w = &self.preset.tune.objective;
        let params = apply(&self.entry.params, &self.names, x);
        if params.validate(self.preset.period_s()).is_err() {
            return ObjectiveParts {
                faults: 1,
                total: w.fault * 10.0,
                plants: self.plants.len(),
                worst: w.fault * 10.0,
                ..ObjectiveParts::default()
            };
        }
        let entry = ControllerEntry {
            params,
            ..self.entry.clone()
        };
        if self.plants.is_empty() {
            let mut p = self.plant_parts(self.preset, &entry);
            p.worst = p.total;
            return p;
        }
        let per_plant: Vec<ObjectiveParts> = self
            .plants
            .par_iter()
            .map(|plant| self.plant_parts(plant, &entry))
            .collect();
        let n = per_plant.len() as f64;
        let totals: Vec<f64> = per_plant.iter().map(|p| p.total).collect();
        let mean = |f: fn(&ObjectiveParts) -> f64| per_plant.iter().map(f).sum::<f64>() / n;
        let mut total = self.preset.tune.ensemble.risk.of(&totals);
        if !total.is_finite() {
            total = w.fault * 10.0;
        }
        ObjectiveParts {
            itae: mean(|p| p.itae),
            overshoot_mm: mean(|p| p.overshoot_mm),
            outside_s: mean(|p| p.outside_s),
            u_variation_v: mean(|p| p.u_variation_v),
            faults: per_plant.iter().map(|p| p.faults).sum(),
            total,
            plants: per_plant.len(),
            worst: totals.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }

    /// J of `entry` on one plant (`plant` is the preset or an ensemble member).
    fn plant_parts(&self, plant: &Preset, entry: &ControllerEntry) -> ObjectiveParts {
        let w = &self.preset.tune.objective;
        let mut parts = ObjectiveParts::default();
        let bounded = entry.kind() != ControllerKind::Fopid;
        let period_s = self.preset.period_s();
        for &i in &self.scenarios {
            match run_one(plant, i, entry, false) {
                Ok(r) => {
                    let m = &r.metrics;
                    self.ticks.fetch_add(m.samples, Ordering::Relaxed);
                    parts.itae += m.itae;
                    parts.overshoot_mm += m.overshoot_mm.unwrap_or(0.0);
                    if bounded {
                        parts.outside_s += (1.0 - m.inside_bounds) * m.samples as f64 * period_s;
                    }
                    parts.u_variation_v += m.u_variation_v;
                    if r.fault.is_some() {
                        parts.faults += 1;
                    }
                }
                Err(_) => parts.faults += 1,
            }
        }
        parts.total = w.itae * parts.itae
            + w.overshoot_per_mm * parts.overshoot_mm
            + w.violation_per_s * parts.outside_s
            + w.u_variation_per_v * parts.u_variation_v
            + w.fault * f64::from(parts.faults);
        if !parts.total.is_finite() {
            parts.total = w.fault * 10.0;
        }
        parts
    }
}

impl CostFunction for Objective<'_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, x: &Self::Param) -> Result<Self::Output, argmin::core::Error> {
        Ok(self.evaluate(x).total)
    }
}

/// The outcome of tuning one entry.
#[derive(Debug, Clone, PartialEq)]
pub struct TuneResult {
    /// The entry with the best parameters found.
    pub entry: ControllerEntry,
    /// The searched names and their best values.
    pub best: Vec<(String, f64)>,
    /// J at the starting parameters.
    pub start: ObjectiveParts,
    /// J at the best parameters.
    pub tuned: ObjectiveParts,
    /// Evaluations spent.
    pub evaluations: usize,
    /// Wall time, s.
    pub wall_s: f64,
    /// Simulated time over all evaluations, s (simulated_s / wall_s is the simulator's speed).
    pub simulated_s: f64,
}

/// Tunes `preset.controllers[entry_index]` with the preset's `[tune]` settings. `on_eval` gets
/// the running count of evaluations (from worker threads).
pub fn tune_entry(
    preset: &Preset,
    entry_index: usize,
    on_eval: &(dyn Fn(usize) + Sync),
) -> Result<TuneResult, LabError> {
    let e = &preset.tune.ensemble;
    let plants = e
        .draws(e.seed, e.count)
        .iter()
        .map(|d| d.apply(preset))
        .collect::<Result<Vec<_>, _>>()?;
    tune_entry_on(preset, entry_index, &plants, on_eval)
}

/// [`tune_entry`] on the given `plants` instead of the `[tune.ensemble]` draws (see
/// [`Objective::with_plants`]); the preset's budget, seed, objective, bounds and risk apply.
pub fn tune_entry_on(
    preset: &Preset,
    entry_index: usize,
    plants: &[Preset],
    on_eval: &(dyn Fn(usize) + Sync),
) -> Result<TuneResult, LabError> {
    let started = std::time::Instant::now();
    let entry = preset
        .controllers
        .get(entry_index)
        .ok_or_else(|| LabError::Invalid {
            path: "controller".into(),
            reason: format!("no controller number {entry_index}"),
        })?;
    let cfg = &preset.tune;
    let objective = Objective::with_plants(preset, entry, plants.to_vec(), on_eval);
    let names = objective.names().to_vec();
    if names.is_empty() {
        return Err(LabError::Invalid {
            path: format!("tune.bounds.{}", kind_name(entry.kind())),
            reason: "no parameter to tune".into(),
        });
    }
    let bounds = cfg.bounds.of(entry.kind());
    let lo: Vec<f64> = names.iter().map(|n| bounds[n][0]).collect();
    let hi: Vec<f64> = names.iter().map(|n| bounds[n][1]).collect();
    let start_x: Vec<f64> = read(&entry.params, &names)
        .iter()
        .zip(lo.iter().zip(&hi))
        .map(|(v, (l, h))| {
            if v.is_finite() {
                v.clamp(*l, *h)
            } else {
                0.5 * (l + h)
            }
        })
        .collect();

    // The initial swarm: the entry's own parameters plus random positions, evaluated in
    // parallel; velocities uniform in ±(hi − lo) as argmin's own initialisation.
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(cfg.seed);
    let mut positions = vec![start_x.clone()];
    let mut velocities = Vec::new();
    for k in 0..cfg.particles {
        if k > 0 {
            positions.push(
                lo.iter()
                    .zip(&hi)
                    .map(|(l, h)| rng.gen_range(*l..=*h))
                    .collect(),
            );
        }
        velocities.push(
            lo.iter()
                .zip(&hi)
                .map(|(l, h)| rng.gen_range(-(h - l)..=(h - l)))
                .collect::<Vec<f64>>(),
        );
    }
    let parts: Vec<ObjectiveParts> = positions
        .par_iter()
        .map(|x| objective.evaluate(x))
        .collect();
    let start = parts[0];
    let population: Vec<Particle<Vec<f64>, f64>> = positions
        .into_iter()
        .zip(velocities)
        .zip(&parts)
        .map(|((x, v), p)| Particle::new(x, p.total, v))
        .collect();

    let solver = ParticleSwarm::new((lo, hi), cfg.particles)
        .with_rng_generator(rand::rngs::StdRng::seed_from_u64(cfg.seed.wrapping_add(1)));
    let result = Executor::new(objective, solver)
        .configure(|state| state.population(population).max_iters(cfg.iterations))
        .timer(false)
        .run()
        .map_err(|e| LabError::Invalid {
            path: "tune".into(),
            reason: format!("the particle swarm failed: {e}"),
        })?;
    let best_x = result
        .state()
        .get_best_param()
        .map(|p| p.position.clone())
        .unwrap_or(start_x);
    let objective = &result.problem;
    let evaluations = objective
        .problem
        .as_ref()
        .map_or(0, |o| o.evaluations.load(Ordering::Relaxed));
    let ticks = objective
        .problem
        .as_ref()
        .map_or(0, |o| o.ticks.load(Ordering::Relaxed));
    let params = apply(&entry.params, &names, &best_x);
    let tuned_entry = ControllerEntry {
        params,
        ..entry.clone()
    };
    // Re-evaluate the winner for its parts (quietly).
    let quiet = |_: usize| {};
    let tuned = Objective::with_plants(preset, &tuned_entry, plants.to_vec(), &quiet)
        .parts(&read(&tuned_entry.params, &names));
    Ok(TuneResult {
        best: names.iter().cloned().zip(best_x).collect(),
        entry: tuned_entry,
        start,
        tuned,
        evaluations,
        wall_s: started.elapsed().as_secs_f64(),
        simulated_s: ticks as f64 * preset.period_s(),
    })
}

/// The TOML snippet for a tuned entry: a `[[controller]]` table ready to paste into a preset,
/// headed by comments giving the objective, budget, wall time and J before/after.
pub fn snippet(preset: &Preset, results: &[TuneResult]) -> Result<String, LabError> {
    #[derive(Serialize)]
    struct Wrapper<'a> {
        controller: Vec<&'a ControllerEntry>,
    }
    let body = toml::to_string(&Wrapper {
        controller: results.iter().map(|r| &r.entry).collect(),
    })
    .map_err(|e| LabError::Invalid {
        path: "controller".into(),
        reason: format!("cannot write TOML: {e}"),
    })?;
    let w = &preset.tune.objective;
    let e = &preset.tune.ensemble;
    let plants = if e.count == 0 {
        "the nominal plant".to_string()
    } else {
        format!(
            "an ensemble of {} plants (seed {}; supply +/-{:.0} %, static/Coulomb friction \
             +/-{:.0}/{:.0} %, mass +/-{:.0} %, load +/-{} N, valve null +/-{} V, noise x1..{}, \
             +0..{} delay ticks), cost = {} of the plants' J",
            e.count,
            e.seed,
            e.supply_rel * 100.0,
            e.static_friction_rel * 100.0,
            e.coulomb_friction_rel * 100.0,
            e.moving_mass_rel * 100.0,
            e.external_load_n,
            e.valve_null_offset_v,
            e.noise_scale_max,
            e.extra_delay_ticks,
            e.risk.describe()
        )
    };
    let mut head = format!(
        "# Tuned by `tpg-sim tune` on preset {:?}: particle swarm, {} particles x {} iterations \
         (+1 initial) = {} evaluations per entry, seed {}.\n# Objective: {}*ITAE + {}*overshoot_mm \
         + {}*s_outside_bound + {}*sum|du| + {}*faults, on {}.\n",
        preset.name,
        preset.tune.particles,
        preset.tune.iterations,
        preset.tune.budget(),
        preset.tune.seed,
        w.itae,
        w.overshoot_per_mm,
        w.violation_per_s,
        w.u_variation_per_v,
        w.fault,
        plants
    );
    for r in results {
        head.push_str(&format!(
            "# {} ({}), scenarios {:?}: J {:.4} -> {:.4} (ITAE {:.4} -> {:.4}, overshoot {:.3} -> \
             {:.3} mm, outside {:.4} -> {:.4} s; worst plant J {:.4} -> {:.4}), {} evaluations \
             in {:.1} s wall.\n",
            r.entry.name,
            kind_name(r.entry.kind()),
            r.entry.scenarios,
            r.start.total,
            r.tuned.total,
            r.start.itae,
            r.tuned.itae,
            r.start.overshoot_mm,
            r.tuned.overshoot_mm,
            r.start.outside_s,
            r.tuned.outside_s,
            r.start.worst,
            r.tuned.worst,
            r.evaluations,
            r.wall_s
        ));
    }
    Ok(format!("{head}\n{body}"))
}

/// `tpg-sim tune`: tunes every entry of `kind` in the preset (each over its own scenarios, each
/// with the full budget), optionally overriding the budget, and returns the snippet.
pub fn tune_kind(
    preset: &mut Preset,
    kind: ControllerKind,
    budget: Option<(usize, u64)>,
    on_eval: &(dyn Fn(usize) + Sync),
) -> Result<(Vec<TuneResult>, String), LabError> {
    if let Some((particles, iterations)) = budget {
        preset.tune.particles = particles;
        preset.tune.iterations = iterations;
        preset.tune.validate(preset.period_s())?;
    }
    let indices: Vec<usize> = preset
        .controllers
        .iter()
        .enumerate()
        .filter(|(_, c)| c.kind() == kind)
        .map(|(i, _)| i)
        .collect();
    if indices.is_empty() {
        return Err(LabError::Invalid {
            path: "--controller".into(),
            reason: format!(
                "preset {:?} has no controller of kind {}",
                preset.name,
                kind_name(kind)
            ),
        });
    }
    let mut results = Vec::new();
    for i in indices {
        results.push(tune_entry(preset, i, on_eval)?);
    }
    let text = snippet(preset, &results)?;
    Ok((results, text))
}

/// `tpg-sim tune`: loads the preset, tunes every entry of `kind` with a progress bar on stderr,
/// prints each result's summary there and returns the snippet.
pub fn tune_cli(
    preset_path: &std::path::Path,
    kind: ControllerKind,
    budget: Option<(usize, u64)>,
    plants: Option<usize>,
) -> Result<String, LabError> {
    let mut preset = Preset::load(preset_path)?;
    if let Some(n) = plants {
        preset.tune.ensemble.count = n;
        preset.validate().map_err(|e| match e {
            LabError::Invalid { path, reason } if path == "tune.ensemble.count" => {
                LabError::Invalid {
                    path: "--plants".into(),
                    reason,
                }
            }
            other => other,
        })?;
    }
    let entries = preset
        .controllers
        .iter()
        .filter(|c| c.kind() == kind)
        .count() as u64;
    let per_entry = budget.map_or(preset.tune.budget(), |(p, i)| p * (i as usize + 1)) as u64;
    eprintln!(
        "tuning {} {} entr{} of preset {:?}: {} evaluations each on {} plant(s), on {} threads",
        entries,
        kind_name(kind),
        if entries == 1 { "y" } else { "ies" },
        preset.name,
        per_entry,
        preset.tune.ensemble.count.max(1),
        rayon::current_num_threads()
    );
    let bar = indicatif::ProgressBar::new(per_entry * entries);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} evaluations {elapsed} (eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (results, text) = tune_kind(&mut preset, kind, budget, &|_| bar.inc(1))?;
    bar.finish_and_clear();
    for r in &results {
        eprintln!(
            "{}: J {:.4} -> {:.4} in {} evaluations on {} plant(s), {:.1} s wall, {:.0} s \
             simulated ({:.0} simulated s per wall s); {}",
            r.entry.name,
            r.start.total,
            r.tuned.total,
            r.evaluations,
            r.tuned.plants.max(1),
            r.wall_s,
            r.simulated_s,
            r.simulated_s / r.wall_s.max(1e-9),
            r.best
                .iter()
                .map(|(n, v)| format!("{n} = {v:.4}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    Ok(text)
}
