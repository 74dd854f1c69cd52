//! The daemon's API backend: the [`Backend`] behind the API socket, built on the engine's
//! service end, and the API server task that also starts the reload worker
//! ([`super::reload_worker`]).
//!
//! * Status comes from the engine's lock-free status snapshot (seqlock, written every cycle) and
//!   the running configuration; nothing waits for the RT thread.
//! * Commands become [`EngineCommand`]s sent with `try_send`: a full queue is a `busy` error at
//!   once, never a wait; the reply is the engine's acknowledgement (the cycle that applied it).
//! * `reload` hands a job to the reload worker and waits for its report.
//! * `record` subscribes to the telemetry fan-out and streams to a file in
//!   `telemetry.record_dir` and to the client ([`recording::stream`]).

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::{mpsc, watch};

use super::api::{
    self, Ack, ApiError, Backend, Command, ErrorKind, FingerBoundCounts, FingerReport, LinkReport,
    McuReport, ProgramReport, RecordSummary, ReloadReport, RtReport, StatsReport, StatusReport,
};
use super::handles::{ServiceHandles, ServiceTask, ACK_TIMEOUT};
use super::recording;
use super::reload::Trigger;
use super::reload_worker::{self, reload_worker, ReloadJob};
use crate::config::Overrides;
use crate::finger::FingerState;
use crate::protocol::FingerId;
use crate::rt::channels::{EngineCommand, EngineEvent, RejectReason, Target};

/// How long an API `reload` waits for the worker's answer: the read, then one acknowledged
/// retune per finger, with slack. On expiry the client gets a "timed out" `busy` error; the
/// reload may still complete, and `status.last_reload` shows it.
pub const RELOAD_REPLY_TIMEOUT: Duration = Duration::from_secs(15);

/// Environment variable that enables the test hooks (docs/api.md "Test hooks").
pub const TEST_HOOKS_ENV: &str = "TPGD_TEST_HOOKS";

/// The [`Backend`] of the running daemon.
#[derive(Debug, Clone)]
pub struct DaemonBackend {
    h: ServiceHandles,
    jobs: mpsc::Sender<ReloadJob>,
    last_reload: Arc<Mutex<Option<ReloadReport>>>,
    test_hooks: bool,
    /// A `debug_stall` is running.
    stalling: Arc<AtomicBool>,
    /// The cap on concurrent recordings.
    record_slots: recording::RecordSlots,
}

fn event_to_ack(ev: EngineEvent, command: &str) -> Result<Ack, ApiError> {
    match ev {
        EngineEvent::Applied { id, cycle, .. } | EngineEvent::Retuned { id, cycle, .. } => {
            Ok(Ack {
                command: command.to_string(),
                id,
                cycle,
            })
        }
        EngineEvent::Rejected {
            id,
            cycle,
            reason: RejectReason::Expired,
            ..
        } => Err(ApiError::new(
            ErrorKind::Expired,
            format!(
                "{command}: the RT loop reached it only at cycle {cycle} (request {id}), after \
                 half of the {ACK_TIMEOUT:?} acknowledgement timeout: not executed"
            ),
        )),
        EngineEvent::Rejected {
            id,
            cycle,
            reason: reason @ (RejectReason::NotHomed | RejectReason::Homing),
            ..
        } => Err(ApiError::new(
            ErrorKind::Rejected,
            format!(
                "{command}: refused by the RT loop at cycle {cycle} (request {id}): {}",
                if reason == RejectReason::Homing {
                    "a finger it addresses is homing; wait for `tpgctl home` to finish (or \
                     `tpgctl estop` to stop it)"
                } else {
                    "a finger it addresses is not homed and its [finger.homing] required = true; \
                     run `tpgctl home` first"
                }
            ),
        )),
        EngineEvent::Rejected {
            id, cycle, reason, ..
        } => Err(ApiError::new(
            ErrorKind::Rejected,
            format!(
                "{command}: refused by the RT loop at cycle {cycle} (request {id}): {reason:?}"
            ),
        )),
        other => Err(ApiError::new(
            ErrorKind::Busy,
            format!("{command}: unexpected acknowledgement {other:?}"),
        )),
    }
}

