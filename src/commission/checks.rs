//! Sensor and valve checks (issue 12, item 2): the analysis, pure (no I/O, no clock).
//!
//! What the daemon-facing runner (`commission::check_live`, `tpgctl check`) records is turned
//! into decisions here, so every decision is tested on simulated data without a daemon:
//!
//! * [`analyse_drives`]: two open-loop drives across a window of the stroke, one at a setpoint
//!   above the 5 V centre and one below. From them: **no supply pressure**, **no motion**, and
//!   the three sign unknowns (docs/operating.md "Checks"):
//!   - `W`, the valve wiring: +1 when a setpoint above 5 V extends the rod (feeds the cap side);
//!     `finger.valve_sign` must equal it (else **reversed valve sign**);
//!   - `P`, the sensors: +1 when channel A reads the cap-side chamber (else **swapped chamber
//!     sensors**);
//!   - `E`, the encoder: +1 when the measured position grows as the rod extends (else **encoder
//!     counting the wrong way**).
//!
//!   Motion and pressure only ever give products of these (the position change of the upper
//!   drive is `W·E`; which channel rises with it is `W·P`), so one absolute reference is needed.
//!   It is the cylinder's area asymmetry: during steady motion the pneumatic force
//!   `A_cap·p_cap − A_rod·p_rod` balances the load plus friction, and averaged over the two
//!   directions the friction cancels and what is left is the external load. Assigning the
//!   channels the wrong way round makes that average `≈ (A_cap − A_rod)·p̄` too large (hundreds
//!   of newtons at working pressures), so the assignment with the smaller average is `P`. With
//!   `P` known, `W` is the sign of the force difference between the drives (friction opposes
//!   motion, so the cap side pushes harder while extending) and `E` follows from the motion.
//! * [`NullSearch`]: the valve **null voltage** by bisection on the sign of the motion, a small
//!   state machine fed with "at setpoint v the finger moved up / down / not at all".
//! * [`StopReading`]: a **pressure sensor zero and scale** from a finger pressed into an end
//!   stop with the valve open (one chamber at supply, the other vented).
//! * [`fragment_toml`]: the config fragment (`[[finger]]` tables with `stop.null_v` and
//!   `calibration.pressure_*` keys) the commissioning wizard merges into the config.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::calibration::PressureSensorParams;
use crate::control::excite::{ProgramEnd, ProgramSegment, ValveProgram, VoltageBase};
use crate::control::record::SampleRecord;

/// The MPYE-5's closed centre, V.
pub const CENTRE_V: f64 = crate::finger::VALVE_CENTRE_V;

/// Tunables of the checks, with defaults that fit the seed's ø50 × 75 mm cylinder on 4.5–7 bar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckParams {
    /// The supply pressure the regulator is set to, kPa gauge (an operator input: the scale of
    /// a pressure sensor is its supply reading against this). Default 600.
    pub supply_kpa: f64,
    /// Opening of the two sign drives from the 5 V centre, V. Default 0.7: past the overlap
    /// and a null offset of up to ±0.3 V (the valve still opens ≥ 0.4 V each way), slow enough
    /// (≈ 100–200 mm/s on the simulator) that the drives stay under the speed guard.
    pub drive_v: f64,
    /// Longest a sign drive may take to cross its window, s. Default 1.5.
    pub drive_s: f64,
    /// Half-width of the window the sign drives cross, mm. Default 15.
    pub window_half_mm: f64,
    /// Smallest position change that counts as motion, mm. Default 0.5 (three counts of the
    /// default calibration).
    pub min_motion_mm: f64,
    /// With both chambers below this fraction of `supply_kpa` during both drives the supply is
    /// missing. Default 0.3.
    pub supply_fraction: f64,
    /// Rod-side (annulus) over cap area, as `finger.stop.rod_side_area_ratio`. Default 0.84.
    pub rod_side_area_ratio: f64,
    /// The two channel assignments' friction-averaged forces (cap-side kPa) must differ in size
    /// by at least this for the sensor decision; less is "ambiguous". Default 20 kPa (≈ 40 N on
    /// ø50).
    pub force_margin_kpa: f64,
    /// The force difference between the drives (twice the sliding friction, cap-side kPa) must
    /// be at least this for the valve decision. Default 4 kPa (≈ 8 N).
    pub friction_min_kpa: f64,
    /// Half-width of the null search's bracket around 5 V, V. Default: `drive_v` (the drives
    /// showed it brackets the null).
    pub null_half_range_v: Option<f64>,
    /// The null search stops when its brackets are this narrow, V. Default 0.01.
    pub null_tol_v: f64,
    /// Longest a null probe plays its setpoint, s. Default 2.
    pub probe_s: f64,
    /// A null probe ends when the finger has moved this far, mm. Default 2.
    pub probe_window_mm: f64,
    /// Most null probes before giving up. Default 24.
    pub max_probes: u32,
}

impl Default for CheckParams {
    fn default() -> Self {
        Self {
            supply_kpa: 600.0,
            drive_v: 0.7,
            drive_s: 1.5,
            window_half_mm: 15.0,
            min_motion_mm: 0.5,
            supply_fraction: 0.3,
            rod_side_area_ratio: 0.84,
            force_margin_kpa: 20.0,
            friction_min_kpa: 4.0,
            null_half_range_v: None,
            null_tol_v: 0.01,
            probe_s: 2.0,
            probe_window_mm: 2.0,
            max_probes: 24,
        }
    }
}

impl CheckParams {
    /// Checks every value; the error names the option (`--supply-kpa` is `supply_kpa`).
    pub fn validate(&self) -> Result<(), crate::control::ParamError> {
        use crate::control::ParamError;
        if !(self.supply_kpa.is_finite() && self.supply_kpa > 50.0 && self.supply_kpa <= 1000.0) {
            return Err(ParamError::new(
                "",
                "supply_kpa",
                self.supply_kpa,
                "a supply pressure in (50, 1000] kPa gauge (MPYE-5: 0-10 bar)",
            ));
        }
        if !(self.drive_v.is_finite() && self.drive_v >= 0.2 && self.drive_v <= 3.0) {
            return Err(ParamError::new(
                "",
                "drive_v",
                self.drive_v,
                "an opening in [0.2, 3] V from the centre",
            ));
        }
        for (field, v) in [
            ("drive_s", self.drive_s),
            ("window_half_mm", self.window_half_mm),
            ("min_motion_mm", self.min_motion_mm),
            ("force_margin_kpa", self.force_margin_kpa),
            ("friction_min_kpa", self.friction_min_kpa),
            ("null_tol_v", self.null_tol_v),
            ("probe_s", self.probe_s),
            ("probe_window_mm", self.probe_window_mm),
        ] {
            ParamError::check_positive("", field, v)?;
        }
        if !(self.supply_fraction > 0.0 && self.supply_fraction < 1.0) {
            return Err(ParamError::new(
                "",
                "supply_fraction",
                self.supply_fraction,
                "a fraction in (0, 1)",
            ));
        }
        if !(self.rod_side_area_ratio > 0.0 && self.rod_side_area_ratio < 1.0) {
            return Err(ParamError::new(
                "",
                "rod_side_area_ratio",
                self.rod_side_area_ratio,
                "a ratio in (0, 1): the rod-side area is smaller than the cap's",
            ));
        }
        if let Some(h) = self.null_half_range_v {
            if !(h.is_finite() && h > 0.0 && h <= 3.0) {
                return Err(ParamError::new(
                    "",
                    "null_half_range_v",
                    h,
                    "a half-range in (0, 3] V",
                ));
            }
        }
        if self.max_probes < 2 {
            return Err(ParamError::new("", "max_probes", self.max_probes, ">= 2"));
        }
        Ok(())
    }

