//! The whole daemon's RT thread allocates (and frees) nothing while the service side works
//! around it: `tpgd --sim` in this process, with the Foxglove live view and the Prometheus
//! endpoint on, one Foxglove client streaming finger 0 and retuning through parameters (one
//! accepted, one refused), another subscribed to every channel and never reading, an MCAP
//! recording (`tpgctl record --format mcap`) running meanwhile, and the metrics scraped (issue 13, "The RT side allocates nothing with all three enabled and a client
//! connected").
//!
//! The counting global allocator (tests/counting_alloc) counts per thread; the daemon's RT
//! thread reads its own counters through `DaemonOptions::rt_probe` right before its first cycle
//! and right after its last (start-up allocates by design). The clients are
//! tests/foxglove/client.py (Python `websockets`); without it the test skips, saying so, except
//! under tools/test.sh (CI), which installs it and sets `TPGD_REQUIRE_LIVE_CLIENT=1`.

use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tpgd::config::DEFAULT_CONFIG_TOML;
use tpgd::daemon::{DaemonOptions, RtProbe, RtProbePoint};

mod counting_alloc;
use counting_alloc::{allocs, frees};

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn client_available() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import websockets"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        let why =
            "python3 with the `websockets` package is missing (bash tools/setup.sh installs it)";
        assert!(
            std::env::var("TPGD_REQUIRE_LIVE_CLIENT").as_deref() != Ok("1"),
            "{why}, and TPGD_REQUIRE_LIVE_CLIENT=1 requires it"
        );
        eprintln!("SKIPPED: {why}; tools/test.sh (CI) installs it and runs this test");
    }
    ok
}

fn scrape(port: u16) -> String {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[test]
fn the_rt_thread_allocates_nothing_with_the_live_view_clients_an_mcap_recording_and_metrics() {
    if !client_available() {
        return;
    }
    let (live, metrics) = (free_port(), free_port());
    let text = DEFAULT_CONFIG_TOML
        .replace(
            "parameters (docs/operating.md \"Live view\"). Default false. restart.\nenabled = false",
            "parameters (docs/operating.md \"Live view\"). Default false. restart.\nenabled = true",
        )
        .replace("listen = \"127.0.0.1:8765\"", &format!("listen = \"127.0.0.1:{live}\""))
        .replace(
            "GET /metrics (docs/operating.md \"Metrics\"). Default false. restart.\nenabled = false",
            "GET /metrics (docs/operating.md \"Metrics\"). Default false. restart.\nenabled = true",
        )
        .replace("listen = \"127.0.0.1:9464\"", &format!("listen = \"127.0.0.1:{metrics}\""));
    assert_eq!(
        text.matches("\nenabled = true").count(),
        2,
        "config layout changed"
    );
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tpgd.toml");
    std::fs::write(
        &config,
        text.replace(
            "record_dir = \"/var/lib/tpgd/records\"",
            &format!(
                "record_dir = {:?}",
                dir.path().join("rec").display().to_string()
            ),
        ),
    )
    .unwrap();

    // (allocations, frees) at the loop's start and end, read on the RT thread itself.
    let counts: Arc<[AtomicU64; 4]> = Arc::new(Default::default());
    let c = counts.clone();
    let probe = RtProbe(Arc::new(move |at| {
        let (a, f) = (allocs(), frees());
        let i = match at {
            RtProbePoint::LoopStart => 0,
            RtProbePoint::LoopEnd => 2,
        };
        c[i].store(a, Ordering::Relaxed);
        c[i + 1].store(f, Ordering::Relaxed);
    }));
    let opts = DaemonOptions {
        config: Some(config),
        sim: true,
        allow_non_rt: true,
        socket: Some(dir.path().join("tpgd.sock")),
        duration: Some(Duration::from_secs(120)),
        rt_probe: Some(probe),
        ..Default::default()
    };
    let operator = tpgd::service::backend::task(opts.overrides());
    let daemon = std::thread::spawn(move || tpgd::daemon::run_with(opts, vec![operator]));

    let url = format!("ws://127.0.0.1:{live}");
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", live)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the live view never listened"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/foxglove/client.py");
    let mut stalled = Command::new("python3")
        .arg(&script)
        .args(["stall", &url, "--hold-s", "60"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mcap_file = dir.path().join("during.mcap");
    let recording = Command::new(env!("CARGO_BIN_EXE_tpgctl"))
        .arg("--socket")
        .arg(dir.path().join("tpgd.sock"))
        .args(["record", "--seconds", "3", "--format", "mcap", "--out"])
        .arg(&mcap_file)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let check = Command::new("python3")
        .arg(&script)
        .args([
            "check",
            &url,
            "--window-s",
            "2",
            "--set",
            "finger.1.controller.fopid.kp=0.003",
            "--reject",
            "finger.1.controller.fopid.lambda=9",
        ])
        .output()
        .unwrap();
    let body = scrape(metrics);
    let recorded = recording.wait_with_output().unwrap();
    let _ = stalled.kill();
    let _ = stalled.wait();
    // Stop the in-process daemon as systemd would (the RT thread blocks the signal; the
    // service side takes it).
    // SAFETY: kill(2) on our own pid with a signal the daemon handles.
    unsafe { libc::kill(libc::getpid(), libc::SIGTERM) };
    let exit = daemon.join().unwrap().expect("the daemon ran");
    let out = String::from_utf8_lossy(&check.stdout);
    assert!(
        check.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let r: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert!(
        r["count"].as_u64().unwrap() > 1000,
        "the client streamed: {r}"
    );
    assert_eq!(r["set_answer"][0]["value"], 0.003, "{r}");
    assert_eq!(r["reject_statuses"][0]["level"], 2, "{r}");
    assert!(body.contains("tpgd_cycles_total"), "{body}");
    assert!(
        recorded.status.success(),
        "the MCAP recording: {}",
        String::from_utf8_lossy(&recorded.stderr)
    );
    let head = std::fs::read(&mcap_file).unwrap();
    assert!(
        head.starts_with(b"\x89MCAP0\r\n") && head.len() > 10_000,
        "an MCAP file of {} bytes",
        head.len()
    );
    let c: Vec<u64> = counts.iter().map(|x| x.load(Ordering::Relaxed)).collect();
    println!(
        "{} cycles; RT thread allocations {}, frees {}",
        exit.engine.cycles,
        c[2] - c[0],
        c[3] - c[1]
    );
    // The counter works on that thread: its start-up (set-up report, hand-over) allocated.
    assert!(c[0] > 0, "no allocation counted on the RT thread at all");
    assert!(exit.engine.cycles > 2000, "{} cycles", exit.engine.cycles);
    assert_eq!(c[2] - c[0], 0, "allocations on the RT thread");
    assert_eq!(c[3] - c[1], 0, "frees on the RT thread");
}
