//! `tpgctl identify`: a bounded identification experiment on one finger through the running
//! daemon (issue 12 item 3; docs/operating.md "Identification").
//!
//! Everything goes through the ordinary API: closed-loop `trajectory` steps both ways at several
//! amplitudes about a centre inside the soft limits, short open-loop valve pulses and a slow
//! open-loop chirp about the finger's null (`excite`, guarded on the RT thread by its stroke
//! window and speed limit, the finger re-centred in closed loop before each), all recorded by
//! one `record` request: the standard recording (docs/recording.md), one row per period per
//! finger, `valve_v` the setpoint sent. Beside the CSV a sidecar `FILE.json` names the segments
//! on the rows' `t_s` clock: `{"finger":N,"period_s":..,"segments":[{"kind":"step"|"pulse"|
//! "chirp"|"settle","t0_s":..,"t1_s":..,...}]}`.
//!
//! Safe by construction: refused on a finger in a fault or with the e-stop latched; the daemon
//! checks every step against the soft limits and `[motion]` before acknowledging it; an open-loop
//! segment a guard ends (window, speed) is kept as data and the experiment goes on from the
//! hold; any fault (or a refused command) ends the experiment at once, the finger left in its
//! stop reaction, with the reason printed.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Serialize;

use crate::control::excite::{ProgramSegment, ValveProgram};
use crate::finger::FingerState;
use crate::service::api::{self, ClientError, Reply, Request, StatusReport, Trajectory};
use crate::service::outfile::OutputFile;

/// The experiment's parameters (`tpgctl identify` options).
#[derive(Debug, Clone, PartialEq)]
pub struct IdentifyOptions {
    /// The finger, 0–2.
    pub finger: usize,
    /// The centre of the steps and where the open-loop segments start, mm.
    pub centre_mm: f64,
    /// Step amplitudes, mm: each is stepped to centre + a, back, centre − a, back.
    pub step_amplitudes_mm: Vec<f64>,
    /// How long each step is held, s.
    pub step_hold_s: f64,
    /// Pulse heights from the null, V: each is pulsed once each way.
    pub pulse_v: Vec<f64>,
    /// Pulse length, s.
    pub pulse_s: f64,
    /// Time at the null after a pulse (still open loop), s.
    pub pulse_rest_s: f64,
    /// Closed-loop settling at the centre before each open-loop segment, s.
    pub recentre_s: f64,
    /// Chirp amplitude from the null, V (0: no chirp).
    pub chirp_v: f64,
    /// Chirp start and end frequency, Hz.
    pub chirp_hz: (f64, f64),
    /// Chirp length, s.
    pub chirp_s: f64,
    /// The open-loop segments' speed guard, mm/s.
    pub max_speed_mm_s: f64,
    /// The open-loop segments' window margin inside the soft limits, mm.
    pub margin_mm: f64,
}

impl Default for IdentifyOptions {
    fn default() -> Self {
        Self {
            finger: 0,
            centre_mm: 37.5,
            step_amplitudes_mm: vec![5.0, 10.0, 20.0],
            step_hold_s: 1.2,
            pulse_v: vec![0.6, 1.2],
            pulse_s: 0.04,
            pulse_rest_s: 0.6,
            recentre_s: 1.0,
            chirp_v: 0.25,
            chirp_hz: (1.0, 6.0),
            chirp_s: 4.0,
            max_speed_mm_s: 400.0,
            margin_mm: 5.0,
        }
    }
}

/// The longest experiment, s (one `record` request, [`api::MAX_RECORD_S`], less slack).
pub const MAX_EXPERIMENT_S: f64 = api::MAX_RECORD_S - RECORD_SLACK_S;

/// Recording time beyond the planned experiment, s (start-up and request latencies).
const RECORD_SLACK_S: f64 = 3.0;

/// How often the experiment polls `status` while it waits, s.
const POLL_S: f64 = 0.02;

