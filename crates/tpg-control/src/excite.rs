//! Open-loop valve programs (issue 12, identification): a bounded list of segments that set the
//! valve directly, with no controller, guarded by a stroke window and a speed limit.
//!
//! A [`ValveProgram`] is built and validated off the RT thread ([`ValveProgram::validate`],
//! errors name the field: `program.segments[2].duration_s`) and moved into the finger in a
//! `Box`; playing it ([`ValveProgram::volts_at`]) allocates nothing and walks its segments
//! forward one period at a time. The finger (`finger::Finger::start_program`) runs it in
//! `FingerState::OpenLoop`:
//!
//! * every period the valve gets `base + valve_sign · v(t)` (voltages relative to the finger's
//!   null, `relative_to = "null"`: `stop.null_v`, or the 5 V closed centre when not calibrated;
//!   a positive value then extends whatever the wiring) or `v(t)` as given
//!   (`relative_to = "absolute"`), clamped to 0–10 V;
//! * the **window guard**: the measured position must stay inside
//!   `[soft_min_mm + margin_mm, soft_max_mm − margin_mm]` (narrowed further by `window_min_mm` /
//!   `window_max_mm`); the **speed guard**: the speed over the last [`SPEED_WINDOW_TICKS`]
//!   periods must stay at or below `max_speed_mm_s`. Leaving either ends the program at once
//!   ([`ProgramEnd::Window`], [`ProgramEnd::Speed`]) into the active hold (the category-2 stop
//!   reaction) of the position measured then;
//! * any fault ends it ([`ProgramEnd::Fault`]) with that fault's own stop reaction (the hold
//!   when the feedback is still trusted, the open-loop output when it is not: a closed loop on
//!   suspect feedback could run away); a command that gives the finger something else to do
//!   (move, trajectory, hold, reset) ends it ([`ProgramEnd::Superseded`]);
//! * at its end ([`ProgramEnd::Completed`]) the finger holds where it is (idle, hold).

use serde::{Deserialize, Serialize};

use crate::fault::FaultReason;
use crate::ParamError;

/// Most segments one program may have (a bound, so a program is small and its walk is O(1)).
pub const MAX_PROGRAM_SEGMENTS: usize = 64;

/// Longest program, s (the identification experiment of one finger takes ≤ 60 s in all).
pub const MAX_PROGRAM_S: f64 = 60.0;

/// Highest chirp frequency, Hz: a tenth of the 1 kHz loop's Nyquist frequency, so a period
/// has ≥ 20 samples; the valve's own bandwidth (~100 Hz, MPYE-5 datasheet) is well above.
pub const MAX_CHIRP_HZ: f64 = 50.0;

/// Periods over which the speed guard measures the speed (10 ms at 1 kHz: one 0.15 mm encoder
/// count in that window reads 15 mm/s, well under any useful limit).
pub const SPEED_WINDOW_TICKS: usize = 10;

/// What a program's voltages are relative to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VoltageBase {
    /// Offsets from the finger's null (`stop.null_v`, else 5 V), times `valve_sign`: +v extends.
    #[default]
    Null,
    /// Valve setpoints, V in [0, 10], as given.
    Absolute,
}

/// One piece of a program, on its local time τ ∈ [0, duration_s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ProgramSegment {
    /// `v` for `duration_s` (a pulse, or a rest between pulses at 0 relative to the null).
    Hold {
        /// Voltage, V.
        v: f64,
        /// Length, s.
        duration_s: f64,
    },
    /// Linear from `from_v` to `to_v` over `duration_s`.
    Ramp {
        /// Start voltage, V.
        from_v: f64,
        /// End voltage, V.
        to_v: f64,
        /// Length, s.
        duration_s: f64,
    },
    /// A linear chirp: `centre_v + amplitude_v · sin(2π (f0 τ + (f1 − f0) τ² / (2 d)))`, the
    /// frequency sweeping from `f0_hz` to `f1_hz` over `d = duration_s`.
    Chirp {
        /// Centre, V.
        centre_v: f64,
        /// Amplitude, V ≥ 0.
        amplitude_v: f64,
        /// Start frequency, Hz.
        f0_hz: f64,
        /// End frequency, Hz.
        f1_hz: f64,
        /// Length, s.
        duration_s: f64,
    },
}

impl ProgramSegment {
    /// Length, s.
    pub fn duration_s(&self) -> f64 {
        match *self {
            Self::Hold { duration_s, .. }
            | Self::Ramp { duration_s, .. }
            | Self::Chirp { duration_s, .. } => duration_s,
        }
    }

