//! Issue 13, item 3: `tpgd --sim` with `[metrics]` on serves `GET /metrics`, which an
//! independent Prometheus text-format parser (the `prometheus-parse` crate) reads: the documented
//! names with their types, counters that move while the loop runs, faults by reason, reloads by
//! outcome; other paths and methods are refused, and a port already taken stops the daemon with
//! a message naming `metrics.listen`.

mod live_daemon;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use live_daemon::{edit_finger, write_atomic, Daemon};
use prometheus_parse::{Sample, Scrape, Value};
use tpgd::config::DEFAULT_CONFIG_TOML;

/// The default config with the endpoint on a free loopback port and fresh histograms every
/// 100 ms.
fn metrics_config(listen: &str) -> String {
    let on = DEFAULT_CONFIG_TOML
        .replace(
            "[metrics]\n# The Prometheus endpoint, GET /metrics (docs/operating.md \"Metrics\"). Default false. restart.\nenabled = false",
            "[metrics]\nenabled = true",
        )
        .replace(
            "listen = \"127.0.0.1:9464\"",
            &format!("listen = \"{listen}\""),
        )
        .replace("stats_interval_ms = 1000", "stats_interval_ms = 100");
    assert!(
        on.contains("[metrics]\nenabled = true"),
        "config layout changed"
    );
    on
}

/// The address the daemon logged (`metrics endpoint listening on http://ADDR/metrics`).
fn endpoint(d: &mut Daemon) -> SocketAddr {
    let mut addr = None;
    d.wait_for("the metrics endpoint", |d| {
        addr = d.log_text().lines().find_map(|l| {
            let rest = l.split("metrics endpoint listening on http://").nth(1)?;
            rest.split("/metrics").next()?.parse().ok()
        });
        addr.is_some()
    });
    addr.unwrap()
}

/// One HTTP/1.1 request; (status code, headers lower-cased, body).
fn http(addr: SocketAddr, method: &str, path: &str) -> (u16, String, String) {
    let mut s = TcpStream::connect(addr).expect("connect to the metrics endpoint");
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = String::new();
    s.read_to_string(&mut raw).unwrap();
    let (head, body) = raw.split_once("\r\n\r\n").expect("an HTTP response");
    let code = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    (code, head.to_ascii_lowercase(), body.to_string())
}

struct Metrics {
    scrape: Scrape,
}

impl Metrics {
    fn get(addr: SocketAddr) -> Metrics {
        let (code, head, body) = http(addr, "GET", "/metrics");
        assert_eq!(code, 200, "{head}\n{body}");
        assert!(
            head.contains("content-type: text/plain; version=0.0.4"),
            "{head}"
        );
        let scrape = Scrape::parse(body.lines().map(|l| Ok(l.to_string()))).unwrap();
        Metrics { scrape }
    }

    fn samples(&self, name: &str) -> Vec<&Sample> {
        self.scrape
            .samples
            .iter()
            .filter(|s| s.metric == name)
            .collect()
    }

    fn one(&self, name: &str, labels: &[(&str, &str)]) -> &Sample {
        let found: Vec<_> = self
            .samples(name)
            .into_iter()
            .filter(|s| labels.iter().all(|(k, v)| s.labels.get(k) == Some(v)))
            .collect();
        assert_eq!(found.len(), 1, "{name}{labels:?}: {found:?}");
        found[0]
    }

    fn counter(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        match self.one(name, labels).value {
            Value::Counter(v) => v,
            ref other => panic!("{name} is not a counter: {other:?}"),
        }
    }

    fn gauge(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        match self.one(name, labels).value {
            Value::Gauge(v) => v,
            ref other => panic!("{name} is not a gauge: {other:?}"),
        }
    }

    /// A histogram's (le → cumulative count); `+Inf` included.
    fn histogram(&self, name: &str) -> Vec<(f64, f64)> {
        match &self.one(name, &[]).value {
            Value::Histogram(b) => b.iter().map(|c| (c.less_than, c.count)).collect(),
            other => panic!("{name} is not a histogram: {other:?}"),
        }
    }
}

fn total(h: &[(f64, f64)]) -> f64 {
    h.iter()
        .find(|(le, _)| le.is_infinite())
        .map(|(_, n)| *n)
        .unwrap_or(0.0)
}

