//! The daemon's built-in service loop on tokio: drains samples, events and hand-backs every
//! `telemetry.drain_period_ms` (never `recv()` on a queue the RT thread sends into), logs events
//! through `tracing` (overruns rate-limited), resolves acknowledgements, fans samples and events
//! out to subscribers, and talks to systemd (READY after the first feedback, WATCHDOG through the
//! heartbeat gate, STATUS, STOPPING); SIGTERM / SIGINT / `--duration-s` / a task's shutdown
//! request stop the engine, SIGHUP goes to the reload subscribers.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::finger::FingerState;
use crate::rt::channels::{CycleSample, EngineEvent, EngineStatus, Handback};
use crate::service::systemd::WatchdogGate;

use super::RtJoin;
use crate::demo::run_report::RunRecorder;
use crate::service::handles::{ServiceHandles, ServiceTask};

/// The built-in service: drains, logs, notifies, handles signals.
pub(super) struct ServiceLoop {
    pub(super) handles: ServiceHandles,
    pub(super) duration: Option<Duration>,
    pub(super) degraded: Option<String>,
    pub(super) recorder: Option<RunRecorder>,
}

/// Rate limit of overrun warnings in the log (ros2_control #2236: floods).
const OVERRUN_LOG_EVERY: Duration = Duration::from_secs(1);

impl ServiceLoop {
    pub(super) async fn run(
        mut self,
        rt_thread: RtJoin,
        tasks: Vec<ServiceTask>,
        demo: bool,
    ) -> (RtJoin, &'static str, Option<RunRecorder>) {
        use tokio::signal::unix::{signal, SignalKind};
        let h = self.handles.clone();
        for t in tasks {
            tokio::spawn(t(h.clone()));
        }
        let cfg = h.config_snapshot();
        let drain_period = Duration::from_millis(u64::from(cfg.telemetry.drain_period_ms));
        let status_period = Duration::from_millis(u64::from(cfg.telemetry.status_period_ms));
        let mut drain = tokio::time::interval(drain_period);
        drain.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut status_tick = tokio::time::interval(status_period);
        status_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let ping = h.notifier.watchdog_ping_period();
        let mut watchdog = tokio::time::interval(ping.unwrap_or(Duration::from_secs(3600)));
        let mut gate = WatchdogGate::new(h.engine.shared.heartbeat.clone());
        let mut stop_poll = tokio::time::interval(Duration::from_millis(1));
        let mut shutdown_rx = h.shutdown_rx.clone();
        let deadline = self.duration.map(|d| tokio::time::Instant::now() + d);
        let sleep_until = tokio::time::sleep_until(
            deadline.unwrap_or_else(|| tokio::time::Instant::now() + Duration::from_secs(1 << 40)),
        );
        tokio::pin!(sleep_until);
        let signals = (
            signal(SignalKind::terminate()),
            signal(SignalKind::interrupt()),
            signal(SignalKind::hangup()),
        );
        let (mut sigterm, mut sigint, mut sighup) = match signals {
            (Ok(a), Ok(b), Ok(c)) => (a, b, c),
            _ => {
                tracing::error!("cannot install signal handlers; stopping");
                h.engine.shared.request_stop();
                return (rt_thread, "signals", self.recorder);
            }
        };
        let mut ready = false;
        // `[gripper] home_on_start`: home every finger once, after link-up and the first feedback.
        let mut home_pending = cfg.gripper.home_on_start;
        let mut stopping: Option<&'static str> = None;
        let mut batch = Vec::new();
        let mut events = Vec::new();
        let mut overrun_log = OverrunLog::default();
        loop {
            tokio::select! {
                _ = drain.tick() => {}
                _ = h.status_now.notified() => {
                    let _ = h.notifier.status(&self.status_text(&h.status()));
                    continue;
                }
                _ = status_tick.tick() => {
                    let s = h.status();
                    if ready || !s.first_feedback {
                        let _ = h.notifier.status(&self.status_text(&s));
                        continue;
                    }
                    // The first feedback arrived since the last drain: fall through, so READY
                    // goes out before any STATUS that no longer says "waiting for feedback".
                }
                _ = watchdog.tick(), if ping.is_some() => {
                    let _ = gate.poll(&h.notifier);
                    continue;
                }
                _ = stop_poll.tick(), if stopping.is_some() => {}
                _ = sigterm.recv(), if stopping.is_none() => stopping = Some(self.begin_stop("SIGTERM")),
                _ = sigint.recv(), if stopping.is_none() => stopping = Some(self.begin_stop("SIGINT")),
                _ = sighup.recv() => {
                    if h.reload.send(()).is_err() {
                        tracing::warn!("SIGHUP: no reload handler is running in this build; nothing reloaded");
                    } else {
                        tracing::info!("SIGHUP: reload requested");
                    }
                    continue;
                }
                _ = &mut sleep_until, if stopping.is_none() && deadline.is_some() => {
                    stopping = Some(self.begin_stop("duration"));
                }
                r = shutdown_rx.changed(), if stopping.is_none() => {
                    if r.is_ok() && *shutdown_rx.borrow() {
                        stopping = Some(self.begin_stop(if demo { "demo" } else { "service" }));
                    }
                }
            }
            self.drain_once(&mut batch, &mut events, &mut overrun_log);
            if !ready && h.status().first_feedback {
                ready = true;
                tracing::info!("first feedback from all fingers: ready");
                let _ = h.notifier.ready();
                let _ = h.notifier.status(&self.status_text(&h.status()));
            }
            if home_pending && ready && stopping.is_none() && !h.status().linking_up {
                use crate::rt::channels::{EngineCommand, Target};
                match h.engine.submit(EngineCommand::Home {
                    target: Target::All,
                }) {
                    Ok(id) => {
                        home_pending = false;
                        tracing::info!(id, "home_on_start: homing every finger");
                    }
                    // A full queue: again at the next drain.
                    Err(e) => tracing::debug!("home_on_start: {e}; retrying"),
                }
            }
            if rt_thread.is_finished() {
                if stopping.is_none() {
                    tracing::error!("the RT thread ended on its own");
                    stopping = Some(self.begin_stop("rt-thread-ended"));
                }
                self.drain_once(&mut batch, &mut events, &mut overrun_log);
                break;
            }
        }
        (rt_thread, stopping.unwrap_or("stopped"), self.recorder)
    }

