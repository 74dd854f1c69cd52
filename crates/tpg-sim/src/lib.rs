//! The simulated hardware: physics of one finger and what its MCU would report.
//!
//! - [`valve`](crate::valve): Festo MPYE-5 — four ISO 6358 edges on the Festo opening curve, 80 Hz spool.
//! - [`cylinder`](crate::cylinder): two Richer–Hurmuzlu chambers, Stribeck/Karnopp friction, end stops, load.
//! - [`plant`](crate::plant): [`FingerPlant`](crate::FingerPlant), the RK4 integration of all of it, one control period per `tick`.
//! - [`sensors`](crate::sensors): [`SimFinger`](crate::SimFinger) = plant + encoder/ADC/DAC quantisation, seeded noise and the
//!   one-tick MCU delay, speaking raw codes like the real MCU.
//! - [`lab`](crate::lab): the paper's experiments on it with the daemon's finger code; [`tune`](crate::lab::tune): the tuner.
//!
//! Equations, datasheet numbers and pitfalls: `docs/physics.md`. Everything here
//! is deterministic (seeded RNG, no clock) and allocation-free per tick.
//!
//! A simulated finger answers a valve code with raw MCU codes, one control period per `tick`:
//!
//! ```
//! use tpg_control::calibration::CalibrationParams;
//! use tpg_protocol::DacCode;
//! use tpg_sim::{PlantParams, SensorParams, SimFinger};
//!
//! let cal = CalibrationParams::default();
//! let mut finger =
//!     SimFinger::new(&PlantParams::default(), &SensorParams::default(), &cal, 1).unwrap();
//! let start = finger.tick(DacCode::CENTRE).encoder_count;
//! // 8 V for 0.2 s: the valve opens towards the cap side and the piston extends.
//! let code = finger.calibration().dac_from_volts(8.0);
//! let mut end = start;
//! for _ in 0..200 {
//!     end = finger.tick(code).encoder_count;
//! }
//! assert!(end > start + 50, "{start} -> {end}");
//! ```

pub mod cylinder;
pub mod fit;
pub mod fitted;
pub mod lab;
/// The MCU emulator: protocol-speaking core, sessions with fault injection, in-process driver.
pub mod mcu;
pub mod plant;
pub mod plots;
pub mod record;
pub mod sensors;
pub mod valve;

pub use cylinder::{CylinderParams, LoadParams, PistonParams};
pub use fitted::{FitKey, FittedError, FittedPlant};
pub use plant::{FingerPlant, GasParams, MassLedger, PlantParams, PlantState, ValveFlows};
pub use sensors::{RawFeedback, SensorParams, SimFinger};
pub use valve::{OpeningCurve, PortWiring, ValveParams};

use tpg_control::calibration::CalibrationError;

/// Why a simulator could not be built or set up: names the key path (relative to the plant or
/// sensor table, e.g. `valve.bandwidth_hz`), the value and what is allowed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// A numeric key outside its allowed range or not finite.
    #[error("{path} = {value}: expected {allowed}")]
    OutOfRange {
        /// Key path, e.g. `piston.static_friction_n`.
        path: String,
        /// The offending value.
        value: f64,
        /// The allowed range, in words.
        allowed: String,
    },
    /// A structural problem with a key (table shape, ordering).
    #[error("{path}: {reason}")]
    Invalid {
        /// Key path.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The RK4 sub-step is beyond the stability limit of the stiffest mode: the run would not
    /// blow up but settle at wrong pressures (docs/physics.md, "Integration").
    #[error(
        "substeps = {substeps}: sub-step {h_us:.1} µs exceeds the RK4 stability limit \
         {limit_us:.1} µs of the {cause}; use substeps ≥ {min_substeps}"
    )]
    Unstable {
        /// The configured sub-step count.
        substeps: u32,
        /// The resulting sub-step, µs.
        h_us: f64,
        /// The largest stable sub-step, µs.
        limit_us: f64,
        /// The smallest stable sub-step count.
        min_substeps: u32,
        /// Which mode sets the limit.
        cause: &'static str,
    },
    /// The sensor calibration is invalid.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
}

impl SimError {
    /// `Ok` when `ok` holds and `value` is finite, else [`SimError::OutOfRange`].
    pub(crate) fn check(path: &str, value: f64, ok: bool, allowed: &str) -> Result<(), SimError> {
        if ok && value.is_finite() {
            Ok(())
        } else {
            Err(SimError::OutOfRange {
                path: path.to_string(),
                value,
                allowed: allowed.to_string(),
            })
        }
    }

    /// The same error with its key path under `prefix` (e.g. `sim.plant`), for callers that
    /// embed these tables in a larger configuration.
    pub fn prefixed(self, prefix: &str) -> Self {
        match self {
            SimError::OutOfRange {
                path,
                value,
                allowed,
            } => SimError::OutOfRange {
                path: format!("{prefix}.{path}"),
                value,
                allowed,
            },
            SimError::Invalid { path, reason } => SimError::Invalid {
                path: format!("{prefix}.{path}"),
                reason,
            },
            other => other,
        }
    }
}
