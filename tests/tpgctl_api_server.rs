//! `tpgctl` end to end: the real binary against the real API server (`service::api::serve` on a
//! temp Unix socket) with a scripted backend, for every subcommand, `--json`, and the errors
//! (daemon not running, bad finger index, unknown trajectory, a malformed line, several clients
//! at once). The backend is scripted so every reply field can be checked; the daemon-backed backend
//! is wired in `daemon.rs` once the engine lands.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::Command as Proc;
use std::sync::{Arc, Mutex};

use tpgd::finger::{FaultReason, FingerState};
use tpgd::service::api::{self, *};
use tpgd::service::recorder;

#[derive(Default)]
struct Scripted {
    log: Mutex<Vec<Command>>,
}

impl Backend for Scripted {
    fn status(&self) -> StatusReport {
        let finger = |index: usize, state: FingerState| FingerReport {
            index,
            state,
            fault: matches!(state, FingerState::Fault(_)).then(|| "stale_feedback".into()),
            position_mm: Some(10.0 + index as f64),
            reference_mm: Some(12.0),
            error_mm: Some(2.0 - index as f64),
            bound_mm: Some(4.5),
            u_v: Some(0.25),
            valve_v: Some(5.25),
            pa_kpa: Some(200.0),
            pb_kpa: Some(150.0),
            controller: Some(serde_json::json!({"kind":"acrppc","fopid":{"kp":1.5}})),
            retune_cycle: 0,
            feedback_age_cycles: 0,
            stop_reaction: (state != FingerState::Tracking).then(|| "hold".into()),
            bound_exits: 7 + index as u32,
            bound_reopens: 3,
            program: None,
            homing: "not_homed".into(),
            homing_required: false,
        };
        StatusReport {
            cycle: 1234,
            t_s: 1.234,
            first_feedback: true,
            estop: false,
            fingers: vec![
                finger(0, FingerState::Tracking),
                finger(1, FingerState::Idle),
                finger(2, FingerState::Fault(FaultReason::StaleFeedback)),
            ],
            link: LinkReport {
                kind: "sim".into(),
                problem: false,
                counters: [("rx_frames".to_string(), 1200u64)].into_iter().collect(),
            },
            mcu: Default::default(),
            rt: RtReport {
                cycles: 1234,
                ..Default::default()
            },
            last_reload: None,
            config_file: None,
        }
    }

    async fn command(&self, cmd: Command) -> Result<Ack, ApiError> {
        let name = cmd.name();
        let mut log = self.log.lock().unwrap();
        log.push(cmd);
        Ok(Ack {
            command: name.into(),
            id: log.len() as u64,
            cycle: 2000 + log.len() as u64,
        })
    }

    async fn reload(&self) -> Result<ReloadReport, ApiError> {
        Ok(ReloadReport {
            trigger: "api".into(),
            applied: true,
            error: None,
            retunes: vec![RetuneReport {
                finger: 0,
                cycle: 3001,
                bumpless: true,
                keys: vec!["finger[0].controller.fopid.kp".into()],
            }],
            needs_restart: vec!["rt.period_us".into()],
            service_keys: vec![],
            unix_time_s: 0.0,
        })
    }

    async fn stats(&self) -> Result<StatsReport, ApiError> {
        Ok(StatsReport {
            cycle: 5000,
            period_ns: 1_000_000,
            summary: serde_json::json!({"wake_latency":{"max_us":40}}),
            wake_latency_bins: vec![0, 3, 10],
            exec_time_bins: vec![5, 8],
            cyclictest:
                "# Histogram\n000000 000000\n000001 000003\n000002 000010\n# Total: 000000013\n"
                    .into(),
            fingers: (0..3)
                .map(|index| FingerBoundCounts {
                    index,
                    bound_exits: 40 + index as u32,
                    bound_reopens: 2,
                })
                .collect(),
        })
    }