/// The fingers a position command addresses (None: not a position command).
fn position_fingers(cmd: &Command) -> Option<[bool; api::FINGERS]> {
    Some(match cmd {
        Command::Move { finger: None, .. } | Command::Grip | Command::Release => {
            [true; api::FINGERS]
        }
        Command::Move {
            finger: Some(i), ..
        }
        | Command::Trajectory { finger: i, .. }
        // An open-loop program's window is in mm: it needs the zero too.
        | Command::Excite { finger: i, .. } => std::array::from_fn(|k| k == *i),
        Command::Estop | Command::Reset { .. } | Command::Home { .. } => return None,
    })
}

/// A position command to a finger that must be homed first, or that is homing, is refused here
/// with the finger named (the RT loop refuses it too, should the status have changed since).
fn check_homed(cmd: &Command, status: &crate::rt::channels::EngineStatus) -> Result<(), ApiError> {
    use crate::control::homing::HomingStatus;
    let Some(addressed) = position_fingers(cmd) else {
        return Ok(());
    };
    let name = cmd.name();
    for (i, f) in status.fingers.iter().enumerate() {
        if !addressed[i] || matches!(f.state, FingerState::Fault(_)) {
            continue;
        }
        if matches!(f.homing, HomingStatus::Homing(_)) {
            return Err(ApiError::new(
                ErrorKind::Rejected,
                format!(
                    "{name}: finger {i} is homing ({}); wait for `tpgctl home` to finish (or \
                     `tpgctl estop` to stop it)",
                    f.homing.name()
                ),
            ));
        }
        if f.homing_required && f.homing != HomingStatus::Homed {
            return Err(ApiError::new(
                ErrorKind::Rejected,
                format!(
                    "{name}: finger {i} is not homed (finger[{i}].homing.required = true): run \
                     `tpgctl home --finger {i}` (or `tpgctl home` for all) first"
                ),
            ));
        }
    }
    Ok(())
}