    /// The null search's half range, V.
    pub fn null_half_range(&self) -> f64 {
        self.null_half_range_v.unwrap_or(self.drive_v)
    }
}

/// A problem a check found, named, with what to do about it in the config's language.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[serde(tag = "problem", rename_all = "snake_case")]
pub enum CheckProblem {
    /// Neither chamber rose to a fraction of the supply while the valve was opened both ways.
    #[error(
        "finger {finger}: no supply pressure: neither chamber rose above {max_kpa:.0} kPa while \
         the valve was opened both ways (expected ≥ {need_kpa:.0} kPa of the {supply_kpa:.0} kPa \
         supply): open the supply, check the regulator and the valve's supply port"
    )]
    NoSupply {
        /// Finger index.
        finger: usize,
        /// Highest chamber reading, kPa.
        max_kpa: f64,
        /// The threshold, kPa.
        need_kpa: f64,
        /// The nominal supply, kPa.
        supply_kpa: f64,
    },
    /// The chambers reached working pressure but the position did not change.
    #[error(
        "finger {finger}: the finger did not move ({moved_mm:.2} mm) at {setpoint_v:.2} V though \
         the chambers reached {max_kpa:.0} kPa: the finger is blocked, the encoder is not counting, \
         or the valve null is more than the drive opening away from 5 V"
    )]
    NoMotion {
        /// Finger index.
        finger: usize,
        /// The drive's setpoint, V.
        setpoint_v: f64,
        /// The position change, mm.
        moved_mm: f64,
        /// Highest chamber reading, kPa.
        max_kpa: f64,
    },
    /// Both drives moved the same way.
    #[error(
        "finger {finger}: the finger moved the same way at {low_v:.2} V and at {high_v:.2} V: the \
         valve null is outside that range or a load drives the finger; check the load and the valve"
    )]
    NotReversing {
        /// Finger index.
        finger: usize,
        /// The lower drive's setpoint, V.
        low_v: f64,
        /// The upper drive's setpoint, V.
        high_v: f64,
    },
    /// A setpoint above 5 V retracts while `valve_sign` says it extends, or the reverse.
    #[error(
        "finger {finger}: reversed valve sign: a setpoint {dir} 5 V extends the rod but \
         finger[{finger}].valve_sign = {configured}: set finger[{finger}].valve_sign = {found} \
         (or swap the tubes on the valve's ports 2 and 4)",
        dir = if *found > 0 { "above" } else { "below" }
    )]
    ReversedValveSign {
        /// Finger index.
        finger: usize,
        /// `valve_sign` in the config.
        configured: i8,
        /// The sign the drives showed.
        found: i8,
    },
    /// Channel A reads the rod side and B the cap side.
    #[error(
        "finger {finger}: swapped chamber sensors: pressure A reads the rod-side chamber and B the \
         cap side (friction-averaged force {as_wired_kpa:.0} kPa as wired, {swapped_kpa:.0} kPa \
         swapped): swap the two sensor cables at the MCU (A = cap side)"
    )]
    SwappedSensors {
        /// Finger index.
        finger: usize,
        /// Friction-averaged force with the channels as wired, cap-side kPa.
        as_wired_kpa: f64,
        /// The same with the channels swapped, cap-side kPa.
        swapped_kpa: f64,
    },
    /// The measured position falls as the rod extends.
    #[error(
        "finger {finger}: encoder counting the wrong way: the position falls as the rod extends: \
         set finger[{finger}].calibration.encoder.invert = {invert}"
    )]
    EncoderReversed {
        /// Finger index.
        finger: usize,
        /// The value `calibration.encoder.invert` must take.
        invert: bool,
    },
    /// The sensor decision has no margin (a large load, or sensors far off their calibration).
    #[error(
        "finger {finger}: cannot tell the chamber sensors apart: the friction-averaged force is \
         {as_wired_kpa:.0} kPa as wired and {swapped_kpa:.0} kPa swapped (need a difference of \
         {margin_kpa:.0} kPa): reduce the external load on the finger and check again"
    )]
    SensorsAmbiguous {
        /// Finger index.
        finger: usize,
        /// As wired, cap-side kPa.
        as_wired_kpa: f64,
        /// Swapped, cap-side kPa.
        swapped_kpa: f64,
        /// The margin asked for, kPa.
        margin_kpa: f64,
    },
    /// The drives were too short or too fast to show a steady travel.
    #[error(
        "finger {finger}: the {which} drive showed no steady travel ({samples} samples in the middle \
         of its travel): widen the window (soft limits) or lower the drive opening"
    )]
    NoSteadyTravel {
        /// Finger index.
        finger: usize,
        /// "upper" or "lower".
        which: String,
        /// How many samples were usable.
        samples: usize,
    },
    /// The null search did not converge.
    #[error("finger {finger}: valve null not found: {reason}")]
    NullNotFound {
        /// Finger index.
        finger: usize,
        /// Why.
        reason: String,
    },
    /// The sign drives ended before they recorded anything, so nothing can be concluded (not
    /// even about the supply).
    #[error(
        "finger {finger}: the sign drives recorded nothing: the program ended `{end}` at once \
         (the finger was moving, or at the edge of the drives' window, when they started): let it \
         come to rest towards mid-stroke and run `tpgctl check` again"
    )]
    NoDriveRows {
        /// Finger index.
        finger: usize,
        /// How the last drive's program ended.
        end: String,
    },
}

impl CheckProblem {
    /// The snake_case name (the JSON `problem` tag), for scripts and tests.
    pub fn name(&self) -> &'static str {
        match self {
            Self::NoSupply { .. } => "no_supply",
            Self::NoMotion { .. } => "no_motion",
            Self::NotReversing { .. } => "not_reversing",
            Self::ReversedValveSign { .. } => "reversed_valve_sign",
            Self::SwappedSensors { .. } => "swapped_sensors",
            Self::EncoderReversed { .. } => "encoder_reversed",
            Self::SensorsAmbiguous { .. } => "sensors_ambiguous",
            Self::NoSteadyTravel { .. } => "no_steady_travel",
            Self::NullNotFound { .. } => "null_not_found",
            Self::NoDriveRows { .. } => "no_drive_rows",
        }
    }
}

/// One open-loop drive reduced to what the sign decision needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriveStats {
    /// The drive's setpoint, V.
    pub setpoint_v: f64,
    /// Position at the end minus at the start, mm.
    pub moved_mm: f64,
    /// Highest reading of either chamber, kPa.
    pub max_kpa: f64,
    /// Mean chamber A reading over the steady middle of the travel, kPa (NaN: none).
    pub mean_pa_kpa: f64,
    /// Mean chamber B reading over the same samples, kPa.
    pub mean_pb_kpa: f64,
    /// How many samples the means are over.
    pub steady_samples: usize,
}

/// Fewest samples the steady part of a travel needs (50 ms at 1 kHz).
pub const MIN_STEADY_SAMPLES: usize = 50;

/// What the two drives showed (the numbers behind [`SignDecision`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SignDecision {
    /// `W`: +1 when a setpoint above 5 V extends the rod.
    pub wiring: i8,
    /// `P`: +1 when channel A reads the cap side.
    pub sensors: i8,
    /// `E`: +1 when the measured position grows as the rod extends.
    pub encoder: i8,
    /// Friction-averaged pneumatic force with the channels as wired, cap-side kPa
    /// (`p_a − ratio·p_b`; × the cap area is newtons along +x). Balances the external load.
    pub as_wired_kpa: f64,
    /// The same with the channels swapped.
    pub swapped_kpa: f64,
    /// Force while extending minus while retracting under the chosen assignment, cap-side kPa:
    /// twice the sliding friction (plus the viscous share).
    pub friction2_kpa: f64,
}

