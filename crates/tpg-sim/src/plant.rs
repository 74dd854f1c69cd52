//! One finger's physics, integrated one control period at a time.
//!
//! State: piston position and velocity, both chamber pressures, and four mass integrals (a
//! ledger of what went through the valve, for conservation tests). The spool is advanced by its
//! exact transition matrix (`valve.rs`). The valve command is held over each period and the
//! period is split into classical RK4 sub-steps.
//!
//! Why at most 20 sub-steps at 1 ms (h = 50 µs): the stiffest mode is the laminar branch of a
//! fully open edge feeding a chamber at its dead volume, λ = α_in·R·T·K·k_lam / V0
//! (docs/physics.md, "Integration"): 2.2e4 s⁻¹ at V0 = 20 cm³, so RK4 (real-axis limit
//! hλ < 2.785) needs h < 125 µs, and h < 63 µs at 10 cm³. 50 µs keeps a factor 2.5 at 20 cm³ and
//! stays stable down to 10 cm³; it also resolves the 3.2 kHz end-stop contact (h·ω = 0.16). Past
//! the limit the pressures do not blow up but settle at wrong values, so
//! [`PlantParams::validate`] refuses a `substeps` beyond it instead of running silently biased.
//!
//! # Adaptive sub-steps
//! Most ticks are far from that worst case: a near-centred valve, chambers well above their dead
//! volume, the piston away from the stops. With `adaptive_substeps` (the default) each tick
//! takes n = ceil(max(T·λ_tick / 0.35, spool travel / 0.004)) sub-steps, clamped to
//! [`min_substeps`, `substeps`], where
//! - λ_tick bounds the tick's fastest mode: the laminar gain of the largest edge conductances at
//!   the spool's exact start, middle and end positions into the smallest chamber volumes within
//!   the piston's reach, the Stribeck + viscous friction slope and the pneumatic spring; hλ ≤
//!   0.35 is an accuracy bound ([`ACCURATE_H_LAMBDA`]), eight times inside stability;
//! - the spool travel term gives a moving spool the time resolution the piecewise-linear
//!   opening curve needs ([`SPOOL_TRAVEL_PER_SUBSTEP`]);
//! - a tick that can reach an end stop takes the full `substeps`.
//!
//! The sub-step halving test (tests/sim_physics.rs) holds the adaptive schedule to the same
//! tolerance as the fixed one against a fixed reference with twice the sub-steps; a 5 s lab
//! step then runs 2× faster than with 20 sub-steps every tick (`cargo bench --bench lab`).

use serde::{Deserialize, Serialize};

use super::cylinder::{Contact, Cylinder, CylinderParams, LoadParams, LoadPoly, PistonParams};
use super::valve::{spool_command, Edges, Orifice, SpoolStep, Valve, ValveParams, L_PER_S_BAR};
use super::SimError;

/// Air and supply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GasParams {
    /// Specific gas constant of air R, J/(kg·K). 287 \[L\].
    pub gas_constant_j_kg_k: f64,
    /// Air temperature T (isothermal supply and chambers), K. 293.15 \[A\].
    pub temperature_k: f64,
    /// Atmospheric pressure (exhaust and the outer rod face), kPa absolute. 101.3 \[L\].
    pub atm_kpa: f64,
    /// Supply pressure, kPa gauge: an ideal 6 bar source (AirTAC SR200 regulator) \[A\]. 0 is
    /// the supply shut off (the valve's supply port at atmosphere: nothing moves), the fault the
    /// commissioning checks must name.
    pub supply_gauge_kpa: f64,
}

impl Default for GasParams {
    fn default() -> Self {
        GasParams {
            gas_constant_j_kg_k: 287.0,
            temperature_k: 293.15,
            atm_kpa: 101.3,
            supply_gauge_kpa: 600.0,
        }
    }
}

/// Every physical and numerical parameter of one simulated finger.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantParams {
    /// Control period over which the valve command is held, s. 1e-3 (the daemon's 1 kHz).
    pub period_s: f64,
    /// RK4 sub-steps per period in the stiffest state: a fully open edge feeding a chamber at
    /// its dead volume, or end-stop contact. 20 (h = 50 µs; see the module docs for the
    /// stability limit, which [`PlantParams::validate`] checks against this count).
    pub substeps: u32,
    /// Let each period use only as many sub-steps as its own stiffness needs (between
    /// `min_substeps` and `substeps`; module docs, "Adaptive sub-steps"). true. false: always
    /// `substeps`.
    pub adaptive_substeps: bool,
    /// Fewest sub-steps an adaptive period uses (capped at `substeps`): an accuracy floor, not a
    /// stability one. 8 (h = 125 µs): with it the lab's paper preset gives the fixed schedule's
    /// metrics to every printed digit; 4 is 1.5× faster again but moves the quantised,
    /// sensitive sine runs by up to 3 % in ITAE (docs/lab.md, "Speed").
    pub min_substeps: u32,
    /// Air and supply.
    pub gas: GasParams,
    /// The MPYE-5 valve.
    pub valve: ValveParams,
    /// Cylinder geometry and chamber thermodynamics.
    pub cylinder: CylinderParams,
    /// Mass, friction and end stops.
    pub piston: PistonParams,
    /// Gravity and external load on the rod.
    pub load: LoadParams,
    /// Positivity guard: pressures are clamped to at least this after each sub-step (and every
    /// clamp is counted), kPa absolute. 5 (0.05 bar, docs/physics.md "Integration").
    pub pressure_floor_kpa: f64,
    /// Upper guard, kPa absolute. 1200 (12 bar). Not [atm, supply]: motion can legitimately
    /// push a closed chamber above the supply or below the atmosphere.
    pub pressure_ceiling_kpa: f64,
}