    async fn record(
        &self,
        seconds: f64,
        format: tpgd::service::recorder::RecordFormat,
        data: tokio::sync::mpsc::Sender<Vec<u8>>,
    ) -> Result<RecordSummary, ApiError> {
        use tpgd::rt::channels::CycleSample;
        use tpgd::service::recorder::{RecordEnd, RecordMeta};
        let mut enc = tpgd::service::recorder::encoder(format).unwrap();
        let mut out = Vec::new();
        enc.header(
            &RecordMeta {
                started_unix_s: 0.0,
                seconds,
                period_us: 10_000,
                sample_decimation: 1,
            },
            &mut out,
        )
        .unwrap();
        let n = (seconds * 100.0) as u64;
        // Pieces of ten samples, as the daemon sends them every flush.
        for k in 0..n {
            let mut s = CycleSample {
                cycle: k,
                t_s: k as f64 * 0.01,
                ..CycleSample::default()
            };
            s.fingers[0].position_mm = 1.0;
            enc.sample(&s, 0, &mut out).unwrap();
            if k % 10 == 9 {
                enc.flush(&mut out).unwrap();
                let _ = data.send(std::mem::take(&mut out)).await;
            }
        }
        let end = RecordEnd {
            rows: 3 * n,
            lost_samples: 0,
            skipped_periods: 0,
            stopped: None,
        };
        enc.trailer(&end, &mut out).unwrap();
        let _ = data.send(out).await;
        Ok(RecordSummary {
            rows: 3 * n,
            lost_samples: 0,
            skipped_periods: 0,
            file: None,
        })
    }
}

struct Server {
    _rt: tokio::runtime::Runtime,
    _dir: tempfile::TempDir,
    socket: PathBuf,
    backend: Arc<Scripted>,
}

fn server() -> Server {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("tpgd.sock");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let backend = Arc::new(Scripted::default());
    let (_tx, rx) = tokio::sync::watch::channel(false);
    let listener = rt.block_on(async { api::bind(&socket, 0o660) }).unwrap();
    let b = backend.clone();
    rt.spawn(async move {
        let _keep = _tx;
        let opts = ServeOptions {
            max_clients: 4,
            ..ServeOptions::default()
        };
        api::serve(listener, b, opts, rx).await
    });
    Server {
        _rt: rt,
        _dir: dir,
        socket,
        backend,
    }
}

fn tpgctl(socket: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Proc::new(env!("CARGO_BIN_EXE_tpgctl"))
        .arg("--socket")
        .arg(socket)
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn socket_mode_is_0660() {
    let s = server();
    let mode = std::fs::metadata(&s.socket).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o660);
}

