//! `tpgctl identify` and `tpgctl excite` against the real `tpgd --sim` (issue 12 item 3): the
//! experiment writes the standard recording — readable by `tpg_sim::record`, one row per period
//! per finger, the open-loop parts with state 3 and the valve setpoint in `valve_v` — and a
//! sidecar naming its segments on the rows' clock; a faulted finger is refused; a fault during
//! the experiment stops it with the reason and the finger left in its stop reaction.

#[path = "live_daemon/mod.rs"]
mod live_daemon;

use live_daemon::Daemon;
use tpgd::config::DEFAULT_CONFIG_TOML;
use tpgd::sim::record::{finger_records, read_csv};

/// A short experiment (≈ 9 s): the same parts as the default, fewer and shorter.
const SHORT: &[&str] = &[
    "--step-mm",
    "8",
    "--step-hold-s",
    "0.8",
    "--pulse-v",
    "0.8",
    "--chirp-s",
    "2",
];

#[test]
fn identify_records_every_period_with_its_segments_and_leaves_the_finger_holding() {
    let mut d = Daemon::start(DEFAULT_CONFIG_TOML, &[]);
    d.wait_for("feedback", |d| d.status()["first_feedback"] == true);
    let out = d.dir.path().join("ident.csv");
    let mut args = vec!["identify", "--finger", "1", "--out", out.to_str().unwrap()];
    args.extend_from_slice(SHORT);
    let t0 = std::time::Instant::now();
    let o = d.tpgctl(&args);
    let wall_s = t0.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}\n{}",
        String::from_utf8_lossy(&o.stderr),
        d.log_text()
    );
    let rows = read_csv(std::fs::File::open(&out).unwrap()).unwrap();
    let mine = finger_records(&rows, 1);
    assert_eq!(rows.len(), 3 * mine.len(), "one row per period per finger");
    // Every period, none lost.
    for w in mine.windows(2) {
        assert_eq!(
            w[1].cycle - w[0].cycle,
            1.0,
            "a gap at cycle {}",
            w[0].cycle
        );
    }
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.with_extension("csv.json")).unwrap())
            .unwrap();
    assert_eq!(sidecar["finger"], 1);
    assert_eq!(sidecar["record"], "ident.csv");
    let segs = sidecar["segments"].as_array().unwrap();
    let kinds = |k: &str| segs.iter().filter(|s| s["kind"] == k).count();
    assert_eq!(kinds("step"), 4, "±8 mm, both ways: {segs:?}");
    assert_eq!(kinds("pulse"), 2, "+0.8 V and −0.8 V: {segs:?}");
    assert_eq!(kinds("chirp"), 1);
    let (first, last) = (mine[0].t_s, mine[mine.len() - 1].t_s);
    for s in segs {
        let (a, b) = (s["t0_s"].as_f64().unwrap(), s["t1_s"].as_f64().unwrap());
        assert!(
            a < b && a >= first && b <= last,
            "segment {s} inside the rows [{first}, {last}]"
        );
        // The open-loop parts are in the rows: state 3 and the valve off its null.
        if s["closed_loop"] == false {
            let during: Vec<_> = mine.iter().filter(|r| r.t_s >= a && r.t_s < b).collect();
            assert!(
                during.iter().any(|r| r.state == 3.0),
                "segment {s}: no open-loop rows"
            );
            assert!(
                ["completed", "window", "speed"].contains(&s["end"].as_str().unwrap()),
                "{s}"
            );
        }
    }
    let pulse = segs.iter().find(|s| s["kind"] == "pulse").unwrap();
    let t0 = pulse["t0_s"].as_f64().unwrap();
    let peak_v = mine
        .iter()
        .filter(|r| r.t_s >= t0 && r.t_s < t0 + 0.04 && r.state == 3.0)
        .map(|r| r.valve_v)
        .fold(0.0f64, f64::max);
    assert!(
        (peak_v - 5.8).abs() < 1e-6,
        "the +0.8 V pulse from the 5 V null: {peak_v}"
    );
    // The steps were tracked in closed loop: the finger reached the +8 mm target.
    let reached = mine
        .iter()
        .filter(|r| r.state == 1.0)
        .map(|r| r.position_mm)
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(reached > 37.5 + 7.0, "reached {reached} mm");
    // Finished holding at the centre, healthy; the other fingers untouched.
    let st = d.status();
    assert_eq!(st["fingers"][1]["state"], "tracking", "{st}");
    assert!((st["fingers"][1]["position_mm"].as_f64().unwrap() - 37.5).abs() < 1.5);
    assert_eq!(st["fingers"][0]["state"], "idle");
    let experiment_s = last - first;
    println!(
        "identify (short): {} rows per finger over {experiment_s:.1} s of recording, wall {wall_s:.1} s\n{stdout}",
        mine.len()
    );
    assert!(wall_s < 30.0);
}