impl Default for PlantParams {
    fn default() -> Self {
        PlantParams {
            period_s: 1e-3,
            substeps: 20,
            adaptive_substeps: true,
            min_substeps: 8,
            gas: GasParams::default(),
            valve: ValveParams::default(),
            cylinder: CylinderParams::default(),
            piston: PistonParams::default(),
            load: LoadParams::default(),
            pressure_floor_kpa: 5.0,
            pressure_ceiling_kpa: 1200.0,
        }
    }
}

/// RK4's stability interval on the negative real axis (|hλ| < 2.785).
const RK4_REAL_LIMIT: f64 = 2.785;
/// A conservative radius for complex eigenvalues in the left half-plane (the RK4 region reaches
/// 2.83 on the imaginary axis and 2.785 on the real one).
const RK4_COMPLEX_LIMIT: f64 = 2.5;

impl PlantParams {
    /// Checks every key and the RK4 stability of the chosen sub-step; paths are relative to the
    /// plant table (use [`SimError::prefixed`] to put them under a parent key).
    pub fn validate(&self) -> Result<(), SimError> {
        SimError::check(
            "period_s",
            self.period_s,
            self.period_s > 0.0 && self.period_s <= 0.1,
            "0 < period ≤ 0.1 s",
        )?;
        if !(1..=100_000).contains(&self.substeps) {
            return Err(SimError::OutOfRange {
                path: "substeps".into(),
                value: f64::from(self.substeps),
                allowed: "1..=100000".into(),
            });
        }
        if self.min_substeps == 0 {
            return Err(SimError::OutOfRange {
                path: "min_substeps".into(),
                value: 0.0,
                allowed: "≥ 1 (capped at substeps)".into(),
            });
        }
        let g = &self.gas;
        SimError::check(
            "gas.gas_constant_j_kg_k",
            g.gas_constant_j_kg_k,
            g.gas_constant_j_kg_k > 0.0 && g.gas_constant_j_kg_k < 10_000.0,
            "0 < R < 10000 J/(kg·K)",
        )?;
        SimError::check(
            "gas.temperature_k",
            g.temperature_k,
            g.temperature_k > 150.0 && g.temperature_k < 500.0,
            "150 K < T < 500 K",
        )?;
        SimError::check(
            "gas.atm_kpa",
            g.atm_kpa,
            g.atm_kpa >= 50.0 && g.atm_kpa <= 120.0,
            "50–120 kPa absolute",
        )?;
        SimError::check(
            "gas.supply_gauge_kpa",
            g.supply_gauge_kpa,
            g.supply_gauge_kpa >= 0.0 && g.supply_gauge_kpa <= 1000.0,
            "0 ≤ supply ≤ 1000 kPa gauge (MPYE-5: 0–10 bar; 0 = supply shut off)",
        )?;
        SimError::check(
            "pressure_floor_kpa",
            self.pressure_floor_kpa,
            self.pressure_floor_kpa > 0.0 && self.pressure_floor_kpa < g.atm_kpa,
            "0 < floor < gas.atm_kpa",
        )?;
        SimError::check(
            "pressure_ceiling_kpa",
            self.pressure_ceiling_kpa,
            self.pressure_ceiling_kpa > g.atm_kpa + g.supply_gauge_kpa
                && self.pressure_ceiling_kpa <= 1e5,
            "supply (absolute) < ceiling ≤ 100000 kPa",
        )?;
        self.valve.validate()?;
        self.cylinder.validate()?;
        self.piston.validate()?;
        self.load.validate()?;
        self.check_stability()
    }

    /// Sub-step h = period / substeps, s.
    pub fn substep_s(&self) -> f64 {
        self.period_s / f64::from(self.substeps)
    }

    /// Largest stable sub-step (s) and the mode that sets it; assumes validated scalars.
    pub fn stability_limit_s(&self) -> (f64, &'static str) {
        let g = &self.gas;
        let v = &self.valve;
        let c = &self.cylinder;
        let p = &self.piston;
        let k_full = v.sonic_conductance_l_s_bar
            * L_PER_S_BAR
            * v.reference_density_kg_m3
            * (v.reference_temperature_k / g.temperature_k).sqrt();
        let lam_gain =
            Orifice::new(v.critical_pressure_ratio, v.laminar_pressure_ratio).laminar_gain();
        let v0 = c.dead_volume_cap_cm3.min(c.dead_volume_rod_cm3) * 1e-6;
        let lambda_pneu =
            c.alpha_in * g.gas_constant_j_kg_k * g.temperature_k * k_full * lam_gain / v0;
        let h_pneu = RK4_REAL_LIMIT / lambda_pneu;
        // End-stop contact: M s² + (c + b) s + k = 0.
        let m = p.moving_mass_kg;
        let half = (p.end_stop_damping_n_s_m + p.viscous_n_s_m) / (2.0 * m);
        let w2 = p.end_stop_stiffness_n_m / m;
        let lambda_stop = if half * half < w2 {
            w2.sqrt()
        } else {
            half + (half * half - w2).sqrt()
        };
        let h_stop = RK4_COMPLEX_LIMIT / lambda_stop;
        if h_pneu <= h_stop {
            (
                h_pneu,
                "laminar valve flow into the smallest dead volume (λ = α_in·R·T·K·k_lam/V0)",
            )
        } else {
            (h_stop, "end-stop contact (k, c, M)")
        }
    }

    fn check_stability(&self) -> Result<(), SimError> {
        let h = self.substep_s();
        let (limit, cause) = self.stability_limit_s();
        if h > limit {
            let min = (self.period_s / limit).ceil();
            return Err(SimError::Unstable {
                substeps: self.substeps,
                h_us: h * 1e6,
                limit_us: limit * 1e6,
                min_substeps: if min < f64::from(u32::MAX) {
                    min as u32
                } else {
                    u32::MAX
                },
                cause,
            });
        }
        Ok(())
    }
}

