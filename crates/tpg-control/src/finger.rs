//! One finger: raw MCU feedback in, one valve command out, every control period.
//!
//! The chain per [`Finger::step`](crate::finger::Finger::step) (docs/architecture.md, "The cycle", step 4):
//! encoder count → mm and ADC codes → kPa ([`crate::calibration`]) → safety checks →
//! reference r(t) → [`Controller`](crate::Controller) (ACRPPC-FOPID or a baseline) → valve volts
//! `5 + valve_sign · u` → DAC code. The offline lab (`sim::lab`) and the real-time engine run this
//! same type, so what is measured and tuned offline is what drives the gripper.
//!
//! Pure: no I/O, no clock (time is the number of steps × the period), no threads. Everything is
//! allocated in [`Finger::new`](crate::finger::Finger::new); `step`, `estop`, `fault`, `reset`, `hold_here`, `set_reference`
//! and `swap_controller` allocate and free nothing (the references and controllers they replace
//! are handed back so the caller can drop them off the RT thread).
//!
//! # States
//! ```text
//!            set_reference / hold_here            any fault (latched)
//!   Idle ──────────────────────────────► Tracking ─────────────────────► Fault(reason)
//!    ▲  ◄── hold_here with no position ──┘   │                               │
//!    │                                       └── stale / limit / estop ──────┤
//!    └────────────────────────────── reset() ◄───────────────────────────────┘
//!
//!   Idle / Tracking ── start_homing ──► Homing ── done ──► Idle (holding at the back-off)
//!                                         └── any fault, homing_* faults included ──► Fault
//! ```
//! * `Homing`: the homing sequence drives the valve ([`crate::homing`]): seek the retracted stop,
//!   set the encoder zero there, back off in the hold. Soft limits and supervision are not
//!   checked (the position is not known until the zero is set); every other check is.
//! * `Idle`: no reference; the valve gets the idle stop reaction (`stop.idle`, default an active
//!   hold of the position measured when idling began, so start-up does not move a finger);
//!   sensor faults, over-pressure, encoder jumps and stale feedback are still watched (an idle
//!   finger with a dead link is a fault the operator must see).
//! * `Tracking`: the controller runs on every fresh feedback; in a tick without fresh feedback the
//!   previous valve command is held and the controller is not stepped (it must not integrate a
//!   stale error); the reference clock advances every tick. Supervision (`[finger.supervision]`)
//!   watches the following error and limit cycles and faults `following_error` / `oscillation`.
//! * `Fault(reason)`: the stop reaction for that reason, whatever arrives, until
//!   [`Finger::reset`](crate::finger::Finger::reset). The first cause is kept: a later fault does
//!   not overwrite it.
//!
//! # Stop reactions (IEC 60204-1 stop categories)
//! A finger that is not tracking either **holds** (category 2: an outer PI on the position
//! measured at the stop setting a net-force target for an inner PI on the chamber pressures,
//! `stop.hold_*`, no envelope, output limited; docs/operating.md "The hold") or gets the
//! **open-loop output** (`stop.null_v` when calibrated, else `safe_output_v`; for a valve that is
//! the nearest thing to category 0). Hold is used for idle (`stop.idle`), after an e-stop if
//! `stop.e_stop = "hold"`, and after faults whose feedback is still trusted
//! (`stop.trusted_fault`: following error, oscillation); a fault with lost or suspect feedback
//! always gets the open-loop output ([`FaultReason::trusts_feedback`] says which and why).
//!
//! # The open-loop output and why the default is 5 V
//! The MPYE-5's closed centre (5 V) blocks all four edges: no supply air reaches either chamber,
//! so the valve stops *driving* the piston, and it is also where the valve's spool goes by itself
//! on loss of its setpoint (Festo datasheet) and where the MCU's failsafe puts it
//! (docs/protocol.md). Any other value opens an edge and moves the piston at up to ~2 m/s against
//! an end stop or an object in the hand. It is **not** a position hold: the centre leakage
//! slowly equalises both chambers (≈ 5.2 bar abs) and the area difference then pushes the rod out
//! with ~132 N, more than the 60 N static friction, so an unattended finger creeps towards full
//! extension, on the simulator at ~1.8 mm/s from mid-stroke (`tests/finger_sim.rs`, docs/lab.md
//! "Safe output"). The *null voltage* (`stop.null_v`) is the setpoint at which that creep
//! stops (a little on the retract side on the simulator, docs/operating.md "Stopping"); holding
//! a position for longer needs the closed loop (the hold, or
//! [`Finger::hold_here`](crate::finger::Finger::hold_here), which tracks with the controller).

use serde::{Deserialize, Serialize};
use tpg_protocol::{AdcCode, DacCode};

use crate::calibration::{Calibration, CalibrationError, CalibrationParams};
use crate::excite::{ProgramEnd, StartRefusal, ValveProgram, SPEED_WINDOW_TICKS};
use crate::homing::{Homing, HomingEvent, HomingParams, HomingSample, HomingStatus, HomingStep};
use crate::{ControlOutput, Controller, ControllerParams, ParamError, Reference};

/// The valve's closed centre, V (MPYE-5: 0–10 V setpoint, all ports closed at 5 V).
pub const VALVE_CENTRE_V: f64 = 5.0;

/// Safety limits of one finger. Defaults fit the seed's ø50 × 75 mm cylinder at 6 bar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyLimits {
    /// Lowest stroke a reference may ask for, mm. References below are clamped here. Default 0
    /// (the rod fully retracted, the cap-side end stop).
    pub soft_min_mm: f64,
    /// Highest stroke a reference may ask for, mm. Default 75 (the stroke, seed Table 1). Lower it
    /// when the finger closes on an object or a mechanical stop before the rod's end.
    pub soft_max_mm: f64,
    /// While tracking, a measured position more than this beyond a soft limit is a
    /// [`FaultReason::SoftLimit`], mm. Default 2 mm: the end stops are stiff (1e7 N/m,
    /// docs/physics.md), so a reading 2 mm past the physical stroke means a wrong calibration
    /// or a broken linkage, and with a lowered `soft_max_mm` it catches a runaway.
    pub soft_overtravel_mm: f64,
    /// Highest chamber pressure, kPa gauge, on either chamber. Default 800: the supply is 600 kPa
    /// gauge (docs/physics.md) and a moving piston can push a closed chamber somewhat above it;
    /// 800 means a failed regulator, the SPTW-P10R reads up to 1000.
    pub pressure_max_kpa: f64,
    /// Largest believable change of the measured position per control period, mm. Default 5 mm
    /// (5 m/s at 1 kHz, 2.5× the ~2 m/s peak speed this valve can reach on this cylinder,
    /// docs/physics.md "Sanity targets"). Over a gap of n periods without feedback, n times this.
    pub encoder_jump_max_mm: f64,
    /// No fresh feedback for this long → [`FaultReason::StaleFeedback`], ms (≥ one period).
    /// Default 5 ms: 5 periods at 1 kHz, long enough to ride out a late USB frame, short enough
    /// that a runaway at 1 m/s moves the rod 5 mm blind.
    pub feedback_timeout_ms: f64,
}

impl Default for SafetyLimits {
    fn default() -> Self {
        Self {
            soft_min_mm: 0.0,
            soft_max_mm: 75.0,
            soft_overtravel_mm: 2.0,
            pressure_max_kpa: 800.0,
            encoder_jump_max_mm: 5.0,
            feedback_timeout_ms: 5.0,
        }
    }
}

