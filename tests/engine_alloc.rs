//! The RT thread allocates (and frees) nothing across 60 000 cycles that include command bursts
//! and retunes (issue 5, "What must hold").
//!
//! The counting global allocator (tests/counting_alloc) counts `alloc`, `realloc` and `dealloc`
//! calls per thread; the RT thread reads its own counters right after the engine is built and
//! linked up (start-up allocates by design) and again after the last cycle. The RT thread runs the whole cycle: the engine, the real
//! serial encoder/decoder over a `link::memory` pair and the MCU emulator (tests/common). A
//! service thread meanwhile builds controllers and references (allocating, uncounted) and
//! submits them in bursts — moves, grip/release, step and sequence references, retunes of every
//! kind (bumpless and restarting), stats copies, e-stop and reset, open-loop valve programs
//! (`excite`: pulses, ramps and chirps played to the end, aborted by the speed guard, refused
//! outside their window, superseded), requests past their deadline
//! (refused `Expired`, their heap payloads handed back) and test-hook stalls beyond one per cycle
//! (refused) — and drains samples, events and hand-backs, as the daemon's non-RT side does.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use common::{rig, sim_config};
use tpgd::control::excite::{ProgramEnd, ProgramSegment, ValveProgram};
use tpgd::control::{
    BoundExitPolicy, Controller, ControllerKind, FractionalMethod, Reference, Segment, SegmentShape,
};
use tpgd::protocol::FingerId;
use tpgd::rt::channels::{EngineCommand, EngineEvent, Handback, RejectReason, SubmitError, Target};
use tpgd::rt::stats::RtStats;

mod counting_alloc;
use counting_alloc::{allocs, frees};

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

const CYCLES: u64 = 60_000;

fn seq_late() -> Reference {
    Reference::Sequence(vec![Segment {
        duration_s: 0.05,
        shape: SegmentShape::Hold { position_mm: 25.0 },
    }])
}

