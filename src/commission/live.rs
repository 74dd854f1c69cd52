//! The wizard's [`Rig`] on a running daemon: every step is requests on its API socket
//! (docs/api.md), so `tpgctl commission` does nothing an operator could not do by hand with
//! `tpgctl home`, `tpgctl check`, `tpgctl identify` and `tpgctl reload`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::apply::Reloader;
use super::checks::FingerCheck;
use super::{Rig, StepFailure};
use crate::finger::FingerState;
use crate::service::api::{self, ReloadReport, Reply, Request, StatusReport};

/// How often the wizard polls `status` while it waits for the daemon.
const POLL: Duration = Duration::from_millis(50);

/// The running daemon behind its API socket.
pub struct LiveRig {
    socket: PathBuf,
    rt: tokio::runtime::Runtime,
    /// Longest wait for homing to end, s (the daemon's own `homing.timeout_ms` normally ends it
    /// first).
    pub home_timeout_s: f64,
    /// The checks' settings (`tpgctl commission --supply-kpa`).
    pub check_params: super::checks::CheckParams,
}

impl LiveRig {
    /// A rig on the daemon at `socket` (checked by a first `status`).
    pub fn connect(socket: &Path) -> Result<Self, StepFailure> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| StepFailure::gripper(format!("starting the async runtime: {e}")))?;
        let rig = Self {
            socket: socket.to_path_buf(),
            rt,
            home_timeout_s: 120.0,
            check_params: super::checks::CheckParams::default(),
        };
        rig.status()?;
        Ok(rig)
    }

    /// The socket.
    pub fn socket(&self) -> &Path {
        &self.socket
    }

    /// One request and its reply; an `error` reply is a failure naming the request.
    pub fn call(&self, request: &Request) -> Result<Reply, StepFailure> {
        match self.rt.block_on(api::call(&self.socket, request)) {
            Ok(Reply::Error(e)) => Err(StepFailure::gripper(format!(
                "tpgd refused {}: {e}",
                request.name()
            ))),
            Ok(r) => Ok(r),
            Err(e) => Err(StepFailure::gripper(e.to_string())),
        }
    }

    /// The daemon's status.
    pub fn status(&self) -> Result<StatusReport, StepFailure> {
        match self.call(&Request::Status {})? {
            Reply::Status(s) => Ok(s),
            other => Err(StepFailure::gripper(format!(
                "unexpected reply to status: {other:?}"
            ))),
        }
    }

    /// The async runtime the rig's requests run on (for the steps' own clients).
    pub fn runtime(&self) -> &tokio::runtime::Runtime {
        &self.rt
    }
}

/// One finger's state in the operator's words: `idle [hold] at 1.500 mm, homed`.
pub fn finger_line(f: &api::FingerReport) -> String {
    let state = match f.state {
        FingerState::Idle => "idle".to_string(),
        FingerState::Tracking => "tracking".to_string(),
        FingerState::Homing => "homing".to_string(),
        FingerState::OpenLoop => "open loop".to_string(),
        FingerState::Fault(r) => format!("fault {}", r.name()),
    };
    format!(
        "finger {}: {state}{}{}{}",
        f.index,
        f.stop_reaction
            .as_deref()
            .map_or(String::new(), |r| format!(" [{r}]")),
        f.position_mm
            .map_or(String::new(), |x| format!(" at {x:.3} mm")),
        if f.homing.is_empty() {
            String::new()
        } else {
            format!(", {}", f.homing.replace('_', " "))
        }
    )
}

impl Rig for LiveRig {
    fn config_path(&mut self) -> Result<PathBuf, StepFailure> {
        self.status()?.config_file.ok_or_else(|| {
            StepFailure::gripper(
                "tpgd runs the embedded default config (no --config file): there is no file to \
                 commission into; start it with --config FILE",
            )
        })
    }