impl SafetyLimits {
    /// Checks every limit for `period_s`; paths are `limits.<field>`.
    pub fn validate(&self, period_s: f64) -> Result<(), ParamError> {
        const P: &str = "limits";
        for (field, v) in [
            ("soft_min_mm", self.soft_min_mm),
            ("soft_max_mm", self.soft_max_mm),
        ] {
            if !v.is_finite() {
                return Err(ParamError::new(P, field, v, "a finite stroke in mm"));
            }
        }
        if self.soft_max_mm <= self.soft_min_mm {
            return Err(ParamError::new(
                P,
                "soft_max_mm",
                self.soft_max_mm,
                format!("a stroke above soft_min_mm = {} mm", self.soft_min_mm),
            ));
        }
        if !(self.soft_overtravel_mm.is_finite() && self.soft_overtravel_mm >= 0.0) {
            return Err(ParamError::new(
                P,
                "soft_overtravel_mm",
                self.soft_overtravel_mm,
                "a finite distance >= 0 mm",
            ));
        }
        ParamError::check_positive(P, "pressure_max_kpa", self.pressure_max_kpa)?;
        ParamError::check_positive(P, "encoder_jump_max_mm", self.encoder_jump_max_mm)?;
        let period_ms = period_s * 1e3;
        if !(self.feedback_timeout_ms.is_finite()
            && self.feedback_timeout_ms >= period_ms
            && self.feedback_timeout_ms <= 60_000.0)
        {
            return Err(ParamError::new(
                P,
                "feedback_timeout_ms",
                self.feedback_timeout_ms,
                format!("a time in [{period_ms} (one period), 60000] ms"),
            ));
        }
        Ok(())
    }

    /// The timeout in whole periods (rounded up, at least 1).
    fn timeout_ticks(&self, period_s: f64) -> u32 {
        ticks_for_ms(self.feedback_timeout_ms, period_s)
    }
}

/// Following-error and oscillation supervision of a tracking finger (`[finger.supervision]`).
///
/// Both latch a fault: a finger never stays `tracking` while it cannot follow or while it
/// limit-cycles. Time is counted in control periods (no clock).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisionParams {
    /// Following-error window at rest, mm: the allowed |e| is
    /// `max(min_ferror_mm, ferror_mm · |ṙ| / max_speed_mm_s)` (LinuxCNC's MIN_FERROR / FERROR;
    /// the window of CiA 402 object 0x6065). Default 8 mm: a finger that settles leaves it within
    /// the time-out, a blocked or stuck one does not.
    pub min_ferror_mm: f64,
    /// Following-error window at `max_speed_mm_s` of reference speed, mm. Default 30 mm.
    pub ferror_mm: f64,
    /// Reference speed at which the window is `ferror_mm`, mm/s. Default 100 mm/s.
    pub max_speed_mm_s: f64,
    /// |e| must stay outside the window this long before [`FaultReason::FollowingError`], ms
    /// (CiA 402 object 0x6066). Default 1500 ms: longer than the rise of a full-stroke step.
    pub ferror_timeout_ms: f64,
    /// Sliding window of the oscillation detector, ms. Default 1000 ms.
    pub oscillation_window_ms: f64,
    /// Saturated reversals within the window that mean a limit cycle
    /// ([`FaultReason::Oscillation`]); 2..=64. Default 12: a relay cycle at ≈ 20 Hz makes 40 per
    /// second, a settling step makes a few.
    pub oscillation_reversals: u32,
    /// A reversal is the measured position turning back by at least this much from its last
    /// extremum, mm (hysteresis above encoder quantisation and noise). Default 1 mm.
    pub oscillation_amplitude_mm: f64,
    /// A reversal counts only if the valve command was at least this far from the 5 V centre at
    /// some period since the previous reversal, V (0 < value ≤ 5). Default 4 V: "at the limit".
    pub oscillation_output_v: f64,
}

impl Default for SupervisionParams {
    fn default() -> Self {
        Self {
            min_ferror_mm: 8.0,
            ferror_mm: 30.0,
            max_speed_mm_s: 100.0,
            ferror_timeout_ms: 1500.0,
            oscillation_window_ms: 1000.0,
            oscillation_reversals: 12,
            oscillation_amplitude_mm: 1.0,
            oscillation_output_v: 4.0,
        }
    }
}

/// Most reversals the oscillation detector's fixed ring can hold.
pub const MAX_OSCILLATION_REVERSALS: u32 = 64;

impl SupervisionParams {
    /// Checks every key for `period_s`; paths are `supervision.<field>`.
    pub fn validate(&self, period_s: f64) -> Result<(), ParamError> {
        const P: &str = "supervision";
        ParamError::check_positive(P, "min_ferror_mm", self.min_ferror_mm)?;
        ParamError::check_positive(P, "ferror_mm", self.ferror_mm)?;
        ParamError::check_positive(P, "max_speed_mm_s", self.max_speed_mm_s)?;
        let period_ms = period_s * 1e3;
        for (field, v) in [
            ("ferror_timeout_ms", self.ferror_timeout_ms),
            ("oscillation_window_ms", self.oscillation_window_ms),
        ] {
            if !(v.is_finite() && v >= period_ms && v <= 60_000.0) {
                return Err(ParamError::new(
                    P,
                    field,
                    v,
                    format!("a time in [{period_ms} (one period), 60000] ms"),
                ));
            }
        }
        if !(2..=MAX_OSCILLATION_REVERSALS).contains(&self.oscillation_reversals) {
            return Err(ParamError::new(
                P,
                "oscillation_reversals",
                self.oscillation_reversals,
                format!("a count in [2, {MAX_OSCILLATION_REVERSALS}]"),
            ));
        }
        ParamError::check_positive(P, "oscillation_amplitude_mm", self.oscillation_amplitude_mm)?;
        if !(self.oscillation_output_v.is_finite()
            && self.oscillation_output_v > 0.0
            && self.oscillation_output_v <= 5.0)
        {
            return Err(ParamError::new(
                P,
                "oscillation_output_v",
                self.oscillation_output_v,
                "a distance from the 5 V centre in (0, 5] V",
            ));
        }
        Ok(())
    }
}

/// What a finger does with its valve when it is not tracking (`[finger.stop]` values).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopAction {
    /// An active position hold (IEC 60204-1 stop category 2: power kept, the drive holds still):
    /// the position measured at the stop, through a net-force loop on the chamber pressures,
    /// output limited.
    Hold,
    /// The open-loop output: the calibrated `stop.null_v` if set, else `safe_output_v`
    /// (category 0/1 for a valve: no closed loop, the valve set where it drives least).
    SafeOutput,
}

impl StopAction {
    /// The snake_case name used in the config and status.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Hold => "hold",
            Self::SafeOutput => "safe_output",
        }
    }
}

