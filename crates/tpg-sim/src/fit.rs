//! `tpg-sim fit`: the simulator's plant parameters for one finger, identified from a recording
//! (docs/lab.md, "Fitting", says how and how well).
//!
//! The record's valve setpoints (`valve_v`) are replayed through the simulator's plant
//! ([`FingerPlant`]) and the parameters of [`FitKey::ALL`] are chosen to minimise the weighted
//! squared error between the recorded and the simulated position and chamber pressures.
//!
//! **Multiple shooting.** A pneumatic cylinder integrates its valve command: replayed open loop
//! over a whole 30–60 s record, any error in friction or null offset turns into a drift that
//! swamps everything else. So the record is cut into short windows ([`FitOptions::window_s`],
//! 0.2 s), and each window's replay starts from the *recorded* state at its start: position,
//! a velocity estimated by a local least-squares slope of the position
//! ([`FitOptions::velocity_half_rows`]), both pressures (the transducer lag undone to first
//! order, p ≈ p_meas + τ·dp_meas/dt), and the spool, which no sensor sees, where the 15
//! setpoints before the window put it (they are replayed first). Within a window the errors
//! stay the model's, not an integrated drift's.
//!
//! **Timing.** The recording's row k carries the setpoint sent in period k and the feedback the
//! host received for it: the MCU's sample from `delay_ticks` periods earlier (the sensors'
//! `delay_ticks`, 1 by the timing contract, docs/architecture.md), i.e. the state before period
//! k − 1. The replay compares the simulated state after period k with row k + 1 + delay.
//! Pressures are compared after the transducer lag (first order, [`SensorParams`]), whose rise
//! time is one of the fitted parameters.
//!
//! **Cost.** mean over the windows' samples of (Δx/σx)² + (Δp_A/σp)² + (Δp_B/σp)², with
//! σx = [`FitOptions::position_scale_mm`] and σp = [`FitOptions::pressure_scale_kpa`].
//!
//! **Search.** argmin's Nelder–Mead on transformed parameters (logarithms of the positive ones,
//! scaled offsets of the signed ones, [`FitKey`] by [`FitKey`] below) so that a unit step means
//! about the same to each; several starts (the defaults, with the supply read off the record's
//! highest pressure, and seeded perturbations of it) run in parallel on rayon's threads (both
//! cores), then the best is restarted once with a fresh simplex (Nelder–Mead can stall on a
//! degenerate simplex).
//!
//! **Uncertainty.** Gauss–Newton at the optimum: J = ∂r/∂θ by central differences on all
//! windows; the covariance of θ is the window-clustered sandwich (JᵀJ)⁻¹ (Σ_w J_wᵀ r_w r_wᵀ J_w)
//! (JᵀJ)⁻¹, because the residuals within a window are strongly correlated (a wrong start
//! state shifts a whole window) and the plain s²·(JᵀJ)⁻¹ would treat 400 correlated samples as
//! 400 independent ones. σ in physical units follows through the transform's derivative.
//!
//! What is *not* fitted: the geometry (bore, rod, stroke, dead volumes: datasheet values), the
//! valve's conductance and opening curve beyond its first point (datasheet), thermodynamics,
//! and the end stops; they come from the base plant ([`FitOptions::base`], the defaults). The
//! valve model has no dead-zone key: the first point of its opening curve,
//! `valve.opening.offset_v[1]` (1 % opening at 0.36 V on the Festo curve), is what expresses a
//! dead zone and is the one fitted.

pub mod ident;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use argmin::core::{CostFunction, Executor, State};
use argmin::solver::neldermead::NelderMead;
use plotters::prelude::*;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use crate::fitted::{FitInfo, FitKey, FittedParameter, FittedPlant};
use crate::record::RecordError;
use crate::{FingerPlant, PlantParams, SensorParams};
use tpg_control::record::SampleRecord;

/// What `tpg-sim fit` does besides reading the record.
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    /// The finger to fit; None: the record's only finger.
    pub finger: Option<usize>,
    /// Replay window length, s. 0.2: long enough to hold a breakaway, a pulse and its coast, short
    /// enough that a closed-loop limit cycle replayed from an estimated start state stays in
    /// phase (the true plant replays to ~0.2–0.5 mm at 0.2 s, 0.3–1.4 mm at 0.4 s).
    pub window_s: f64,
    /// At most this many windows (evenly spread over the record) in the search; the RMS, the
    /// plot and the uncertainty use all of them. 48.
    pub search_windows: usize,
    /// Nelder–Mead starts (run in parallel). 2, one per core.
    pub starts: usize,
    /// Nelder–Mead iterations per start. 150.
    pub iterations: u64,
    /// Levenberg–Marquardt iterations of the polish from the best start. 20.
    pub polish_iterations: usize,
    /// Seed of the perturbed starts.
    pub seed: u64,
    /// Half-width of the least-squares slope that estimates a window's start velocity, rows.
    /// 2: a 5 ms span follows a piston in a closed-loop limit cycle (a wider one replays the true
    /// plant worse: its velocity lags the motion), at the price of ~15 mm/s of encoder
    /// quantisation noise that friction damps within a few ms.
    pub velocity_half_rows: usize,
    /// Position error that counts as much as `pressure_scale_kpa`, mm. 0.2.
    pub position_scale_mm: f64,
    /// Pressure error that counts as much as `position_scale_mm`, kPa. 5.
    pub pressure_scale_kpa: f64,
    /// The plant the parameters not fitted come from, and the first start. The defaults.
    pub base: PlantParams,
    /// The sensor table the lag is fitted into (its `delay_ticks` is the record's delay).
    pub base_sensors: SensorParams,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            finger: None,
            window_s: 0.2,
            search_windows: 48,
            starts: 2,
            iterations: 150,
            polish_iterations: 20,
            seed: 1,
            velocity_half_rows: 2,
            position_scale_mm: 0.2,
            pressure_scale_kpa: 5.0,
            base: PlantParams::default(),
            base_sensors: SensorParams::default(),
        }
    }
}