#[test]
fn the_endpoint_serves_typed_metrics_that_move() {
    let text = metrics_config("127.0.0.1:0");
    let mut d = Daemon::start(&text, &[]);
    let addr = endpoint(&mut d);
    assert!(addr.ip().is_loopback());

    let a = Metrics::get(addr);
    // Every documented family is there with its type (docs/operating.md "Metrics").
    for name in [
        "tpgd_cycles_total",
        "tpgd_overruns_total",
        "tpgd_missed_periods_total",
        "tpgd_link_frames_received_total",
        "tpgd_link_frames_sent_total",
        "tpgd_link_recoveries_total",
        "tpgd_retunes_total",
    ] {
        a.counter(name, &[]);
    }
    for name in ["tpgd_overrun_fault", "tpgd_link_problem", "tpgd_estop"] {
        a.gauge(name, &[]);
    }
    for kind in ["bad_crc", "bad_cobs", "duplicate_seq"] {
        a.counter("tpgd_link_receive_errors_total", &[("kind", kind)]);
    }
    for outcome in ["applied", "partly_applied", "rejected"] {
        assert_eq!(
            a.counter("tpgd_reloads_total", &[("outcome", outcome)]),
            0.0
        );
    }
    for f in ["0", "1", "2"] {
        a.counter("tpgd_bound_exits_total", &[("finger", f)]);
        a.counter("tpgd_bound_reopens_total", &[("finger", f)]);
        let modes: f64 = ["idle", "tracking", "open_loop", "fault"]
            .iter()
            .map(|m| a.gauge("tpgd_finger_mode", &[("finger", f), ("mode", m)]))
            .sum();
        assert_eq!(modes, 1.0, "exactly one mode per finger");
        assert_eq!(
            a.counter(
                "tpgd_finger_faults_total",
                &[("finger", f), ("reason", "e_stop")]
            ),
            0.0
        );
    }
    let wake_a = a.histogram("tpgd_wake_latency_seconds");
    let exec_a = a.histogram("tpgd_exec_time_seconds");
    assert!(total(&exec_a) > 0.0, "{exec_a:?}");
    // Cumulative buckets, ascending bounds, in seconds.
    for h in [&wake_a, &exec_a] {
        assert!(
            h.windows(2).all(|w| w[0].0 < w[1].0 && w[0].1 <= w[1].1),
            "{h:?}"
        );
        assert!(h.iter().any(|(le, _)| (*le - 0.001).abs() < 1e-12), "{h:?}");
    }

    // Counters move while the loop runs (histograms are refreshed every 100 ms here).
    let cycles_a = a.counter("tpgd_cycles_total", &[]);
    let frames_a = a.counter("tpgd_link_frames_received_total", &[]);
    d.wait_for("the cycle counter to advance by 500", |_| {
        Metrics::get(addr).counter("tpgd_cycles_total", &[]) > cycles_a + 500.0
    });
    let b = Metrics::get(addr);
    assert!(b.counter("tpgd_link_frames_received_total", &[]) > frames_a);
    assert!(total(&b.histogram("tpgd_wake_latency_seconds")) > total(&wake_a));
    assert!(total(&b.histogram("tpgd_exec_time_seconds")) > total(&exec_a));

    // An applied and a rejected reload are counted by outcome.
    let applied = edit_finger(&text, 1, "kp = 0.001", "kp = 0.002");
    write_atomic(&d.config, &applied);
    let r = d.call(r#"{"cmd":"reload"}"#);
    assert_eq!(r["applied"], true, "{r}");
    let bad = edit_finger(&applied, 2, "lambda = 1.0", "lambda = 9.0");
    write_atomic(&d.config, &bad);
    let r = d.call(r#"{"cmd":"reload"}"#);
    assert_eq!(r["applied"], false, "{r}");
    let c = Metrics::get(addr);
    assert_eq!(
        c.counter("tpgd_reloads_total", &[("outcome", "applied")]),
        1.0
    );
    assert_eq!(
        c.counter("tpgd_reloads_total", &[("outcome", "rejected")]),
        1.0
    );
    assert_eq!(c.counter("tpgd_retunes_total", &[]), 1.0);

    // An e-stop faults every finger: mode and faults by reason.
    let r = d.call(r#"{"cmd":"estop"}"#);
    assert_eq!(r["reply"], "ack", "{r}");
    d.wait_for("the e-stop faults in the metrics", |_| {
        let m = Metrics::get(addr);
        ["0", "1", "2"].iter().all(|f| {
            m.counter(
                "tpgd_finger_faults_total",
                &[("finger", f), ("reason", "e_stop")],
            ) == 1.0
                && m.gauge("tpgd_finger_mode", &[("finger", f), ("mode", "fault")]) == 1.0
        })
    });
    assert_eq!(Metrics::get(addr).gauge("tpgd_estop", &[]), 1.0);

    // Only GET/HEAD /metrics.
    let (code, _, body) = http(addr, "GET", "/");
    assert_eq!(code, 404);
    assert!(body.contains("/metrics"), "{body}");
    let (code, head, _) = http(addr, "POST", "/metrics");
    assert_eq!(code, 405);
    assert!(head.contains("allow: get, head"), "{head}");
    assert!(d.stop().success(), "{}", d.log_text());
}

#[test]
fn a_taken_port_stops_the_daemon_naming_the_key() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tpgd.toml");
    std::fs::write(&config, metrics_config(&format!("127.0.0.1:{port}"))).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tpgd"))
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
        err.contains(&format!(
            "metrics.listen = \"127.0.0.1:{port}\": cannot listen"
        )),
        "{err}"
    );
    drop(taken);
}

#[test]
fn metrics_are_off_by_default() {
    let c = tpgd::config::CheckedConfig::embedded().unwrap();
    assert!(!c.metrics.enabled);
    assert!(c.metrics.listen_addr().unwrap().ip().is_loopback());
}

#[test]
fn scrapes_within_stats_interval_ms_reuse_one_histogram_copy() {
    // One copy per minute: however often Prometheus scrapes, the RT loop is asked once.
    let text = metrics_config("127.0.0.1:0")
        .replace("stats_interval_ms = 100", "stats_interval_ms = 60000");
    let mut d = Daemon::start(&text, &[]);
    let addr = endpoint(&mut d);
    let first = Metrics::get(addr);
    let copied_at = first.gauge("tpgd_histogram_cycle", &[]);
    let cycles = first.counter("tpgd_cycles_total", &[]);
    d.wait_for("200 more cycles", |_| {
        Metrics::get(addr).counter("tpgd_cycles_total", &[]) > cycles + 200.0
    });
    let later = Metrics::get(addr);
    assert_eq!(later.gauge("tpgd_histogram_cycle", &[]), copied_at);
    assert_eq!(
        total(&later.histogram("tpgd_exec_time_seconds")),
        total(&first.histogram("tpgd_exec_time_seconds"))
    );
    assert_eq!(later.counter("tpgd_stats_errors_total", &[]), 0.0);
    assert!(d.stop().success(), "{}", d.log_text());
}