/// Stop reactions of one finger (`[finger.stop]`), after IEC 60204-1's stop categories.
///
/// Faults whose feedback is lost or suspect (stale feedback, encoder jump, sensor bits, link,
/// MCU, over-run, non-finite values, soft limit, over-pressure) always get the open-loop output:
/// a closed loop on bad feedback could drive the finger anywhere. See [`FaultReason::trusts_feedback`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StopParams {
    /// Idle (start-up, after a reset, after a tracking finger is released). Default `hold`:
    /// start-up must not move a finger, and the closed centre lets it creep.
    pub idle: StopAction,
    /// After an e-stop. Default `safe_output`: IEC 60204-1 asks category 0 or 1 of an emergency
    /// stop; `hold` (category 2) keeps the finger still and is a deliberate choice of the
    /// machine's risk assessment.
    pub e_stop: StopAction,
    /// After a fault whose position feedback is still trusted (following error, oscillation).
    /// Default `hold`.
    pub trusted_fault: StopAction,
    /// The finger's calibrated null voltage, V: the setpoint at which its piston does not move
    /// (docs/operating.md gives the bisection that finds it). Absent: not calibrated, the
    /// open-loop output is `safe_output_v`. Also the hold's starting (feed-forward) output.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub null_v: Option<f64>,
    /// Hold, outer (position) loop: the net-force target's change per mm of position error,
    /// expressed as cap-side pressure, kPa/mm (× the cap area gives N/mm). Default 60: one
    /// encoder count (0.15 mm) asks 9 kPa ≈ 18 N on the ø50 piston, a third of its breakaway
    /// friction, so a stuck piston stays stuck while a sliding one is stopped within a few counts.
    pub hold_kp_kpa_per_mm: f64,
    /// Hold, outer loop integral gain, kPa per mm·s: finds a load the force measured at the stop
    /// did not balance. Integrates only outside `hold_deadband_mm` and while the inner loop is not
    /// at its limit (anti-windup). Default 40.
    pub hold_ki_kpa_per_mm_s: f64,
    /// Position errors up to this are not integrated, mm. Default 0.1 (less than one encoder
    /// count of the default calibration, 0.15 mm): an integral on a quantised error of a piston
    /// held by static friction only winds up until it breaks away and slips (stick-slip hunting).
    pub hold_deadband_mm: f64,
    /// Largest net-force target away from zero, kPa on the cap side. Default 100 (≈ 196 N on
    /// ø50, about 3× the breakaway friction): a hold that cannot hold pushes gently.
    pub hold_max_kpa: f64,
    /// Hold, inner (net-force) loop: V of valve output per kPa of error of
    /// `p_a − rod_side_area_ratio · p_b`. Default 0.02 (10 kPa ≈ 20 N asks 0.2 V).
    pub hold_pressure_kp_v_per_kpa: f64,
    /// Hold, inner loop integral gain, V per kPa·s: finds the valve's null from the pressures,
    /// before the piston moves. Default 0.5.
    pub hold_pressure_ki_v_per_kpa_s: f64,
    /// Largest hold output away from its starting output (`null_v`, else `safe_output_v`), V.
    /// Default 1 V: a hold never drives at full flow.
    pub hold_max_v: f64,
    /// Rod-side (annulus) area over cap-side area of the cylinder, 1 − (rod ⌀ / bore ⌀)².
    /// Default 0.84 (ø50 bore, ø20 rod, seed Table 1): the net pneumatic force is
    /// `A_cap · (p_a − ratio · p_b)` in gauge pressures. In (0, 1].
    pub rod_side_area_ratio: f64,
}

impl Default for StopParams {
    fn default() -> Self {
        Self {
            idle: StopAction::Hold,
            e_stop: StopAction::SafeOutput,
            trusted_fault: StopAction::Hold,
            null_v: None,
            hold_kp_kpa_per_mm: 60.0,
            hold_ki_kpa_per_mm_s: 40.0,
            hold_deadband_mm: 0.1,
            hold_max_kpa: 100.0,
            hold_pressure_kp_v_per_kpa: 0.02,
            hold_pressure_ki_v_per_kpa_s: 0.5,
            hold_max_v: 1.0,
            rod_side_area_ratio: 0.84,
        }
    }
}

impl StopParams {
    /// Checks every key; paths are `stop.<field>`.
    pub fn validate(&self) -> Result<(), ParamError> {
        const P: &str = "stop";
        if let Some(v) = self.null_v {
            if !(v.is_finite() && (0.0..=10.0).contains(&v)) {
                return Err(ParamError::new(
                    P,
                    "null_v",
                    v,
                    "a valve setpoint in [0, 10] V (near the 5 V centre)",
                ));
            }
        }
        for (field, v) in [
            ("hold_kp_kpa_per_mm", self.hold_kp_kpa_per_mm),
            ("hold_ki_kpa_per_mm_s", self.hold_ki_kpa_per_mm_s),
            (
                "hold_pressure_kp_v_per_kpa",
                self.hold_pressure_kp_v_per_kpa,
            ),
            (
                "hold_pressure_ki_v_per_kpa_s",
                self.hold_pressure_ki_v_per_kpa_s,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ParamError::new(P, field, v, "a finite gain >= 0"));
            }
        }
        if !(self.hold_deadband_mm.is_finite() && self.hold_deadband_mm >= 0.0) {
            return Err(ParamError::new(
                P,
                "hold_deadband_mm",
                self.hold_deadband_mm,
                "a finite distance >= 0 mm",
            ));
        }
        if !(self.hold_max_kpa.is_finite()
            && self.hold_max_kpa > 0.0
            && self.hold_max_kpa <= 1000.0)
        {
            return Err(ParamError::new(
                P,
                "hold_max_kpa",
                self.hold_max_kpa,
                "a pressure in (0, 1000] kPa",
            ));
        }
        if !(self.rod_side_area_ratio.is_finite()
            && self.rod_side_area_ratio > 0.0
            && self.rod_side_area_ratio <= 1.0)
        {
            return Err(ParamError::new(
                P,
                "rod_side_area_ratio",
                self.rod_side_area_ratio,
                "a ratio in (0, 1] (rod-side annulus area / cap area)",
            ));
        }
        if !(self.hold_max_v.is_finite() && self.hold_max_v > 0.0 && self.hold_max_v <= 5.0) {
            return Err(ParamError::new(
                P,
                "hold_max_v",
                self.hold_max_v,
                "a voltage in (0, 5] V",
            ));
        }
        Ok(())
    }
}

/// Everything one finger needs besides its period.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FingerConfig {
    /// Encoder counts → mm, ADC codes → kPa, volts → DAC code.
    pub calibration: CalibrationParams,
    /// The control law and its parameters (default ACRPPC-FOPID).
    pub controller: ControllerParams,
    /// +1 or −1: the valve is commanded `5 + valve_sign · u` V, so with +1 a positive u (the
    /// controller asking to extend) raises the setpoint above 5 V. Use −1 when the valve's port 2
    /// feeds the cap side (the MPYE-5's 0…5 V side, docs/physics.md "Mapping"). Default +1
    /// (port 4 → cap, the simulator's default wiring).
    pub valve_sign: i8,
    /// Safety limits.
    pub limits: SafetyLimits,
    /// Following-error and oscillation supervision.
    pub supervision: SupervisionParams,
    /// What the valve does when the finger is not tracking.
    pub stop: StopParams,
    /// How the finger finds its retracted end stop and sets its encoder zero (`[finger.homing]`).
    pub homing: HomingParams,
    /// Open-loop valve setpoint, V in [0, 10], when `stop.null_v` is not calibrated: the output of
    /// a stop without a hold, before the first feedback and at shutdown. Default 5.0, the closed
    /// centre (see the module docs for why, and why it does not hold the piston).
    pub safe_output_v: f64,
    /// Which bits of the MCU's per-finger status byte are faults. Default 0x0F, every bit
    /// docs/protocol.md defines: ENCODER_FAULT 0x01, ADC_FAULT 0x02, ENCODER_SATURATED 0x08
    /// ([`FaultReason::SensorFault`] with the bits), VALVE_SAFE 0x04 (the MCU is not applying our
    /// command, [`FaultReason::ValveSafe`] when it comes alone).
    pub status_fault_mask: u8,
}

impl Default for FingerConfig {
    fn default() -> Self {
        Self {
            calibration: CalibrationParams::default(),
            controller: ControllerParams::default(),
            valve_sign: 1,
            limits: SafetyLimits::default(),
            supervision: SupervisionParams::default(),
            stop: StopParams::default(),
            homing: HomingParams::default(),
            safe_output_v: VALVE_CENTRE_V,
            status_fault_mask: 0x0F,
        }
    }
}

