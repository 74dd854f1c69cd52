//! Homing through the engine on the in-thread emulator (tests/common) and a manual clock: the
//! simulated encoder starts at an arbitrary count (`[[sim.fingers]] calibration.encoder.zero_count`),
//! the daemon's calibration does not know it, and `Home` must find the retracted stop, set the
//! zero so that the stop reads `home_mm`, back off and hold — on the default plant and on plants
//! far from it (supply 450 / 700 kPa, friction ×0.5 / ×2, moving mass ×2, load ±40 N). Also: no
//! supply and a reversed valve sign fail with their named faults and the fingers stop; position
//! commands are refused before homing when `homing.required`; an MCU reboot clears `homed`.
//!
//! `cargo test --test homing_engine -- --nocapture` prints the homing time of every plant.

mod common;

use common::{rig, Rig};
use tpgd::config::{CheckedConfig, Config, LinkSection, SimLinkConfig};
use tpgd::control::homing::{HomingEvent, HomingPhase, HomingStatus};
use tpgd::finger::{FaultReason, FingerState, StopAction};
use tpgd::protocol::FINGERS;
use tpgd::rt::channels::{EngineCommand, EngineEvent, HomeLostReason, RejectReason, Target};
use tpgd::sim::mcu::McuCore;

/// The embedded default with the simulator, the sim's encoders at arbitrary zeros and the
/// pistons at `start_mm`.
fn config(start_mm: [f64; FINGERS], edit: impl FnOnce(&mut Config)) -> CheckedConfig {
    let mut c = Config::embedded().unwrap();
    c.link = LinkSection::Sim(SimLinkConfig::default());
    for (i, f) in c.sim.fingers.iter_mut().enumerate() {
        f.calibration.encoder.zero_count = [12_345, -7_000, 3_000][i];
        f.initial_position_mm = start_mm[i];
    }
    edit(&mut c);
    c.check("test").unwrap()
}

fn events(r: &Rig) -> Vec<EngineEvent> {
    let mut v = Vec::new();
    r.service.drain_events(&mut v);
    let mut s = Vec::new();
    r.service.drain_samples(&mut s);
    r.service.drain_handbacks(drop);
    v
}

fn true_mm(r: &Rig, i: usize) -> f64 {
    r.engine.link().core.fingers()[i].plant().position_mm()
}

/// Runs until no finger is homing (at most `max_cycles`); returns the events and the cycles run.
fn home(r: &mut Rig, target: Target, max_cycles: u64) -> (Vec<EngineEvent>, u64) {
    r.service.submit(EngineCommand::Home { target }).unwrap();
    let mut evs = Vec::new();
    for k in 1..=max_cycles {
        r.engine.run_cycle();
        evs.extend(events(r));
        if k > 2
            && r.engine
                .fingers()
                .iter()
                .all(|f| f.state() != FingerState::Homing)
        {
            return (evs, k);
        }
    }
    (evs, max_cycles)
}

