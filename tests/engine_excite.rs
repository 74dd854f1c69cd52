//! Open-loop valve programs (`EngineCommand::Excite`, issue 12) on the engine with the
//! in-thread simulated gripper (tests/common): a program plays to its end and the finger then
//! holds; the window and speed guards abort into the hold with their reason named; a fault
//! aborts it; a finger that cannot start one refuses it and the program comes back off-RT.

mod common;

use common::{rig, sim_config, Rig};
use tpgd::control::excite::{ProgramEnd, ProgramSegment, ValveProgram, VoltageBase};
use tpgd::finger::{FaultReason, FingerState, StopAction};
use tpgd::protocol::{FeedbackStatus, FingerId};
use tpgd::rt::channels::{EngineCommand, EngineEvent, Handback, RejectReason, Target};

fn f0() -> FingerId {
    FingerId::ALL[0]
}

fn events(r: &Rig) -> Vec<EngineEvent> {
    let mut v = Vec::new();
    r.service.drain_events(&mut v);
    v
}

fn run(r: &mut Rig, ms: u64) {
    let mut s = Vec::new();
    for _ in 0..ms {
        r.engine.run_cycle();
        s.clear();
        r.service.drain_samples(&mut s);
    }
}

/// A rig whose fingers hold `at_mm` (closed loop, settled).
fn settled_at(at_mm: f64) -> Rig {
    let cfg = sim_config();
    let mut r = rig(&cfg);
    r.service
        .submit(EngineCommand::Move {
            target: Target::All,
            position_mm: at_mm,
        })
        .unwrap();
    run(&mut r, 2000);
    r.service.drain_handbacks(drop);
    events(&r);
    r
}

fn excite(r: &Rig, program: ValveProgram) -> u64 {
    program.validate().unwrap();
    r.service
        .submit(EngineCommand::Excite {
            finger: f0(),
            program: Box::new(program),
        })
        .unwrap()
}

fn ended(ev: &[EngineEvent], id: u64) -> Option<ProgramEnd> {
    ev.iter().find_map(|e| match *e {
        EngineEvent::ProgramEnded { id: i, end, .. } if i == id => Some(end),
        _ => None,
    })
}

fn pulse(v: f64, duration_s: f64) -> ProgramSegment {
    ProgramSegment::Hold { v, duration_s }
}

#[test]
fn a_program_plays_its_valve_voltages_to_the_end_and_then_the_finger_holds() {
    let mut r = settled_at(35.0);
    let program = ValveProgram::relative(vec![
        pulse(0.4, 0.03),
        pulse(0.0, 0.2),
        pulse(-0.4, 0.03),
        pulse(0.0, 0.2),
    ]);
    let id = excite(&r, program);
    let mut samples = Vec::new();
    let mut states = Vec::new();
    for _ in 0..600 {
        r.engine.run_cycle();
        r.service.drain_samples(&mut samples);
    }
    for s in &samples {
        states.push((s.fingers[0].state, s.fingers[0].u_v));
    }
    let ev = events(&r);
    assert!(
        ev.iter().any(
            |e| matches!(e, EngineEvent::Applied { id: i, command: "excite", .. } if *i == id)
        ),
        "acknowledged at its start: {ev:?}"
    );
    assert_eq!(ended(&ev, id), Some(ProgramEnd::Completed), "{ev:?}");
    // 460 periods open loop, the valve at null + 0.4 V for the first 30 of them (null = 5 V).
    let open: Vec<_> = states
        .iter()
        .filter(|(s, _)| *s == FingerState::OpenLoop)
        .collect();
    assert_eq!(open.len(), 460, "one period per 1 ms of program");
    assert!(open[..30].iter().all(|(_, v)| (*v - 5.4).abs() < 1e-9));
    assert!(open[30..230].iter().all(|(_, v)| (*v - 5.0).abs() < 1e-9));
    assert!(open[230..260].iter().all(|(_, v)| (*v - 4.6).abs() < 1e-9));
    // Then it holds where it is, and stays there.
    let f = &r.engine.fingers()[0];
    assert_eq!(f.state(), FingerState::Idle);
    assert_eq!(f.stop_reaction(), Some(StopAction::Hold));
    let st = r.service.status().fingers[0];
    assert_eq!(
        (st.program_id, st.program_end),
        (id, Some(ProgramEnd::Completed))
    );
    assert_eq!(st.program_segment, 3);
    let held = r.engine.fingers()[0].position_mm();
    run(&mut r, 2000);
    let drift = (r.engine.fingers()[0].position_mm() - held).abs();
    assert!(
        drift < 0.5,
        "held within 0.5 mm over 2 s, drifted {drift} mm"
    );
    // The pulses moved it: the experiment excited the plant.
    let moved = samples
        .iter()
        .map(|s| s.fingers[0].position_mm)
        .fold(f64::NEG_INFINITY, f64::max)
        - 35.0;
    assert!(
        moved > 0.5,
        "the +0.4 V pulse extended the rod ({moved} mm)"
    );
    // The other fingers were not touched.
    assert_eq!(r.engine.fingers()[1].state(), FingerState::Tracking);
}