#[test]
fn sixty_thousand_cycles_with_bursts_and_retunes_allocate_nothing() {
    // Every stop reaction and supervision fault runs on the RT thread too: finger 0 holds after
    // the e-stops, finger 1's following-error window is so tight that its moves fault
    // `following_error` and it holds (until the next reset), finger 2 has a calibrated null.
    let mut cfg = sim_config().into_inner();
    cfg.finger[0].stop.e_stop = tpgd::finger::StopAction::Hold;
    cfg.finger[1].supervision.min_ferror_mm = 0.3;
    cfg.finger[1].supervision.ferror_timeout_ms = 20.0;
    cfg.finger[2].stop.null_v = Some(4.777);
    let cfg = cfg.check("test").unwrap();
    let mut r = rig(&cfg);
    let service = r.service.clone();
    let done = Arc::new(AtomicBool::new(false));
    let period_s = cfg.period_s();
    let params = cfg.finger[0].controller.clone();
    let hist_max = cfg.rt.histogram_max_us;

    // The RT side. The rig (engine, emulator, channels) was built on this test's main thread;
    // it moves to its own thread, which counts from its first cycle on.
    let rt_done = done.clone();
    let rt = std::thread::Builder::new()
        .name("tpgd-rt".into())
        .spawn(move || {
            // The counter works: one deliberate allocation and free are seen.
            let (a0, f0) = (allocs(), frees());
            drop(std::hint::black_box(Box::new(7u64)));
            assert_eq!((allocs() - a0, frees() - f0), (1, 1));
            let (a0, f0) = (allocs(), frees());
            for k in 0..CYCLES {
                r.engine.run_cycle();
                if k.is_multiple_of(50) {
                    // Let the service thread in (a syscall, no allocation).
                    std::thread::yield_now();
                }
            }
            let used = (allocs() - a0, frees() - f0);
            rt_done.store(true, Ordering::Release);
            (r, used)
        })
        .unwrap();

    // The service side: bursts of every kind of request while the loop runs.
    let mut submitted = 0u64;
    let mut retunes = 0u64;
    let mut events = Vec::new();
    let mut samples = Vec::new();
    let mut applied_retunes = 0u64;
    let mut expired = 0u64;
    let mut stalls_refused = 0u64;
    let mut stats_copies = 0u64;
    let mut following_errors = 0u64;
    let mut programs_ended = std::collections::BTreeMap::<&str, u64>::new();
    let mut programs_refused = 0u64;
    let mut burst = 0u64;
    let f = |i: u8| FingerId::new(i).unwrap();
    while !done.load(Ordering::Acquire) {
        burst += 1;
        let mut p = params.clone();
        p.fopid.kp *= 1.0 + 0.01 * (burst % 7) as f64;
        if burst.is_multiple_of(5) {
            p.fopid.method = FractionalMethod::Gl {
                memory: 500 + (burst % 3) as usize * 250,
            };
        }
        if burst.is_multiple_of(11) {
            p.kind = ControllerKind::Cppc;
        }
        if burst % 3 == 1 {
            // An envelope no pneumatic finger can follow (to 0.3 mm within ~20 ms of each move):
            // the error leaves the bound and the policy re-opens it, on the RT thread.
            p.kind = ControllerKind::Acrppc;
            p.ac_ppf.t0_s = 0.01;
            p.ac_ppf.rho_inf_mm = 0.3;
            p.bound_exit.policy = if burst.is_multiple_of(2) {
                BoundExitPolicy::Reinit
            } else {
                BoundExitPolicy::Widen
            };
        }
        let seq = Reference::Sequence(vec![
            Segment {
                duration_s: 0.05,
                shape: SegmentShape::Hold { position_mm: 20.0 },
            },
            Segment {
                duration_s: 0.05,
                shape: SegmentShape::Ramp {
                    from_mm: 20.0,
                    to_mm: 30.0,
                    ramp_s: 0.02,
                },
            },
        ]);
        let mut requests = vec![
            EngineCommand::Move {
                target: Target::All,
                position_mm: 15.0 + (burst % 10) as f64,
            },
            EngineCommand::grip(cfg.gripper.grip_mm),
            EngineCommand::SetReferences {
                references: [Some(seq.clone()), Some(seq.clone()), Some(seq)],
            },
            EngineCommand::SetReference {
                finger: f(1),
                reference: Reference::Step {
                    time_s: 0.0,
                    from_mm: 20.0,
                    to_mm: 30.0,
                },
            },
            EngineCommand::Retune {
                finger: f((burst % 3) as u8),
                controller: Box::new(Controller::new(&p, period_s).unwrap()),
            },
            EngineCommand::Hold {
                target: Target::One(f(2)),
            },
            EngineCommand::Stats {
                buffer: Box::new(RtStats::new(hist_max).unwrap()),
            },
            EngineCommand::release(cfg.gripper.release_mm),
        ];
        // Open-loop programs last, each on a finger that cannot be faulted then (finger 1 holds
        // in `following_error` until the next reset, so a program there would be refused for
        // that, however the bursts fall): a short one on finger 0 that completes, a long one on
        // finger 2 with a speed limit its pulse breaks, or one on finger 0 whose window the finger
        // is outside of (refused, the program handed back) beside a still one on finger 2 that
        // plays until the next burst's hold supersedes it.
        let short = || {
            ValveProgram::relative(vec![
                ProgramSegment::Hold {
                    v: 0.3,
                    duration_s: 0.001,
                },
                ProgramSegment::Ramp {
                    from_v: 0.0,
                    to_v: -0.2,
                    duration_s: 0.001,
                },
                ProgramSegment::Chirp {
                    centre_v: 0.0,
                    amplitude_v: 0.2,
                    f0_hz: 1.0,
                    f1_hz: 20.0,
                    duration_s: 0.001,
                },
            ])
        };
        let long =
            |v: f64| ValveProgram::relative(vec![ProgramSegment::Hold { v, duration_s: 5.0 }]);
        let programs: Vec<(u8, ValveProgram)> = match burst % 3 {
            0 => vec![(0, short())],
            1 => {
                let mut p = long(1.5);
                p.max_speed_mm_s = 20.0;
                vec![(2, p)]
            }
            _ => {
                let mut p = long(1.5);
                p.window_min_mm = Some(60.0);
                vec![(0, p), (2, long(0.0))]
            }
        };
        for (finger, program) in programs {
            requests.push(EngineCommand::Excite {
                finger: f(finger),
                program: Box::new(program),
            });
        }
        if burst.is_multiple_of(13) {
            requests.push(EngineCommand::EStop);
            requests.push(EngineCommand::Move {
                target: Target::All,
                position_mm: 10.0,
            });
            requests.push(EngineCommand::Reset {
                target: Target::All,
            });
            requests.push(EngineCommand::Hold {
                target: Target::All,
            });
        }
        // Past their deadline (0: long gone): refused, payloads (a sequence, a controller) back.
        let mut late = Vec::new();
        if burst.is_multiple_of(3) {
            late.push(EngineCommand::SetReferences {
                references: [Some(seq_late()), None, Some(seq_late())],
            });
            late.push(EngineCommand::Retune {
                finger: f(0),
                controller: Box::new(Controller::new(&p, period_s).unwrap()),
            });
            // Two 0 ms stalls in one burst: the second in a cycle is refused.
            requests.push(EngineCommand::DebugStall { ms: 0 });
            requests.push(EngineCommand::DebugStall { ms: 0 });
        }
        for cmd in late {
            let id = service.next_id();
            if service.submit_until(id, cmd, Some(0)).is_ok() {
                submitted += 1;
            }
        }
        for cmd in requests {
            let is_retune = matches!(cmd, EngineCommand::Retune { .. });
            match service.submit(cmd) {
                Ok(_) => {
                    submitted += 1;
                    retunes += u64::from(is_retune);
                }
                Err(SubmitError::Full { .. }) => break,
                Err(SubmitError::Stopped { .. }) => break,
            }
        }
        std::thread::sleep(std::time::Duration::from_micros(200));
        service.drain_samples(&mut samples);
        samples.clear();
        service.drain_handbacks(|h| {
            if matches!(h, Handback::Stats { .. }) {
                stats_copies += 1;
            }
        });
        service.drain_events(&mut events);
        applied_retunes += events
            .iter()
            .filter(|e| matches!(e, EngineEvent::Retuned { .. }))
            .count() as u64;
        for e in &events {
            match e {
                EngineEvent::Rejected {
                    reason: RejectReason::Expired,
                    ..
                } => expired += 1,
                EngineEvent::Rejected {
                    reason: RejectReason::StallAlreadyRan,
                    ..
                } => stalls_refused += 1,
                EngineEvent::Rejected {
                    reason: RejectReason::OutsideWindow,
                    ..
                } => programs_refused += 1,
                EngineEvent::ProgramEnded { end, .. } => {
                    let k = match end {
                        ProgramEnd::Fault(_) => "fault",
                        e => e.name(),
                    };
                    *programs_ended.entry(k).or_default() += 1;
                }
                _ => {}
            }
        }
        following_errors += events
            .iter()
            .filter(|e| {
                matches!(
                    e,
                    EngineEvent::FingerState {
                        to: tpgd::finger::FingerState::Fault(
                            tpgd::finger::FaultReason::FollowingError
                        ),
                        ..
                    }
                )
            })
            .count() as u64;
        events.clear();
    }
    let (r, (allocs, frees)) = rt.join().unwrap();
    service.drain_events(&mut events);
    applied_retunes += events
        .iter()
        .filter(|e| matches!(e, EngineEvent::Retuned { .. }))
        .count() as u64;
    let status = service.status();
    println!(
        "{CYCLES} cycles: {submitted} requests submitted ({retunes} retunes, {applied_retunes} \
         acknowledged), {} handled, {stats_copies} stats copies; allocations {allocs}, frees {frees}",
        status.drops.commands_handled
    );
    assert_eq!(r.engine.cycles(), CYCLES);
    assert!(
        status.drops.commands_handled >= 500,
        "the bursts must really reach the loop: {}",
        status.drops.commands_handled
    );
    assert!(applied_retunes >= 50, "retunes applied: {applied_retunes}");
    assert!(stats_copies >= 50, "stats copies: {stats_copies}");
    assert!(expired >= 50, "requests refused as expired: {expired}");
    println!("{expired} expired requests refused, {stalls_refused} extra stalls refused");
    assert!(
        following_errors >= 5,
        "finger 1 faulted following_error {following_errors} times"
    );
    assert!(
        status
            .fingers
            .iter()
            .any(|f| f.bound_exits > 0 && f.bound_reopens > 0),
        "the run must leave the bound and re-open it: {:?}",
        status.fingers.map(|f| (f.bound_exits, f.bound_reopens))
    );
    println!("programs ended {programs_ended:?}, {programs_refused} refused outside their window");
    for (end, at_least) in [("completed", 5), ("speed", 5), ("superseded", 5)] {
        assert!(
            programs_ended.get(end).copied().unwrap_or(0) >= at_least,
            "open-loop programs ended `{end}`: {programs_ended:?}"
        );
    }
    assert!(
        programs_refused >= 5,
        "programs refused: {programs_refused}"
    );
    assert_eq!(allocs, 0, "allocations on the RT thread");
    assert_eq!(frees, 0, "frees on the RT thread");
}