impl FingerConfig {
    /// Checks every key for a finger run at `period_s`; errors name the key path
    /// (`calibration.…`, `controller.…`, `limits.…`, `supervision.…`, `stop.…`, `homing.…`, `valve_sign`,
    /// `safe_output_v`).
    pub fn validate(&self, period_s: f64) -> Result<(), FingerError> {
        ParamError::check_positive("", "period_s", period_s)?;
        self.calibration.validate()?;
        self.controller
            .validate(period_s)
            .map_err(|e| e.under("controller"))?;
        self.limits.validate(period_s)?;
        self.supervision.validate(period_s)?;
        self.stop.validate()?;
        self.homing.validate(period_s)?;
        let target_mm = self.homing.backoff_target_mm();
        if !(self.limits.soft_min_mm..=self.limits.soft_max_mm).contains(&target_mm) {
            return Err(ParamError::new(
                "homing",
                "backoff_mm",
                self.homing.backoff_mm,
                format!(
                    "a distance that puts home_mm + backoff_mm = {target_mm} mm inside the soft \
                     limits [{}, {}] mm",
                    self.limits.soft_min_mm, self.limits.soft_max_mm
                ),
            )
            .into());
        }
        if self.valve_sign != 1 && self.valve_sign != -1 {
            return Err(ParamError::new(
                "",
                "valve_sign",
                self.valve_sign,
                "+1 (u > 0 opens towards port 4) or -1 (towards port 2)",
            )
            .into());
        }
        if !(self.safe_output_v.is_finite() && (0.0..=10.0).contains(&self.safe_output_v)) {
            return Err(ParamError::new(
                "",
                "safe_output_v",
                self.safe_output_v,
                "a valve setpoint in [0, 10] V (5 V is the closed centre)",
            )
            .into());
        }
        Ok(())
    }
}

/// Why a finger could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FingerError {
    /// A controller, limit or finger-level key is out of range (the path names it).
    #[error(transparent)]
    Param(#[from] ParamError),
    /// A calibration key is out of range (the message names `calibration.<path>`).
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
}

pub use crate::fault::{FaultReason, STATUS_VALVE_SAFE};

/// The finger's state machine (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FingerState {
    /// No reference: the safe output.
    #[default]
    Idle,
    /// Following a reference in closed loop.
    Tracking,
    /// Finding the retracted end stop and setting the encoder zero (the homing sequence,
    /// [`crate::homing`]); back to `Idle`, holding at the back-off position, when done.
    Homing,
    /// Playing an open-loop valve program ([`crate::excite`]): no controller, the window and
    /// speed guards; at its end the finger holds (idle, hold).
    OpenLoop,
    /// Latched fault: the safe output until `reset`.
    Fault(FaultReason),
}

/// One tick of feedback from the MCU for this finger, in raw codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FingerFeedback {
    /// Joint encoder count.
    pub encoder_count: i32,
    /// Chamber A (cap side) pressure ADC code.
    pub pa_code: AdcCode,
    /// Chamber B (rod side) pressure ADC code.
    pub pb_code: AdcCode,
    /// The MCU's per-finger status bits (docs/protocol.md "Feedback"); 0 = healthy.
    pub status_bits: u8,
    /// True when this sample arrived this tick; false when the caller repeats an old one.
    pub fresh: bool,
}

/// What one step produced. `Copy`, fixed size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FingerOutput {
    /// Valve setpoint, V in [0, 10].
    pub valve_v: f64,
    /// The same as a DAC code through the finger's calibration (what goes on the wire).
    pub valve_code: DacCode,
    /// State after this step.
    pub state: FingerState,
    /// Last measured position, mm (NaN before the first feedback).
    pub position_mm: f64,
    /// Reference after clamping to the soft limits, mm (NaN when not tracking).
    pub reference_mm: f64,
    /// Last chamber A pressure, kPa gauge (NaN before the first feedback).
    pub pa_kpa: f64,
    /// Last chamber B pressure, kPa gauge (NaN before the first feedback).
    pub pb_kpa: f64,
    /// The controller stepped in this tick (tracking with fresh feedback).
    pub controlled: bool,
    /// The controller's diagnostics of its last step (zeros before the first).
    pub control: ControlOutput,
    /// The stop reaction driving the valve: None while tracking, else hold or the open-loop
    /// output (what status shows, so an operator sees why a finger holds).
    pub stop: Option<StopAction>,
    /// Homed, homing (which phase) or not homed, after this step.
    pub homing: HomingStatus,
    /// What homing did in this step, if anything (for the journal).
    pub homing_event: Option<HomingEvent>,
}

/// How [`Finger::swap_controller`] went.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SwapOutcome {
    /// Swapped; histories, integrator and envelope clock carried over (bumpless).
    Bumpless,
    /// Swapped; kind, orders or method differ, so the new controller starts fresh.
    Fresh,
    /// Refused: built for another period. The finger keeps its controller and the returned box
    /// is the rejected new one.
    WrongPeriod,
}

/// One finger: calibration, safety, reference and controller. See the module docs.
#[derive(Debug)]
pub struct Finger {
    config: FingerConfig,
    period_s: f64,
    cal: Calibration,
    controller: Box<Controller>,
    reference: Option<Reference>,
    state: FingerState,
    timeout_ticks: u32,
    /// Steps since the last fresh feedback (or since construction / reset).
    stale_ticks: u32,
    /// Steps since the reference was set (its clock).
    ref_ticks: u64,
    /// The next controller step starts a new envelope segment.
    pending_restart: bool,
    last_segment: u32,
    last_count: Option<i32>,
    position_mm: f64,
    pa_kpa: f64,
    pb_kpa: f64,
    reference_mm: f64,
    valve_v: f64,
    control: ControlOutput,
    steps: u64,
    /// The stop reaction in force (None while tracking).
    stop: Option<StopAction>,
    /// The position the hold keeps, mm (NaN until captured at the first feedback).
    hold_target_mm: f64,
    /// The net force measured when the hold began, as cap-side kPa (NaN until captured).
    hold_start_kpa: f64,
    /// The hold's outer (position) integral, kPa.
    hold_force_i_kpa: f64,
    /// The hold's inner (net-force) integral, V.
    hold_i_v: f64,
    /// The sign of the inner loop's saturation in the last hold step (0: within its limit).
    hold_saturated: i8,
    /// Following-error time-out in periods.
    ferror_ticks: u32,
    /// Consecutive periods with |e| outside the following-error window.
    ferror_over: u32,
    /// The clamped reference of the previous period, mm (NaN at a tracking start).
    prev_reference_mm: f64,
    osc: Oscillation,
    homing: Homing,
    /// The encoder zero was set at the stop and has not been lost since.
    homed: bool,
    /// The open-loop program played in [`FingerState::OpenLoop`], kept after it ends until a
    /// new one replaces it (handed back then, so it is never freed on the RT thread).
    program: Option<Box<ValveProgram>>,
    /// Periods since the program started.
    program_ticks: u64,
    /// The program's segment walk: (index, start time s).
    program_cursor: (usize, f64),
    /// The segment playing (or the last one played).
    program_segment: usize,
    /// The window guard's edges, mm.
    program_window_mm: (f64, f64),
    /// How the last program ended, until the caller takes it ([`Finger::take_program_end`]).
    program_end: Option<ProgramEnd>,
    /// The last positions while the program plays, for the speed guard (a fixed ring).
    speed_ring_mm: [f64; SPEED_WINDOW_TICKS + 1],
    speed_head: usize,
    speed_len: usize,
}

/// The oscillation detector's state: a fixed ring of the step numbers of the last saturated
/// reversals (no allocation).
#[derive(Debug, Clone)]
struct Oscillation {
    window_ticks: u64,
    needed: usize,
    amplitude_mm: f64,
    output_v: f64,
    ring: [u64; MAX_OSCILLATION_REVERSALS as usize],
    head: usize,
    len: usize,
    /// +1 rising, −1 falling, 0 not yet known.
    dir: i8,
    /// The running extremum in `dir`, mm (NaN before the first sample).
    extremum_mm: f64,
    saturated: bool,
}