fn num(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

fn finger_id(index: usize) -> Result<FingerId, ApiError> {
    u8::try_from(index)
        .ok()
        .and_then(|i| FingerId::new(i).ok())
        .ok_or_else(|| ApiError::bad_finger(index))
}

impl DaemonBackend {
    fn target(finger: Option<usize>) -> Result<Target, ApiError> {
        Ok(match finger {
            None => Target::All,
            Some(i) => Target::One(finger_id(i)?),
        })
    }

    fn engine_command(&self, cmd: &Command) -> Result<EngineCommand, ApiError> {
        let cfg = self.h.config_snapshot();
        Ok(match cmd {
            Command::Move {
                finger,
                position_mm,
            } => EngineCommand::Move {
                target: Self::target(*finger)?,
                position_mm: *position_mm,
            },
            Command::Grip => EngineCommand::grip(cfg.gripper.grip_mm),
            Command::Release => EngineCommand::release(cfg.gripper.release_mm),
            Command::Trajectory { finger, trajectory } => {
                let id = finger_id(*finger)?;
                let here = self.h.status().fingers[id.index()].position_mm;
                let here = if here.is_finite() { here } else { 0.0 };
                EngineCommand::SetReference {
                    finger: id,
                    reference: trajectory.to_reference(here),
                }
            }
            Command::Excite { finger, program } => EngineCommand::Excite {
                finger: finger_id(*finger)?,
                program: Box::new(program.clone()),
            },
            Command::Estop => EngineCommand::EStop,
            Command::Reset { finger } => EngineCommand::Reset {
                target: Self::target(*finger)?,
            },
            Command::Home { finger } => EngineCommand::Home {
                target: Self::target(*finger)?,
            },
        })
    }

    fn lock_last(&self) -> std::sync::MutexGuard<'_, Option<ReloadReport>> {
        self.last_reload.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Backend for DaemonBackend {
    fn status(&self) -> StatusReport {
        let s = self.h.status();
        let cfg = self.h.config_snapshot();
        let fed = s.first_feedback;
        let fingers = s
            .fingers
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let tracking = f.state == FingerState::Tracking;
                FingerReport {
                    index: i,
                    state: f.state,
                    fault: match f.state {
                        FingerState::Fault(r) => Some(r.name().to_string()),
                        _ => None,
                    },
                    position_mm: fed.then_some(f.position_mm).and_then(num),
                    reference_mm: tracking.then_some(f.reference_mm).and_then(num),
                    error_mm: tracking.then_some(f.error_mm).and_then(num),
                    bound_mm: tracking.then_some(f.rho_mm).and_then(num),
                    // The valve command's offset from the 5 V centre (MPYE-5 datasheet: 5 V is
                    // the centre), i.e. the controller output after the valve sign.
                    u_v: fed.then_some(f.u_v - 5.0).and_then(num),
                    valve_v: fed.then_some(f.u_v).and_then(num),
                    pa_kpa: fed.then_some(f.pa_kpa).and_then(num),
                    pb_kpa: fed.then_some(f.pb_kpa).and_then(num),
                    controller: cfg
                        .finger
                        .get(i)
                        .and_then(|fc| serde_json::to_value(&fc.controller).ok()),
                    retune_cycle: f.retune_cycle,
                    feedback_age_cycles: f.feedback_age_cycles,
                    stop_reaction: f.stop.map(|a| a.name().to_string()),
                    bound_exits: f.bound_exits,
                    bound_reopens: f.bound_reopens,
                    homing: f.homing.name().to_string(),
                    homing_required: f.homing_required,
                    program: (f.program_id != 0).then(|| ProgramReport {
                        id: f.program_id,
                        segment: f.program_segment,
                        end: f.program_end.map(|e| e.name().to_string()),
                    }),
                }
            })
            .collect();
        let counters = match serde_json::to_value(s.link) {
            Ok(serde_json::Value::Object(m)) => m
                .into_iter()
                .filter_map(|(k, v)| v.as_u64().map(|n| (k, n)))
                .collect(),
            _ => Default::default(),
        };
        StatusReport {
            cycle: s.cycles,
            t_s: s.t_s,
            first_feedback: s.first_feedback,
            estop: s.estop,
            fingers,
            link: LinkReport {
                kind: cfg.link.kind().to_string(),
                problem: s.link_problem,
                counters,
            },
            mcu: Box::new(McuReport::new(
                s.mcu_seen,
                s.linking_up,
                s.mcu_version,
                s.mcu_faults,
                s.mcu_failsafe_ms,
                s.mcu_uptime_ms,
            )),
            rt: RtReport {
                cycles: s.cycles,
                overruns: s.rt.overruns,
                missed_periods: s.rt.missed_periods,
                overrun_fault: s.rt.overrun_fault,
                wake_latency_us: s.wake_latency_ns as f64 / 1000.0,
                wake_latency_max_us: s.wake_latency_max_ns as f64 / 1000.0,
                exec_us: s.exec_ns as f64 / 1000.0,
                exec_max_us: s.exec_max_ns as f64 / 1000.0,
                samples_dropped: s.drops.samples_dropped,
                events_dropped: s.drops.events_dropped,
            },
            last_reload: self.lock_last().clone(),
            // Absolute, so a client in another directory finds it (`tpgctl commission`).
            config_file: self
                .h
                .config_path
                .as_deref()
                .map(|p| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())),
        }
    }

    async fn command(&self, cmd: Command) -> Result<Ack, ApiError> {
        let name = cmd.name();
        // Physical limits first: nothing over them is acknowledged (issue 11 item 3).
        let status = self.h.status();
        api::check_motion(&cmd, &self.h.config_snapshot(), |i| {
            let here = status.fingers[i].position_mm;
            if here.is_finite() {
                here
            } else {
                0.0
            }
        })?;
        check_homed(&cmd, &status)?;
        let ec = self.engine_command(&cmd)?;
        let ev = self
            .h
            .submit_and_wait(ec, ACK_TIMEOUT)
            .await
            .map_err(ApiError::from)?;
        event_to_ack(ev, name)
    }

    async fn reload(&self) -> Result<ReloadReport, ApiError> {
        request_reload(&self.jobs, RELOAD_REPLY_TIMEOUT).await
    }

    async fn stats(&self) -> Result<StatsReport, ApiError> {
        let (cycle, stats) = self.h.stats(ACK_TIMEOUT).await.map_err(ApiError::from)?;
        let period_ns = self.h.config_snapshot().rt.period_ns();
        Ok(StatsReport {
            cycle,
            period_ns,
            summary: serde_json::to_value(stats.summary(period_ns)).unwrap_or_default(),
            wake_latency_bins: stats.wake_latency.bins().to_vec(),
            exec_time_bins: stats.exec_time.bins().to_vec(),
            cyclictest: stats.wake_latency.to_cyclictest().to_string(),
            fingers: self
                .h
                .status()
                .fingers
                .iter()
                .enumerate()
                .map(|(index, f)| FingerBoundCounts {
                    index,
                    bound_exits: f.bound_exits,
                    bound_reopens: f.bound_reopens,
                })
                .collect(),
        })
    }

    async fn record(
        &self,
        seconds: f64,
        format: crate::service::recorder::RecordFormat,
        data: mpsc::Sender<Vec<u8>>,
    ) -> Result<RecordSummary, ApiError> {
        use crate::service::recorder::RecordMeta;
        let _slot = self.record_slots.take()?;
        let cfg = self.h.config_snapshot();
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        let dir = &cfg.telemetry.record_dir;
        let file = if dir.as_os_str().is_empty() {
            None
        } else {
            Some(recording::create_file(dir, format, now.as_secs())?)
        };
        let meta = RecordMeta {
            started_unix_s: now.as_secs_f64(),
            seconds,
            period_us: cfg.rt.period_us,
            sample_decimation: cfg.telemetry.sample_decimation,
        };
        let rx = self.h.subscribe_samples();
        let h = self.h.clone();
        let r = recording::stream(
            rx,
            Duration::from_secs_f64(seconds),
            meta,
            format,
            file,
            Some(data),
            move || Some(h.status()),
        )
        .await;
        match &r {
            Ok(s) => tracing::info!(
                format = format.name(),
                rows = s.rows,
                lost_samples = s.lost_samples,
                skipped_periods = s.skipped_periods,
                file = ?s.file,
                "recording done"
            ),
            Err(e) => tracing::warn!("recording failed: {e}"),
        }
        r
    }

    async fn debug_stall(&self, ms: u64) -> Result<Ack, ApiError> {
        if !self.test_hooks {
            return Err(ApiError::new(
                ErrorKind::Unavailable,
                format!("debug_stall is a test hook: start tpgd with {TEST_HOOKS_ENV}=1"),
            ));
        }
        stall(&self.h, &self.stalling, ms).await
    }
}