    /// The STATUS= text: [`status_line`], then the last reload's outcome if there was one.
    fn status_text(&self, s: &EngineStatus) -> String {
        let line = status_line(s, self.degraded.is_some());
        match self.handles.reload_outcome() {
            Some(r) => format!("{line}; {r}"),
            None => line,
        }
    }

    fn begin_stop(&self, why: &'static str) -> &'static str {
        tracing::info!(reason = why, "shutting down: safe outputs to the valves");
        let _ = self.handles.notifier.stopping();
        self.handles.engine.shared.request_stop();
        let _ = self.handles.shutdown_tx.send(true);
        why
    }

    fn drain_once(
        &mut self,
        batch: &mut Vec<CycleSample>,
        events: &mut Vec<EngineEvent>,
        overruns: &mut OverrunLog,
    ) {
        let h = &self.handles;
        batch.clear();
        if h.engine.drain_samples(batch) > 0 {
            if let Some(r) = self.recorder.as_mut() {
                r.extend(batch);
            }
            if h.samples.receiver_count() > 0 {
                let _ = h.samples.send(Arc::new(std::mem::take(batch)));
            }
        }
        events.clear();
        h.engine.drain_events(events);
        for ev in events.iter() {
            log_event(ev, overruns);
            match ev {
                EngineEvent::Applied { id, .. }
                | EngineEvent::Retuned { id, .. }
                | EngineEvent::Rejected { id, .. } => {
                    if let Some(tx) = h.lock_acks().remove(id) {
                        let _ = tx.send(*ev);
                    }
                }
                _ => {}
            }
            let _ = h.events.send(*ev);
        }
        overruns.flush();
        h.engine.drain_handbacks(|hb| {
            if let Handback::Stats { id, cycle, stats } = hb {
                if let Some(tx) = h.lock_stats().remove(&id) {
                    let _ = tx.send((cycle, stats));
                }
            }
            // Everything else (old controllers and references, refused requests) is dropped
            // here, off the RT thread.
        });
    }
}

/// Aggregates overrun events: the first one is logged, then at most one summary per second.
#[derive(Debug, Default)]
struct OverrunLog {
    last_logged: Option<Instant>,
    unlogged: u64,
    worst_exec_ns: u64,
}

impl OverrunLog {
    fn overrun(&mut self, cycle: u64, exec_ns: u64, missed: u64) {
        let now = Instant::now();
        match self.last_logged {
            Some(t) if now.duration_since(t) < OVERRUN_LOG_EVERY => {
                self.unlogged += 1;
                self.worst_exec_ns = self.worst_exec_ns.max(exec_ns);
            }
            _ => {
                tracing::warn!(
                    cycle,
                    exec_us = exec_ns / 1000,
                    missed_periods = missed,
                    "overrun: cycle longer than the period (skipped, not caught up)"
                );
                self.last_logged = Some(now);
            }
        }
    }