impl Oscillation {
    fn new(p: &SupervisionParams, period_s: f64) -> Self {
        Self {
            window_ticks: ticks_for_ms(p.oscillation_window_ms, period_s).into(),
            needed: p.oscillation_reversals as usize,
            amplitude_mm: p.oscillation_amplitude_mm,
            output_v: p.oscillation_output_v,
            ring: [0; MAX_OSCILLATION_REVERSALS as usize],
            head: 0,
            len: 0,
            dir: 0,
            extremum_mm: f64::NAN,
            saturated: false,
        }
    }

    fn clear(&mut self) {
        self.len = 0;
        self.dir = 0;
        self.extremum_mm = f64::NAN;
        self.saturated = false;
    }

    /// One controlled period at `step`: the measured position and the valve's distance from the
    /// centre. True when the limit cycle is confirmed.
    fn push(&mut self, step: u64, position_mm: f64, output_from_centre_v: f64) -> bool {
        self.saturated |= output_from_centre_v.abs() >= self.output_v;
        if !self.extremum_mm.is_finite() {
            self.extremum_mm = position_mm;
            return false;
        }
        let a = self.amplitude_mm;
        let reversed = match self.dir {
            1 if position_mm > self.extremum_mm => {
                self.extremum_mm = position_mm;
                false
            }
            -1 if position_mm < self.extremum_mm => {
                self.extremum_mm = position_mm;
                false
            }
            1 => position_mm < self.extremum_mm - a,
            -1 => position_mm > self.extremum_mm + a,
            _ => {
                if (position_mm - self.extremum_mm).abs() > a {
                    self.dir = if position_mm > self.extremum_mm {
                        1
                    } else {
                        -1
                    };
                    self.extremum_mm = position_mm;
                }
                false
            }
        };
        if !reversed {
            return false;
        }
        self.dir = -self.dir;
        self.extremum_mm = position_mm;
        let counted = self.saturated;
        self.saturated = false;
        if !counted {
            return false;
        }
        let cap = self.ring.len();
        self.ring[self.head] = step;
        self.head = (self.head + 1) % cap;
        self.len = (self.len + 1).min(cap);
        if self.len < self.needed {
            return false;
        }
        let oldest = self.ring[(self.head + cap - self.needed) % cap];
        step - oldest <= self.window_ticks
    }
}

/// `ms` in whole periods (rounded up, at least 1).
fn ticks_for_ms(ms: f64, period_s: f64) -> u32 {
    let n = (ms * 1e-3 / period_s - 1e-9).ceil();
    n.clamp(1.0, f64::from(u32::MAX)) as u32
}

impl Finger {
    /// Validates `config` for `period_s` and allocates everything (calibration, controller).
    /// Starts Idle with the safe output.
    pub fn new(config: &FingerConfig, period_s: f64) -> Result<Self, FingerError> {
        config.validate(period_s)?;
        let cal = Calibration::new(&config.calibration)?;
        let controller = Box::new(
            Controller::new(&config.controller, period_s).map_err(|e| e.under("controller"))?,
        );
        let mut finger = Self {
            timeout_ticks: config.limits.timeout_ticks(period_s),
            config: config.clone(),
            period_s,
            cal,
            controller,
            reference: None,
            state: FingerState::Idle,
            stale_ticks: 0,
            ref_ticks: 0,
            pending_restart: true,
            last_segment: 0,
            last_count: None,
            position_mm: f64::NAN,
            pa_kpa: f64::NAN,
            pb_kpa: f64::NAN,
            reference_mm: f64::NAN,
            valve_v: config.safe_output_v,
            control: ControlOutput::default(),
            steps: 0,
            stop: None,
            hold_target_mm: f64::NAN,
            hold_start_kpa: f64::NAN,
            hold_force_i_kpa: 0.0,
            hold_i_v: 0.0,
            hold_saturated: 0,
            ferror_ticks: ticks_for_ms(config.supervision.ferror_timeout_ms, period_s),
            ferror_over: 0,
            prev_reference_mm: f64::NAN,
            osc: Oscillation::new(&config.supervision, period_s),
            homing: Homing::new(&config.homing, period_s),
            homed: false,
            program: None,
            program_ticks: 0,
            program_cursor: (0, 0.0),
            program_segment: 0,
            program_window_mm: (f64::NAN, f64::NAN),
            program_end: None,
            speed_ring_mm: [f64::NAN; SPEED_WINDOW_TICKS + 1],
            speed_head: 0,
            speed_len: 0,
        };
        finger.begin_stop();
        Ok(finger)
    }

    /// The open-loop valve output: the calibrated null voltage if configured, else
    /// `safe_output_v`.
    pub fn open_loop_v(&self) -> f64 {
        self.config.stop.null_v.unwrap_or(self.config.safe_output_v)
    }

    /// The stop reaction in force (None while tracking).
    pub fn stop_reaction(&self) -> Option<StopAction> {
        self.stop
    }

    /// The position an active hold keeps, mm (None when not holding or not yet captured).
    pub fn hold_target_mm(&self) -> Option<f64> {
        (self.stop == Some(StopAction::Hold) && self.hold_target_mm.is_finite())
            .then_some(self.hold_target_mm)
    }

    /// Chooses the stop reaction for the (non-tracking) state just entered and captures the
    /// position to hold; the valve gets the open-loop output until the hold's first step.
    fn begin_stop(&mut self) {
        let s = &self.config.stop;
        let action = match self.state {
            FingerState::Tracking | FingerState::Homing | FingerState::OpenLoop => {
                self.stop = None;
                return;
            }
            FingerState::Idle => s.idle,
            FingerState::Fault(FaultReason::EStop) => s.e_stop,
            FingerState::Fault(r) if r.trusts_feedback() => s.trusted_fault,
            FingerState::Fault(_) => StopAction::SafeOutput,
        };
        self.stop = Some(action);
        self.hold_target_mm = self.position_mm;
        self.hold_start_kpa = self.net_force_kpa();
        self.hold_force_i_kpa = 0.0;
        self.hold_i_v = 0.0;
        self.hold_saturated = 0;
        self.valve_v = self.open_loop_v();
    }

    /// The net pneumatic force on the piston along +x as cap-side gauge pressure, kPa:
    /// `p_a − rod_side_area_ratio · p_b` (× the cap area gives N). NaN before the first feedback.
    fn net_force_kpa(&self) -> f64 {
        self.pa_kpa - self.config.stop.rod_side_area_ratio * self.pb_kpa
    }

