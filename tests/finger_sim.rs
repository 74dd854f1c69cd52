//! The finger closing the loop around the simulated finger (plant + quantised, delayed sensors):
//! it reaches a step, `step` allocates nothing, and a wrong valve sign is caught by the limits.

use tpgd::calibration::CalibrationParams;
use tpgd::control::Reference;
use tpgd::finger::*;
use tpgd::sim::{PlantParams, SensorParams, SimFinger};

mod counting_alloc;
use counting_alloc::allocator_calls_in as count_allocations;

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

fn sim() -> SimFinger {
    SimFinger::new(
        &PlantParams::default(),
        &SensorParams::default(),
        &CalibrationParams::default(),
        7,
    )
    .unwrap()
}

/// Runs `ticks` periods; returns the last output.
fn run(finger: &mut Finger, plant: &mut SimFinger, ticks: usize) -> FingerOutput {
    let mut raw = plant.tick(plant.calibration().dac_from_volts(5.0));
    let mut out = finger.step(Some(&raw.fresh()));
    for _ in 1..ticks {
        raw = plant.tick(out.valve_code);
        out = finger.step(Some(&raw.fresh()));
    }
    out
}

#[test]
fn the_counter_sees_allocations() {
    let n = count_allocations(|| {
        let v: Vec<u64> = std::hint::black_box(vec![1, 2, 3]);
        drop(v);
    });
    assert!(n >= 2, "alloc + dealloc, got {n}");
}

#[test]
fn a_gentle_acrppc_finger_reaches_a_30_mm_step_on_the_simulator() {
    // The control module's default gains (Kp = 3 V per unit ε) are too hot for this plant: they
    // limit-cycle. A gentler hand-picked set, not the tuned presets (tests/lab_*.rs use those).
    let mut config = FingerConfig::default();
    config.controller.fopid.kp = 1.0;
    config.controller.fopid.ki = 0.5;
    config.controller.fopid.kd = 0.0;
    let mut finger = Finger::new(&config, 1e-3).unwrap();
    let mut plant = sim();
    finger.set_reference(Reference::Step {
        time_s: 0.0,
        from_mm: 0.0,
        to_mm: 30.0,
    });
    let out = run(&mut finger, &mut plant, 2000);
    assert_eq!(out.state, FingerState::Tracking);
    let truth = plant.plant().position_mm();
    assert!(
        (truth - 30.0).abs() < 1.0,
        "at {truth} mm after 2 s: {out:?}"
    );
}

#[test]
fn stepping_allocates_nothing() {
    // Hold after e-stop and a calibrated null, so every stop reaction runs below.
    let mut config = FingerConfig::default();
    config.stop.e_stop = StopAction::Hold;
    config.stop.null_v = Some(SIM_NULL_V);
    let mut finger = Finger::new(&config, 1e-3).unwrap();
    let mut plant = sim();
    let stale = FingerFeedback::default();
    let mut raw = plant.tick(tpgd::protocol::DacCode::CENTRE);
    let n = count_allocations(|| {
        // Reference changes, missing frames, a hold, a fault and a reset: all allocation-free.
        let _ = finger.set_reference(Reference::Step {
            time_s: 0.5,
            from_mm: 0.0,
            to_mm: 30.0,
        });
        let mut keep = None;
        for k in 0..3000 {
            let out = if k % 97 == 0 {
                finger.step(Some(&stale))
            } else {
                finger.step(Some(&raw.fresh()))
            };
            raw = plant.tick(out.valve_code);
            if k == 1500 {
                keep = finger.hold_here();
            }
        }
        // Stop reactions: hold after e-stop, idle hold after reset, a trusted fault's hold, a
        // lost-feedback fault's open-loop output; supervision runs while tracking above.
        finger.estop();
        for _ in 0..200 {
            let out = finger.step(Some(&raw.fresh()));
            raw = plant.tick(out.valve_code);
        }
        let back = finger.reset();
        for _ in 0..200 {
            let out = finger.step(Some(&raw.fresh()));
            raw = plant.tick(out.valve_code);
        }
        let again = finger.set_reference(Reference::Hold { position_mm: 20.0 });
        finger.step(Some(&raw.fresh()));
        finger.fault(FaultReason::Oscillation);
        for _ in 0..200 {
            let out = finger.step(Some(&raw.fresh()));
            raw = plant.tick(out.valve_code);
        }
        let last = finger.reset();
        finger.fault(FaultReason::StaleFeedback);
        for _ in 0..20 {
            finger.step(None);
        }
        std::mem::forget(keep);
        std::mem::forget(back);
        std::mem::forget(again);
        std::mem::forget(last);
    });
    assert_eq!(n, 0, "{n} allocations or frees");
}