#[test]
fn every_subcommand_reaches_the_server_and_prints_its_reply() {
    let s = server();
    let (rc, out, err) = tpgctl(&s.socket, &["status"]);
    assert_eq!(rc, 0, "{err}");
    for needle in [
        "tracking",
        "fault(StaleFeedback)",
        "10.000",
        "4.500",
        "5.250",
        "200.0",
        "rx_frames=1200",
        "7/3",
        "9/3",
    ] {
        assert!(out.contains(needle), "status lacks {needle}:\n{out}");
    }
    let (rc, out, _) = tpgctl(&s.socket, &["status", "--json"]);
    assert_eq!(rc, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["reply"], "status");
    assert_eq!(v["fingers"][2]["state"]["fault"], "stale_feedback");

    let cmds: &[&[&str]] = &[
        &["move", "20", "--finger", "1"],
        &["move", "15"],
        &["grip"],
        &["release"],
        &[
            "trajectory",
            "--finger",
            "0",
            "step",
            "30",
            "--from-mm",
            "0",
        ],
        &[
            "trajectory",
            "--finger",
            "1",
            "sine",
            "--amplitude-mm",
            "5",
            "--offset-mm",
            "30",
            "--frequency-hz",
            "0.25",
        ],
        &[
            "trajectory",
            "--finger",
            "2",
            "ramp",
            "40",
            "--duration-s",
            "2",
        ],
        &["estop"],
        &["reset", "--finger", "2"],
        &["reset"],
    ];
    for c in cmds {
        let (rc, out, err) = tpgctl(&s.socket, c);
        assert_eq!(rc, 0, "{c:?}: {err}");
        assert!(out.contains("applied at cycle"), "{c:?}: {out}");
    }
    let log = s.backend.log.lock().unwrap().clone();
    assert_eq!(log.len(), cmds.len());
    assert_eq!(
        log[0],
        Command::Move {
            finger: Some(1),
            position_mm: 20.0
        }
    );
    assert_eq!(
        log[1],
        Command::Move {
            finger: None,
            position_mm: 15.0
        }
    );
    assert_eq!(log[2], Command::Grip);
    assert!(
        matches!(log[4], Command::Trajectory { finger: 0, trajectory: Trajectory::Step { to_mm, from_mm: Some(f), .. } } if to_mm == 30.0 && f == 0.0)
    );
    assert!(matches!(
        log[5],
        Command::Trajectory {
            finger: 1,
            trajectory: Trajectory::Sine { .. }
        }
    ));
    assert!(
        matches!(log[6], Command::Trajectory { finger: 2, trajectory: Trajectory::Ramp { duration_s, from_mm: None, .. } } if duration_s == 2.0)
    );
    assert_eq!(log[7], Command::Estop);
    assert_eq!(log[8], Command::Reset { finger: Some(2) });
    assert_eq!(log[9], Command::Reset { finger: None });

    let (rc, out, _) = tpgctl(&s.socket, &["reload"]);
    assert_eq!(rc, 0);
    assert!(
        out.contains("cycle 3001")
            && out.contains("bumpless")
            && out.contains("needs restart: rt.period_us"),
        "{out}"
    );
    let (rc, out, _) = tpgctl(&s.socket, &["reload", "--json"]);
    assert_eq!(rc, 0);
    assert!(out.contains("\"needs_restart\""), "{out}");

    let (rc, out, _) = tpgctl(&s.socket, &["stats"]);
    assert_eq!(rc, 0);
    assert!(out.contains("period 1000000 ns"), "{out}");
    assert!(
        out.contains("finger 2: bound exits 42, envelope re-openings 2"),
        "{out}"
    );
    let (rc, out, _) = tpgctl(&s.socket, &["stats", "--cyclictest"]);
    assert_eq!(rc, 0);
    assert!(out.starts_with("# Histogram\n000000 000000\n"), "{out}");
    let (rc, out, _) = tpgctl(&s.socket, &["stats", "--json"]);
    assert_eq!(rc, 0);
    assert!(
        serde_json::from_str::<serde_json::Value>(&out).unwrap()["wake_latency_bins"].is_array()
    );

    // Each format: chosen by --format, else by the --out extension, else MCAP; plot reads
    // either.
    let cases: [(&str, &[&str], recorder::RecordFormat); 4] = [
        ("run.csv", &[], recorder::RecordFormat::Csv),
        ("run.mcap", &[], recorder::RecordFormat::Mcap),
        ("run", &[], recorder::RecordFormat::Mcap),
        ("run2", &["--format", "csv"], recorder::RecordFormat::Csv),
    ];
    for (name, extra, format) in cases {
        let file = s._dir.path().join(name);
        let png = s._dir.path().join(format!("{name}.png"));
        let mut args = vec![
            "record",
            "--seconds",
            "0.5",
            "--out",
            file.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (rc, out, err) = tpgctl(&s.socket, &args);
        assert_eq!(rc, 0, "{name}: {err}");
        assert!(out.contains("recorded 150 rows"), "{name}: {out}");
        let bytes = std::fs::read(&file).unwrap();
        assert_eq!(recorder::detect_format(&bytes), format, "{name}");
        let rec = recorder::read_file(&file).unwrap();
        assert_eq!(rec.rows.len(), 150, "{name}");
        assert_eq!(rec.columns, recorder::columns());
        let (rc, _, err) = tpgctl(
            &s.socket,
            &[
                "plot",
                file.to_str().unwrap(),
                "--out",
                png.to_str().unwrap(),
            ],
        );
        assert_eq!(rc, 0, "{name}: {err}");
        assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    }
    let (rc, _, err) = tpgctl(
        &s.socket,
        &[
            "record",
            "--seconds",
            "0.5",
            "--out",
            "x",
            "--format",
            "bag",
        ],
    );
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("'bag'") && err.contains("mcap") && err.contains("csv"),
        "{err}"
    );
}

