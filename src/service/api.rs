//! The operator API: a Unix-domain stream socket speaking JSON lines (docs/api.md).
//!
//! One request per line, one reply per line, in order, per connection; any number of clients at
//! once (up to `max_clients`, and beyond them `estop_slots` connections that may only e-stop),
//! each served by its own tasks: a reader that takes lines off the socket as they arrive and
//! stamps them, and an executor that answers them in order, refusing (`expired`) any but an
//! e-stop that waited longer than `max_command_age` (docs/api.md "Connections"). Idle
//! connections and half-sent lines are closed after their timeouts. A line that is not valid JSON, names
//! an unknown command or carries a bad value gets a [`Reply::Error`] naming what was wrong, and
//! the connection (and the server) carry on. What a request *does* is up to the [`Backend`]: the
//! daemon's backend talks to the RT thread through its channels; tests use their own.
//!
//! The socket is created with mode 0660 set explicitly with `chmod` after `bind`, because the
//! unit's `UMask=0027` would otherwise leave it 0640 and operators in the `tpgd` group could not
//! connect (systemd/tpgd.service, "UMask").

use std::future::Future;
use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::{UnixListener, UnixStream};
use tokio::sync::{mpsc, watch, Semaphore};

use crate::control::excite::ValveProgram;
use crate::finger::FingerState;

/// Number of fingers a request may address (indices 0, 1, 2).
pub const FINGERS: usize = 3;

/// Longest request line accepted, bytes. A longer line is answered with an error and skipped
/// (a trajectory request is a few hundred bytes; this only stops a runaway client).
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// Longest recording one `record` request may ask for, s. Recordings stream (memory does not
/// grow with the length), but each is a file of about 0.3 MB per second at 1 kHz: this and
/// [`crate::service::recording::MAX_RECORDINGS`] bound the disk one burst of requests can fill.
pub const MAX_RECORD_S: f64 = 60.0;

/// `record_data` lines one recording may have queued for its client before the recorder waits
/// (a slow client then makes the recorder lag, and the gap is marked in the data).
const RECORD_DATA_QUEUE: usize = 4;

/// A request line. Tagged by `cmd`; unknown fields are errors so typos are not silently ignored.
///
/// The field-less commands are empty *struct* variants (`Grip {}`), not unit variants: serde's
/// internally tagged unit variants accept and ignore any other field whatever
/// `deny_unknown_fields` says (`{"cmd":"grip","finger":0}` gripped with all three fingers),
/// while struct variants honour it (`tests` below check every command).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    /// Per-finger state, position, reference, error, bound, valve output, pressures, fault; link
    /// and RT counters; the last reload.
    Status {},
    /// Hold a position.
    Move {
        /// Finger index 0–2; absent: all fingers.
        #[serde(default)]
        finger: Option<usize>,
        /// Target, mm.
        position_mm: f64,
    },
    /// Every finger to its configured grip position (`[gripper] grip_mm`).
    Grip {},
    /// Every finger to its configured release position (`[gripper] release_mm`).
    Release {},
    /// Play a trajectory on one finger, starting at the cycle it is applied.
    Trajectory {
        /// Finger index 0–2.
        finger: usize,
        /// The shape.
        trajectory: Trajectory,
    },
    /// Play an open-loop valve program on one finger (docs/api.md "excite"): acknowledged at its
    /// start; its end shows in `status` (`fingers[i].program`).
    Excite {
        /// Finger index 0–2.
        finger: usize,
        /// The program (`tpg_control::excite`).
        program: ValveProgram,
    },
    /// Emergency stop: every finger to its safe output, latched until `reset`.
    Estop {},
    /// Clear latched faults (and, for all fingers, the e-stop).
    Reset {
        /// Finger index 0–2; absent: all fingers and the e-stop.
        #[serde(default)]
        finger: Option<usize>,
    },
    /// Start homing (`[finger.homing]`): seek the retracted end stop, set the encoder zero, back
    /// off and hold. Acknowledged when it starts; `status` shows its progress.
    Home {
        /// Finger index 0–2; absent: all fingers.
        #[serde(default)]
        finger: Option<usize>,
    },
    /// Re-read the config file and apply it live, like SIGHUP.
    Reload {},
    /// RT latency histograms and counters.
    Stats {},
    /// Per-cycle samples for `seconds`.
    Record {
        /// Duration, s, in (0, [`MAX_RECORD_S`]].
        seconds: f64,
        /// File format: `"mcap"` (absent: the default) or `"csv"`.
        #[serde(default)]
        format: RecordFormat,
    },
    /// Test hook: stall the RT loop for `ms` milliseconds. Refused unless the daemon runs with
    /// `TPGD_TEST_HOOKS=1` in its environment (docs/api.md "Test hooks").
    DebugStall {
        /// Stall length, ms.
        ms: u64,
    },
}

impl Request {
    /// The command name, as in the `cmd` field.
    pub fn name(&self) -> &'static str {
        match self {
            Request::Status {} => "status",
            Request::Move { .. } => "move",
            Request::Grip {} => "grip",
            Request::Release {} => "release",
            Request::Trajectory { .. } => "trajectory",
            Request::Excite { .. } => "excite",
            Request::Estop {} => "estop",
            Request::Reset { .. } => "reset",
            Request::Home { .. } => "home",
            Request::Reload {} => "reload",
            Request::Stats {} => "stats",
            Request::Record { .. } => "record",
            Request::DebugStall { .. } => "debug_stall",
        }
    }

    /// Checks indices and values the backend must not see; the error names the field.
    pub fn validate(&self) -> Result<(), ApiError> {
        let finger_ok = |f: usize| {
            if f < FINGERS {
                Ok(())
            } else {
                Err(ApiError::bad_finger(f))
            }
        };
        match self {
            Request::Move {
                finger,
                position_mm,
            } => {
                if let Some(f) = finger {
                    finger_ok(*f)?;
                }
                finite("position_mm", *position_mm)
            }
            Request::Trajectory { finger, trajectory } => {
                finger_ok(*finger)?;
                trajectory.validate()
            }
            Request::Excite { finger, program } => {
                finger_ok(*finger)?;
                program.validate().map_err(|e| {
                    ApiError::new(
                        ErrorKind::BadValue,
                        format!("{} = {}: allowed {}", e.path, e.value, e.allowed),
                    )
                })
            }
            Request::Reset { finger: Some(f) } | Request::Home { finger: Some(f) } => finger_ok(*f),
            Request::Record { seconds, .. } => {
                if seconds.is_finite() && *seconds > 0.0 && *seconds <= MAX_RECORD_S {
                    Ok(())
                } else {
                    Err(ApiError::bad_value(
                        "seconds",
                        seconds,
                        &format!("0 < seconds <= {MAX_RECORD_S}"),
                    ))
                }
            }
            _ => Ok(()),
        }
    }
}

fn finite(field: &str, v: f64) -> Result<(), ApiError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ApiError::bad_value(field, &v, "a finite number"))
    }
}

/// The trajectories an operator can start (issue 6: `trajectory step|sine|ramp`). Tagged by
/// `kind`. Times are from the cycle the trajectory is applied; an absent start position means
/// "from where the finger is now".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Trajectory {
    /// `from_mm` until `time_s`, then `to_mm`.
    Step {
        /// Target, mm.
        to_mm: f64,
        /// Start, mm (absent: the current position).
        #[serde(default)]
        from_mm: Option<f64>,
        /// Step time, s ≥ 0 (default 0).
        #[serde(default)]
        time_s: f64,
    },
    /// A linear ramp from `from_mm` to `to_mm` over `duration_s`, starting at `start_time_s`.
    Ramp {
        /// End, mm.
        to_mm: f64,
        /// Ramp time, s ≥ 0.
        duration_s: f64,
        /// Start, mm (absent: the current position).
        #[serde(default)]
        from_mm: Option<f64>,
        /// Start time, s ≥ 0 (default 0).
        #[serde(default)]
        start_time_s: f64,
    },
    /// offset + amplitude·sin(2πf(t − start)) (the paper's 0.25 Hz test).
    Sine {
        /// Amplitude, mm ≥ 0.
        amplitude_mm: f64,
        /// Centre, mm.
        offset_mm: f64,
        /// Frequency, Hz > 0.
        frequency_hz: f64,
        /// Start time, s ≥ 0 (default 0).
        #[serde(default)]
        start_time_s: f64,
    },
}

impl Trajectory {
    /// Checks the numbers (the engine re-checks against the soft limits).
    pub fn validate(&self) -> Result<(), ApiError> {
        let nonneg = |field: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(ApiError::bad_value(field, &v, ">= 0"))
            }
        };
        match *self {
            Trajectory::Step {
                to_mm,
                from_mm,
                time_s,
            } => {
                finite("trajectory.to_mm", to_mm)?;
                if let Some(f) = from_mm {
                    finite("trajectory.from_mm", f)?;
                }
                nonneg("trajectory.time_s", time_s)
            }
            Trajectory::Ramp {
                to_mm,
                duration_s,
                from_mm,
                start_time_s,
            } => {
                finite("trajectory.to_mm", to_mm)?;
                if let Some(f) = from_mm {
                    finite("trajectory.from_mm", f)?;
                }
                nonneg("trajectory.duration_s", duration_s)?;
                nonneg("trajectory.start_time_s", start_time_s)
            }
            Trajectory::Sine {
                amplitude_mm,
                offset_mm,
                frequency_hz,
                start_time_s,
            } => {
                nonneg("trajectory.amplitude_mm", amplitude_mm)?;
                finite("trajectory.offset_mm", offset_mm)?;
                if !(frequency_hz.is_finite() && frequency_hz > 0.0) {
                    return Err(ApiError::bad_value(
                        "trajectory.frequency_hz",
                        &frequency_hz,
                        "> 0",
                    ));
                }
                nonneg("trajectory.start_time_s", start_time_s)
            }
        }
    }

    /// The equivalent [`crate::control::Reference`], with `here_mm` for an absent start.
    pub fn to_reference(&self, here_mm: f64) -> crate::control::Reference {
        use crate::control::Reference;
        match *self {
            Trajectory::Step {
                to_mm,
                from_mm,
                time_s,
            } => Reference::Step {
                time_s,
                from_mm: from_mm.unwrap_or(here_mm),
                to_mm,
            },
            Trajectory::Ramp {
                to_mm,
                duration_s,
                from_mm,
                start_time_s,
            } => Reference::Ramp {
                start_time_s,
                from_mm: from_mm.unwrap_or(here_mm),
                to_mm,
                duration_s,
            },
            Trajectory::Sine {
                amplitude_mm,
                offset_mm,
                frequency_hz,
                start_time_s,
            } => Reference::Sine {
                amplitude_mm,
                offset_mm,
                frequency_hz,
                start_time_s,
            },
        }
    }
}