    fn home(&mut self, fingers: &[usize]) -> Result<Vec<String>, StepFailure> {
        let all = fingers.len() == crate::protocol::FINGERS;
        let requests: Vec<Option<usize>> = if all {
            vec![None]
        } else {
            fingers.iter().map(|&i| Some(i)).collect()
        };
        for finger in requests {
            self.call(&Request::Home { finger }).map_err(|mut f| {
                f.finger = finger;
                f
            })?;
        }
        let t0 = Instant::now();
        loop {
            let s = self.status()?;
            let mine: Vec<&api::FingerReport> = s
                .fingers
                .iter()
                .filter(|f| fingers.contains(&f.index))
                .collect();
            if mine.iter().all(|f| f.state != FingerState::Homing) {
                let mut lines = Vec::new();
                for f in mine {
                    match (&f.fault, f.homing.as_str()) {
                        (None, "homed") => lines.push(finger_line(f)),
                        (Some(fault), _) => {
                            return Err(StepFailure::finger(
                                f.index,
                                format!(
                                    "homing faulted: {fault} ({}; docs/operating.md \"Homing\")",
                                    finger_line(f)
                                ),
                            ))
                        }
                        (None, other) => {
                            return Err(StepFailure::finger(
                                f.index,
                                format!(
                                    "homing stopped without finishing ({other}): aborted by a \
                                     hold, an MCU reboot or another request"
                                ),
                            ))
                        }
                    }
                }
                return Ok(lines);
            }
            if t0.elapsed().as_secs_f64() > self.home_timeout_s {
                return Err(StepFailure::gripper(format!(
                    "homing did not end within {} s",
                    self.home_timeout_s
                )));
            }
            std::thread::sleep(POLL);
        }
    }

    fn check(&mut self, finger: usize, may_move: bool) -> Result<FingerCheck, StepFailure> {
        super::live_steps::check(self, finger, may_move)
    }

    fn identify(&mut self, finger: usize, out: &Path) -> Result<String, StepFailure> {
        super::live_steps::identify(self, finger, out)
    }

    fn clear_fault(&mut self, finger: usize) -> Result<(), StepFailure> {
        self.call(&Request::Reset {
            finger: Some(finger),
        })
        .map(drop)
        .map_err(|mut f| {
            f.finger = Some(finger);
            f
        })
    }

    fn hold(&mut self) -> Vec<String> {
        let s = match self.status() {
            Ok(s) => s,
            Err(f) => return vec![format!("the fingers' state is unknown: {}", f.problem)],
        };
        s.fingers
            .iter()
            .map(|f| match (f.state, f.position_mm) {
                // A tracking finger is told to stay where it is (a reference that does not move).
                (FingerState::Tracking, Some(x)) => {
                    match self.call(&Request::Move {
                        finger: Some(f.index),
                        position_mm: x,
                    }) {
                        Ok(_) => format!("{}: told to hold there", finger_line(f)),
                        Err(e) => format!(
                            "{}: could not be told to hold: {}",
                            finger_line(f),
                            e.problem
                        ),
                    }
                }
                _ => finger_line(f),
            })
            .collect()
    }

    fn reloader(&mut self) -> &mut dyn Reloader {
        self
    }
}

impl Reloader for LiveRig {
    fn reload(&mut self) -> Result<ReloadReport, String> {
        match self
            .rt
            .block_on(api::call(&self.socket, &Request::Reload {}))
        {
            Ok(Reply::Reload(r)) => Ok(r),
            Ok(Reply::Error(e)) => Err(format!("reload refused: {e}")),
            Ok(other) => Err(format!("unexpected reply to reload: {other:?}")),
            Err(e) => Err(e.to_string()),
        }
    }

    fn running_controllers(&mut self) -> Result<Vec<Option<serde_json::Value>>, String> {
        let s = self.status().map_err(|f| f.problem)?;
        Ok(s.fingers.into_iter().map(|f| f.controller).collect())
    }
}