#[test]
fn a_wrong_valve_sign_runs_away_and_the_soft_limit_catches_it() {
    let config = FingerConfig {
        valve_sign: -1,
        limits: SafetyLimits {
            soft_min_mm: 10.0,
            soft_max_mm: 60.0,
            ..SafetyLimits::default()
        },
        // The homing's back-off target must lie inside these soft limits (config validation).
        homing: tpgd::control::homing::HomingParams {
            home_mm: 10.0,
            ..Default::default()
        },
        ..FingerConfig::default()
    };
    let mut finger = Finger::new(&config, 1e-3).unwrap();
    let mut plant = sim();
    plant.set_position_mm(35.0).unwrap();
    finger.set_reference(Reference::Hold { position_mm: 40.0 });
    let out = run(&mut finger, &mut plant, 1000);
    assert_eq!(out.state, FingerState::Fault(FaultReason::SoftLimit));
    assert_eq!(out.valve_v, 5.0);
    assert!(out.position_mm < 8.0, "{out:?}");
}

/// The module docs' claim: the safe output (closed centre) stops driving the piston but does not
/// hold it. From rest at mid-stroke with the chambers at the closed-centre equilibrium, the area
/// difference creeps the rod out towards the rod-end stop; the time it takes is printed
/// (docs/lab.md, "Safe output").
#[test]
fn the_safe_output_does_not_hold_the_piston() {
    let mut finger = Finger::new(&FingerConfig::default(), 1e-3).unwrap();
    let mut plant = sim();
    plant.set_rest_at_equilibrium(37.5, 5.0).unwrap();
    finger.estop();
    let mut raw = plant.tick(tpgd::protocol::DacCode::CENTRE);
    let mut reached_s = None;
    for k in 0..40_000 {
        let out = finger.step(Some(&raw.fresh()));
        assert_eq!(out.valve_code, tpgd::protocol::DacCode::CENTRE);
        raw = plant.tick(out.valve_code);
        if reached_s.is_none() && plant.plant().position_mm() > 70.0 {
            reached_s = Some(k as f64 * 1e-3);
        }
    }
    let t = reached_s.expect("the piston crept past 70 mm within 40 s");
    let speed = (70.0 - 37.5) / t;
    println!("closed centre: 37.5 -> 70 mm in {t:.1} s ({speed:.1} mm/s mean)");
    assert!(t > 1.0, "a creep, not a drive: {t} s");
}

// ---- stop reactions on the simulated finger (issue 10, item 3) ----
// Each measures the true piston travel over 10 s simulated and prints it (docs/operating.md
// "Stopping" quotes these figures).

/// The simulated finger's null voltage (crates/tpg-sim/tests/null_voltage.rs finds it).
const SIM_NULL_V: f64 = 4.777;

/// Steps `finger` around `plant` for `ticks` periods; returns the largest |x − x_start| of the
/// true position and the last output.
fn drift(finger: &mut Finger, plant: &mut SimFinger, ticks: usize) -> (f64, FingerOutput) {
    let x0 = plant.plant().position_mm();
    let mut raw = plant.tick(plant.last_valve_code());
    let mut out = finger.step(Some(&raw.fresh()));
    let mut worst: f64 = 0.0;
    for _ in 1..ticks {
        raw = plant.tick(out.valve_code);
        out = finger.step(Some(&raw.fresh()));
        worst = worst.max((plant.plant().position_mm() - x0).abs());
    }
    (worst, out)
}

/// Issue 10's target: an idle or stopped finger with trusted feedback moves at most this much
/// in 10 s.
const DRIFT_MAX_MM: f64 = 0.5;

#[test]
fn idle_at_start_up_holds_the_finger_within_half_a_millimetre_for_10_s() {
    // The MCU emulator powers on with vented chambers (tpgd --sim's start-up at 0 mm, the
    // retracted end stop, where the cap chamber is smallest and fills fastest); also mid-stroke.
    for x0 in [0.0, 37.5] {
        let mut plant = sim();
        plant.set_position_mm(x0).unwrap();
        let mut centred = Finger::new(
            &FingerConfig {
                stop: StopParams {
                    idle: StopAction::SafeOutput,
                    ..StopParams::default()
                },
                ..FingerConfig::default()
            },
            1e-3,
        )
        .unwrap();
        let (before, _) = drift(&mut centred, &mut plant, 10_000);
        let mut plant = sim();
        plant.set_position_mm(x0).unwrap();
        let mut finger = Finger::new(&FingerConfig::default(), 1e-3).unwrap();
        let (after, out) = drift(&mut finger, &mut plant, 10_000);
        println!(
            "start-up idle at {x0} mm (vented): 10 s drift {after:.3} mm held, {before:.3} mm centred"
        );
        assert_eq!(out.state, FingerState::Idle);
        assert_eq!(out.stop, Some(StopAction::Hold));
        assert!(after <= DRIFT_MAX_MM, "at {x0} mm: drifted {after} mm");
        assert!(before > 10.0, "the centre creeps: {before} mm");
    }
}