/// A command the backend forwards to the RT thread (a validated [`Request`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Hold `position_mm` on one finger or all.
    Move {
        /// `None`: all.
        finger: Option<usize>,
        /// mm.
        position_mm: f64,
    },
    /// All to `grip_mm`.
    Grip,
    /// All to `release_mm`.
    Release,
    /// Start a trajectory.
    Trajectory {
        /// 0–2.
        finger: usize,
        /// The shape.
        trajectory: Trajectory,
    },
    /// Play an open-loop valve program.
    Excite {
        /// 0–2.
        finger: usize,
        /// The validated program.
        program: ValveProgram,
    },
    /// Emergency stop.
    Estop,
    /// Clear faults.
    Reset {
        /// `None`: all and the e-stop.
        finger: Option<usize>,
    },
    /// Start homing.
    Home {
        /// `None`: all.
        finger: Option<usize>,
    },
}

impl Command {
    /// The command name, as in the request's `cmd` field and the acknowledgement.
    pub fn name(&self) -> &'static str {
        match self {
            Command::Move { .. } => "move",
            Command::Grip => "grip",
            Command::Release => "release",
            Command::Trajectory { .. } => "trajectory",
            Command::Excite { .. } => "excite",
            Command::Estop => "estop",
            Command::Reset { .. } => "reset",
            Command::Home { .. } => "home",
        }
    }
}

/// Checks `cmd` against the physical limits of the configuration before it is acknowledged: every
/// position inside the addressed finger's soft limits (`finger[i].limits.soft_min_mm` /
/// `soft_max_mm`), a sine's frequency, peak speed 2π·f·A and peak acceleration (2π·f)²·A, and a
/// ramp's speed |to − from|/duration, against `[motion]`. `here_mm(i)` is finger `i`'s position
/// now (a trajectory without `from_mm` starts there). A step (or a ramp of duration 0) has no
/// speed to check: the prescribed-performance envelope is what shapes a step's transient (paper
/// eqs. 1–3). The error names the request field, its value and the config key of the limit.
pub fn check_motion(
    cmd: &Command,
    cfg: &crate::config::Config,
    here_mm: impl Fn(usize) -> f64,
) -> Result<(), ApiError> {
    let m = &cfg.motion;
    let stroke = |i: usize, field: &str, v: f64| -> Result<(), ApiError> {
        let Some(f) = cfg.finger.get(i) else {
            return Err(ApiError::bad_finger(i));
        };
        let (lo, hi) = (f.limits.soft_min_mm, f.limits.soft_max_mm);
        if v.is_finite() && v >= lo && v <= hi {
            Ok(())
        } else {
            Err(ApiError::bad_value(
                field,
                &v,
                &format!(
                    "a stroke inside finger {i}'s soft limits [{lo}, {hi}] mm \
                     (finger[{i}].limits.soft_min_mm / soft_max_mm)"
                ),
            ))
        }
    };
    let at_most = |field: &str, v: f64, limit: f64, key: &str, unit: &str| {
        if v <= limit {
            Ok(())
        } else {
            Err(ApiError::bad_value(
                field,
                &v,
                &format!("at most {key} = {limit} {unit}"),
            ))
        }
    };
    match cmd {
        Command::Move {
            finger,
            position_mm,
        } => {
            for i in (0..FINGERS).filter(|&i| finger.is_none_or(|f| f == i)) {
                stroke(i, "position_mm", *position_mm)?;
            }
            Ok(())
        }
        Command::Grip | Command::Release => {
            let (name, targets) = if *cmd == Command::Grip {
                ("gripper.grip_mm", cfg.gripper.grip_mm)
            } else {
                ("gripper.release_mm", cfg.gripper.release_mm)
            };
            for (i, v) in targets.into_iter().enumerate() {
                stroke(i, &format!("{name}[{i}]"), v)?;
            }
            Ok(())
        }
        Command::Trajectory { finger, trajectory } => {
            let i = *finger;
            match *trajectory {
                Trajectory::Step { to_mm, from_mm, .. } => {
                    stroke(i, "trajectory.to_mm", to_mm)?;
                    if let Some(f) = from_mm {
                        stroke(i, "trajectory.from_mm", f)?;
                    }
                    Ok(())
                }
                Trajectory::Ramp {
                    to_mm,
                    duration_s,
                    from_mm,
                    ..
                } => {
                    stroke(i, "trajectory.to_mm", to_mm)?;
                    if let Some(f) = from_mm {
                        stroke(i, "trajectory.from_mm", f)?;
                    }
                    let from = from_mm.unwrap_or_else(|| here_mm(i));
                    if duration_s > 0.0 && from.is_finite() {
                        let speed = (to_mm - from).abs() / duration_s;
                        if speed > m.max_speed_mm_s {
                            return Err(ApiError::bad_value(
                                "trajectory.duration_s",
                                &duration_s,
                                &format!(
                                    "at least {:.4} s for {from} -> {to_mm} mm: the ramp's speed \
                                     {speed:.1} mm/s is over motion.max_speed_mm_s = {} mm/s",
                                    (to_mm - from).abs() / m.max_speed_mm_s,
                                    m.max_speed_mm_s
                                ),
                            ));
                        }
                    }
                    Ok(())
                }
                Trajectory::Sine {
                    amplitude_mm,
                    offset_mm,
                    frequency_hz,
                    ..
                } => {
                    at_most(
                        "trajectory.frequency_hz",
                        frequency_hz,
                        m.max_frequency_hz,
                        "motion.max_frequency_hz",
                        "Hz",
                    )?;
                    stroke(i, "trajectory.offset_mm", offset_mm)?;
                    stroke(
                        i,
                        "trajectory.offset_mm + amplitude_mm",
                        offset_mm + amplitude_mm,
                    )?;
                    stroke(
                        i,
                        "trajectory.offset_mm - amplitude_mm",
                        offset_mm - amplitude_mm,
                    )?;
                    let w = 2.0 * std::f64::consts::PI * frequency_hz;
                    let speed = w * amplitude_mm;
                    if speed > m.max_speed_mm_s {
                        return Err(ApiError::bad_value(
                            "trajectory.amplitude_mm",
                            &amplitude_mm,
                            &format!(
                                "at most {:.3} mm at {frequency_hz} Hz: the peak speed \
                                 2π·f·A = {speed:.1} mm/s is over motion.max_speed_mm_s = {} mm/s",
                                m.max_speed_mm_s / w,
                                m.max_speed_mm_s
                            ),
                        ));
                    }
                    let accel = w * w * amplitude_mm;
                    if accel > m.max_acceleration_mm_s2 {
                        return Err(ApiError::bad_value(
                            "trajectory.amplitude_mm",
                            &amplitude_mm,
                            &format!(
                                "at most {:.3} mm at {frequency_hz} Hz: the peak acceleration \
                                 (2π·f)²·A = {accel:.0} mm/s² is over \
                                 motion.max_acceleration_mm_s2 = {} mm/s²",
                                m.max_acceleration_mm_s2 / (w * w),
                                m.max_acceleration_mm_s2
                            ),
                        ));
                    }
                    Ok(())
                }
            }
        }
        Command::Excite { finger, program } => {
            let i = *finger;
            let Some(f) = cfg.finger.get(i) else {
                return Err(ApiError::bad_finger(i));
            };
            let (soft_lo, soft_hi) = (f.limits.soft_min_mm, f.limits.soft_max_mm);
            let (lo, hi) = program.window_mm(soft_lo, soft_hi);
            if lo >= hi {
                return Err(ApiError::bad_value(
                    "program.margin_mm",
                    &program.margin_mm,
                    &format!(
                        "a window with room inside finger {i}'s soft limits [{soft_lo}, \
                         {soft_hi}] mm (finger[{i}].limits.soft_min_mm / soft_max_mm); with \
                         window_min_mm / window_max_mm it is [{lo}, {hi}] mm"
                    ),
                ));
            }
            let here = here_mm(i);
            if !(here >= lo && here <= hi) {
                return Err(ApiError::new(
                    ErrorKind::Rejected,
                    format!(
                        "excite: finger {i} is at {here:.2} mm, outside the program's window \
                         [{lo}, {hi}] mm (soft limits [{soft_lo}, {soft_hi}] mm minus \
                         program.margin_mm = {} mm, narrowed by program.window_min_mm / \
                         window_max_mm): move it inside first",
                        program.margin_mm
                    ),
                ));
            }
            Ok(())
        }
        Command::Estop | Command::Reset { .. } | Command::Home { .. } => Ok(()),
    }
}

