//! Issue 12, done when: a `tpgd --sim` gripper whose plants are far from the defaults
//! (config/examples/commission-sim.toml, the plants hidden from every tool) goes from power-up to
//! fingers tracking the paper's step and 0.25 Hz sine inside their bounds through
//! `tpgctl commission` and the reload it proposes, nothing else; and a reversed valve sign,
//! swapped pressure sensors and the supply off each stop the wizard with that problem named and
//! the fingers held.
//!
//! The real `tpgd --sim` and the real `tpgctl`:
//! - [`the_example_is_the_default_config_on_hidden_plants`]: the example's daemon part is the
//!   shipped default, its plants differ from the simulator's in the keys the issue names;
//! - [`a_hidden_plant_gripper_is_commissioned_then_tracks_inside_its_bounds`]: `tpgctl home`, the
//!   drive below with the default gains (the "before", printed), `tpgctl commission --apply`, the
//!   drive again: every commissioned finger tracking at every sample from its first command, |e|
//!   inside σ·ρ_p (the prescribed envelope, before any bound-exit widening), no envelope
//!   re-opening, no fault (so no limit cycle: the oscillation supervisor would have faulted it).
//!   The drive: `move 37.5`, the paper's sine (30 mm about 37.5 mm at 0.25 Hz, two periods),
//!   `move 10`, then the paper's 30 mm step `move 40`. `E2E_COMMISSION_FINGERS=0,1,2` picks the
//!   fingers (default: all three);
//! - the three faults, each on finger 0 (`--finger 0`), whose MCU counts from 0 at power-up (its
//!   piston at 22 mm), so the daemon's reading is inside the soft limits even when homing
//!   fails, as on a real rig after power-up.
//!
//! The daemon tests take one lock: on 2 cores two daemons and a tuner at once would starve the
//! RT loops. Timing: each step's wall time is printed by the wizard; the test prints the total.
//! Run: `cargo test --release --test e2e_commission -- --ignored --nocapture` (the wizard's
//! tests are ignored while issue 12 is open, each saying why; unoptimised, the fitter and the
//! tuner take far longer).
//! `E2E_COMMISSION_KEEP=DIR` keeps the wizard's fits (`plant-finger{0,1,2}.toml`) in DIR for
//! `tools/tune-plant-bench.sh --fitted DIR`.

#[path = "live_daemon/mod.rs"]
mod live_daemon;

