//! The control core: the paper's ACRPPC-FOPID law (the paper, section 4, eqs. 1–18), its two
//! baselines, reference trajectories and performance metrics.
//!
//! Pure code: no I/O, no clock, no threads; deterministic; everything that needs memory allocates
//! it at construction, so [`Controller::step`](crate::Controller::step),
//! [`Reference::sample`](crate::Reference::sample) and
//! [`MetricsAccumulator::push`](crate::MetricsAccumulator::push) allocate nothing
//! (proved by `tests/alloc_control.rs`). (Links are spelled from the crate root: this module also
//! has an outer doc line in `lib.rs`, which makes rustdoc resolve them there.)
//!
//! * [`ppf`](crate::ppf): performance functions ρ(t) (eqs. 1–3 and the conventional
//!   exponential one);
//! * [`transform`](crate::transform): the error transformation S, S⁻¹ (eqs. 4–8);
//! * [`fractional`](crate::fractional): Grünwald–Letnikov and Oustaloup operators;
//! * [`fopid`](crate::fopid): PI^λD^μ with limits and anti-windup (eqs. 9–17);
//! * [`prescribed`](crate::prescribed): the composition (eq. 18), the three variants;
//! * [`reference`](crate::reference): hold, step, ramp, sine and segment sequences;
//! * [`homing`](crate::homing): finding the retracted end stop and setting the encoder zero;
//! * [`metrics`](crate::metrics): IAE, ISE, ITAE, rise, settling, overshoot,
//!   steady-state error, bounds, effort;
//! * [`record`](crate::record): the one sample schema every recording uses (docs/recording.md).
//!
//! One controller, stepped by hand (what [`finger::Finger`] does every period): the error
//! e = r − y is 30 mm at the first step, inside the envelope the segment start opens for it.
//!
//! ```
//! use tpg_control::{Controller, ControllerParams};
//!
//! let mut c = Controller::new(&ControllerParams::default(), 1e-3).unwrap();
//! let out = c.step(30.0, 0.0, true).unwrap();
//! assert!(out.rho_mm > 30.0, "the envelope covers the starting error");
//! assert!(!out.violation);
//! assert!(out.u_v > 0.0, "positive error: drive towards extension");
//! ```

/// Conversions between raw MCU codes and mm / kPa / volts, shared by the simulator and the host.
pub mod calibration;
/// Open-loop valve programs for identification (issue 12).
pub mod excite;
pub mod fault;
/// One finger: calibration, safety limits, reference and controller behind a state machine.
pub mod finger;
pub mod fopid;
pub mod fractional;
pub mod homing;
pub mod metrics;
pub mod ppf;
pub mod prescribed;
pub mod record;
pub mod reference;
pub mod transform;

use std::fmt::Display;

pub use fopid::{AntiWindup, DerivativeBase, Fopid, FopidOutput, FopidParams};
pub use fractional::{FractionalMethod, FractionalOperator};
pub use metrics::{MetricSample, Metrics, MetricsAccumulator, MetricsConfig, StepSpec};
pub use ppf::{AcPpf, ExpPpf, PerformanceFunction, PpfSample};
pub use prescribed::{
    BoundExitParams, BoundExitPolicy, ChangeKind, ControlOutput, Controller, ControllerKind,
    ControllerParams, RestartParams, PAPER_SINE_T0_S,
};
pub use reference::{RefSample, Reference, Segment, SegmentShape};
pub use transform::{ErrorTransform, TransformParams};

/// A parameter outside its allowed range: which key, what value, what is allowed.
///
/// `path` is the dotted key path from the structure validated (e.g. `fopid.lambda`);
/// callers embedding the structure deeper prefix it with [`ParamError::under`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{path} = {value} is not allowed: expected {allowed}")]
pub struct ParamError {
    /// Dotted key path, e.g. `fopid.lambda` or `reference.sequence[2].duration_s`.
    pub path: String,
    /// The rejected value as written.
    pub value: String,
    /// What is allowed, and why.
    pub allowed: String,
}

impl ParamError {
    /// An error for `prefix.field` (just `field` when `prefix` is empty).
    pub fn new(prefix: &str, field: &str, value: impl Display, allowed: impl Into<String>) -> Self {
        Self {
            path: join_path(prefix, field),
            value: value.to_string(),
            allowed: allowed.into(),
        }
    }

    /// The same error seen from one level up: `prefix.path`.
    pub fn under(mut self, prefix: &str) -> Self {
        self.path = join_path(prefix, &self.path);
        self
    }

    /// Ok when `value` is finite and > 0.
    pub fn check_positive(prefix: &str, field: &str, value: f64) -> Result<(), Self> {
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(Self::new(prefix, field, value, "a finite value > 0"))
        }
    }
}

fn join_path(prefix: &str, field: &str) -> String {
    match (prefix.is_empty(), field.is_empty()) {
        (true, _) => field.to_string(),
        (false, true) => prefix.to_string(),
        (false, false) if field.starts_with('[') => format!("{prefix}{field}"),
        (false, false) => format!("{prefix}.{field}"),
    }
}

/// Why a control step produced no output. The caller (the finger) puts the valve in its safe
/// position; NaN never reaches the valve.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ControlFault {
    /// The reference was NaN or infinite.
    #[error("reference position is not finite ({value} mm)")]
    NonFiniteReference {
        /// The value received.
        value: f64,
    },
    /// The measured position was NaN or infinite.
    #[error("measured position is not finite ({value} mm)")]
    NonFinitePosition {
        /// The value received.
        value: f64,
    },
    /// reference − position overflowed f64.
    #[error("tracking error overflows (reference {reference_mm} mm, position {position_mm} mm)")]
    ErrorOverflow {
        /// Reference in mm.
        reference_mm: f64,
        /// Position in mm.
        position_mm: f64,
    },
    /// Gains × input overflowed f64; the controller reset itself.
    #[error("control output is not finite for FOPID input {input}; controller reset")]
    NonFiniteOutput {
        /// The FOPID input of that step (e or ε).
        input: f64,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_join() {
        let e = ParamError::new("", "lambda", 9.0, "x")
            .under("fopid")
            .under("fingers[1]");
        assert_eq!(e.path, "fingers[1].fopid.lambda");
        let e = ParamError::new("", "[2]", 1, "x").under("sequence");
        assert_eq!(e.path, "sequence[2]");
        assert_eq!(
            ParamError::new("a", "b", 1.5, "c > 2").to_string(),
            "a.b = 1.5 is not allowed: expected c > 2"
        );
    }
}