/// A reply line, tagged by `reply`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reply", rename_all = "snake_case")]
// A reply is built once per request and serialised at once; boxing the status would only add an
// allocation and a dereference at every match site.
#[allow(clippy::large_enum_variant)]
pub enum Reply {
    /// Answer to `status`.
    Status(StatusReport),
    /// Answer to move, grip, release, trajectory, estop, reset, debug_stall.
    Ack(Ack),
    /// Answer to `reload`.
    Reload(ReloadReport),
    /// Answer to `stats`.
    Stats(StatsReport),
    /// A piece of a running `record`: the next lines of its file (docs/api.md "record").
    RecordData(RecordData),
    /// Answer to `record`, after its `record_data` lines.
    Record(RecordSummary),
    /// The request failed; the connection stays open.
    Error(ApiError),
}

/// A command was applied by the RT thread.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ack {
    /// The command name.
    pub command: String,
    /// Engine request id.
    pub id: u64,
    /// The RT cycle that applied it.
    pub cycle: u64,
}

/// What went wrong with a request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[error("{kind}: {message}")]
pub struct ApiError {
    /// Machine-readable class (see [`ErrorKind`]).
    pub kind: ErrorKind,
    /// What was wrong and where, for a human.
    pub message: String,
}

/// Classes of [`ApiError`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// Not JSON, not an object, unknown `cmd` or field, wrong type.
    BadRequest,
    /// A value out of range (the message names the field and what is allowed).
    BadValue,
    /// The engine refused the command (e.g. the finger is faulted).
    Rejected,
    /// The new config failed to parse or validate; nothing changed.
    ReloadRejected,
    /// The engine did not answer in time, its queue is full, or too many clients.
    Busy,
    /// The request waited longer than `api.max_command_age_ms` for its turn and was not
    /// executed.
    Expired,
    /// The request is not available (e.g. a test hook without `TPGD_TEST_HOOKS=1`).
    Unavailable,
    /// The daemon is shutting down.
    ShuttingDown,
}

impl std::fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = match self {
            ErrorKind::BadRequest => "bad request",
            ErrorKind::BadValue => "bad value",
            ErrorKind::Rejected => "rejected",
            ErrorKind::ReloadRejected => "reload rejected",
            ErrorKind::Busy => "busy",
            ErrorKind::Expired => "expired",
            ErrorKind::Unavailable => "unavailable",
            ErrorKind::ShuttingDown => "shutting down",
        };
        f.write_str(s)
    }
}

impl ApiError {
    /// An error of `kind` with `message`.
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
        }
    }

    /// A finger index outside 0–2.
    pub fn bad_finger(index: usize) -> Self {
        Self::new(
            ErrorKind::BadValue,
            format!(
                "finger = {index}: no such finger (allowed 0..={})",
                FINGERS - 1
            ),
        )
    }

    /// `field` = `value` is not `allowed`.
    pub fn bad_value(field: &str, value: &dyn std::fmt::Debug, allowed: &str) -> Self {
        Self::new(
            ErrorKind::BadValue,
            format!("{field} = {value:?}: allowed {allowed}"),
        )
    }
}

/// Answer to `status`. Values that are not known yet (before the first feedback, or not
/// tracking) are `null`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    /// RT cycles run.
    pub cycle: u64,
    /// Engine time, s.
    pub t_s: f64,
    /// Feedback has arrived for every finger.
    pub first_feedback: bool,
    /// The e-stop is latched.
    pub estop: bool,
    /// One entry per finger, index order.
    pub fingers: Vec<FingerReport>,
    /// Link counters by name (frames sent, received, bad, late, ...), and whether it has a
    /// problem now.
    pub link: LinkReport,
    /// What the MCU's newest McuStatus said (docs/protocol.md §2.3).
    #[serde(default)]
    pub mcu: Box<McuReport>,
    /// RT loop counters and the latest latencies.
    pub rt: RtReport,
    /// The last reload (none yet: `null`).
    pub last_reload: Option<ReloadReport>,
    /// The config file the daemon runs and a reload re-reads (`null`: the embedded default).
    #[serde(default)]
    pub config_file: Option<PathBuf>,
}

/// One finger in a [`StatusReport`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FingerReport {
    /// 0–2.
    pub index: usize,
    /// `"idle"`, `"tracking"` or `{"fault": reason}`.
    pub state: FingerState,
    /// The fault, in words, when faulted.
    pub fault: Option<String>,
    /// Measured position, mm.
    pub position_mm: Option<f64>,
    /// Reference, mm.
    pub reference_mm: Option<f64>,
    /// e = reference − position, mm.
    pub error_mm: Option<f64>,
    /// The prescribed bound ρ(t), mm.
    pub bound_mm: Option<f64>,
    /// Controller output u from the 5 V centre, V.
    pub u_v: Option<f64>,
    /// Valve setpoint sent, V (0–10).
    pub valve_v: Option<f64>,
    /// Chamber A pressure, kPa gauge.
    pub pa_kpa: Option<f64>,
    /// Chamber B pressure, kPa gauge.
    pub pb_kpa: Option<f64>,
    /// The running controller's parameters (what the last applied reload set).
    pub controller: Option<serde_json::Value>,
    /// The cycle the running controller was swapped in (0: the one from start-up).
    pub retune_cycle: u64,
    /// Cycles since this finger's last fresh feedback.
    pub feedback_age_cycles: u64,
    /// What drives the valve while not tracking (`[finger.stop]`): `"hold"` (an active position
    /// hold) or `"safe_output"` (the open-loop output); `null` while tracking.
    #[serde(default)]
    pub stop_reaction: Option<String>,
    /// Times the error reached the guard band of the prescribed bound (docs/control.md,
    /// "Leaving the bound").
    #[serde(default)]
    pub bound_exits: u32,
    /// Times the controller re-opened its envelope around the error.
    #[serde(default)]
    pub bound_reopens: u32,
    /// `"not_homed"`, `"seeking"`, `"backing_off"` or `"homed"` (`[finger.homing]`).
    #[serde(default)]
    pub homing: String,
    /// `homing.required`: position commands are refused until the finger is homed.
    #[serde(default)]
    pub homing_required: bool,
    /// The last open-loop program started on this finger (`excite`), `null` if none yet.
    #[serde(default)]
    pub program: Option<ProgramReport>,
}

/// The open-loop program part of a [`FingerReport`] (docs/api.md "excite").
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProgramReport {
    /// The `excite` request's id (its `ack`'s `id`).
    pub id: u64,
    /// The segment playing, or the last one played (0-based).
    pub segment: u32,
    /// `null` while it plays; else how it ended: `completed`, `window`, `speed`,
    /// `superseded`, or the name of the fault that ended it.
    pub end: Option<String>,
}

/// The link part of a [`StatusReport`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct LinkReport {
    /// Transport, as configured (`sim`, `serial`, `can`).
    pub kind: String,
    /// A problem is active.
    pub problem: bool,
    /// Counters by name.
    pub counters: std::collections::BTreeMap<String, u64>,
}

/// The MCU part of a [`StatusReport`]: its newest McuStatus (docs/protocol.md §2.3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct McuReport {
    /// An McuStatus has been received.
    pub seen: bool,
    /// Link-up is under way (RESET_FAULTS with ENABLE clear, docs/protocol.md §5).
    pub linking_up: bool,
    /// Protocol version, `major.minor` (`null` before the first status).
    pub version: Option<String>,
    /// The fault bits as sent.
    pub fault_bits: u8,
    /// The fault bits by name (`failsafe`, `estop`, `rx_errors`, `valve_supply`,
    /// `watchdog_reset`; a reserved bit as `bit5` … `bit7`).
    pub faults: Vec<String>,
    /// The MCU's failsafe timeout, ms.
    pub failsafe_ms: Option<u16>,
    /// Milliseconds since the MCU's reset (wraps after 49.7 days).
    pub uptime_ms: Option<u32>,
}

impl McuReport {
    /// From the status snapshot's MCU fields.
    pub fn new(
        seen: bool,
        linking_up: bool,
        version: u8,
        faults: u8,
        failsafe_ms: u16,
        uptime_ms: u32,
    ) -> Self {
        const NAMES: [&str; 8] = [
            "failsafe",
            "estop",
            "rx_errors",
            "valve_supply",
            "watchdog_reset",
            "bit5",
            "bit6",
            "bit7",
        ];
        Self {
            seen,
            linking_up,
            version: seen.then(|| format!("{}.{}", version >> 4, version & 0x0F)),
            fault_bits: faults,
            faults: (0..8)
                .filter(|b| faults & (1 << b) != 0)
                .map(|b| NAMES[b].to_string())
                .collect(),
            failsafe_ms: seen.then_some(failsafe_ms),
            uptime_ms: seen.then_some(uptime_ms),
        }
    }
}

/// The RT part of a [`StatusReport`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RtReport {
    /// Cycles run.
    pub cycles: u64,
    /// Cycles that ran past their period.
    pub overruns: u64,
    /// Periods skipped.
    pub missed_periods: u64,
    /// The overrun detector latched.
    pub overrun_fault: bool,
    /// Last wake latency, µs.
    pub wake_latency_us: f64,
    /// Highest wake latency, µs.
    pub wake_latency_max_us: f64,
    /// Last execution time, µs.
    pub exec_us: f64,
    /// Highest execution time, µs.
    pub exec_max_us: f64,
    /// Samples the service could not take in time.
    pub samples_dropped: u64,
    /// Events the service could not take in time.
    pub events_dropped: u64,
}

/// The outcome of a reload.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReloadReport {
    /// What triggered it: `sighup`, `api`, `file`, `parameters` (a live-view client).
    pub trigger: String,
    /// Applied (possibly with keys needing a restart) or rejected whole.
    pub applied: bool,
    /// Why it was rejected (the key path, the value and what is allowed).
    pub error: Option<String>,
    /// Per-finger retunes applied.
    pub retunes: Vec<RetuneReport>,
    /// Changed keys that only take effect after a restart (link, period, priority, CPU, ...).
    pub needs_restart: Vec<String>,
    /// Changed keys the service applied itself (e.g. grip positions).
    pub service_keys: Vec<String>,
    /// Wall-clock time of the reload, s since the Unix epoch.
    pub unix_time_s: f64,
}

