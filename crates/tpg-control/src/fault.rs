//! Why a finger faults ([`FaultReason`]): its own module so that the modules the finger uses
//! (the open-loop programs, homing) can name a reason without naming the finger.

use serde::{Deserialize, Serialize};

use crate::homing::HomingFault;

/// Why a finger is in `FingerState::Fault` (crate::finger). `Copy`, fixed size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultReason {
    /// No fresh feedback for longer than `limits.feedback_timeout_ms`.
    StaleFeedback,
    /// While tracking, the position went more than `soft_overtravel_mm` past a soft limit.
    SoftLimit,
    /// A chamber pressure above `limits.pressure_max_kpa`.
    OverPressure,
    /// The position changed more than `limits.encoder_jump_max_mm` per period.
    EncoderJump,
    /// The MCU flagged these status bits (masked by `status_fault_mask`).
    SensorFault(u8),
    /// The controller met a non-finite value (its [`crate::ControlFault`]); NaN never
    /// reaches the valve.
    NonFinite,
    /// Emergency stop ordered.
    EStop,
    /// The RT engine missed too many consecutive deadlines (raised by the engine).
    Overrun,
    /// The link reported a failure (raised by the engine).
    LinkFault,
    /// The MCU reported a fault of its own, e.g. its failsafe fired (raised by the engine).
    McuFault,
    /// While tracking, |e| stayed outside the following-error window for
    /// `supervision.ferror_timeout_ms`.
    FollowingError,
    /// While tracking, `supervision.oscillation_reversals` reversals with the output at its
    /// limit within `supervision.oscillation_window_ms`: a limit cycle.
    Oscillation,
    /// The MCU flagged VALVE_SAFE (feedback status bit 0x04, in `status_fault_mask`) while the
    /// host was driving the valve: it holds the valve at centre instead of our command.
    ValveSafe,
    /// The MCU reports its valve supply missing (McuStatus VALVE_SUPPLY, raised by the engine):
    /// it holds every valve at centre.
    ValveSupply,
    /// Homing took longer than `homing.timeout_ms` (the stop was not found, or the back-off did
    /// not settle).
    HomingTimeout,
    /// Homing: the piston stopped and the pressures settled without chamber B rising
    /// `homing.pressure_rise_kpa` above chamber A (no supply pressure, a closed valve, a dead
    /// sensor).
    HomingNoPressureRise,
    /// Homing: the finger moved `homing.wrong_direction_mm` towards extension while seeking the
    /// retracted stop (a reversed valve sign or encoder).
    HomingWrongDirection,
}

impl From<HomingFault> for FaultReason {
    fn from(f: HomingFault) -> Self {
        match f {
            HomingFault::Timeout => Self::HomingTimeout,
            HomingFault::NoPressureRise => Self::HomingNoPressureRise,
            HomingFault::WrongDirection => Self::HomingWrongDirection,
        }
    }
}

// FaultReason::ALL lists every variant once, in ordinal order.
const _: () = {
    let mut i = 0;
    while i < FaultReason::ALL.len() {
        assert!(FaultReason::ALL[i].ordinal() == i);
        i += 1;
    }
};

/// The VALVE_SAFE feedback status bit (docs/protocol.md "Feedback").
pub const STATUS_VALVE_SAFE: u8 = 0x04;

impl FaultReason {
    /// Every reason once (`SensorFault` with no bits): for counters that must exist before the
    /// first fault, and for checks that every reason is documented.
    pub const ALL: [FaultReason; 17] = [
        Self::StaleFeedback,
        Self::SoftLimit,
        Self::OverPressure,
        Self::EncoderJump,
        Self::SensorFault(0),
        Self::NonFinite,
        Self::EStop,
        Self::Overrun,
        Self::LinkFault,
        Self::McuFault,
        Self::FollowingError,
        Self::Oscillation,
        Self::ValveSafe,
        Self::ValveSupply,
        Self::HomingTimeout,
        Self::HomingNoPressureRise,
        Self::HomingWrongDirection,
    ];

    /// The place of `self` in [`FaultReason::ALL`]; the exhaustive match makes a new variant a
    /// compile error here, and the check below makes it one until `ALL` lists it.
    const fn ordinal(self) -> usize {
        match self {
            Self::StaleFeedback => 0,
            Self::SoftLimit => 1,
            Self::OverPressure => 2,
            Self::EncoderJump => 3,
            Self::SensorFault(_) => 4,
            Self::NonFinite => 5,
            Self::EStop => 6,
            Self::Overrun => 7,
            Self::LinkFault => 8,
            Self::McuFault => 9,
            Self::FollowingError => 10,
            Self::Oscillation => 11,
            Self::ValveSafe => 12,
            Self::ValveSupply => 13,
            Self::HomingTimeout => 14,
            Self::HomingNoPressureRise => 15,
            Self::HomingWrongDirection => 16,
        }
    }

    /// The snake_case name used in the config, the API, status and the journal.
    pub const fn name(self) -> &'static str {
        match self {
            Self::StaleFeedback => "stale_feedback",
            Self::SoftLimit => "soft_limit",
            Self::OverPressure => "over_pressure",
            Self::EncoderJump => "encoder_jump",
            Self::SensorFault(_) => "sensor_fault",
            Self::NonFinite => "non_finite",
            Self::EStop => "e_stop",
            Self::Overrun => "overrun",
            Self::LinkFault => "link_fault",
            Self::McuFault => "mcu_fault",
            Self::FollowingError => "following_error",
            Self::Oscillation => "oscillation",
            Self::ValveSafe => "valve_safe",
            Self::ValveSupply => "valve_supply",
            Self::HomingTimeout => "homing_timeout",
            Self::HomingNoPressureRise => "homing_no_pressure_rise",
            Self::HomingWrongDirection => "homing_wrong_direction",
        }
    }

    /// Whether the position feedback is still believed after this fault, so that a closed-loop
    /// hold may run on it. Only the supervision faults (the tracking controller failed, the
    /// sensors did not) and an e-stop (an order, not a failure) trust it. Lost or suspect
    /// feedback — stale, encoder jump, sensor bits, link, MCU, non-finite — cannot. A soft limit
    /// usually means a wrong valve sign or calibration (a hold would run away the same way);
    /// over-pressure means a supply or regulator failure (the valve should stop feeding air);
    /// an over-run means the loop's timing is not kept.
    /// `valve_safe` and `valve_supply` trust the sensors but not the valve: the MCU centres it,
    /// so a hold could not act.
    /// A homing time-out or missing pressure rise trusts the sensors (the hold needs no zero: it
    /// keeps the position measured at the stop); a homing that ran the wrong way does not (a
    /// reversed valve sign would make the hold run away too).
    pub const fn trusts_feedback(self) -> bool {
        matches!(
            self,
            Self::FollowingError
                | Self::Oscillation
                | Self::EStop
                | Self::HomingTimeout
                | Self::HomingNoPressureRise
        )
    }
}