/// A snapshot of the plant at the end of the last tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantState {
    /// Simulated time since the last (re)set, s.
    pub time_s: f64,
    /// Piston position from the cap end, mm (slightly outside [0, stroke] while in an end stop).
    pub position_mm: f64,
    /// Piston velocity, mm/s (positive = extending).
    pub velocity_mm_s: f64,
    /// Cap-side (chamber 1, "A") pressure, Pa absolute.
    pub p1_pa: f64,
    /// Rod-side (chamber 2, "B") pressure, Pa absolute.
    pub p2_pa: f64,
    /// Spool position, normalised: ±1 = the opening at 0 V / 10 V, 0 = closed centre.
    pub spool: f64,
    /// Spool velocity, 1/s.
    pub spool_rate_per_s: f64,
    /// The valve setpoint held over the last tick, V.
    pub valve_v: f64,
    /// The piston was stuck (Karnopp) during the last sub-step.
    pub stuck: bool,
}

/// Mass flows through the four valve edges at one instant, kg/s (positive in the named direction).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ValveFlows {
    /// Supply → cap chamber.
    pub supply_cap_kg_s: f64,
    /// Cap chamber → exhaust.
    pub cap_exhaust_kg_s: f64,
    /// Supply → rod chamber.
    pub supply_rod_kg_s: f64,
    /// Rod chamber → exhaust.
    pub rod_exhaust_kg_s: f64,
}

impl ValveFlows {
    /// Net flow into the cap chamber, kg/s.
    pub fn net_cap_kg_s(&self) -> f64 {
        self.supply_cap_kg_s - self.cap_exhaust_kg_s
    }
    /// Net flow into the rod chamber, kg/s.
    pub fn net_rod_kg_s(&self) -> f64 {
        self.supply_rod_kg_s - self.rod_exhaust_kg_s
    }
    /// Total drawn from the supply, kg/s.
    pub fn supply_kg_s(&self) -> f64 {
        self.supply_cap_kg_s + self.supply_rod_kg_s
    }
    /// Total sent to the exhaust, kg/s.
    pub fn exhaust_kg_s(&self) -> f64 {
        self.cap_exhaust_kg_s + self.rod_exhaust_kg_s
    }
}

/// Time integrals of the valve flows since the last (re)set, kg.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MassLedger {
    /// Drawn from the supply.
    pub supply_kg: f64,
    /// Sent to the exhaust.
    pub exhaust_kg: f64,
    /// Net into the cap chamber.
    pub net_cap_kg: f64,
    /// Net into the rod chamber.
    pub net_rod_kg: f64,
}

// Indices into the integrated state vector.
const X: usize = 0;
const V: usize = 1;
const P1: usize = 2;
const P2: usize = 3;
const M_SUPPLY: usize = 4;
const M_EXHAUST: usize = 5;
const M_CAP: usize = 6;
const M_ROD: usize = 7;
const N: usize = 8;
/// The first four entries are the dynamics; the ledger entries never feed back into the
/// derivatives, so RK4 stages only need to advance the dynamics.
const DYNAMIC: usize = 4;
type Y = [f64; N];

#[inline]
fn add_scaled(y: &Y, k: &Y, h: f64) -> Y {
    let mut out = *y;
    for i in 0..DYNAMIC {
        out[i] += h * k[i];
    }
    out
}

/// The hλ an adaptive sub-step may reach on the fastest mode of the tick. Stability alone would
/// allow 2.785; accuracy does not: at hλ = 1.4 RK4 damps the fast pressure mode 15 % wrong per
/// step and the error reaches the position through the piston force (0.02 mm in the halving
/// test's aggressive loops), at 0.35 the per-step error is 6e-5 and the adaptive schedule is as
/// accurate as the fixed 20 sub-steps. It also covers the stiffness bound being sampled at only
/// three spool positions per tick.
const ACCURATE_H_LAMBDA: f64 = 0.35;

/// Largest spool travel (normalised, 1 = 5 V of opening) an adaptive sub-step may span. The edge
/// conductances follow the spool along a piecewise-linear curve with a kink at the centre, and
/// the RK4 stages see them only at a sub-step's start, middle and end: a moving spool needs time
/// resolution, a settled one does not. 0.004 (20 mV) is where the halving test's aggressive loop
/// stays within its 0.01 mm tolerance with a margin (0.02: 0.08 mm, 0.005: 0.0086 mm); a full
/// 0 → 10 V slew then takes the whole 20 sub-steps for its first ~10 ms.
const SPOOL_TRAVEL_PER_SUBSTEP: f64 = 0.004;

/// Per-plant constants of the per-tick stiffness bound.
#[derive(Debug, Clone, Copy)]
struct Stiffness {
    /// λ of a chamber per unit of (edge conductance / volume): α_in·R·T·k_lam, Pa·m³/kg.
    pneu_per_k: f64,
    /// The mechanical real mode bound: (b + max |dF_Stribeck/dv|)/M, 1/s.
    lambda_mech: f64,
    /// Pneumatic-spring ω² per unit of 1/V: α_work·p_ceiling·max(A1, A2)²/M, m³/s².
    spring_per_inv_v: f64,
    /// How far the piston can get within one period from its acceleration alone,
    /// ½·a_max·T², m, with a_max from the pressure ceiling on the larger area plus Fs and the
    /// load.
    reach_accel_m: f64,
}