/// Homes a gripper, checks every finger read its true position to within one count and ended
/// backed off and still; returns the homing time per finger, ms.
fn homes_and_reads_true(cfg: &CheckedConfig, what: &str) -> [u64; FINGERS] {
    let mut r = rig(cfg);
    r.engine.run_cycles(50);
    events(&r);
    for i in 0..FINGERS {
        let read = r.engine.fingers()[i].position_mm();
        assert!(
            (read - true_mm(&r, i)).abs() > 10.0,
            "{what}: finger {i} must not read its true position before homing ({read} mm)"
        );
        assert_eq!(
            r.engine.fingers()[i].homing_status(),
            HomingStatus::NotHomed
        );
    }
    let (evs, _) = home(&mut r, Target::All, 20_000);
    let mut started = [None; FINGERS];
    let mut done = [None; FINGERS];
    let mut stop = [None; FINGERS];
    for e in &evs {
        if let EngineEvent::Homing {
            finger,
            cycle,
            event,
        } = e
        {
            let i = finger.index();
            match event {
                HomingEvent::Started => started[i] = Some(*cycle),
                HomingEvent::Done { .. } => done[i] = Some(*cycle),
                HomingEvent::StopFound { home_mm, .. } => {
                    assert_eq!(*home_mm, 0.0);
                    stop[i] = Some(*cycle);
                }
                HomingEvent::Failed(f) => panic!("{what}: finger {i} failed: {f:?}"),
            }
        }
    }
    let period_ms = cfg.rt.period_us / 1000;
    let times = std::array::from_fn(|i| {
        let f = &r.engine.fingers()[i];
        assert_eq!(f.state(), FingerState::Idle, "{what}: finger {i}");
        assert_eq!(f.homing_status(), HomingStatus::Homed, "{what}: finger {i}");
        assert_eq!(f.stop_reaction(), Some(StopAction::Hold));
        (done[i].expect("done") - started[i].expect("started")) * period_ms
    });
    // Still for a second at the back-off, reading its true position to within one count.
    let before: [f64; FINGERS] = std::array::from_fn(|i| true_mm(&r, i));
    for _ in 0..1000 {
        r.engine.run_cycle();
        events(&r);
    }
    for i in 0..FINGERS {
        let f = &r.engine.fingers()[i];
        let count_mm = f.calibration().mm_per_count_at(2.0);
        let (read, truth) = (f.position_mm(), true_mm(&r, i));
        // What the finger reads at the true stop (the sim's count at 0 mm).
        let sim_cal = tpgd::calibration::Calibration::new(&cfg.sim.fingers[i].calibration).unwrap();
        let at_stop = f.calibration().mm_from_counts(sim_cal.counts_from_mm(0.0));
        println!(
            "{what}: finger {i} homed in {} ms (stop found after {} ms); the stop reads \
             {at_stop:.3} mm; holds at {read:.3} mm, truly {truth:.3} mm",
            times[i],
            (stop[i].unwrap() - started[i].unwrap()) * period_ms
        );
        assert!(
            at_stop.abs() <= count_mm + 1e-9,
            "{what}: finger {i}: the true stop reads {at_stop} mm, not 0 ± one count ({count_mm} mm)"
        );
        assert!(
            (read - truth).abs() <= 1.5 * count_mm + 1e-9,
            "{what}: finger {i} reads {read} mm, truly {truth} mm (one count is {count_mm} mm: \
             the zero's count and the reading's quantisation)"
        );
        // The back-off ends within its tolerance of 2 mm as read; the truth within the reading's
        // error of that.
        assert!(
            (read - 2.0).abs() <= 0.2 + count_mm + 1e-9,
            "{what}: finger {i} backed off to {read} mm, not 2 ± 0.2 mm (± the count it may slip)"
        );
        assert!(
            truth > 0.5,
            "{what}: finger {i} still at the stop ({truth} mm)"
        );
        // The hold hunts by a count or two under stick-slip (docs/operating.md "The hold"):
        // still means within three counts.
        assert!(
            (truth - before[i]).abs() <= 3.0 * count_mm,
            "{what}: finger {i} moved {} mm in the second after homing",
            truth - before[i]
        );
    }
    times
}

#[test]
fn homing_sets_the_zero_at_the_stop_whatever_the_encoder_started_at() {
    let cfg = config([40.0, 0.0, 70.0], |_| {});
    let t = homes_and_reads_true(&cfg, "default plant");
    assert!(t.iter().all(|&ms| ms < 10_000), "{t:?}");
}