/// Why the experiment did not run or did not finish.
#[derive(Debug, thiserror::Error)]
pub enum IdentifyError {
    /// An option is out of range (the message names it).
    #[error("{0}")]
    Options(String),
    /// The finger cannot be identified now (fault, e-stop, no feedback).
    #[error("finger {finger}: {why}")]
    Refused {
        /// Which finger.
        finger: usize,
        /// Why.
        why: String,
    },
    /// The daemon refused a request of the experiment.
    #[error("{during}: the daemon refused it: {error}")]
    Api {
        /// The part of the experiment.
        during: String,
        /// The daemon's error.
        error: api::ApiError,
    },
    /// The finger faulted (or the e-stop latched) during the experiment: it was stopped.
    #[error("{during}: finger {finger} {what}; the experiment was stopped, the finger is in its stop reaction")]
    Fault {
        /// The part of the experiment.
        during: String,
        /// Which finger.
        finger: usize,
        /// The fault.
        what: String,
    },
    /// Talking to the daemon failed.
    #[error("{during}: {source}")]
    Client {
        /// The part of the experiment.
        during: String,
        /// The error.
        #[source]
        source: ClientError,
    },
    /// The recording failed.
    #[error("recording: {0}")]
    Record(String),
    /// Writing the output failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

/// One named part of the experiment, on the recording's `t_s` clock.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentMark {
    /// `settle`, `step`, `pulse` or `chirp`.
    pub kind: &'static str,
    /// Start, s (the cycle that applied its request × the period).
    pub t0_s: f64,
    /// End, s.
    pub t1_s: f64,
    /// Closed loop (a step's target, mm) or open loop (false).
    pub closed_loop: bool,
    /// A step's target, mm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub to_mm: Option<f64>,
    /// A pulse's height or a chirp's amplitude from the null, V.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub v: Option<f64>,
    /// How an open-loop segment ended (`completed`, `window`, `speed`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub end: Option<String>,
}

/// The sidecar `FILE.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sidecar {
    /// The finger identified.
    pub finger: usize,
    /// The control period, s.
    pub period_s: f64,
    /// The recording it describes (the CSV's file name).
    pub record: String,
    /// The parts of the experiment, in order.
    pub segments: Vec<SegmentMark>,
}

/// What a finished experiment produced.
#[derive(Debug, Clone, PartialEq)]
pub struct IdentifySummary {
    /// Rows in the recording.
    pub rows: u64,
    /// The experiment's length, s (first to last segment).
    pub experiment_s: f64,
    /// The sidecar.
    pub sidecar: Sidecar,
    /// Where it was written.
    pub sidecar_path: PathBuf,
}

impl IdentifyOptions {
    /// Checks the options; the message names the `tpgctl identify` option.
    pub fn validate(&self) -> Result<(), IdentifyError> {
        let bad = |opt: &str, v: &dyn std::fmt::Debug, allowed: &str| {
            Err(IdentifyError::Options(format!(
                "--{opt} = {v:?}: allowed {allowed}"
            )))
        };
        if self.finger >= api::FINGERS {
            return bad("finger", &self.finger, "0, 1 or 2");
        }
        if !self.centre_mm.is_finite() {
            return bad("centre-mm", &self.centre_mm, "a finite stroke");
        }
        if self
            .step_amplitudes_mm
            .iter()
            .any(|a| !(a.is_finite() && *a > 0.0))
        {
            return bad("step-mm", &self.step_amplitudes_mm, "amplitudes > 0 mm");
        }
        if self
            .pulse_v
            .iter()
            .any(|v| !(v.is_finite() && *v > 0.0 && *v <= 5.0))
        {
            return bad("pulse-v", &self.pulse_v, "heights in (0, 5] V");
        }
        for (opt, v) in [
            ("step-hold-s", self.step_hold_s),
            ("pulse-s", self.pulse_s),
            ("pulse-rest-s", self.pulse_rest_s),
            ("recentre-s", self.recentre_s),
            ("chirp-s", self.chirp_s),
            ("max-speed-mm-s", self.max_speed_mm_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(opt, &v, "> 0");
            }
        }
        if !(self.chirp_v.is_finite() && (0.0..=5.0).contains(&self.chirp_v)) {
            return bad("chirp-v", &self.chirp_v, "[0, 5] V (0: no chirp)");
        }
        // The open-loop programs themselves, as the daemon will check them.
        for p in self.programs() {
            p.validate()
                .map_err(|e| IdentifyError::Options(format!("an open-loop segment: {e}")))?;
        }
        let planned = self.planned_s();
        if planned > MAX_EXPERIMENT_S {
            return Err(IdentifyError::Options(format!(
                "the experiment would take {planned:.1} s, over {MAX_EXPERIMENT_S} s (one \
                 recording): fewer --step-mm / --pulse-v, or shorter --step-hold-s / --chirp-s"
            )));
        }
        Ok(())
    }

    /// The planned length, s (waits only; each request adds a few ms).
    pub fn planned_s(&self) -> f64 {
        let steps = self.step_amplitudes_mm.len() as f64 * 4.0 * self.step_hold_s;
        let pulses =
            self.pulse_v.len() as f64 * 2.0 * (self.recentre_s + self.pulse_s + self.pulse_rest_s);
        let chirp = if self.chirp_v > 0.0 {
            self.recentre_s + self.chirp_s
        } else {
            0.0
        };
        self.recentre_s + steps + pulses + chirp + self.recentre_s
    }