    fn flush(&mut self) {
        if self.unlogged > 0
            && self
                .last_logged
                .is_some_and(|t| t.elapsed() >= OVERRUN_LOG_EVERY)
        {
            tracing::warn!(
                overruns = self.unlogged,
                worst_exec_us = self.worst_exec_ns / 1000,
                "more overruns in the last second"
            );
            self.unlogged = 0;
            self.worst_exec_ns = 0;
            self.last_logged = Some(Instant::now());
        }
    }
}

fn log_event(ev: &EngineEvent, overruns: &mut OverrunLog) {
    match *ev {
        EngineEvent::LoopStarted { .. } => tracing::info!("RT loop started"),
        EngineEvent::FirstFeedback { cycle } => tracing::debug!(cycle, "first feedback"),
        EngineEvent::Applied { id, command, cycle } => {
            tracing::debug!(id, command, cycle, "applied")
        }
        EngineEvent::Retuned {
            id,
            finger,
            cycle,
            bumpless,
        } => tracing::info!(
            id,
            finger = finger.index(),
            cycle,
            bumpless,
            "controller swapped"
        ),
        EngineEvent::Rejected {
            id,
            command,
            cycle,
            reason,
        } => tracing::warn!(id, command, cycle, ?reason, "request refused"),
        EngineEvent::FingerState {
            finger,
            cycle,
            from,
            to,
        } => match to {
            FingerState::Fault(reason) => tracing::warn!(
                finger = finger.index(),
                cycle,
                ?reason,
                "finger fault: safe valve output"
            ),
            _ => tracing::info!(finger = finger.index(), cycle, ?from, ?to, "finger state"),
        },
        EngineEvent::Homing {
            finger,
            cycle,
            event,
        } => log_homing(finger.index(), cycle, event),
        EngineEvent::HomeLost { cycle, reason } => tracing::warn!(
            cycle,
            ?reason,
            "every finger is not homed any more: run `tpgctl home`"
        ),
        EngineEvent::ProgramEnded {
            id,
            finger,
            cycle,
            end,
            segment,
            position_mm,
        } => match end {
            crate::control::excite::ProgramEnd::Completed => tracing::info!(
                id,
                finger = finger.index(),
                cycle,
                segment,
                position_mm,
                "excite program completed: holding"
            ),
            _ => tracing::warn!(
                id,
                finger = finger.index(),
                cycle,
                segment,
                position_mm,
                reason = end.name(),
                "excite program aborted"
            ),
        },
        EngineEvent::SegmentStarted {
            finger,
            cycle,
            segment,
        } => tracing::debug!(finger = finger.index(), cycle, segment, "segment started"),
        EngineEvent::Overrun {
            cycle,
            exec_ns,
            missed_periods,
        } => overruns.overrun(cycle, exec_ns, missed_periods),
        EngineEvent::OverrunFault { cycle, consecutive } => tracing::error!(
            cycle,
            consecutive,
            "too many overruns: every finger faulted"
        ),
        EngineEvent::LinkProblem { cycle, kind } => tracing::warn!(cycle, ?kind, "link problem"),
        EngineEvent::LinkRecovered { cycle } => tracing::info!(cycle, "link recovered"),
        EngineEvent::McuFaultsChanged { cycle, faults } => {
            tracing::warn!(
                cycle,
                faults = format!("{faults:#04x}"),
                "MCU faults changed"
            )
        }
        EngineEvent::Stopped {
            cycle,
            commands_sent,
        } => tracing::info!(cycle, commands_sent, "safe outputs sent"),
    }
}

/// The journal line of one homing step.
fn log_homing(finger: usize, cycle: u64, event: crate::control::homing::HomingEvent) {
    use crate::control::homing::HomingEvent;
    match event {
        HomingEvent::Started => tracing::info!(finger, cycle, "homing: started"),
        HomingEvent::StopFound {
            encoder_count,
            zero_count,
            home_mm,
        } => tracing::info!(
            finger,
            cycle,
            encoder_count,
            zero_count,
            home_mm,
            "homing: end stop detected at count {encoder_count}; zero set to {zero_count} (the \
             stop reads {home_mm} mm)"
        ),
        HomingEvent::Done { position_mm } => tracing::info!(
            finger,
            cycle,
            position_mm,
            "homing: done, backed off and holding"
        ),
        HomingEvent::Failed(fault) => {
            tracing::warn!(finger, cycle, ?fault, "homing: failed, the finger holds")
        }
    }
}

/// The STATUS= line: the fingers' states and the loop's health, e.g.
/// `f0 tracking 30.0 mm | f1 fault(stale_feedback) | f2 idle; cycle 12000, overruns 0`.
pub fn status_line(s: &EngineStatus, degraded: bool) -> String {
    let mut out = String::new();
    if degraded {
        out.push_str("DEGRADED (no SCHED_FIFO); ");
    }
    if s.estop {
        out.push_str("E-STOP; ");
    }
    for (i, f) in s.fingers.iter().enumerate() {
        if i > 0 {
            out.push_str(" | ");
        }
        match f.state {
            FingerState::Idle => out.push_str(&format!("f{i} idle")),
            FingerState::Tracking => {
                out.push_str(&format!("f{i} tracking {:.1} mm", f.position_mm))
            }
            FingerState::Homing => out.push_str(&format!("f{i} {}", f.homing.name())),
            FingerState::OpenLoop => out.push_str(&format!(
                "f{i} open_loop {:.1} mm (excite segment {})",
                f.position_mm, f.program_segment
            )),
            FingerState::Fault(r) => out.push_str(&format!("f{i} fault({})", r.name())),
        }
    }
    out.push_str(&format!("; cycle {}, overruns {}", s.cycles, s.rt.overruns));
    if !s.first_feedback {
        out.push_str(", waiting for feedback");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::finger::FaultReason;

    #[test]
    fn status_lines_name_states_and_faults() {
        let mut s = EngineStatus {
            cycles: 1200,
            first_feedback: true,
            ..Default::default()
        };
        s.fingers[0].state = FingerState::Tracking;
        s.fingers[0].position_mm = 29.96;
        s.fingers[1].state = FingerState::Fault(FaultReason::StaleFeedback);
        s.fingers[2].state = FingerState::Fault(FaultReason::SensorFault(4));
        assert_eq!(
            status_line(&s, false),
            "f0 tracking 30.0 mm | f1 fault(stale_feedback) | f2 fault(sensor_fault); cycle 1200, overruns 0"
        );
        assert!(status_line(&s, true).starts_with("DEGRADED"));
    }
}