#[test]
fn homing_finds_the_stop_on_plants_far_from_the_default() {
    type Edit = fn(&mut tpgd::sim::plant::PlantParams);
    let plants: [(&str, Edit); 6] = [
        ("supply 450 kPa, friction x2, load +40 N", |p| {
            p.gas.supply_gauge_kpa = 450.0;
            p.piston.static_friction_n *= 2.0;
            p.piston.coulomb_friction_n *= 2.0;
            p.piston.viscous_n_s_m *= 2.0;
            p.load.external_push_n = 40.0;
        }),
        ("supply 700 kPa, friction x0.5, mass x2, load -40 N", |p| {
            p.gas.supply_gauge_kpa = 700.0;
            p.piston.static_friction_n *= 0.5;
            p.piston.coulomb_friction_n *= 0.5;
            p.piston.viscous_n_s_m *= 0.5;
            p.piston.moving_mass_kg *= 2.0;
            p.load.external_push_n = -40.0;
        }),
        ("supply 450 kPa, mass x2, load -40 N", |p| {
            p.gas.supply_gauge_kpa = 450.0;
            p.piston.moving_mass_kg *= 2.0;
            p.load.external_push_n = -40.0;
        }),
        ("supply 700 kPa, friction x2, load +40 N", |p| {
            p.gas.supply_gauge_kpa = 700.0;
            p.piston.static_friction_n *= 2.0;
            p.piston.coulomb_friction_n *= 2.0;
            p.piston.viscous_n_s_m *= 2.0;
            p.load.external_push_n = 40.0;
        }),
        ("supply 450 kPa, friction x0.5, mass x2, load +40 N", |p| {
            p.gas.supply_gauge_kpa = 450.0;
            p.piston.static_friction_n *= 0.5;
            p.piston.coulomb_friction_n *= 0.5;
            p.piston.viscous_n_s_m *= 0.5;
            p.piston.moving_mass_kg *= 2.0;
            p.load.external_push_n = 40.0;
        }),
        ("valve null +0.3 V, friction x2, mass x2, load -40 N", |p| {
            p.valve.null_offset_v = 0.3;
            p.piston.static_friction_n *= 2.0;
            p.piston.coulomb_friction_n *= 2.0;
            p.piston.viscous_n_s_m *= 2.0;
            p.piston.moving_mass_kg *= 2.0;
            p.load.external_push_n = -40.0;
        }),
    ];
    let mut worst = 0;
    for chunk in plants.chunks(FINGERS) {
        let cfg = config([70.0, 35.0, 55.0], |c| {
            for (f, (_, edit)) in c.sim.fingers.iter_mut().zip(chunk) {
                edit(&mut f.plant);
            }
        });
        let names: Vec<&str> = chunk.iter().map(|(n, _)| *n).collect();
        let t = homes_and_reads_true(&cfg, &names.join(" | "));
        worst = worst.max(*t.iter().max().unwrap());
    }
    println!("slowest homing on the far plants: {worst} ms");
}

#[test]
/// (The simulator refuses a supply of 0: 1 kPa gauge is none for the finger.)
fn no_supply_is_named_and_the_finger_holds_where_it_stopped() {
    let cfg = config([30.0, 30.0, 30.0], |c| {
        c.sim.fingers[1].plant.gas.supply_gauge_kpa = 1.0
    });
    let mut r = rig(&cfg);
    r.engine.run_cycles(50);
    let (evs, _) = home(
        &mut r,
        Target::One(tpgd::protocol::FingerId::ALL[1]),
        20_000,
    );
    let f = &r.engine.fingers()[1];
    assert_eq!(
        f.state(),
        FingerState::Fault(FaultReason::HomingNoPressureRise)
    );
    assert_eq!(f.stop_reaction(), Some(StopAction::Hold));
    assert_eq!(f.homing_status(), HomingStatus::NotHomed);
    assert!(evs.iter().any(|e| matches!(
        e,
        EngineEvent::Homing {
            event: HomingEvent::Failed(tpgd::control::homing::HomingFault::NoPressureRise),
            ..
        }
    )));
    // The other fingers were not addressed: idle, not homed, not moved.
    for i in [0, 2] {
        assert_eq!(r.engine.fingers()[i].state(), FingerState::Idle);
        assert!((true_mm(&r, i) - 30.0).abs() < 0.5, "finger {i}");
    }
    let x = true_mm(&r, 1);
    r.engine.run_cycles(1000);
    assert!((true_mm(&r, 1) - x).abs() < 0.2, "finger 1 held");
}