/// Why a fit could not be made: names the file, the finger, the column or the option.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// The record could not be read.
    #[error("{path}: {message}", path = path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        message: String,
    },
    /// The record is not a sample CSV.
    #[error("{path}: {source}", path = path.display())]
    Record {
        /// The file.
        path: PathBuf,
        /// The reader's error (line and column).
        source: RecordError,
    },
    /// The requested finger is not in the record, or none was given and there are several.
    #[error("{path}: {reason}", path = path.display())]
    Finger {
        /// The file.
        path: PathBuf,
        /// What is wrong (names `--finger` and the fingers the record has).
        reason: String,
    },
    /// The finger's rows cannot be replayed (a missing column, too short, no usable window).
    #[error("{path}: finger {finger}: {reason}", path = path.display())]
    Data {
        /// The file.
        path: PathBuf,
        /// The finger.
        finger: usize,
        /// What is missing.
        reason: String,
    },
    /// An option is out of range (names it).
    #[error("{option}: {reason}")]
    Option {
        /// The option, e.g. `--window-s`.
        option: String,
        /// What is allowed.
        reason: String,
    },
    /// The base plant is not valid.
    #[error("base plant: {0}")]
    Sim(#[from] crate::SimError),
    /// The search failed.
    #[error("fit: {0}")]
    Solver(String),
    /// Writing the fitted plant failed.
    #[error(transparent)]
    Fitted(#[from] crate::fitted::FittedError),
    /// Drawing the plot failed.
    #[error(transparent)]
    Plot(#[from] crate::plots::PlotError),
}

/// One finger's record as arrays, row by row (row k: setpoint of period k, feedback received).
#[derive(Debug, Clone)]
struct Series {
    t_s: Vec<f64>,
    valve_v: Vec<f64>,
    x_mm: Vec<f64>,
    pa_kpa: Vec<f64>,
    pb_kpa: Vec<f64>,
    /// Row k follows missing periods.
    gap: Vec<bool>,
    period_s: f64,
}

/// Periods of setpoints replayed before a window to bring the unmeasured spool to its state
/// (module docs, "Multiple shooting").
const SPOOL_PREROLL: usize = 15;

/// The half-width of the slope fits of the pressure rates: 4 periods (the pressure noise is 1 kPa, the lag 1.4 ms).
const PRESSURE_SLOPE_HALF_ROWS: usize = 4;

/// A replay window: periods `k0 .. k0 + len`, started from the recorded state at row `k0 + d`.
#[derive(Debug, Clone, Copy)]
struct Window {
    k0: usize,
    len: usize,
    x0_mm: f64,
    v0_mm_s: f64,
    pa0_kpa: f64,
    pb0_kpa: f64,
    dpa_kpa_s: f64,
    dpb_kpa_s: f64,
}

/// The mean of `y`: the value at the centre of a least-squares line through it.
fn mean(y: &[f64]) -> f64 {
    y.iter().sum::<f64>() / y.len() as f64
}

/// Least-squares slope of `y` over rows `c − h ..= c + h` (per row).
fn slope(y: &[f64], c: usize, h: usize) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    let m = mean(&y[c - h..=c + h]);
    for i in 0..=2 * h {
        let dx = i as f64 - h as f64;
        num += dx * (y[c - h + i] - m);
        den += dx * dx;
    }
    num / den
}

impl Series {
    fn from_rows(rows: &[SampleRecord]) -> Result<Series, String> {
        let mut rows: Vec<&SampleRecord> = rows.iter().collect();
        rows.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        if rows.len() < 100 {
            return Err(format!(
                "{} rows: a fit needs at least 100 (0.1 s at 1 kHz)",
                rows.len()
            ));
        }
        for (column, f) in [
            (
                "t_s",
                (|r: &SampleRecord| r.t_s) as fn(&SampleRecord) -> f64,
            ),
            ("valve_v", |r| r.valve_v),
            ("position_mm", |r| r.position_mm),
            ("pa_kpa", |r| r.pa_kpa),
            ("pb_kpa", |r| r.pb_kpa),
        ] {
            if rows.iter().all(|r| !f(r).is_finite()) {
                return Err(format!("column {column:?} is missing or empty"));
            }
        }
        let mut dt: Vec<f64> = rows
            .windows(2)
            .map(|w| w[1].t_s - w[0].t_s)
            .filter(|d| d.is_finite() && *d > 0.0)
            .collect();
        dt.sort_by(f64::total_cmp);
        let period_s = dt.get(dt.len() / 2).copied().unwrap_or(f64::NAN);
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err("t_s does not increase: no control period".into());
        }
        let gap = rows
            .iter()
            .enumerate()
            .map(|(i, r)| {
                r.after_gap()
                    || (i > 0 && (r.t_s - rows[i - 1].t_s - period_s).abs() > 0.5 * period_s)
            })
            .collect();
        Ok(Series {
            t_s: rows.iter().map(|r| r.t_s).collect(),
            valve_v: rows.iter().map(|r| r.valve_v).collect(),
            x_mm: rows.iter().map(|r| r.position_mm).collect(),
            pa_kpa: rows.iter().map(|r| r.pa_kpa).collect(),
            pb_kpa: rows.iter().map(|r| r.pb_kpa).collect(),
            gap,
            period_s,
        })
    }

    fn len(&self) -> usize {
        self.t_s.len()
    }

    fn usable(&self, i: usize) -> bool {
        self.valve_v[i].is_finite()
            && self.x_mm[i].is_finite()
            && self.pa_kpa[i].is_finite()
            && self.pb_kpa[i].is_finite()
    }

    /// Consecutive windows of `len` periods where every row used is known and no gap
    /// interrupts them.
    fn windows(&self, len: usize, delay: usize, h: usize) -> Vec<Window> {
        let mut out = Vec::new();
        let mut k0 = h + SPOOL_PREROLL + 1;
        while k0 + len + delay + h < self.len() {
            let r0 = k0 + delay;
            let rows = (k0 - SPOOL_PREROLL - 1).min(r0 - h)..=(k0 + len + delay).max(r0 + h);
            if let Some(bad) = rows.clone().rev().find(|&i| !self.usable(i) || self.gap[i]) {
                // Start again after the bad row.
                k0 = bad + h + SPOOL_PREROLL + 1;
                continue;
            }
            let ph = PRESSURE_SLOPE_HALF_ROWS;
            let per_s = 1.0 / self.period_s;
            out.push(Window {
                k0,
                len,
                x0_mm: self.x_mm[r0],
                v0_mm_s: slope(&self.x_mm, r0, h) * per_s,
                pa0_kpa: self.pa_kpa[r0],
                pb0_kpa: self.pb_kpa[r0],
                dpa_kpa_s: slope(&self.pa_kpa, r0, ph) * per_s,
                dpb_kpa_s: slope(&self.pb_kpa, r0, ph) * per_s,
            });
            k0 += len;
        }
        out
    }

    /// Robust estimate of the pressure noise, kPa: the median absolute first difference of both
    /// pressures / (√2 · 0.6745) (noise only: the signal changes little in one period).
    fn pressure_noise_kpa(&self) -> f64 {
        let mut d: Vec<f64> = (1..self.len())
            .flat_map(|i| {
                [
                    self.pa_kpa[i] - self.pa_kpa[i - 1],
                    self.pb_kpa[i] - self.pb_kpa[i - 1],
                ]
            })
            .filter(|v| v.is_finite())
            .map(f64::abs)
            .collect();
        if d.is_empty() {
            return 0.0;
        }
        d.sort_by(f64::total_cmp);
        d[d.len() / 2] / (std::f64::consts::SQRT_2 * 0.6745)
    }
}

