//! The sample schema: one row per control period per finger, the same columns whoever writes
//! it (the daemon's `record` request and `tpgctl record`, the `tpgd --demo` report, the offline
//! lab) and whoever reads it (`tpgctl plot`, the lab's figures, a spreadsheet). docs/recording.md
//! describes every column.
//!
//! Why one row per finger rather than one row per period with per-finger columns: the lab runs
//! one finger at a time and the daemon three, and with a `finger` column both write the same
//! header; a new quantity is one column, not one per finger; and filtering a finger is a
//! group-by instead of a column-name pattern. The per-period values (`cycle`, `t_s`,
//! `wake_latency_us`) repeat on the three rows of a period, which costs little.
//!
//! Every value is an `f64`; NaN means "not known" (before the first feedback, no reference, a
//! value the writer does not have) and is an empty cell in CSV. Flags are 0/1, the state is a
//! [`state_code`]. To add a column, add one line to the `schema!` invocation below: the struct
//! field, [`COLUMNS`] and the conversions follow from it.

use crate::finger::{FingerOutput, FingerState};

macro_rules! schema {
    ($($(#[doc = $doc:literal])* $field:ident,)*) => {
        /// One finger in one control period (module docs). Field names are the column names.
        /// Two records are equal when every column is equal or unknown (NaN) in both, so a run
        /// can be compared with its repetition.
        #[derive(Debug, Clone, Copy)]
        pub struct SampleRecord {
            $($(#[doc = $doc])* pub $field: f64,)*
        }

        /// The column names, in CSV order (the field names of [`SampleRecord`]).
        pub const COLUMNS: &[&str] = &[$(stringify!($field)),*];

        impl PartialEq for SampleRecord {
            fn eq(&self, other: &Self) -> bool {
                $((self.$field == other.$field
                    || (self.$field.is_nan() && other.$field.is_nan())))&&*
            }
        }

        impl SampleRecord {
            /// Every value unknown (NaN).
            pub const UNKNOWN: SampleRecord = SampleRecord { $($field: f64::NAN,)* };

            /// The values in [`COLUMNS`] order.
            pub fn values(&self) -> [f64; COLUMNS.len()] {
                [$(self.$field),*]
            }

            /// Sets the value of `column`; false when no column has that name.
            pub fn set(&mut self, column: &str, value: f64) -> bool {
                match column {
                    $(stringify!($field) => {
                        self.$field = value;
                        true
                    })*
                    _ => false,
                }
            }
        }
    };
}

schema! {
    /// Control cycle (period number) since the run's start.
    cycle,
    /// Time of the period on the control clock, s.
    t_s,
    /// Finger index, 0..=2 (0 in a single-finger lab run).
    finger,
    /// Finger state: 0 idle, 1 tracking, 2 fault, 3 open loop ([`state_code`]).
    state,
    /// Reference after the soft-limit clamp, mm (unknown when not tracking).
    reference_mm,
    /// Measured position, mm.
    position_mm,
    /// reference − position, mm.
    error_mm,
    /// The prescribed bound ρ, mm (the AC-PPF monitor for the plain FOPID): the band is
    /// reference ± bound.
    bound_mm,
    /// The FOPID's input: ε for CPPC/ACRPPC (dimensionless), e in mm for the plain FOPID.
    eps,
    /// Controller output, V from the valve's 5 V centre (before the valve sign).
    u_v,
    /// Valve setpoint sent, V (0–10; 5 is the closed centre).
    valve_v,
    /// Chamber A (cap side) pressure, kPa gauge.
    pa_kpa,
    /// Chamber B (rod side) pressure, kPa gauge.
    pb_kpa,
    /// 1 when the error left the prescribed band (or the finger was not tracking), else 0.
    violation,
    /// 1 when this period's feedback was fresh, else 0.
    fresh,
    /// Wake-up latency of the RT thread in this period, µs (unknown offline).
    wake_latency_us,
    /// The segment's prescribed bound before any bound-exit widening or re-opening, mm
    /// (docs/control.md, "Leaving the bound"); `bound_mm` is the envelope in force.
    bound_prescribed_mm,
    /// The controller's guard-band entries so far (a running count).
    bound_exits,
    /// The controller's envelope re-openings so far (a running count).
    bound_reopens,
    /// Control periods the RT loop skipped (overruns: never run, not caught up) just before
    /// this period, since the previous row of this finger; 0 normally, unknown offline where
    /// the writer cannot tell.
    skipped_periods,
    /// Samples the RT loop published that never reached this recording (a full queue, a
    /// recorder that lagged) just before this row; 0 normally.
    lost_samples,
}

/// A finger state as the `state` column's number: 0 idle, 1 tracking, 2 fault, 3 open loop
/// (an `excite` program, docs/api.md), 4 homing.
pub fn state_code(s: FingerState) -> f64 {
    match s {
        FingerState::Idle => 0.0,
        FingerState::Tracking => 1.0,
        FingerState::Fault(_) => 2.0,
        FingerState::Homing => 3.0,
        FingerState::OpenLoop => 3.0,
    }
}

/// A flag column's value for `b` (1 or 0).
pub fn flag_value(b: bool) -> f64 {
    if b {
        1.0
    } else {
        0.0
    }
}

impl SampleRecord {
    /// The row of one [`Finger::step`](crate::finger::Finger::step) output. `u_v` is the
    /// controller's output while tracking, else the setpoint's offset from the centre;
    /// `wake_latency_us` is unknown (set it where the RT thread measured it).
    pub fn from_output(cycle: u64, t_s: f64, finger: usize, out: &FingerOutput) -> Self {
        let tracking = out.state == FingerState::Tracking;
        SampleRecord {
            cycle: cycle as f64,
            t_s,
            finger: finger as f64,
            state: state_code(out.state),
            reference_mm: out.reference_mm,
            position_mm: out.position_mm,
            error_mm: out.reference_mm - out.position_mm,
            bound_mm: out.control.rho_mm,
            eps: out.control.eps,
            u_v: if tracking {
                out.control.u_v
            } else {
                out.valve_v - crate::finger::VALVE_CENTRE_V
            },
            valve_v: out.valve_v,
            pa_kpa: out.pa_kpa,
            pb_kpa: out.pb_kpa,
            violation: flag_value(out.control.violation || !tracking),
            fresh: 1.0,
            wake_latency_us: f64::NAN,
            bound_prescribed_mm: out.control.rho_prescribed_mm,
            bound_exits: f64::from(out.control.bound_exits),
            bound_reopens: f64::from(out.control.bound_reopens),
            // Offline, every period runs and every record is kept.
            skipped_periods: 0.0,
            lost_samples: 0.0,
        }
    }

    /// Whether periods are missing just before this row (skipped by the RT loop or lost on
    /// the way): a line through the data must not bridge it.
    pub fn after_gap(&self) -> bool {
        self.skipped_periods > 0.0 || self.lost_samples > 0.0
    }

    /// Whether the `state` column says tracking.
    pub fn tracking(&self) -> bool {
        self.state == 1.0
    }

    /// The `finger` column as an index (None when unknown or not an index).
    pub fn finger_index(&self) -> Option<usize> {
        (self.finger.is_finite() && self.finger >= 0.0 && self.finger.fract() == 0.0)
            .then_some(self.finger as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_are_the_fields_in_order_and_set_reaches_each() {
        assert_eq!(COLUMNS[..4], ["cycle", "t_s", "finger", "state"]);
        assert!(COLUMNS.contains(&"wake_latency_us"));
        for (k, c) in COLUMNS.iter().enumerate() {
            let mut r = SampleRecord::UNKNOWN;
            assert!(r.set(c, k as f64), "{c}");
            let v = r.values();
            assert_eq!(v[k], k as f64, "{c}");
            assert_eq!(v.iter().filter(|x| x.is_nan()).count(), COLUMNS.len() - 1);
        }
        assert!(!SampleRecord::UNKNOWN.clone().set("ref_mm", 1.0));
    }

    #[test]
    fn unknown_equals_unknown_and_values_compare() {
        let mut a = SampleRecord::UNKNOWN;
        assert_eq!(a, SampleRecord::UNKNOWN);
        a.position_mm = 1.0;
        assert_ne!(a, SampleRecord::UNKNOWN);
        let mut b = a;
        assert_eq!(a, b);
        b.position_mm = 1.5;
        assert_ne!(a, b);
    }

    #[test]
    fn finger_index_reads_only_whole_numbers() {
        let mut r = SampleRecord::UNKNOWN;
        assert_eq!(r.finger_index(), None);
        r.finger = 2.0;
        assert_eq!(r.finger_index(), Some(2));
        r.finger = 1.5;
        assert_eq!(r.finger_index(), None);
    }
}