#[test]
fn a_reversed_valve_sign_is_caught_before_the_zero_is_set_at_the_wrong_end() {
    let cfg = config([20.0, 20.0, 20.0], |c| c.finger[2].valve_sign = -1);
    let mut r = rig(&cfg);
    r.engine.run_cycles(50);
    let (_, cycles) = home(
        &mut r,
        Target::One(tpgd::protocol::FingerId::ALL[2]),
        20_000,
    );
    let f = &r.engine.fingers()[2];
    assert_eq!(
        f.state(),
        FingerState::Fault(FaultReason::HomingWrongDirection)
    );
    // Not trusted: the open-loop output, no hold with the wrong sign.
    assert_eq!(f.stop_reaction(), Some(StopAction::SafeOutput));
    assert_eq!(f.homing_status(), HomingStatus::NotHomed);
    let x = true_mm(&r, 2);
    assert!(
        x > 23.0 && x < 35.0,
        "stopped soon after 3 mm the wrong way: {x} mm"
    );
    println!("wrong direction caught after {cycles} cycles at {x:.2} mm");
}

#[test]
fn position_commands_wait_for_homing_when_it_is_required() {
    let cfg = config([30.0, 30.0, 30.0], |c| {
        for f in &mut c.finger {
            f.homing.required = true;
        }
    });
    let mut r = rig(&cfg);
    r.engine.run_cycles(50);
    events(&r);
    let refused = |r: &mut Rig, cmd: EngineCommand| -> Option<RejectReason> {
        let id = r.service.submit(cmd).unwrap();
        r.engine.run_cycle();
        events(r).into_iter().find_map(|e| match e {
            EngineEvent::Rejected { id: i, reason, .. } if i == id => Some(reason),
            _ => None,
        })
    };
    let move_all = || EngineCommand::Move {
        target: Target::All,
        position_mm: 10.0,
    };
    assert_eq!(refused(&mut r, move_all()), Some(RejectReason::NotHomed));
    assert_eq!(
        refused(&mut r, EngineCommand::grip([40.0; FINGERS])),
        Some(RejectReason::NotHomed)
    );
    // Homing: moves are refused as homing, the status says which phase.
    r.service
        .submit(EngineCommand::Home {
            target: Target::All,
        })
        .unwrap();
    r.engine.run_cycles(5);
    let st = r.service.status();
    for f in &st.fingers {
        assert_eq!(f.state, FingerState::Homing);
        assert_eq!(f.homing, HomingStatus::Homing(HomingPhase::Seek));
        assert!(f.homing_required);
    }
    assert_eq!(refused(&mut r, move_all()), Some(RejectReason::Homing));
    for _ in 0..20_000 {
        r.engine.run_cycle();
        events(&r);
        if r.service
            .status()
            .fingers
            .iter()
            .all(|f| f.homing == HomingStatus::Homed)
        {
            break;
        }
    }
    assert!(r
        .service
        .status()
        .fingers
        .iter()
        .all(|f| f.homing == HomingStatus::Homed && f.state == FingerState::Idle));
    assert_eq!(refused(&mut r, move_all()), None, "accepted once homed");
    r.engine.run_cycles(2000);
    for i in 0..FINGERS {
        assert!(
            (true_mm(&r, i) - 10.0).abs() < 1.0,
            "finger {i}: {}",
            true_mm(&r, i)
        );
    }
}

#[test]
fn an_mcu_reboot_clears_homed() {
    let cfg = config([30.0, 30.0, 30.0], |_| {});
    let mut r = rig(&cfg);
    r.engine.run_cycles(50);
    home(&mut r, Target::All, 20_000);
    r.engine.run_cycles(200);
    assert!(r.engine.fingers().iter().all(|f| f.homed()));
    events(&r);
    // The MCU powers up again: uptime from 0, its counts from its zero.
    let mut core = McuCore::new(&cfg.sim).unwrap();
    for f in core.fingers_mut() {
        f.set_position_mm(2.0).unwrap();
    }
    r.engine.link_mut().core = core;
    let mut evs = Vec::new();
    for _ in 0..20 {
        r.engine.run_cycle();
        evs.extend(events(&r));
    }
    assert!(
        evs.iter().any(|e| matches!(
            e,
            EngineEvent::HomeLost {
                reason: HomeLostReason::McuRebooted,
                ..
            }
        )),
        "{evs:?}"
    );
    for f in r.service.status().fingers {
        assert_eq!(f.homing, HomingStatus::NotHomed);
    }
}