#[test]
fn enable_toggling_holds_and_the_valve_reasons_allocate_nothing() {
    // ENABLE follows the stop reactions (clear while every finger's stop hands its valve to the
    // MCU, set again by a move), the cascaded idle hold of finger 2, a forced VALVE_SAFE
    // (`valve_safe`), a missing valve supply (`valve_supply`) and shutdown with ENABLE clear, all
    // counted on this thread, which runs the whole cycle (engine, link, emulator).
    let mut cfg = sim_config().into_inner();
    cfg.finger[0].stop.idle = tpgd::finger::StopAction::SafeOutput;
    cfg.finger[1].stop.idle = tpgd::finger::StopAction::SafeOutput;
    let cfg = cfg.check("test").unwrap();
    let mut r = rig(&cfg);
    r.control.set_delay_commands(2);
    r.engine.run_cycles(100);
    let mut events = Vec::new();
    let mut samples = Vec::new();
    let mut drain = |r: &common::Rig| {
        r.service.drain_events(&mut events);
        r.service.drain_samples(&mut samples);
        r.service.drain_handbacks(drop);
        events.clear();
        samples.clear();
    };
    drain(&r);
    let mut used = (0u64, 0u64);
    let mut count = |r: &mut common::Rig, n: u64| {
        let (a0, f0) = (allocs(), frees());
        r.engine.run_cycles(n);
        used.0 += allocs() - a0;
        used.1 += frees() - f0;
    };
    for round in 0..3u8 {
        for cmd in [
            EngineCommand::Move {
                target: Target::All,
                position_mm: 20.0 + f64::from(round),
            },
            EngineCommand::EStop,
        ] {
            r.service.submit(cmd).unwrap();
            count(&mut r, 200);
            drain(&r);
        }
        r.service
            .submit(EngineCommand::Reset {
                target: Target::All,
            })
            .unwrap();
        count(&mut r, 200);
        drain(&r);
        r.control.force_status(Some((2, 0x04)));
        count(&mut r, 5);
        r.control.force_status(None);
        r.engine
            .link_mut()
            .core
            .set_valve_supply_missing(round % 2 == 0);
        count(&mut r, 20);
        r.engine.link_mut().core.set_valve_supply_missing(false);
        drain(&r);
        r.service
            .submit(EngineCommand::Reset {
                target: Target::All,
            })
            .unwrap();
        count(&mut r, 100);
        drain(&r);
    }
    let (a0, f0) = (allocs(), frees());
    r.engine.shutdown();
    used.0 += allocs() - a0;
    used.1 += frees() - f0;
    assert_eq!(used, (0, 0), "allocations, frees");
}

