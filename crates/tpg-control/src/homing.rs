//! Homing: finding the retracted end stop of a finger whose incremental encoder does not know
//! where it is (after every MCU power-up the count starts wherever the MCU starts it).
//!
//! The sequence, one [`Homing::step`](crate::homing::Homing::step) per control period
//! (docs/operating.md "Homing"):
//! 1. **Seek**: the valve is opened a bounded amount towards retraction
//!    (`seek_offset_v` from the finger's open-loop output, signed by its `valve_sign`), which
//!    pressurises the rod-side chamber B and vents the cap side.
//! 2. **Stop detected**: the encoder count has not changed, the driving chamber's pressure has
//!    settled (it stayed within `pressure_hold_kpa` of one value) for `still_ms`, and it exceeds the
//!    other chamber's by at least `pressure_rise_kpa`: the air presses the piston into something
//!    that does not give. The caller then sets the encoder zero so that this count reads
//!    `home_mm`.
//! 3. **Back-off**: the finger's hold (the stop reaction's position loop over a chamber-pressure
//!    loop, output limited) moves it to `home_mm + backoff_mm` and holds there; homing is done once
//!    the position is within `backoff_tolerance_mm` of it and the count has been still for `still_ms`.
//!
//! Faults ([`HomingFault`]): the whole sequence takes longer than `timeout_ms`; the piston
//! stopped and the pressures settled without the driving chamber rising above the other (no
//! supply, a closed valve, a dead sensor); the finger moved more than `wrong_direction_mm` the
//! wrong way (a reversed valve sign or encoder, which would otherwise set the zero at the
//! *extended* stop).
//!
//! # Why "risen" is measured against the other chamber
//! The literal reading, "the driving chamber's pressure rose from its value at the start", fails
//! for a finger that starts at the stop with chamber B already at supply (a finger homed before,
//! or left pressurised): nothing rises and a healthy finger would fault. The difference
//! `p_B − p_A` is the physical statement that air presses the piston into the stop, whatever the
//! start, and it is ≈ 0 without supply. Both are gauge pressures through the finger's calibration.
//!
//! Pure: no I/O, no clock (time is steps × period), no allocation; deterministic.

use serde::{Deserialize, Serialize};

use crate::ParamError;

/// `[finger.homing]`: how a finger finds its retracted end stop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HomingParams {
    /// Position commands (move, grip, release, trajectories) to a finger that is not homed are
    /// refused. Default `false`, so the simulator (whose encoder zero is right at power-up) and
    /// the shipped configs run without homing; a real rig, whose incremental encoder starts at an
    /// arbitrary count after every MCU power-up, sets it `true` (docs/operating.md "Homing").
    pub required: bool,
    /// Valve opening towards retraction while seeking, V from the open-loop output
    /// (`stop.null_v`, else `safe_output_v`), in (0, 5]. Default 1 V: well past the MPYE-5's
    /// overlap (the simulator's valve passes ~1 % of its flow at 0.36 V) and past a valve null
    /// 0.3 V off centre, so that the stop is reached within half a second from full extension
    /// even against twice the nominal friction and 40 N (tests/homing_engine.rs), and a fifth of
    /// the 5 V of full flow (~2 m/s) so the piston meets the stop slower.
    pub seek_offset_v: f64,
    /// The driving chamber (B, rod side) must exceed chamber A by this much at the stop, kPa.
    /// Default 150: a quarter of the nominal 600 kPa supply, a third of a low 450 kPa one; with
    /// no supply the difference stays within the sensors' noise.
    pub pressure_rise_kpa: f64,
    /// The driving chamber's pressure counts as settled while it stays within this of its value
    /// at the start of the still window, kPa. Default 15 (a few times the sensor noise; a
    /// chamber still filling moves faster than 75 kPa/s and restarts the window).
    pub pressure_hold_kpa: f64,
    /// How long the count must stay unchanged and the pressure settled, ms. Default 200: two
    /// fill time constants of the rod-side chamber at the stop on the simulator; a moving piston
    /// changes the count every few ms.
    pub still_ms: f64,
    /// Longest the whole sequence (seek and back-off) may take, ms. Default 10 000: a full
    /// 75 mm stroke at the seek speed takes under 2 s on every plant of the commissioning tests.
    pub timeout_ms: f64,
    /// What the stop reads once homed, mm. Default 0: the stroke is measured from the retracted
    /// stop (`limits.soft_min_mm` = 0 is the stop).
    pub home_mm: f64,
    /// Distance from the stop the finger is backed off to and held at, mm (> 0). Default 2 mm:
    /// clear of the stop so the hold does not press into it, well inside the default
    /// `release_mm` of 5 mm.
    pub backoff_mm: f64,
    /// The back-off is done within this of its target, mm. Default 0.2 (one count of the default
    /// calibration and a little): the hold, which carries on at the target afterwards, has
    /// converged, so the finger does not creep on once homing has reported done.
    pub backoff_tolerance_mm: f64,
    /// Moving this far towards extension while seeking retraction is a fault, mm. Default 3 mm:
    /// more than a bounce off the stop, less than a runaway.
    pub wrong_direction_mm: f64,
}