#[test]
fn leaving_the_window_aborts_into_the_hold_with_the_reason() {
    let mut r = settled_at(35.0);
    let mut program = ValveProgram::relative(vec![pulse(1.0, 2.0)]);
    program.window_max_mm = Some(40.0);
    program.max_speed_mm_s = 5000.0;
    let id = excite(&r, program);
    run(&mut r, 2000);
    let ev = events(&r);
    assert_eq!(ended(&ev, id), Some(ProgramEnd::Window), "{ev:?}");
    let f = &r.engine.fingers()[0];
    assert_eq!(f.state(), FingerState::Idle);
    assert_eq!(f.stop_reaction(), Some(StopAction::Hold));
    let at = f.position_mm();
    assert!(
        (39.0..50.0).contains(&at),
        "stopped just past the 40 mm edge, at {at} mm"
    );
    assert_eq!(
        r.service.status().fingers[0].program_end,
        Some(ProgramEnd::Window)
    );
}

#[test]
fn going_too_fast_aborts_into_the_hold_with_the_reason() {
    let mut r = settled_at(35.0);
    let mut program = ValveProgram::relative(vec![pulse(-2.0, 1.0)]);
    program.max_speed_mm_s = 60.0;
    let id = excite(&r, program);
    run(&mut r, 1500);
    let ev = events(&r);
    assert_eq!(ended(&ev, id), Some(ProgramEnd::Speed), "{ev:?}");
    let f = &r.engine.fingers()[0];
    assert_eq!(f.state(), FingerState::Idle);
    assert_eq!(f.stop_reaction(), Some(StopAction::Hold));
    assert!(
        f.position_mm() > 10.0,
        "stopped well before the window's edge"
    );
}

#[test]
fn a_fault_aborts_the_program_with_the_faults_name() {
    let mut r = settled_at(35.0);
    let id = excite(&r, ValveProgram::relative(vec![pulse(0.0, 5.0)]));
    run(&mut r, 50);
    assert_eq!(r.engine.fingers()[0].state(), FingerState::OpenLoop);
    r.control
        .force_status(Some((0, FeedbackStatus::ENCODER_FAULT.bits())));
    run(&mut r, 20);
    let ev = events(&r);
    let end = ended(&ev, id);
    assert!(
        matches!(end, Some(ProgramEnd::Fault(FaultReason::SensorFault(_)))),
        "{end:?} {ev:?}"
    );
    assert!(matches!(
        r.engine.fingers()[0].state(),
        FingerState::Fault(_)
    ));
}