#[test]
fn identify_refuses_a_faulted_finger_and_stops_at_a_fault_with_its_reason() {
    let mut d = Daemon::start(DEFAULT_CONFIG_TOML, &[]);
    d.wait_for("feedback", |d| d.status()["first_feedback"] == true);
    d.call(r#"{"cmd":"estop"}"#);
    let out = d.dir.path().join("x.csv");
    let o = d.tpgctl(&["identify", "--finger", "0", "--out", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("finger 0: is in a fault (e_stop)"), "{err}");
    assert!(!out.exists(), "nothing written");
    d.call(r#"{"cmd":"reset"}"#);
    d.wait_for("the reset", |d| d.status()["fingers"][0]["state"] == "idle");
    // An e-stop in the middle: the experiment stops naming it.
    let sock = d.socket.clone();
    let estop = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(1500));
        let call = Daemon::client_only(&sock);
        call(r#"{"cmd":"estop"}"#)
    });
    let mut args = vec!["identify", "--finger", "0", "--out", out.to_str().unwrap()];
    args.extend_from_slice(SHORT);
    let o = d.tpgctl(&args);
    estop.join().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("identify stopped") && err.contains("e_stop"),
        "{err}"
    );
    assert!(
        d.status()["fingers"][0]["state"]["fault"] == "e_stop",
        "left in its stop reaction"
    );
}

#[test]
fn tpgctl_excite_waits_for_the_end_and_names_an_abort() {
    let mut d = Daemon::start(DEFAULT_CONFIG_TOML, &[]);
    d.wait_for("feedback", |d| d.status()["first_feedback"] == true);
    d.call(r#"{"cmd":"move","finger":2,"position_mm":30}"#);
    d.wait_for("the move", |d| {
        (d.status()["fingers"][2]["position_mm"]
            .as_f64()
            .unwrap_or(0.0)
            - 30.0)
            .abs()
            < 1.0
    });
    let o = d.tpgctl(&[
        "excite",
        "--finger",
        "2",
        r#"{"segments":[{"kind":"hold","v":0.3,"duration_s":0.05},{"kind":"hold","v":0,"duration_s":0.2}]}"#,
    ]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.contains("excite: completed in segment 1"), "{out}");
    assert!(out.contains("idle [hold]"), "{out}");
    let st = d.status();
    assert_eq!(st["fingers"][2]["program"]["end"], "completed", "{st}");
    // The window guard: 2 mm above where it is.
    let o = d.tpgctl(&[
        "excite",
        "--finger",
        "2",
        r#"{"segments":[{"kind":"hold","v":1.0,"duration_s":2}],"window_max_mm":34,"max_speed_mm_s":5000}"#,
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("aborted: window"), "{err}");
    // A bad field is named before anything is sent.
    let o = d.tpgctl(&[
        "excite",
        "--finger",
        "2",
        r#"{"segments":[{"kind":"hold","v":9,"duration_s":1}]}"#,
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("program.segments[0].v = 9"), "{err}");
}