    /// The voltage at local time `tau_s`.
    fn at(&self, tau_s: f64) -> f64 {
        match *self {
            Self::Hold { v, .. } => v,
            Self::Ramp {
                from_v,
                to_v,
                duration_s,
            } => from_v + (to_v - from_v) * (tau_s / duration_s).clamp(0.0, 1.0),
            Self::Chirp {
                centre_v,
                amplitude_v,
                f0_hz,
                f1_hz,
                duration_s,
            } => {
                let phase = f0_hz * tau_s + (f1_hz - f0_hz) * tau_s * tau_s / (2.0 * duration_s);
                centre_v + amplitude_v * (2.0 * std::f64::consts::PI * phase).sin()
            }
        }
    }
}

fn default_margin_mm() -> f64 {
    5.0
}

fn default_max_speed_mm_s() -> f64 {
    250.0
}

/// An open-loop valve program with its guards (module docs). The API request `excite` carries
/// one as `program` (docs/api.md "excite").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValveProgram {
    /// What the segments' voltages are relative to (default `null`).
    #[serde(default)]
    pub relative_to: VoltageBase,
    /// The segments, played once in order (1 ..= [`MAX_PROGRAM_SEGMENTS`], ≤ [`MAX_PROGRAM_S`]
    /// in all).
    pub segments: Vec<ProgramSegment>,
    /// The window guard's distance inside the soft limits, mm ≥ 0 (default 5).
    #[serde(default = "default_margin_mm")]
    pub margin_mm: f64,
    /// A lower edge for the window inside the soft limits' one, mm (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window_min_mm: Option<f64>,
    /// An upper edge for the window inside the soft limits' one, mm (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window_max_mm: Option<f64>,
    /// The speed guard, mm/s > 0 (default 250: an eighth of the ~2 m/s this valve reaches at
    /// full opening, docs/physics.md "Sanity targets").
    #[serde(default = "default_max_speed_mm_s")]
    pub max_speed_mm_s: f64,
}

impl ValveProgram {
    /// A program of `segments` relative to the null with the default guards.
    pub fn relative(segments: Vec<ProgramSegment>) -> Self {
        Self {
            relative_to: VoltageBase::Null,
            segments,
            margin_mm: default_margin_mm(),
            window_min_mm: None,
            window_max_mm: None,
            max_speed_mm_s: default_max_speed_mm_s(),
        }
    }

    /// Total length, s.
    pub fn duration_s(&self) -> f64 {
        self.segments.iter().map(ProgramSegment::duration_s).sum()
    }

    /// Checks every field; paths are `program.<field>` (`program.segments[i].<field>`).
    pub fn validate(&self) -> Result<(), ParamError> {
        const P: &str = "program";
        let n = self.segments.len();
        if n == 0 || n > MAX_PROGRAM_SEGMENTS {
            return Err(ParamError::new(
                P,
                "segments",
                format!("{n} segments"),
                format!("1 ..= {MAX_PROGRAM_SEGMENTS} segments"),
            ));
        }
        let (lo_v, hi_v, what) = match self.relative_to {
            VoltageBase::Null => (-5.0, 5.0, "an offset from the null in [-5, 5] V"),
            VoltageBase::Absolute => (0.0, 10.0, "a valve setpoint in [0, 10] V"),
        };
        let volts = |i: usize, field: &str, v: f64| {
            if v.is_finite() && (lo_v..=hi_v).contains(&v) {
                Ok(())
            } else {
                Err(ParamError::new(
                    &format!("{P}.segments[{i}]"),
                    field,
                    v,
                    what,
                ))
            }
        };
        for (i, s) in self.segments.iter().enumerate() {
            let at = format!("{P}.segments[{i}]");
            let d = s.duration_s();
            if !(d.is_finite() && d > 0.0 && d <= MAX_PROGRAM_S) {
                return Err(ParamError::new(
                    &at,
                    "duration_s",
                    d,
                    format!("a time in (0, {MAX_PROGRAM_S}] s"),
                ));
            }
            match *s {
                ProgramSegment::Hold { v, .. } => volts(i, "v", v)?,
                ProgramSegment::Ramp { from_v, to_v, .. } => {
                    volts(i, "from_v", from_v)?;
                    volts(i, "to_v", to_v)?;
                }
                ProgramSegment::Chirp {
                    centre_v,
                    amplitude_v,
                    f0_hz,
                    f1_hz,
                    ..
                } => {
                    volts(i, "centre_v", centre_v)?;
                    if !(amplitude_v.is_finite() && amplitude_v >= 0.0) {
                        return Err(ParamError::new(&at, "amplitude_v", amplitude_v, ">= 0 V"));
                    }
                    volts(i, "centre_v + amplitude_v", centre_v + amplitude_v)?;
                    volts(i, "centre_v - amplitude_v", centre_v - amplitude_v)?;
                    for (field, f) in [("f0_hz", f0_hz), ("f1_hz", f1_hz)] {
                        if !(f.is_finite() && f > 0.0 && f <= MAX_CHIRP_HZ) {
                            return Err(ParamError::new(
                                &at,
                                field,
                                f,
                                format!("a frequency in (0, {MAX_CHIRP_HZ}] Hz"),
                            ));
                        }
                    }
                }
            }
        }
        let total = self.duration_s();
        if total > MAX_PROGRAM_S {
            return Err(ParamError::new(
                P,
                "segments",
                format!("{total} s in all"),
                format!("at most {MAX_PROGRAM_S} s in all"),
            ));
        }
        if !(self.margin_mm.is_finite() && self.margin_mm >= 0.0) {
            return Err(ParamError::new(
                P,
                "margin_mm",
                self.margin_mm,
                "a finite distance >= 0 mm",
            ));
        }
        for (field, v) in [
            ("window_min_mm", self.window_min_mm),
            ("window_max_mm", self.window_max_mm),
        ] {
            if let Some(v) = v {
                if !v.is_finite() {
                    return Err(ParamError::new(P, field, v, "a finite stroke in mm"));
                }
            }
        }
        if let (Some(lo), Some(hi)) = (self.window_min_mm, self.window_max_mm) {
            if hi <= lo {
                return Err(ParamError::new(
                    P,
                    "window_max_mm",
                    hi,
                    format!("a stroke above window_min_mm = {lo} mm"),
                ));
            }
        }
        ParamError::check_positive(P, "max_speed_mm_s", self.max_speed_mm_s)
    }