impl Stiffness {
    fn new(p: &PlantParams, cyl: &Cylinder) -> Self {
        let g = &p.gas;
        let v = &p.valve;
        let pi = &p.piston;
        let lam_gain =
            Orifice::new(v.critical_pressure_ratio, v.laminar_pressure_ratio).laminar_gain();
        // max over v of (Fs − Fc)·d/dv e^{−(v/vs)²} is at v = vs/√2: (Fs − Fc)·√(2/e)/vs.
        let stribeck_slope = (pi.static_friction_n - pi.coulomb_friction_n)
            * (2.0 / std::f64::consts::E).sqrt()
            / pi.stribeck_velocity_m_s;
        let a_max = cyl.a1_m2.max(cyl.a2_m2);
        let p_ceiling = p.pressure_ceiling_kpa * 1e3;
        let force_max = p_ceiling * (cyl.a1_m2 + cyl.a2_m2)
            + pi.static_friction_n
            + p.load.gravity_push_n.abs()
            + p.load.external_push_n.abs();
        Stiffness {
            pneu_per_k: p.cylinder.alpha_in.max(p.cylinder.alpha_out)
                * g.gas_constant_j_kg_k
                * g.temperature_k
                * lam_gain,
            lambda_mech: (pi.viscous_n_s_m + stribeck_slope) / pi.moving_mass_kg,
            spring_per_inv_v: p.cylinder.alpha_work * p_ceiling * a_max * a_max / pi.moving_mass_kg,
            reach_accel_m: 0.5 * force_max / pi.moving_mass_kg * p.period_s * p.period_s,
        }
    }
}

/// One finger's valve, chambers and piston.
#[derive(Debug, Clone)]
pub struct FingerPlant {
    params: PlantParams,
    valve: Valve,
    cyl: Cylinder,
    /// `steps[n - min_substeps]`: the spool transition for a period split into n sub-steps
    /// (one entry, n = substeps, when not adaptive). Built once; a tick only indexes it.
    steps: Vec<SpoolStep>,
    n_min: u32,
    /// The spool transition over a whole period, to bound the conductances a tick will see.
    period_step: SpoolStep,
    stiffness: Stiffness,
    rt: f64,
    p_atm: f64,
    p_supply: f64,
    p_floor: f64,
    p_ceiling: f64,
    y: Y,
    spool: [f64; 2],
    valve_v: f64,
    stuck: bool,
    ticks: u64,
    clamps: u64,
    invalid_commands: u64,
    last_substeps: u32,
    total_substeps: u64,
}

impl FingerPlant {
    /// Validates `params` and builds a plant at rest at x = 0 with vented chambers.
    pub fn new(params: &PlantParams) -> Result<Self, SimError> {
        params.validate()?;
        let h = params.substep_s();
        let g = &params.gas;
        let valve = Valve::new(&params.valve, g.temperature_k, h)?;
        let cyl = Cylinder::new(&params.cylinder, &params.piston, &params.load)?;
        let p_atm = g.atm_kpa * 1e3;
        let n_min = if params.adaptive_substeps {
            params.min_substeps.min(params.substeps)
        } else {
            params.substeps
        };
        let steps = (n_min..=params.substeps)
            .map(|n| valve.spool_step(params.period_s / f64::from(n)))
            .collect();
        let period_step = valve.spool_step(params.period_s);
        let stiffness = Stiffness::new(params, &cyl);
        let mut plant = FingerPlant {
            params: params.clone(),
            valve,
            cyl,
            steps,
            n_min,
            period_step,
            stiffness,
            rt: g.gas_constant_j_kg_k * g.temperature_k,
            p_atm,
            p_supply: p_atm + g.supply_gauge_kpa * 1e3,
            p_floor: params.pressure_floor_kpa * 1e3,
            p_ceiling: params.pressure_ceiling_kpa * 1e3,
            y: [0.0; N],
            spool: [0.0; 2],
            valve_v: 5.0,
            stuck: true,
            ticks: 0,
            clamps: 0,
            invalid_commands: 0,
            last_substeps: 0,
            total_substeps: 0,
        };
        plant.set_rest_state(0.0, p_atm, p_atm, 5.0)?;
        Ok(plant)
    }

    /// The parameters the plant was built from.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    /// Stroke L, mm.
    pub fn stroke_mm(&self) -> f64 {
        self.cyl.stroke_m * 1e3
    }

    /// Control period, s.
    pub fn period_s(&self) -> f64 {
        self.params.period_s
    }

    /// Atmospheric pressure, Pa absolute.
    pub fn atm_pa(&self) -> f64 {
        self.p_atm
    }

    /// Supply pressure, Pa absolute.
    pub fn supply_pa(&self) -> f64 {
        self.p_supply
    }

    /// The run-time valve (opening curve, orifice law), for tests and analysis.
    pub fn valve(&self) -> &Valve {
        &self.valve
    }

    /// The run-time cylinder (areas, volumes, forces), for tests and analysis.
    pub fn cylinder(&self) -> &Cylinder {
        &self.cyl
    }

    /// Places the piston at rest at `x_mm` with both chambers at atmospheric pressure and the
    /// spool centred (the state after the supply has been off), and resets time, the ledger and
    /// the counters. Errors if `x_mm` is outside [0, stroke].
    pub fn set_position_mm(&mut self, x_mm: f64) -> Result<(), SimError> {
        // Centred: at the valve's null (5 V unless `valve.null_offset_v` moves it).
        let null_v = 5.0 + self.params.valve.null_offset_v;
        self.set_rest_state(x_mm, self.p_atm, self.p_atm, null_v)
    }

    /// Places the piston at rest at `x_mm` with the given absolute chamber pressures (Pa) and the
    /// spool settled at `valve_v`; resets time, the ledger and the counters.
    pub fn set_rest_state(
        &mut self,
        x_mm: f64,
        p1_pa: f64,
        p2_pa: f64,
        valve_v: f64,
    ) -> Result<(), SimError> {
        let l_mm = self.stroke_mm();
        SimError::check(
            "initial.position_mm",
            x_mm,
            (0.0..=l_mm).contains(&x_mm),
            &format!("0 ≤ x ≤ {l_mm} mm (the stroke)"),
        )?;
        let range = format!(
            "{} ≤ p ≤ {} Pa absolute (the pressure guard)",
            self.p_floor, self.p_ceiling
        );
        for (path, p) in [("initial.p1_pa", p1_pa), ("initial.p2_pa", p2_pa)] {
            SimError::check(path, p, p >= self.p_floor && p <= self.p_ceiling, &range)?;
        }
        SimError::check("initial.valve_v", valve_v, true, "a finite voltage")?;
        self.y = [0.0; N];
        self.y[X] = x_mm * 1e-3;
        self.y[P1] = p1_pa;
        self.y[P2] = p2_pa;
        self.spool = [
            spool_command(valve_v - self.params.valve.null_offset_v),
            0.0,
        ];
        self.valve_v = valve_v;
        self.stuck = true;
        self.ticks = 0;
        self.clamps = 0;
        self.invalid_commands = 0;
        self.last_substeps = 0;
        self.total_substeps = 0;
        Ok(())
    }

