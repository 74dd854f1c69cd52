//! The API server's connection rules (issue 11 items 1, 4, 11) against a backend that records
//! when each command ran: e-stop gets through while `max_clients` idle connections are held,
//! idle and half-sent connections are closed, a pipelined flood of moves stops executing once
//! its requests are older than `max_command_age`, and `tpgctl` piped into a closed pipe exits
//! quietly.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::process::{Command as Proc, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tpgd::service::api::{self, *};

/// Records each command with the time it ran; every command takes `delay`.
struct Timed {
    delay: Duration,
    ran: Mutex<Vec<(Instant, Command)>>,
}

impl Backend for Timed {
    fn status(&self) -> StatusReport {
        StatusReport {
            cycle: 1,
            t_s: 0.001,
            first_feedback: true,
            estop: false,
            fingers: Vec::new(),
            link: LinkReport::default(),
            mcu: Default::default(),
            rt: RtReport::default(),
            last_reload: None,
            config_file: None,
        }
    }

    async fn command(&self, cmd: Command) -> Result<Ack, ApiError> {
        tokio::time::sleep(self.delay).await;
        let mut ran = self.ran.lock().unwrap();
        ran.push((Instant::now(), cmd));
        Ok(Ack {
            command: "x".into(),
            id: ran.len() as u64,
            cycle: ran.len() as u64,
        })
    }

    async fn reload(&self) -> Result<ReloadReport, ApiError> {
        Err(ApiError::new(ErrorKind::Unavailable, "not in this test"))
    }

    async fn stats(&self) -> Result<StatsReport, ApiError> {
        Err(ApiError::new(ErrorKind::Unavailable, "not in this test"))
    }

    async fn record(
        &self,
        _seconds: f64,
        _format: tpgd::service::recorder::RecordFormat,
        _data: tokio::sync::mpsc::Sender<Vec<u8>>,
    ) -> Result<RecordSummary, ApiError> {
        Err(ApiError::new(ErrorKind::Unavailable, "not in this test"))
    }
}

struct Server {
    _rt: tokio::runtime::Runtime,
    _dir: tempfile::TempDir,
    socket: PathBuf,
    backend: Arc<Timed>,
}

fn server(opts: ServeOptions, delay: Duration) -> Server {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("tpgd.sock");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let backend = Arc::new(Timed {
        delay,
        ran: Mutex::new(Vec::new()),
    });
    let (tx, rx) = tokio::sync::watch::channel(false);
    let listener = rt.block_on(async { api::bind(&socket, 0o660) }).unwrap();
    let b = backend.clone();
    rt.spawn(async move {
        let _keep = tx;
        api::serve(listener, b, opts, rx).await
    });
    Server {
        _rt: rt,
        _dir: dir,
        socket,
        backend,
    }
}

fn tpgctl(s: &Server, args: &[&str]) -> (i32, String, String) {
    let out = Proc::new(env!("CARGO_BIN_EXE_tpgctl"))
        .arg("--socket")
        .arg(&s.socket)
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn read_reply(r: &mut BufReader<UnixStream>) -> serde_json::Value {
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line:?}"))
}

#[test]
fn estop_gets_through_while_max_clients_idle_connections_are_held() {
    let opts = ServeOptions {
        max_clients: 4,
        estop_slots: 2,
        ..ServeOptions::default()
    };
    let s = server(opts, Duration::ZERO);
    let held: Vec<UnixStream> = (0..4)
        .map(|_| UnixStream::connect(&s.socket).unwrap())
        .collect();
    // The held connections are served (each answers a status), so all four slots are taken.
    for c in &held {
        let mut w = c.try_clone().unwrap();
        w.write_all(b"{\"cmd\":\"status\"}\n").unwrap();
        let mut r = BufReader::new(c.try_clone().unwrap());
        assert_eq!(read_reply(&mut r)["reply"], "status");
    }
    let t0 = Instant::now();
    let (rc, out, err) = tpgctl(&s, &["estop"]);
    let took = t0.elapsed();
    assert_eq!(rc, 0, "tpgctl estop with every slot held: {err}");
    assert!(out.contains("applied at cycle"), "{out}");
    assert!(
        matches!(
            s.backend.ran.lock().unwrap().last(),
            Some((_, Command::Estop))
        ),
        "the e-stop did not reach the backend"
    );
    eprintln!("e-stop with 4 idle connections held: {took:?} (tpgctl start to exit)");
    // Anything else beyond max_clients is refused, naming why.
    let (rc, _, err) = tpgctl(&s, &["grip"]);
    assert_eq!(rc, 1);
    assert!(
        err.contains("api.max_clients = 4") && err.contains("only estop"),
        "{err}"
    );
    assert_eq!(s.backend.ran.lock().unwrap().len(), 1, "grip ran");
    drop(held);
}