    fn program(&self, segments: Vec<ProgramSegment>) -> ValveProgram {
        let mut p = ValveProgram::relative(segments);
        p.max_speed_mm_s = self.max_speed_mm_s;
        p.margin_mm = self.margin_mm;
        p
    }

    fn pulse(&self, v: f64) -> ValveProgram {
        self.program(vec![
            ProgramSegment::Hold {
                v,
                duration_s: self.pulse_s,
            },
            ProgramSegment::Hold {
                v: 0.0,
                duration_s: self.pulse_rest_s,
            },
        ])
    }

    fn chirp(&self) -> ValveProgram {
        self.program(vec![ProgramSegment::Chirp {
            centre_v: 0.0,
            amplitude_v: self.chirp_v,
            f0_hz: self.chirp_hz.0,
            f1_hz: self.chirp_hz.1,
            duration_s: self.chirp_s,
        }])
    }

    fn programs(&self) -> Vec<ValveProgram> {
        let mut v: Vec<_> = self
            .pulse_v
            .iter()
            .flat_map(|&p| [self.pulse(p), self.pulse(-p)])
            .collect();
        if self.chirp_v > 0.0 {
            v.push(self.chirp());
        }
        v
    }
}

/// `t_s` rounded to whole µs (the rows' clock is cycle × period; no float noise in the file).
fn whole_us(t_s: f64) -> f64 {
    (t_s * 1e6).round() / 1e6
}

/// The sidecar's path for the recording at `out`: `out` + `.json`.
pub fn sidecar_path(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".json");
    PathBuf::from(s)
}

/// The experiment against the daemon on `socket`; the recording goes to `out` (already
/// created, [`OutputFile::create`]) at `out_path`, its sidecar beside it. `progress` is told
/// each part as it starts.
pub async fn run(
    socket: &Path,
    opts: &IdentifyOptions,
    out: OutputFile,
    out_path: &Path,
    progress: &mut dyn FnMut(&str),
) -> Result<IdentifySummary, IdentifyError> {
    opts.validate()?;
    let i = opts.finger;
    let s = status(socket, "before the experiment").await?;
    let f = &s.fingers[i];
    if let FingerState::Fault(_) = f.state {
        return Err(IdentifyError::Refused {
            finger: i,
            why: format!(
                "is in a fault ({}): find the cause and reset it first",
                f.fault.as_deref().unwrap_or("?")
            ),
        });
    }
    if s.estop {
        return Err(IdentifyError::Refused {
            finger: i,
            why: "the e-stop is latched: reset it first".into(),
        });
    }
    if f.position_mm.is_none() {
        return Err(IdentifyError::Refused {
            finger: i,
            why: "no position feedback yet".into(),
        });
    }
    // The control period from the status clock (t_s = (cycle − 1) · period).
    let period_s = if s.cycle > 1 {
        ((s.t_s / (s.cycle - 1) as f64) * 1e6).round() * 1e-6
    } else {
        1e-3
    };
    let seconds = (opts.planned_s() + RECORD_SLACK_S).min(api::MAX_RECORD_S);
    let recording = tokio::spawn(record(socket.to_path_buf(), seconds, out));
    // The recording's first row is the cycle its request reached the daemon; give it a moment.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut e = Experiment {
        socket,
        finger: i,
        period_s,
        marks: Vec::new(),
    };
    let result = e.play(opts, progress).await;
    if let Err(err) = result {
        recording.abort();
        return Err(err);
    }
    if recording.is_finished() {
        // Its rows end before the experiment did: the sidecar would name parts not recorded.
        let _ = recording.await;
        return Err(IdentifyError::Record(format!(
            "the experiment outlasted its {seconds:.1} s recording (a loaded machine, slow \
             answers): the recording ends first and no sidecar was written; try again or shorten it"
        )));
    }
    let rows = match recording.await {
        Ok(r) => r?,
        Err(j) => return Err(IdentifyError::Record(j.to_string())),
    };
    let experiment_s = match (e.marks.first(), e.marks.last()) {
        (Some(a), Some(b)) => b.t1_s - a.t0_s,
        _ => 0.0,
    };
    let sidecar = Sidecar {
        finger: i,
        period_s,
        record: out_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        segments: e.marks,
    };
    let sidecar_path = sidecar_path(out_path);
    let text = serde_json::to_string_pretty(&sidecar)
        .map_err(|e| IdentifyError::Record(format!("encoding the sidecar: {e}")))?;
    std::fs::write(&sidecar_path, text + "\n").map_err(|source| IdentifyError::Io {
        path: sidecar_path.clone(),
        source,
    })?;
    Ok(IdentifySummary {
        rows,
        experiment_s,
        sidecar,
        sidecar_path,
    })
}

