//! MCAP recordings read by an independent reader, the Python `mcap` package (issue 13): a
//! `tpgctl record --format mcap` file from the real `tpgd --sim` has every telemetry channel
//! with its derived schema and one message per period per finger; a file cut by SIGKILL of the
//! daemon mid-record reads up to the cut.
//!
//! The package is installed by `tools/setup.sh` into `~/.cache/tpgd-py` (a venv, pinned in
//! `tools/python-requirements.txt`); `TPGD_PYTHON` names another interpreter. Without it the
//! tests skip and say so, unless `TPGD_REQUIRE_PYTHON_MCAP=1` (set by `tools/test.sh`, so CI
//! runs them).

#[path = "live_daemon/mod.rs"]
mod live_daemon;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use live_daemon::{Daemon, DEADLINE};
use serde_json::Value;
use tpgd::config::DEFAULT_CONFIG_TOML;
use tpgd::service::{recorder, telemetry};

/// Reads an MCAP file with the `mcap` package and prints what it found as JSON: per topic the
/// schema and encodings, the message count and each finger message's cycle and lost_samples;
/// `error` is what stopped the read early (a cut file), if anything.
const READER: &str = r#"
import json, sys
from mcap.reader import make_reader, NonSeekingReader
path, mode = sys.argv[1], sys.argv[2]
out = {"channels": {}, "error": None}
with open(path, "rb") as f:
    reader = make_reader(f) if mode == "indexed" else NonSeekingReader(f)
    try:
        # In file order: a reader sorting by log time reads the whole file before the first.
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            c = out["channels"].setdefault(channel.topic, {
                "schema_name": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "schema": schema.data.decode() if schema else None,
                "message_encoding": channel.message_encoding,
                "count": 0, "cycles": [], "lost": 0,
            })
            c["count"] += 1
            if channel.topic.startswith("/tpgd/finger/"):
                m = json.loads(message.data)
                c["cycles"].append(m["cycle"])
                c["lost"] += m["lost_samples"]
    except Exception as e:
        out["error"] = type(e).__name__ + ": " + str(e)
print(json.dumps(out))
"#;

/// The interpreter with `mcap`, or why there is none.
fn python() -> Result<PathBuf, String> {
    let candidates: Vec<PathBuf> = match std::env::var_os("TPGD_PYTHON") {
        Some(p) => vec![PathBuf::from(p)],
        None => {
            let home = std::env::var_os("HOME")
                .map(PathBuf::from)
                .unwrap_or_default();
            vec![home.join(".cache/tpgd-py/bin/python3"), "python3".into()]
        }
    };
    for py in &candidates {
        let ok = Command::new(py)
            .args(["-c", "import mcap.reader"])
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            return Ok(py.clone());
        }
    }
    Err(format!(
        "no Python with the `mcap` package (tried {candidates:?}; `bash tools/setup.sh` installs it)"
    ))
}

/// The interpreter, or `None` after saying why the test skips (a failure where it must run).
fn python_or_skip(test: &str) -> Option<PathBuf> {
    match python() {
        Ok(p) => Some(p),
        Err(why) if std::env::var_os("TPGD_REQUIRE_PYTHON_MCAP").is_some_and(|v| v == "1") => {
            panic!("{why}, and TPGD_REQUIRE_PYTHON_MCAP=1")
        }
        Err(why) => {
            eprintln!("SKIP {test}: {why}; it runs in tools/test.sh (CI), which requires it");
            None
        }
    }
}

fn read_with_python(py: &Path, file: &Path, mode: &str) -> Value {
    let o = Command::new(py)
        .args(["-c", READER])
        .arg(file)
        .arg(mode)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "the Python reader failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn records_in(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|d| d.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default()
}

/// Each finger channel has one message per period: consecutive cycles, a gap only where
/// `lost_samples` marks it; the three fingers have the same cycles. Returns the count.
fn one_message_per_period_per_finger(found: &Value) -> u64 {
    let cycles: Vec<Vec<u64>> = telemetry::FINGER_TOPICS
        .iter()
        .map(|t| {
            let c = &found["channels"][t];
            assert!(c.is_object(), "no {t}: {found}");
            c["cycles"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap())
                .collect()
        })
        .collect();
    assert_eq!(cycles[0], cycles[1]);
    assert_eq!(cycles[0], cycles[2]);
    let c = &cycles[0];
    let gaps: u64 = c.windows(2).map(|w| w[1] - w[0] - 1).sum();
    let lost = found["channels"]["/tpgd/finger/0"]["lost"]
        .as_u64()
        .unwrap();
    assert_eq!(gaps, lost, "every missing period is marked lost_samples");
    assert!(c.windows(2).all(|w| w[1] > w[0]), "in cycle order");
    c.len() as u64
}

