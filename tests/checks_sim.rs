//! The sensor and valve checks (`tpgd::commission::checks`) on simulated fingers, offline: the
//! same experiment sequence `tpgctl check` runs through the daemon ([`run_finger_check`]),
//! played on a `SimFinger` driven by the daemon's own `Finger` (its hold between the open-loop
//! drives), on plants far from the default and with each wiring fault injected.
//!
//! `cargo test --test checks_sim -- --nocapture` prints, per plant, the null found against the
//! plant's reference null and the simulated time the check took (docs/operating.md "Checks").

use std::convert::Infallible;

use tpgd::calibration::CalibrationParams;
use tpgd::commission::checks::{
    drive_program, finish_program, run_finger_check, CheckParams, CheckRig, FingerCheck,
    FingerFacts, Motion, NullNext, NullSearch, Played,
};
use tpgd::control::record::SampleRecord;
use tpgd::finger::StopAction;
use tpgd::finger::{Finger, FingerConfig};
use tpgd::protocol::DacCode;
use tpgd::sim::{PlantParams, PortWiring, SensorParams, SimFinger};

/// A simulated finger under the daemon's finger logic. A drive bypasses the finger's output
/// (as the engine's open-loop state does) and guards the window; afterwards the finger's hold
/// restarts at the position where the drive ended.
struct SimRig {
    sim: SimFinger,
    finger: Finger,
    ticks: u64,
    next_code: DacCode,
}

impl SimRig {
    fn new(
        plant: &PlantParams,
        sensors: &SensorParams,
        sim_cal: &CalibrationParams,
        cfg: &FingerConfig,
        x0_mm: f64,
    ) -> Self {
        let mut sim = SimFinger::new(plant, sensors, sim_cal, 11).unwrap();
        sim.set_position_mm(x0_mm).unwrap();
        let finger = Finger::new(cfg, 1e-3).unwrap();
        let next_code = finger.safe_output_code();
        let mut rig = SimRig {
            sim,
            finger,
            ticks: 0,
            next_code,
        };
        // Power-up: the daemon's idle hold for a while, as before any check.
        for _ in 0..1000 {
            rig.tick();
        }
        rig
    }

    fn tick(&mut self) -> SampleRecord {
        let fb = self.sim.tick(self.next_code).fresh();
        let out = self.finger.step(Some(&fb));
        self.ticks += 1;
        self.next_code = out.valve_code;
        // The row of this period as the daemon records it: the setpoint the finger sent.
        SampleRecord::from_output(self.ticks, self.ticks as f64 * 1e-3, 0, &out)
    }
}

impl CheckRig for SimRig {
    type Error = Infallible;

    fn position_mm(&mut self, settle_s: f64) -> Result<f64, Infallible> {
        for _ in 0..(settle_s * 1e3) as usize {
            self.tick();
        }
        Ok(self.finger.position_mm())
    }

    fn drive(
        &mut self,
        v: f64,
        max_s: f64,
        travel_mm: f64,
        window: (f64, f64),
        park_v: f64,
    ) -> Result<Played, Infallible> {
        let program = drive_program(v, max_s, window, park_v);
        program.validate().unwrap();
        if self.finger.start_program(Box::new(program)).is_err() {
            return Ok(Played {
                rows: Vec::new(),
                end: None,
            });
        }
        // The park this supersedes ended: not this drive's end.
        self.finger.take_program_end();
        let x0 = self.finger.position_mm();
        let mut rows = Vec::new();
        let mut end = None;
        for _ in 0..(max_s * 1e3).round() as usize {
            let r = self.tick();
            end = self.finger.take_program_end();
            if end.is_some() {
                break;
            }
            rows.push(r);
            if (r.position_mm - x0).abs() >= travel_mm {
                break;
            }
        }
        if end.is_none() {
            // Park: the next drive supersedes this (as the daemon does on the next `excite`).
            let park = drive_program(park_v, 0.001, (-1e6, 1e6), park_v);
            if self.finger.start_program(Box::new(park)).is_err() {
                end = self.finger.take_program_end();
            } else {
                self.finger.take_program_end();
            }
        }
        Ok(Played { rows, end })
    }

    fn finish(&mut self) -> Result<(), Infallible> {
        if self
            .finger
            .start_program(Box::new(finish_program()))
            .is_ok()
        {
            // The park it supersedes ended; then the finish's own end.
            self.finger.take_program_end();
            while self.finger.take_program_end().is_none() {
                self.tick();
            }
        }
        Ok(())
    }

    fn now_s(&mut self) -> f64 {
        self.ticks as f64 * 1e-3
    }
}