/// The outcome of [`analyse_drives`]: the decision (when one could be made) and every problem.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriveAnalysis {
    /// The upper drive (setpoint above 5 V).
    pub upper: DriveStats,
    /// The lower drive.
    pub lower: DriveStats,
    /// The three signs, when the drives allowed a decision.
    pub signs: Option<SignDecision>,
    /// What is wrong (empty: healthy).
    pub problems: Vec<CheckProblem>,
}

fn sign(v: f64) -> i8 {
    if v >= 0.0 {
        1
    } else {
        -1
    }
}

/// The supply, motion and sign checks from an upper and a lower drive (module docs). `valve_sign`
/// and `encoder_invert` are the finger's configured `valve_sign` and
/// `calibration.encoder.invert`, for the problems' fixes.
pub fn analyse_drives(
    finger: usize,
    upper: DriveStats,
    lower: DriveStats,
    valve_sign: i8,
    encoder_invert: bool,
    p: &CheckParams,
) -> DriveAnalysis {
    let mut out = DriveAnalysis {
        upper,
        lower,
        signs: None,
        problems: Vec::new(),
    };
    let max_kpa = upper.max_kpa.max(lower.max_kpa);
    let need_kpa = p.supply_fraction * p.supply_kpa;
    let moved = |d: &DriveStats| d.moved_mm.abs() >= p.min_motion_mm;
    // NaN (no readings) counts as no pressure.
    if max_kpa.is_nan() || max_kpa < need_kpa {
        out.problems.push(CheckProblem::NoSupply {
            finger,
            max_kpa: if max_kpa.is_finite() { max_kpa } else { 0.0 },
            need_kpa,
            supply_kpa: p.supply_kpa,
        });
        return out;
    }
    for d in [&upper, &lower] {
        if !moved(d) {
            out.problems.push(CheckProblem::NoMotion {
                finger,
                setpoint_v: d.setpoint_v,
                moved_mm: d.moved_mm,
                max_kpa,
            });
        }
    }
    if !out.problems.is_empty() {
        return out;
    }
    if sign(upper.moved_mm) == sign(lower.moved_mm) {
        out.problems.push(CheckProblem::NotReversing {
            finger,
            low_v: lower.setpoint_v,
            high_v: upper.setpoint_v,
        });
        return out;
    }
    for (which, d) in [("upper", &upper), ("lower", &lower)] {
        if d.steady_samples < MIN_STEADY_SAMPLES {
            out.problems.push(CheckProblem::NoSteadyTravel {
                finger,
                which: which.into(),
                samples: d.steady_samples,
            });
        }
    }
    if !out.problems.is_empty() {
        return out;
    }
    let r = p.rod_side_area_ratio;
    // Cap-side-kPa force of a drive under each channel assignment.
    let wired = |d: &DriveStats| d.mean_pa_kpa - r * d.mean_pb_kpa;
    let swapped = |d: &DriveStats| d.mean_pb_kpa - r * d.mean_pa_kpa;
    let as_wired_kpa = 0.5 * (wired(&upper) + wired(&lower));
    let swapped_kpa = 0.5 * (swapped(&upper) + swapped(&lower));
    if (as_wired_kpa.abs() - swapped_kpa.abs()).abs() < p.force_margin_kpa {
        out.problems.push(CheckProblem::SensorsAmbiguous {
            finger,
            as_wired_kpa,
            swapped_kpa,
            margin_kpa: p.force_margin_kpa,
        });
        return out;
    }
    let sensors: i8 = if as_wired_kpa.abs() < swapped_kpa.abs() {
        1
    } else {
        -1
    };
    let force = |d: &DriveStats| if sensors > 0 { wired(d) } else { swapped(d) };
    // Upper minus lower: +2·friction when the upper drive extends.
    let diff = force(&upper) - force(&lower);
    if diff.abs() < p.friction_min_kpa {
        out.problems.push(CheckProblem::NullNotFound {
            finger,
            reason: format!(
                "the force difference between the drives ({diff:.1} kPa) is below \
                 friction_min_kpa = {} kPa: the valve direction cannot be told",
                p.friction_min_kpa
            ),
        });
        return out;
    }
    let wiring = sign(diff);
    let encoder = sign(upper.moved_mm) * wiring;
    let signs = SignDecision {
        wiring,
        sensors,
        encoder,
        as_wired_kpa,
        swapped_kpa,
        friction2_kpa: diff.abs(),
    };
    out.signs = Some(signs);
    if wiring != valve_sign {
        out.problems.push(CheckProblem::ReversedValveSign {
            finger,
            configured: valve_sign,
            found: wiring,
        });
    }
    if sensors < 0 {
        out.problems.push(CheckProblem::SwappedSensors {
            finger,
            as_wired_kpa,
            swapped_kpa,
        });
    }
    if encoder < 0 {
        out.problems.push(CheckProblem::EncoderReversed {
            finger,
            invert: !encoder_invert,
        });
    }
    out
}

/// The direction a null probe saw the finger move (in the measured position).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Motion {
    /// The position grew by at least the motion threshold.
    Up,
    /// It fell by at least the threshold.
    Down,
    /// Neither.
    Still,
}

impl Motion {
    /// Classifies a position change against `threshold_mm`.
    pub fn of(moved_mm: f64, threshold_mm: f64) -> Self {
        if moved_mm >= threshold_mm {
            Self::Up
        } else if moved_mm <= -threshold_mm {
            Self::Down
        } else {
            Self::Still
        }
    }
}

/// The valve null the search settled on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NullEstimate {
    /// The setpoint at which the finger does not move, V: the middle of the band of setpoints
    /// at which it stayed still (or of the last bracket when it never did).
    pub null_v: f64,
    /// Lower end of that band, V (the highest setpoint seen moving the lower bracket's way,
    /// refined to `null_tol_v`).
    pub band_lo_v: f64,
    /// Upper end, V.
    pub band_hi_v: f64,
    /// Probes played.
    pub probes: u32,
}

/// What the search wants next.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NullNext {
    /// Play this setpoint and report the motion.
    Probe(f64),
    /// Done.
    Found(NullEstimate),
    /// Cannot go on (the reason in words).
    Failed(&'static str),
}

/// Bisection for the valve null on the sign of the motion (module docs), as a state machine:
/// [`NullSearch::next`] says which setpoint to probe, [`NullSearch::observe`] takes what the
/// finger did there. It first probes the bracket ends (unless told what they did), then halves
/// the bracket. A probe where the finger stays still (static friction: a band of setpoints
/// moves nothing) splits the search into the band's two edges, each refined to the tolerance;
/// the null is the band's middle.
#[derive(Debug, Clone, PartialEq)]
pub struct NullSearch {
    tol_v: f64,
    max_probes: u32,
    probes: u32,
    /// Highest setpoint seen moving the lower end's way, and that way.
    lo_v: f64,
    lo_motion: Option<Motion>,
    /// Lowest setpoint seen moving the other way.
    hi_v: f64,
    hi_motion: Option<Motion>,
    /// Setpoints seen still: lowest and highest (NaN: none yet).
    still_lo_v: f64,
    still_hi_v: f64,
    failed: Option<&'static str>,
}

impl NullSearch {
    /// A search of `[centre − half_range, centre + half_range]` to `tol_v`, giving up after
    /// `max_probes` probes.
    pub fn new(centre_v: f64, half_range_v: f64, tol_v: f64, max_probes: u32) -> Self {
        Self {
            tol_v,
            max_probes,
            probes: 0,
            lo_v: centre_v - half_range_v,
            lo_motion: None,
            hi_v: centre_v + half_range_v,
            hi_motion: None,
            still_lo_v: f64::NAN,
            still_hi_v: f64::NAN,
            failed: None,
        }
    }