/// A window's replay: recorded and simulated position and pressures per sample.
#[derive(Debug, Clone, Default)]
struct Trace {
    t_s: Vec<f64>,
    x_rec: Vec<f64>,
    x_sim: Vec<f64>,
    pa_rec: Vec<f64>,
    pa_sim: Vec<f64>,
    pb_rec: Vec<f64>,
    pb_sim: Vec<f64>,
}

/// Everything the cost needs: the series, its windows and the weights.
struct Problem<'a> {
    series: &'a Series,
    windows: Vec<Window>,
    delay: usize,
    base: PlantParams,
    base_sensors: SensorParams,
    inv_sx: f64,
    inv_sp: f64,
    evaluations: AtomicU64,
}

/// Cost of a plant the simulator refuses (or that blows up): worse than any replay.
const REFUSED_COST: f64 = 1e12;

impl Problem<'_> {
    /// Replays `w` with `plant` / `sensors`; None if the plant cannot be built or started there.
    fn replay(
        &self,
        plant: &mut FingerPlant,
        lag_keep: f64,
        tau_s: f64,
        w: &Window,
        trace: Option<&mut Trace>,
        residuals: &mut Vec<f64>,
    ) -> bool {
        let s = self.series;
        let d = self.delay;
        let atm = plant.atm_pa();
        let stroke = plant.stroke_mm();
        let (floor, ceiling) = (
            plant.params().pressure_floor_kpa * 1e3,
            plant.params().pressure_ceiling_kpa * 1e3,
        );
        let p_abs =
            |meas: f64, rate: f64| (atm + 1e3 * (meas + tau_s * rate)).clamp(floor, ceiling);
        let (x0, p1, p2) = (
            w.x0_mm.clamp(0.0, stroke),
            p_abs(w.pa0_kpa, w.dpa_kpa_s),
            p_abs(w.pb0_kpa, w.dpb_kpa_s),
        );
        // The spool is not measured: replay the setpoints of the periods before the window
        // (the spool settles within ~11 ms: ζ = 0.7 at 80 Hz) from the recorded state, then
        // restart the piston and chambers from it with the spool where those setpoints put it.
        let pre = w.k0 - SPOOL_PREROLL;
        if plant
            .set_rest_state(x0, p1, p2, s.valve_v[pre - 1])
            .is_err()
        {
            return false;
        }
        for k in pre..w.k0 {
            plant.tick(s.valve_v[k]);
        }
        if plant.set_motion_state(x0, w.v0_mm_s, p1, p2).is_err() {
            return false;
        }
        let mut filt = [w.pa0_kpa, w.pb0_kpa];
        let mut trace = trace;
        for k in w.k0..w.k0 + w.len {
            plant.tick(s.valve_v[k]);
            let (p1, p2) = plant.pressures_pa();
            for (f, p) in filt.iter_mut().zip([p1, p2]) {
                *f = lag_keep * *f + (1.0 - lag_keep) * (p - atm) * 1e-3;
            }
            let x = plant.position_mm();
            let r = k + 1 + d;
            if !(x.is_finite() && filt[0].is_finite() && filt[1].is_finite()) {
                return false;
            }
            residuals.push((x - s.x_mm[r]) * self.inv_sx);
            residuals.push((filt[0] - s.pa_kpa[r]) * self.inv_sp);
            residuals.push((filt[1] - s.pb_kpa[r]) * self.inv_sp);
            if let Some(t) = trace.as_deref_mut() {
                t.t_s.push(s.t_s[r]);
                t.x_rec.push(s.x_mm[r]);
                t.x_sim.push(x);
                t.pa_rec.push(s.pa_kpa[r]);
                t.pa_sim.push(filt[0]);
                t.pb_rec.push(s.pb_kpa[r]);
                t.pb_sim.push(filt[1]);
            }
        }
        true
    }

    /// Residuals of every window in `windows` (by index into `self.windows`), one Vec per
    /// window; None if the parameters give no valid plant.
    fn residuals(
        &self,
        plant: &PlantParams,
        sensors: &SensorParams,
        windows: &[usize],
    ) -> Option<Vec<Vec<f64>>> {
        self.evaluations.fetch_add(1, Ordering::Relaxed);
        let proto = FingerPlant::new(plant).ok()?;
        let (keep, tau_s) = lag(sensors.pressure_rise_ms, self.series.period_s);
        windows
            .iter()
            .map(|&i| {
                let mut p = proto.clone();
                let mut r = Vec::with_capacity(3 * self.windows[i].len);
                self.replay(&mut p, keep, tau_s, &self.windows[i], None, &mut r)
                    .then_some(r)
            })
            .collect()
    }

    fn cost(&self, plant: &PlantParams, sensors: &SensorParams, windows: &[usize]) -> f64 {
        match self.residuals(plant, sensors, windows) {
            Some(r) => {
                let n: usize = r.iter().map(Vec::len).sum();
                let sse: f64 = r.iter().flatten().map(|v| v * v).sum();
                if n == 0 || !sse.is_finite() {
                    REFUSED_COST
                } else {
                    sse / n as f64
                }
            }
            None => REFUSED_COST,
        }
    }
}