    /// One period of the hold (docs/operating.md "Stopping"): a cascade of
    /// * an outer PI on the held position whose output is a net-force target φ_ref, kPa on the
    ///   cap side, starting from the force measured when the hold began (what kept the piston
    ///   still then keeps it still now) and limited to ± `hold_max_kpa`, its integral frozen
    ///   inside `hold_deadband_mm` and while the inner loop is at its limit; and
    /// * an inner PI on the measured net force φ = p_a − ratio · p_b about the open-loop
    ///   output, limited to ± `hold_max_v`, integrating only while unsaturated (or unwinding).
    ///
    /// The inner loop sees the chamber pressures drift (centre leakage, a null off 5 V) long
    /// before the static friction gives way and the encoder sees a count, so it finds the
    /// valve's null without the piston moving.
    fn hold_step(&mut self) -> f64 {
        let s = &self.config.stop;
        let dt = self.period_s;
        let phi_kpa = self.net_force_kpa();
        let f_lim = s.hold_max_kpa;
        if !self.hold_start_kpa.is_finite() {
            self.hold_start_kpa = phi_kpa;
        }
        let start_kpa = self.hold_start_kpa.clamp(-f_lim, f_lim);
        let e_mm = self.hold_target_mm - self.position_mm;
        let e_int_mm = if e_mm.abs() > s.hold_deadband_mm {
            e_mm
        } else {
            0.0
        };
        // ± 2 · hold_max_kpa: enough to take the target across its whole range from any start.
        let fi_next = (self.hold_force_i_kpa + s.hold_ki_kpa_per_mm_s * e_int_mm * dt)
            .clamp(-2.0 * f_lim, 2.0 * f_lim);
        let pushes = fi_next - self.hold_force_i_kpa;
        if self.hold_saturated == 0 || pushes * f64::from(self.hold_saturated) < 0.0 {
            self.hold_force_i_kpa = fi_next;
        }
        let target_kpa =
            (start_kpa + s.hold_kp_kpa_per_mm * e_mm + self.hold_force_i_kpa).clamp(-f_lim, f_lim);
        let err_kpa = target_kpa - phi_kpa;
        let lim = s.hold_max_v;
        let p_v = s.hold_pressure_kp_v_per_kpa * err_kpa;
        let i_next =
            (self.hold_i_v + s.hold_pressure_ki_v_per_kpa_s * err_kpa * dt).clamp(-lim, lim);
        if (p_v + i_next).abs() <= lim || i_next.abs() < self.hold_i_v.abs() {
            self.hold_i_v = i_next;
        }
        let raw_v = p_v + self.hold_i_v;
        self.hold_saturated = if raw_v > lim {
            1
        } else if raw_v < -lim {
            -1
        } else {
            0
        };
        let u_v = raw_v.clamp(-lim, lim);
        (self.open_loop_v() + f64::from(self.config.valve_sign) * u_v).clamp(0.0, 10.0)
    }

    /// Following-error and oscillation checks after a controlled period.
    fn supervise(&mut self, reference_speed_mm_s: f64) {
        let sup = &self.config.supervision;
        let window_mm = sup
            .min_ferror_mm
            .max(sup.ferror_mm * reference_speed_mm_s / sup.max_speed_mm_s);
        if (self.reference_mm - self.position_mm).abs() > window_mm {
            self.ferror_over = self.ferror_over.saturating_add(1);
        } else {
            self.ferror_over = 0;
        }
        let from_centre_v = self.valve_v - VALVE_CENTRE_V;
        if self.ferror_over >= self.ferror_ticks {
            self.fault(FaultReason::FollowingError);
        } else if self.osc.push(self.steps, self.position_mm, from_centre_v) {
            self.fault(FaultReason::Oscillation);
        }
    }

    /// Clears the supervision state at a tracking start.
    fn start_supervision(&mut self) {
        self.ferror_over = 0;
        self.prev_reference_mm = f64::NAN;
        self.osc.clear();
    }

    /// The configuration in use (the controller part is the one given at construction; after a
    /// swap see [`Finger::controller`]).
    pub fn config(&self) -> &FingerConfig {
        &self.config
    }

    /// The control period, s.
    pub fn period_s(&self) -> f64 {
        self.period_s
    }

    /// The calibration in use.
    pub fn calibration(&self) -> &Calibration {
        &self.cal
    }

    /// The open-loop stop output ([`Self::open_loop_v`]: the calibrated null voltage, else
    /// `safe_output_v`) as a DAC code through this finger's calibration: what goes on the wire
    /// at shutdown and before the first step.
    pub fn safe_output_code(&self) -> DacCode {
        self.cal.dac_from_volts(self.open_loop_v())
    }

    /// The controller in use.
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// The reference in use, if any.
    pub fn reference(&self) -> Option<&Reference> {
        self.reference.as_ref()
    }

    /// Current state.
    pub fn state(&self) -> FingerState {
        self.state
    }

    /// Time on the reference's clock, s (steps since it was set × period).
    pub fn reference_time_s(&self) -> f64 {
        self.ref_ticks as f64 * self.period_s
    }

    /// Steps taken since construction.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Last measured position, mm (NaN before the first feedback).
    pub fn position_mm(&self) -> f64 {
        self.position_mm
    }

    /// Feedback timeout in periods.
    pub fn timeout_ticks(&self) -> u32 {
        self.timeout_ticks
    }

    /// Follow `reference` from the next step on; its time 0 is that step. Returns the previous
    /// reference so the caller can drop it off the RT thread. From Idle this starts Tracking with
    /// a freshly reset controller; while Tracking the controller keeps its state and the envelope
    /// restarts (a new segment, docs/control.md "Envelope restart"). In Fault the reference
    /// is stored but not followed until [`Finger::reset`], which hands it back.
    pub fn set_reference(&mut self, reference: Reference) -> Option<Reference> {
        let old = self.reference.replace(reference);
        self.ref_ticks = 0;
        self.pending_restart = true;
        self.last_segment = 0;
        if self.state == FingerState::OpenLoop {
            self.program_end = Some(ProgramEnd::Superseded);
            self.state = FingerState::Idle;
        }
        if matches!(self.state, FingerState::Idle | FingerState::Homing) {
            // A reference (the engine only sends a hold here) aborts a homing.
            self.homing.cancel();
            self.controller.reset();
            self.state = FingerState::Tracking;
            self.stop = None;
            self.start_supervision();
        }
        old
    }

    /// Hold the last measured position (clamped to the soft limits) in closed loop. Returns the
    /// previous reference. Without any feedback yet there is nothing to hold: the finger goes Idle
    /// (safe output). In Fault it does nothing but return None.
    pub fn hold_here(&mut self) -> Option<Reference> {
        if matches!(self.state, FingerState::Fault(_)) {
            return None;
        }
        if !self.position_mm.is_finite() {
            self.state = FingerState::Idle;
            self.reference_mm = f64::NAN;
            self.begin_stop();
            return self.reference.take();
        }
        let l = &self.config.limits;
        let position_mm = self.position_mm.clamp(l.soft_min_mm, l.soft_max_mm);
        self.set_reference(Reference::Hold { position_mm })
    }

    /// Plays `program` open-loop from the next step on ([`crate::excite`], state
    /// [`FingerState::OpenLoop`]). Returns the previous program and reference (the caller drops
    /// them off the RT thread); a tracking finger's reference is released. Refused, with the
    /// program handed back, in a fault, before the first feedback, or when the position is not
    /// inside the program's window. The program must have been validated
    /// ([`ValveProgram::validate`]).
    ///
    /// # Real-time
    ///
    /// Moves boxes, allocates and frees nothing.
    #[allow(clippy::type_complexity)] // the two hand-backs, named in the doc
    pub fn start_program(
        &mut self,
        program: Box<ValveProgram>,
    ) -> Result<(Option<Box<ValveProgram>>, Option<Reference>), (Box<ValveProgram>, StartRefusal)>
    {
        if matches!(self.state, FingerState::Fault(_)) {
            return Err((program, StartRefusal::Faulted));
        }
        if !self.position_mm.is_finite() {
            return Err((program, StartRefusal::NoFeedback));
        }
        let l = &self.config.limits;
        let (lo, hi) = program.window_mm(l.soft_min_mm, l.soft_max_mm);
        if !(lo < hi && self.position_mm >= lo && self.position_mm <= hi) {
            return Err((program, StartRefusal::OutsideWindow));
        }
        if self.state == FingerState::OpenLoop {
            self.program_end = Some(ProgramEnd::Superseded);
        }
        // A program aborts a homing (the engine refuses one while homing; this keeps the
        // finger's own state consistent).
        self.homing.cancel();
        let old_program = self.program.replace(program);
        let old_reference = self.reference.take();
        self.state = FingerState::OpenLoop;
        self.stop = None;
        self.reference_mm = f64::NAN;
        self.program_ticks = 0;
        self.program_cursor = (0, 0.0);
        self.program_segment = 0;
        self.program_window_mm = (lo, hi);
        self.speed_len = 0;
        self.speed_head = 0;
        Ok((old_program, old_reference))
    }