    /// Sets the piston velocity (mm/s) without touching the rest of the state: after
    /// [`FingerPlant::set_rest_state`], it starts a replay from a recorded moving state (the
    /// fitter's multiple shooting, `fit.rs`). Errors if it is not finite.
    pub fn set_velocity_mm_s(&mut self, v_mm_s: f64) -> Result<(), SimError> {
        SimError::check("initial.velocity_mm_s", v_mm_s, true, "a finite velocity")?;
        self.y[V] = v_mm_s * 1e-3;
        self.stuck = v_mm_s.abs() * 1e-3 < self.cyl.stick_band;
        Ok(())
    }

    /// Sets position (mm), velocity (mm/s) and both chamber pressures (Pa absolute) and keeps the
    /// spool where it is: the fitter replays the recorded setpoints for a few periods first so
    /// that the spool (80 Hz, not measured) is where those setpoints put it, then starts the
    /// window from the recorded state. Errors name the value out of range, as
    /// [`FingerPlant::set_rest_state`] does; time and counters are left alone.
    pub fn set_motion_state(
        &mut self,
        x_mm: f64,
        v_mm_s: f64,
        p1_pa: f64,
        p2_pa: f64,
    ) -> Result<(), SimError> {
        let spool = self.spool;
        let valve_v = self.valve_v;
        self.set_rest_state(x_mm, p1_pa, p2_pa, valve_v)?;
        self.spool = spool;
        self.set_velocity_mm_s(v_mm_s)
    }

    /// Places the piston at rest at `x_mm` with the spool settled at `valve_v` and each chamber
    /// at the pressure where its supply and exhaust edges balance (the piston held: see
    /// [`FingerPlant::equilibrium_pressures_pa`]).
    pub fn set_rest_at_equilibrium(&mut self, x_mm: f64, valve_v: f64) -> Result<(), SimError> {
        let (p1, p2) = self.equilibrium_pressures_pa(valve_v);
        self.set_rest_state(x_mm, p1, p2, valve_v)
    }

    /// Steady chamber pressures (Pa absolute) with the piston held still and the spool settled at
    /// `valve_v`: the root of ṁ_supply→chamber = ṁ_chamber→exhaust per chamber (with dV/dt = 0
    /// the α factors drop out), found by bisection between atmosphere and supply.
    pub fn equilibrium_pressures_pa(&self, valve_v: f64) -> (f64, f64) {
        let e = self
            .valve
            .edges(spool_command(valve_v - self.params.valve.null_offset_v));
        let o = *self.valve.orifice();
        let solve = |k_in: f64, k_out: f64| {
            let net = |p: f64| o.signed(self.p_supply, p, k_in) - o.signed(p, self.p_atm, k_out);
            let (mut lo, mut hi) = (self.p_atm, self.p_supply);
            for _ in 0..200 {
                let mid = 0.5 * (lo + hi);
                if net(mid) > 0.0 {
                    lo = mid;
                } else {
                    hi = mid;
                }
                if hi - lo < 1e-9 {
                    break;
                }
            }
            0.5 * (lo + hi)
        };
        (
            solve(e.supply_cap, e.cap_exhaust),
            solve(e.supply_rod, e.rod_exhaust),
        )
    }

    /// Advances one period with the valve setpoint `valve_v` (V) held. Setpoints outside 0–10 V
    /// saturate like the MPYE's input; a non-finite setpoint is treated as a lost setpoint
    /// (closed centre) and counted in [`FingerPlant::invalid_command_count`].
    pub fn tick(&mut self, valve_v: f64) {
        if !valve_v.is_finite() {
            self.invalid_commands += 1;
        }
        let u = spool_command(valve_v - self.params.valve.null_offset_v);
        let mut e = [self.spool[0] - u, self.spool[1]];
        let mut s_start = self.spool[0];
        let mut edges_start = self.valve.edges(s_start);
        let mut stuck = self.stuck;
        let load = self.cyl.load_poly(self.y[X]);
        let n = self.substeps_for_tick(u, e, &edges_start);
        let h = self.params.period_s / f64::from(n);
        let step = self.steps[(n - self.n_min) as usize];
        self.last_substeps = n;
        self.total_substeps += u64::from(n);
        for _ in 0..n {
            let e_mid = step.half(e);
            let e_end = step.full(e);
            let spool = [s_start, u + e_mid[0], u + e_end[0]];
            let edges_end = self.valve.edges(spool[2]);
            let edges = [edges_start, self.valve.edges(spool[1]), edges_end];
            stuck = self.substep(h, &spool, &edges, &load);
            for i in [P1, P2] {
                let p = self.y[i];
                if p.is_nan() || p < self.p_floor {
                    self.y[i] = self.p_floor;
                    self.clamps += 1;
                } else if p > self.p_ceiling {
                    self.y[i] = self.p_ceiling;
                    self.clamps += 1;
                }
            }
            e = e_end;
            s_start = spool[2];
            edges_start = edges_end;
        }
        self.spool = [u + e[0], e[1]];
        self.valve_v = valve_v;
        self.stuck = stuck;
        self.ticks += 1;
    }

