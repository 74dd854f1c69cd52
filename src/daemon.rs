//! Start-up and shutdown of `tpgd` (docs/architecture.md "Threads"), used by `src/bin/tpgd.rs`.
//!
//! # Start-up order
//! 1. Configuration: the file (`--config`) or the embedded default, with the command-line
//!    overrides (`--sim`, `--socket`, `--rt-priority`, `--rt-cpu`), checked whole.
//! 2. `RtSetup::apply_process`: mlockall, mallopt, `/dev/cpu_dma_latency` — before any other
//!    thread exists, so MCL_FUTURE covers every later stack and allocation.
//! 3. Everything that allocates: the three fingers, the link (with `--sim` the MCU emulator on
//!    its own thread behind a `link::memory` pair, lockstep), the link-up handshake (MCU protocol
//!    version and failsafe), the queues, the engine.
//! 4. The RT thread `tpgd-rt` (stack `RtConfig::thread_stack_bytes`): it blocks the process
//!    signals (they go to the service), applies `RtSetup::apply_current_thread` and reports back;
//!    the main thread enforces the policy (`RtMode::Required` unless `--allow-non-rt`: refuse
//!    with the report's instructions, or warn loudly that it runs degraded) and only then lets
//!    the loop start.
//! 5. The tokio runtime for the non-RT side, with a small fixed number of workers pinned away
//!    from the RT CPU: it drains samples, events and hand-backs on a timer (never `recv()` on a
//!    queue the RT thread sends into), logs events through `tracing`, and talks to systemd:
//!    READY once the loop runs and feedback from all three fingers has arrived, WATCHDOG through
//!    `WatchdogGate` (only while the RT heartbeat advances), STATUS with the fingers' states,
//!    STOPPING at shutdown.
//!
//! # Shutdown
//! SIGTERM / SIGINT (or `--duration-s`): STOPPING, then the RT thread sends every finger's safe
//! output for `engine.shutdown_cycles` cycles and leaves its loop; the service drains the last
//! events, the runtime is shut down (extension tasks are cancelled), and the run's files
//! (`--latency-hist`, `--samples-csv`, `--metrics-json`) are written. Exit status 0, within a
//! few milliseconds of the signal. A stop nobody asked for — a task that failed
//! ([`ServiceHandles::fail`]: the operator socket could not be bound, the demo failed), the RT
//! thread ending on its own — is [`DaemonError::Service`]: `tpgd` exits non-zero.
//!
//! # Extension points for the operator side (issue 6)
//! [`ServiceHandles`] is what a service task gets: the command sender with acknowledgement
//! helpers ([`ServiceHandles::submit_and_wait`], [`ServiceHandles::stats`]), the status
//! snapshot, subscriptions to sample batches and events (the daemon owns the receivers and fans
//! out), SIGHUP notifications ([`ServiceHandles::reload_requests`]), the running configuration
//! and the shutdown signal. Tasks are passed to [`run_with`] as [`ServiceTask`]s.

mod service_loop;
mod threads;

pub use crate::service::handles::{AckError, ServiceHandles, ServiceTask};
pub use service_loop::status_line;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use crate::config::{CheckedConfig, Config, ConfigError, LinkSection, Overrides, SimWire};
use crate::demo::{self, run_report::RunRecorder};
use crate::finger::{Finger, FingerError};
use crate::link::memory::{pair, MemoryWire};
use crate::link::{await_link_up, Link, LinkError};
use crate::protocol::can::{CanIds, DEFAULT_BASE_ID};
use crate::protocol::{McuStatus, FINGERS};
use crate::rt::channels::{engine_channels, EngineStatus};
use crate::rt::engine::{Engine, EngineError, EngineExit, EngineParams};
use crate::rt::setup::{RtError, RtMode, RtSetup, RtSetupReport, RtVerdict};
use crate::rt::MonotonicClock;
use crate::service::systemd::Notifier;
use crate::sim::mcu::{spawn_with, LockstepError, LockstepHandle, LockstepOptions};
use crate::trajectory::TrajectorySpec;