    /// The last program started (kept after it ended).
    pub fn program(&self) -> Option<&ValveProgram> {
        self.program.as_deref()
    }

    /// The program segment playing (or last played).
    pub fn program_segment(&self) -> usize {
        self.program_segment
    }

    /// How the last program ended, once: the engine reports it as an event.
    pub fn take_program_end(&mut self) -> Option<ProgramEnd> {
        self.program_end.take()
    }

    /// One open-loop period: the guards on the position just measured, then the program's
    /// voltage (or its end into the hold).
    fn program_step(&mut self, fresh: bool) {
        let (lo, hi) = self.program_window_mm;
        let y = self.position_mm;
        if fresh {
            let n = self.speed_ring_mm.len();
            self.speed_ring_mm[self.speed_head] = y;
            self.speed_head = (self.speed_head + 1) % n;
            self.speed_len = (self.speed_len + 1).min(n);
        }
        if !(y >= lo && y <= hi) {
            return self.end_program(ProgramEnd::Window);
        }
        let n = self.speed_ring_mm.len();
        if self.speed_len == n {
            // The newest sample is just behind the head, the oldest at it.
            let newest = self.speed_ring_mm[(self.speed_head + n - 1) % n];
            let oldest = self.speed_ring_mm[self.speed_head];
            let speed = (newest - oldest).abs() / (SPEED_WINDOW_TICKS as f64 * self.period_s);
            if let Some(p) = &self.program {
                if speed > p.max_speed_mm_s {
                    return self.end_program(ProgramEnd::Speed);
                }
            }
        }
        let t_s = self.program_ticks as f64 * self.period_s;
        self.program_ticks = self.program_ticks.saturating_add(1);
        let Some(p) = &self.program else {
            return self.end_program(ProgramEnd::Completed);
        };
        match p.volts_at(t_s, &mut self.program_cursor) {
            Some((segment, v)) => {
                self.program_segment = segment;
                self.valve_v = match p.relative_to {
                    crate::excite::VoltageBase::Null => {
                        self.config.stop.null_v.unwrap_or(VALVE_CENTRE_V)
                            + f64::from(self.config.valve_sign) * v
                    }
                    crate::excite::VoltageBase::Absolute => v,
                }
                .clamp(0.0, 10.0);
            }
            None => self.end_program(ProgramEnd::Completed),
        }
    }

    /// Ends the program into the active hold of the position measured now (whatever
    /// `stop.idle` says: the program drove the finger, so it must not be left to creep).
    fn end_program(&mut self, end: ProgramEnd) {
        self.program_end = Some(end);
        self.state = FingerState::Idle;
        self.begin_stop();
        self.stop = Some(StopAction::Hold);
    }

    /// Emergency stop: Fault(EStop) (unless already faulted), safe output from now on.
    pub fn estop(&mut self) {
        self.fault(FaultReason::EStop);
    }

    /// Puts the finger in Fault(`reason`) — for faults only the engine sees (overruns, link,
    /// MCU). The first fault is kept until [`Finger::reset`].
    pub fn fault(&mut self, reason: FaultReason) {
        if !matches!(self.state, FingerState::Fault(_)) {
            self.homing.cancel();
            if self.state == FingerState::OpenLoop {
                self.program_end = Some(ProgramEnd::Fault(reason));
            }
            self.state = FingerState::Fault(reason);
            self.reference_mm = f64::NAN;
            self.begin_stop();
        }
    }

    /// Clears a fault (or stops tracking): Idle, controller reset, the stale-feedback timer
    /// restarted. Returns the reference for dropping off the RT thread.
    pub fn reset(&mut self) -> Option<Reference> {
        self.homing.cancel();
        if self.state == FingerState::OpenLoop {
            self.program_end = Some(ProgramEnd::Superseded);
        }
        self.state = FingerState::Idle;
        self.controller.reset();
        self.stale_ticks = 0;
        self.pending_restart = true;
        self.reference_mm = f64::NAN;
        self.control = ControlOutput::default();
        self.begin_stop();
        self.reference.take()
    }

    /// Swaps in a controller built off the RT thread. It first takes over the running one's state
    /// ([`Controller::transfer_state_from`]: bumpless when kind, orders and method match). Returns
    /// the box to drop off the RT thread (the old controller, or the new one if refused) and what
    /// happened. A controller for another period is refused.
    pub fn swap_controller(&mut self, mut new: Box<Controller>) -> (Box<Controller>, SwapOutcome) {
        if new.period_s() != self.period_s {
            return (new, SwapOutcome::WrongPeriod);
        }
        let outcome = if new.transfer_state_from(&self.controller) {
            SwapOutcome::Bumpless
        } else {
            // A fresh controller must restart its envelope at its first step.
            self.pending_restart = true;
            SwapOutcome::Fresh
        };
        let old = std::mem::replace(&mut self.controller, new);
        (old, outcome)
    }

    /// One control period. `feedback` is this tick's sample for this finger (None, or one with
    /// `fresh == false`, when nothing new arrived). Never returns a NaN valve command.
    ///
    /// # Real-time
    ///
    /// Called by the RT engine once per period for each finger. Allocates nothing, takes no
    /// lock, reads no clock, does no I/O: O(GL memory) arithmetic on state built by
    /// [`Finger::new`].
    pub fn step(&mut self, feedback: Option<&FingerFeedback>) -> FingerOutput {
        self.steps = self.steps.wrapping_add(1);
        let fresh = feedback.filter(|f| f.fresh);
        match fresh {
            Some(f) => self.absorb(f),
            None => {
                self.stale_ticks = self.stale_ticks.saturating_add(1);
                if self.stale_ticks >= self.timeout_ticks {
                    self.fault(FaultReason::StaleFeedback);
                }
            }
        }
        let mut controlled = false;
        let mut homing_event = None;
        if self.state == FingerState::Homing {
            homing_event = self.homing_period(fresh.is_some());
        }
        if self.state == FingerState::Tracking {
            let t_s = self.ref_ticks as f64 * self.period_s;
            self.ref_ticks = self.ref_ticks.saturating_add(1);
            if let Some(reference) = &self.reference {
                let sample = reference.sample(t_s);
                let l = &self.config.limits;
                self.reference_mm = sample.position_mm.clamp(l.soft_min_mm, l.soft_max_mm);
                let reference_speed_mm_s = if self.prev_reference_mm.is_finite() {
                    ((self.reference_mm - self.prev_reference_mm) / self.period_s).abs()
                } else {
                    0.0
                };
                self.prev_reference_mm = self.reference_mm;
                let segment_start = self.pending_restart || sample.segment != self.last_segment;
                if fresh.is_some() && self.position_mm.is_finite() {
                    match self
                        .controller
                        .step(self.reference_mm, self.position_mm, segment_start)
                    {
                        Ok(c) => {
                            self.control = c;
                            self.pending_restart = false;
                            self.last_segment = sample.segment;
                            self.valve_v = (VALVE_CENTRE_V
                                + f64::from(self.config.valve_sign) * c.u_v)
                                .clamp(0.0, 10.0);
                            controlled = true;
                            self.supervise(reference_speed_mm_s);
                        }
                        Err(_) => self.fault(FaultReason::NonFinite),
                    }
                } else if !self.position_mm.is_finite() {
                    // Tracking before the first feedback: nothing to close the loop on.
                    self.valve_v = self.open_loop_v();
                }
                // else: a tick without fresh feedback holds the previous command.
            }
        }
        if self.state == FingerState::OpenLoop {
            self.program_step(fresh.is_some());
        }
        if !matches!(
            self.state,
            FingerState::Tracking | FingerState::Homing | FingerState::OpenLoop
        ) {
            match self.stop {
                Some(StopAction::Hold) if fresh.is_some() && self.position_mm.is_finite() => {
                    if !self.hold_target_mm.is_finite() {
                        // Stopped before any feedback: hold where the first one says we are.
                        self.hold_target_mm = self.position_mm;
                        self.hold_start_kpa = self.net_force_kpa();
                    }
                    self.valve_v = self.hold_step();
                }
                // A hold without fresh feedback keeps its last command (like tracking).
                Some(StopAction::Hold) if self.hold_target_mm.is_finite() => {}
                _ => self.valve_v = self.open_loop_v(),
            }
        }
        let valve_v = if self.valve_v.is_finite() {
            self.valve_v
        } else {
            self.open_loop_v()
        };
        FingerOutput {
            valve_v,
            valve_code: self.cal.dac_from_volts(valve_v),
            state: self.state,
            position_mm: self.position_mm,
            reference_mm: if self.state == FingerState::Tracking {
                self.reference_mm
            } else {
                f64::NAN
            },
            pa_kpa: self.pa_kpa,
            pb_kpa: self.pb_kpa,
            controlled,
            control: self.control,
            stop: self.stop,
            homing: self.homing_status(),
            homing_event,
        }
    }