impl Default for HomingParams {
    fn default() -> Self {
        Self {
            required: false,
            seek_offset_v: 1.0,
            pressure_rise_kpa: 150.0,
            pressure_hold_kpa: 15.0,
            still_ms: 200.0,
            timeout_ms: 10_000.0,
            home_mm: 0.0,
            backoff_mm: 2.0,
            backoff_tolerance_mm: 0.2,
            wrong_direction_mm: 3.0,
        }
    }
}

impl HomingParams {
    /// Checks every key for `period_s`; paths are `homing.<field>`.
    pub fn validate(&self, period_s: f64) -> Result<(), ParamError> {
        const P: &str = "homing";
        if !(self.seek_offset_v.is_finite()
            && self.seek_offset_v > 0.0
            && self.seek_offset_v <= 5.0)
        {
            return Err(ParamError::new(
                P,
                "seek_offset_v",
                self.seek_offset_v,
                "a valve opening in (0, 5] V from the open-loop output",
            ));
        }
        ParamError::check_positive(P, "pressure_rise_kpa", self.pressure_rise_kpa)?;
        ParamError::check_positive(P, "pressure_hold_kpa", self.pressure_hold_kpa)?;
        let period_ms = period_s * 1e3;
        for (field, v) in [("still_ms", self.still_ms), ("timeout_ms", self.timeout_ms)] {
            if !(v.is_finite() && v >= period_ms && v <= 600_000.0) {
                return Err(ParamError::new(
                    P,
                    field,
                    v,
                    format!("a time in [{period_ms} (one period), 600000] ms"),
                ));
            }
        }
        if self.timeout_ms <= self.still_ms {
            return Err(ParamError::new(
                P,
                "timeout_ms",
                self.timeout_ms,
                format!("a time above still_ms = {} ms", self.still_ms),
            ));
        }
        if !(self.home_mm.is_finite() && self.home_mm.abs() <= 1000.0) {
            return Err(ParamError::new(
                P,
                "home_mm",
                self.home_mm,
                "a finite stroke within ±1000 mm",
            ));
        }
        ParamError::check_positive(P, "backoff_mm", self.backoff_mm)?;
        ParamError::check_positive(P, "backoff_tolerance_mm", self.backoff_tolerance_mm)?;
        ParamError::check_positive(P, "wrong_direction_mm", self.wrong_direction_mm)?;
        Ok(())
    }

    /// Where the back-off holds, mm.
    pub fn backoff_target_mm(&self) -> f64 {
        self.home_mm + self.backoff_mm
    }
}

/// Which part of the sequence runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HomingPhase {
    /// Driving towards the retracted stop.
    Seek,
    /// Zero set; moving to and settling at `home_mm + backoff_mm`.
    Backoff,
}