    /// Starts with the bracket ends already observed (the sign drives showed them), so no
    /// probe is spent on them.
    pub fn with_ends(mut self, lo: Motion, hi: Motion) -> Self {
        self.lo_motion = Some(lo);
        self.hi_motion = Some(hi);
        self.check_ends();
        self
    }

    fn check_ends(&mut self) {
        if let (Some(lo), Some(hi)) = (self.lo_motion, self.hi_motion) {
            if lo == Motion::Still || hi == Motion::Still {
                self.failed = Some("the finger does not move at an end of the search range");
            } else if lo == hi {
                self.failed = Some(
                    "the finger moves the same way at both ends of the search range: \
                     the null is outside it",
                );
            }
        }
    }

    /// The middle of the current bracket (or still band), V: the best estimate so far.
    pub fn centre_v(&self) -> f64 {
        if self.still_lo_v.is_nan() {
            0.5 * (self.lo_v + self.hi_v)
        } else {
            0.5 * (self.still_lo_v + self.still_hi_v)
        }
    }

    /// Probes played so far.
    pub fn probes(&self) -> u32 {
        self.probes
    }

    /// The next thing to do.
    pub fn next(&self) -> NullNext {
        if let Some(why) = self.failed {
            return NullNext::Failed(why);
        }
        if self.lo_motion.is_none() {
            return self.probe_or_fail(self.lo_v);
        }
        if self.hi_motion.is_none() {
            return self.probe_or_fail(self.hi_v);
        }
        let tol = self.tol_v;
        if self.still_lo_v.is_nan() {
            if self.hi_v - self.lo_v <= tol {
                let m = 0.5 * (self.lo_v + self.hi_v);
                return NullNext::Found(NullEstimate {
                    null_v: m,
                    band_lo_v: m,
                    band_hi_v: m,
                    probes: self.probes,
                });
            }
            return self.probe_or_fail(0.5 * (self.lo_v + self.hi_v));
        }
        let gap_lo = self.still_lo_v - self.lo_v;
        let gap_hi = self.hi_v - self.still_hi_v;
        if gap_lo <= tol && gap_hi <= tol {
            let band_lo = 0.5 * (self.lo_v + self.still_lo_v);
            let band_hi = 0.5 * (self.still_hi_v + self.hi_v);
            return NullNext::Found(NullEstimate {
                null_v: 0.5 * (band_lo + band_hi),
                band_lo_v: band_lo,
                band_hi_v: band_hi,
                probes: self.probes,
            });
        }
        if gap_lo >= gap_hi {
            self.probe_or_fail(0.5 * (self.lo_v + self.still_lo_v))
        } else {
            self.probe_or_fail(0.5 * (self.still_hi_v + self.hi_v))
        }
    }

    fn probe_or_fail(&self, v: f64) -> NullNext {
        if self.probes >= self.max_probes {
            NullNext::Failed("no convergence within max_probes")
        } else {
            NullNext::Probe(v)
        }
    }

    /// What the finger did at setpoint `v` (the one [`NullSearch::next`] asked for).
    pub fn observe(&mut self, v: f64, motion: Motion) {
        self.probes += 1;
        if self.lo_motion.is_none() && v == self.lo_v {
            self.lo_motion = Some(motion);
            self.check_ends();
            return;
        }
        if self.hi_motion.is_none() && v == self.hi_v {
            self.hi_motion = Some(motion);
            self.check_ends();
            return;
        }
        let (Some(lo_m), Some(hi_m)) = (self.lo_motion, self.hi_motion) else {
            return;
        };
        if motion == lo_m {
            if v > self.lo_v {
                self.lo_v = v;
            }
            // A still setpoint at or below a moving one is not still after all (stick-slip,
            // noise): the band starts above it.
            if self.still_lo_v <= self.lo_v {
                if self.still_hi_v > self.lo_v {
                    self.still_lo_v = self.still_hi_v.min(self.hi_v);
                } else {
                    self.clear_band();
                }
            }
        } else if motion == hi_m {
            if v < self.hi_v {
                self.hi_v = v;
            }
            if self.still_hi_v >= self.hi_v {
                if self.still_lo_v < self.hi_v {
                    self.still_hi_v = self.still_lo_v.max(self.lo_v);
                } else {
                    self.clear_band();
                }
            }
        } else if v > self.lo_v && v < self.hi_v {
            if self.still_lo_v.is_nan() {
                self.still_lo_v = v;
                self.still_hi_v = v;
            } else {
                self.still_lo_v = self.still_lo_v.min(v);
                self.still_hi_v = self.still_hi_v.max(v);
            }
        }
    }

    fn clear_band(&mut self) {
        self.still_lo_v = f64::NAN;
        self.still_hi_v = f64::NAN;
    }
}

/// Settled chamber readings with the finger pressed into an end stop and the valve open: the
/// chamber that presses reads the supply, the other is vented (atmosphere). Through the finger's
/// current calibration, kPa gauge.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StopReading {
    /// Median chamber A reading over the settled window, kPa.
    pub pa_kpa: f64,
    /// Median chamber B reading, kPa.
    pub pb_kpa: f64,
    /// Samples in the window.
    pub samples: usize,
}

/// A sensor's corrected calibration from a vented reading (zero) and/or a supply reading
/// (scale), as config values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorCorrection {
    /// `calibration.pressure_<a|b>.zero_v`, when a vented reading was taken.
    pub zero_v: Option<f64>,
    /// `calibration.pressure_<a|b>.kpa_per_v`, when a supply reading was taken.
    pub kpa_per_v: Option<f64>,
    /// The vented reading through the old calibration, kPa (the zero error).
    pub vented_kpa: Option<f64>,
    /// The supply reading through the old calibration, kPa.
    pub supply_reading_kpa: Option<f64>,
}

/// The median of `v` (NaN when empty); sorts a copy.
fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

impl StopReading {
    /// The medians over the last `window` rows of `rows` (the end of a press into a stop).
    pub fn from_rows(rows: &[SampleRecord], window: usize) -> Self {
        let tail = &rows[rows.len().saturating_sub(window)..];
        let pa: Vec<f64> = tail.iter().map(|r| r.pa_kpa).collect();
        let pb: Vec<f64> = tail.iter().map(|r| r.pb_kpa).collect();
        Self {
            pa_kpa: median(&pa),
            pb_kpa: median(&pb),
            samples: tail.len(),
        }
    }

    /// Zero of the vented channel and scale of the supply channel: the higher reading is the
    /// one at supply. Returns (A, B). `cal_*` are the channels' current parameters
    /// (`kPa = (V − zero_v) · kpa_per_v`): the vented reading `k0` is at `V0 = zero_v + k0 /
    /// kpa_per_v`, the new zero; the supply reading `ks` then gives `kpa_per_v' = supply ·
    /// kpa_per_v / (ks − k0)` when the other channel's zero is known, else against its current
    /// zero.
    pub fn corrections(
        &self,
        supply_kpa: f64,
        cal_a: &PressureSensorParams,
        cal_b: &PressureSensorParams,
    ) -> (SensorCorrection, SensorCorrection) {
        let a_high = self.pa_kpa > self.pb_kpa;
        let (hi, lo) = if a_high {
            ((self.pa_kpa, cal_a), (self.pb_kpa, cal_b))
        } else {
            ((self.pb_kpa, cal_b), (self.pa_kpa, cal_a))
        };
        let vented = SensorCorrection {
            zero_v: Some(lo.1.zero_v + lo.0 / lo.1.kpa_per_v),
            kpa_per_v: None,
            vented_kpa: Some(lo.0),
            supply_reading_kpa: None,
        };
        let at_supply = SensorCorrection {
            zero_v: None,
            kpa_per_v: (hi.0 > 0.0).then(|| supply_kpa * hi.1.kpa_per_v / hi.0),
            vented_kpa: None,
            supply_reading_kpa: Some(hi.0),
        };
        if a_high {
            (at_supply, vented)
        } else {
            (vented, at_supply)
        }
    }
}

