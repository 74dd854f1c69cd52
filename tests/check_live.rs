//! `tpgctl check` against the real `tpgd --sim` with each wiring fault injected through
//! `[[sim.fingers]]`: the check names the problem, exits 1 and leaves the finger still; a
//! healthy finger passes and the null it writes into the fragment is where the simulated valve's
//! is (docs/operating.md "Checks").
//!
//! `cargo test --test check_live -- --nocapture` prints the null found and the check's time.

#[path = "live_daemon/mod.rs"]
mod live_daemon;

use std::time::{Duration, Instant};

use live_daemon::{edit_finger, Daemon};
use tpgd::config::DEFAULT_CONFIG_TOML;

/// The default config with three simulated fingers starting mid-stroke, finger 0's sim tables
/// given by `finger0` (TOML under `[[sim.fingers]]`), and finger 0 idling in `idle`.
fn config(finger0: &str, idle: &str) -> String {
    let text = edit_finger(
        DEFAULT_CONFIG_TOML,
        0,
        "idle = \"hold\"",
        &format!("idle = \"{idle}\""),
    );
    format!(
        "{text}\n[[sim.fingers]]\ninitial_position_mm = 37.5\n{finger0}\n\
         [[sim.fingers]]\ninitial_position_mm = 37.5\n\
         [[sim.fingers]]\ninitial_position_mm = 37.5\n"
    )
}

fn position(d: &Daemon) -> f64 {
    d.status()["fingers"][0]["position_mm"].as_f64().unwrap()
}

/// The finger's position range over `secs`.
fn spread_mm(d: &Daemon, secs: f64) -> f64 {
    let t0 = Instant::now();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    while t0.elapsed().as_secs_f64() < secs {
        let x = position(d);
        lo = lo.min(x);
        hi = hi.max(x);
        std::thread::sleep(Duration::from_millis(20));
    }
    hi - lo
}

#[test]
fn each_wiring_fault_is_named_exits_1_and_the_finger_stays_put() {
    let cases = [
        (
            "[sim.fingers.plant.valve]\nwiring = \"port2_to_cap\"",
            "reversed valve sign",
        ),
        (
            "[sim.fingers.sensors]\nswap_pressure_channels = true",
            "swapped chamber sensors",
        ),
        (
            "[sim.fingers.calibration.encoder]\ninvert = true\nzero_count = 500",
            "encoder counting the wrong way",
        ),
        (
            "[sim.fingers.plant.gas]\nsupply_gauge_kpa = 0.0",
            "no supply pressure",
        ),
    ];
    for (sim, named) in cases {
        // A wiring fault turns the idle hold into positive feedback: idle open-loop until the
        // check (docs/operating.md "Checks").
        let d = Daemon::start(&config(sim, "safe_output"), &[]);
        let cfg = d.config.to_str().unwrap().to_string();
        let t0 = Instant::now();
        let out = d.tpgctl(&["check", "--finger", "0", "--config", &cfg]);
        let took = t0.elapsed().as_secs_f64();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        println!(
            "{named}: exit {:?} in {took:.1} s\n{stdout}{stderr}",
            out.status.code()
        );
        assert_eq!(out.status.code(), Some(1), "{named}\n{stdout}\n{stderr}");
        assert!(stderr.contains(named), "{named}\n{stdout}\n{stderr}");
        // Held: after the hold has taken over, the finger does not move.
        std::thread::sleep(Duration::from_secs(2));
        let spread = spread_mm(&d, 2.0);
        let s = d.status();
        println!(
            "{named}: afterwards {} spread {spread:.2} mm over 2 s",
            s["fingers"][0]
        );
        assert!(
            spread <= 0.3,
            "{named}: moved {spread} mm after the check\n{s}"
        );
        assert_eq!(s["fingers"][0]["state"], "idle", "{s}");
        assert_eq!(s["fingers"][0]["stop_reaction"], "hold", "{s}");
    }
}

#[test]
fn a_healthy_finger_passes_and_the_fragment_has_its_null() {
    let offset = 0.2;
    let d = Daemon::start(
        &config(
            &format!("[sim.fingers.plant.valve]\nnull_offset_v = {offset}"),
            "hold",
        ),
        &[],
    );
    let cfg = d.config.to_str().unwrap().to_string();
    let frag = d.dir.path().join("fragment.toml");
    let t0 = Instant::now();
    let out = d.tpgctl(&[
        "check",
        "--finger",
        "0",
        "--config",
        &cfg,
        "--out",
        frag.to_str().unwrap(),
    ]);
    let took = t0.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!(
        "healthy: exit {:?} in {took:.1} s\n{stdout}{stderr}",
        out.status.code()
    );
    assert_eq!(out.status.code(), Some(0), "{stdout}\n{stderr}");
    assert!(stdout.contains("finger 0: passed"), "{stdout}");
    let text = std::fs::read_to_string(&frag).unwrap();
    let t: toml::Table = toml::from_str(&text).unwrap();
    let fingers = t["finger"].as_array().unwrap();
    assert_eq!(fingers.len(), 3, "{text}");
    let null_v = fingers[0]["stop"]["null_v"].as_float().unwrap();
    let spool = 5.0 + offset;
    println!(
        "null {null_v:.3} V, spool centre {spool:.3} V, difference {:.3} V",
        null_v - spool
    );
    // The null sits on the retract side of the spool centre: the centre leakage and the area
    // difference creep the rod out there (crates/tpg-sim/tests/null_voltage.rs: 0.22 V on the
    // default plant); tests/checks_sim.rs holds it to 0.15 V of a 10 s-drift reference.
    assert!(
        (spool - 0.35..spool - 0.05).contains(&null_v),
        "null {null_v} V against the spool centre {spool} V\n{text}"
    );
    // Fingers not checked get empty tables.
    assert!(fingers[1].as_table().unwrap().is_empty(), "{text}");
    // The finger holds afterwards.
    std::thread::sleep(Duration::from_secs(1));
    let spread = spread_mm(&d, 2.0);
    assert!(spread <= 0.3, "moved {spread} mm after the check");
}
