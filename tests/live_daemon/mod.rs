//! Shared by the live tests (`reload_live`, `notify_daemon`, `tpgctl_live`): the real `tpgd --sim`
//! binary on a temp socket with a temp config, and a blocking JSON-lines client. Everything
//! polls for state with generous deadlines (a loaded 2-core machine), never sleeps and hopes.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Generous deadline for anything the daemon must do.
pub const DEADLINE: Duration = Duration::from_secs(20);

/// The default config text with the first `from` after the `finger`-th `[[finger]]` replaced.
pub fn edit_finger(text: &str, finger: usize, from: &str, to: &str) -> String {
    let start = text.match_indices("\n[[finger]]\n").nth(finger).unwrap().0;
    let at = start + text[start..].find(&format!("\n{from}")).unwrap() + 1;
    format!("{}{}{}", &text[..at], to, &text[at + from.len()..])
}

/// Writes `text` to `path` as editors do: a temp file renamed over it.
pub fn write_atomic(path: &Path, text: &str) {
    let tmp = path.with_extension("tmp~");
    std::fs::write(&tmp, text).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

/// A running `tpgd --sim`.
pub struct Daemon {
    pub child: Child,
    pub dir: tempfile::TempDir,
    pub socket: PathBuf,
    pub config: PathBuf,
    pub log: PathBuf,
}

impl Daemon {
    /// Starts `tpgd --sim --allow-non-rt --config <dir>/tpgd.toml --socket <dir>/tpgd.sock` with
    /// `config_text`, `TPGD_TEST_HOOKS=1` and `env`; waits for the socket to answer `status`.
    pub fn start(config_text: &str, env: &[(&str, String)]) -> Daemon {
        let dir = tempfile::tempdir().unwrap();
        let socket = dir.path().join("tpgd.sock");
        let config = dir.path().join("tpgd.toml");
        let log = dir.path().join("tpgd.log");
        // Recordings go to the test's directory (the default, /var/lib/tpgd/records, is the
        // unit's StateDirectory, absent here).
        let records = dir.path().join("records");
        let config_text = config_text.replace(
            "record_dir = \"/var/lib/tpgd/records\"",
            &format!("record_dir = {:?}", records.display().to_string()),
        );
        std::fs::write(&config, config_text).unwrap();
        // sd-notify only honours WATCHDOG_USEC with WATCHDOG_PID = its own pid (as systemd sets
        // it): a shell that execs tpgd gives it its own pid.
        let watchdog = env.iter().any(|(k, _)| *k == "WATCHDOG_USEC");
        let mut cmd = if watchdog {
            let mut c = Command::new("sh");
            c.args([
                "-c",
                "WATCHDOG_PID=$$ exec \"$0\" \"$@\"",
                env!("CARGO_BIN_EXE_tpgd"),
            ]);
            c
        } else {
            Command::new(env!("CARGO_BIN_EXE_tpgd"))
        };
        cmd.args(["--sim", "--allow-non-rt", "--log", "info,tpgd=debug"])
            .arg("--config")
            .arg(&config)
            .arg("--socket")
            .arg(&socket)
            .env("TPGD_TEST_HOOKS", "1")
            .env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC")
            .env_remove("WATCHDOG_PID")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let child = cmd.spawn().unwrap();
        let mut d = Daemon {
            child,
            dir,
            socket,
            config,
            log,
        };
        d.wait_for("the API socket", |d| {
            d.try_call(r#"{"cmd":"status"}"#).is_some()
        });
        d
    }

    /// The daemon's log so far (for assertion messages).
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Polls `cond` until it holds; panics with the log after [`DEADLINE`].
    pub fn wait_for(&mut self, what: &str, mut cond: impl FnMut(&mut Daemon) -> bool) {
        let t0 = Instant::now();
        loop {
            if cond(self) {
                return;
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                panic!(
                    "tpgd exited ({st}) waiting for {what}:\n{}",
                    self.log_text()
                );
            }
            assert!(
                t0.elapsed() < DEADLINE,
                "timed out waiting for {what}:\n{}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for `cond`; if a finger faults meanwhile (the in-process simulator can miss its
    /// 5 ms feedback deadline on a heavily loaded machine: `stale_feedback`), resets the faults
    /// and sends `resend` (the request the wait is about) again, saying so on stderr.
    pub fn wait_applied(&mut self, what: &str, resend: &str, mut cond: impl FnMut(&Value) -> bool) {
        let resend = resend.to_string();
        self.wait_for(what, |d| {
            let s = d.status();
            let faulted = (0..3).any(|i| s["fingers"][i]["state"].get("fault").is_some());
            if faulted && s["estop"] == false {
                eprintln!(
                    "note: a finger faulted ({}); reset and resend {resend}",
                    s["fingers"]
                );
                d.call(r#"{"cmd":"reset"}"#);
                d.call(&resend);
                return false;
            }
            cond(&s)
        });
    }

    /// One request line, one reply, on a new connection; `None` if it could not connect.
    pub fn try_call(&self, line: &str) -> Option<Value> {
        let s = UnixStream::connect(&self.socket).ok()?;
        s.set_read_timeout(Some(Duration::from_secs(90))).ok()?;
        let mut w = s.try_clone().ok()?;
        w.write_all(format!("{line}\n").as_bytes()).ok()?;
        let mut r = BufReader::new(s);
        let mut reply = String::new();
        r.read_line(&mut reply).ok()?;
        serde_json::from_str(&reply).ok()
    }

    /// As [`Daemon::try_call`], panicking when there is no reply.
    pub fn call(&self, line: &str) -> Value {
        self.try_call(line)
            .unwrap_or_else(|| panic!("no reply to {line}:\n{}", self.log_text()))
    }

    /// A blocking one-shot client on `socket` for use from another thread.
    pub fn client_only(socket: &Path) -> impl Fn(&str) -> Value {
        let socket = socket.to_path_buf();
        move |line: &str| {
            let s = UnixStream::connect(&socket).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(90))).unwrap();
            let mut w = s.try_clone().unwrap();
            w.write_all(format!("{line}\n").as_bytes()).unwrap();
            let mut reply = String::new();
            BufReader::new(s).read_line(&mut reply).unwrap();
            serde_json::from_str(&reply).unwrap()
        }
    }

    /// A blocking client for `record` (CSV) on `socket`: the `record_data` pieces joined, and
    /// the final reply.
    pub fn record_only(socket: &Path) -> impl Fn(f64) -> (String, Value) {
        let record = Self::record_as(socket, "csv");
        move |seconds: f64| {
            let (bytes, done) = record(seconds);
            (String::from_utf8(bytes).unwrap(), done)
        }
    }

    /// A blocking client for `record` in `format` ("csv", "mcap") on `socket`: the
    /// `record_data` pieces' bytes joined (base64 decoded where marked), and the final reply.
    pub fn record_as(socket: &Path, format: &str) -> impl Fn(f64) -> (Vec<u8>, Value) {
        let socket = socket.to_path_buf();
        let format = format.to_string();
        move |seconds: f64| {
            let s = UnixStream::connect(&socket).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(90))).unwrap();
            let mut w = s.try_clone().unwrap();
            w.write_all(
                format!("{{\"cmd\":\"record\",\"seconds\":{seconds},\"format\":\"{format}\"}}\n")
                    .as_bytes(),
            )
            .unwrap();
            let mut r = BufReader::new(s);
            let mut bytes = Vec::new();
            loop {
                let mut line = String::new();
                assert!(r.read_line(&mut line).unwrap() > 0, "closed mid-record");
                let v: Value = serde_json::from_str(&line).unwrap();
                match v["reply"].as_str() {
                    Some("record_data") => {
                        let d: tpgd::service::api::RecordData = serde_json::from_value(v).unwrap();
                        bytes.extend_from_slice(&d.bytes().unwrap());
                    }
                    _ => return (bytes, v),
                }
            }
        }
    }

    /// Runs the real `tpgctl` against this daemon's socket.
    pub fn tpgctl(&self, args: &[&str]) -> std::process::Output {
        Command::new(env!("CARGO_BIN_EXE_tpgctl"))
            .arg("--socket")
            .arg(&self.socket)
            .args(args)
            .output()
            .unwrap()
    }

    /// `status`.
    pub fn status(&self) -> Value {
        let s = self.call(r#"{"cmd":"status"}"#);
        assert_eq!(s["reply"], "status", "{s}");
        s
    }

    /// Sends a signal to the daemon.
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        let rc = unsafe { libc::kill(self.child.id() as i32, sig) };
        assert_eq!(rc, 0, "kill({sig})");
    }

    /// SIGTERM and wait for the exit status.
    pub fn stop(&mut self) -> std::process::ExitStatus {
        if let Ok(Some(st)) = self.child.try_wait() {
            return st;
        }
        self.signal(libc::SIGTERM);
        let t0 = Instant::now();
        loop {
            if let Ok(Some(st)) = self.child.try_wait() {
                return st;
            }
            if t0.elapsed() > DEADLINE {
                let _ = self.child.kill();
                panic!("tpgd did not stop on SIGTERM:\n{}", self.log_text());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