#[test]
fn an_estop_aborts_the_program_and_a_move_supersedes_one() {
    let mut r = settled_at(35.0);
    let id = excite(&r, ValveProgram::relative(vec![pulse(0.0, 5.0)]));
    run(&mut r, 20);
    r.service
        .submit(EngineCommand::Move {
            target: Target::One(f0()),
            position_mm: 30.0,
        })
        .unwrap();
    run(&mut r, 5);
    assert_eq!(ended(&events(&r), id), Some(ProgramEnd::Superseded));
    assert_eq!(r.engine.fingers()[0].state(), FingerState::Tracking);
    let id = excite(&r, ValveProgram::relative(vec![pulse(0.0, 5.0)]));
    run(&mut r, 20);
    r.service.submit(EngineCommand::EStop).unwrap();
    run(&mut r, 5);
    assert_eq!(
        ended(&events(&r), id),
        Some(ProgramEnd::Fault(FaultReason::EStop))
    );
}

#[test]
fn a_finger_that_cannot_start_refuses_and_the_program_comes_back() {
    let mut r = settled_at(35.0);
    // Outside its window: 35 mm is above window_max_mm.
    let mut program = ValveProgram::relative(vec![pulse(0.0, 0.1)]);
    program.window_max_mm = Some(30.0);
    let id = excite(&r, program);
    run(&mut r, 2);
    let ev = events(&r);
    assert!(
        ev.iter().any(|e| matches!(e, EngineEvent::Rejected { id: i, reason: RejectReason::OutsideWindow, .. } if *i == id)),
        "{ev:?}"
    );
    let mut back = 0;
    r.service.drain_handbacks(|h| {
        if let Handback::Refused(req) = h {
            assert!(matches!(req.command, EngineCommand::Excite { .. }));
            back += 1;
        }
    });
    assert_eq!(back, 1, "the refused program is freed off-RT");
    assert_eq!(r.engine.fingers()[0].state(), FingerState::Tracking);
    // In a fault.
    r.control
        .force_status(Some((0, FeedbackStatus::ADC_FAULT.bits())));
    run(&mut r, 5);
    r.control.force_status(None);
    let id = excite(&r, ValveProgram::relative(vec![pulse(0.0, 0.1)]));
    run(&mut r, 2);
    assert!(events(&r).iter().any(|e| matches!(e, EngineEvent::Rejected { id: i, reason: RejectReason::FingerFaulted, .. } if *i == id)));
}

#[test]
fn a_second_program_hands_the_first_back_and_ends_it_under_its_own_id() {
    let mut r = settled_at(35.0);
    let a = excite(&r, ValveProgram::relative(vec![pulse(0.0, 0.05)]));
    run(&mut r, 100);
    assert_eq!(ended(&events(&r), a), Some(ProgramEnd::Completed));
    let b = excite(&r, ValveProgram::relative(vec![pulse(0.0, 1.0)]));
    run(&mut r, 10);
    let c = excite(&r, ValveProgram::relative(vec![pulse(0.0, 0.02)]));
    run(&mut r, 50);
    let ev = events(&r);
    assert_eq!(ended(&ev, b), Some(ProgramEnd::Superseded));
    assert_eq!(ended(&ev, c), Some(ProgramEnd::Completed));
    let mut programs = 0;
    r.service.drain_handbacks(|h| {
        if matches!(h, Handback::Program(_)) {
            programs += 1;
        }
    });
    assert_eq!(programs, 2, "a and b came back when replaced");
}

#[test]
fn absolute_voltages_are_sent_as_given() {
    let mut r = settled_at(35.0);
    let mut program = ValveProgram::relative(vec![pulse(5.2, 0.01)]);
    program.relative_to = VoltageBase::Absolute;
    excite(&r, program);
    let mut samples = Vec::new();
    for _ in 0..5 {
        r.engine.run_cycle();
        r.service.drain_samples(&mut samples);
    }
    assert!(samples
        .iter()
        .filter(|s| s.fingers[0].state == FingerState::OpenLoop)
        .all(|s| (s.fingers[0].u_v - 5.2).abs() < 1e-9));
}
