//! Recordings stream to disk as they run (issue 11 item 9), against the real `tpgd --sim`:
//! a daemon killed with SIGKILL mid-record leaves its copy in `telemetry.record_dir` and the
//! client's `--out`, both readable up to the kill; a stall of the RT loop (`debug_stall`, the
//! test hook) is marked in the rows (`skipped_periods`) and `tpgctl plot` draws the file;
//! sixteen concurrent recordings leave the daemon's memory where it was.

#[path = "live_daemon/mod.rs"]
mod live_daemon;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use live_daemon::{Daemon, DEADLINE};
use tpgd::config::DEFAULT_CONFIG_TOML;
use tpgd::service::recorder;

fn records_in(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|d| d.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default()
}

fn column(rec: &tpgd::service::api::Recording, name: &str) -> Vec<Option<f64>> {
    let k = rec.columns.iter().position(|c| c == name).unwrap();
    rec.rows.iter().map(|r| r[k]).collect()
}

/// /proc/PID/status field in kB.
fn status_kb(pid: u32, key: &str) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(':'))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no {key} in /proc/{pid}/status"))
}

#[test]
fn a_recording_killed_mid_run_is_readable_on_both_sides_with_the_stall_marked() {
    let mut d = Daemon::start(DEFAULT_CONFIG_TOML, &[]);
    let records = d.dir.path().join("records");
    let out = d.dir.path().join("out.csv");
    let client = Command::new(env!("CARGO_BIN_EXE_tpgctl"))
        .arg("--socket")
        .arg(&d.socket)
        .args(["record", "--seconds", "30", "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The daemon's copy appears in telemetry.record_dir and grows while it runs.
    d.wait_for("rows in the daemon's copy", |_| {
        records_in(&records)
            .first()
            .is_some_and(|f| std::fs::metadata(f).is_ok_and(|m| m.len() > 100_000))
    });
    let stall = d.call(r#"{"cmd":"debug_stall","ms":80}"#);
    assert_eq!(stall["reply"], "ack", "{stall}");
    let file = records_in(&records).remove(0);
    d.wait_for("the stall marked in the file", |_| {
        let text = std::fs::read_to_string(&file).unwrap_or_default();
        recorder::read_csv(text.as_bytes(), &file).is_ok_and(|rec| {
            column(&rec, "skipped_periods")
                .iter()
                .any(|v| v.is_some_and(|n| n > 0.0))
        }) && text.len() > 200_000
    });
    std::thread::sleep(Duration::from_millis(300));
    d.signal(libc::SIGKILL);
    let t0 = Instant::now();
    while d.child.try_wait().unwrap().is_none() {
        assert!(t0.elapsed() < DEADLINE, "tpgd survived SIGKILL");
        std::thread::sleep(Duration::from_millis(10));
    }
    let o = client.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(1),
        "a cut recording is a failure: {err}"
    );
    assert!(
        err.contains("closed the connection") && err.contains("holds the recording up to then"),
        "{err}"
    );

    // The daemon's copy: a header, rows up to the last flush, no trailer.
    let kept = std::fs::read_to_string(&file).unwrap();
    assert!(kept.starts_with("# tpgd recording"), "{}", &kept[..200]);
    assert!(!kept.contains("# end:"), "killed: no trailer");
    assert!(kept.ends_with('\n'), "whole lines only");
    let rec = recorder::read_file(&file).unwrap();
    assert!(rec.rows.len() > 3 * 500, "{} rows", rec.rows.len());
    let skipped: f64 = column(&rec, "skipped_periods").iter().flatten().sum();
    // 80 ms at 1 kHz, on all three rows of the period after the stall.
    assert!(skipped >= 3.0 * 60.0, "skipped periods marked: {skipped}");
    let cycles = column(&rec, "cycle");
    assert!(
        cycles.windows(2).all(|w| w[1] >= w[0]),
        "rows in cycle order"
    );

    // The client's --out: in place, readable, the daemon's text up to the last piece sent.
    let got = std::fs::read_to_string(&out).unwrap();
    assert!(
        kept.starts_with(&got),
        "the client has a prefix of the daemon's file"
    );
    assert!(recorder::read_file(&out).unwrap().rows.len() > 3 * 300);
    let png = d.dir.path().join("out.png");
    let p = Command::new(env!("CARGO_BIN_EXE_tpgctl"))
        .args(["plot"])
        .arg(&file)
        .arg("--out")
        .arg(&png)
        .output()
        .unwrap();
    assert!(p.status.success(), "{}", String::from_utf8_lossy(&p.stderr));
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
}

/// Issue 11 item 9 measured 849 MB pinned by 16 clients recording 60 s (the whole recording
/// was built in memory, then the reply). Streaming, the daemon holds a few pieces per
/// recording: 16 × 4 s must not move VmRSS by more than [`GROWTH_BOUND_MB`] (the old code grew
/// by about 25 MB per second of 16 recordings, ~100 MB here). `tools/record-memory.sh` runs the
/// full 16 × 60 s measurement.
#[test]
fn sixteen_concurrent_recordings_keep_the_daemons_memory_bounded() {
    // MCAP (the default) holds a zstd encoder per recording, about 2 MB at level 1 whatever the
    // length (measured: 16 at once grew VmRSS by 31 MB at level 1, 66 MB at level 3; CSV fits
    // in 30 MB). Growth with the length (the old code: ~100 MB here) still fails.
    const GROWTH_BOUND_MB: u64 = 45;
    const SECONDS: f64 = 4.0;
    let d = Daemon::start(DEFAULT_CONFIG_TOML, &[]);
    let pid = d.child.id();
    std::thread::sleep(Duration::from_millis(500));
    let before = status_kb(pid, "VmRSS");
    let clients: Vec<_> = (0..16)
        .map(|_| {
            // The default format, MCAP: its zstd chunks are what a recording holds now.
            let rec = Daemon::record_as(&d.socket, "mcap");
            std::thread::spawn(move || rec(SECONDS))
        })
        .collect();
    let mut peak = before;
    while clients.iter().any(|c| !c.is_finished()) {
        peak = peak.max(status_kb(pid, "VmRSS"));
        std::thread::sleep(Duration::from_millis(50));
    }
    for c in clients {
        let (bytes, done) = c.join().unwrap();
        assert_eq!(done["reply"], "record", "{done}");
        let rows = done["rows"].as_u64().unwrap();
        // 4 s at 1 kHz × 3 fingers, less what a loaded machine loses (marked, counted).
        assert!(rows > 3 * 2000, "{done}");
        let rec = recorder::read_bytes(&bytes, Path::new("client")).unwrap();
        assert_eq!(rec.rows.len() as u64, rows);
    }
    let growth_mb = peak.saturating_sub(before) / 1024;
    eprintln!(
        "VmRSS before {} MB, peak {} MB during 16 × {SECONDS} s recordings",
        before / 1024,
        peak / 1024
    );
    assert!(
        growth_mb <= GROWTH_BOUND_MB,
        "VmRSS grew by {growth_mb} MB (before {} kB, peak {peak} kB)",
        before
    );
    assert_eq!(records_in(&d.dir.path().join("records")).len(), 16);
}

/// A `telemetry.record_dir` that cannot be used refuses the recording at once, naming the key,
/// and leaves no `--out`; after a reload to `record_dir = ""` the client's copy alone is made.
#[test]
fn an_unusable_record_dir_is_named_and_an_empty_one_keeps_only_the_clients_copy() {
    let default = "record_dir = \"/var/lib/tpgd/records\"";
    let bad = DEFAULT_CONFIG_TOML.replace(default, "record_dir = \"/proc/no/such\"");
    let d = Daemon::start(&bad, &[]);
    let out = d.dir.path().join("out.csv");
    let record = |out: &Path| {
        Command::new(env!("CARGO_BIN_EXE_tpgctl"))
            .arg("--socket")
            .arg(&d.socket)
            .args(["record", "--seconds", "0.3", "--out"])
            .arg(out)
            .output()
            .unwrap()
    };
    let o = record(&out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("telemetry.record_dir = \"/proc/no/such\"")
            && err.contains("creating the directory"),
        "{err}"
    );
    assert!(!out.exists(), "nothing came: no --out");
    let leftovers = std::fs::read_dir(d.dir.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".tmp")
        })
        .count();
    assert_eq!(leftovers, 0);

    std::fs::write(
        &d.config,
        DEFAULT_CONFIG_TOML.replace(default, "record_dir = \"\""),
    )
    .unwrap();
    let r = d.call(r#"{"cmd":"reload"}"#);
    assert_eq!(r["applied"], true, "{r}");
    let o = record(&out);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!text.contains("the daemon's copy"), "{text}");
    assert!(recorder::read_file(&out).unwrap().rows.len() > 3 * 100);
}