/// Everything one finger's check produced (the wizard's typed result).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FingerCheck {
    /// Finger index.
    pub finger: usize,
    /// The drives and the sign decision.
    pub drives: Option<DriveAnalysis>,
    /// The valve null, when the search ran and converged.
    pub null: Option<NullEstimate>,
    /// Settled readings at the retracted stop, when the stop could be reached.
    pub stop: Option<StopReading>,
    /// Sensor A correction.
    pub pressure_a: Option<SensorCorrection>,
    /// Sensor B correction.
    pub pressure_b: Option<SensorCorrection>,
    /// Every problem found (empty: passed).
    pub problems: Vec<CheckProblem>,
    /// Notes for the operator (what was not measured and why).
    pub notes: Vec<String>,
    /// Wall time the finger's check took, s.
    pub elapsed_s: f64,
}

impl FingerCheck {
    /// No problem found.
    pub fn passed(&self) -> bool {
        self.problems.is_empty()
    }
}

impl fmt::Display for FingerCheck {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let i = self.finger;
        if let Some(d) = &self.drives {
            writeln!(
                f,
                "finger {i}: drives at {:.2} V moved {:+.1} mm, at {:.2} V {:+.1} mm; chambers up to {:.0} kPa",
                d.upper.setpoint_v, d.upper.moved_mm, d.lower.setpoint_v, d.lower.moved_mm,
                d.upper.max_kpa.max(d.lower.max_kpa)
            )?;
            if let Some(s) = &d.signs {
                writeln!(
                    f,
                    "finger {i}: valve: a setpoint {} 5 V extends; sensors: A = {}; encoder: {}; \
                     friction-averaged force {:.0} kPa (swapped {:.0}), 2·friction {:.0} kPa",
                    if s.wiring > 0 { "above" } else { "below" },
                    if s.sensors > 0 {
                        "cap side"
                    } else {
                        "rod side"
                    },
                    if s.encoder > 0 {
                        "counts up extending"
                    } else {
                        "counts down extending"
                    },
                    s.as_wired_kpa,
                    s.swapped_kpa,
                    s.friction2_kpa
                )?;
            }
        }
        if let Some(n) = &self.null {
            writeln!(
                f,
                "finger {i}: valve null {:.3} V (still from {:.3} to {:.3} V, {} probes)",
                n.null_v, n.band_lo_v, n.band_hi_v, n.probes
            )?;
        }
        for (name, c) in [("A", &self.pressure_a), ("B", &self.pressure_b)] {
            if let Some(c) = c {
                if let (Some(z), Some(k)) = (c.zero_v, c.vented_kpa) {
                    writeln!(
                        f,
                        "finger {i}: sensor {name}: vented reads {k:.1} kPa → zero_v {z:.4} V"
                    )?;
                }
                if let (Some(s), Some(k)) = (c.kpa_per_v, c.supply_reading_kpa) {
                    writeln!(
                        f,
                        "finger {i}: sensor {name}: supply reads {k:.1} kPa → kpa_per_v {s:.2}"
                    )?;
                }
            }
        }
        for n in &self.notes {
            writeln!(f, "finger {i}: note: {n}")?;
        }
        for p in &self.problems {
            writeln!(f, "{p}")?;
        }
        write!(
            f,
            "finger {i}: {} ({:.1} s)",
            if self.passed() { "passed" } else { "FAILED" },
            self.elapsed_s
        )
    }
}

/// The config fragment of the checks: one `[[finger]]` table per finger in `0..fingers`, in
/// order, with `stop.null_v` and the measured `calibration.pressure_a` / `pressure_b` keys of
/// the fingers in `checks` (fingers not checked get an empty table, which changes nothing).
pub fn fragment_toml(fingers: usize, checks: &[FingerCheck]) -> String {
    let mut out = String::from(
        "# Written by `tpgctl check`: the valve null and the pressure sensor corrections it measured.\n",
    );
    for i in 0..fingers {
        out.push_str("\n[[finger]]\n");
        let Some(c) = checks.iter().find(|c| c.finger == i) else {
            continue;
        };
        if let Some(n) = &c.null {
            out.push_str(&format!("stop.null_v = {:.4}\n", n.null_v));
        }
        for (name, s) in [("pressure_a", &c.pressure_a), ("pressure_b", &c.pressure_b)] {
            if let Some(s) = s {
                if let Some(z) = s.zero_v {
                    out.push_str(&format!("calibration.{name}.zero_v = {z:.5}\n"));
                }
                if let Some(k) = s.kpa_per_v {
                    out.push_str(&format!("calibration.{name}.kpa_per_v = {k:.3}\n"));
                }
            }
        }
    }
    out
}

/// What the check needs to know about the finger from its configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct FingerFacts {
    /// Finger index.
    pub finger: usize,
    /// `limits.soft_min_mm`.
    pub soft_min_mm: f64,
    /// `limits.soft_max_mm`.
    pub soft_max_mm: f64,
    /// `valve_sign`.
    pub valve_sign: i8,
    /// `calibration.encoder.invert`.
    pub encoder_invert: bool,
    /// `calibration.pressure_a`.
    pub pressure_a: PressureSensorParams,
    /// `calibration.pressure_b`.
    pub pressure_b: PressureSensorParams,
}

impl FingerFacts {
    /// The facts of finger `finger` configured as `c`.
    pub fn from_config(finger: usize, c: &crate::finger::FingerConfig) -> Self {
        Self {
            finger,
            soft_min_mm: c.limits.soft_min_mm,
            soft_max_mm: c.limits.soft_max_mm,
            valve_sign: c.valve_sign,
            encoder_invert: c.calibration.encoder.invert,
            pressure_a: c.calibration.pressure_a.clone(),
            pressure_b: c.calibration.pressure_b.clone(),
        }
    }
}

/// One open-loop program as played: its rows and how it ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Played {
    /// The finger's rows while the program played (the open-loop state), in time order.
    pub rows: Vec<SampleRecord>,
    /// How it ended (None: it was refused and did not start).
    pub end: Option<ProgramEnd>,
}

/// The experiments the check needs, on a daemon (`commission::check_live`) or on an offline
/// simulated finger (the tests).
///
/// Between experiments the finger is **parked** open-loop at the closed centre (a program
/// whose last segment is 5 V for [`PARK_S`]; the next experiment supersedes it), not left to
/// its hold: with a reversed valve or swapped sensors the hold's loops have the wrong sign and
/// would run the finger into an end stop between two drives.
pub trait CheckRig {
    /// Why an experiment could not be run (the daemon refused, the socket broke).
    type Error: std::error::Error + 'static;
    /// The finger's measured position, mm, after `settle_s` more of whatever it is doing.
    fn position_mm(&mut self, settle_s: f64) -> Result<f64, Self::Error>;
    /// Plays `valve_v` (absolute, V) with the window guard `window_mm` until the finger has
    /// moved `travel_mm` from where it started or `max_s` passed, then parks it open-loop at
    /// `park_v`. The rows are those of the drive (setpoint `valve_v`), `end` is how the program
    /// ended or `None` while it parks (the drive ended by travel or time).
    fn drive(
        &mut self,
        valve_v: f64,
        max_s: f64,
        travel_mm: f64,
        window_mm: (f64, f64),
        park_v: f64,
    ) -> Result<Played, Self::Error>;
    /// Ends the park with [`finish_program`]: the finger goes into its active hold of where it
    /// is (whatever `stop.idle` says: an ended program always holds). With a wiring fault that
    /// hold's loop has the wrong sign and presses the finger into an end stop, where it stays.
    fn finish(&mut self) -> Result<(), Self::Error>;
    /// Seconds since some fixed instant (wall time on a daemon, simulated time offline).
    fn now_s(&mut self) -> f64;
}