/// The sensor lag as the filter's keep factor per period and its time constant, s (the
/// sensors' first-order model: τ = rise / ln 9).
fn lag(rise_ms: f64, period_s: f64) -> (f64, f64) {
    if rise_ms > 0.0 {
        let tau = rise_ms * 1e-3 / 9f64.ln();
        ((-period_s / tau).exp(), tau)
    } else {
        (0.0, 0.0)
    }
}

/// The search coordinates: θ_i = transform of the key's value (module docs).
#[derive(Debug, Clone, Copy)]
enum Transform {
    /// θ = ln(v + shift) (positive quantities; a shift where 0 is a valid value).
    Log { shift: f64 },
    /// θ = v / scale.
    Linear { scale: f64 },
    /// Static friction: θ = ln(Fs/Fc − 1 + 0.01), so Fs ≥ Fc always.
    StaticRatio,
}

fn transform(k: FitKey) -> Transform {
    match k {
        FitKey::Supply
        | FitKey::CoulombFriction
        | FitKey::StribeckVelocity
        | FitKey::MovingMass
        | FitKey::DeadZone => Transform::Log { shift: 0.0 },
        FitKey::Viscous => Transform::Log { shift: 10.0 },
        FitKey::Leakage => Transform::Log { shift: 0.003 },
        FitKey::SensorLag => Transform::Log { shift: 0.3 },
        FitKey::StaticFriction => Transform::StaticRatio,
        FitKey::Gravity | FitKey::ExternalLoad => Transform::Linear { scale: 20.0 },
        FitKey::NullOffset => Transform::Linear { scale: 0.1 },
    }
}

/// The parameter vector θ of `plant` / `sensors`, in [`FitKey::ALL`] order.
fn encode(plant: &PlantParams, sensors: &SensorParams) -> Vec<f64> {
    FitKey::ALL
        .iter()
        .map(|&k| {
            let v = k.get(plant, sensors);
            match transform(k) {
                Transform::Log { shift } => (v + shift).max(1e-12).ln(),
                Transform::Linear { scale } => v / scale,
                Transform::StaticRatio => {
                    let fc = plant.piston.coulomb_friction_n.max(1e-9);
                    (v / fc - 1.0 + 0.01).max(1e-12).ln()
                }
            }
        })
        .collect()
}

/// The plant and sensors of θ: `base` with each key set (clipped to its range).
fn decode(
    theta: &[f64],
    base: &PlantParams,
    sensors: &SensorParams,
) -> (PlantParams, SensorParams) {
    let mut p = base.clone();
    let mut s = sensors.clone();
    let value = |i: usize, k: FitKey, fc: f64| match transform(k) {
        Transform::Log { shift } => theta[i].clamp(-700.0, 700.0).exp() - shift,
        Transform::Linear { scale } => theta[i] * scale,
        Transform::StaticRatio => {
            fc * (1.0 + (theta[i].clamp(-700.0, 700.0).exp() - 0.01).max(0.0))
        }
    };
    // Coulomb before static: static is relative to it.
    let ic = FitKey::ALL
        .iter()
        .position(|&k| k == FitKey::CoulombFriction)
        .unwrap_or(0);
    FitKey::CoulombFriction.set_clipped(&mut p, &mut s, value(ic, FitKey::CoulombFriction, 0.0));
    let fc = p.piston.coulomb_friction_n;
    for (i, &k) in FitKey::ALL.iter().enumerate() {
        if k != FitKey::CoulombFriction {
            k.set_clipped(&mut p, &mut s, value(i, k, fc));
        }
    }
    (p, s)
}

/// d(value)/dθ at θ_i, for σ in physical units.
fn dvalue_dtheta(k: FitKey, theta_i: f64, value: f64, fc: f64) -> f64 {
    match transform(k) {
        Transform::Log { .. } => theta_i.exp(),
        Transform::Linear { scale } => scale,
        Transform::StaticRatio => {
            if value > fc {
                fc * theta_i.exp()
            } else {
                0.0
            }
        }
    }
}

/// The initial simplex step per coordinate: 0.3 in the logarithms (±35 %), one scale unit in
/// the linear ones (20 N, 0.1 V).
fn simplex_step(k: FitKey) -> f64 {
    match transform(k) {
        Transform::Log { .. } | Transform::StaticRatio => 0.3,
        Transform::Linear { .. } => 1.0,
    }
}

struct Cost<'a, 'b> {
    problem: &'a Problem<'b>,
    windows: &'a [usize],
}

impl CostFunction for Cost<'_, '_> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, theta: &Self::Param) -> Result<Self::Output, argmin::core::Error> {
        let (p, s) = decode(theta, &self.problem.base, &self.problem.base_sensors);
        Ok(self.problem.cost(&p, &s, self.windows))
    }
}

fn nelder_mead(
    problem: &Problem<'_>,
    windows: &[usize],
    start: Vec<f64>,
    scale: f64,
    iterations: u64,
) -> Result<(Vec<f64>, f64), FitError> {
    let mut simplex = vec![start.clone()];
    for (i, &k) in FitKey::ALL.iter().enumerate() {
        let mut v = start.clone();
        v[i] += scale * simplex_step(k);
        simplex.push(v);
    }
    let solver = NelderMead::new(simplex)
        .with_sd_tolerance(1e-7)
        .map_err(|e| FitError::Solver(e.to_string()))?;
    let res = Executor::new(Cost { problem, windows }, solver)
        .configure(|s| s.max_iters(iterations))
        .run()
        .map_err(|e| FitError::Solver(e.to_string()))?;
    let state = res.state();
    let best = state
        .get_best_param()
        .cloned()
        .ok_or_else(|| FitError::Solver("Nelder–Mead returned no point".into()))?;
    Ok((best, state.get_best_cost()))
}

/// Flat residuals of θ over `windows`, None if the plant is refused.
fn flat_residuals(problem: &Problem<'_>, theta: &[f64], windows: &[usize]) -> Option<Vec<f64>> {
    let (p, s) = decode(theta, &problem.base, &problem.base_sensors);
    problem
        .residuals(&p, &s, windows)
        .map(|r| r.into_iter().flatten().collect())
}

fn mean_square(r: &[f64]) -> f64 {
    if r.is_empty() {
        return REFUSED_COST;
    }
    let c = r.iter().map(|v| v * v).sum::<f64>() / r.len() as f64;
    if c.is_finite() {
        c
    } else {
        REFUSED_COST
    }
}