/// One finger's retune in a [`ReloadReport`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetuneReport {
    /// 0–2.
    pub finger: usize,
    /// The RT cycle at which the new controller took over.
    pub cycle: u64,
    /// The fractional history was kept (gain-only change).
    pub bumpless: bool,
    /// The controller keys that changed.
    pub keys: Vec<String>,
}

/// Answer to `stats`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatsReport {
    /// Cycle of the copy.
    pub cycle: u64,
    /// Period, ns.
    pub period_ns: u64,
    /// Summary of wake latency and execution time and the counters.
    pub summary: serde_json::Value,
    /// Wake latency histogram, 1 µs bins from 0.
    pub wake_latency_bins: Vec<u64>,
    /// Execution time histogram, 1 µs bins from 0.
    pub exec_time_bins: Vec<u64>,
    /// The wake latency histogram in cyclictest's `--histogram` output format.
    pub cyclictest: String,
    /// Per finger (0–2): the controller's bound exits and envelope re-openings so far.
    #[serde(default)]
    pub fingers: Vec<FingerBoundCounts>,
}

/// One finger's bound-exit counters in a [`StatsReport`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct FingerBoundCounts {
    /// 0–2.
    pub index: usize,
    /// Times the error reached the guard band of the prescribed bound.
    pub bound_exits: u32,
    /// Times the controller re-opened its envelope around the error.
    pub bound_reopens: u32,
}

/// The next piece of a running recording's file, exactly as the daemon writes it to
/// `telemetry.record_dir` (docs/recording.md: whole CSV lines, or whole MCAP chunks; the first
/// piece starts with the header).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecordData {
    /// The bytes: CSV text as it is, MCAP in base64 (`encoding`).
    pub data: String,
    /// How `data` is encoded: absent for text, `"base64"` (standard alphabet, padded) for a
    /// binary format.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoding: Option<DataEncoding>,
}

/// [`RecordData::encoding`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DataEncoding {
    /// Base64, standard alphabet with padding (RFC 4648 §4).
    Base64,
}

impl RecordData {
    /// A piece of a file in `format`.
    pub fn new(bytes: Vec<u8>, format: RecordFormat) -> Self {
        use base64::Engine as _;
        if format.is_text() {
            match String::from_utf8(bytes) {
                Ok(data) => {
                    return RecordData {
                        data,
                        encoding: None,
                    }
                }
                // Not reached (CSV is ASCII); sent intact rather than mangled.
                Err(e) => {
                    return RecordData {
                        data: base64::engine::general_purpose::STANDARD.encode(e.as_bytes()),
                        encoding: Some(DataEncoding::Base64),
                    }
                }
            }
        }
        RecordData {
            data: base64::engine::general_purpose::STANDARD.encode(&bytes),
            encoding: Some(DataEncoding::Base64),
        }
    }

    /// The piece's bytes.
    pub fn bytes(&self) -> Result<Vec<u8>, base64::DecodeError> {
        use base64::Engine as _;
        match self.encoding {
            None => Ok(self.data.as_bytes().to_vec()),
            Some(DataEncoding::Base64) => {
                base64::engine::general_purpose::STANDARD.decode(&self.data)
            }
        }
    }
}

/// Answer to `record`: how the recording went (its rows came before, as `record_data`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordSummary {
    /// Rows written (one per sample per finger).
    pub rows: u64,
    /// Samples published by the RT loop that are not in the recording (each gap is marked in
    /// the rows' `lost_samples` column).
    pub lost_samples: u64,
    /// Control periods the RT loop skipped during the recording (marked in `skipped_periods`).
    pub skipped_periods: u64,
    /// The daemon's copy in `telemetry.record_dir` (absent when that is "").
    pub file: Option<PathBuf>,
}

/// A recording in memory, under the sample schema's columns (`control::record::COLUMNS`,
/// docs/recording.md): what `tpgctl plot` reads a file into.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    /// Column names.
    pub columns: Vec<String>,
    /// Rows; `null` for values not known (NaN).
    pub rows: Vec<Vec<Option<f64>>>,
    /// Samples the RT thread could not hand over during the recording.
    pub dropped: u64,
}

/// What a request does, supplied by the daemon (or a test).
pub trait Backend: Send + Sync + 'static {
    /// A snapshot of the engine.
    fn status(&self) -> StatusReport;
    /// Forward a command and wait for the RT thread's acknowledgement.
    fn command(&self, cmd: Command) -> impl Future<Output = Result<Ack, ApiError>> + Send;
    /// Reload the config (like SIGHUP).
    fn reload(&self) -> impl Future<Output = Result<ReloadReport, ApiError>> + Send;
    /// RT statistics.
    fn stats(&self) -> impl Future<Output = Result<StatsReport, ApiError>> + Send;
    /// Record `seconds` of samples in `format`, sending the file's bytes to `data` as they are
    /// written (a closed `data`: the client left; the daemon's copy, if any, goes on).
    fn record(
        &self,
        seconds: f64,
        format: RecordFormat,
        data: mpsc::Sender<Vec<u8>>,
    ) -> impl Future<Output = Result<RecordSummary, ApiError>> + Send;
    /// Test hook; the default refuses.
    fn debug_stall(&self, _ms: u64) -> impl Future<Output = Result<Ack, ApiError>> + Send {
        async {
            Err(ApiError::new(
                ErrorKind::Unavailable,
                "debug_stall is a test hook: start tpgd with TPGD_TEST_HOOKS=1",
            ))
        }
    }
}

/// Parses one request line into a [`Request`], or the error reply for it.
pub fn parse_request(line: &str) -> Result<Request, ApiError> {
    let req: Request = serde_json::from_str(line).map_err(|e| {
        ApiError::new(
            ErrorKind::BadRequest,
            format!("{e} (in {:?})", truncate(line, 120)),
        )
    })?;
    req.validate()?;
    Ok(req)
}

fn truncate(s: &str, n: usize) -> &str {
    match s.char_indices().nth(n) {
        Some((i, _)) => &s[..i],
        None => s,
    }
}

/// Answers one request line.
pub async fn handle_line<B: Backend>(backend: &B, line: &str) -> Reply {
    match parse_request(line) {
        Ok(req) => handle_request(backend, req).await,
        Err(e) => Reply::Error(e),
    }
}

/// Answers one parsed request.
pub async fn handle_request<B: Backend>(backend: &B, req: Request) -> Reply {
    let result = match req {
        Request::Status {} => Ok(Reply::Status(backend.status())),
        Request::Move {
            finger,
            position_mm,
        } => backend
            .command(Command::Move {
                finger,
                position_mm,
            })
            .await
            .map(Reply::Ack),
        Request::Grip {} => backend.command(Command::Grip).await.map(Reply::Ack),
        Request::Release {} => backend.command(Command::Release).await.map(Reply::Ack),
        Request::Trajectory { finger, trajectory } => backend
            .command(Command::Trajectory { finger, trajectory })
            .await
            .map(Reply::Ack),
        Request::Excite { finger, program } => backend
            .command(Command::Excite { finger, program })
            .await
            .map(Reply::Ack),
        Request::Estop {} => backend.command(Command::Estop).await.map(Reply::Ack),
        Request::Reset { finger } => backend
            .command(Command::Reset { finger })
            .await
            .map(Reply::Ack),
        Request::Home { finger } => backend
            .command(Command::Home { finger })
            .await
            .map(Reply::Ack),
        Request::Reload {} => backend.reload().await.map(Reply::Reload),
        Request::Stats {} => backend.stats().await.map(Reply::Stats),
        // No connection to stream to (see `client` for the streaming path): the data is dropped,
        // the daemon's copy is written.
        Request::Record { seconds, format } => {
            let (tx, mut rx) = mpsc::channel(RECORD_DATA_QUEUE);
            let drain = async { while rx.recv().await.is_some() {} };
            let (r, ()) = tokio::join!(backend.record(seconds, format, tx), drain);
            r.map(Reply::Record)
        }
        Request::DebugStall { ms } => backend.debug_stall(ms).await.map(Reply::Ack),
    };
    result.unwrap_or_else(Reply::Error)
}

/// Why the socket could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Binding failed (directory missing, permission, a live daemon already there).
    #[error("api.socket = {path}: {what}: {source}")]
    Io {
        /// The socket path.
        path: PathBuf,
        /// The step that failed.
        what: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Another daemon answers on the socket.
    #[error("api.socket = {path}: another tpgd is listening there")]
    InUse {
        /// The socket path.
        path: PathBuf,
    },
    /// Something that is not a socket is at the path: never removed.
    #[error(
        "api.socket = {path}: {kind} is there, not a socket; tpgd removes only a stale socket \
         it could have left, so move that file away or set another api.socket (or --socket)"
    )]
    NotASocket {
        /// The socket path.
        path: PathBuf,
        /// What is there ("a regular file", "a symbolic link", ...).
        kind: &'static str,
    },
    /// A socket nobody answers on, but owned by another user: not ours to remove.
    #[error(
        "api.socket = {path}: a stale socket owned by uid {uid} is there (tpgd runs as uid \
         {euid}); it is not removed: remove it as its owner or set another api.socket"
    )]
    NotOurs {
        /// The socket path.
        path: PathBuf,
        /// Its owner.
        uid: u32,
        /// Ours.
        euid: u32,
    },
}