    /// The window guard's edges for a finger with soft limits `[soft_min_mm, soft_max_mm]`, mm
    /// (lower ≥ upper: no room, the program is refused).
    pub fn window_mm(&self, soft_min_mm: f64, soft_max_mm: f64) -> (f64, f64) {
        let mut lo = soft_min_mm + self.margin_mm;
        let mut hi = soft_max_mm - self.margin_mm;
        if let Some(w) = self.window_min_mm {
            lo = lo.max(w);
        }
        if let Some(w) = self.window_max_mm {
            hi = hi.min(w);
        }
        (lo, hi)
    }

    /// The segment playing at `t_s` from the program's start and its voltage, walking forward
    /// from `cursor` (the segment index and its start time, s, kept by the caller; start at
    /// `(0, 0.0)`). `None` once the program is over. Allocation-free, O(1) per period.
    pub fn volts_at(&self, t_s: f64, cursor: &mut (usize, f64)) -> Option<(usize, f64)> {
        while let Some(s) = self.segments.get(cursor.0) {
            let tau = t_s - cursor.1;
            // Half a nanosecond of slack: t = k·T must not fall into the next segment through
            // rounding when a segment's length is a whole number of periods.
            if tau < s.duration_s() - 5e-10 {
                return Some((cursor.0, s.at(tau.max(0.0))));
            }
            cursor.1 += s.duration_s();
            cursor.0 += 1;
        }
        None
    }
}

/// How an open-loop program ended. `Copy`, fixed size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProgramEnd {
    /// Every segment played; the finger holds where it is.
    Completed,
    /// The position left the window guard; the finger holds where it was then.
    Window,
    /// The speed went over `max_speed_mm_s`; the finger holds where it was then.
    Speed,
    /// The finger faulted (its stop reaction for that fault).
    Fault(FaultReason),
    /// Another command gave the finger something else to do (move, trajectory, hold, reset).
    Superseded,
}

impl ProgramEnd {
    /// The snake_case name used in status, events and the journal (a fault's reason name for
    /// [`ProgramEnd::Fault`]).
    pub const fn name(self) -> &'static str {
        match self {
            Self::Completed => "completed",
            Self::Window => "window",
            Self::Speed => "speed",
            Self::Fault(r) => r.name(),
            Self::Superseded => "superseded",
        }
    }
}