/// The reference null of a plant: the setpoint at which a piston at rest mid-stroke drifts
/// least over 10 s (bisection on the drift's sign, as crates/tpg-sim/tests/null_voltage.rs).
fn reference_null_v(plant: &PlantParams) -> f64 {
    let drift = |v: f64| {
        let cal = CalibrationParams::default();
        let mut sim = SimFinger::new(plant, &SensorParams::default(), &cal, 7).unwrap();
        sim.set_rest_at_equilibrium(37.5, v).unwrap();
        let code = sim.calibration().dac_from_volts(v);
        for _ in 0..10_000 {
            sim.tick(code);
        }
        sim.plant().position_mm() - 37.5
    };
    let c = 5.0 + plant.valve.null_offset_v;
    let (mut lo, mut hi) = (c - 0.6, c + 0.4);
    for _ in 0..9 {
        let mid = 0.5 * (lo + hi);
        if drift(mid) > 0.0 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    0.5 * (lo + hi)
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    None,
    ValveReversed,
    SensorsSwapped,
    EncoderInverted,
    SupplyOff,
}

fn plants() -> Vec<(&'static str, PlantParams)> {
    let base = PlantParams::default();
    let with = |f: &dyn Fn(&mut PlantParams)| {
        let mut p = base.clone();
        f(&mut p);
        p
    };
    vec![
        ("default", base.clone()),
        ("supply 450", with(&|p| p.gas.supply_gauge_kpa = 450.0)),
        ("supply 700", with(&|p| p.gas.supply_gauge_kpa = 700.0)),
        (
            "friction x0.5",
            with(&|p| {
                p.piston.static_friction_n *= 0.5;
                p.piston.coulomb_friction_n *= 0.5;
                p.piston.viscous_n_s_m *= 0.5;
            }),
        ),
        (
            "friction x2",
            with(&|p| {
                p.piston.static_friction_n *= 2.0;
                p.piston.coulomb_friction_n *= 2.0;
                p.piston.viscous_n_s_m *= 2.0;
            }),
        ),
        ("mass x2", with(&|p| p.piston.moving_mass_kg *= 2.0)),
        ("load +40 N", with(&|p| p.load.external_push_n = 40.0)),
        ("load -40 N", with(&|p| p.load.external_push_n = -40.0)),
        ("null +0.3 V", with(&|p| p.valve.null_offset_v = 0.3)),
        ("null -0.3 V", with(&|p| p.valve.null_offset_v = -0.3)),
        (
            "450 kPa, friction x2, load +40 N, null -0.3 V",
            with(&|p| {
                p.gas.supply_gauge_kpa = 450.0;
                p.piston.static_friction_n *= 2.0;
                p.piston.coulomb_friction_n *= 2.0;
                p.piston.viscous_n_s_m *= 2.0;
                p.load.external_push_n = 40.0;
                p.valve.null_offset_v = -0.3;
            }),
        ),
    ]
}

fn check(plant: &PlantParams, fault: Fault) -> (FingerCheck, SimRig) {
    let mut plant = plant.clone();
    let mut sensors = SensorParams::default();
    let mut sim_cal = CalibrationParams::default();
    match fault {
        Fault::None => {}
        Fault::ValveReversed => plant.valve.wiring = PortWiring::Port2ToCap,
        Fault::SensorsSwapped => sensors.swap_pressure_channels = true,
        Fault::EncoderInverted => {
            sim_cal.encoder.invert = true;
            // Counts fall as the joint turns: put the mid-stroke start inside the soft limits.
            sim_cal.encoder.zero_count = 500;
        }
        Fault::SupplyOff => plant.gas.supply_gauge_kpa = 0.0,
    }
    // The idle stop reaction is the open-loop output: a wiring fault turns the hold's loops
    // into positive feedback that would run the finger into an end stop before the check
    // (docs/operating.md "Checks"). The programs still end in the hold.
    let mut cfg = FingerConfig::default();
    cfg.stop.idle = StopAction::SafeOutput;
    let mut rig = SimRig::new(&plant, &sensors, &sim_cal, &cfg, 37.5);
    let params = CheckParams {
        supply_kpa: 600.0,
        ..CheckParams::default()
    };
    let facts = FingerFacts::from_config(0, &cfg);
    let result = run_finger_check(&mut rig, &facts, &params).unwrap();
    (result, rig)
}

#[test]
fn each_fault_is_named_and_a_healthy_finger_passes_on_plants_far_from_the_default() {
    let expect = |f: Fault| -> Vec<&'static str> {
        match f {
            Fault::None => vec![],
            Fault::ValveReversed => vec!["reversed_valve_sign"],
            Fault::SensorsSwapped => vec!["swapped_sensors"],
            Fault::EncoderInverted => vec!["encoder_reversed"],
            Fault::SupplyOff => vec!["no_supply"],
        }
    };
    let mut failures = Vec::new();
    for (name, plant) in plants() {
        for fault in [
            Fault::None,
            Fault::ValveReversed,
            Fault::SensorsSwapped,
            Fault::EncoderInverted,
            Fault::SupplyOff,
        ] {
            let (r, _) = check(&plant, fault);
            let got: Vec<&str> = r.problems.iter().map(|p| p.name()).collect();
            let s = r.drives.as_ref().and_then(|d| d.signs);
            println!(
                "{name:>45} {fault:?}: {got:?} forces {:?} ({:.1} s)",
                s.map(|s| (
                    s.as_wired_kpa.round(),
                    s.swapped_kpa.round(),
                    s.friction2_kpa.round()
                )),
                r.elapsed_s
            );
            if got != expect(fault) {
                failures.push(format!("{name} {fault:?}: {got:?}\n{r}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

#[test]
fn the_null_found_is_near_the_plants_reference_null() {
    // Where the still band is narrow (< 0.1 V) its middle is the null within 0.03 V; where it is
    // wide (twice the friction, a valve overlap) the reference lies inside the band: every
    // setpoint in it holds the finger still for a probe's 2 s (docs/operating.md "Checks").
    let mut worst_narrow: f64 = 0.0;
    let mut failures = Vec::new();
    for (name, plant) in plants() {
        let (r, _) = check(&plant, Fault::None);
        let n = r.null.unwrap_or_else(|| panic!("{name}: {r}"));
        let reference = reference_null_v(&plant);
        let spool = 5.0 + plant.valve.null_offset_v;
        println!(
            "{name:>45}: null {:.3} V (band {:.3}..{:.3}, {} probes), reference {reference:.3} V, \
             spool centre {spool:.3} V, check {:.1} s",
            n.null_v, n.band_lo_v, n.band_hi_v, n.probes, r.elapsed_s
        );
        if !(n.band_lo_v - 0.01..=n.band_hi_v + 0.01).contains(&reference) {
            failures.push(format!("{name}: reference {reference} outside {n:?}"));
        }
        if n.band_hi_v - n.band_lo_v < 0.1 {
            worst_narrow = worst_narrow.max((n.null_v - reference).abs());
        }
    }
    println!("worst |null − reference| with a narrow band = {worst_narrow:.3} V");
    assert!(worst_narrow <= 0.03, "{worst_narrow}");
    assert!(failures.is_empty(), "{failures:?}");
}

#[test]
fn the_bisection_halves_towards_the_sign_change_and_splits_a_still_band() {
    // A plant model: moves down below 4.80 V, up above 4.86 V, still between.
    let truth = |v: f64| {
        if v < 4.80 {
            Motion::Down
        } else if v > 4.86 {
            Motion::Up
        } else {
            Motion::Still
        }
    };
    let mut s = NullSearch::new(5.0, 0.7, 0.005, 40);
    let mut probes = Vec::new();
    let n = loop {
        match s.next() {
            NullNext::Probe(v) => {
                probes.push(v);
                s.observe(v, truth(v));
            }
            NullNext::Found(n) => break n,
            NullNext::Failed(why) => panic!("{why}: {probes:?}"),
        }
    };
    assert_eq!(probes[..2], [4.3, 5.7], "the ends first");
    assert!(
        (n.band_lo_v - 4.80).abs() < 0.005 && (n.band_hi_v - 4.86).abs() < 0.005,
        "{n:?}"
    );
    assert!((n.null_v - 4.83).abs() < 0.005, "{n:?}");
    // Without a still band it converges on the sign change.
    let mut s = NullSearch::new(5.0, 0.7, 0.005, 40).with_ends(Motion::Down, Motion::Up);
    let n = loop {
        match s.next() {
            NullNext::Probe(v) => s.observe(v, if v < 4.777 { Motion::Down } else { Motion::Up }),
            NullNext::Found(n) => break n,
            NullNext::Failed(why) => panic!("{why}"),
        }
    };
    assert!((n.null_v - 4.777).abs() < 0.005 && n.probes <= 9, "{n:?}");
    // Ends that do not reverse, or do not move: a named failure, no probe wasted.
    let s = NullSearch::new(5.0, 0.7, 0.005, 40).with_ends(Motion::Up, Motion::Up);
    assert!(matches!(s.next(), NullNext::Failed(_)));
    let s = NullSearch::new(5.0, 0.7, 0.005, 40).with_ends(Motion::Still, Motion::Up);
    assert!(matches!(s.next(), NullNext::Failed(_)));
    // A budget that runs out fails instead of looping.
    let mut s = NullSearch::new(5.0, 0.7, 1e-9, 5).with_ends(Motion::Down, Motion::Up);
    let mut steps = 0;
    while let NullNext::Probe(v) = s.next() {
        s.observe(v, if v < 4.777 { Motion::Down } else { Motion::Up });
        steps += 1;
    }
    assert_eq!(steps, 5);
    assert!(matches!(s.next(), NullNext::Failed(_)));
}