/// How long a drive's park at the closed centre lasts unless superseded, s.
pub const PARK_S: f64 = 30.0;

/// A program that completes at once (1 ms at the closed centre): its end puts the finger into
/// the active hold.
pub fn finish_program() -> ValveProgram {
    setpoint_program(&[(CENTRE_V, 0.001)], (-1e6, 1e6))
}

/// The program of one drive: `valve_v` for `max_s`, then the park at `park_v`, inside
/// `window_mm`.
pub fn drive_program(valve_v: f64, max_s: f64, window_mm: (f64, f64), park_v: f64) -> ValveProgram {
    setpoint_program(&[(valve_v, max_s), (park_v, PARK_S)], window_mm)
}

/// Why [`run_finger_check`] stopped without a result.
#[derive(Debug, thiserror::Error)]
pub enum CheckRunError<E: std::error::Error + 'static> {
    /// An experiment could not be run.
    // `cause` is shown in the message and so is not the error's `source` (a chain printer would
    // print it twice).
    #[error("finger {finger}: {what}: {cause}")]
    Rig {
        /// Finger index.
        finger: usize,
        /// Which experiment.
        what: String,
        /// The rig's error.
        cause: E,
    },
    /// The finger is outside the window the checks need.
    #[error(
        "finger {finger}: the position {position_mm:.2} mm is not inside finger[{finger}].limits \
         [{soft_min_mm} + {room_mm}, {soft_max_mm} - {room_mm}] mm, the room the sign drives need: \
         home the finger (tpgctl home) or move it towards mid-stroke"
    )]
    OutsideLimits {
        /// Finger index.
        finger: usize,
        /// Where it is.
        position_mm: f64,
        /// `limits.soft_min_mm`.
        soft_min_mm: f64,
        /// `limits.soft_max_mm`.
        soft_max_mm: f64,
        /// Room needed each side, mm.
        room_mm: f64,
    },
    /// The check's options are invalid.
    #[error("check options: {0}")]
    Params(#[from] crate::control::ParamError),
}

/// Margin kept from the soft limits by the sign drives and probes, mm.
const LIMIT_MARGIN_MM: f64 = 1.0;

/// The rest after a program before the position is read, s.
const SETTLE_S: f64 = 0.3;

/// Opening of the press into the retracted stop for the sensor zero and scale, V (the homing
/// default's 1.5 V: the vented chamber then reads within a few kPa of atmosphere).
const STOP_PRESS_V: f64 = 1.5;

/// How long the press into the retracted stop lasts, s; its last [`STOP_WINDOW`] rows are read.
const STOP_PRESS_S: f64 = 1.5;

/// Rows the stop reading is the median of (300 ms at 1 kHz).
const STOP_WINDOW: usize = 300;

/// A still band wider than this gets a note, V.
const WIDE_BAND_V: f64 = 0.2;

/// The speed guard of the check's programs, mm/s (above the sign drives' ≈ 100–250 mm/s).
const CHECK_MAX_SPEED_MM_S: f64 = 400.0;

/// A program of constant setpoints (absolute volts) with the window `[lo, hi]` mm.
pub fn setpoint_program(steps: &[(f64, f64)], window_mm: (f64, f64)) -> ValveProgram {
    let mut p = ValveProgram::relative(
        steps
            .iter()
            .map(|&(v, duration_s)| ProgramSegment::Hold { v, duration_s })
            .collect(),
    );
    p.relative_to = VoltageBase::Absolute;
    p.margin_mm = 0.0;
    p.window_min_mm = Some(window_mm.0);
    p.window_max_mm = Some(window_mm.1);
    p.max_speed_mm_s = CHECK_MAX_SPEED_MM_S;
    p
}

/// Splits program rows into runs of one setpoint and reduces those at `setpoint_v` (each from
/// its turning point: a run starts with the motion of the run before) to [`DriveStats`].
pub fn segment_stats(setpoint_v: f64, rows: &[SampleRecord]) -> DriveStats {
    let mut stats = DriveStats {
        setpoint_v,
        moved_mm: 0.0,
        max_kpa: f64::NAN,
        mean_pa_kpa: f64::NAN,
        mean_pb_kpa: f64::NAN,
        steady_samples: 0,
    };
    let (mut sa, mut sb) = (0.0, 0.0);
    let mut start = 0;
    while start < rows.len() {
        let v = rows[start].valve_v;
        let mut end = start;
        while end < rows.len() && rows[end].valve_v == v {
            end += 1;
        }
        let run: Vec<&SampleRecord> = rows[start..end]
            .iter()
            .filter(|r| r.position_mm.is_finite() && r.pa_kpa.is_finite() && r.pb_kpa.is_finite())
            .collect();
        start = end;
        if (v - setpoint_v).abs() > 1e-6 || run.len() < 2 {
            continue;
        }
        for r in &run {
            stats.max_kpa = stats.max_kpa.max(r.pa_kpa.max(r.pb_kpa));
        }
        let last = run[run.len() - 1].position_mm;
        let d = if last >= run[run.len() / 2].position_mm {
            1.0
        } else {
            -1.0
        };
        let (turn, _) = run
            .iter()
            .enumerate()
            .fold((0, f64::INFINITY), |(bi, bx), (k, r)| {
                if d * r.position_mm < bx {
                    (k, d * r.position_mm)
                } else {
                    (bi, bx)
                }
            });
        let x0 = run[turn].position_mm;
        let moved = last - x0;
        stats.moved_mm += moved;
        let (lo, hi) = (x0 + 0.25 * moved, x0 + 0.75 * moved);
        let (lo, hi) = (lo.min(hi), lo.max(hi));
        for r in &run[turn..] {
            if r.position_mm > lo && r.position_mm < hi {
                sa += r.pa_kpa;
                sb += r.pb_kpa;
                stats.steady_samples += 1;
            }
        }
    }
    if stats.steady_samples > 0 {
        stats.mean_pa_kpa = sa / stats.steady_samples as f64;
        stats.mean_pb_kpa = sb / stats.steady_samples as f64;
    }
    stats
}