#[test]
fn idle_and_half_sent_connections_are_closed() {
    let opts = ServeOptions {
        max_clients: 2,
        estop_slots: 1,
        idle_timeout: Duration::from_millis(300),
        request_timeout: Duration::from_millis(300),
        ..ServeOptions::default()
    };
    let s = server(opts, Duration::ZERO);
    let mut idle = UnixStream::connect(&s.socket).unwrap();
    let mut half = UnixStream::connect(&s.socket).unwrap();
    half.write_all(b"{\"cmd\":\"sta").unwrap();
    idle.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    half.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let t0 = Instant::now();
    let mut got = String::new();
    // The idle one is closed without a word (EOF), the half-sent one is told why.
    assert_eq!(idle.read_to_string(&mut got).unwrap(), 0, "{got}");
    let idle_closed = t0.elapsed();
    half.read_to_string(&mut got).unwrap();
    assert!(
        got.contains("api.request_timeout_ms") && got.contains("bad_request"),
        "{got}"
    );
    assert!(
        idle_closed >= Duration::from_millis(250) && idle_closed < Duration::from_secs(5),
        "{idle_closed:?}"
    );
    // Their slots are free again.
    let (rc, _, err) = tpgctl(&s, &["status"]);
    assert_eq!(rc, 0, "{err}");
    // A connection that keeps a request running is not idle: 600 ms of work > 300 ms idle.
    let slow = server(opts, Duration::from_millis(600));
    let (rc, _, err) = tpgctl(&slow, &["move", "10"]);
    assert_eq!(rc, 0, "{err}");
}

#[test]
fn a_pipelined_move_flood_stops_executing_when_its_requests_are_too_old() {
    let max_age = Duration::from_millis(200);
    let delay = Duration::from_millis(10);
    let opts = ServeOptions {
        max_command_age: max_age,
        ..ServeOptions::default()
    };
    let s = server(opts, delay);
    let c = UnixStream::connect(&s.socket).unwrap();
    let n = 300;
    let mut flood = String::new();
    for k in 0..n {
        flood.push_str(&format!(
            "{{\"cmd\":\"move\",\"position_mm\":{}}}\n",
            k % 70
        ));
    }
    // An e-stop at the end of the flood runs however old it is.
    flood.push_str("{\"cmd\":\"estop\"}\n");
    let mut w = c.try_clone().unwrap();
    w.write_all(flood.as_bytes()).unwrap();
    let sent = Instant::now();
    let mut r = BufReader::new(c);
    let (mut acks, mut expired, mut busy) = (0, 0, 0);
    for _ in 0..n {
        let v = read_reply(&mut r);
        match (v["reply"].as_str(), v["kind"].as_str()) {
            (Some("ack"), _) => acks += 1,
            (_, Some("expired")) => {
                expired += 1;
                let m = v["message"].as_str().unwrap();
                assert!(
                    m.contains("api.max_command_age_ms = 200") && m.contains("not executed"),
                    "{m}"
                );
            }
            (_, Some("busy")) => busy += 1,
            _ => panic!("{v}"),
        }
    }
    assert_eq!(read_reply(&mut r)["reply"], "ack", "the e-stop");
    let ran = s.backend.ran.lock().unwrap();
    assert!(matches!(ran.last(), Some((_, Command::Estop))));
    let moves: Vec<Instant> = ran
        .iter()
        .filter(|(_, c)| matches!(c, Command::Move { .. }))
        .map(|(t, _)| *t)
        .collect();
    let last = *moves.last().unwrap();
    let late = last.saturating_duration_since(sent);
    eprintln!(
        "{n} pipelined moves: {acks} ran, {expired} expired, {busy} refused busy; \
         last move ran {late:?} after the client stopped sending"
    );
    assert_eq!(moves.len(), acks);
    assert_eq!(acks + expired + busy, n);
    // Nothing older than max_age started: the last move began within max_age of the flood's
    // end, and took `delay`; slack for a loaded machine.
    assert!(
        late <= max_age + delay + Duration::from_millis(300),
        "a move ran {late:?} after the client stopped (max age {max_age:?})"
    );
    assert!(acks < n / 2, "{acks} of {n} ran: the backlog was executed");
}

#[test]
fn tpgctl_into_a_closed_pipe_exits_quietly() {
    let s = server(ServeOptions::default(), Duration::ZERO);
    // A pipe whose read end is closed: every write to it fails with EPIPE (and raises SIGPIPE),
    // as `tpgctl status | head` sees once head has exited.
    let (read_end, write_end) = std::io::pipe().unwrap();
    drop(read_end);
    for args in [&["status"][..], &["status", "--json"], &["move", "3"]] {
        let out = Proc::new(env!("CARGO_BIN_EXE_tpgctl"))
            .arg("--socket")
            .arg(&s.socket)
            .args(args)
            .stdout(write_end.try_clone().unwrap())
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !err.contains("panicked") && err.is_empty(),
            "{args:?}: {err}"
        );
        assert_eq!(
            out.status.code(),
            Some(0),
            "{args:?}: {:?} {err}",
            out.status
        );
    }
}
