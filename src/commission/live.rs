//! The wizard's [`Rig`] on a running daemon: every step is requests on its API socket
//! (docs/api.md), so `tpgctl commission` does nothing an operator could not do by hand with
//! `tpgctl home`, `tpgctl check`, `tpgctl identify` and `tpgctl reload`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::apply::Reloader;
use super::check_live;
use super::checks::{self, FingerCheck};
use super::{Rig, StepFailure};
use crate::config::Config;
use crate::finger::FingerState;
use crate::service::api::{self, ReloadReport, Reply, Request, StatusReport};

/// The speed guard of the park after a cleared fault, mm/s: far above any piston speed, so that
/// only the window ends it.
const PARK_MAX_SPEED_MM_S: f64 = 10_000.0;

/// How long a finger parked after a cleared fault is left to come to rest, ms.
const PARK_SETTLE_MS: u64 = 500;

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
        check_steps(self, finger, may_move)
    }

    fn identify(&mut self, finger: usize, out: &Path) -> Result<String, StepFailure> {
        identify_steps(self, finger, out)
    }

    fn clear_fault(&mut self, finger: usize) -> Result<(), StepFailure> {
        self.call(&Request::Reset {
            finger: Some(finger),
        })
        .map_err(|mut f| {
            f.finger = Some(finger);
            f
        })?;
        // The reset leaves the finger in its idle hold, whose loops run a finger with a reversed
        // valve or swapped sensors away within milliseconds: park it open-loop at the closed
        // centre at once, as the checks do between their drives. No speed guard worth the name
        // (the park drives nothing; a guard would end it into that hold). A finger outside its
        // soft limits (not homed) cannot be parked and stays in the hold; the checks then say
        // why they cannot run.
        let mut park =
            checks::drive_program(checks::CENTRE_V, 0.001, (-1e6, 1e6), checks::CENTRE_V);
        park.max_speed_mm_s = PARK_MAX_SPEED_MM_S;
        let _ = self.call(&Request::Excite {
            finger,
            program: park,
        });
        // Let a finger that was moving come to rest before the checks read where it is.
        std::thread::sleep(Duration::from_millis(PARK_SETTLE_MS));
        Ok(())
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

// The checks and the identification experiment through the daemon, for [`LiveRig`].

/// The checks' drives swing about ±`window_half_mm` around the start: a finger closer than this
/// to a soft limit is moved to mid-stroke first, mm (the checks' own margin is half the window
/// plus 1 mm).
fn room_mm(p: &crate::commission::checks::CheckParams) -> f64 {
    0.5 * p.window_half_mm + 2.0
}

/// How long a move to mid-stroke may take before the checks run anyway, s.
const POSITION_TIMEOUT_S: f64 = 5.0;

/// The checks on `finger` ([`check_live::check_fingers`]) with the daemon's config file; with
/// `may_move`, first a closed-loop move to mid-stroke when the finger lacks room for the drives.
fn check_steps(
    rig: &mut LiveRig,
    finger: usize,
    may_move: bool,
) -> Result<FingerCheck, StepFailure> {
    let path = rig.config_path()?;
    let config = Config::load(&path)
        .map_err(|e| StepFailure::gripper(format!("the daemon's config: {e}")))?;
    let lim = &config.finger[finger].limits;
    let room = room_mm(&rig.check_params);
    let x = rig.status()?.fingers[finger]
        .position_mm
        .unwrap_or(f64::NAN);
    if may_move && !(x >= lim.soft_min_mm + room && x <= lim.soft_max_mm - room) {
        let mid = 0.5 * (lim.soft_min_mm + lim.soft_max_mm);
        // Refused (not homed with homing.required, a fault): the checks say why they cannot run.
        if rig
            .call(&crate::service::api::Request::Move {
                finger: Some(finger),
                position_mm: mid,
            })
            .is_ok()
        {
            let t0 = std::time::Instant::now();
            while t0.elapsed().as_secs_f64() < POSITION_TIMEOUT_S {
                std::thread::sleep(std::time::Duration::from_millis(50));
                let f = &rig.status()?.fingers[finger];
                let settled = f.position_mm.is_some_and(|p| (p - mid).abs() < 1.0);
                if settled || f.fault.is_some() {
                    break;
                }
            }
        }
    }
    let mut results =
        check_live::check_fingers(rig.socket(), &config, &[finger], &rig.check_params)
            .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
    results
        .pop()
        .ok_or_else(|| StepFailure::finger(finger, "the checks returned no result"))
}

/// The identification experiment on `finger` ([`crate::identify::run`], `tpgctl identify` with
/// its defaults), recorded to `out` (and its `.json` sidecar).
fn identify_steps(rig: &mut LiveRig, finger: usize, out: &Path) -> Result<String, StepFailure> {
    let opts = crate::identify::IdentifyOptions {
        finger,
        ..Default::default()
    };
    opts.validate()
        .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
    let file = crate::service::outfile::OutputFile::create(out, false)
        .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
    let socket = rig.socket().to_path_buf();
    let mut progress = |_: &str| {};
    let sum = rig
        .runtime()
        .block_on(crate::identify::run(
            &socket,
            &opts,
            file,
            out,
            &mut progress,
        ))
        .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
    Ok(format!(
        "{} rows over {:.1} s of experiment to {}",
        sum.rows,
        sum.experiment_s,
        out.display()
    ))
}