/// The polish after the starts: Levenberg–Marquardt on the residuals, the Jacobian by forward
/// differences (its columns in parallel), the damping λ·diag(JᵀJ) raised ×4 on a rejected step
/// and lowered ÷3 on an accepted one. Stops after `iterations`, when a step gains less than
/// 1e-5 of the cost, or when no damping helps. Returns the best θ and its cost.
fn levenberg_marquardt(
    problem: &Problem<'_>,
    windows: &[usize],
    mut theta: Vec<f64>,
    iterations: usize,
) -> (Vec<f64>, f64) {
    let n = theta.len();
    let Some(mut r) = flat_residuals(problem, &theta, windows) else {
        return (theta, REFUSED_COST);
    };
    let mut cost = mean_square(&r);
    let mut lambda = 1e-2;
    let h = 1e-3;
    for _ in 0..iterations {
        let cols: Vec<Option<Vec<f64>>> = (0..n)
            .into_par_iter()
            .map(|j| {
                let mut t = theta.clone();
                t[j] += h;
                let rj = flat_residuals(problem, &t, windows)?;
                (rj.len() == r.len()).then(|| rj.iter().zip(&r).map(|(a, b)| (a - b) / h).collect())
            })
            .collect();
        if cols.iter().any(Option::is_none) {
            break;
        }
        let cols: Vec<Vec<f64>> = cols.into_iter().flatten().collect();
        let mut a = vec![vec![0.0; n]; n];
        let mut g = vec![0.0; n];
        for p in 0..n {
            g[p] = cols[p].iter().zip(&r).map(|(x, y)| x * y).sum();
            for q in p..n {
                let v: f64 = cols[p].iter().zip(&cols[q]).map(|(x, y)| x * y).sum();
                a[p][q] = v;
                a[q][p] = v;
            }
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut m = a.clone();
            for (i, row) in m.iter_mut().enumerate() {
                row[i] += lambda * a[i][i].max(1e-12);
            }
            let Some(mi) = invert(&m) else {
                lambda *= 4.0;
                continue;
            };
            let trial: Vec<f64> = (0..n)
                .map(|i| theta[i] - (0..n).map(|j| mi[i][j] * g[j]).sum::<f64>())
                .collect();
            match flat_residuals(problem, &trial, windows) {
                Some(rt) if mean_square(&rt) < cost => {
                    let c = mean_square(&rt);
                    let gain = (cost - c) / cost;
                    theta = trial;
                    r = rt;
                    cost = c;
                    lambda = (lambda / 3.0).max(1e-7);
                    improved = gain > 1e-5;
                    break;
                }
                _ => lambda *= 4.0,
            }
        }
        if !improved {
            break;
        }
    }
    (theta, cost)
}

/// A fitted parameter's estimate and 1σ, and the truth when the caller knows it.
#[derive(Debug, Clone, PartialEq)]
pub struct ParameterFit {
    /// The key.
    pub key: FitKey,
    /// The fitted value.
    pub value: f64,
    /// 1σ (window-clustered Gauss–Newton, module docs).
    pub sigma: f64,
}

/// What a fit produced.
#[derive(Debug, Clone)]
pub struct FitReport {
    /// The fitted plant as written to `plant.toml`.
    pub fitted: FittedPlant,
    /// Each parameter with its σ, in [`FitKey::ALL`] order.
    pub parameters: Vec<ParameterFit>,
    /// RMS position error of the replay over all windows, mm.
    pub rms_position_mm: f64,
    /// RMS pressure error (both chambers) over all windows, kPa.
    pub rms_pressure_kpa: f64,
    /// The same for the starting plant (the base with the supply read off the record).
    pub start_rms: (f64, f64),
    /// Windows replayed (all) and used in the search.
    pub windows: (usize, usize),
    /// Window length, s.
    pub window_s: f64,
    /// Cost of each start's result, then of the restart.
    pub start_costs: Vec<f64>,
    /// Cost evaluations (each a replay of the search windows).
    pub evaluations: u64,
    /// Wall time of the fit, s.
    pub wall_s: f64,
    traces: Vec<Trace>,
}