/// Runs the checks on one finger (docs/operating.md "Checks"): the sign drives and their
/// decision; when those pass, the valve null search and the press into the retracted stop for
/// the sensor zero and scale. Problems are in the result; `Err` only when an experiment could
/// not be run at all. The finger is left in its hold.
pub fn run_finger_check<R: CheckRig>(
    rig: &mut R,
    facts: &FingerFacts,
    p: &CheckParams,
) -> Result<FingerCheck, CheckRunError<R::Error>> {
    p.validate()?;
    let i = facts.finger;
    let t0 = rig.now_s();
    let rig_err = |what: &str| {
        let what = what.to_string();
        move |cause| CheckRunError::Rig {
            finger: i,
            what,
            cause,
        }
    };
    let (smin, smax) = (
        facts.soft_min_mm + LIMIT_MARGIN_MM,
        facts.soft_max_mm - LIMIT_MARGIN_MM,
    );
    let mut out = FingerCheck {
        finger: i,
        drives: None,
        null: None,
        stop: None,
        pressure_a: None,
        pressure_b: None,
        problems: Vec::new(),
        notes: Vec::new(),
        elapsed_s: 0.0,
    };
    let x0 = rig
        .position_mm(0.0)
        .map_err(rig_err("reading the position"))?;
    // The sign drives need room either side of the start (they swing about ±window_half_mm).
    let room = 0.5 * p.window_half_mm;
    if !(x0 >= smin + room && x0 <= smax - room) {
        return Err(CheckRunError::OutsideLimits {
            finger: i,
            position_mm: x0,
            soft_min_mm: facts.soft_min_mm,
            soft_max_mm: facts.soft_max_mm,
            room_mm: LIMIT_MARGIN_MM + room,
        });
    }
    let up_v = CENTRE_V + p.drive_v;
    let down_v = CENTRE_V - p.drive_v;
    let w = p.window_half_mm;
    let mut rows: Vec<SampleRecord> = Vec::new();
    let mut last_end = None;
    // Up by w, down by 2w, up by 2w, down by w: both directions cross the start at speed.
    for (k, (v, travel)) in [(up_v, w), (down_v, 2.0 * w), (up_v, 2.0 * w), (down_v, w)]
        .into_iter()
        .enumerate()
    {
        let played = rig
            .drive(v, p.drive_s, travel, (smin, smax), CENTRE_V)
            .map_err(rig_err("a sign drive"))?;
        // The first drive only positions (it may start from rest the wrong way).
        if k > 0 {
            rows.extend(played.rows);
        }
        if played.end.is_some() {
            last_end = played.end;
            break;
        }
    }
    if rows.is_empty() {
        // Stats of no rows read as no pressure: say what happened instead.
        out.problems.push(CheckProblem::NoDriveRows {
            finger: i,
            end: last_end
                .map_or("before the second drive", |e| e.name())
                .into(),
        });
        rig.finish().map_err(rig_err("ending the check"))?;
        out.elapsed_s = rig.now_s() - t0;
        return Ok(out);
    }
    let upper_stats = segment_stats(up_v, &rows);
    let lower_stats = segment_stats(down_v, &rows);
    let analysis = analyse_drives(
        i,
        upper_stats,
        lower_stats,
        facts.valve_sign,
        facts.encoder_invert,
        p,
    );
    out.problems.extend(analysis.problems.iter().cloned());
    let signs = analysis.signs;
    out.drives = Some(analysis);
    let Some(signs) = signs.filter(|_| out.problems.is_empty()) else {
        rig.finish().map_err(rig_err("ending the check"))?;
        out.elapsed_s = rig.now_s() - t0;
        return Ok(out);
    };

    // The null: bracketed by the drives (the lower moved one way, the upper the other).
    let half = p.null_half_range();
    let mut search = NullSearch::new(CENTRE_V, half, p.null_tol_v, p.max_probes);
    if half == p.drive_v {
        search = search.with_ends(
            Motion::of(lower_stats.moved_mm, p.min_motion_mm),
            Motion::of(upper_stats.moved_mm, p.min_motion_mm),
        );
    }
    // The setpoint that moves the measured position from `from` towards `to`.
    let towards = |from: f64, to: f64| {
        if (to > from) == (upper_stats.moved_mm > 0.0) {
            up_v
        } else {
            down_v
        }
    };
    let window = |x: f64, lo: f64, hi: f64| {
        (
            lo.min(x - 0.5).max(facts.soft_min_mm),
            hi.max(x + 0.5).min(facts.soft_max_mm),
        )
    };
    let centre = x0;
    loop {
        match search.next() {
            NullNext::Probe(v) => {
                let x = rig
                    .position_mm(SETTLE_S)
                    .map_err(rig_err("reading the position"))?;
                if (x - centre).abs() > 2.0 * p.probe_window_mm {
                    rig.drive(
                        towards(x, centre),
                        p.drive_s,
                        (x - centre).abs(),
                        (smin, smax),
                        search.centre_v(),
                    )
                    .map_err(rig_err("re-centring"))?;
                }
                let x = rig
                    .position_mm(SETTLE_S)
                    .map_err(rig_err("reading the position"))?;
                let played = rig
                    .drive(
                        v,
                        p.probe_s,
                        p.probe_window_mm,
                        window(x, smin, smax),
                        search.centre_v(),
                    )
                    .map_err(rig_err("a null probe"))?;
                let moved = match (played.rows.first(), played.rows.last()) {
                    (Some(a), Some(b)) => b.position_mm - a.position_mm,
                    _ => 0.0,
                };
                // Parked at the best estimate so far: the next probe starts near equilibrium
                // rather than from the closed centre's creep.
                search.observe(v, Motion::of(moved, p.min_motion_mm));
            }
            NullNext::Found(n) => {
                if n.band_hi_v - n.band_lo_v > WIDE_BAND_V {
                    out.notes.push(format!(
                        "the finger stayed still from {:.3} to {:.3} V: high friction or valve \
                         overlap; the null is the middle of that band, any setpoint in it holds \
                         the finger for {} s",
                        n.band_lo_v, n.band_hi_v, p.probe_s
                    ));
                }
                out.null = Some(n);
                break;
            }
            NullNext::Failed(why) => {
                out.problems.push(CheckProblem::NullNotFound {
                    finger: i,
                    reason: why.to_string(),
                });
                break;
            }
        }
    }

    // Zero and scale: pressed into the retracted stop, the rod side at supply, the cap side
    // vented. Reachable only when the stop reads at or above soft_min_mm (a homed finger).
    let x = rig
        .position_mm(SETTLE_S)
        .map_err(rig_err("reading the position"))?;
    let retract_v = CENTRE_V - f64::from(signs.wiring) * STOP_PRESS_V;
    let pressed = rig
        .drive(
            retract_v,
            STOP_PRESS_S,
            f64::INFINITY,
            (facts.soft_min_mm, x.max(facts.soft_min_mm) + 0.5),
            retract_v,
        )
        .map_err(rig_err("the press into the retracted stop"))?;
    // Still parked after the whole press: the stop read inside the window all along.
    if pressed.end.is_none() && pressed.rows.len() >= STOP_WINDOW {
        let reading = StopReading::from_rows(&pressed.rows, STOP_WINDOW);
        let (a, b) = reading.corrections(p.supply_kpa, &facts.pressure_a, &facts.pressure_b);
        out.stop = Some(reading);
        out.pressure_a = Some(a);
        out.pressure_b = Some(b);
        out.notes.push(
            "the retracted stop gives the cap-side sensor's zero and the rod-side sensor's \
             scale; the other two need the supply-off check (docs/operating.md \"Checks\")"
                .into(),
        );
    } else {
        out.notes.push(format!(
            "sensor zero and scale not measured: the retracted stop reads below \
             finger[{i}].limits.soft_min_mm = {} mm (home the finger first)",
            facts.soft_min_mm
        ));
    }
    // Back off the stop into the hold, to where the check started.
    let x = rig
        .position_mm(SETTLE_S)
        .map_err(rig_err("reading the position"))?;
    if x >= facts.soft_min_mm && x < centre {
        let park = out.null.map_or(CENTRE_V, |n| n.null_v);
        rig.drive(
            towards(x, centre),
            p.drive_s,
            centre - x,
            (smin.min(x), smax),
            park,
        )
        .map_err(rig_err("backing off the stop"))?;
    }
    rig.finish().map_err(rig_err("ending the check"))?;
    out.elapsed_s = rig.now_s() - t0;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(setpoint_v: f64, moved_mm: f64, pa: f64, pb: f64) -> DriveStats {
        DriveStats {
            setpoint_v,
            moved_mm,
            max_kpa: pa.max(pb) + 100.0,
            mean_pa_kpa: pa,
            mean_pb_kpa: pb,
            steady_samples: 200,
        }
    }

    fn names(a: &DriveAnalysis) -> Vec<&'static str> {
        a.problems.iter().map(CheckProblem::name).collect()
    }

    /// A rig whose every drive ends at once by the speed guard, recording nothing (a finger
    /// still moving when the checks begin).
    struct EndsAtOnce {
        finished: bool,
    }

    impl CheckRig for EndsAtOnce {
        type Error = std::io::Error;
        fn position_mm(&mut self, _settle_s: f64) -> Result<f64, Self::Error> {
            Ok(37.5)
        }
        fn drive(
            &mut self,
            _valve_v: f64,
            _max_s: f64,
            _travel_mm: f64,
            _window_mm: (f64, f64),
            _park_v: f64,
        ) -> Result<Played, Self::Error> {
            Ok(Played {
                rows: Vec::new(),
                end: Some(ProgramEnd::Speed),
            })
        }
        fn finish(&mut self) -> Result<(), Self::Error> {
            self.finished = true;
            Ok(())
        }
        fn now_s(&mut self) -> f64 {
            0.0
        }
    }

    #[test]
    fn drives_that_record_nothing_are_named_so_not_as_no_supply() {
        let facts = FingerFacts::from_config(0, &crate::finger::FingerConfig::default());
        let mut rig = EndsAtOnce { finished: false };
        let c = run_finger_check(&mut rig, &facts, &CheckParams::default()).unwrap();
        let found: Vec<&str> = c.problems.iter().map(CheckProblem::name).collect();
        assert_eq!(found, ["no_drive_rows"], "{c}");
        assert!(c.to_string().contains("program ended `speed`"), "{c}");
        assert!(rig.finished, "the check must end the finger's program");
    }

    #[test]
    fn the_decision_names_each_sign_and_refuses_without_margin() {
        let p = CheckParams::default();
        // Healthy: extending (upper) the cap side pushes harder; the averages balance ~0 kPa.
        let up = stats(5.7, 20.0, 340.0, 370.0);
        let down = stats(4.3, -20.0, 290.0, 385.0);
        let a = analyse_drives(0, up, down, 1, false, &p);
        assert!(a.problems.is_empty(), "{:?}", a.problems);
        let s = a.signs.unwrap();
        assert_eq!((s.wiring, s.sensors, s.encoder), (1, 1, 1));
        // The same finger with the channels exchanged.
        let sw = |d: DriveStats| DriveStats {
            mean_pa_kpa: d.mean_pb_kpa,
            mean_pb_kpa: d.mean_pa_kpa,
            ..d
        };
        assert_eq!(
            names(&analyse_drives(0, sw(up), sw(down), 1, false, &p)),
            ["swapped_sensors"]
        );
        // Encoder inverted: the motion signs flip, the pressures do not.
        let neg = |d: DriveStats| DriveStats {
            moved_mm: -d.moved_mm,
            ..d
        };
        let a = analyse_drives(0, neg(up), neg(down), 1, false, &p);
        assert_eq!(names(&a), ["encoder_reversed"]);
        assert!(a.problems[0].to_string().contains("encoder.invert = true"));
        // Valve reversed: the upper setpoint retracts (its pressures are the lower's).
        let up_r = DriveStats {
            setpoint_v: 5.7,
            ..down
        };
        let down_r = DriveStats {
            setpoint_v: 4.3,
            ..up
        };
        let a = analyse_drives(0, up_r, down_r, 1, false, &p);
        assert_eq!(names(&a), ["reversed_valve_sign"]);
        assert!(a.problems[0].to_string().contains("valve_sign = -1"));
        // …and a config that already says -1 passes.
        assert!(analyse_drives(0, up_r, down_r, -1, false, &p)
            .problems
            .is_empty());
        // No margin between the assignments: ambiguous, no decision.
        let a = analyse_drives(
            0,
            stats(5.7, 20.0, 300.0, 300.0),
            stats(4.3, -20.0, 290.0, 290.0),
            1,
            false,
            &p,
        );
        assert_eq!(names(&a), ["sensors_ambiguous"]);
        assert!(a.signs.is_none());
        // Same direction both ways; no motion; no steady travel.
        assert_eq!(
            names(&analyse_drives(0, up, neg(down), 1, false, &p)),
            ["not_reversing"]
        );
        assert_eq!(
            names(&analyse_drives(
                0,
                up,
                DriveStats {
                    moved_mm: 0.1,
                    ..down
                },
                1,
                false,
                &p
            )),
            ["no_motion"]
        );
        assert_eq!(
            names(&analyse_drives(
                0,
                DriveStats {
                    steady_samples: 3,
                    ..up
                },
                down,
                1,
                false,
                &p
            )),
            ["no_steady_travel"]
        );
        // No pressure at all: only "no supply", whatever the motion.
        let flat = |d: DriveStats| DriveStats { max_kpa: 5.0, ..d };
        assert_eq!(
            names(&analyse_drives(0, flat(up), flat(down), 1, false, &p)),
            ["no_supply"]
        );
    }

    #[test]
    fn a_stop_reading_gives_the_vented_zero_and_the_supply_scale() {
        let cal = PressureSensorParams {
            kpa_per_v: 100.0,
            zero_v: 0.0,
        };
        // Sensor A reads 12 kPa vented (its zero is 0.12 V), B reads 570 kPa at a 600 kPa supply.
        let r = StopReading {
            pa_kpa: 12.0,
            pb_kpa: 570.0,
            samples: 300,
        };
        let (a, b) = r.corrections(600.0, &cal, &cal);
        assert!((a.zero_v.unwrap() - 0.12).abs() < 1e-12 && a.kpa_per_v.is_none());
        assert!((b.kpa_per_v.unwrap() - 600.0 * 100.0 / 570.0).abs() < 1e-9 && b.zero_v.is_none());
        // The corrected calibration reads the truth: 0 vented, 600 at supply.
        let a_new = (12.0 / 100.0 + 0.0 - a.zero_v.unwrap()) * 100.0;
        let b_new = (570.0 / 100.0) * b.kpa_per_v.unwrap();
        assert!(a_new.abs() < 1e-9 && (b_new - 600.0).abs() < 1e-9);
        // Swapped roles when A is the high one.
        let (a, b) = StopReading {
            pa_kpa: 590.0,
            pb_kpa: 2.0,
            samples: 300,
        }
        .corrections(600.0, &cal, &cal);
        assert!(a.kpa_per_v.is_some() && b.zero_v.is_some());
        assert_eq!(median(&[3.0, 1.0, 2.0, f64::NAN]), 2.0);
    }

    #[test]
    fn the_fragment_is_finger_tables_in_order_with_the_measured_keys() {
        let check = FingerCheck {
            finger: 1,
            drives: None,
            null: Some(NullEstimate {
                null_v: 4.8123,
                band_lo_v: 4.8,
                band_hi_v: 4.82,
                probes: 10,
            }),
            stop: None,
            pressure_a: Some(SensorCorrection {
                zero_v: Some(0.05),
                kpa_per_v: None,
                vented_kpa: Some(5.0),
                supply_reading_kpa: None,
            }),
            pressure_b: None,
            problems: vec![],
            notes: vec![],
            elapsed_s: 1.0,
        };
        let text = fragment_toml(3, &[check]);
        let t: toml::Table = toml::from_str(&text).unwrap();
        let f = t["finger"].as_array().unwrap();
        assert_eq!(f.len(), 3);
        assert!(f[0].as_table().unwrap().is_empty() && f[2].as_table().unwrap().is_empty());
        assert_eq!(f[1]["stop"]["null_v"].as_float(), Some(4.8123));
        assert_eq!(
            f[1]["calibration"]["pressure_a"]["zero_v"].as_float(),
            Some(0.05)
        );
        assert!(f[1]["calibration"].get("pressure_b").is_none());
    }

    #[test]
    fn options_are_checked_by_name() {
        let bad = CheckParams {
            supply_kpa: 0.0,
            ..CheckParams::default()
        };
        assert_eq!(bad.validate().unwrap_err().path, "supply_kpa");
        let bad = CheckParams {
            drive_v: 5.0,
            ..CheckParams::default()
        };
        assert_eq!(bad.validate().unwrap_err().path, "drive_v");
        CheckParams::default().validate().unwrap();
    }
}