/// The `debug_stall` hook: one stall at a time (a second while one runs is answered `busy`, so
/// concurrent stalls never add up; the engine also runs at most one per cycle).
#[cfg(any(debug_assertions, feature = "test-hooks"))]
async fn stall(h: &ServiceHandles, stalling: &AtomicBool, ms: u64) -> Result<Ack, ApiError> {
    use std::sync::atomic::Ordering;
    if stalling.swap(true, Ordering::AcqRel) {
        return Err(ApiError::new(
            ErrorKind::Busy,
            "debug_stall: another stall is running; stalls do not add up",
        ));
    }
    struct Clear<'a>(&'a AtomicBool);
    impl Drop for Clear<'_> {
        fn drop(&mut self) {
            self.0.store(false, Ordering::Release);
        }
    }
    let _clear = Clear(stalling);
    let ms = u32::try_from(ms).unwrap_or(u32::MAX);
    tracing::warn!(ms, "test hook: stalling the RT loop");
    let wait = ACK_TIMEOUT + Duration::from_millis(u64::from(ms));
    let ev = h
        .submit_and_wait(EngineCommand::DebugStall { ms }, wait)
        .await
        .map_err(ApiError::from)?;
    event_to_ack(ev, "debug_stall")
}

/// Without the test hooks compiled in (a release build without the `test-hooks` feature).
#[cfg(not(any(debug_assertions, feature = "test-hooks")))]
async fn stall(_: &ServiceHandles, _: &AtomicBool, _: u64) -> Result<Ack, ApiError> {
    Err(ApiError::new(
        ErrorKind::Unavailable,
        "debug_stall: this tpgd was built without the test hooks (a release build; build with \
         --features test-hooks)",
    ))
}

/// Queues an API reload and waits at most `timeout` for the worker's report.
async fn request_reload(
    jobs: &mpsc::Sender<ReloadJob>,
    timeout: Duration,
) -> Result<ReloadReport, ApiError> {
    reload_worker::request(jobs, Trigger::Api, None, timeout).await
}