/// Fits `opts.finger` (or the only finger) of `records`; `record_name` goes into `[fit]` and
/// `path` names the record in errors.
pub fn fit_records(
    records: &[SampleRecord],
    path: &Path,
    record_name: &str,
    opts: &FitOptions,
) -> Result<FitReport, FitError> {
    let started = Instant::now();
    check_options(opts)?;
    let finger = pick_finger(records, path, opts.finger)?;
    let rows = crate::record::finger_records(records, finger);
    let data_err = |reason: String| FitError::Data {
        path: path.to_path_buf(),
        finger,
        reason,
    };
    let series = Series::from_rows(&rows).map_err(data_err)?;
    let mut base = opts.base.clone();
    base.period_s = series.period_s;
    base.validate()?;
    let mut base_sensors = opts.base_sensors.clone();
    base_sensors.pressure_noise_kpa = series.pressure_noise_kpa().min(100.0);
    base_sensors.validate()?;
    let delay = base_sensors.delay_ticks as usize;
    let len = ((opts.window_s / series.period_s).round() as usize).max(10);
    let windows = series.windows(len, delay, opts.velocity_half_rows.max(1));
    if windows.is_empty() {
        return Err(data_err(format!(
            "no {} s stretch of known valve_v, position_mm, pa_kpa and pb_kpa without a gap",
            opts.window_s
        )));
    }
    let problem = Problem {
        series: &series,
        windows,
        delay,
        base: base.clone(),
        base_sensors: base_sensors.clone(),
        inv_sx: 1.0 / opts.position_scale_mm,
        inv_sp: 1.0 / opts.pressure_scale_kpa,
        evaluations: AtomicU64::new(0),
    };
    let n_win = problem.windows.len();
    let all: Vec<usize> = (0..n_win).collect();
    let search: Vec<usize> = if n_win <= opts.search_windows {
        all.clone()
    } else {
        (0..opts.search_windows)
            .map(|i| i * n_win / opts.search_windows)
            .collect()
    };
    // First start: the base plant with the supply at the highest pressure recorded (a wide
    // open valve against a held piston fills a chamber to the supply).
    let mut start_plant = base.clone();
    let mut start_sensors = base_sensors.clone();
    let p_max = series
        .pa_kpa
        .iter()
        .chain(&series.pb_kpa)
        .copied()
        .filter(|v| v.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    if p_max > 50.0 {
        FitKey::Supply.set_clipped(&mut start_plant, &mut start_sensors, p_max);
    }
    let theta0 = encode(&start_plant, &start_sensors);
    let start_rms = rms(&problem, &start_plant, &start_sensors, &all);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(opts.seed);
    let starts: Vec<Vec<f64>> = (0..opts.starts)
        .map(|i| {
            let mut t = theta0.clone();
            if i > 0 {
                for (j, &k) in FitKey::ALL.iter().enumerate() {
                    t[j] += simplex_step(k) * rng.gen_range(-1.0..1.0);
                }
            }
            t
        })
        .collect();
    let results: Vec<Result<(Vec<f64>, f64), FitError>> = starts
        .into_par_iter()
        .map(|s| nelder_mead(&problem, &search, s, 1.0, opts.iterations))
        .collect();
    let mut start_costs = Vec::new();
    let mut best: Option<(Vec<f64>, f64)> = None;
    for r in results {
        let (t, c) = r?;
        start_costs.push(c);
        if best.as_ref().is_none_or(|b| c < b.1) {
            best = Some((t, c));
        }
    }
    let (theta, _) = best.ok_or_else(|| FitError::Solver("no start".into()))?;
    let (theta, cost) = levenberg_marquardt(&problem, &search, theta, opts.polish_iterations);
    start_costs.push(cost);
    let (plant, mut sensors) = decode(&theta, &base, &base_sensors);
    let sigmas = uncertainty(&problem, &theta, &all);
    let (rms_position_mm, rms_pressure_kpa, traces) = replay_all(&problem, &plant, &sensors, &all);
    let parameters: Vec<ParameterFit> = FitKey::ALL
        .iter()
        .zip(&sigmas)
        .map(|(&key, &sigma)| ParameterFit {
            key,
            value: key.get(&plant, &sensors),
            sigma,
        })
        .collect();
    sensors.pressure_noise_kpa = base_sensors.pressure_noise_kpa;
    let fitted = FittedPlant {
        fit: FitInfo {
            record: record_name.to_string(),
            finger,
            rms_position_mm,
            rms_pressure_kpa,
        },
        plant,
        sensors,
        parameters: parameters
            .iter()
            .map(|p| FittedParameter {
                key: p.key.key().into(),
                value: p.value,
                sigma: p.sigma,
                unit: p.key.unit().into(),
            })
            .collect(),
    };
    Ok(FitReport {
        fitted,
        parameters,
        rms_position_mm,
        rms_pressure_kpa,
        start_rms,
        windows: (n_win, search.len()),
        window_s: len as f64 * series.period_s,
        start_costs,
        evaluations: problem.evaluations.load(Ordering::Relaxed),
        wall_s: started.elapsed().as_secs_f64(),
        traces,
    })
}

/// The replay of `plant` / `sensors` on `records` with the windows a fit with `opts` would use
/// (all of them): (cost, RMS position mm, RMS pressure kPa). For comparing a fit with the truth
/// when it is known (the lab, the tests).
pub fn replay_error(
    records: &[SampleRecord],
    opts: &FitOptions,
    plant: &PlantParams,
    sensors: &SensorParams,
) -> Result<(f64, f64, f64), FitError> {
    let path = Path::new("record");
    let finger = pick_finger(records, path, opts.finger)?;
    let rows = crate::record::finger_records(records, finger);
    let series = Series::from_rows(&rows).map_err(|reason| FitError::Data {
        path: path.to_path_buf(),
        finger,
        reason,
    })?;
    let delay = sensors.delay_ticks as usize;
    let len = ((opts.window_s / series.period_s).round() as usize).max(10);
    let problem = Problem {
        windows: series.windows(len, delay, opts.velocity_half_rows.max(1)),
        series: &series,
        delay,
        base: plant.clone(),
        base_sensors: sensors.clone(),
        inv_sx: 1.0 / opts.position_scale_mm,
        inv_sp: 1.0 / opts.pressure_scale_kpa,
        evaluations: AtomicU64::new(0),
    };
    let all: Vec<usize> = (0..problem.windows.len()).collect();
    let cost = problem.cost(plant, sensors, &all);
    let (x, p) = rms(&problem, plant, sensors, &all);
    Ok((cost, x, p))
}

fn check_options(o: &FitOptions) -> Result<(), FitError> {
    let bad = |option: &str, reason: &str| {
        Err(FitError::Option {
            option: option.into(),
            reason: reason.into(),
        })
    };
    if !(o.window_s.is_finite() && o.window_s >= 0.02 && o.window_s <= 10.0) {
        return bad("--window-s", "0.02–10 s");
    }
    if o.starts == 0 || o.starts > 64 {
        return bad("--starts", "1–64");
    }
    if o.search_windows == 0 {
        return bad("--search-windows", "≥ 1");
    }
    if o.iterations == 0 {
        return bad("--iterations", "≥ 1");
    }
    for (name, v) in [
        ("position_scale_mm", o.position_scale_mm),
        ("pressure_scale_kpa", o.pressure_scale_kpa),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return bad(name, "a finite value > 0");
        }
    }
    Ok(())
}

/// The finger to fit: `want` if the record has it, else the only one.
fn pick_finger(
    records: &[SampleRecord],
    path: &Path,
    want: Option<usize>,
) -> Result<usize, FitError> {
    let mut have: Vec<usize> = records.iter().filter_map(|r| r.finger_index()).collect();
    have.sort_unstable();
    have.dedup();
    let list = if have.is_empty() {
        "none (no row has a finger column)".to_string()
    } else {
        have.iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(", ")
    };
    let err = |reason: String| FitError::Finger {
        path: path.to_path_buf(),
        reason,
    };
    match want {
        Some(f) if have.contains(&f) => Ok(f),
        Some(f) => Err(err(format!(
            "--finger {f}: the record has no rows of finger {f} (it has: {list})"
        ))),
        None if have.len() == 1 => Ok(have[0]),
        None => Err(err(format!(
            "the record has fingers {list}: choose one with --finger"
        ))),
    }
}

/// RMS position (mm) and pressure (kPa) error over `windows`.
fn rms(
    problem: &Problem<'_>,
    plant: &PlantParams,
    sensors: &SensorParams,
    windows: &[usize],
) -> (f64, f64) {
    let (x, p, _) = replay_all(problem, plant, sensors, windows);
    (x, p)
}