/// The `record` request, streamed into `out`; committed when it ends well. Returns the rows.
async fn record(socket: PathBuf, seconds: f64, mut out: OutputFile) -> Result<u64, IdentifyError> {
    use std::io::Write as _;
    let reply = api::call_streaming(&socket, &Request::Record { seconds }, |piece| {
        out.write_all(piece.as_bytes())
    })
    .await;
    match reply {
        Ok(Reply::Record(sum)) => {
            out.commit()
                .map_err(|e| IdentifyError::Record(format!("writing the file: {e}")))?;
            Ok(sum.rows)
        }
        Ok(Reply::Error(e)) => Err(IdentifyError::Record(format!("refused: {e}"))),
        Ok(other) => Err(IdentifyError::Record(format!("unexpected reply {other:?}"))),
        Err(e) => Err(IdentifyError::Record(e.to_string())),
    }
}

async fn status(socket: &Path, during: &str) -> Result<StatusReport, IdentifyError> {
    match api::call(socket, &Request::Status {}).await {
        Ok(Reply::Status(s)) => Ok(s),
        Ok(Reply::Error(error)) => Err(IdentifyError::Api {
            during: during.into(),
            error,
        }),
        Ok(other) => Err(IdentifyError::Record(format!(
            "unexpected reply to status: {other:?}"
        ))),
        Err(source) => Err(IdentifyError::Client {
            during: during.into(),
            source,
        }),
    }
}

struct Experiment<'a> {
    socket: &'a Path,
    finger: usize,
    period_s: f64,
    marks: Vec<SegmentMark>,
}