async fn run(h: ServiceHandles, overrides: Overrides) {
    let cfg = h.config_snapshot();
    let path = cfg.api.socket.clone();
    let listener = match api::bind(&path, cfg.api.mode) {
        Ok(l) => l,
        Err(e) => {
            h.fail(format!("{e} (the operator socket is required)"));
            return;
        }
    };
    tracing::info!(socket = %path.display(), mode = format!("{:o}", cfg.api.mode), "api: listening");
    let bound = socket_identity(&path);
    let last = Arc::new(Mutex::new(None));
    match h.take_reload_jobs() {
        Some(jobs_rx) => {
            tokio::spawn(reload_worker(h.clone(), jobs_rx, last.clone(), overrides));
        }
        None => tracing::error!("reload: the worker was already started; reloads may not run"),
    }
    let backend = Arc::new(DaemonBackend {
        h: h.clone(),
        jobs: h.reload_jobs.clone(),
        last_reload: last,
        test_hooks: std::env::var(TEST_HOOKS_ENV).is_ok_and(|v| v == "1"),
        stalling: Arc::new(AtomicBool::new(false)),
        record_slots: recording::RecordSlots::default(),
    });
    let (stop_tx, stop_rx) = watch::channel(false);
    let hs = h.clone();
    tokio::spawn(async move {
        hs.shutting_down().await;
        let _ = stop_tx.send(true);
    });
    api::serve(
        listener,
        backend,
        api::ServeOptions::from_config(&cfg.api),
        stop_rx,
    )
    .await;
    // Only the socket this daemon bound: whatever replaced it meanwhile is not ours to remove.
    if bound.is_some() && socket_identity(&path) == bound {
        let _ = std::fs::remove_file(&path);
    }
}

/// Device and inode of the socket at `path` (not following a link), `None` if not a socket.
fn socket_identity(path: &std::path::Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::{FileTypeExt, MetadataExt};
    let m = std::fs::symlink_metadata(path).ok()?;
    m.file_type().is_socket().then(|| (m.dev(), m.ino()))
}

/// The operator side as a daemon task: the API server on `api.socket`, the reload worker (SIGHUP,
/// API, and the file watcher when `reload.watch_file`), removing the socket at shutdown.
pub fn task(overrides: Overrides) -> ServiceTask {
    Box::new(move |h| Box::pin(run(h, overrides)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::handles::AckError;
    use tokio::sync::oneshot;

    #[tokio::test(flavor = "current_thread")]
    async fn an_api_reload_times_out_when_the_worker_does_not_answer() {
        // A worker that took the job and never answers (as one blocked on a FIFO did).
        let (tx, mut rx) = mpsc::channel(1);
        let stuck = tokio::spawn(async move {
            let job = rx.recv().await;
            std::future::pending::<()>().await;
            drop(job);
        });
        let t0 = std::time::Instant::now();
        let e = request_reload(&tx, Duration::from_millis(200))
            .await
            .unwrap_err();
        assert_eq!(e.kind, ErrorKind::Busy);
        assert!(e.message.contains("timed out"), "{}", e.message);
        assert!(t0.elapsed() < Duration::from_secs(5));
        stuck.abort();
        // A full queue answers at once.
        let (tx, _rx) = mpsc::channel(1);
        let (first, _keep) = oneshot::channel();
        tx.try_send(ReloadJob {
            trigger: Trigger::Sighup,
            reply: Some(first),
            edit: None,
        })
        .unwrap();
        let e = request_reload(&tx, Duration::from_secs(60))
            .await
            .unwrap_err();
        assert!(
            e.message.contains("queue of reloads is full"),
            "{}",
            e.message
        );
    }

    #[test]
    fn engine_answers_map_to_acks_and_typed_errors() {
        let ok = event_to_ack(
            EngineEvent::Applied {
                id: 4,
                command: "move",
                cycle: 99,
            },
            "move",
        )
        .unwrap();
        assert_eq!((ok.id, ok.cycle, ok.command.as_str()), (4, 99, "move"));
        let e = event_to_ack(
            EngineEvent::Rejected {
                id: 5,
                command: "move",
                cycle: 100,
                reason: RejectReason::EStopLatched,
            },
            "move",
        )
        .unwrap_err();
        assert_eq!(e.kind, ErrorKind::Rejected);
        assert!(e.message.contains("EStopLatched") && e.message.contains("100"));
        let busy = ApiError::from(AckError::Timeout(Duration::from_secs(2)));
        assert_eq!(busy.kind, ErrorKind::Busy);
        assert_eq!(
            ApiError::from(AckError::ShuttingDown).kind,
            ErrorKind::ShuttingDown
        );
        assert!(finger_id(3).is_err() && finger_id(2).is_ok());
    }
}