/// Binds the socket at `path` with `mode` (0660 by default). Only a stale socket of ours left by
/// a crashed daemon is removed first; a live one, another user's, or anything that is not a
/// socket is an error and left alone (`remove_stale_socket`).
pub fn bind(path: &Path, mode: u32) -> Result<UnixListener, ServeError> {
    let io = |what: &'static str| {
        let path = path.to_path_buf();
        move |source| ServeError::Io { path, what, source }
    };
    // Outside systemd (no RuntimeDirectory=) the default /run/tpgd may not exist yet: create it
    // owner-only + group (0750, like the unit's RuntimeDirectoryMode), or fail naming it.
    if let Some(dir) = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty() && !d.exists())
    {
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o750)
            .create(dir)
            .map_err(io("creating the socket's directory"))?;
    }
    remove_stale_socket(path)?;
    let listener = UnixListener::bind(path).map_err(io("bind"))?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
        .map_err(io("setting the mode"))?;
    Ok(listener)
}

/// How the server treats its clients (config `[api]`, docs/api.md "Connections").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServeOptions {
    /// Ordinary connections served at once (`api.max_clients`).
    pub max_clients: usize,
    /// Connections beyond those that are served one `estop` each (`api.estop_slots`).
    pub estop_slots: usize,
    /// A connection with nothing waiting or running that sends nothing this long is closed
    /// (`api.idle_timeout_ms`).
    pub idle_timeout: Duration,
    /// Time for a request line to complete once begun, for a reply to be taken, and for an
    /// e-stop slot's request to arrive (`api.request_timeout_ms`).
    pub request_timeout: Duration,
    /// A request other than `estop` that waited longer than this from its arrival until its
    /// turn is answered `expired`, not executed (`api.max_command_age_ms`).
    pub max_command_age: Duration,
}

impl ServeOptions {
    /// The options `[api]` sets.
    pub fn from_config(c: &crate::config::ApiConfig) -> Self {
        Self {
            max_clients: c.max_clients,
            estop_slots: c.estop_slots,
            idle_timeout: Duration::from_millis(c.idle_timeout_ms),
            request_timeout: Duration::from_millis(c.request_timeout_ms),
            max_command_age: Duration::from_millis(c.max_command_age_ms),
        }
    }
}

impl Default for ServeOptions {
    /// The documented defaults of `[api]`.
    fn default() -> Self {
        Self::from_config(&crate::config::ApiConfig::default())
    }
}

/// Request lines read ahead on one connection while an earlier request runs. The connection's
/// reader never waits for the requests to run (so a request's arrival time is when the client
/// sent it, not when the server got round to reading it: that is what `max_command_age`
/// measures); a line beyond this many waiting is answered `busy` at its turn and never runs.
pub const MAX_PIPELINED: usize = 64;

/// Clears the way for [`bind`]: nothing at `path` is fine; a socket of ours (same owner) that
/// nobody answers on (connect refused: a crashed daemon's) is removed; a live one is
/// [`ServeError::InUse`]; anything else — a regular file, a FIFO, a symlink (not followed), a
/// directory, another user's socket — is refused and left alone.
fn remove_stale_socket(path: &Path) -> Result<(), ServeError> {
    use std::os::unix::fs::{FileTypeExt, MetadataExt};
    let io = |what: &'static str| {
        let path = path.to_path_buf();
        move |source| ServeError::Io { path, what, source }
    };
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io("inspecting what is at the socket path")(e)),
    };
    let t = meta.file_type();
    if !t.is_socket() {
        let kind = if t.is_symlink() {
            "a symbolic link"
        } else if t.is_file() {
            "a regular file"
        } else if t.is_dir() {
            "a directory"
        } else if t.is_fifo() {
            "a FIFO"
        } else {
            "a device file"
        };
        return Err(ServeError::NotASocket {
            path: path.to_path_buf(),
            kind,
        });
    }
    match std::os::unix::net::UnixStream::connect(path) {
        Ok(_) => Err(ServeError::InUse {
            path: path.to_path_buf(),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
            // SAFETY: geteuid(2) has no preconditions and cannot fail.
            let euid = unsafe { libc::geteuid() };
            if meta.uid() != euid {
                return Err(ServeError::NotOurs {
                    path: path.to_path_buf(),
                    uid: meta.uid(),
                    euid,
                });
            }
            std::fs::remove_file(path).map_err(io("removing the stale socket"))
        }
        Err(e) => Err(io("probing the socket already there")(e)),
    }
}