impl Experiment<'_> {
    async fn play(
        &mut self,
        o: &IdentifyOptions,
        progress: &mut dyn FnMut(&str),
    ) -> Result<(), IdentifyError> {
        let c = o.centre_mm;
        progress(&format!("settle at {c} mm (closed loop)"));
        self.step("settle", c, o.recentre_s).await?;
        for &a in &o.step_amplitudes_mm {
            progress(&format!("steps of ±{a} mm about {c} mm (closed loop)"));
            for to in [c + a, c, c - a, c] {
                self.step("step", to, o.step_hold_s).await?;
            }
        }
        for &v in &o.pulse_v {
            for v in [v, -v] {
                progress(&format!(
                    "valve pulse {v:+} V from the null for {} s (open loop)",
                    o.pulse_s
                ));
                self.step("settle", c, o.recentre_s).await?;
                self.open_loop("pulse", v, o.pulse(v)).await?;
            }
        }
        if o.chirp_v > 0.0 {
            progress(&format!(
                "chirp ±{} V from the null, {} → {} Hz over {} s (open loop)",
                o.chirp_v, o.chirp_hz.0, o.chirp_hz.1, o.chirp_s
            ));
            self.step("settle", c, o.recentre_s).await?;
            self.open_loop("chirp", o.chirp_v, o.chirp()).await?;
        }
        progress(&format!("back to {c} mm (closed loop)"));
        self.step("settle", c, o.recentre_s).await
    }

    /// Sends `request`; the cycle that applied it, as `t_s`.
    async fn send(&self, request: Request, during: &str) -> Result<f64, IdentifyError> {
        match api::call(self.socket, &request).await {
            Ok(Reply::Ack(a)) => Ok(whole_us(a.cycle as f64 * self.period_s)),
            Ok(Reply::Error(error)) => {
                // A refusal because the finger faulted is that fault.
                self.check(during).await?;
                Err(IdentifyError::Api {
                    during: during.into(),
                    error,
                })
            }
            Ok(other) => Err(IdentifyError::Record(format!(
                "unexpected reply to {}: {other:?}",
                request.name()
            ))),
            Err(source) => Err(IdentifyError::Client {
                during: during.into(),
                source,
            }),
        }
    }

    /// The finger's status; a fault or a latched e-stop is an error.
    async fn check(&self, during: &str) -> Result<StatusReport, IdentifyError> {
        let s = status(self.socket, during).await?;
        let f = &s.fingers[self.finger];
        let what = match f.state {
            FingerState::Fault(_) => {
                Some(format!("faulted ({})", f.fault.as_deref().unwrap_or("?")))
            }
            _ if s.estop => Some("was e-stopped".to_string()),
            _ => None,
        };
        match what {
            Some(what) => Err(IdentifyError::Fault {
                during: during.into(),
                finger: self.finger,
                what,
            }),
            None => Ok(s),
        }
    }

    /// Waits `seconds`, checking the finger every poll.
    async fn wait(&self, seconds: f64, during: &str) -> Result<StatusReport, IdentifyError> {
        let until = tokio::time::Instant::now() + Duration::from_secs_f64(seconds);
        loop {
            let s = self.check(during).await?;
            let now = tokio::time::Instant::now();
            if now >= until {
                return Ok(s);
            }
            tokio::time::sleep((until - now).min(Duration::from_secs_f64(POLL_S))).await;
        }
    }

    /// A closed-loop step to `to_mm` held for `hold_s`.
    async fn step(
        &mut self,
        kind: &'static str,
        to_mm: f64,
        hold_s: f64,
    ) -> Result<(), IdentifyError> {
        let during = format!("{kind} to {to_mm} mm");
        let request = Request::Trajectory {
            finger: self.finger,
            trajectory: Trajectory::Step {
                to_mm,
                from_mm: None,
                time_s: 0.0,
            },
        };
        let t0_s = self.send(request, &during).await?;
        let s = self.wait(hold_s, &during).await?;
        self.marks.push(SegmentMark {
            kind,
            t0_s,
            t1_s: whole_us(s.t_s),
            closed_loop: true,
            to_mm: Some(to_mm),
            v: None,
            end: None,
        });
        Ok(())
    }

    /// An open-loop program; waits for its end. A guard's end is data; a fault is an error.
    async fn open_loop(
        &mut self,
        kind: &'static str,
        v: f64,
        program: ValveProgram,
    ) -> Result<(), IdentifyError> {
        let during = format!("{kind} of {v:+} V");
        let limit = program.duration_s() + 5.0;
        let request = Request::Excite {
            finger: self.finger,
            program,
        };
        let (id, t0_s) = match api::call(self.socket, &request).await {
            Ok(Reply::Ack(a)) => (a.id, whole_us(a.cycle as f64 * self.period_s)),
            Ok(Reply::Error(error)) => {
                self.check(&during).await?;
                return Err(IdentifyError::Api { during, error });
            }
            Ok(other) => {
                return Err(IdentifyError::Record(format!(
                    "unexpected reply to excite: {other:?}"
                )))
            }
            Err(source) => return Err(IdentifyError::Client { during, source }),
        };
        let give_up = tokio::time::Instant::now() + Duration::from_secs_f64(limit);
        loop {
            let s = self.check(&during).await?;
            let p = s.fingers[self.finger].program.as_ref();
            if let Some(end) = p.filter(|p| p.id == id).and_then(|p| p.end.clone()) {
                self.marks.push(SegmentMark {
                    kind,
                    t0_s,
                    t1_s: whole_us(s.t_s),
                    closed_loop: false,
                    to_mm: None,
                    v: Some(v),
                    end: Some(end.clone()),
                });
                return match end.as_str() {
                    "completed" | "window" | "speed" => Ok(()),
                    other => Err(IdentifyError::Fault {
                        during,
                        finger: self.finger,
                        what: format!("ended its open-loop program: {other}"),
                    }),
                };
            }
            if tokio::time::Instant::now() > give_up {
                return Err(IdentifyError::Record(format!(
                    "{during}: the program (request {id}) did not end within {limit} s"
                )));
            }
            tokio::time::sleep(Duration::from_secs_f64(POLL_S)).await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_experiment_is_valid_and_under_a_minute() {
        let o = IdentifyOptions::default();
        o.validate().unwrap();
        let t = o.planned_s();
        assert!(t > 20.0 && t <= 60.0, "{t} s");
    }

    #[test]
    fn options_are_named_when_wrong() {
        let mut o = IdentifyOptions {
            pulse_v: vec![0.5, 7.0],
            ..Default::default()
        };
        assert!(o.validate().unwrap_err().to_string().contains("--pulse-v"));
        o.pulse_v = vec![0.5];
        o.step_hold_s = 10.0;
        let e = o.validate().unwrap_err().to_string();
        assert!(
            e.contains("would take") && e.contains("--step-hold-s"),
            "{e}"
        );
        o.step_hold_s = 1.0;
        o.chirp_hz = (1.0, 90.0);
        let e = o.validate().unwrap_err().to_string();
        assert!(e.contains("f1_hz"), "{e}");
        assert_eq!(
            sidecar_path(Path::new("/tmp/x.csv")),
            PathBuf::from("/tmp/x.csv.json")
        );
    }
}