#[test]
fn an_mcap_recording_has_every_channel_its_schema_and_one_message_per_period_per_finger() {
    let Some(py) = python_or_skip("an_mcap_recording_has_every_channel…") else {
        return;
    };
    let d = Daemon::start(DEFAULT_CONFIG_TOML, &[]);
    let out = d.dir.path().join("run.mcap");
    let o = d.tpgctl(&[
        "record",
        "--seconds",
        "1",
        "--format",
        "mcap",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let found = read_with_python(&py, &out, "indexed");
    assert_eq!(found["error"], Value::Null, "{found}");
    for ch in telemetry::channels() {
        let c = &found["channels"][ch.topic];
        assert!(c.is_object(), "{} missing: {}", ch.topic, found["channels"]);
        assert_eq!(c["schema_name"], ch.schema_name, "{}", ch.topic);
        assert_eq!(c["schema_encoding"], "jsonschema");
        assert_eq!(c["message_encoding"], "json");
        assert_eq!(c["schema"], ch.schema, "{}: the derived schema", ch.topic);
        assert!(c["count"].as_u64().unwrap() > 0, "{}", ch.topic);
    }
    let n = one_message_per_period_per_finger(&found);
    // 1 s at 1 kHz, less what a loaded machine loses (marked, counted above).
    assert!(n > 500, "{n} messages per finger");
    // The status channels: every 100 ms.
    let rt = found["channels"]["/tpgd/rt"]["count"].as_u64().unwrap();
    assert!((5..=15).contains(&rt), "{rt} /tpgd/rt messages in 1 s");
    // The daemon's copy is the same file, and tpgctl's reader agrees with Python's.
    let copies = records_in(&d.dir.path().join("records"));
    assert_eq!(copies.len(), 1);
    assert_eq!(
        std::fs::read(&copies[0]).unwrap(),
        std::fs::read(&out).unwrap()
    );
    assert_eq!(copies[0].extension().unwrap(), "mcap");
    assert_eq!(recorder::read_file(&out).unwrap().rows.len() as u64, 3 * n);
}

#[test]
fn an_mcap_recording_cut_by_sigkill_reads_up_to_the_cut() {
    let Some(py) = python_or_skip("an_mcap_recording_cut_by_sigkill…") else {
        return;
    };
    let mut d = Daemon::start(DEFAULT_CONFIG_TOML, &[]);
    let records = d.dir.path().join("records");
    let out = d.dir.path().join("cut.mcap");
    let client = Command::new(env!("CARGO_BIN_EXE_tpgctl"))
        .arg("--socket")
        .arg(&d.socket)
        .args(["record", "--seconds", "30", "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // About 1.5 s of recording in the daemon's copy.
    d.wait_for("the daemon's copy growing", |_| {
        records_in(&records)
            .first()
            .is_some_and(|f| recorder::read_file(f).is_ok_and(|r| r.rows.len() > 3 * 1500))
    });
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
    assert!(err.contains("holds the recording up to then"), "{err}");

    for file in [records_in(&records).remove(0), out] {
        let bytes = std::fs::read(&file).unwrap();
        assert_eq!(
            recorder::detect_format(&bytes),
            recorder::RecordFormat::Mcap
        );
        // No summary: the indexed reader has nothing to go by; the streaming one reads the data.
        let found = read_with_python(&py, &file, "stream");
        let n = one_message_per_period_per_finger(&found);
        assert!(
            n > 1000,
            "{}: {n} messages per finger before the cut",
            file.display()
        );
        // tpgctl's reader gets the same messages.
        let rec = recorder::read_file(&file).unwrap();
        assert_eq!(rec.rows.len() as u64, 3 * n, "{}", file.display());
        eprintln!(
            "{}: {} bytes, {n} messages per finger, the Python reader stopped with {}",
            file.display(),
            bytes.len(),
            found["error"]
        );
    }
}