/// The hold engaging on a finger that is already creeping at the closed centre (a reset after
/// a `safe_output` e-stop, a restart after the MCU's failsafe): it stops it within the target.
#[test]
fn a_hold_engaging_on_a_creeping_finger_stops_it_within_half_a_millimetre() {
    let mut plant = sim();
    plant.set_rest_at_equilibrium(20.0, 5.0).unwrap();
    for _ in 0..2000 {
        plant.tick(tpgd::protocol::DacCode::CENTRE);
    }
    let creeping_from = plant.plant().position_mm();
    assert!(creeping_from > 21.0, "creeping at 5 V: {creeping_from} mm");
    let mut finger = Finger::new(&FingerConfig::default(), 1e-3).unwrap();
    let (held, out) = drift(&mut finger, &mut plant, 10_000);
    println!("hold engaging on a finger creeping at 5 V ({creeping_from:.1} mm): 10 s drift {held:.3} mm");
    assert_eq!(out.stop, Some(StopAction::Hold));
    assert!(held <= DRIFT_MAX_MM, "drifted {held} mm");
}

/// The chambers at the closed-centre equilibrium push 132 N against 60 N of static friction:
/// that piston is not at rest, it breaks away in the first millisecond and the pneumatic spring
/// alone stops it about a millimetre later, before any valve can act (docs/operating.md). Not a
/// stopped finger; its figure is printed for the docs.
#[test]
fn a_piston_breaking_away_at_the_first_tick_is_caught_within_a_few_millimetres() {
    let mut plant = sim();
    plant.set_rest_at_equilibrium(37.5, 5.0).unwrap();
    let mut finger = Finger::new(&FingerConfig::default(), 1e-3).unwrap();
    let (held, _) = drift(&mut finger, &mut plant, 10_000);
    println!("mid-stroke at the 5 V equilibrium (breaking away at t = 0): 10 s drift {held:.3} mm");
    assert!(held <= 3.0, "drifted {held} mm");
}

/// Tracks a 10 → 30 mm step for 3 s, then applies `stop`; returns the 10 s drift after it.
fn drift_after(config: &FingerConfig, stop: impl FnOnce(&mut Finger)) -> (f64, FingerOutput) {
    let mut finger = Finger::new(config, 1e-3).unwrap();
    let mut plant = sim();
    plant.set_rest_at_equilibrium(10.0, 5.0).unwrap();
    finger.set_reference(Reference::Step {
        time_s: 0.0,
        from_mm: 10.0,
        to_mm: 30.0,
    });
    let out = run(&mut finger, &mut plant, 3000);
    assert_eq!(out.state, FingerState::Tracking);
    stop(&mut finger);
    drift(&mut finger, &mut plant, 10_000)
}

fn gentle() -> FingerConfig {
    // The same hand-picked gentle ACRPPC as above (the module default limit-cycles here).
    let mut config = FingerConfig::default();
    config.controller.fopid.kp = 1.0;
    config.controller.fopid.ki = 0.5;
    config.controller.fopid.kd = 0.0;
    config
}

#[test]
fn after_an_e_stop_with_hold_configured_the_finger_stays_within_half_a_millimetre() {
    let (open_loop, out) = drift_after(&gentle(), |f| f.estop());
    assert_eq!(out.stop, Some(StopAction::SafeOutput));
    let mut config = gentle();
    config.stop.e_stop = StopAction::Hold;
    let (held, out) = drift_after(&config, |f| f.estop());
    println!("e-stop at 30 mm: 10 s drift {held:.3} mm held, {open_loop:.3} mm at the centre");
    assert_eq!(out.state, FingerState::Fault(FaultReason::EStop));
    assert_eq!(out.stop, Some(StopAction::Hold));
    assert!(held <= DRIFT_MAX_MM, "drifted {held} mm");
    assert!(open_loop > 10.0, "the centre creeps: {open_loop} mm");
}