use self::service_loop::ServiceLoop;
use self::threads::{block_process_signals, last_allowed_cpu, pin_away_from, sim_thread_hook};

/// What the command line asks for.
#[derive(Debug, Clone, Default)]
pub struct DaemonOptions {
    /// `--config FILE`; `None` runs the embedded default.
    pub config: Option<PathBuf>,
    /// `--sim`: the built-in simulated gripper whatever `[link]` says. With the simulator the
    /// RT thread is pinned (to `rt.cpu`, or the last CPU when unset) and the emulator thread
    /// shares that CPU one priority below (`sim_thread_hook`).
    pub sim: bool,
    /// `--allow-non-rt`: run without SCHED_FIFO, loudly degraded.
    pub allow_non_rt: bool,
    /// `--socket PATH`: overrides `api.socket`.
    pub socket: Option<PathBuf>,
    /// `--rt-priority P`: overrides `rt.priority`.
    pub rt_priority: Option<u8>,
    /// `--rt-cpu N`: overrides `rt.cpu`.
    pub rt_cpu: Option<usize>,
    /// `--sim-cpu N`: pin the simulator's thread to this CPU instead of the RT thread's (e.g.
    /// to measure the loop's wake-up latency without the emulator competing for its CPU).
    pub sim_cpu: Option<usize>,
    /// `--duration-s S`: stop after S seconds.
    pub duration: Option<Duration>,
    /// `--latency-hist FILE`: the wake-latency histogram in cyclictest's format at exit.
    pub latency_hist: Option<PathBuf>,
    /// `--exec-hist FILE`: the execution-time histogram in the same format.
    pub exec_hist: Option<PathBuf>,
    /// `--trajectory SPEC`: every finger starts this reference at the first cycle.
    pub trajectory: Option<TrajectorySpec>,
    /// `--samples-csv FILE`: every sample of the run (lab columns per finger).
    pub samples_csv: Option<PathBuf>,
    /// `--metrics-json FILE`: per-finger metrics of `--trajectory` at exit.
    pub metrics_json: Option<PathBuf>,
    /// `--metrics-window-s S`: the metrics cover S seconds from the first control step.
    pub metrics_window_s: Option<f64>,
    /// `--summary-json FILE`: RT statistics and final status at exit.
    pub summary_json: Option<PathBuf>,
    /// `--demo`: the guided grip / release / step run with live status, metrics and a plot.
    pub demo: Option<demo::DemoOptions>,
    /// Called on the RT thread right before its loop starts and right after it ends (before the
    /// engine is dropped; no
    /// command-line flag: the zero-allocation tests read the thread's allocator counters there,
    /// so that what the service side does around a running loop is measured on the RT side).
    pub rt_probe: Option<RtProbe>,
}

/// Where [`DaemonOptions::rt_probe`] is called.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtProbePoint {
    /// Set-up done, the first cycle next.
    LoopStart,
    /// The loop and its shutdown cycles are over (before the engine's memory is freed, which is
    /// teardown, not the loop).
    LoopEnd,
}

/// A callback on the RT thread ([`DaemonOptions::rt_probe`]); it must not allocate or block.
#[derive(Clone)]
pub struct RtProbe(pub Arc<dyn Fn(RtProbePoint) + Send + Sync>);

impl std::fmt::Debug for RtProbe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RtProbe")
    }
}

