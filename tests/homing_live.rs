//! Homing against the real `tpgd --sim` and `tpgctl` (issue 12 item 1): the simulated encoders
//! start at an arbitrary count, a finger with `homing.required = true` refuses `move` with a
//! message that names it and says to run `tpgctl home`; `tpgctl home` waits for the end and
//! prints each finger's result, after which `move` works and the fingers read their true
//! positions; `[gripper] home_on_start` homes every finger at start-up with no command.

#[path = "live_daemon/mod.rs"]
mod live_daemon;

use live_daemon::{edit_finger, Daemon};
use tpgd::config::DEFAULT_CONFIG_TOML;

/// The default config with the simulated pistons at 30 mm and their encoders at arbitrary zeros.
fn config(required_finger: Option<usize>, home_on_start: bool) -> String {
    let mut text = DEFAULT_CONFIG_TOML.to_string();
    if let Some(i) = required_finger {
        text = edit_finger(&text, i, "required = false", "required = true");
    }
    if home_on_start {
        text = text.replace("home_on_start = false", "home_on_start = true");
    }
    for zero in [5000, -3000, 777] {
        text.push_str(&format!(
            "\n[[sim.fingers]]\ninitial_position_mm = 30.0\n\
             [sim.fingers.calibration.encoder]\nzero_count = {zero}\n"
        ));
    }
    text
}

fn stdout(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn tpgctl_home_then_move_and_move_refused_before_homing() {
    let mut d = Daemon::start(&config(Some(1), false), &[]);
    d.wait_for("first feedback", |d| d.status()["first_feedback"] == true);
    let s = d.status();
    assert_eq!(s["fingers"][1]["homing"], "not_homed");
    assert_eq!(s["fingers"][1]["homing_required"], true);
    // Not homed: refused, naming the finger and the remedy; the others are not required.
    let o = d.tpgctl(&["move", "20", "--finger", "1"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("finger 1 is not homed")
            && e.contains("finger[1].homing.required = true")
            && e.contains("tpgctl home"),
        "{e}"
    );
    let o = d.tpgctl(&["status"]);
    assert!(stdout(&o).contains("not_homed (req)"), "{}", stdout(&o));
    // Home all: waits and prints the result per finger.
    let o = d.tpgctl(&["home"]);
    assert!(
        o.status.success(),
        "{}\n{}\n{}",
        stdout(&o),
        stderr(&o),
        d.log_text()
    );
    let out = stdout(&o);
    for i in 0..3 {
        assert!(
            out.contains(&format!("finger {i}: homed, holding at")),
            "{out}"
        );
    }
    let s = d.status();
    for i in 0..3 {
        assert_eq!(s["fingers"][i]["homing"], "homed");
        let x = s["fingers"][i]["position_mm"].as_f64().unwrap();
        assert!(
            (x - 2.0).abs() < 0.6,
            "finger {i} holds at {x} mm, not near 2 mm"
        );
    }
    // Now move is accepted and the finger gets there.
    let o = d.tpgctl(&["move", "20", "--finger", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    d.wait_for("finger 1 at 20 mm", |d| {
        d.status()["fingers"][1]["position_mm"]
            .as_f64()
            .is_some_and(|x| (x - 20.0).abs() < 1.0)
    });
    let log = d.log_text();
    assert!(
        log.contains("homing: started") && log.contains("end stop detected at count"),
        "{log}"
    );
    // `home` for one finger, with --json: the result as JSON.
    let o = d.tpgctl(&["home", "--finger", "2", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v[0]["finger"], 2);
    assert_eq!(v[0]["homing"], "homed");
    d.stop();
}

#[test]
fn home_on_start_homes_every_finger_without_a_command() {
    let mut d = Daemon::start(&config(None, true), &[]);
    d.wait_for("every finger homed", |d| {
        let s = d.status();
        (0..3).all(|i| s["fingers"][i]["homing"] == "homed" && s["fingers"][i]["state"] == "idle")
    });
    assert!(d.log_text().contains("home_on_start"), "{}", d.log_text());
    d.stop();
}