/// A finger's homing state as status shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HomingStatus {
    /// The encoder zero is not known to be right (never homed, or lost since).
    #[default]
    NotHomed,
    /// Homing runs.
    Homing(HomingPhase),
    /// The zero was set at the stop and is still valid.
    Homed,
}

impl HomingStatus {
    /// The snake_case name used in the API and status (`not_homed`, `seeking`, `backing_off`,
    /// `homed`).
    pub const fn name(self) -> &'static str {
        match self {
            Self::NotHomed => "not_homed",
            Self::Homing(HomingPhase::Seek) => "seeking",
            Self::Homing(HomingPhase::Backoff) => "backing_off",
            Self::Homed => "homed",
        }
    }
}

/// Why homing failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HomingFault {
    /// `timeout_ms` passed.
    Timeout,
    /// Stopped and settled without the driving chamber rising `pressure_rise_kpa` above the other.
    NoPressureRise,
    /// Moved `wrong_direction_mm` towards extension.
    WrongDirection,
}

/// What a finger's homing did in one period, for the journal (the engine turns it into an
/// event). `Copy`, fixed size.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HomingEvent {
    /// Homing started (emitted by the engine when it applies the `home` request).
    Started,
    /// The stop was detected at `encoder_count`, and the zero set to `zero_count` so that it
    /// reads `home_mm`.
    StopFound {
        /// The count at the stop.
        encoder_count: i32,
        /// The encoder zero now in use (`calibration.encoder.zero_count` at runtime).
        zero_count: i32,
        /// What the stop now reads, mm.
        home_mm: f64,
    },
    /// Backed off and still: homed.
    Done {
        /// Where the finger holds, mm.
        position_mm: f64,
    },
    /// Homing failed (the finger faults with the matching reason).
    Failed(HomingFault),
}

/// One fresh feedback sample as homing needs it, in the finger's current calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomingSample {
    /// Raw encoder count.
    pub encoder_count: i32,
    /// Position, mm (through the current, possibly wrong, zero: only differences are used).
    pub position_mm: f64,
    /// Chamber A (cap side), kPa gauge.
    pub pa_kpa: f64,
    /// Chamber B (rod side, the one seeking pressurises), kPa gauge.
    pub pb_kpa: f64,
}

/// What the caller does after a [`Homing::step`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HomingStep {
    /// Keep the valve at the seek output.
    Seek,
    /// The stop is at `encoder_count`: set the zero there, then hold at the back-off target
    /// (the machine is now in [`HomingPhase::Backoff`]).
    StopFound {
        /// The count at the stop.
        encoder_count: i32,
    },
    /// Keep holding at the back-off target.
    Backoff,
    /// Backed off and still: homed. The machine is idle again.
    Done,
    /// Failed; the machine is idle again.
    Fault(HomingFault),
    /// Not homing.
    Inactive,
}

/// The homing sequence's state (module docs). Allocation-free.
#[derive(Debug, Clone)]
pub struct Homing {
    params: HomingParams,
    still_ticks: u32,
    timeout_ticks: u32,
    phase: Option<HomingPhase>,
    /// Periods since the start.
    ticks: u32,
    /// The period the current still window began.
    still_since: u32,
    last_count: Option<i32>,
    /// Chamber B pressure at the start of the still window, kPa.
    anchor_kpa: f64,
    /// Position at the first sample of the seek, mm.
    start_mm: f64,
}

/// `ms` in whole periods (rounded up, at least 1).
fn ticks_for_ms(ms: f64, period_s: f64) -> u32 {
    let n = (ms * 1e-3 / period_s - 1e-9).ceil();
    n.clamp(1.0, f64::from(u32::MAX)) as u32
}

impl Homing {
    /// An idle machine for validated `params` at `period_s`.
    pub fn new(params: &HomingParams, period_s: f64) -> Self {
        Self {
            params: params.clone(),
            still_ticks: ticks_for_ms(params.still_ms, period_s),
            timeout_ticks: ticks_for_ms(params.timeout_ms, period_s),
            phase: None,
            ticks: 0,
            still_since: 0,
            last_count: None,
            anchor_kpa: f64::NAN,
            start_mm: f64::NAN,
        }
    }