    /// How many sub-steps this tick needs to keep hλ within [`ACCURATE_H_LAMBDA`] and the spool
    /// travel per sub-step within [`SPOOL_TRAVEL_PER_SUBSTEP`], from bounds on what the tick can
    /// reach (module docs, "Adaptive sub-steps"): the largest edge conductances at the spool's
    /// start, middle and end of the tick, the smallest chamber volumes within the piston's
    /// reach, and end-stop contact, which always takes the full count.
    fn substeps_for_tick(&self, u: f64, e: [f64; 2], edges_start: &Edges) -> u32 {
        let n_max = self.params.substeps;
        if self.n_min == n_max {
            return n_max;
        }
        let sf = &self.stiffness;
        let (x, v) = (self.y[X], self.y[V]);
        let reach = v.abs() * self.params.period_s + sf.reach_accel_m;
        if x - reach < 0.0 || x + reach > self.cyl.stroke_m {
            return n_max;
        }
        let s_mid = u + self.period_step.half(e)[0];
        let s_end = u + self.period_step.full(e)[0];
        let travel = (s_mid - self.spool[0]).abs() + (s_end - s_mid).abs();
        let n_spool = travel / SPOOL_TRAVEL_PER_SUBSTEP;
        let mid = self.valve.edges(s_mid);
        let end = self.valve.edges(s_end);
        let (mut k1, mut k2) = (0.0f64, 0.0f64);
        for ed in [edges_start, &mid, &end] {
            k1 = k1.max(ed.supply_cap + ed.cap_exhaust);
            k2 = k2.max(ed.supply_rod + ed.rod_exhaust);
        }
        let (v1, _) = self.cyl.volumes(x - reach);
        let (_, v2) = self.cyl.volumes(x + reach);
        let lambda = (sf.pneu_per_k * (k1 / v1).max(k2 / v2)).max(sf.lambda_mech);
        let spring = sf.spring_per_inv_v * (1.0 / v1 + 1.0 / v2);
        let h_limit = ACCURATE_H_LAMBDA / lambda.max(spring.sqrt());
        let n = (self.params.period_s / h_limit).max(n_spool).ceil();
        if n >= f64::from(n_max) || n.is_nan() {
            n_max
        } else {
            (n as u32).max(self.n_min)
        }
    }

    /// One RK4 sub-step of length h with the Karnopp regime decided once at its start, and the
    /// two friction events located inside it instead of at its end:
    /// - sliding, the velocity crosses zero: the step is split at the crossing (linear
    ///   interpolation of v), v is set to exactly 0 there and the regime decided afresh;
    /// - stuck, the driving force leaves the ±Fs band: the step is split where it does
    ///   (linear interpolation of F) and the rest is integrated sliding.
    ///
    /// Deciding only at step boundaries would delay each event by up to h and make the result
    /// first order in h (the sub-step halving test exposes that). `spool` holds the exact spool
    /// positions at 0, h/2, h and `edges` the matching conductances. Returns whether the piston
    /// ended the sub-step stuck.
    fn substep(&mut self, h: f64, spool: &[f64; 3], edges: &[Edges; 3], load: &LoadPoly) -> bool {
        let cyl = self.cyl;
        let mut y0 = self.y;
        let mut drive0 = cyl.drive_force(y0[P1], y0[P2], self.p_atm, y0[X], y0[V], load);
        let contact = cyl.contact(y0[V], drive0);
        if contact == Contact::Stick {
            // Stuck: the velocity is zero. (A breakaway keeps its small in-band velocity: zeroing
            // it every sub-step would pin a piston whose acceleration is below band / h.)
            y0[V] = 0.0;
            drive0 = cyl.drive_force(y0[P1], y0[P2], self.p_atm, y0[X], 0.0, load);
        }
        let y1 = self.rk4(&y0, h, edges, contact, load);
        // Fraction of the step at which an event happens, and the regime after it.
        let event = match contact {
            Contact::Slip { dir } if y1[V] * dir < 0.0 => {
                let (v0, v1) = (y0[V], y1[V]);
                Some((v0 / (v0 - v1), None))
            }
            Contact::Stick => {
                let drive1 = cyl.drive_force(y1[P1], y1[P2], self.p_atm, y1[X], 0.0, load);
                let fs = cyl.static_friction_n();
                if drive1.abs() > fs {
                    let limit = fs * drive1.signum();
                    let frac = ((limit - drive0) / (drive1 - drive0)).clamp(0.0, 1.0);
                    Some((
                        frac,
                        Some(Contact::Slip {
                            dir: drive1.signum(),
                        }),
                    ))
                } else {
                    None
                }
            }
            Contact::Slip { .. } => None,
        };
        let Some((frac, forced)) = event else {
            self.y = y1;
            return contact == Contact::Stick;
        };
        let frac = if frac.is_finite() {
            frac.clamp(0.0, 1.0)
        } else {
            1.0
        };
        // First part, up to the event, in the old regime.
        let tau = frac * h;
        let mut ya = if tau > 0.0 {
            let e = self.edges_between(spool, 0.0, frac);
            self.rk4(&y0, tau, &e, contact, load)
        } else {
            y0
        };
        if matches!(contact, Contact::Slip { .. }) {
            ya[V] = 0.0;
        }
        let after = forced.unwrap_or_else(|| {
            let drive = cyl.drive_force(ya[P1], ya[P2], self.p_atm, ya[X], 0.0, load);
            cyl.contact(0.0, drive)
        });
        // Rest of the step in the new regime.
        let rest = h - tau;
        let mut yb = if rest > 0.0 {
            let e = self.edges_between(spool, frac, 1.0);
            self.rk4(&ya, rest, &e, after, load)
        } else {
            ya
        };
        if let Contact::Slip { dir } = after {
            // A second reversal within the remaining fraction of a step: catch it at zero and
            // let the next sub-step decide (an O(h²) remainder, vanishingly rare).
            if yb[V] * dir < 0.0 {
                yb[V] = 0.0;
            }
        }
        self.y = yb;
        after == Contact::Stick
    }