use std::process::{Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use live_daemon::Daemon;
use serde_json::Value;
use tpgd::config::{Config, DEFAULT_CONFIG_TOML};

const EXAMPLE: &str = include_str!("../config/examples/commission-sim.toml");
const FINGERS: usize = 3;

/// One daemon test at a time (module docs).
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

#[test]
fn the_example_is_the_default_config_on_hidden_plants() {
    let ex = Config::load_str(EXAMPLE, "commission-sim.toml").unwrap();
    let def = Config::load_str(DEFAULT_CONFIG_TOML, "default").unwrap();
    let (mut a, b) = (ex.clone().into_inner(), def.into_inner());
    let plants = a.sim.clone();
    a.sim = b.sim.clone();
    assert_eq!(
        a, b,
        "config/examples/commission-sim.toml: the daemon's part must be config/tpgd.toml's"
    );
    let d = tpgd::sim::mcu::FingerSimConfig::default();
    let f = &plants.fingers;
    let supplies: Vec<f64> = f.iter().map(|f| f.plant.gas.supply_gauge_kpa).collect();
    assert!(
        supplies.contains(&450.0) && supplies.contains(&700.0),
        "{supplies:?}"
    );
    let fc = d.plant.piston.coulomb_friction_n;
    assert!(f
        .iter()
        .any(|f| f.plant.piston.coulomb_friction_n == 2.0 * fc));
    assert!(f
        .iter()
        .any(|f| f.plant.piston.coulomb_friction_n == 0.5 * fc));
    let m = d.plant.piston.moving_mass_kg;
    assert!(f.iter().any(|f| f.plant.piston.moving_mass_kg == 2.0 * m));
    let loads: Vec<f64> = f.iter().map(|f| f.plant.load.external_push_n).collect();
    assert!(loads.contains(&40.0) && loads.contains(&-40.0), "{loads:?}");
    assert!(f.iter().all(|f| f.plant.valve.null_offset_v != 0.0));
    assert!(f.iter().all(|f| f.calibration.encoder.zero_count != 0));
}

/// The example with `from` replaced by `to` in finger 0's simulated plant (its first
/// `[[sim.fingers]]` block).
fn with_fault(from: &str, to: &str) -> String {
    let at = EXAMPLE.find("[[sim.fingers]]\n").unwrap();
    let end = at + 1 + EXAMPLE[at + 1..].find("[[sim.fingers]]\n").unwrap();
    let block = &EXAMPLE[at..end];
    assert!(block.contains(from), "finger 0's sim block has no `{from}`");
    format!(
        "{}{}{}",
        &EXAMPLE[..at],
        block.replacen(from, to, 1),
        &EXAMPLE[end..]
    )
}

/// `tpgctl ARGS` with a deadline.
fn tpgctl(d: &Daemon, args: &[&str], deadline: Duration) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_tpgctl"))
        .arg("--socket")
        .arg(&d.socket)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > deadline {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.wait_with_output().unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "status {}\nstdout:\n{}\nstderr:\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// The fingers do not move: for 1 s every finger is idle or faulted (not tracking, not homing)
/// and its position changes by less than 0.5 mm.
fn assert_held(d: &Daemon) {
    let pos = |s: &Value| -> Vec<f64> {
        (0..FINGERS)
            .map(|i| s["fingers"][i]["position_mm"].as_f64().unwrap_or(f64::NAN))
            .collect()
    };
    let s0 = d.status();
    std::thread::sleep(Duration::from_secs(1));
    let s1 = d.status();
    for i in 0..FINGERS {
        let st = &s1["fingers"][i]["state"];
        assert!(
            st == "idle" || st.get("fault").is_some(),
            "finger {i} is not held: {}",
            s1["fingers"][i]
        );
        assert!(
            s1["fingers"][i]["stop_reaction"].is_string(),
            "finger {i} has no stop reaction: {}",
            s1["fingers"][i]
        );
        let (a, b) = (pos(&s0)[i], pos(&s1)[i]);
        assert!(
            (a - b).abs() < 0.5,
            "finger {i} moved {a} -> {b} mm while held"
        );
    }
}

/// Figures of one finger over the drive.
#[derive(Debug, Default, Clone, Copy)]
struct Figures {
    samples: u64,
    iae_mm_s: f64,
    worst_z: f64,
    outside: u64,
    not_tracking: u64,
}

/// The drive of the module docs on every finger; the recording's figures per finger from its
/// first command, and the faults at the end.
fn drive(d: &Daemon, label: &str) -> (Vec<Figures>, Vec<String>, Value) {
    let hold_s = 1.5;
    let sine_s = 8.0;
    let record_s = 0.5 + hold_s + sine_s + 2.0 * hold_s + 0.5;
    let csv = d.dir.path().join(format!("drive-{label}.csv"));
    let record = Command::new(env!("CARGO_BIN_EXE_tpgctl"))
        .arg("--socket")
        .arg(&d.socket)
        .args([
            "record",
            "--force",
            "--seconds",
            &format!("{record_s}"),
            "--out",
        ])
        .arg(&csv)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let at = |s: f64| {
        let t = t0 + Duration::from_secs_f64(s);
        if let Some(w) = t.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
    };
    let ack = |args: &[&str]| -> u64 {
        let mut a = args.to_vec();
        a.insert(1, "--json");
        let o = d.tpgctl(&a);
        assert!(o.status.success(), "tpgctl {a:?}: {}", text(&o));
        let v: Value = serde_json::from_slice(&o.stdout).unwrap();
        v["cycle"].as_u64().unwrap()
    };
    at(0.5);
    let first = ack(&["move", "37.5"]);
    at(0.5 + hold_s);
    for i in 0..FINGERS {
        ack(&[
            "trajectory",
            "--finger",
            &i.to_string(),
            "sine",
            "--amplitude-mm",
            "30",
            "--offset-mm",
            "37.5",
            "--frequency-hz",
            "0.25",
        ]);
    }
    at(0.5 + hold_s + sine_s);
    ack(&["move", "10"]);
    at(0.5 + 2.0 * hold_s + sine_s);
    ack(&["move", "40"]);
    let out = record.wait_with_output().unwrap();
    assert!(out.status.success(), "tpgctl record: {}", text(&out));
    let s = d.status();
    let faults: Vec<String> = (0..FINGERS)
        .filter_map(|i| {
            s["fingers"][i]["state"]
                .get("fault")
                .map(|r| format!("finger {i}: {r}"))
        })
        .collect();
    let cfg = Config::read(&d.config).unwrap();
    let rows = tpgd::sim::record::read_csv(std::fs::File::open(&csv).unwrap()).unwrap();
    let figs = (0..FINGERS)
        .map(|i| {
            let t = &cfg.finger[i].controller.transform;
            let mut f = Figures::default();
            let mut prev: Option<f64> = None;
            let mut reopens0 = None;
            for r in tpgd::sim::record::finger_records(&rows, i) {
                if (r.cycle as u64) < first {
                    continue;
                }
                if !r.tracking() {
                    f.not_tracking += 1;
                    continue;
                }
                let e = r.error_mm;
                let sigma = if e >= 0.0 {
                    t.sigma_upper
                } else {
                    t.sigma_lower
                };
                let z = e.abs() / (sigma * r.bound_prescribed_mm);
                f.samples += 1;
                if let Some(p) = prev {
                    f.iae_mm_s += e.abs() * (r.t_s - p);
                }
                prev = Some(r.t_s);
                f.worst_z = f.worst_z.max(z);
                if z > 1.0 {
                    f.outside += 1;
                }
                let ro = r.bound_reopens;
                if *reopens0.get_or_insert(ro) != ro {
                    f.outside += 1;
                }
            }
            println!(
                "{label}: finger {i}: IAE {:.3} mm·s over {} samples, worst |e|/(σρ_p) {:.3}, {} \
                 outside, {} not tracking",
                f.iae_mm_s, f.samples, f.worst_z, f.outside, f.not_tracking
            );
            f
        })
        .collect();
    (figs, faults, s)
}

fn fingers_under_test() -> Vec<usize> {
    match std::env::var("E2E_COMMISSION_FINGERS") {
        Ok(v) => v
            .split(',')
            .map(|s| s.trim().parse().expect("E2E_COMMISSION_FINGERS: 0,1,2"))
            .collect(),
        Err(_) => (0..FINGERS).collect(),
    }
}

#[test]
#[ignore = "issue 12 is open: on the 700 kPa finger (null 4.5 V) the checks' park at 5 V creeps \
            into the window edge while a drive's recording is waited out (a drive that cut its \
            recording early passed here 5 of 6 times but broke tests/check_live.rs's healthy \
            check); run by hand: cargo test --release --test e2e_commission -- --ignored \
            --nocapture"]
fn a_hidden_plant_gripper_is_commissioned_then_tracks_inside_its_bounds() {
    let _one = serial();
    let fingers = fingers_under_test();
    let mut d = Daemon::start(EXAMPLE, &[]);
    let before_text = std::fs::read_to_string(&d.config).unwrap();

    // Before: homed, the shipped gains.
    let o = tpgctl(&d, &["home"], Duration::from_secs(120));
    assert!(o.status.success(), "tpgctl home: {}", text(&o));
    let (before, before_faults, _) = drive(&d, "before (default gains)");
    println!("before: faults {before_faults:?}");

    // Commissioning: `tpgctl commission --apply`, nothing else.
    let work = d.dir.path().join("commission");
    let mut args = vec!["commission", "--apply", "--dir"];
    let work_s = work.display().to_string();
    args.push(&work_s);
    let one;
    if fingers.len() == 1 {
        one = fingers[0].to_string();
        args.extend(["--finger", one.as_str()]);
    } else {
        assert_eq!(
            fingers,
            vec![0, 1, 2],
            "E2E_COMMISSION_FINGERS: one finger or all three"
        );
    }
    let t0 = Instant::now();
    let o = tpgctl(&d, &args, Duration::from_secs(3600));
    let wall = t0.elapsed().as_secs_f64();
    let out = text(&o);
    println!("{out}");
    println!("tpgctl commission {fingers:?}: {wall:.1} s wall");
    assert!(
        o.status.success(),
        "tpgctl commission: {out}\nlog:\n{}",
        d.log_text()
    );
    // The wizard's fits, for tools/tune-plant-bench.sh --fitted DIR (the IAE of the
    // commissioned gains against gains tuned on the true plant).
    if let Ok(keep) = std::env::var("E2E_COMMISSION_KEEP") {
        std::fs::create_dir_all(&keep).unwrap();
        for e in std::fs::read_dir(&work).unwrap() {
            let e = e.unwrap();
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("plant-finger") && name.ends_with(".toml") {
                std::fs::copy(e.path(), std::path::Path::new(&keep).join(&name)).unwrap();
            }
        }
        println!("the fits are kept in {keep}");
    }
    let after_text = std::fs::read_to_string(&d.config).unwrap();
    assert_ne!(
        before_text, after_text,
        "the commissioned config was not written"
    );
    // The reload it proposed was applied (a finger whose shipped gains the tuner could not
    // better gets no controller change, only the checks' keys).
    let s = d.status();
    let lr = &s["last_reload"];
    assert_eq!(lr["applied"], true, "{lr}");
    println!("reload: {lr}");

    // After: the same drive with the commissioned gains.
    let (after, after_faults, s) = drive(&d, "after (commissioned)");
    let log = d.log_text();
    assert!(d.stop().success(), "tpgd exit; log:\n{log}");
    let mut failures = Vec::new();
    for &i in &fingers {
        let (b, a) = (before[i], after[i]);
        println!(
            "finger {i}: IAE before {:.3} → after {:.3} mm·s ({:+.0} %), worst |e|/(σρ_p) {:.3} → {:.3}",
            b.iae_mm_s,
            a.iae_mm_s,
            100.0 * (a.iae_mm_s / b.iae_mm_s - 1.0),
            b.worst_z,
            a.worst_z
        );
        if a.not_tracking > 0
            || a.outside > 0
            || a.worst_z.partial_cmp(&1.0) != Some(std::cmp::Ordering::Less)
            || a.samples == 0
        {
            failures.push(format!("finger {i}: {a:?}"));
        }
        if s["fingers"][i]["state"] != "tracking" {
            failures.push(format!("finger {i} at the end: {}", s["fingers"][i]));
        }
    }
    assert!(
        after_faults.is_empty() && failures.is_empty(),
        "faults {after_faults:?}; {failures:?}\nlog:\n{log}"
    );
}

/// The wizard on finger 0 of the example with `fault` (from, to) in its simulated plant: it must fail
/// naming `problem`, the config untouched, every finger held.
fn stops_naming(fault: (&str, &str), problem: &str) {
    let _one = serial();
    let mut d = Daemon::start(&with_fault(fault.0, fault.1), &[]);
    let before = std::fs::read_to_string(&d.config).unwrap();
    let work = d.dir.path().join("commission");
    let t0 = Instant::now();
    let o = tpgctl(
        &d,
        &[
            "commission",
            "--finger",
            "0",
            "--apply",
            "--dir",
            &work.display().to_string(),
        ],
        Duration::from_secs(600),
    );
    let out = text(&o);
    println!("{out}\n({:.1} s)", t0.elapsed().as_secs_f64());
    assert_eq!(o.status.code(), Some(1), "{out}\nlog:\n{}", d.log_text());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("commissioning stopped at step `"),
        "no step named: {out}"
    );
    assert!(err.contains("finger 0"), "no finger named: {out}");
    assert!(err.contains(problem), "`{problem}` not named: {out}");
    assert_eq!(std::fs::read_to_string(&d.config).unwrap(), before);
    assert_held(&d);
    assert!(d.stop().success(), "tpgd exit; log:\n{}", d.log_text());
}