/// Serves `listener` until `shutdown` becomes true; each client gets its own task. At most
/// `max_clients` are served at once; beyond them `estop_slots` more connections are each served
/// one `estop` (so e-stop gets through while every ordinary slot is held), and one more still is
/// told `busy` and closed.
pub async fn serve<B: Backend>(
    listener: UnixListener,
    backend: Arc<B>,
    opts: ServeOptions,
    mut shutdown: watch::Receiver<bool>,
) {
    let slots = Arc::new(Semaphore::new(opts.max_clients.max(1)));
    let estop_slots = Arc::new(Semaphore::new(opts.estop_slots.max(1)));
    loop {
        tokio::select! {
            _ = shutdown.changed() => {
                if *shutdown.borrow() { break; }
            }
            accepted = listener.accept() => {
                let (stream, _) = match accepted {
                    Ok(s) => s,
                    Err(e) => {
                        tracing::warn!("api: accept failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let backend = backend.clone();
                if let Ok(permit) = slots.clone().try_acquire_owned() {
                    let shutdown = shutdown.clone();
                    tokio::spawn(async move {
                        client(stream, &*backend, opts, shutdown).await;
                        drop(permit);
                    });
                } else if let Ok(permit) = estop_slots.clone().try_acquire_owned() {
                    tokio::spawn(async move {
                        estop_slot(stream, &*backend, opts).await;
                        drop(permit);
                    });
                } else {
                    let mut stream = stream;
                    let reply = Reply::Error(ApiError::new(
                        ErrorKind::Busy,
                        format!(
                            "too many clients (api.max_clients = {}, and all api.estop_slots = {} \
                             are taken)",
                            opts.max_clients, opts.estop_slots
                        ),
                    ));
                    let _ = write_reply(&mut stream, &reply, opts.request_timeout).await;
                }
            }
        }
    }
}

async fn write_reply<W: tokio::io::AsyncWrite + Unpin>(
    wr: &mut W,
    reply: &Reply,
    timeout: Duration,
) -> std::io::Result<()> {
    let mut line = serde_json::to_vec(reply).unwrap_or_else(|e| {
        // Serialising our own types cannot fail except for non-string map keys, which they
        // do not have; answer something valid anyway.
        format!(
            "{{\"reply\":\"error\",\"kind\":\"busy\",\"message\":\"serialising the reply: {e}\"}}"
        )
        .into_bytes()
    });
    line.push(b'\n');
    match tokio::time::timeout(timeout, wr.write_all(&line)).await {
        Ok(r) => r,
        Err(_) => Err(std::io::Error::new(
            std::io::ErrorKind::TimedOut,
            format!("the client took no reply for {timeout:?} (api.request_timeout_ms)"),
        )),
    }
}

/// A connection in an e-stop slot: one request, which must be `estop`, within the request
/// timeout.
async fn estop_slot<B: Backend>(stream: UnixStream, backend: &B, opts: ServeOptions) {
    let (rd, mut wr) = stream.into_split();
    let mut rd = BufReader::new(rd);
    let mut buf = Vec::with_capacity(256);
    let refuse = |what: String| {
        Reply::Error(ApiError::new(
            ErrorKind::Busy,
            format!(
                "too many clients (api.max_clients = {}): beyond them only estop is served, {what}",
                opts.max_clients
            ),
        ))
    };
    let reply = match tokio::time::timeout(
        opts.request_timeout,
        read_line_limited(&mut rd, &mut buf),
    )
    .await
    {
        Err(_) => refuse(format!(
            "and no request came within api.request_timeout_ms = {}",
            opts.request_timeout.as_millis()
        )),
        Ok(Err(_) | Ok(None)) => return,
        Ok(Ok(Some(_))) => match std::str::from_utf8(&buf).map(|s| parse_request(s.trim())) {
            Ok(Ok(req @ Request::Estop {})) => handle_request(backend, req).await,
            Ok(Ok(req)) => refuse(format!("not {}", req.name())),
            Ok(Err(e)) => Reply::Error(e),
            Err(e) => Reply::Error(ApiError::new(
                ErrorKind::BadRequest,
                format!("request is not UTF-8: {e}"),
            )),
        },
    };
    if let Err(e) = write_reply(&mut wr, &reply, opts.request_timeout).await {
        tracing::debug!("api: e-stop slot: {e}");
    }
}

/// What a connection's reader hands its executor, in request order.
enum Item {
    /// A request line and when it arrived (its last byte was read).
    Line {
        at: Instant,
        line: Result<String, ApiError>,
    },
    /// This many lines arrived while [`MAX_PIPELINED`] were waiting: each is answered `busy`.
    Refused(usize),
    /// Answer this, then close (a request line that never completed).
    Close(Box<Reply>),
}

/// One connection: a reader task that takes request lines off the socket as they arrive, and
/// this task, which answers them one at a time in order.
async fn client<B: Backend>(
    stream: UnixStream,
    backend: &B,
    opts: ServeOptions,
    mut shutdown: watch::Receiver<bool>,
) {
    let (rd, mut wr) = stream.into_split();
    let (tx, mut rx) = mpsc::channel(MAX_PIPELINED);
    let outstanding = Arc::new(AtomicUsize::new(0));
    let reader = tokio::spawn(read_requests(rd, tx, outstanding.clone(), opts));
    loop {
        let item = tokio::select! {
            _ = shutdown.changed() => break,
            item = rx.recv() => match item { Some(i) => i, None => break },
        };
        let written = match item {
            Item::Line { at, line } => {
                let reply = match line.and_then(|text| admit(&text, at, opts)) {
                    Ok(Request::Record { seconds, format }) => {
                        record(backend, seconds, format, &mut wr, opts).await
                    }
                    Ok(req) => Ok(handle_request(backend, req).await),
                    Err(e) => Ok(Reply::Error(e)),
                };
                match reply {
                    Ok(reply) => write_reply(&mut wr, &reply, opts.request_timeout).await,
                    Err(e) => Err(e),
                }
            }
            Item::Refused(n) => {
                let reply = Reply::Error(ApiError::new(
                    ErrorKind::Busy,
                    format!(
                        "more than {MAX_PIPELINED} requests were waiting on this connection: not \
                         executed (read the replies before sending more)"
                    ),
                ));
                let mut r = Ok(());
                for _ in 0..n {
                    r = write_reply(&mut wr, &reply, opts.request_timeout).await;
                    if r.is_err() {
                        break;
                    }
                }
                r
            }
            Item::Close(reply) => {
                let _ = write_reply(&mut wr, &reply, opts.request_timeout).await;
                break;
            }
        };
        outstanding.fetch_sub(1, Ordering::Relaxed);
        if let Err(e) = written {
            tracing::debug!("api: client: {e}");
            break;
        }
    }
    reader.abort();
}

/// Runs a `record` on a connection: its `record_data` lines go out as the backend writes them,
/// then the summary is returned. A client that stops reading (a write times out or fails) ends
/// the stream; the backend's own copy goes on.
async fn record<B: Backend, W: tokio::io::AsyncWrite + Unpin>(
    backend: &B,
    seconds: f64,
    format: RecordFormat,
    wr: &mut W,
    opts: ServeOptions,
) -> std::io::Result<Reply> {
    let (tx, mut rx) = mpsc::channel(RECORD_DATA_QUEUE);
    let rec = backend.record(seconds, format, tx);
    tokio::pin!(rec);
    let mut written = Ok(());
    let data = |bytes| Reply::RecordData(RecordData::new(bytes, format));
    let result = loop {
        tokio::select! {
            r = &mut rec => break r,
            Some(d) = rx.recv(), if written.is_ok() => {
                written = write_reply(wr, &data(d), opts.request_timeout).await;
                if written.is_err() {
                    rx.close();
                }
            }
        }
    };
    while written.is_ok() {
        match rx.try_recv() {
            Ok(d) => written = write_reply(wr, &data(d), opts.request_timeout).await,
            Err(_) => break,
        }
    }
    written.map(|()| result.map_or_else(Reply::Error, Reply::Record))
}

/// Parses `text`; refuses it if it waited past `max_command_age` (an `estop` always runs).
fn admit(text: &str, at: Instant, opts: ServeOptions) -> Result<Request, ApiError> {
    let req = parse_request(text)?;
    let waited = at.elapsed();
    if waited > opts.max_command_age && !matches!(req, Request::Estop {}) {
        return Err(ApiError::new(
            ErrorKind::Expired,
            format!(
                "{}: waited {} ms for its turn, more than api.max_command_age_ms = {}: not \
                 executed",
                req.name(),
                waited.as_millis(),
                opts.max_command_age.as_millis()
            ),
        ));
    }
    Ok(req)
}

/// The reader half of [`client`]: lines as they arrive, stamped; the idle and request timeouts.
/// It never waits for the executor, except to queue an `estop` behind a full pipeline (an
/// e-stop is never refused for being one too many).
async fn read_requests(
    rd: tokio::net::unix::OwnedReadHalf,
    tx: mpsc::Sender<Item>,
    outstanding: Arc<AtomicUsize>,
    opts: ServeOptions,
) {
    let mut rd = BufReader::new(rd);
    let mut buf = Vec::with_capacity(1024);
    // Lines refused for want of room and not yet queued: they go in as one `Item::Refused`, in
    // order, as soon as there is room (or before the next line that finds room).
    let mut refused = 0usize;
    // `outstanding` counts items queued or running; it goes up before an item is queued so the
    // executor's decrement never comes first.
    let queue = |item: Item| {
        outstanding.fetch_add(1, Ordering::Relaxed);
        match tx.try_send(item) {
            Ok(()) => Ok(true),
            Err(mpsc::error::TrySendError::Full(_)) => {
                outstanding.fetch_sub(1, Ordering::Relaxed);
                Ok(false)
            }
            Err(mpsc::error::TrySendError::Closed(_)) => Err(()),
        }
    };
    loop {
        // The next line's first byte; idle means nothing sent and nothing waiting or running.
        let eof = loop {
            tokio::select! {
                biased;
                permit = tx.reserve(), if refused > 0 => match permit {
                    Ok(p) => {
                        outstanding.fetch_add(1, Ordering::Relaxed);
                        p.send(Item::Refused(refused));
                        refused = 0;
                    }
                    Err(_) => return,
                },
                r = tokio::time::timeout(opts.idle_timeout, rd.fill_buf()) => match r {
                    Ok(Ok(chunk)) => break chunk.is_empty(),
                    Ok(Err(_)) => return,
                    Err(_) if outstanding.load(Ordering::Relaxed) == 0 && refused == 0 => {
                        tracing::debug!(
                            "api: closing a connection idle for {:?} (api.idle_timeout_ms)",
                            opts.idle_timeout
                        );
                        return;
                    }
                    Err(_) => {}
                },
            }
        };
        if eof {
            break;
        }
        buf.clear();
        let n =
            match tokio::time::timeout(opts.request_timeout, read_line_limited(&mut rd, &mut buf))
                .await
            {
                Ok(Ok(Some(n))) => n,
                Ok(Ok(None)) => break,
                Ok(Err(_)) => return,
                Err(_) => {
                    let reply = Reply::Error(ApiError::new(
                        ErrorKind::BadRequest,
                        format!(
                            "the request line was not complete {} ms after it began \
                         (api.request_timeout_ms): closing",
                            opts.request_timeout.as_millis()
                        ),
                    ));
                    flush_refused(&tx, &outstanding, refused).await;
                    outstanding.fetch_add(1, Ordering::Relaxed);
                    let _ = tx.send(Item::Close(Box::new(reply))).await;
                    return;
                }
            };
        let at = Instant::now();
        let line = if n > MAX_LINE_BYTES {
            Err(ApiError::new(
                ErrorKind::BadRequest,
                format!("request line of {n} bytes is longer than {MAX_LINE_BYTES}"),
            ))
        } else {
            match std::str::from_utf8(&buf) {
                Ok(s) if s.trim().is_empty() => continue,
                Ok(s) => Ok(s.trim().to_string()),
                Err(e) => Err(ApiError::new(
                    ErrorKind::BadRequest,
                    format!("request is not UTF-8: {e}"),
                )),
            }
        };
        let estop = line
            .as_deref()
            .is_ok_and(|l| matches!(parse_request(l), Ok(Request::Estop {})));
        if estop {
            // Behind whatever is ahead of it, but never refused.
            flush_refused(&tx, &outstanding, refused).await;
            refused = 0;
            outstanding.fetch_add(1, Ordering::Relaxed);
            if tx.send(Item::Line { at, line }).await.is_err() {
                return;
            }
            continue;
        }
        // In order: a run of refused lines goes ahead of this one, or this one joins the run.
        if refused > 0 {
            match queue(Item::Refused(refused)) {
                Ok(true) => refused = 0,
                Ok(false) => {
                    refused += 1;
                    continue;
                }
                Err(()) => return,
            }
        }
        match queue(Item::Line { at, line }) {
            Ok(true) => {}
            Ok(false) => refused += 1,
            Err(()) => return,
        }
    }
    flush_refused(&tx, &outstanding, refused).await;
}

async fn flush_refused(tx: &mpsc::Sender<Item>, outstanding: &AtomicUsize, refused: usize) {
    if refused > 0 {
        outstanding.fetch_add(1, Ordering::Relaxed);
        let _ = tx.send(Item::Refused(refused)).await;
    }
}

/// Reads one line into `buf` (without the newline), keeping at most [`MAX_LINE_BYTES`] + 1
/// bytes; returns the line's full length, or `None` at end of stream.
async fn read_line_limited<R: tokio::io::AsyncBufRead + Unpin>(
    rd: &mut R,
    buf: &mut Vec<u8>,
) -> std::io::Result<Option<usize>> {
    let mut total = 0usize;
    loop {
        let chunk = rd.fill_buf().await?;
        if chunk.is_empty() {
            return Ok(if total == 0 { None } else { Some(total) });
        }
        let (take, done) = match chunk.iter().position(|&b| b == b'\n') {
            Some(i) => (i, true),
            None => (chunk.len(), false),
        };
        let room = (MAX_LINE_BYTES + 1).saturating_sub(buf.len());
        buf.extend_from_slice(&chunk[..take.min(room)]);
        total += take;
        rd.consume(take + usize::from(done));
        if done {
            return Ok(Some(total));
        }
    }
}

/// Connects to `path` and writes `request` as one line.
async fn send_request(
    path: &Path,
    request: &Request,
) -> Result<
    (
        BufReader<tokio::net::unix::OwnedReadHalf>,
        tokio::net::unix::OwnedWriteHalf,
    ),
    ClientError,
> {
    let stream = UnixStream::connect(path)
        .await
        .map_err(|source| ClientError::Connect {
            path: path.to_path_buf(),
            source,
        })?;
    let (rd, mut wr) = stream.into_split();
    let mut line = serde_json::to_vec(request).map_err(ClientError::Encode)?;
    line.push(b'\n');
    wr.write_all(&line).await.map_err(ClientError::Io)?;
    Ok((BufReader::new(rd), wr))
}

/// Client side: sends `request` on a fresh connection to `path` and reads the reply.
pub async fn call(path: &Path, request: &Request) -> Result<Reply, ClientError> {
    // The write half stays open until the reply is read: a closed one ends the request.
    let (mut rd, _wr) = send_request(path, request).await?;
    let mut reply = String::new();
    let n = rd.read_line(&mut reply).await.map_err(ClientError::Io)?;
    if n == 0 {
        return Err(ClientError::Closed);
    }
    serde_json::from_str(&reply).map_err(ClientError::Decode)
}

/// Client side of a streamed reply (`record`): sends `request` and hands each `record_data`
/// piece's bytes (base64 decoded) to `data` as it arrives, then returns the final reply. A connection that ends before
/// the final reply is [`ClientError::Closed`], after the pieces that came.
pub async fn call_streaming(
    path: &Path,
    request: &Request,
    mut data: impl FnMut(&[u8]) -> std::io::Result<()>,
) -> Result<Reply, ClientError> {
    // The write half stays open until the reply is read: a closed one ends the request.
    let (mut rd, _wr) = send_request(path, request).await?;
    let mut text = String::new();
    loop {
        text.clear();
        let n = rd.read_line(&mut text).await.map_err(ClientError::Io)?;
        if n == 0 || !text.ends_with('\n') {
            return Err(ClientError::Closed);
        }
        match serde_json::from_str(&text).map_err(ClientError::Decode)? {
            Reply::RecordData(d) => {
                let bytes = d.bytes().map_err(ClientError::Piece)?;
                data(&bytes).map_err(ClientError::Output)?
            }
            reply => return Ok(reply),
        }
    }
}

/// Why a client call failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Nothing listens at the socket.
    #[error("cannot connect to tpgd at {path} (is the daemon running? `systemctl status tpgd`; another socket: --socket PATH)")]
    Connect {
        /// The socket path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Reading or writing failed.
    #[error("talking to tpgd: {0}")]
    Io(#[source] std::io::Error),
    /// The daemon closed the connection without a reply.
    #[error("tpgd closed the connection without replying")]
    Closed,
    /// The request could not be encoded.
    #[error("encoding the request: {0}")]
    Encode(#[source] serde_json::Error),
    /// Storing a streamed piece failed (the caller's output file).
    #[error("writing what tpgd sent: {0}")]
    Output(#[source] std::io::Error),
    /// The reply is not what this tpgctl understands (version mismatch?).
    #[error("tpgd sent a reply this tpgctl does not understand: {0}")]
    Decode(#[source] serde_json::Error),
    /// A `record_data` piece marked base64 is not.
    #[error("tpgd sent a record_data piece whose data is not base64: {0}")]
    Piece(#[source] base64::DecodeError),
}

/// `None` for NaN/∞ so the JSON carries `null` instead of failing to round-trip.
pub fn known(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The acknowledgement names a command by the same word the request used.
    #[test]
    fn home_names_a_bad_finger() {
        let e = parse_request(r#"{"cmd":"home","finger":3}"#).unwrap_err();
        assert_eq!(e.kind, ErrorKind::BadValue);
        assert!(e.message.contains("finger = 3"), "{e}");
        parse_request(r#"{"cmd":"home","finger":2}"#)
            .unwrap()
            .validate()
            .unwrap();
    }

    #[test]
    fn command_names_are_the_request_names() {
        let step = Trajectory::Step {
            to_mm: 1.0,
            from_mm: None,
            time_s: 0.0,
        };
        let pairs = [
            (
                Request::Move {
                    finger: None,
                    position_mm: 1.0,
                },
                Command::Move {
                    finger: None,
                    position_mm: 1.0,
                },
            ),
            (Request::Grip {}, Command::Grip),
            (Request::Release {}, Command::Release),
            (
                Request::Trajectory {
                    finger: 0,
                    trajectory: step.clone(),
                },
                Command::Trajectory {
                    finger: 0,
                    trajectory: step,
                },
            ),
            (
                Request::Excite {
                    finger: 0,
                    program: ValveProgram::relative(vec![]),
                },
                Command::Excite {
                    finger: 0,
                    program: ValveProgram::relative(vec![]),
                },
            ),
            (Request::Estop {}, Command::Estop),
            (
                Request::Reset { finger: None },
                Command::Reset { finger: None },
            ),
            (
                Request::Home { finger: Some(2) },
                Command::Home { finger: Some(2) },
            ),
        ];
        for (request, command) in pairs {
            assert_eq!(request.name(), command.name(), "{command:?}");
        }
    }

    #[test]
    fn excite_requests_are_validated_field_by_field() {
        let ok = r#"{"cmd":"excite","finger":2,"program":{"relative_to":"absolute","segments":[{"kind":"ramp","from_v":5,"to_v":6,"duration_s":0.5},{"kind":"chirp","centre_v":5,"amplitude_v":0.5,"f0_hz":0.5,"f1_hz":4,"duration_s":2}],"margin_mm":3,"window_min_mm":10,"window_max_mm":60,"max_speed_mm_s":100}}"#;
        match parse_request(ok).unwrap() {
            Request::Excite { finger, program } => {
                assert_eq!(finger, 2);
                assert_eq!(program.segments.len(), 2);
                assert_eq!(program.window_mm(0.0, 75.0), (10.0, 60.0));
            }
            other => panic!("{other:?}"),
        }
        for (line, field) in [
            (
                r#"{"cmd":"excite","finger":3,"program":{"segments":[{"kind":"hold","v":0,"duration_s":1}]}}"#,
                "finger = 3",
            ),
            (
                r#"{"cmd":"excite","finger":0,"program":{"segments":[]}}"#,
                "program.segments =",
            ),
            (
                r#"{"cmd":"excite","finger":0,"program":{"segments":[{"kind":"hold","v":0,"duration_s":1},{"kind":"hold","v":7,"duration_s":1}]}}"#,
                "program.segments[1].v = 7",
            ),
            (
                r#"{"cmd":"excite","finger":0,"program":{"segments":[{"kind":"ramp","from_v":0,"to_v":1,"duration_s":-1}]}}"#,
                "program.segments[0].duration_s = -1",
            ),
            (
                r#"{"cmd":"excite","finger":0,"program":{"segments":[{"kind":"hold","v":0,"duration_s":1}],"max_speed_mm_s":0}}"#,
                "program.max_speed_mm_s = 0",
            ),
            (
                r#"{"cmd":"excite","finger":0,"program":{"segments":[{"kind":"hold","v":0,"duration_s":1}],"margin_mm":-2}}"#,
                "program.margin_mm = -2",
            ),
        ] {
            let e = parse_request(line).expect_err(line);
            assert_eq!(e.kind, ErrorKind::BadValue, "{line}: {e}");
            assert!(e.message.contains(field), "{line}: {e}");
        }
        for (line, stray) in [
            (
                r#"{"cmd":"excite","finger":0,"program":{"segments":[{"kind":"hold","v":0,"duration_s":1}],"speed":1}}"#,
                "speed",
            ),
            (
                r#"{"cmd":"excite","finger":0,"program":{"segments":[{"kind":"hold","v":0,"duration_s":1,"volts":2}]}}"#,
                "volts",
            ),
        ] {
            let e = parse_request(line).expect_err(line);
            assert_eq!(e.kind, ErrorKind::BadRequest, "{line}: {e}");
            assert!(
                e.message.contains(&format!("unknown field `{stray}`")),
                "{line}: {e}"
            );
        }
        let e = parse_request(
            r#"{"cmd":"excite","finger":0,"program":{"segments":[{"kind":"zap","v":0,"duration_s":1}]}}"#,
        )
        .unwrap_err();
        assert!(e.message.contains("unknown variant `zap`"), "{e}");
    }

    #[test]
    fn excite_is_checked_against_the_fingers_soft_limits() {
        let cfg = crate::config::Config::embedded().unwrap();
        let program = |margin_mm: f64| {
            let mut p =
                ValveProgram::relative(vec![crate::control::excite::ProgramSegment::Hold {
                    v: 0.0,
                    duration_s: 1.0,
                }]);
            p.margin_mm = margin_mm;
            p
        };
        let cmd = |margin_mm| Command::Excite {
            finger: 1,
            program: program(margin_mm),
        };
        assert!(check_motion(&cmd(5.0), &cfg, |_| 30.0).is_ok());
        let e = check_motion(&cmd(5.0), &cfg, |_| 2.0).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Rejected);
        assert!(
            e.message
                .contains("outside the program's window [5, 70] mm"),
            "{e}"
        );
        let e = check_motion(&cmd(40.0), &cfg, |_| 30.0).unwrap_err();
        assert!(
            e.message.contains("program.margin_mm = 40.0") && e.message.contains("soft_min_mm"),
            "{e}"
        );
    }

    #[test]
    fn requests_parse_and_validate() {
        assert_eq!(
            parse_request(r#"{"cmd":"status"}"#).unwrap(),
            Request::Status {}
        );
        assert_eq!(
            parse_request(r#"{"cmd":"move","finger":1,"position_mm":20}"#).unwrap(),
            Request::Move {
                finger: Some(1),
                position_mm: 20.0
            }
        );
        let t = parse_request(
            r#"{"cmd":"trajectory","finger":2,"trajectory":{"kind":"sine","amplitude_mm":5,"offset_mm":30,"frequency_hz":0.25}}"#,
        )
        .unwrap();
        assert!(matches!(
            t,
            Request::Trajectory {
                finger: 2,
                trajectory: Trajectory::Sine { .. }
            }
        ));
    }

    #[test]
    fn malformed_requests_name_what_is_wrong() {
        let e = parse_request("not json").unwrap_err();
        assert_eq!(e.kind, ErrorKind::BadRequest);
        let e = parse_request(r#"{"cmd":"fly"}"#).unwrap_err();
        assert!(e.message.contains("fly"), "{e}");
        let e = parse_request(r#"{"cmd":"move","finger":3,"position_mm":1}"#).unwrap_err();
        assert!(e.message.contains("finger = 3"), "{e}");
        let e = parse_request(r#"{"cmd":"move","position_mm":1,"speed":2}"#).unwrap_err();
        assert!(e.message.contains("speed"), "{e}");
        let e = parse_request(
            r#"{"cmd":"trajectory","finger":0,"trajectory":{"kind":"zigzag","to_mm":1}}"#,
        )
        .unwrap_err();
        assert!(e.message.contains("zigzag"), "{e}");
        let e = parse_request(
            r#"{"cmd":"trajectory","finger":0,"trajectory":{"kind":"sine","amplitude_mm":1,"offset_mm":1,"frequency_hz":0}}"#,
        )
        .unwrap_err();
        assert!(e.message.contains("trajectory.frequency_hz"), "{e}");
        let e = parse_request(r#"{"cmd":"record","seconds":0}"#).unwrap_err();
        assert!(e.message.contains("seconds"), "{e}");
    }

    #[test]
    fn every_command_rejects_an_unknown_field_by_name() {
        // One valid request per command, then the same with a stray field: each must be refused
        // naming the field (issue 11 item 2: `{"cmd":"grip","finger":0}` used to grip with all
        // three fingers, `{"cmd":"reload","path":...}` was acknowledged).
        let valid = [
            r#"{"cmd":"status"}"#,
            r#"{"cmd":"move","position_mm":10}"#,
            r#"{"cmd":"grip"}"#,
            r#"{"cmd":"release"}"#,
            r#"{"cmd":"trajectory","finger":0,"trajectory":{"kind":"step","to_mm":10}}"#,
            r#"{"cmd":"estop"}"#,
            r#"{"cmd":"reset"}"#,
            r#"{"cmd":"home"}"#,
            r#"{"cmd":"reload"}"#,
            r#"{"cmd":"stats"}"#,
            r#"{"cmd":"record","seconds":1}"#,
            r#"{"cmd":"debug_stall","ms":1}"#,
            r#"{"cmd":"excite","finger":1,"program":{"segments":[{"kind":"hold","v":0.5,"duration_s":0.05}]}}"#,
        ];
        let mut seen = std::collections::BTreeSet::new();
        for line in valid {
            let req = parse_request(line).unwrap_or_else(|e| panic!("{line}: {e}"));
            seen.insert(req.name());
            for stray in ["finger_typo", "path", "finger"] {
                // `finger` is a real field of move, trajectory and reset.
                if stray == "finger"
                    && ["move", "trajectory", "reset", "home", "excite"].contains(&req.name())
                {
                    continue;
                }
                let bad = format!("{},\"{stray}\":0}}", &line[..line.len() - 1]);
                let e = parse_request(&bad).expect_err(&bad);
                assert_eq!(e.kind, ErrorKind::BadRequest, "{bad}: {e}");
                assert!(
                    e.message.contains(&format!("unknown field `{stray}`")),
                    "{bad}: {e}"
                );
            }
        }
        assert_eq!(
            seen.len(),
            13,
            "a command is missing from this test: {seen:?}"
        );
        // Inside the trajectory too.
        let e = parse_request(
            r#"{"cmd":"trajectory","finger":0,"trajectory":{"kind":"step","to_mm":10,"speed":1}}"#,
        )
        .unwrap_err();
        assert!(e.message.contains("unknown field `speed`"), "{e}");
    }

    fn sine(amplitude_mm: f64, offset_mm: f64, frequency_hz: f64) -> Command {
        Command::Trajectory {
            finger: 1,
            trajectory: Trajectory::Sine {
                amplitude_mm,
                offset_mm,
                frequency_hz,
                start_time_s: 0.0,
            },
        }
    }

    #[test]
    fn trajectories_are_checked_against_the_physical_limits() {
        let cfg = crate::config::Config::embedded().unwrap();
        let here = |_| 20.0;
        let check = |c: &Command| check_motion(c, &cfg, here);
        // What the paper runs, and what the defaults allow.
        check(&sine(10.0, 30.0, 0.25)).unwrap();
        check(&sine(1.0, 30.0, 5.0)).unwrap();
        // issue 11 item 3: 1e308 Hz was acknowledged and faulted the finger non_finite; 250 Hz
        // drove the valve to its limits.
        for f in [1e308, 250.0, 5.01] {
            let e = check(&sine(1.0, 30.0, f)).unwrap_err();
            assert_eq!(e.kind, ErrorKind::BadValue);
            assert!(
                e.message.starts_with("trajectory.frequency_hz")
                    && e.message.contains("motion.max_frequency_hz = 5"),
                "{e}"
            );
        }
        // Speed 2π·4·25 = 628 mm/s > 500; acceleration (2π·5)²·15 = 14 804 mm/s² > 10 000 at a
        // speed of 471 mm/s.
        let e = check(&sine(25.0, 37.5, 4.0)).unwrap_err();
        assert!(e.message.contains("motion.max_speed_mm_s = 500"), "{e}");
        let e = check(&sine(15.0, 37.5, 5.0)).unwrap_err();
        assert!(e.message.contains("motion.max_acceleration_mm_s2"), "{e}");
        // The sine must stay inside the stroke.
        let e = check(&sine(10.0, 70.0, 0.25)).unwrap_err();
        assert!(
            e.message
                .starts_with("trajectory.offset_mm + amplitude_mm = 80")
                && e.message.contains("finger[1].limits"),
            "{e}"
        );
        // Ramps: speed from the current position when from_mm is absent.
        let ramp = |to_mm: f64, duration_s: f64, from_mm: Option<f64>| Command::Trajectory {
            finger: 0,
            trajectory: Trajectory::Ramp {
                to_mm,
                duration_s,
                from_mm,
                start_time_s: 0.0,
            },
        };
        check(&ramp(70.0, 1.0, None)).unwrap();
        let e = check(&ramp(70.0, 0.05, None)).unwrap_err();
        assert!(
            e.message.starts_with("trajectory.duration_s = 0.05")
                && e.message.contains("at least 0.1000 s"),
            "{e}"
        );
        check(&ramp(70.0, 0.05, Some(60.0))).unwrap();
        check(&ramp(70.0, 0.0, None)).unwrap(); // a step
        let e = check(&ramp(76.0, 10.0, None)).unwrap_err();
        assert!(e.message.starts_with("trajectory.to_mm = 76"), "{e}");
        // Steps and moves: inside the soft limits of every addressed finger.
        let step = Command::Trajectory {
            finger: 2,
            trajectory: Trajectory::Step {
                to_mm: 30.0,
                from_mm: Some(-1.0),
                time_s: 0.0,
            },
        };
        let e = check(&step).unwrap_err();
        assert!(e.message.starts_with("trajectory.from_mm = -1"), "{e}");
        let mut narrow = cfg.clone();
        narrow.finger[2].limits.soft_max_mm = 40.0;
        let mv = |finger| Command::Move {
            finger,
            position_mm: 50.0,
        };
        check_motion(&mv(Some(1)), &narrow, here).unwrap();
        let e = check_motion(&mv(None), &narrow, here).unwrap_err();
        assert!(e.message.contains("finger 2's soft limits [0, 40]"), "{e}");
        let e = check_motion(&Command::Grip, &narrow, here).unwrap_err();
        assert!(e.message.starts_with("gripper.grip_mm[2] = 45"), "{e}");
        check_motion(&Command::Release, &narrow, here).unwrap();
        check(&Command::Estop).unwrap();
    }

    #[test]
    fn replies_round_trip() {
        let r = Reply::Error(ApiError::bad_finger(7));
        let s = serde_json::to_string(&r).unwrap();
        assert!(s.contains(r#""reply":"error""#), "{s}");
        assert_eq!(serde_json::from_str::<Reply>(&s).unwrap(), r);
        let a = Reply::Ack(Ack {
            command: "move".into(),
            id: 3,
            cycle: 99,
        });
        let s = serde_json::to_string(&a).unwrap();
        assert_eq!(serde_json::from_str::<Reply>(&s).unwrap(), a);
    }

    #[test]
    fn trajectory_defaults_start_from_here() {
        let t = Trajectory::Step {
            to_mm: 30.0,
            from_mm: None,
            time_s: 0.0,
        };
        assert_eq!(
            t.to_reference(12.5),
            crate::control::Reference::Step {
                time_s: 0.0,
                from_mm: 12.5,
                to_mm: 30.0
            }
        );
    }
}

/// The file formats a recording can be written in (the `record` request's `format`,
/// `tpgctl record --format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordFormat {
    /// MCAP (the default): the telemetry channels of [`super::telemetry`] (the live view's
    /// topics and schemas), JSON messages, zstd-compressed chunks; read by Foxglove, the `mcap`
    /// CLI and libraries, ROS 2 tooling, `tpgctl plot`.
    #[default]
    Mcap,
    /// The sample schema's CSV (docs/recording.md), with `#` comment lines for the header and
    /// the trailer.
    Csv,
}

impl RecordFormat {
    /// The file name extension.
    pub fn extension(self) -> &'static str {
        match self {
            RecordFormat::Mcap => "mcap",
            RecordFormat::Csv => "csv",
        }
    }

    /// The name in the API and on the command line.
    pub fn name(self) -> &'static str {
        self.extension()
    }

    /// The format a file name's extension names (`.mcap`, `.csv`), if it names one.
    pub fn from_extension(path: &Path) -> Option<RecordFormat> {
        match path.extension()?.to_str()? {
            "mcap" => Some(RecordFormat::Mcap),
            "csv" => Some(RecordFormat::Csv),
            _ => None,
        }
    }

    /// Whether its files are text (CSV) rather than binary (MCAP).
    pub fn is_text(self) -> bool {
        matches!(self, RecordFormat::Csv)
    }
}
