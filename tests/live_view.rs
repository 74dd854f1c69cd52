//! Issue 13, item 1: the Foxglove live view of `tpgd --sim`, seen by an independent client
//! (tests/foxglove/client.py: Python `websockets` speaking the published `foxglove.websocket.v1`
//! protocol, not the daemon's SDK; the SDK negotiates it under the name `foxglove.sdk.v1`, and
//! refuses the old name, which the test pins down so that a change of either shows). It advertises the telemetry channels, streams finger 0 at the configured rate
//! with the advertised schema, retunes kp through a parameter (acknowledged, in status) and
//! refuses λ = 9 with the validation message; a client that stops reading changes no RT figure
//! and costs bounded memory; a port already taken stops the daemon naming `live.listen`.
//!
//! Without python3 and its `websockets` package the client tests skip, saying so; tools/test.sh
//! (CI) installs the package (tools/setup.sh) and sets `TPGD_REQUIRE_LIVE_CLIENT=1`, so there a
//! missing client fails instead.

mod live_daemon;

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use live_daemon::Daemon;
use serde_json::Value;
use tpgd::config::DEFAULT_CONFIG_TOML;

/// The default config with the live view on `listen`, decimation `decimation`.
fn live_config(listen: &str, decimation: u32) -> String {
    let on = DEFAULT_CONFIG_TOML
        .replace(
            "parameters (docs/operating.md \"Live view\"). Default false. restart.\nenabled = false",
            "parameters (docs/operating.md \"Live view\"). Default false. restart.\nenabled = true",
        )
        .replace(
            "listen = \"127.0.0.1:8765\"",
            &format!("listen = \"{listen}\""),
        )
        .replace(
            "decimation = 1\n# Period of the /tpgd/status",
            &format!("decimation = {decimation}\n# Period of the /tpgd/status"),
        );
    assert!(
        on.contains(
            "restart.\nenabled = true\n# Address and port, \"IP:PORT\". Default \"127.0.0.1:8765\""
        ),
        "config layout changed"
    );
    on
}

fn client_script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/foxglove/client.py")
}

/// Whether the Python client can run; if not, says why and where it does run (or fails, when
/// CI requires it).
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

/// The port the daemon logged (`live view listening on ws://IP:PORT`).
fn live_url(d: &mut Daemon) -> String {
    let mut url = None;
    d.wait_for("the live view", |d| {
        url = d.log_text().lines().find_map(|l| {
            let rest = l.split("live view listening on ").nth(1)?;
            Some(rest.split_whitespace().next()?.to_string())
        });
        url.is_some()
    });
    url.unwrap()
}