#[test]
fn after_a_trusted_feedback_fault_or_a_reset_the_finger_holds_within_half_a_millimetre() {
    for reason in [FaultReason::FollowingError, FaultReason::Oscillation] {
        let (held, out) = drift_after(&gentle(), |f| f.fault(reason));
        println!("{} at 30 mm: 10 s drift {held:.3} mm held", reason.name());
        assert_eq!(out.state, FingerState::Fault(reason));
        assert_eq!(out.stop, Some(StopAction::Hold));
        assert!(held <= DRIFT_MAX_MM, "{reason:?}: drifted {held} mm");
    }
    // And reset afterwards: idle holds where the reset found the finger.
    let (held, out) = drift_after(&gentle(), |f| {
        f.fault(FaultReason::FollowingError);
        f.reset();
    });
    println!("reset at 30 mm: 10 s drift {held:.3} mm held");
    assert_eq!(out.state, FingerState::Idle);
    assert!(held <= DRIFT_MAX_MM, "after reset: drifted {held} mm");
    // Idle after a move: the tracking finger released (reset) where the move left it.
    let (held, out) = drift_after(&gentle(), |f| {
        f.reset();
    });
    println!("idle after a move to 30 mm: 10 s drift {held:.3} mm held");
    assert_eq!(out.stop, Some(StopAction::Hold));
    assert!(held <= DRIFT_MAX_MM, "idle after a move: drifted {held} mm");
}

#[test]
fn a_real_limit_cycle_faults_oscillation_and_then_holds_still() {
    // A plain FOPID with far too much gain chatters at ±5 V; supervision stops it and the hold
    // brings the finger to rest near where it was caught.
    let mut config = FingerConfig::default();
    config.controller.kind = tpgd::control::ControllerKind::Fopid;
    config.controller.fopid.kp = 20.0;
    config.controller.fopid.ki = 0.0;
    config.controller.fopid.kd = 0.0;
    let mut finger = Finger::new(&config, 1e-3).unwrap();
    let mut plant = sim();
    plant.set_rest_at_equilibrium(10.0, 5.0).unwrap();
    finger.set_reference(Reference::Hold { position_mm: 30.0 });
    let mut raw = plant.tick(tpgd::protocol::DacCode::CENTRE);
    let mut fault_at = None;
    for k in 0..3000 {
        let out = finger.step(Some(&raw.fresh()));
        raw = plant.tick(out.valve_code);
        if let FingerState::Fault(r) = out.state {
            fault_at = Some((k, r));
            break;
        }
    }
    let (k, reason) = fault_at.expect("the limit cycle faults");
    assert_eq!(reason, FaultReason::Oscillation, "at tick {k}");
    // Let the hold settle for 1 s, then measure 10 s.
    let _ = drift(&mut finger, &mut plant, 1000);
    let (held, out) = drift(&mut finger, &mut plant, 10_000);
    println!(
        "oscillation fault at {:.3} s; 10 s drift after 1 s settling {held:.3} mm",
        k as f64 * 1e-3
    );
    assert_eq!(out.stop, Some(StopAction::Hold));
    assert!(held <= 3.0, "drifted {held} mm");
}

#[test]
fn a_lost_feedback_fault_outputs_the_null_voltage_which_moves_the_finger_least() {
    let mut moved = Vec::new();
    for null_v in [None, Some(SIM_NULL_V)] {
        let mut config = gentle();
        config.stop.null_v = null_v;
        let mut finger = Finger::new(&config, 1e-3).unwrap();
        let mut plant = sim();
        plant.set_rest_at_equilibrium(37.5, 5.0).unwrap();
        let mut raw = plant.tick(tpgd::protocol::DacCode::CENTRE);
        let mut out = finger.step(Some(&raw.fresh()));
        // The link goes quiet: the finger sees no feedback and faults stale after 5 ms.
        for _ in 0..10_000 {
            raw = plant.tick(out.valve_code);
            let _ = raw;
            out = finger.step(None);
        }
        assert_eq!(out.state, FingerState::Fault(FaultReason::StaleFeedback));
        assert_eq!(out.stop, Some(StopAction::SafeOutput));
        let expected = null_v.unwrap_or(5.0);
        assert_eq!(out.valve_v, expected);
        assert_eq!(
            out.valve_code,
            finger.calibration().dac_from_volts(expected)
        );
        moved.push((plant.plant().position_mm() - 37.5).abs());
    }
    println!(
        "stale feedback at 37.5 mm: 10 s drift {:.3} mm at the null {SIM_NULL_V} V, {:.3} mm at 5 V",
        moved[1], moved[0]
    );
    assert!(moved[1] < moved[0] / 5.0, "{moved:?}");
}