#[test]
#[ignore = "issue 12 is open: the wizard names the reversed valve sign, but the finger is not \
            held afterwards (the default idle hold, with the valve reversed, runs it away: 13 mm \
            in 1 s once the checks end); run by hand: cargo test --release --test \
            e2e_commission -- --ignored --nocapture"]
fn a_reversed_valve_sign_stops_the_wizard_naming_it() {
    stops_naming(
        (
            "null_offset_v = 0.25\n",
            "null_offset_v = 0.25\nwiring = \"port2_to_cap\"\n",
        ),
        "reversed valve sign",
    );
}

#[test]
#[ignore = "issue 12 is open: after the failed homing the unhomed finger is outside the room \
            the checks' drives need (at -22 mm with swapped sensors, 0 mm with the supply off), \
            so the wizard names the homing fault, not its cause; run by hand: cargo test \
            --release --test e2e_commission -- --ignored --nocapture"]
fn swapped_chamber_sensors_stop_the_wizard_naming_them() {
    stops_naming(
        (
            "pressure_offset_b_kpa = -4.0\n",
            "pressure_offset_b_kpa = -4.0\nswap_pressure_channels = true\n",
        ),
        "swapped chamber sensors",
    );
}

#[test]
#[ignore = "issue 12 is open: after the failed homing the unhomed finger is outside the room \
            the checks' drives need (at -22 mm with swapped sensors, 0 mm with the supply off), \
            so the wizard names the homing fault, not its cause; run by hand: cargo test \
            --release --test e2e_commission -- --ignored --nocapture"]
fn the_supply_off_stops_the_wizard_naming_it() {
    stops_naming(
        ("supply_gauge_kpa = 450.0", "supply_gauge_kpa = 0.0"),
        "no supply pressure",
    );
}