fn run_client(args: &[&str]) -> Value {
    let out = Command::new("python3")
        .arg(client_script())
        .args(args)
        .output()
        .expect("run python3");
    assert!(
        out.status.success(),
        "client {args:?} failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.lines().last().unwrap_or("")).expect("the client's JSON")
}

#[test]
fn a_foxglove_client_streams_a_finger_and_retunes_through_parameters() {
    if !client_available() {
        return;
    }
    let mut d = Daemon::start(&live_config("127.0.0.1:0", 1), &[]);
    let url = live_url(&mut d);
    assert_eq!(d.status()["fingers"][0]["controller"]["fopid"]["kp"], 0.001);
    let window_s = 3.0;
    let r = run_client(&[
        "check",
        &url,
        "--finger",
        "0",
        "--window-s",
        &window_s.to_string(),
        "--set",
        "finger.0.controller.fopid.kp=0.002",
    ]);
    assert_eq!(r["subprotocol"], "foxglove.sdk.v1", "{r}");
    let names = run_client(&["subprotocols", &url]);
    assert_eq!(names["foxglove.sdk.v1"]["accepted"], true, "{names}");
    assert_eq!(names["foxglove.websocket.v1"]["accepted"], false, "{names}");
    assert!(
        names["foxglove.websocket.v1"]["error"]
            .as_str()
            .unwrap()
            .contains("400"),
        "{names}"
    );
    assert!(
        r["capabilities"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c == "parameters"),
        "{r}"
    );
    // The shared telemetry channels, exactly.
    assert_eq!(
        r["topics"],
        serde_json::json!([
            "/tpgd/finger/0",
            "/tpgd/finger/1",
            "/tpgd/finger/2",
            "/tpgd/rt",
            "/tpgd/status"
        ]),
        "{r}"
    );
    assert_eq!(
        r["channel"],
        serde_json::json!({"topic": "/tpgd/finger/0", "encoding": "json",
            "schemaName": "tpgd.FingerSample", "schemaEncoding": "jsonschema"}),
        "{r}"
    );
    for field in [
        "reference_mm",
        "position_mm",
        "error_mm",
        "rho_mm",
        "eps",
        "valve_v",
        "pa_kpa",
        "pb_kpa",
        "mode",
        "fault",
    ] {
        assert!(
            r["schema_properties"]
                .as_array()
                .unwrap()
                .iter()
                .any(|p| p == field),
            "{field} not in the schema: {r}"
        );
    }
    assert_eq!(r["schema_errors"], serde_json::json!([]), "{r}");
    assert_eq!(r["other_subscription_messages"], 0, "{r}");
    // Every cycle (decimation 1 at 1 kHz): consecutive cycle numbers, and in wall time the
    // configured rate within a loaded machine's slack.
    assert_eq!(r["cycle_steps"], serde_json::json!([1]), "{r}");
    let rate = r["rate_hz"].as_f64().unwrap();
    assert!(
        (800.0..=1200.0).contains(&rate),
        "rate {rate} Hz, expected 1000: {r}"
    );
    let count = r["count"].as_u64().unwrap();
    let span = r["cycle_span"].as_u64().unwrap();
    assert_eq!(span + 1, count, "one message per cycle: {r}");

    // Parameters: the running values, then kp changed and acknowledged.
    let params = &r["parameters"];
    assert_eq!(params.as_object().unwrap().len(), 39, "{params}");
    assert_eq!(params["finger.0.controller.fopid.kp"], 0.001, "{params}");
    assert_eq!(
        r["set_answer"],
        serde_json::json!([{"name": "finger.0.controller.fopid.kp", "type": "float64", "value": 0.002}]),
        "{r}"
    );
    assert_eq!(r["set_statuses"], serde_json::json!([]), "{r}");
    let s = d.status();
    let last = &s["last_reload"];
    assert_eq!(last["trigger"], "parameters", "{s}");
    assert_eq!(last["applied"], true, "{s}");
    assert_eq!(last["retunes"][0]["finger"], 0, "{s}");
    assert_eq!(last["retunes"][0]["bumpless"], true, "{s}");
    assert_eq!(
        last["retunes"][0]["keys"],
        serde_json::json!(["finger[0].controller.fopid.kp"]),
        "{s}"
    );
    assert!(last["retunes"][0]["cycle"].as_u64().unwrap() > 0, "{s}");
    // The running controller is the new one, swapped at the acknowledged cycle.
    assert_eq!(s["fingers"][0]["controller"]["fopid"]["kp"], 0.002, "{s}");
    assert_eq!(
        s["fingers"][0]["retune_cycle"], last["retunes"][0]["cycle"],
        "{s}"
    );
    // λ = 9: refused with the validation message, the old value answered, nothing retuned.
    let r = run_client(&["set", &url, "finger.0.controller.fopid.lambda=9"]);
    let log = d.log_text();
    assert_eq!(
        r["answer"],
        serde_json::json!([{"name": "finger.0.controller.fopid.lambda", "type": "float64", "value": 1.0}]),
        "{r}"
    );
    let st = &r["statuses"];
    assert_eq!(st.as_array().unwrap().len(), 1, "{r}");
    assert_eq!(st[0]["level"], 2, "an error status: {r}");
    let msg = st[0]["message"].as_str().unwrap();
    assert!(
        msg.contains(
            "finger[0].controller.fopid.lambda = 9 is not allowed: expected an integral order in (0, 1]"
        ) && msg.contains("unchanged"),
        "{msg}"
    );
    let s = d.status();
    assert_eq!(s["last_reload"]["trigger"], "parameters", "{s}");
    assert_eq!(s["last_reload"]["applied"], false, "{s}");
    assert_eq!(s["fingers"][0]["controller"]["fopid"]["lambda"], 1.0, "{s}");
    assert_eq!(s["fingers"][0]["controller"]["fopid"]["kp"], 0.002, "{s}");
    assert!(log.contains("live view: setParameters refused"), "{log}");
    // The running configuration kept the good kp and λ; the retune is still the kp one.
    let again = run_client(&[
        "check",
        &url,
        "--window-s",
        "0.2",
        "--set",
        "finger.0.controller.fopid.kp=0.002",
    ]);
    assert_eq!(
        again["parameters"]["finger.0.controller.fopid.kp"], 0.002,
        "{again}"
    );
    assert_eq!(
        again["parameters"]["finger.0.controller.fopid.lambda"], 1.0,
        "{again}"
    );
    assert!(d.stop().success(), "{}", d.log_text());
}

/// Wake-latency and execution-time bins and counters between two `stats` copies.
struct Phase {
    wake_p99_us: f64,
    exec_p99_us: f64,
    overruns: u64,
    missed: u64,
    samples_dropped: u64,
}

fn bins(v: &Value, key: &str) -> Vec<u64> {
    v[key]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

fn p99(a: &[u64], b: &[u64]) -> f64 {
    let d: Vec<u64> = b
        .iter()
        .zip(a.iter().chain(std::iter::repeat(&0)))
        .map(|(y, x)| y - x)
        .collect();
    let n: u64 = d.iter().sum();
    let mut acc = 0;
    for (i, c) in d.iter().enumerate() {
        acc += c;
        if acc * 100 >= n * 99 {
            return i as f64;
        }
    }
    d.len() as f64
}

fn counter(v: &Value, key: &str) -> u64 {
    v["rt"][key].as_u64().unwrap_or(0)
}

fn phase(d: &Daemon, secs: f64) -> Phase {
    let (s0, st0) = (d.call(r#"{"cmd":"stats"}"#), d.status());
    std::thread::sleep(Duration::from_secs_f64(secs));
    let (s1, st1) = (d.call(r#"{"cmd":"stats"}"#), d.status());
    Phase {
        wake_p99_us: p99(
            &bins(&s0, "wake_latency_bins"),
            &bins(&s1, "wake_latency_bins"),
        ),
        exec_p99_us: p99(&bins(&s0, "exec_time_bins"), &bins(&s1, "exec_time_bins")),
        overruns: counter(&st1, "overruns") - counter(&st0, "overruns"),
        missed: counter(&st1, "missed_periods") - counter(&st0, "missed_periods"),
        samples_dropped: counter(&st1, "samples_dropped") - counter(&st0, "samples_dropped"),
    }
}

fn rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap()
}

fn spawn_client(args: &[&str]) -> Child {
    Command::new("python3")
        .arg(client_script())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

#[test]
fn a_stalled_client_changes_no_rt_figure_and_its_memory_is_bounded() {
    if !client_available() {
        return;
    }
    let mut d = Daemon::start(&live_config("127.0.0.1:0", 1), &[]);
    let url = live_url(&mut d);
    let pid = d.child.id();
    // Baseline, then a client that subscribes to everything and never reads, alternated so
    // that drift of the machine's load falls on both.
    let mut base = Vec::new();
    let mut stalled = Vec::new();
    base.push(phase(&d, 3.0));
    let mut client = spawn_client(&["stall", &url, "--hold-s", "60"]);
    {
        use std::io::BufRead;
        let mut line = String::new();
        std::io::BufReader::new(client.stdout.as_mut().unwrap())
            .read_line(&mut line)
            .unwrap();
        assert!(line.contains("\"stalled\": true"), "{line}");
    }
    // The server's queue for it fills (the SDK says so), then memory stays put.
    let t0 = Instant::now();
    while !d.log_text().contains("outbox for client") {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the stalled client's queue never filled:\n{}",
            d.log_text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let rss0 = rss_kib(pid);
    stalled.push(phase(&d, 3.0));
    stalled.push(phase(&d, 3.0));
    let rss1 = rss_kib(pid);
    let _ = client.kill();
    let _ = client.wait();
    base.push(phase(&d, 3.0));
    for (name, p) in [("base", &base), ("stalled", &stalled)] {
        for x in p.iter() {
            eprintln!(
                "{name}: wake p99 {} µs, exec p99 {} µs, overruns {}, missed {}, samples dropped {}",
                x.wake_p99_us, x.exec_p99_us, x.overruns, x.missed, x.samples_dropped
            );
        }
    }
    eprintln!("RSS while stalled: {rss0} KiB -> {rss1} KiB over 6 s");
    // 6 s at ~3 kHz of ~500-byte messages would be ~9 MB if queued without bound; the bound is
    // live.client_backlog (1024) messages, reached before rss0.
    assert!(rss1 < rss0 + 3 * 1024, "memory grew {rss0} -> {rss1} KiB");
    let worst_base = base.iter().map(|p| p.wake_p99_us).fold(0.0, f64::max);
    for p in &stalled {
        assert_eq!(p.samples_dropped, 0, "the RT side dropped samples");
        assert!(
            p.wake_p99_us <= 2.0 * worst_base + 100.0,
            "wake p99 {} µs with a stalled client vs {} µs without",
            p.wake_p99_us,
            worst_base
        );
        let base_overruns = base.iter().map(|p| p.overruns).max().unwrap_or(0);
        assert!(
            p.overruns <= base_overruns + 3,
            "overruns {} with a stalled client vs {} without",
            p.overruns,
            base_overruns
        );
    }
    assert!(d.stop().success(), "{}", d.log_text());
}

#[test]
fn a_port_already_taken_stops_the_daemon_naming_the_key() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tpgd.toml");
    std::fs::write(&config, live_config(&addr, 1)).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tpgd"))
        .args(["--sim", "--allow-non-rt", "--duration-s", "20", "--config"])
        .arg(&config)
        .arg("--socket")
        .arg(dir.path().join("tpgd.sock"))
        .env_remove("NOTIFY_SOCKET")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains(&format!("live.listen = \"{addr}\": cannot listen there")),
        "{err}"
    );
}
