//! Homing inside a `Finger` (crates/tpg-control/src/homing.rs has the sequence on its own): a
//! fault mid-way stops it and the finger holds safely. Here, not in homing.rs's own tests, so
//! that the homing module never names the finger module that uses it.

use tpg_control::homing::{HomingEvent, HomingFault, HomingPhase, HomingStatus};

const T: f64 = 1e-3;

/// A finger fed a toy seek (the count falling one per 4 ms): `fault_at` periods in, a fault.
fn finger_seeking(timeout_ms: f64) -> tpg_control::finger::Finger {
    use tpg_control::finger::{Finger, FingerConfig};
    let mut cfg = FingerConfig::default();
    cfg.homing.timeout_ms = timeout_ms;
    let mut f = Finger::new(&cfg, T).unwrap();
    f.step(Some(&feedback(1000, 0x00)));
    assert!(f.start_homing().is_none());
    f
}

fn feedback(count: i32, status_bits: u8) -> tpg_control::finger::FingerFeedback {
    use tpg_protocol::AdcCode;
    tpg_control::finger::FingerFeedback {
        encoder_count: count,
        // 300 kPa in both chambers (100 kPa/V, 10 V / 4096 per code).
        pa_code: AdcCode::new(1229).unwrap(),
        pb_code: AdcCode::new(1229).unwrap(),
        status_bits,
        fresh: true,
    }
}

#[test]
fn a_fault_mid_way_stops_homing_and_the_finger_holds_safely() {
    use tpg_control::finger::{FaultReason, FingerState, StopAction};
    // A sensor fault during the seek: suspect feedback, so the open-loop output (no hold on
    // bad feedback), not homed.
    let mut f = finger_seeking(10_000.0);
    let mut count = 1000;
    for k in 0..100 {
        if k % 4 == 0 {
            count -= 1;
        }
        let out = f.step(Some(&feedback(count, 0)));
        assert_eq!(out.state, FingerState::Homing);
        assert_eq!(out.valve_v, 4.0, "5 V − valve_sign · 1 V: retracting");
        assert_eq!(out.homing, HomingStatus::Homing(HomingPhase::Seek));
    }
    let out = f.step(Some(&feedback(count, 0x02)));
    assert_eq!(
        out.state,
        FingerState::Fault(FaultReason::SensorFault(0x02))
    );
    assert_eq!(out.stop, Some(StopAction::SafeOutput));
    assert_eq!(out.valve_v, 5.0);
    assert_eq!(out.homing, HomingStatus::NotHomed);
    // It stays stopped: the sequence does not resume.
    for _ in 0..300 {
        assert_eq!(f.step(Some(&feedback(count, 0))).valve_v, 5.0);
    }
    // A time-out mid-way: the sensors are trusted, so the hold keeps the position it stopped at.
    let mut f = finger_seeking(300.0);
    let mut count = 1000;
    let mut out = f.step(None);
    for k in 0..400 {
        if k % 50 == 0 {
            count -= 1; // too slow to be still, too slow to arrive
        }
        out = f.step(Some(&feedback(count, 0)));
        if out.state != FingerState::Homing {
            break;
        }
    }
    assert_eq!(out.state, FingerState::Fault(FaultReason::HomingTimeout));
    assert_eq!(
        out.homing_event,
        Some(HomingEvent::Failed(HomingFault::Timeout))
    );
    assert_eq!(out.stop, Some(StopAction::Hold));
    assert_eq!(f.hold_target_mm(), Some(out.position_mm));
    for _ in 0..50 {
        let v = f.step(Some(&feedback(count, 0))).valve_v;
        assert!(
            (v - 5.0).abs() <= 1.0,
            "the hold stays within hold_max_v: {v}"
        );
    }
    assert!(!f.homed());
}