    /// Edge conductances at the fractions `a`, (a + b)/2 and `b` of the current sub-step, from
    /// the quadratic through the exact spool positions at 0, ½ and 1 (error O(h³), only used
    /// for the split steps of a friction event).
    fn edges_between(&self, spool: &[f64; 3], a: f64, b: f64) -> [Edges; 3] {
        let at = |f: f64| {
            // Lagrange basis on nodes 0, 0.5, 1.
            let l0 = 2.0 * (f - 0.5) * (f - 1.0);
            let l1 = -4.0 * f * (f - 1.0);
            let l2 = 2.0 * f * (f - 0.5);
            self.valve
                .edges(l0 * spool[0] + l1 * spool[1] + l2 * spool[2])
        };
        [at(a), at(0.5 * (a + b)), at(b)]
    }

    /// One classical RK4 step of length `dt` with conductances `e` at its start, middle and end.
    #[inline]
    fn rk4(&self, y0: &Y, dt: f64, e: &[Edges; 3], contact: Contact, load: &LoadPoly) -> Y {
        let k1 = self.deriv(y0, &e[0], contact, load);
        let k2 = self.deriv(&add_scaled(y0, &k1, 0.5 * dt), &e[1], contact, load);
        let k3 = self.deriv(&add_scaled(y0, &k2, 0.5 * dt), &e[1], contact, load);
        let k4 = self.deriv(&add_scaled(y0, &k3, dt), &e[2], contact, load);
        let mut y = *y0;
        for i in 0..N {
            y[i] += dt / 6.0 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
        }
        y
    }

    /// Right-hand side of the chamber and piston equations for a fixed contact regime.
    #[inline]
    fn deriv(&self, y: &Y, e: &Edges, contact: Contact, load: &LoadPoly) -> Y {
        let cyl = &self.cyl;
        let o = self.valve.orifice();
        let (x, p1, p2) = (y[X], y[P1], y[P2]);
        let v = match contact {
            Contact::Stick => 0.0,
            Contact::Slip { .. } => y[V],
        };
        let (v1, v2) = cyl.volumes(x);
        let (inv_v1, inv_v2) = (1.0 / v1, 1.0 / v2);
        let s1 = o.signed(self.p_supply, p1, e.supply_cap);
        let x1 = o.signed(p1, self.p_atm, e.cap_exhaust);
        let s2 = o.signed(self.p_supply, p2, e.supply_rod);
        let x2 = o.signed(p2, self.p_atm, e.rod_exhaust);
        let (n1, n2) = (s1 - x1, s2 - x2);
        let dp1 = cyl.dp_dt(self.rt, p1, n1, inv_v1, cyl.a1_m2 * v);
        let dp2 = cyl.dp_dt(self.rt, p2, n2, inv_v2, -cyl.a2_m2 * v);
        let acc = match contact {
            Contact::Stick => 0.0,
            Contact::Slip { dir } => {
                (cyl.drive_force(p1, p2, self.p_atm, x, v, load) - cyl.friction(v, dir))
                    * cyl.inv_mass()
            }
        };
        [v, acc, dp1, dp2, s1 + s2, x1 + x2, n1, n2]
    }

    /// The state at the end of the last tick.
    pub fn state(&self) -> PlantState {
        PlantState {
            time_s: self.ticks as f64 * self.params.period_s,
            position_mm: self.y[X] * 1e3,
            velocity_mm_s: self.y[V] * 1e3,
            p1_pa: self.y[P1],
            p2_pa: self.y[P2],
            spool: self.spool[0],
            spool_rate_per_s: self.spool[1],
            valve_v: self.valve_v,
            stuck: self.stuck,
        }
    }

    /// Piston position, mm (cheaper than [`FingerPlant::state`] in a loop).
    #[inline]
    pub fn position_mm(&self) -> f64 {
        self.y[X] * 1e3
    }

    /// Chamber pressures (cap, rod), Pa absolute.
    #[inline]
    pub fn pressures_pa(&self) -> (f64, f64) {
        (self.y[P1], self.y[P2])
    }

    /// Valve edge flows at the current state.
    pub fn flows(&self) -> ValveFlows {
        let o = self.valve.orifice();
        let e = self.valve.edges(self.spool[0]);
        let (p1, p2) = (self.y[P1], self.y[P2]);
        ValveFlows {
            supply_cap_kg_s: o.signed(self.p_supply, p1, e.supply_cap),
            cap_exhaust_kg_s: o.signed(p1, self.p_atm, e.cap_exhaust),
            supply_rod_kg_s: o.signed(self.p_supply, p2, e.supply_rod),
            rod_exhaust_kg_s: o.signed(p2, self.p_atm, e.rod_exhaust),
        }
    }

    /// Flow integrals since the last (re)set.
    pub fn ledger(&self) -> MassLedger {
        MassLedger {
            supply_kg: self.y[M_SUPPLY],
            exhaust_kg: self.y[M_EXHAUST],
            net_cap_kg: self.y[M_CAP],
            net_rod_kg: self.y[M_ROD],
        }
    }

    /// Air mass in each chamber (cap, rod), kg, by the ideal gas law m = p·V/(R·T).
    pub fn chamber_mass_kg(&self) -> (f64, f64) {
        let (v1, v2) = self.cyl.volumes(self.y[X]);
        (self.y[P1] * v1 / self.rt, self.y[P2] * v2 / self.rt)
    }

    /// How many times the positivity guard clamped a pressure since the last (re)set.
    pub fn clamp_count(&self) -> u64 {
        self.clamps
    }

    /// How many non-finite setpoints were received since the last (re)set.
    pub fn invalid_command_count(&self) -> u64 {
        self.invalid_commands
    }

    /// RK4 sub-steps the last tick used (0 before the first tick).
    pub fn last_substeps(&self) -> u32 {
        self.last_substeps
    }

    /// RK4 sub-steps used since the last (re)set, over all ticks.
    pub fn total_substeps(&self) -> u64 {
        self.total_substeps
    }
}