    /// Starts homing (module [`crate::homing`]): the finger leaves Idle or Tracking for
    /// [`FingerState::Homing`] and is not homed until the new stop is found. Returns the reference
    /// it was following, for dropping off the RT thread. A faulted finger does not start (reset
    /// it first): returns None and stays as it is.
    pub fn start_homing(&mut self) -> Option<Reference> {
        if matches!(self.state, FingerState::Fault(_)) {
            return None;
        }
        if self.state == FingerState::OpenLoop {
            self.program_end = Some(ProgramEnd::Superseded);
        }
        self.state = FingerState::Homing;
        self.stop = None;
        self.homed = false;
        self.reference_mm = f64::NAN;
        self.homing.start();
        self.reference.take()
    }

    /// Whether the encoder zero was set at the stop and not lost since.
    pub fn homed(&self) -> bool {
        self.homed
    }

    /// Whether position commands need a homed finger (`homing.required`) and it is not homed.
    pub fn needs_homing(&self) -> bool {
        self.config.homing.required && !self.homed
    }

    /// Not homed, homing (which phase), or homed.
    pub fn homing_status(&self) -> HomingStatus {
        match self.homing.phase() {
            Some(p) if self.state == FingerState::Homing => HomingStatus::Homing(p),
            _ if self.homed => HomingStatus::Homed,
            _ => HomingStatus::NotHomed,
        }
    }

    /// The MCU lost its counts (it rebooted, or the link to it went away): the zero is no longer
    /// known. A homing under way carries on (it finds the stop in the new counts).
    pub fn forget_home(&mut self) {
        self.homed = false;
    }

    /// The valve output that drives towards the retracted stop: the open-loop output moved
    /// `homing.seek_offset_v` towards retraction (`5 + valve_sign · u` with u < 0 retracts).
    pub fn homing_seek_v(&self) -> f64 {
        (self.open_loop_v() - f64::from(self.config.valve_sign) * self.config.homing.seek_offset_v)
            .clamp(0.0, 10.0)
    }

    /// One period of homing (module [`crate::homing`]); `fresh` when this period brought feedback.
    fn homing_period(&mut self, fresh: bool) -> Option<HomingEvent> {
        let sample = match self.last_count {
            Some(encoder_count) if fresh && self.position_mm.is_finite() => Some(HomingSample {
                encoder_count,
                position_mm: self.position_mm,
                pa_kpa: self.pa_kpa,
                pb_kpa: self.pb_kpa,
            }),
            _ => None,
        };
        match self.homing.step(sample.as_ref()) {
            HomingStep::Seek => {
                self.valve_v = self.homing_seek_v();
                None
            }
            HomingStep::StopFound { encoder_count } => {
                let home_mm = self.config.homing.home_mm;
                let zero_count = self.cal.set_zero_at(encoder_count, home_mm);
                self.position_mm = self.cal.mm_from_counts(encoder_count);
                self.homed = true;
                // The back-off: the hold, towards the target, from the force pressing the
                // piston into the stop now.
                self.hold_target_mm = self.config.homing.backoff_target_mm();
                self.hold_start_kpa = self.net_force_kpa();
                self.hold_force_i_kpa = 0.0;
                self.hold_i_v = 0.0;
                self.hold_saturated = 0;
                self.valve_v = self.hold_step();
                Some(HomingEvent::StopFound {
                    encoder_count,
                    zero_count,
                    home_mm,
                })
            }
            HomingStep::Backoff => {
                if fresh {
                    self.valve_v = self.hold_step();
                }
                None
            }
            HomingStep::Done => {
                self.state = FingerState::Idle;
                if self.config.stop.idle == StopAction::Hold {
                    // Carry on with the back-off's hold, its target and integrals: no bump.
                    self.stop = Some(StopAction::Hold);
                } else {
                    self.begin_stop();
                }
                Some(HomingEvent::Done {
                    position_mm: self.position_mm,
                })
            }
            HomingStep::Fault(f) => {
                self.fault(f.into());
                Some(HomingEvent::Failed(f))
            }
            HomingStep::Inactive => {
                // Unreachable (Homing state means the sequence runs); stop safely if it happens.
                self.state = FingerState::Idle;
                self.begin_stop();
                None
            }
        }
    }

    /// Converts a fresh sample and runs the checks that apply in every state.
    fn absorb(&mut self, f: &FingerFeedback) {
        let gap_ticks = self.stale_ticks.saturating_add(1);
        self.stale_ticks = 0;
        let position_mm = self.cal.mm_from_counts(f.encoder_count);
        let pa_kpa = self.cal.pa_kpa(f.pa_code);
        let pb_kpa = self.cal.pb_kpa(f.pb_code);
        let previous_mm = self.last_count.map(|c| self.cal.mm_from_counts(c));
        self.last_count = Some(f.encoder_count);
        self.position_mm = position_mm;
        self.pa_kpa = pa_kpa;
        self.pb_kpa = pb_kpa;
        if matches!(self.state, FingerState::Fault(_)) {
            return;
        }
        let l = &self.config.limits;
        let bits = f.status_bits & self.config.status_fault_mask;
        if bits & !STATUS_VALVE_SAFE != 0 {
            // A sensor bit names the sensor; VALVE_SAFE beside it is that fault's consequence.
            self.fault(FaultReason::SensorFault(bits));
        } else if bits != 0 {
            self.fault(FaultReason::ValveSafe);
        } else if !(position_mm.is_finite() && pa_kpa.is_finite() && pb_kpa.is_finite()) {
            self.fault(FaultReason::NonFinite);
        } else if previous_mm
            .is_some_and(|p| (position_mm - p).abs() > l.encoder_jump_max_mm * f64::from(gap_ticks))
        {
            self.fault(FaultReason::EncoderJump);
        } else if pa_kpa > l.pressure_max_kpa || pb_kpa > l.pressure_max_kpa {
            self.fault(FaultReason::OverPressure);
        } else if matches!(self.state, FingerState::Tracking | FingerState::OpenLoop)
            && (position_mm < l.soft_min_mm - l.soft_overtravel_mm
                || position_mm > l.soft_max_mm + l.soft_overtravel_mm)
        {
            self.fault(FaultReason::SoftLimit);
        }
    }
}