/// Why the daemon could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The configuration was rejected.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A finger could not be built (cannot happen for a checked config; kept typed).
    #[error("finger[{finger}]: {source}")]
    Finger {
        /// Which.
        finger: usize,
        /// Why.
        source: FingerError,
    },
    /// The link could not be opened or the MCU failed the link-up check.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The built-in simulator could not start.
    #[error(transparent)]
    Sim(#[from] LockstepError),
    /// The engine could not be built.
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// SCHED_FIFO was refused and `--allow-non-rt` was not given; the message says how to grant it.
    #[error(transparent)]
    Rt(#[from] RtError),
    /// A thread or the runtime could not be started, or the RT thread died.
    #[error("{what}: {detail}")]
    Thread {
        /// Which.
        what: &'static str,
        /// What happened.
        detail: String,
    },
    /// A service task failed (e.g. the operator socket could not be bound), or the service
    /// side stopped for a reason that is not a requested stop.
    #[error("{0}")]
    Service(String),
    /// An output file could not be written.
    #[error("cannot write {path}: {source}")]
    Output {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

/// What a finished run reports.
#[derive(Debug)]
pub struct DaemonExit {
    /// The RT set-up report.
    pub rt_report: RtSetupReport,
    /// The engine's statistics.
    pub engine: EngineExit,
    /// The last status.
    pub status: EngineStatus,
    /// Why it stopped (`SIGTERM`, `SIGINT`, `duration`, `demo`, `service`).
    pub reason: &'static str,
}

impl DaemonOptions {
    /// The command-line overrides, for the start-up load and every reload alike. Call it on
    /// the main thread before the daemon pins anything: it resolves the CPU a simulated link
    /// shares with the RT thread from the process's affinity.
    pub fn overrides(&self) -> Overrides {
        Overrides {
            sim: self.sim,
            socket: self.socket.clone(),
            rt_priority: self.rt_priority,
            rt_cpu: self.rt_cpu,
            sim_default_cpu: last_allowed_cpu(),
        }
    }
}

/// Loads the configuration the options ask for and applies the command-line overrides.
pub fn load_config(opts: &DaemonOptions) -> Result<CheckedConfig, ConfigError> {
    let ((mut cfg, table), origin) = match &opts.config {
        Some(p) => (Config::read_with_table(p)?, p.display().to_string()),
        None => (
            Config::parse_with_table(
                crate::config::DEFAULT_CONFIG_TOML,
                crate::config::EMBEDDED_ORIGIN,
            )?,
            crate::config::EMBEDDED_ORIGIN.to_string(),
        ),
    };
    opts.overrides().apply(&mut cfg);
    // The file's own keys (before the overrides): what the first reload compares with.
    Ok(cfg.check(&origin)?.with_file(table))
}
/// Runs the daemon with the built-in service only.
pub fn run(opts: DaemonOptions) -> Result<DaemonExit, DaemonError> {
    run_with(opts, Vec::new())
}

/// The link and, with `--sim`, the emulator behind it.
struct Transport {
    link: Box<dyn Link>,
    sim: Option<LockstepHandle>,
}

fn open_transport(cfg: &CheckedConfig, sim_cpu: Option<usize>) -> Result<Transport, DaemonError> {
    match &cfg.link {
        LinkSection::Sim(s) => {
            let wire = match s.wire {
                SimWire::Serial => MemoryWire::Serial,
                SimWire::Can => MemoryWire::Can(CanIds::new(DEFAULT_BASE_ID).map_err(|e| {
                    DaemonError::Thread {
                        what: "simulator",
                        detail: e.to_string(),
                    }
                })?),
            };
            let (host, mcu) = pair(s.capacity, wire);
            let opts = LockstepOptions {
                wire,
                on_thread_start: Some(sim_thread_hook(
                    cfg.rt.priority.saturating_sub(1).max(1),
                    sim_cpu.or(cfg.rt.cpu),
                )),
                ..LockstepOptions::default()
            };
            let handle = spawn_with(cfg.sim.clone(), mcu, opts)?;
            Ok(Transport {
                link: Box::new(host),
                sim: Some(handle),
            })
        }
        other => {
            let hw = other.hardware().ok_or(DaemonError::Thread {
                what: "link",
                detail: "no hardware link configured".into(),
            })?;
            Ok(Transport {
                link: hw.open()?,
                sim: None,
            })
        }
    }
}

fn build_fingers(
    cfg: &CheckedConfig,
    trajectory: Option<&TrajectorySpec>,
) -> Result<[Finger; FINGERS], DaemonError> {
    let period_s = cfg.period_s();
    let mut out = Vec::with_capacity(FINGERS);
    for (i, fc) in cfg.finger.iter().enumerate() {
        let mut f = Finger::new(fc, period_s)
            .map_err(|source| DaemonError::Finger { finger: i, source })?;
        if let Some(t) = trajectory {
            let _ = f.set_reference(t.0.clone());
        }
        out.push(f);
    }
    out.try_into().map_err(|_| DaemonError::Thread {
        what: "fingers",
        detail: "expected three fingers".into(),
    })
}

pub(crate) type RtJoin = std::thread::JoinHandle<Option<EngineExit>>;

/// Spawns the RT thread and returns its report; the loop waits for the `go` message.
fn spawn_rt(
    cfg: &CheckedConfig,
    engine: Engine<dyn Link, MonotonicClock>,
    probe: Option<RtProbe>,
) -> Result<(RtJoin, RtSetupReport, std::sync::mpsc::Sender<bool>), DaemonError> {
    let rt_cfg = cfg.rt.clone();
    let (report_tx, report_rx) = std::sync::mpsc::channel();
    let (go_tx, go_rx) = std::sync::mpsc::channel::<bool>();
    let handle = std::thread::Builder::new()
        .name("tpgd-rt".into())
        .stack_size(rt_cfg.thread_stack_bytes())
        .spawn(move || {
            block_process_signals();
            let report = RtSetup::apply_current_thread(&rt_cfg);
            if report_tx.send(report).is_err() {
                return None;
            }
            match go_rx.recv() {
                Ok(true) => {
                    if let Some(p) = &probe {
                        (p.0)(RtProbePoint::LoopStart);
                    }
                    Some(engine.run_then(|| {
                        if let Some(p) = &probe {
                            (p.0)(RtProbePoint::LoopEnd);
                        }
                    }))
                }
                _ => None,
            }
        })
        .map_err(|e| DaemonError::Thread {
            what: "cannot spawn the RT thread",
            detail: e.to_string(),
        })?;
    let report = report_rx.recv().map_err(|_| DaemonError::Thread {
        what: "RT thread",
        detail: "died during set-up".into(),
    })?;
    Ok((handle, report, go_tx))
}

/// Runs the daemon; `tasks` run on the service runtime with a [`ServiceHandles`] each.
pub fn run_with(opts: DaemonOptions, tasks: Vec<ServiceTask>) -> Result<DaemonExit, DaemonError> {
    let cfg = load_config(&opts)?;
    tracing::info!(
        origin = cfg.origin(),
        link = cfg.link.kind(),
        period_us = cfg.rt.period_us,
        "configuration loaded"
    );
    let process = RtSetup::apply_process(&cfg.rt);

    let mut transport = open_transport(&cfg, opts.sim_cpu)?;
    let timeout = Duration::from_millis(u64::from(cfg.engine.link_up_timeout_ms));
    let mcu: McuStatus = match await_link_up(transport.link.as_mut(), timeout) {
        Ok(s) => s,
        Err(e) => {
            if let Some(sim) = transport.sim.take() {
                let _ = sim.stop();
            }
            return Err(e.into());
        }
    };
    tracing::info!(
        version = %mcu.version,
        failsafe_ms = mcu.failsafe_timeout_ms,
        faults = mcu.faults.bits(),
        "link up"
    );
    let fingers = build_fingers(&cfg, opts.trajectory.as_ref())?;
    let (rt_end, service_end) = engine_channels(cfg.telemetry.capacities());
    let mut engine: Engine<dyn Link, MonotonicClock> = Engine::new(
        EngineParams::from(&*cfg),
        transport.link,
        MonotonicClock,
        fingers,
        rt_end,
    )?;
    engine.start_after_link_up(&mcu);

    let (rt_thread, report, go) = spawn_rt(&cfg, engine, opts.rt_probe.clone())?;
    let report = report.with_process(process);
    for line in report.to_string().lines() {
        tracing::info!("{line}");
    }
    let mode = if opts.allow_non_rt {
        RtMode::Degraded
    } else {
        RtMode::Required
    };
    let degraded = match report.enforce(mode) {
        Ok(RtVerdict::RealTime { warnings }) => {
            for w in warnings {
                tracing::warn!("{w}");
            }
            None
        }
        Ok(RtVerdict::Degraded { warning }) => {
            for line in warning.lines() {
                tracing::warn!("{line}");
            }
            Some(warning)
        }
        Err(e) => {
            let _ = go.send(false);
            let _ = rt_thread.join();
            if let Some(sim) = transport.sim.take() {
                let _ = sim.stop();
            }
            return Err(e.into());
        }
    };
    let rt_cpu = cfg.rt.cpu;
    if let Some(cpu) = rt_cpu {
        pin_away_from(cpu);
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .max_blocking_threads(4)
        .thread_name("tpgd-service")
        .enable_all()
        .on_thread_start(move || {
            if let Some(cpu) = rt_cpu {
                pin_away_from(cpu);
            }
        })
        .build()
        .map_err(|e| DaemonError::Thread {
            what: "cannot start the service runtime",
            detail: e.to_string(),
        });
    let runtime = match runtime {
        Ok(r) => r,
        Err(e) => {
            service_end.shared.request_stop();
            let _ = go.send(true);
            let _ = rt_thread.join();
            return Err(e);
        }
    };
    if go.send(true).is_err() {
        return Err(DaemonError::Thread {
            what: "RT thread",
            detail: "exited before the loop started".into(),
        });
    }

    let notifier = Arc::new(match Notifier::from_env() {
        Ok(n) => n,
        Err(e) => {
            tracing::error!("{e}; systemd notifications disabled");
            Notifier::disabled()
        }
    });
    let handles = ServiceHandles::new(
        service_end,
        cfg.clone(),
        opts.config.clone(),
        notifier,
        report.clone(),
    );
    let recorder =
        (opts.samples_csv.is_some() || opts.metrics_json.is_some()).then(|| RunRecorder::new(0));
    let mut tasks = tasks;
    if let Some(d) = opts.demo.clone() {
        tasks.push(demo::task(d));
    }
    if cfg.metrics.enabled {
        tasks.push(crate::service::metrics::task(cfg.metrics.clone()));
    }
    if cfg.live.enabled {
        tasks.push(crate::service::live::task(cfg.live.clone()));
    }
    let service = ServiceLoop {
        handles: handles.clone(),
        duration: opts.duration,
        degraded,
        recorder,
    };
    let (rt_thread, reason, recorder) =
        runtime.block_on(service.run(rt_thread, tasks, opts.demo.is_some()));
    runtime.shutdown_timeout(Duration::from_millis(20));

    let exit = rt_thread.join().map_err(|_| DaemonError::Thread {
        what: "RT thread",
        detail: "panicked".into(),
    })?;
    if let Some(sim) = transport.sim.take() {
        let _ = sim.stop();
    }
    let Some(exit) = exit else {
        return Err(DaemonError::Thread {
            what: "RT thread",
            detail: "exited without running".into(),
        });
    };
    let status = handles.status();
    write_outputs(&opts, &cfg, &exit, &status, recorder.as_ref())?;
    // A stop nobody asked for is a failure: the exit status must say so.
    let failure = handles.failure().or_else(|| match reason {
        "signals" => Some("cannot install the signal handlers".to_string()),
        "rt-thread-ended" => Some("the RT thread ended on its own".to_string()),
        _ => None,
    });
    if let Some(why) = failure {
        tracing::error!(reason, cycles = exit.cycles, "stopped: {why}");
        return Err(DaemonError::Service(why));
    }
    tracing::info!(
        reason,
        cycles = exit.cycles,
        overruns = exit.stats.counters.overruns,
        safe_commands_sent = exit.shutdown_commands_sent,
        "stopped"
    );
    Ok(DaemonExit {
        rt_report: report,
        engine: exit,
        status,
        reason,
    })
}

fn write_file(path: &PathBuf, text: &str) -> Result<(), DaemonError> {
    std::fs::write(path, text).map_err(|source| DaemonError::Output {
        path: path.clone(),
        source,
    })
}

fn write_outputs(
    opts: &DaemonOptions,
    cfg: &CheckedConfig,
    exit: &EngineExit,
    status: &EngineStatus,
    recorder: Option<&RunRecorder>,
) -> Result<(), DaemonError> {
    if let Some(p) = &opts.latency_hist {
        write_file(p, &exit.stats.wake_latency.to_cyclictest().to_string())?;
    }
    if let Some(p) = &opts.exec_hist {
        write_file(p, &exit.stats.exec_time.to_cyclictest().to_string())?;
    }
    if let Some(p) = &opts.summary_json {
        let summary = serde_json::json!({
            "rt": exit.stats.summary(cfg.rt.period_ns()),
            "status": status,
            "cycles": exit.cycles,
            "shutdown_commands_sent": exit.shutdown_commands_sent,
        });
        write_file(p, &format!("{summary:#}\n"))?;
    }
    if let Some(rec) = recorder {
        if let Some(p) = &opts.samples_csv {
            rec.write_csv(p, cfg.period_s())
                .map_err(|source| DaemonError::Output {
                    path: p.clone(),
                    source,
                })?;
        }
        if let (Some(p), Some(t)) = (&opts.metrics_json, &opts.trajectory) {
            let m = rec.metrics(&t.0, cfg.period_s(), opts.metrics_window_s);
            let text = serde_json::to_string_pretty(&m).unwrap_or_default();
            write_file(p, &format!("{text}\n"))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn overrides_match_the_daemons_start_up_overrides() {
        // With and without --rt-cpu: in --sim an unset rt.cpu is filled in with the shared
        // CPU, at start and again on every reload, so a reload sees no rt.cpu change.
        for rt_cpu in [Some(1), None] {
            let opts = DaemonOptions {
                sim: true,
                socket: Some("/tmp/t.sock".into()),
                rt_priority: Some(70),
                rt_cpu,
                ..Default::default()
            };
            let started = load_config(&opts).unwrap();
            assert!(started.rt.cpu.is_some(), "{rt_cpu:?}");
            let overrides = opts.overrides();
            // A reload runs on a service thread, pinned away from the RT CPU: it must not
            // resolve the shared CPU again.
            let file = std::thread::spawn(move || {
                let me = nix::unistd::Pid::from_raw(0);
                let mut only0 = nix::sched::CpuSet::new();
                only0.set(0).unwrap();
                nix::sched::sched_setaffinity(me, &only0).unwrap();
                let mut file = Config::embedded().unwrap();
                overrides.apply(&mut file);
                file
            })
            .join()
            .unwrap();
            // Re-reading the same file after the overrides: nothing changed.
            let d = crate::config::diff(&started, &file);
            assert!(d.is_empty(), "{rt_cpu:?}: {d:?}");
        }
    }

    #[test]
    fn overrides_apply_and_are_checked() {
        let opts = DaemonOptions {
            sim: true,
            socket: Some("/tmp/x.sock".into()),
            rt_priority: Some(80),
            rt_cpu: Some(1),
            ..Default::default()
        };
        let c = load_config(&opts).unwrap();
        assert_eq!(c.link.kind(), "sim");
        assert_eq!(c.api.socket, PathBuf::from("/tmp/x.sock"));
        assert_eq!((c.rt.priority, c.rt.cpu), (80, Some(1)));
        let bad = DaemonOptions {
            rt_priority: Some(0),
            ..Default::default()
        };
        let e = load_config(&bad).unwrap_err();
        assert_eq!(e.key(), Some("rt.priority"));
        let missing = DaemonOptions {
            config: Some("/nonexistent/tpgd.toml".into()),
            ..Default::default()
        };
        assert!(matches!(
            load_config(&missing),
            Err(ConfigError::Read { .. })
        ));
    }
}