    /// The parameters.
    pub fn params(&self) -> &HomingParams {
        &self.params
    }

    /// Starts (or restarts) the sequence at the seek.
    pub fn start(&mut self) {
        self.phase = Some(HomingPhase::Seek);
        self.ticks = 0;
        self.restart_window();
        self.start_mm = f64::NAN;
    }

    /// Stops the sequence (aborted by the caller: a fault, a hold, a reset).
    pub fn cancel(&mut self) {
        self.phase = None;
    }

    /// The phase running, if any.
    pub fn phase(&self) -> Option<HomingPhase> {
        self.phase
    }

    /// Periods since the start.
    pub fn elapsed_ticks(&self) -> u32 {
        self.ticks
    }

    fn restart_window(&mut self) {
        self.still_since = self.ticks;
        self.last_count = None;
        self.anchor_kpa = f64::NAN;
    }

    /// Updates the still window with `s`; true once it has lasted `still_ms`.
    fn still(&mut self, s: &HomingSample, watch_pressure: bool) -> bool {
        let moved = self.last_count != Some(s.encoder_count);
        // `within` is false when either pressure is NaN (no anchor yet): that counts as drift.
        let within = (s.pb_kpa - self.anchor_kpa).abs() <= self.params.pressure_hold_kpa;
        let drifted = watch_pressure && !within;
        if moved || drifted {
            self.still_since = self.ticks;
            self.last_count = Some(s.encoder_count);
            self.anchor_kpa = s.pb_kpa;
            return false;
        }
        self.ticks - self.still_since >= self.still_ticks
    }