/// Issue 11 item 8: `record --out` and `plot --out` never write through a symlink (a link
/// planted in a shared directory must not make root overwrite what it points to), never clobber
/// an existing file without `--force`, and leave no temporary file behind.
#[test]
fn record_and_plot_out_refuse_a_symlink_and_clobber_only_with_force() {
    let s = server();
    let dir = s._dir.path();
    let secret = dir.join("secret");
    std::fs::write(&secret, "root only\n").unwrap();
    std::fs::set_permissions(&secret, std::fs::Permissions::from_mode(0o600)).unwrap();
    let unchanged = |what: &str| {
        assert_eq!(
            std::fs::read_to_string(&secret).unwrap(),
            "root only\n",
            "{what} wrote through the link"
        );
    };
    let record = |out: &Path, force: bool| {
        let mut args = vec!["record", "--seconds", "0.2", "--out", out.to_str().unwrap()];
        if force {
            args.push("--force");
        }
        tpgctl(&s.socket, &args)
    };
    let plot = |csv: &Path, out: &Path, force: bool| {
        let mut args = vec![
            "plot",
            csv.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        if force {
            args.push("--force");
        }
        tpgctl(&s.socket, &args)
    };

    let link_csv = dir.join("run.csv");
    std::os::unix::fs::symlink(&secret, &link_csv).unwrap();
    for force in [false, true] {
        let (rc, _, err) = record(&link_csv, force);
        assert_eq!(rc, 1, "force {force}: {err}");
        assert!(
            err.contains("symbolic link") && err.contains("run.csv"),
            "{err}"
        );
        unchanged("record --out");
    }

    let csv = dir.join("real.csv");
    let (rc, _, err) = record(&csv, false);
    assert_eq!(rc, 0, "{err}");
    let first = std::fs::read(&csv).unwrap();
    std::fs::write(&csv, "operator's own file\n").unwrap();
    let (rc, _, err) = record(&csv, false);
    assert_eq!(rc, 1, "{err}");
    assert!(
        err.contains("already exists") && err.contains("--force"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(&csv).unwrap(),
        "operator's own file\n"
    );
    let (rc, _, err) = record(&csv, true);
    assert_eq!(rc, 0, "{err}");
    assert_eq!(std::fs::read(&csv).unwrap(), first);

    let link_png = dir.join("run.png");
    std::os::unix::fs::symlink(&secret, &link_png).unwrap();
    for force in [false, true] {
        let (rc, _, err) = plot(&csv, &link_png, force);
        assert_eq!(rc, 1, "force {force}: {err}");
        assert!(err.contains("symbolic link"), "{err}");
        unchanged("plot --out");
    }
    let png = dir.join("real.png");
    let (rc, _, err) = plot(&csv, &png, false);
    assert_eq!(rc, 0, "{err}");
    let (rc, _, err) = plot(&csv, &png, false);
    assert_eq!(rc, 1, "{err}");
    assert!(err.contains("--force"), "{err}");
    let (rc, _, err) = plot(&csv, &png, true);
    assert_eq!(rc, 0, "{err}");
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");

    let tmp: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(tmp.is_empty(), "temporary files left: {tmp:?}");
}

#[test]
fn errors_are_clear() {
    let s = server();
    // Bad finger index: refused by tpgctl, and by the server for other clients.
    let (rc, _, err) = tpgctl(&s.socket, &["move", "10", "--finger", "3"]);
    assert_eq!(rc, 1);
    assert!(err.contains("finger 3"), "{err}");
    let (rc, _, err) = tpgctl(&s.socket, &["trajectory", "--finger", "7", "step", "3"]);
    assert_eq!(rc, 1);
    assert!(err.contains("finger 7"), "{err}");
    // Unknown trajectory.
    let (rc, _, err) = tpgctl(&s.socket, &["trajectory", "--finger", "0", "zigzag"]);
    assert_eq!(rc, 2);
    assert!(err.contains("zigzag"), "{err}");
    // A value the server rejects (frequency 0): its message comes through.
    let (rc, _, err) = tpgctl(
        &s.socket,
        &[
            "trajectory",
            "-f",
            "0",
            "sine",
            "--amplitude-mm",
            "1",
            "--offset-mm",
            "1",
            "--frequency-hz",
            "0",
        ],
    );
    assert_eq!(rc, 1);
    assert!(err.contains("trajectory.frequency_hz"), "{err}");
    // Daemon not running.
    let gone = s._dir.path().join("nobody.sock");
    let (rc, _, err) = tpgctl(&gone, &["status"]);
    assert_eq!(rc, 3);
    assert!(
        err.contains("is the daemon running") && err.contains("nobody.sock"),
        "{err}"
    );
    // Plot of a missing file.
    let (rc, _, err) = tpgctl(
        &s.socket,
        &["plot", "/nonexistent.csv", "--out", "/tmp/x.png"],
    );
    assert_eq!(rc, 1);
    assert!(err.contains("/nonexistent.csv"), "{err}");
    assert!(
        s.backend.log.lock().unwrap().is_empty(),
        "an invalid request reached the backend"
    );
}

#[test]
fn malformed_lines_get_an_error_and_the_server_carries_on_for_several_clients() {
    let s = server();
    let mut a = UnixStream::connect(&s.socket).unwrap();
    let mut b = UnixStream::connect(&s.socket).unwrap();
    let mut ra = BufReader::new(a.try_clone().unwrap());
    let mut rb = BufReader::new(b.try_clone().unwrap());
    let mut line = String::new();
    for (req, want) in [
        ("this is not json\n", "bad_request"),
        ("{\"cmd\":\"fly\"}\n", "fly"),
        (
            "{\"cmd\":\"move\",\"finger\":9,\"position_mm\":1}\n",
            "finger = 9",
        ),
        (
            "{\"cmd\":\"move\",\"position_mm\":\"far\"}\n",
            "bad_request",
        ),
        ("{\"cmd\":\"debug_stall\",\"ms\":10}\n", "unavailable"),
        ("{\"cmd\":\"status\"}\n", "\"reply\":\"status\""),
    ] {
        a.write_all(req.as_bytes()).unwrap();
        line.clear();
        ra.read_line(&mut line).unwrap();
        assert!(line.contains(want), "{req:?} → {line}");
        // The other client is served in between.
        b.write_all(b"{\"cmd\":\"status\"}\n").unwrap();
        line.clear();
        rb.read_line(&mut line).unwrap();
        assert!(line.contains("\"reply\":\"status\""), "{line}");
    }
    // An over-long line is refused without killing the connection.
    let long = format!(
        "{{\"cmd\":\"status\",\"x\":\"{}\"}}\n",
        "a".repeat(api::MAX_LINE_BYTES + 10)
    );
    a.write_all(long.as_bytes()).unwrap();
    line.clear();
    ra.read_line(&mut line).unwrap();
    assert!(line.contains("longer than"), "{line}");
    a.write_all(b"{\"cmd\":\"status\"}\n").unwrap();
    line.clear();
    ra.read_line(&mut line).unwrap();
    assert!(line.contains("\"reply\":\"status\""), "{line}");
}