/// Why a finger refused to start a program.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartRefusal {
    /// The finger is in a fault.
    Faulted,
    /// No position feedback yet: nothing to guard with.
    NoFeedback,
    /// The position is outside the program's window (or the window is empty).
    OutsideWindow,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pulse(v: f64, d: f64) -> ProgramSegment {
        ProgramSegment::Hold { v, duration_s: d }
    }

    #[test]
    fn segments_play_in_order_and_end() {
        let p = ValveProgram::relative(vec![
            pulse(1.0, 0.002),
            ProgramSegment::Ramp {
                from_v: 0.0,
                to_v: 1.0,
                duration_s: 0.004,
            },
        ]);
        p.validate().unwrap();
        let mut c = (0, 0.0);
        let got: Vec<_> = (0..8)
            .map(|k| p.volts_at(k as f64 * 1e-3, &mut c))
            .collect();
        assert_eq!(got[0], Some((0, 1.0)));
        assert_eq!(got[1], Some((0, 1.0)));
        assert_eq!(got[2], Some((1, 0.0)));
        assert_eq!(got[4], Some((1, 0.5)));
        assert_eq!(got[6], None, "6 ms: over");
        assert_eq!(got[7], None);
    }

    #[test]
    fn a_chirp_sweeps_its_frequency() {
        let s = ProgramSegment::Chirp {
            centre_v: 0.0,
            amplitude_v: 1.0,
            f0_hz: 1.0,
            f1_hz: 3.0,
            duration_s: 2.0,
        };
        // Phase at τ = 2: 1·2 + 2·4/4 = 4 cycles: back at 0; the instantaneous frequency 3 Hz.
        assert!(s.at(2.0).abs() < 1e-9);
        assert!(
            (s.at(0.25) - (2.0 * std::f64::consts::PI * (0.25 + 2.0 * 0.0625 / 4.0)).sin()).abs()
                < 1e-12
        );
    }

    #[test]
    fn validation_names_the_field() {
        let e = ValveProgram::relative(vec![]).validate().unwrap_err();
        assert_eq!(e.path, "program.segments");
        let e = ValveProgram::relative(vec![pulse(1.0, 0.1), pulse(6.0, 0.1)])
            .validate()
            .unwrap_err();
        assert_eq!(e.path, "program.segments[1].v");
        let e = ValveProgram::relative(vec![pulse(1.0, 0.0)])
            .validate()
            .unwrap_err();
        assert_eq!(e.path, "program.segments[0].duration_s");
        let mut p = ValveProgram::relative(vec![pulse(-1.0, 0.1)]);
        p.relative_to = VoltageBase::Absolute;
        assert_eq!(p.validate().unwrap_err().path, "program.segments[0].v");
        p.segments[0] = pulse(6.0, 0.1);
        p.validate().unwrap();
        p.max_speed_mm_s = 0.0;
        assert_eq!(p.validate().unwrap_err().path, "program.max_speed_mm_s");
        let chirp = ProgramSegment::Chirp {
            centre_v: 0.0,
            amplitude_v: 1.0,
            f0_hz: 0.5,
            f1_hz: 80.0,
            duration_s: 1.0,
        };
        let e = ValveProgram::relative(vec![chirp]).validate().unwrap_err();
        assert_eq!(e.path, "program.segments[0].f1_hz");
        let long = ValveProgram::relative(vec![pulse(0.0, 40.0), pulse(0.0, 40.0)]);
        assert_eq!(long.validate().unwrap_err().path, "program.segments");
        let mut w = ValveProgram::relative(vec![pulse(0.0, 1.0)]);
        w.window_min_mm = Some(40.0);
        w.window_max_mm = Some(30.0);
        assert_eq!(w.validate().unwrap_err().path, "program.window_max_mm");
    }

    #[test]
    fn the_window_is_inside_the_soft_limits() {
        let mut p = ValveProgram::relative(vec![pulse(0.0, 1.0)]);
        assert_eq!(p.window_mm(0.0, 75.0), (5.0, 70.0));
        p.window_min_mm = Some(20.0);
        p.window_max_mm = Some(90.0);
        assert_eq!(p.window_mm(0.0, 75.0), (20.0, 70.0));
    }

    #[test]
    fn programs_parse_with_defaults_and_refuse_unknown_fields() {
        let p: ValveProgram = serde_json::from_str(
            r#"{"segments":[{"kind":"hold","v":0.5,"duration_s":0.05},{"kind":"chirp","centre_v":0,"amplitude_v":0.3,"f0_hz":0.5,"f1_hz":5,"duration_s":4}]}"#,
        )
        .unwrap();
        assert_eq!(p.relative_to, VoltageBase::Null);
        assert_eq!((p.margin_mm, p.max_speed_mm_s), (5.0, 250.0));
        let e = serde_json::from_str::<ValveProgram>(r#"{"segments":[],"speed":1}"#).unwrap_err();
        assert!(e.to_string().contains("speed"), "{e}");
        let e = serde_json::from_str::<ValveProgram>(
            r#"{"segments":[{"kind":"hold","v":0.5,"duration_s":0.05,"x":1}]}"#,
        )
        .unwrap_err();
        assert!(e.to_string().contains("`x`"), "{e}");
    }
}