    /// One control period: `sample` is this period's fresh feedback (None without one).
    pub fn step(&mut self, sample: Option<&HomingSample>) -> HomingStep {
        let Some(phase) = self.phase else {
            return HomingStep::Inactive;
        };
        self.ticks = self.ticks.saturating_add(1);
        if self.ticks >= self.timeout_ticks {
            self.phase = None;
            return HomingStep::Fault(HomingFault::Timeout);
        }
        let idle = match phase {
            HomingPhase::Seek => HomingStep::Seek,
            HomingPhase::Backoff => HomingStep::Backoff,
        };
        let Some(s) = sample else {
            return idle;
        };
        match phase {
            HomingPhase::Seek => {
                if !self.start_mm.is_finite() {
                    self.start_mm = s.position_mm;
                }
                // Retraction lowers the stroke: rising by this much is the wrong way.
                if s.position_mm - self.start_mm > self.params.wrong_direction_mm {
                    self.phase = None;
                    return HomingStep::Fault(HomingFault::WrongDirection);
                }
                if !self.still(s, true) {
                    return HomingStep::Seek;
                }
                if s.pb_kpa - s.pa_kpa >= self.params.pressure_rise_kpa {
                    self.phase = Some(HomingPhase::Backoff);
                    self.restart_window();
                    HomingStep::StopFound {
                        encoder_count: s.encoder_count,
                    }
                } else {
                    self.phase = None;
                    HomingStep::Fault(HomingFault::NoPressureRise)
                }
            }
            HomingPhase::Backoff => {
                let near = (s.position_mm - self.params.backoff_target_mm()).abs()
                    <= self.params.backoff_tolerance_mm;
                if !near {
                    self.restart_window();
                    return HomingStep::Backoff;
                }
                if self.still(s, false) {
                    self.phase = None;
                    HomingStep::Done
                } else {
                    HomingStep::Backoff
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: f64 = 1e-3;

    fn sample(count: i32, pa: f64, pb: f64) -> HomingSample {
        HomingSample {
            encoder_count: count,
            position_mm: f64::from(count) * 0.15,
            pa_kpa: pa,
            pb_kpa: pb,
        }
    }

    /// A toy plant: the count falls by one every `every` periods until `stop`, chamber B fills
    /// to `supply` kPa with a 50 ms time constant once the piston is there, A vents.
    fn run_seek(
        h: &mut Homing,
        start: i32,
        stop: i32,
        every: u32,
        supply: f64,
    ) -> (HomingStep, u32) {
        let mut count = start;
        let mut pb = 0.3 * supply;
        let mut pa = 0.4 * supply;
        for k in 1..=20_000u32 {
            if count > stop && k % every == 0 {
                count -= 1;
            }
            if count == stop {
                pb += (supply - pb) * (T / 0.05);
                pa -= pa * (T / 0.05);
            }
            match h.step(Some(&sample(count, pa, pb))) {
                HomingStep::Seek => {}
                other => return (other, k),
            }
        }
        panic!("no outcome");
    }

    #[test]
    fn the_stop_is_found_where_the_count_stops_and_the_pressure_has_risen() {
        let mut h = Homing::new(&HomingParams::default(), T);
        assert_eq!(h.step(None), HomingStep::Inactive);
        h.start();
        let (out, k) = run_seek(&mut h, 12_345, 12_100, 4, 600.0);
        assert_eq!(
            out,
            HomingStep::StopFound {
                encoder_count: 12_100
            }
        );
        assert_eq!(h.phase(), Some(HomingPhase::Backoff));
        // 245 counts × 4 ms to get there, then the fill and the 200 ms window.
        assert!((980 + 200..980 + 600).contains(&k), "{k}");
    }

    #[test]
    fn no_supply_is_named_not_found() {
        let mut h = Homing::new(&HomingParams::default(), T);
        h.start();
        // Nothing moves, nothing fills: the pressures settle near 0.
        let mut out = HomingStep::Seek;
        let mut k = 0;
        while out == HomingStep::Seek {
            k += 1;
            out = h.step(Some(&sample(777, 1.0, 2.0)));
        }
        assert_eq!(out, HomingStep::Fault(HomingFault::NoPressureRise));
        assert_eq!(k, 201, "one window of still_ms after the first sample");
        assert_eq!(h.phase(), None);
        assert_eq!(h.step(Some(&sample(777, 1.0, 2.0))), HomingStep::Inactive);
    }

    #[test]
    fn a_finger_starting_at_the_stop_with_the_chamber_full_homes() {
        // The literal "risen since the start" would fault here (module docs).
        let mut h = Homing::new(&HomingParams::default(), T);
        h.start();
        let mut out = HomingStep::Seek;
        while out == HomingStep::Seek {
            out = h.step(Some(&sample(50, 0.0, 600.0)));
        }
        assert_eq!(out, HomingStep::StopFound { encoder_count: 50 });
    }

    #[test]
    fn a_slow_mover_times_out() {
        let p = HomingParams {
            timeout_ms: 1000.0,
            ..Default::default()
        };
        let mut h = Homing::new(&p, T);
        h.start();
        // One count every 50 ms: never still for 200 ms, never at the stop within 1 s.
        let (out, k) = run_seek(&mut h, 1000, 0, 50, 600.0);
        assert_eq!(out, HomingStep::Fault(HomingFault::Timeout));
        assert_eq!(k, 1000);
        // Without feedback it times out too (the finger's stale check comes first in practice).
        h.start();
        let mut n = 0;
        loop {
            n += 1;
            match h.step(None) {
                HomingStep::Seek => {}
                other => {
                    assert_eq!(other, HomingStep::Fault(HomingFault::Timeout));
                    break;
                }
            }
        }
        assert_eq!(n, 1000);
    }

    #[test]
    fn a_pressure_still_rising_restarts_the_window() {
        let mut h = Homing::new(&HomingParams::default(), T);
        h.start();
        // Count still, B rising at 100 kPa/s (20 kPa per window): not settled, so no decision
        // until it stops rising.
        let mut pb = 0.0;
        for _ in 0..2000 {
            pb += 0.1;
            assert_eq!(h.step(Some(&sample(5, 0.0, pb))), HomingStep::Seek);
        }
        let mut out = HomingStep::Seek;
        let mut k = 0;
        while out == HomingStep::Seek {
            k += 1;
            out = h.step(Some(&sample(5, 0.0, pb)));
        }
        assert_eq!(out, HomingStep::StopFound { encoder_count: 5 });
        assert!(k <= 201, "{k}");
    }

    #[test]
    fn moving_the_wrong_way_is_a_fault() {
        let mut h = Homing::new(&HomingParams::default(), T);
        h.start();
        let mut count = 100;
        for k in 0..1000 {
            if k % 3 == 0 {
                count += 1; // extending: 0.05 mm/ms
            }
            match h.step(Some(&sample(count, 300.0, 300.0))) {
                HomingStep::Seek => {}
                HomingStep::Fault(f) => {
                    assert_eq!(f, HomingFault::WrongDirection);
                    // From the first sample (101): 20 counts of 0.15 mm are 3 mm, not more;
                    // the 21st is past it.
                    assert_eq!(count, 122);
                    return;
                }
                other => panic!("{other:?}"),
            }
        }
        panic!("not detected");
    }

    #[test]
    fn the_backoff_ends_when_settled_at_its_target_and_can_time_out() {
        let mut h = Homing::new(&HomingParams::default(), T);
        h.start();
        let mut out = HomingStep::Seek;
        while out == HomingStep::Seek {
            out = h.step(Some(&sample(0, 0.0, 600.0)));
        }
        assert_eq!(out, HomingStep::StopFound { encoder_count: 0 });
        // Still at the stop (0 mm, target 2 mm): keeps backing off, however long it is still.
        for _ in 0..500 {
            assert_eq!(h.step(Some(&sample(0, 0.0, 600.0))), HomingStep::Backoff);
        }
        // At 13 counts = 1.95 mm, within 0.2 mm of 2 mm: done after the still window.
        let mut k = 0;
        loop {
            k += 1;
            match h.step(Some(&sample(13, 200.0, 200.0))) {
                HomingStep::Backoff => {}
                HomingStep::Done => break,
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(k, 201);
        assert_eq!(h.phase(), None);
        // A back-off that never arrives times out with the rest of the sequence.
        h.start();
        let mut last = HomingStep::Seek;
        for _ in 0..20_000 {
            last = h.step(Some(&sample(0, 0.0, 600.0)));
            if matches!(last, HomingStep::Fault(_)) {
                break;
            }
        }
        assert_eq!(last, HomingStep::Fault(HomingFault::Timeout));
        assert_eq!(h.elapsed_ticks(), 10_000);
    }

    #[test]
    fn cancel_stops_it_and_validation_names_the_key() {
        let mut h = Homing::new(&HomingParams::default(), T);
        h.start();
        assert_eq!(h.step(None), HomingStep::Seek);
        h.cancel();
        assert_eq!(h.step(None), HomingStep::Inactive);
        HomingParams::default().validate(T).unwrap();
        for (p, key) in [
            (
                HomingParams {
                    seek_offset_v: 6.0,
                    ..Default::default()
                },
                "homing.seek_offset_v",
            ),
            (
                HomingParams {
                    still_ms: 0.1,
                    ..Default::default()
                },
                "homing.still_ms",
            ),
            (
                HomingParams {
                    timeout_ms: 100.0,
                    ..Default::default()
                },
                "homing.timeout_ms",
            ),
            (
                HomingParams {
                    backoff_mm: 0.0,
                    ..Default::default()
                },
                "homing.backoff_mm",
            ),
            (
                HomingParams {
                    home_mm: f64::NAN,
                    ..Default::default()
                },
                "homing.home_mm",
            ),
            (
                HomingParams {
                    pressure_rise_kpa: -1.0,
                    ..Default::default()
                },
                "homing.pressure_rise_kpa",
            ),
        ] {
            assert_eq!(p.validate(T).unwrap_err().path, key);
        }
        let bad = "seek_offset_v = 1.0\nseek_offset = 2.0\n";
        assert!(toml::from_str::<HomingParams>(bad).is_err());
    }
}