fn replay_all(
    problem: &Problem<'_>,
    plant: &PlantParams,
    sensors: &SensorParams,
    windows: &[usize],
) -> (f64, f64, Vec<Trace>) {
    let Ok(proto) = FingerPlant::new(plant) else {
        return (f64::NAN, f64::NAN, Vec::new());
    };
    let (keep, tau_s) = lag(sensors.pressure_rise_ms, problem.series.period_s);
    let traces: Vec<Trace> = windows
        .par_iter()
        .map(|&i| {
            let mut p = proto.clone();
            let mut t = Trace::default();
            let mut r = Vec::new();
            problem.replay(
                &mut p,
                keep,
                tau_s,
                &problem.windows[i],
                Some(&mut t),
                &mut r,
            );
            t
        })
        .collect();
    let (mut sx, mut sp, mut n) = (0.0, 0.0, 0usize);
    for t in &traces {
        for i in 0..t.t_s.len() {
            sx += (t.x_sim[i] - t.x_rec[i]).powi(2);
            sp += 0.5 * ((t.pa_sim[i] - t.pa_rec[i]).powi(2) + (t.pb_sim[i] - t.pb_rec[i]).powi(2));
            n += 1;
        }
    }
    let n = n.max(1) as f64;
    ((sx / n).sqrt(), (sp / n).sqrt(), traces)
}

/// 1σ of each parameter in physical units (module docs, "Uncertainty"). NaN where the
/// parameter is not identifiable (a singular JᵀJ direction).
fn uncertainty(problem: &Problem<'_>, theta: &[f64], windows: &[usize]) -> Vec<f64> {
    let n = theta.len();
    let base = &problem.base;
    let bs = &problem.base_sensors;
    let h = 1e-3;
    // Central differences, each column evaluated in parallel.
    let columns: Vec<Option<Vec<Vec<f64>>>> = (0..n)
        .into_par_iter()
        .map(|j| {
            let mut tp = theta.to_vec();
            tp[j] += h;
            let mut tm = theta.to_vec();
            tm[j] -= h;
            let (pp, sp) = decode(&tp, base, bs);
            let (pm, sm) = decode(&tm, base, bs);
            let rp = problem.residuals(&pp, &sp, windows)?;
            let rm = problem.residuals(&pm, &sm, windows)?;
            Some(
                rp.iter()
                    .zip(&rm)
                    .map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y) / (2.0 * h)).collect())
                    .collect(),
            )
        })
        .collect();
    let (p0, s0) = decode(theta, base, bs);
    let Some(r0) = problem.residuals(&p0, &s0, windows) else {
        return vec![f64::NAN; n];
    };
    if columns.iter().any(Option::is_none) {
        return vec![f64::NAN; n];
    }
    let cols: Vec<Vec<Vec<f64>>> = columns.into_iter().flatten().collect();
    let mut a = vec![vec![0.0; n]; n];
    let mut b = vec![vec![0.0; n]; n];
    for (w, rw) in r0.iter().enumerate() {
        let mut g = vec![0.0; n];
        for i in 0..rw.len() {
            for p in 0..n {
                g[p] += cols[p][w][i] * rw[i];
                for q in 0..n {
                    a[p][q] += cols[p][w][i] * cols[q][w][i];
                }
            }
        }
        for p in 0..n {
            for q in 0..n {
                b[p][q] += g[p] * g[q];
            }
        }
    }
    let Some(ai) = invert(&a) else {
        return vec![f64::NAN; n];
    };
    let fc = p0.piston.coulomb_friction_n;
    (0..n)
        .map(|i| {
            let mut v = 0.0;
            for p in 0..n {
                for q in 0..n {
                    v += ai[i][p] * b[p][q] * ai[q][i];
                }
            }
            let k = FitKey::ALL[i];
            let value = k.get(&p0, &s0);
            let dv = dvalue_dtheta(k, theta[i], value, fc);
            let s = v.max(0.0).sqrt() * dv.abs();
            if s.is_finite() {
                s
            } else {
                f64::NAN
            }
        })
        .collect()
}

/// Inverse of a symmetric positive semi-definite matrix by Gauss–Jordan with partial pivoting,
/// after a ridge of 1e-10 × the largest diagonal entry (a direction the data does not see then
/// gets a huge, not an infinite, variance). None if still singular.
fn invert(a: &[Vec<f64>]) -> Option<Vec<Vec<f64>>> {
    let n = a.len();
    let ridge = 1e-10 * a.iter().enumerate().map(|(i, r)| r[i]).fold(0.0, f64::max);
    let mut m: Vec<Vec<f64>> = a
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let mut row = r.clone();
            row[i] += ridge;
            row.extend((0..n).map(|j| if i == j { 1.0 } else { 0.0 }));
            row
        })
        .collect();
    for c in 0..n {
        let p = (c..n).max_by(|&x, &y| m[x][c].abs().total_cmp(&m[y][c].abs()))?;
        if m[p][c].abs() < 1e-300 {
            return None;
        }
        m.swap(c, p);
        let d = m[c][c];
        for v in m[c].iter_mut() {
            *v /= d;
        }
        let pivot = m[c].clone();
        for (r, row) in m.iter_mut().enumerate() {
            let f = row[c];
            if r != c && f != 0.0 {
                for (x, y) in row.iter_mut().zip(&pivot) {
                    *x -= f * y;
                }
            }
        }
    }
    Some(m.into_iter().map(|r| r[n..].to_vec()).collect())
}

impl FitReport {
    /// The table `tpg-sim fit` prints: each parameter with its σ, the replay's RMS errors
    /// (fitted and at the start), the windows and the wall time.
    pub fn table(&self) -> String {
        let mut s = format!("{:<32} {:>12} {:>12}  unit\n", "parameter", "value", "1σ");
        for p in &self.parameters {
            s += &format!(
                "{:<32} {:>12.5} {:>12.5}  {}\n",
                p.key.key(),
                p.value,
                p.sigma,
                p.key.unit()
            );
        }
        s += &format!(
            "replay RMS: position {:.3} mm, pressure {:.2} kPa (start: {:.3} mm, {:.2} kPa)\n",
            self.rms_position_mm, self.rms_pressure_kpa, self.start_rms.0, self.start_rms.1
        );
        s += &format!(
            "{} windows of {:.2} s ({} in the search), {} starts, {} evaluations, {:.1} s wall on {} threads",
            self.windows.0,
            self.window_s,
            self.windows.1,
            self.start_costs.len().saturating_sub(1),
            self.evaluations,
            self.wall_s,
            rayon::current_num_threads()
        );
        s
    }