/// Converts a mass flow to standard litres per minute at density `rho_kg_m3`.
pub fn kg_s_to_l_min(mdot_kg_s: f64, rho_kg_m3: f64) -> f64 {
    mdot_kg_s / rho_kg_m3 * 1e3 * 60.0
}

/// Air density at DIN 1343 normal conditions (0 °C, 101.325 kPa): p/(R·T), kg/m³.
pub const DIN1343_DENSITY_KG_M3: f64 = 101_325.0 / (287.0 * 273.15);

/// Air density at ISO 6358 / ISO 8778 reference conditions (ANR: 20 °C, 100 kPa, 65 % RH), kg/m³.
pub const ANR_DENSITY_KG_M3: f64 = 1.185;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_validates_and_rejects_coarse_steps() {
        PlantParams::default().validate().unwrap();
        let (limit, _) = PlantParams::default().stability_limit_s();
        // docs/physics.md: h < 125 µs at V0 = 20 cm³.
        assert!((limit * 1e6 - 125.0).abs() < 3.0, "{}", limit * 1e6);
        let p = PlantParams {
            substeps: 5,
            ..Default::default()
        };
        match p.validate() {
            Err(SimError::Unstable { min_substeps, .. }) => assert_eq!(min_substeps, 8),
            other => panic!("{other:?}"),
        }
        let mut p = PlantParams::default();
        p.cylinder.dead_volume_cap_cm3 = 5.0;
        assert!(matches!(p.validate(), Err(SimError::Unstable { .. })));
        p.substeps = 40;
        p.validate().unwrap();
    }

    #[test]
    fn rejects_bad_values_with_paths() {
        let mut p = PlantParams::default();
        p.piston.static_friction_n = 10.0;
        let e = p.validate().unwrap_err().prefixed("sim.plant").to_string();
        assert!(e.starts_with("sim.plant.piston.static_friction_n"), "{e}");
        let mut p = PlantParams::default();
        p.valve.opening.opening_pct[3] = 1.0;
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("valve.opening.opening_pct[3]"));
        let mut plant = FingerPlant::new(&PlantParams::default()).unwrap();
        assert!(plant.set_position_mm(80.0).is_err());
        assert!(plant.set_position_mm(f64::NAN).is_err());
    }

    #[test]
    fn toml_round_trip_and_unknown_key() {
        let p = PlantParams::default();
        let s = toml::to_string(&p).unwrap();
        let back: PlantParams = toml::from_str(&s).unwrap();
        assert_eq!(back, p);
        assert!(toml::from_str::<PlantParams>("[piston]\nmass_kg = 2.0\n").is_err());
        let partial: PlantParams =
            toml::from_str("substeps = 40\n[valve]\nwiring = \"port2_to_cap\"\n").unwrap();
        assert_eq!(partial.substeps, 40);
        assert_eq!(partial.valve.wiring, super::super::PortWiring::Port2ToCap);
    }

    #[test]
    fn adaptive_schedule_follows_the_stiffness() {
        let p = PlantParams::default();
        let mut plant = FingerPlant::new(&p).unwrap();
        // Centred valve, mid-stroke, at rest: only the leak edges and the friction slope,
        // (b + (Fs − Fc)·√(2/e)/vs)/M = 1437 s⁻¹, i.e. ceil(1 ms · 1437 / 0.35) = 5: the floor.
        plant.set_position_mm(30.0).unwrap();
        plant.tick(5.0);
        assert_eq!(plant.last_substeps(), p.min_substeps);
        // A full-scale step: the spool slews, so the tick is resolved in full.
        plant.tick(10.0);
        assert_eq!(plant.last_substeps(), p.substeps);
        // A settled spool, 15 ms after a step from rest at 10 mm: the wider the opening, the
        // stiffer the chamber and the more sub-steps (8 = the floor, 10, 14, 18 by default).
        let counts: Vec<u32> = [6.5, 7.0, 8.0, 10.0]
            .iter()
            .map(|&v| {
                plant.set_position_mm(10.0).unwrap();
                for _ in 0..15 {
                    plant.tick(v);
                }
                plant.last_substeps()
            })
            .collect();
        assert!(counts.windows(2).all(|w| w[0] < w[1]), "{counts:?}");
        assert!(
            counts[0] >= p.min_substeps && counts[3] < p.substeps,
            "{counts:?}"
        );
        // Next to an end stop: always the full count.
        plant.set_position_mm(0.0).unwrap();
        plant.tick(5.0);
        assert_eq!(plant.last_substeps(), p.substeps);
        assert_eq!(plant.total_substeps(), u64::from(p.substeps));
        // Fixed schedule: always `substeps`; and a floor above `substeps` is capped, not refused.
        for params in [
            PlantParams {
                adaptive_substeps: false,
                ..p.clone()
            },
            PlantParams {
                substeps: 3,
                min_substeps: 8,
                period_s: 1e-4,
                ..p.clone()
            },
        ] {
            let mut plant = FingerPlant::new(&params).unwrap();
            plant.set_position_mm(30.0).unwrap();
            plant.tick(5.0);
            assert_eq!(plant.last_substeps(), params.substeps);
        }
        let zero = PlantParams {
            min_substeps: 0,
            ..p
        };
        assert!(zero
            .validate()
            .unwrap_err()
            .to_string()
            .starts_with("min_substeps"));
    }

    #[test]
    fn at_rest_with_vented_chambers_stays_put() {
        let mut plant = FingerPlant::new(&PlantParams::default()).unwrap();
        plant.set_position_mm(30.0).unwrap();
        for _ in 0..100 {
            plant.tick(5.0);
        }
        // Leakage slowly fills both chambers; the area difference then pushes the piston out,
        // but 100 ms of leakage is not enough to beat 60 N of static friction.
        let s = plant.state();
        assert_eq!(s.position_mm, 30.0);
        assert!(s.stuck);
        assert!(s.p1_pa > plant.atm_pa());
    }
}