#[test]
fn homing_its_refusals_faults_and_a_lost_home_allocate_nothing() {
    // Homing on the RT side: the seek, the stop detection and the zero, the back-off hold, the
    // journal events, position commands refused while homing and before it (`homing.required`),
    // a hold aborting a homing, a homing that faults (no supply on finger 2), an MCU reboot that
    // clears `homed`; all counted on this thread, which runs the whole cycle.
    let mut cfg = sim_config().into_inner();
    for (i, f) in cfg.sim.fingers.iter_mut().enumerate() {
        f.calibration.encoder.zero_count = 4321 * (i as i32 + 1);
        f.initial_position_mm = 30.0;
    }
    cfg.sim.fingers[2].plant.gas.supply_gauge_kpa = 1.0;
    cfg.finger[0].homing.required = true;
    let cfg = cfg.check("test").unwrap();
    let mut r = rig(&cfg);
    r.engine.run_cycles(100);
    let mut events = Vec::new();
    let mut seen = Vec::new();
    let mut drain = |r: &common::Rig, seen: &mut Vec<String>| {
        r.service.drain_events(&mut events);
        for e in events.drain(..) {
            seen.push(format!("{e:?}"));
        }
        let mut samples = Vec::new();
        r.service.drain_samples(&mut samples);
        r.service.drain_handbacks(drop);
    };
    drain(&r, &mut seen);
    let mut used = (0u64, 0u64);
    let mut count = |r: &mut common::Rig, n: u64| {
        let (a0, f0) = (allocs(), frees());
        r.engine.run_cycles(n);
        used.0 += allocs() - a0;
        used.1 += frees() - f0;
    };
    let move_all = || EngineCommand::Move {
        target: Target::All,
        position_mm: 10.0,
    };
    for round in 0..2 {
        r.service.submit(move_all()).unwrap(); // refused: finger 0 not homed
        count(&mut r, 5);
        r.service
            .submit(EngineCommand::Home {
                target: Target::All,
            })
            .unwrap();
        count(&mut r, 10);
        r.service.submit(move_all()).unwrap(); // refused: homing
        for _ in 0..10 {
            count(&mut r, 1000);
            drain(&r, &mut seen);
        }
        assert!(
            r.engine.fingers()[0].homed() && r.engine.fingers()[1].homed(),
            "round {round}: {:?}",
            r.engine
                .fingers()
                .iter()
                .map(|f| f.state())
                .collect::<Vec<_>>()
        );
        r.service.submit(move_all()).unwrap(); // finger 2 faulted: skipped
        count(&mut r, 500);
        // Home finger 1 again and abort it with a hold.
        r.service
            .submit(EngineCommand::Home {
                target: Target::One(FingerId::ALL[1]),
            })
            .unwrap();
        count(&mut r, 100);
        r.service
            .submit(EngineCommand::Hold {
                target: Target::One(FingerId::ALL[1]),
            })
            .unwrap();
        count(&mut r, 100);
        r.service
            .submit(EngineCommand::Reset {
                target: Target::All,
            })
            .unwrap();
        count(&mut r, 100);
        drain(&r, &mut seen);
        if round == 0 {
            // The MCU reboots (built off the counted region): homed is lost.
            let core = tpgd::sim::mcu::McuCore::new(&cfg.sim).unwrap();
            r.engine.link_mut().core = core;
            count(&mut r, 50);
            drain(&r, &mut seen);
            assert!(!r.engine.fingers()[0].homed());
            // Its counts jumped (encoder_jump): reset before homing again.
            r.service
                .submit(EngineCommand::Reset {
                    target: Target::All,
                })
                .unwrap();
            count(&mut r, 100);
            drain(&r, &mut seen);
        }
    }
    let has = |what: &str| seen.iter().any(|e| e.contains(what));
    for what in [
        "NotHomed",
        "reason: Homing",
        "StopFound",
        "Done",
        "NoPressureRise",
        "McuRebooted",
    ] {
        assert!(has(what), "no {what} event: {seen:?}");
    }
    assert_eq!(used, (0, 0), "allocations, frees");
}