    /// Draws recorded vs simulated (each window's replay) position and pressures into a PNG.
    pub fn plot(&self, path: &Path, title: &str) -> Result<(), crate::plots::PlotError> {
        plot_traces(path, title, &self.traces).map_err(|message| crate::plots::PlotError {
            path: path.to_path_buf(),
            message,
        })
    }
}

fn plot_traces(path: &Path, title: &str, traces: &[Trace]) -> Result<(), String> {
    crate::plots::ensure_font()?;
    if traces.iter().all(|t| t.t_s.is_empty()) {
        return Err("no replayed window to plot".into());
    }
    let ts = traces.iter().flat_map(|t| t.t_s.iter().copied());
    let t0 = ts.clone().fold(f64::INFINITY, f64::min);
    let t1 = ts.fold(f64::NEG_INFINITY, f64::max).max(t0 + 1e-3);
    let span = |f: &dyn Fn(&Trace) -> Vec<f64>| {
        let v: Vec<f64> = traces
            .iter()
            .flat_map(f)
            .filter(|v| v.is_finite())
            .collect();
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let pad = ((hi - lo) * 0.05).max(1e-3);
        (lo - pad, hi + pad)
    };
    let root = BitMapBackend::new(path, (1500, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let root = root
        .titled(title, ("sans-serif", 22))
        .map_err(|e| e.to_string())?;
    let panels = root.split_evenly((2, 1));
    type Pick = fn(&Trace) -> &Vec<f64>;
    /// Caption, unit, y range, and (recorded, simulated, colour) per line.
    type Panel = (
        &'static str,
        &'static str,
        (f64, f64),
        Vec<(Pick, Pick, RGBColor)>,
    );
    let sets: [Panel; 2] = [
        (
            "position: recorded (black), replayed per window (red)",
            "mm",
            span(&|t: &Trace| t.x_rec.iter().chain(&t.x_sim).copied().collect()),
            vec![(|t| &t.x_rec, |t| &t.x_sim, RGBColor(210, 30, 30))],
        ),
        (
            "chamber pressures: recorded (grey), replayed A (green), B (orange)",
            "kPa",
            span(&|t: &Trace| {
                t.pa_rec
                    .iter()
                    .chain(&t.pa_sim)
                    .chain(&t.pb_rec)
                    .chain(&t.pb_sim)
                    .copied()
                    .collect()
            }),
            vec![
                (|t| &t.pa_rec, |t| &t.pa_sim, RGBColor(20, 150, 40)),
                (|t| &t.pb_rec, |t| &t.pb_sim, RGBColor(230, 120, 0)),
            ],
        ),
    ];
    for (area, (caption, unit, (y0, y1), lines)) in panels.iter().zip(sets) {
        let mut chart = ChartBuilder::on(area)
            .caption(caption, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(t0..t1, y0..y1)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("t (s)")
            .y_desc(unit)
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| e.to_string())?;
        for (rec, sim, colour) in lines {
            let rec_colour = if unit == "mm" {
                BLACK.mix(0.8)
            } else {
                BLACK.mix(0.35)
            };
            for t in traces {
                chart
                    .draw_series(LineSeries::new(
                        t.t_s.iter().copied().zip(rec(t).iter().copied()),
                        rec_colour.stroke_width(1),
                    ))
                    .map_err(|e| e.to_string())?;
                chart
                    .draw_series(LineSeries::new(
                        t.t_s
                            .iter()
                            .copied()
                            .zip(sim(t).iter().map(|v| v.clamp(y0, y1))),
                        colour.stroke_width(2),
                    ))
                    .map_err(|e| e.to_string())?;
            }
        }
    }
    root.present().map_err(|e| e.to_string())
}

/// `tpg-sim fit`: reads `record`, fits, writes `out` (and the plot `plot`, default `out` with
/// `.png`), returns the report (the caller prints its table).
pub fn fit_cli(
    record: &Path,
    out: &Path,
    plot: Option<&Path>,
    opts: &FitOptions,
) -> Result<FitReport, FitError> {
    let file = std::fs::File::open(record).map_err(|e| FitError::Io {
        path: record.to_path_buf(),
        message: e.to_string(),
    })?;
    let records = crate::record::read_csv(std::io::BufReader::new(file)).map_err(|source| {
        FitError::Record {
            path: record.to_path_buf(),
            source,
        }
    })?;
    let name = record.display().to_string();
    let report = fit_records(&records, record, &name, opts)?;
    report.fitted.save(out)?;
    let plot_path = plot.map_or_else(|| out.with_extension("png"), Path::to_path_buf);
    report.plot(
        &plot_path,
        &format!("tpg-sim fit: {} finger {}", name, report.fitted.fit.finger),
    )?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transform_round_trips() {
        let mut p = PlantParams::default();
        p.load.external_push_n = -40.0;
        p.valve.null_offset_v = 0.15;
        p.piston.viscous_n_s_m = 0.0;
        let s = SensorParams::default();
        let theta = encode(&p, &s);
        let (q, t) = decode(&theta, &PlantParams::default(), &s);
        for k in FitKey::ALL {
            let (a, b) = (k.get(&p, &s), k.get(&q, &t));
            assert!(
                (a - b).abs() <= 1e-9 * a.abs().max(1.0),
                "{}: {a} vs {b}",
                k.key()
            );
        }
    }

    #[test]
    fn invert_inverts() {
        let a = vec![
            vec![4.0, 1.0, 0.5],
            vec![1.0, 3.0, 0.2],
            vec![0.5, 0.2, 2.0],
        ];
        let ai = invert(&a).unwrap();
        for (i, row) in a.iter().enumerate() {
            for j in 0..3 {
                let v: f64 = row.iter().zip(&ai).map(|(x, r)| x * r[j]).sum();
                assert!((v - f64::from(u8::from(i == j))).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn slope_of_a_line() {
        let y: Vec<f64> = (0..30).map(|i| 2.0 + 0.5 * i as f64).collect();
        assert!((slope(&y, 10, 8) - 0.5).abs() < 1e-12);
    }
}
