//! The real-time engine: the cycle of docs/architecture.md "The cycle", one call of
//! [`Engine::run_cycle`] per period.
//!
//! 1. Wake at the absolute deadline ([`PeriodicClock::wait_next`]); record wake latency and the
//!    previous cycle's execution time ([`RtStats::record`]); an overrun is counted and skipped
//!    (never a burst), and when the overrun detector latches every finger faults (`Overrun`).
//! 2. Drain the link: decode every frame, keep the newest feedback per finger; an McuStatus
//!    updates the MCU's fault bits (FAILSAFE / VALVE_SUPPLY fault the fingers, ESTOP e-stops
//!    them); a link error is reported once per episode and a disconnected link faults every
//!    finger at once (`LinkFault`).
//! 3. Drain at most `max_commands_per_cycle` requests with `try_recv`, and only while the
//!    hand-back queue has room for everything they could hand back (3 items each), so whatever
//!    they replace (references, controllers) is freed off-RT.
//! 4. Step each finger: reference → controller → safety → valve volts → DAC code. A finger
//!    without fresh feedback for its `feedback_timeout_ms` faults with its safe output
//!    (`finger::Finger::step`).
//! 5. Send one command frame for the three valves with the next sequence number.
//! 6. `try_send` a sample (every `sample_decimation` cycles) and the cycle's events; publish the
//!    status snapshot.
//! 7. Bump the heartbeat. The execution time is measured by the next `wait_next`.
//!
//! ENABLE (docs/protocol.md §5 "ENABLE and the stop reactions") is set only while some finger
//! drives its valve (tracking, or holding as its stop reaction); when every finger's stop hands
//! its valve to the MCU (`safe_output`), and at shutdown, commands go out with ENABLE clear and
//! the VALVE_SAFE that answers them is stripped (also after ENABLE is set again, until feedback
//! answers the first enabling command).
//!
//! Generic over the [`Link`] and the [`Clock`], so tests drive it with a [`ManualClock`] and an
//! in-thread emulator. After [`Engine::new`] nothing here allocates or frees: the counting
//! allocator of `tests/engine_alloc.rs` proves it over 60 000 cycles with command bursts and
//! retunes. Nothing here blocks except the sleep to the next deadline.
//!
//! # Homing
//! `Home` starts each addressed finger's homing sequence (`tpg_control::homing`); its steps are
//! journalled as [`EngineEvent::Homing`]. Position commands (move, move_each, set_reference(s))
//! to a finger that is homing are refused (`Homing`; `Hold` aborts it), and to a finger with
//! `homing.required` that is not homed (`NotHomed`). The MCU's counts restart when it reboots:
//! an McuStatus whose uptime went back (not a wrap) or that newly reports WATCHDOG_RESET clears
//! every finger's `homed` ([`EngineEvent::HomeLost`], `mcu_rebooted`); so does a link that
//! disconnects (`link_lost`): the engine cannot see what happened to the MCU behind it.
//!
//! # Faults and resets
//! - E-stop: every finger faults (`EStop`) and each command carries ESTOP until a reset, unless
//!   all three fingers hold after an e-stop (`stop.e_stop = "hold"`): then the e-stop is latched
//!   here and the holds go out with ENABLE (the MCU would centre every valve under ESTOP).
//! - Reset (all): clears the faulted fingers (they go Idle; a tracking finger is left alone), the
//!   e-stop and the overrun latch, and sets RESET_FAULTS on
//!   every command until feedback answering one of them arrives. Until then the MCU's VALVE_SAFE
//!   bit (set while it was e-stopped) is stripped from the feedback and McuStatus faults are not
//!   acted on: they describe the MCU before it saw the reset (one tick of transport delay).
//! - Link-up (docs/protocol.md §5 "Link-up"): from the first command the engine sends
//!   RESET_FAULTS with ENABLE clear (valves held at centre, VALVE_SAFE expected and stripped)
//!   until feedback answers one of those commands and the MCU's newest status shows no latched
//!   FAILSAFE, WATCHDOG_RESET (or ESTOP, unless the engine is e-stopped); only then does it set ENABLE.
//!   Feedback answering a command sent before that first ENABLE (several may be in flight on a
//!   slow transport) still says VALVE_SAFE, rightly, and is stripped too. A latched ESTOP is kept (the
//!   engine starts e-stopped, [`Engine::start_after_link_up`]). When the latches have not
//!   cleared after [`LINK_UP_MAX_MS`], every finger faults (`McuFault`) and the engine keeps
//!   resetting with ENABLE clear.
//!
//! [`ManualClock`]: super::clock::ManualClock

use tpg_control::excite::{ProgramEnd, StartRefusal};
use tpg_control::finger::{
    FaultReason, Finger, FingerFeedback, FingerOutput, FingerState, StopAction, SwapOutcome,
};
use tpg_control::homing::HomingEvent;
use tpg_control::Reference;
use tpg_link::{Link, LinkError};
use tpg_protocol::{
    CommandFlags, DacCode, Feedback, FeedbackStatus, FingerId, McuFaults, McuFrame, McuStatus,
    ValveCommand, FINGERS,
};

use super::channels::{
    CycleSample, EngineCommand, EngineEvent, EngineRequest, EngineStatus, FingerSample,
    FingerStatus, Handback, HomeLostReason, LinkEventKind, RejectReason, RtEnd, Target,
};
use super::clock::{Clock, ClockError, PeriodicClock, Wake};
use super::stats::{RtStats, StatsError};

/// How long link-up may keep resetting before the fingers fault: 2.5 status heartbeats
/// (docs/protocol.md §1, 10 Hz), though an MCU that follows §2.3 reports a cleared latch at once.
pub const LINK_UP_MAX_MS: u64 = 250;

/// McuStatus latches link-up clears with RESET_FAULTS before it sets ENABLE.
const LINK_UP_LATCHES: McuFaults = McuFaults::FAILSAFE.union(McuFaults::WATCHDOG_RESET);

/// Hand-back items one request can produce at most (three replaced references).
const HANDBACK_PER_COMMAND: usize = FINGERS;

/// The engine's parameters (from `[rt]`, `[engine]` and `[telemetry]`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EngineParams {
    /// Loop period, ns.
    pub period_ns: u64,
    /// Overrun score that faults every finger.
    pub overrun_limit: u32,
    /// Histogram range, µs.
    pub histogram_max_us: usize,
    /// Requests per cycle at most.
    pub max_commands_per_cycle: usize,
    /// Cycles the safe outputs are sent at shutdown.
    pub shutdown_cycles: u32,
    /// A sample every N cycles.
    pub sample_decimation: u32,
    /// McuStatus bits that fault every finger.
    pub mcu_fault_mask: McuFaults,
}

/// Why an engine could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    /// The period is unusable.
    #[error(transparent)]
    Clock(#[from] ClockError),
    /// The histogram size is unusable.
    #[error(transparent)]
    Stats(#[from] StatsError),
    /// A finger was built for another period.
    #[error("finger[{finger}] was built for a period of {finger_period_s} s, the engine runs at {engine_period_s} s")]
    FingerPeriod {
        /// Which finger.
        finger: usize,
        /// Its period.
        finger_period_s: f64,
        /// The engine's.
        engine_period_s: f64,
    },
}

/// What one cycle did (for tests and the daemon's bookkeeping).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleReport {
    /// The wake-up.
    pub wake: Wake,
    /// Feedback frames delivered by the link this cycle.
    pub frames: usize,
    /// Requests handled.
    pub commands: usize,
    /// The command frame that was sent (or attempted).
    pub sent: ValveCommand,
    /// The link accepted it.
    pub sent_ok: bool,
}

/// What [`Engine::run`] returns.
#[derive(Debug)]
pub struct EngineExit {
    /// Timing statistics of the whole run.
    pub stats: RtStats,
    /// Cycles run (shutdown cycles included).
    pub cycles: u64,
    /// Safe-output commands the link accepted at shutdown.
    pub shutdown_commands_sent: u32,
}

/// The RT engine. See the module doc.
pub struct Engine<L: Link + ?Sized, C: Clock> {
    link: Box<L>,
    clock: PeriodicClock<C>,
    fingers: [Finger; FINGERS],
    rt: RtEnd,
    stats: RtStats,
    params: EngineParams,
    period_s: f64,
    seq: u16,
    cycle: u64,
    /// Newest feedback per finger received this cycle.
    latest: [Option<Feedback>; FINGERS],
    /// The last McuStatus seen this cycle.
    latest_status: Option<McuStatus>,
    fed: [bool; FINGERS],
    first_feedback: bool,
    feedback_age: [u64; FINGERS],
    estop: bool,
    overrun_latched: bool,
    /// Send RESET_FAULTS until feedback echoes a command at or after this sequence.
    reset_from_seq: Option<u16>,
    /// Link-up is under way: RESET_FAULTS without ENABLE (module doc).
    linking_up: bool,
    /// The first command with ENABLE after commands without it: until feedback echoes it or a
    /// later one, VALVE_SAFE answers a command that did not enable the valves (the transport
    /// may hold more than one command in flight).
    enable_from_seq: Option<u16>,
    /// The last command sent carried ENABLE.
    sent_enable: bool,
    /// Cycles link-up has taken so far.
    link_up_cycles: u64,
    link_problem: bool,
    mcu_faults: McuFaults,
    mcu_seen: bool,
    /// The newest McuStatus (version, failsafe and uptime for the status snapshot).
    mcu_status: Option<McuStatus>,
    states: [FingerState; FINGERS],
    segments: [Option<u32>; FINGERS],
    outputs: [Option<FingerOutput>; FINGERS],
    retunes: [(u64, u64); FINGERS],
    /// The last `excite` request per finger (0: none) and how it ended (None: playing or none).
    programs: [(u64, Option<ProgramEnd>); FINGERS],
    wake_max_ns: u64,
    exec_max_ns: u64,
    last_wake: Option<Wake>,
    /// Periods skipped since the last sample that reached the queue ([`CycleSample::missed_periods`]).
    missed_since_sample: u64,
    stopped: bool,
    /// A test-hook stall ran in this cycle's command drain.
    #[cfg(any(debug_assertions, feature = "test-hooks"))]
    stalled_this_cycle: bool,
}

impl<L: Link + ?Sized, C: Clock> Engine<L, C> {
    /// Builds the engine; all of its memory is allocated here.
    pub fn new(
        params: EngineParams,
        link: Box<L>,
        clock: C,
        fingers: [Finger; FINGERS],
        rt: RtEnd,
    ) -> Result<Self, EngineError> {
        let clock = PeriodicClock::with_clock(clock, params.period_ns, params.overrun_limit)?;
        let stats = RtStats::new(params.histogram_max_us)?;
        let period_s = params.period_ns as f64 * 1e-9;
        for (i, f) in fingers.iter().enumerate() {
            if (f.period_s() - period_s).abs() > 1e-12 {
                return Err(EngineError::FingerPeriod {
                    finger: i,
                    finger_period_s: f.period_s(),
                    engine_period_s: period_s,
                });
            }
        }
        let states = [fingers[0].state(), fingers[1].state(), fingers[2].state()];
        Ok(Self {
            link,
            clock,
            fingers,
            rt,
            stats,
            params,
            period_s,
            seq: 0,
            cycle: 0,
            latest: [None; FINGERS],
            latest_status: None,
            fed: [false; FINGERS],
            first_feedback: false,
            feedback_age: [0; FINGERS],
            estop: false,
            overrun_latched: false,
            reset_from_seq: Some(1),
            linking_up: true,
            enable_from_seq: None,
            sent_enable: false,
            link_up_cycles: 0,
            link_problem: false,
            mcu_faults: McuFaults::EMPTY,
            mcu_seen: false,
            mcu_status: None,
            states,
            segments: [None; FINGERS],
            outputs: [None; FINGERS],
            retunes: [(0, 0); FINGERS],
            programs: [(0, None); FINGERS],
            wake_max_ns: 0,
            exec_max_ns: 0,
            last_wake: None,
            missed_since_sample: 0,
            stopped: false,
            #[cfg(any(debug_assertions, feature = "test-hooks"))]
            stalled_this_cycle: false,
        })
    }

    /// Applies what link-up learnt from the MCU's first status (see the module doc): its
    /// latches are cleared by the link-up's RESET_FAULTS, a latched ESTOP is kept (the engine
    /// starts e-stopped).
    pub fn start_after_link_up(&mut self, status: &McuStatus) {
        self.mcu_seen = true;
        self.mcu_faults = status.faults;
        self.mcu_status = Some(*status);
        if status.faults.contains(McuFaults::ESTOP) {
            self.estop = true;
            for f in &mut self.fingers {
                f.estop();
            }
        }
    }

    /// Whether link-up is still under way (commands carry RESET_FAULTS, ENABLE clear).
    pub fn linking_up(&self) -> bool {
        self.linking_up
    }

    /// The fingers (tests and the daemon read their state between runs).
    pub fn fingers(&self) -> &[Finger; FINGERS] {
        &self.fingers
    }

    /// The timing statistics so far.
    pub fn stats(&self) -> &RtStats {
        &self.stats
    }

    /// The link.
    pub fn link(&self) -> &L {
        &self.link
    }

    /// The link, mutable (tests inject faults into an in-thread emulator through it).
    pub fn link_mut(&mut self) -> &mut L {
        &mut self.link
    }

    /// The clock.
    pub fn clock(&self) -> &C {
        self.clock.clock()
    }

    /// Cycles run.
    pub fn cycles(&self) -> u64 {
        self.cycle
    }

    /// Whether the e-stop is latched.
    pub fn estopped(&self) -> bool {
        self.estop
    }

    /// Runs until the service asks to stop, then sends the safe outputs for
    /// `shutdown_cycles` cycles and returns the statistics.
    pub fn run(mut self) -> EngineExit {
        while !self.rt.shared.stop_requested() {
            self.run_cycle();
        }
        let sent = self.shutdown();
        self.into_exit(sent)
    }

    /// Runs `n` cycles (tests, benches).
    pub fn run_cycles(&mut self, n: u64) {
        for _ in 0..n {
            self.run_cycle();
        }
    }

    /// The statistics, after [`Engine::shutdown`].
    pub fn into_exit(self, shutdown_commands_sent: u32) -> EngineExit {
        EngineExit {
            cycles: self.cycle,
            stats: self.stats,
            shutdown_commands_sent,
        }
    }

    /// One full cycle (module doc, steps 1–7).
    ///
    /// # Real-time
    ///
    /// This is the RT thread's whole period. After start-up it allocates nothing, locks no
    /// mutex, logs nothing and blocks only in the clock's absolute sleep; the link and channels
    /// are used with non-blocking calls only (tests/engine_alloc.rs counts allocations over 60
    /// 000 cycles).
    pub fn run_cycle(&mut self) -> CycleReport {
        let wake = self.wake();
        let frames = self.poll_link();
        let commands = self.apply_commands();
        self.step_fingers();
        let (sent, sent_ok) = self.send(None);
        self.publish(&wake);
        self.rt.beat();
        self.cycle += 1;
        CycleReport {
            wake,
            frames,
            commands,
            sent,
            sent_ok,
        }
    }

    /// Sends every finger's safe output for `shutdown_cycles` cycles (still on the period, still
    /// draining the link) and marks the status stopped. Returns how many commands the link
    /// accepted. Used on SIGTERM / SIGINT.
    pub fn shutdown(&mut self) -> u32 {
        // Through each finger's own calibration: the volts a DAC with another full scale needs
        // for the safe setpoint are not the nominal 10 V / 4096 code.
        let safe: [DacCode; FINGERS] = std::array::from_fn(|i| self.fingers[i].safe_output_code());
        let mut accepted = 0;
        for _ in 0..self.params.shutdown_cycles {
            let wake = self.wake();
            self.poll_link();
            let (_, ok) = self.send(Some(safe));
            accepted += u32::from(ok);
            self.stopped = true;
            self.publish(&wake);
            self.rt.beat();
            self.cycle += 1;
        }
        self.rt.emit(EngineEvent::Stopped {
            cycle: self.cycle,
            commands_sent: accepted,
        });
        accepted
    }

    /// Step 1.
    fn wake(&mut self) -> Wake {
        let wake = self.clock.wait_next();
        self.stats.record(&wake);
        self.wake_max_ns = self.wake_max_ns.max(wake.latency_ns);
        if let Some(e) = wake.prev_exec_ns {
            self.exec_max_ns = self.exec_max_ns.max(e);
        }
        if self.cycle == 0 {
            self.rt.emit(EngineEvent::LoopStarted { cycle: 0 });
        }
        self.missed_since_sample = self.missed_since_sample.saturating_add(wake.missed_periods);
        if wake.overrun {
            self.rt.emit(EngineEvent::Overrun {
                cycle: self.cycle,
                exec_ns: wake.prev_exec_ns.unwrap_or(0),
                missed_periods: wake.missed_periods,
            });
        }
        if wake.overrun_fault && !self.overrun_latched {
            self.overrun_latched = true;
            for f in &mut self.fingers {
                f.fault(FaultReason::Overrun);
            }
            self.rt.emit(EngineEvent::OverrunFault {
                cycle: self.cycle,
                consecutive: wake.consecutive_overruns,
            });
        }
        self.last_wake = Some(wake);
        wake
    }

    /// Step 2. Returns the frames delivered.
    fn poll_link(&mut self) -> usize {
        let latest = &mut self.latest;
        *latest = [None; FINGERS];
        let mut status = None;
        let result = self.link.poll(&mut |frame| match frame {
            McuFrame::Feedback(fb) => latest[fb.finger.index()] = Some(fb),
            McuFrame::Status(s) => status = Some(s),
        });
        self.latest_status = status;
        let frames = match result {
            Ok(n) => {
                self.link_ok();
                n
            }
            Err(e) => {
                self.link_failed(&e);
                0
            }
        };
        // Feedback answering a command sent with RESET_FAULTS proves the MCU has seen it.
        if let Some(from) = self.reset_from_seq {
            let acked = self
                .latest
                .iter()
                .flatten()
                .any(|fb| !seq_before(fb.seq, from));
            if acked {
                self.reset_from_seq = None;
            } else {
                self.strip_valve_safe();
            }
        }
        if !self.sent_enable {
            // ENABLE was clear (link-up, or no finger drives its valve): the MCU is right to hold
            // the valves safe.
            self.strip_valve_safe();
        }
        if let Some(from) = self.enable_from_seq {
            let enabled = self
                .latest
                .iter()
                .flatten()
                .any(|fb| !seq_before(fb.seq, from));
            if enabled {
                self.enable_from_seq = None;
            } else {
                // Still answering commands sent before ENABLE: the hold is ours, not a fault.
                self.strip_valve_safe();
            }
        }
        if let Some(s) = status {
            self.on_mcu_status(&s);
        }
        if self.linking_up {
            self.link_up_step();
        }
        frames
    }

    /// Ends link-up once a RESET_FAULTS was answered and the MCU reports no latch; faults the
    /// fingers when that takes longer than [`LINK_UP_MAX_MS`].
    fn link_up_step(&mut self) {
        // An e-stopped engine keeps the MCU's ESTOP latched (it sends ESTOP); otherwise the
        // reset clears it too, unless the MCU's own e-stop input holds it.
        let latches = if self.estop {
            LINK_UP_LATCHES
        } else {
            LINK_UP_LATCHES.union(McuFaults::ESTOP)
        };
        if self.reset_from_seq.is_none() && self.mcu_faults.bits() & latches.bits() == 0 {
            self.linking_up = false;
            return;
        }
        self.link_up_cycles += 1;
        if self.link_up_cycles == LINK_UP_MAX_MS * 1_000_000 / self.params.period_ns.max(1) {
            for f in &mut self.fingers {
                f.fault(FaultReason::McuFault);
            }
        }
    }

    /// This cycle's feedback answers commands sent before a reset: the MCU was right to hold
    /// the valves safe then, so VALVE_SAFE is not a fault of the fingers being reset.
    fn strip_valve_safe(&mut self) {
        for fb in self.latest.iter_mut().flatten() {
            fb.status = fb.status.without(FeedbackStatus::VALVE_SAFE);
        }
    }

    fn on_mcu_status(&mut self, s: &McuStatus) {
        self.mcu_seen = true;
        if let Some(prev) = self.mcu_status {
            if mcu_rebooted(&prev, s) {
                self.lose_home(HomeLostReason::McuRebooted);
            }
        }
        self.mcu_status = Some(*s);
        if s.faults != self.mcu_faults {
            self.mcu_faults = s.faults;
            self.rt.emit(EngineEvent::McuFaultsChanged {
                cycle: self.cycle,
                faults: s.faults.bits(),
            });
        }
        if self.reset_from_seq.is_some() || self.linking_up {
            return; // describes the MCU before it saw our reset
        }
        if s.faults.contains(McuFaults::ESTOP) && !self.estop {
            self.estop = true;
            for f in &mut self.fingers {
                f.estop();
            }
        }
        let masked = s.faults.bits() & self.params.mcu_fault_mask.bits();
        if masked != 0 {
            // A missing valve supply has its own reason; any other masked bit is the MCU's.
            let reason = if masked == McuFaults::VALVE_SUPPLY.bits() {
                FaultReason::ValveSupply
            } else {
                FaultReason::McuFault
            };
            for f in &mut self.fingers {
                f.fault(reason);
            }
        }
    }

    fn link_ok(&mut self) {
        if self.link_problem {
            self.link_problem = false;
            self.rt
                .emit(EngineEvent::LinkRecovered { cycle: self.cycle });
        }
    }

    fn link_failed(&mut self, e: &LinkError) {
        let kind = match e {
            LinkError::WouldBlock { .. } => LinkEventKind::WouldBlock,
            LinkError::Silent { silent_us, .. } => LinkEventKind::Silent {
                silent_us: *silent_us,
            },
            LinkError::Disconnected { .. } => LinkEventKind::Disconnected,
            LinkError::Io { source, .. } => LinkEventKind::Io {
                errno: source.raw_os_error().unwrap_or(0),
            },
            _ => LinkEventKind::Other,
        };
        if kind == LinkEventKind::Disconnected {
            for f in &mut self.fingers {
                f.fault(FaultReason::LinkFault);
            }
            if self.fingers.iter().any(Finger::homed) {
                self.lose_home(HomeLostReason::LinkLost);
            }
        }
        if !self.link_problem {
            self.link_problem = true;
            self.rt.emit(EngineEvent::LinkProblem {
                cycle: self.cycle,
                kind,
            });
        }
    }

    /// Every finger is not homed any more.
    fn lose_home(&mut self, reason: HomeLostReason) {
        for f in &mut self.fingers {
            f.forget_home();
        }
        self.rt.emit(EngineEvent::HomeLost {
            cycle: self.cycle,
            reason,
        });
    }

    /// Which fingers a position command (or an open-loop program) addresses (None: neither).
    fn position_targets(cmd: &EngineCommand) -> Option<[bool; FINGERS]> {
        Some(match cmd {
            EngineCommand::Move { target, .. } => std::array::from_fn(|i| target.includes(i)),
            EngineCommand::MoveEach { positions_mm } => positions_mm.map(|p| p.is_some()),
            // An open-loop program's window is in mm too: it needs the zero as much as a move.
            EngineCommand::SetReference { finger, .. } | EngineCommand::Excite { finger, .. } => {
                std::array::from_fn(|i| i == finger.index())
            }
            EngineCommand::SetReferences { references } => {
                std::array::from_fn(|i| references[i].is_some())
            }
            _ => return None,
        })
    }

    /// Step 3. Returns the requests handled.
    fn apply_commands(&mut self) -> usize {
        let mut handled = 0;
        #[cfg(any(debug_assertions, feature = "test-hooks"))]
        {
            self.stalled_this_cycle = false;
        }
        for _ in 0..self.params.max_commands_per_cycle {
            if self.rt.handback_room() < HANDBACK_PER_COMMAND {
                if self.rt.commands_pending() {
                    self.rt
                        .shared
                        .drops
                        .commands_deferred
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                break;
            }
            let Some(req) = self.rt.try_command() else {
                break;
            };
            self.apply(req);
            handled += 1;
        }
        if handled > 0 {
            self.rt
                .shared
                .drops
                .commands_handled
                .fetch_add(handled as u64, std::sync::atomic::Ordering::Relaxed);
        }
        handled
    }

    fn reject(&mut self, req: EngineRequest, reason: RejectReason) {
        self.rt.emit(EngineEvent::Rejected {
            id: req.id,
            command: req.command.name(),
            cycle: self.cycle,
            reason,
        });
        self.hand_back(Handback::Refused(req));
    }

    fn applied(&self, id: u64, command: &'static str) {
        self.rt.emit(EngineEvent::Applied {
            id,
            command,
            cycle: self.cycle,
        });
    }

    fn hand_back(&self, h: Handback) {
        if let Err(h) = self.rt.hand_back(h) {
            // Unreachable: apply_commands checks the room first. Never free on the RT thread:
            // leaking the item is the lesser evil.
            std::mem::forget(h);
        }
    }

    /// Hands back a replaced reference if dropping it would free memory.
    fn retire(&self, r: Option<Reference>) {
        // The other variants own no heap memory: dropping them frees nothing.
        if let Some(r @ (Reference::Sequence(_) | Reference::Cycle { .. })) = r {
            self.hand_back(Handback::Reference(r));
        }
    }

    fn faulted(&self, i: usize) -> bool {
        matches!(self.fingers[i].state(), FingerState::Fault(_))
    }

    fn apply(&mut self, req: EngineRequest) {
        let id = req.id;
        let name = req.command.name();
        // The wake-up time this cycle already read: no extra clock read.
        let now_ns = self.last_wake.map_or(0, |w| w.now_ns);
        if req.not_after_ns.is_some_and(|t| now_ns > t)
            && !matches!(req.command, EngineCommand::EStop)
        {
            return self.reject(req, RejectReason::Expired);
        }
        let moves_or_refs = matches!(
            req.command,
            EngineCommand::Move { .. }
                | EngineCommand::MoveEach { .. }
                | EngineCommand::SetReference { .. }
                | EngineCommand::SetReferences { .. }
                | EngineCommand::Hold { .. }
                | EngineCommand::Excite { .. }
        );
        if (moves_or_refs || matches!(req.command, EngineCommand::Home { .. })) && self.estop {
            return self.reject(req, RejectReason::EStopLatched);
        }
        if let Some(targets) = Self::position_targets(&req.command) {
            // Faulted fingers are dealt with below (skipped, or the whole request refused).
            let addressed = |i: usize| targets[i] && !self.faulted(i);
            if (0..FINGERS).any(|i| addressed(i) && self.fingers[i].state() == FingerState::Homing)
            {
                return self.reject(req, RejectReason::Homing);
            }
            if (0..FINGERS).any(|i| addressed(i) && self.fingers[i].needs_homing()) {
                return self.reject(req, RejectReason::NotHomed);
            }
        }
        match req.command {
            EngineCommand::Move {
                target,
                position_mm,
            } => {
                if !position_mm.is_finite() {
                    return self.reject(req, RejectReason::NotFinite);
                }
                let positions = [0, 1, 2].map(|i| target.includes(i).then_some(position_mm));
                self.move_each(id, name, positions);
            }
            EngineCommand::MoveEach { positions_mm } => {
                if positions_mm.iter().flatten().any(|p| !p.is_finite()) {
                    return self.reject(req, RejectReason::NotFinite);
                }
                self.move_each(id, name, positions_mm);
            }
            EngineCommand::SetReference { finger, reference } => {
                let i = finger.index();
                if self.faulted(i) {
                    let req = EngineRequest {
                        id,
                        command: EngineCommand::SetReference { finger, reference },
                        not_after_ns: None,
                    };
                    return self.reject(req, RejectReason::FingerFaulted);
                }
                let old = self.fingers[i].set_reference(reference);
                self.segments[i] = None;
                self.retire(old);
                self.applied(id, name);
            }
            EngineCommand::SetReferences { mut references } => {
                let targeted = (0..FINGERS).filter(|&i| references[i].is_some());
                if targeted.clone().count() > 0 && targeted.clone().all(|i| self.faulted(i)) {
                    let req = EngineRequest {
                        id,
                        command: EngineCommand::SetReferences { references },
                        not_after_ns: None,
                    };
                    return self.reject(req, RejectReason::FingerFaulted);
                }
                let mut skipped = false;
                for (i, slot) in references.iter_mut().enumerate() {
                    if slot.is_some() && self.faulted(i) {
                        skipped = true;
                        continue;
                    }
                    if let Some(r) = slot.take() {
                        let old = self.fingers[i].set_reference(r);
                        self.segments[i] = None;
                        self.retire(old);
                    }
                }
                if skipped {
                    // What was not applied goes back with the refusal of the faulted fingers.
                    self.hand_back(Handback::Refused(EngineRequest {
                        id,
                        command: EngineCommand::SetReferences { references },
                        not_after_ns: None,
                    }));
                }
                self.applied(id, name);
            }
            EngineCommand::Hold { target } => {
                for i in (0..FINGERS).filter(|&i| target.includes(i)) {
                    let old = self.fingers[i].hold_here();
                    self.segments[i] = None;
                    self.retire(old);
                }
                self.applied(id, name);
            }
            EngineCommand::Home { target } => {
                if self.linking_up {
                    return self.reject(req, RejectReason::LinkingUp);
                }
                if (0..FINGERS).all(|i| !target.includes(i) || self.faulted(i)) {
                    return self.reject(req, RejectReason::FingerFaulted);
                }
                for i in 0..FINGERS {
                    if !target.includes(i) || self.faulted(i) {
                        continue;
                    }
                    let old = self.fingers[i].start_homing();
                    self.segments[i] = None;
                    self.retire(old);
                    self.rt.emit(EngineEvent::Homing {
                        finger: FingerId::ALL[i],
                        cycle: self.cycle,
                        event: HomingEvent::Started,
                    });
                }
                self.applied(id, name);
            }
            EngineCommand::Excite { finger, program } => {
                let i = finger.index();
                match self.fingers[i].start_program(program) {
                    Ok((old_program, old_reference)) => {
                        // A program it superseded ends under its own id.
                        self.report_program_end(i);
                        if let Some(p) = old_program {
                            self.hand_back(Handback::Program(p));
                        }
                        self.segments[i] = None;
                        self.retire(old_reference);
                        self.programs[i] = (id, None);
                        self.applied(id, name);
                    }
                    Err((program, refusal)) => {
                        let reason = match refusal {
                            StartRefusal::Faulted => RejectReason::FingerFaulted,
                            StartRefusal::NoFeedback => RejectReason::NoFeedback,
                            StartRefusal::OutsideWindow => RejectReason::OutsideWindow,
                        };
                        let req = EngineRequest {
                            id,
                            command: EngineCommand::Excite { finger, program },
                            not_after_ns: None,
                        };
                        self.reject(req, reason);
                    }
                }
            }
            EngineCommand::Retune { finger, controller } => {
                let i = finger.index();
                let (back, outcome) = self.fingers[i].swap_controller(controller);
                self.hand_back(Handback::Controller {
                    finger,
                    controller: back,
                });
                match outcome {
                    SwapOutcome::WrongPeriod => {
                        self.rt.emit(EngineEvent::Rejected {
                            id,
                            command: name,
                            cycle: self.cycle,
                            reason: RejectReason::PeriodMismatch,
                        });
                    }
                    SwapOutcome::Bumpless | SwapOutcome::Fresh => {
                        self.retunes[i] = (id, self.cycle);
                        self.rt.emit(EngineEvent::Retuned {
                            id,
                            finger,
                            cycle: self.cycle,
                            bumpless: outcome == SwapOutcome::Bumpless,
                        });
                    }
                }
            }
            EngineCommand::EStop => {
                self.estop = true;
                for f in &mut self.fingers {
                    f.estop();
                }
                self.applied(id, name);
            }
            EngineCommand::Reset { target } => {
                if self.estop && target != Target::All {
                    let req = EngineRequest {
                        id,
                        command: EngineCommand::Reset { target },
                        not_after_ns: None,
                    };
                    return self.reject(req, RejectReason::EStopLatched);
                }
                // Only faulted fingers: a healthy, tracking finger keeps its reference (a reset
                // must not drop it to the safe output, which does not hold the piston).
                for i in (0..FINGERS).filter(|&i| target.includes(i)) {
                    if self.faulted(i) {
                        let old = self.fingers[i].reset();
                        self.segments[i] = None;
                        self.retire(old);
                    }
                }
                self.clock.reset_overrun_fault();
                self.overrun_latched = false;
                if target == Target::All {
                    self.estop = false;
                }
                // Every reset clears the MCU's latches too (a finger reset alone would re-fault
                // at once on a latched FAILSAFE); the host's other faulted fingers stay faulted.
                self.reset_from_seq = Some(self.seq.wrapping_add(1));
                // Already polled this cycle, so from before the reset.
                self.strip_valve_safe();
                self.applied(id, name);
            }
            EngineCommand::Stats { mut buffer } => {
                match self.stats.snapshot_into(&mut buffer) {
                    Ok(()) => self.hand_back(Handback::Stats {
                        id,
                        cycle: self.cycle,
                        stats: buffer,
                    }),
                    Err(_) => {
                        let req = EngineRequest {
                            id,
                            command: EngineCommand::Stats { buffer },
                            not_after_ns: None,
                        };
                        return self.reject(req, RejectReason::StatsBufferSize);
                    }
                }
                self.applied(id, name);
            }
            #[cfg(any(debug_assertions, feature = "test-hooks"))]
            EngineCommand::DebugStall { ms } => {
                // Test hook only (the service gates it behind TPGD_TEST_HOOKS=1). One per cycle:
                // eight queued stalls of 1 s must not become one 8 s stall.
                if self.stalled_this_cycle {
                    let req = EngineRequest {
                        id,
                        command: EngineCommand::DebugStall { ms },
                        not_after_ns: None,
                    };
                    return self.reject(req, RejectReason::StallAlreadyRan);
                }
                self.stalled_this_cycle = true;
                let ms = ms.min(crate::channels::MAX_DEBUG_STALL_MS);
                std::thread::sleep(std::time::Duration::from_millis(u64::from(ms)));
                self.applied(id, name);
            }
        }
    }

    fn move_each(&mut self, id: u64, name: &'static str, positions: [Option<f64>; FINGERS]) {
        let mut any = false;
        let mut targeted = false;
        for (i, p) in positions.iter().enumerate() {
            let Some(position_mm) = *p else { continue };
            targeted = true;
            if self.faulted(i) {
                continue;
            }
            let old = self.fingers[i].set_reference(Reference::Hold { position_mm });
            self.segments[i] = None;
            self.retire(old);
            any = true;
        }
        if targeted && !any {
            self.rt.emit(EngineEvent::Rejected {
                id,
                command: name,
                cycle: self.cycle,
                reason: RejectReason::FingerFaulted,
            });
        } else {
            self.applied(id, name);
        }
    }

    /// Emits finger `i`'s program end, if one is pending, under its request id.
    fn report_program_end(&mut self, i: usize) {
        if let Some(end) = self.fingers[i].take_program_end() {
            self.programs[i].1 = Some(end);
            self.rt.emit(EngineEvent::ProgramEnded {
                id: self.programs[i].0,
                finger: FingerId::ALL[i],
                cycle: self.cycle,
                end,
                segment: self.fingers[i].program_segment() as u32,
                position_mm: self.fingers[i].position_mm(),
            });
        }
    }

    /// Step 4.
    fn step_fingers(&mut self) {
        for i in 0..FINGERS {
            let fb = self.latest[i].map(|f| FingerFeedback {
                encoder_count: i32::from(f.encoder_counts),
                pa_code: f.p1_code,
                pb_code: f.p2_code,
                status_bits: f.status.bits(),
                fresh: true,
            });
            if fb.is_some() {
                self.fed[i] = true;
                self.feedback_age[i] = 0;
            } else {
                self.feedback_age[i] = self.feedback_age[i].saturating_add(1);
            }
            let finger = &mut self.fingers[i];
            if fb.is_some_and(|f| f.status_bits & FeedbackStatus::VALVE_SAFE.bits() != 0)
                && self.mcu_faults.contains(McuFaults::VALVE_SUPPLY)
            {
                // The valve is safe because its supply is missing: say so, not `valve_safe`.
                finger.fault(FaultReason::ValveSupply);
            }
            let out = finger.step(fb.as_ref());
            let id = FingerId::ALL[i];
            if let Some(event) = out.homing_event {
                self.rt.emit(EngineEvent::Homing {
                    finger: id,
                    cycle: self.cycle,
                    event,
                });
            }
            if out.state != self.states[i] {
                self.rt.emit(EngineEvent::FingerState {
                    finger: id,
                    cycle: self.cycle,
                    from: self.states[i],
                    to: out.state,
                });
                self.states[i] = out.state;
            }
            if out.state == FingerState::Tracking {
                if let Some(r) = finger.reference() {
                    // The finger sampled its reference at (ticks − 1) · T this step.
                    let t_s = finger.reference_time_s() - self.period_s;
                    let seg = r.sample(t_s.max(0.0)).segment;
                    if self.segments[i] != Some(seg) {
                        self.segments[i] = Some(seg);
                        self.rt.emit(EngineEvent::SegmentStarted {
                            finger: id,
                            cycle: self.cycle,
                            segment: seg,
                        });
                    }
                }
            }
            self.report_program_end(i);
            self.outputs[i] = Some(out);
        }
        if !self.first_feedback && self.fed.iter().all(|&f| f) {
            self.first_feedback = true;
            self.rt
                .emit(EngineEvent::FirstFeedback { cycle: self.cycle });
        }
    }

    /// Step 5: the fingers' codes, or `codes` (shutdown). Returns the frame and whether the
    /// link took it.
    fn send(&mut self, codes: Option<[DacCode; FINGERS]>) -> (ValveCommand, bool) {
        self.seq = self.seq.wrapping_add(1);
        let valve_codes = codes.unwrap_or_else(|| {
            std::array::from_fn(|i| match &self.outputs[i] {
                Some(o) => o.valve_code,
                None => self.fingers[i].safe_output_code(),
            })
        });
        // The MCU centres every valve while ESTOP is set, so an e-stop whose every finger holds
        // (`stop.e_stop = "hold"` on all three) is latched here only and the holds are sent
        // with ENABLE; otherwise the MCU is told (category 0/1).
        let mcu_estop = self.estop
            && !self
                .fingers
                .iter()
                .all(|f| f.stop_reaction() == Some(StopAction::Hold));
        // ENABLE only while some finger drives its valve (tracking or holding): a `safe_output`
        // stop hands the valve to the MCU, which centres it, and so does shutdown
        // (docs/protocol.md §5 "ENABLE and the stop reactions").
        let drives = codes.is_none()
            && self
                .fingers
                .iter()
                .any(|f| f.stop_reaction() != Some(StopAction::SafeOutput));
        let mut flags = if mcu_estop {
            CommandFlags::ESTOP
        } else if self.linking_up || !drives {
            CommandFlags::EMPTY
        } else {
            CommandFlags::ENABLE
        };
        if self.reset_from_seq.is_some() || self.linking_up {
            flags = flags | CommandFlags::RESET_FAULTS;
        }
        let enable = flags.contains(CommandFlags::ENABLE);
        if enable && !self.sent_enable {
            self.enable_from_seq = Some(self.seq);
        } else if !enable {
            self.enable_from_seq = None;
        }
        self.sent_enable = enable;
        let cmd = ValveCommand {
            seq: self.seq,
            flags,
            valve_codes,
        };
        let ok = match self.link.send_command(&cmd) {
            Ok(()) => true,
            Err(e) => {
                self.link_failed(&e);
                false
            }
        };
        (cmd, ok)
    }

    /// Step 6.
    fn publish(&mut self, wake: &Wake) {
        let t_s = self.cycle as f64 * self.period_s;
        let decimation = u64::from(self.params.sample_decimation.max(1));
        let fingers_sample: [FingerSample; FINGERS] = std::array::from_fn(|i| {
            let state = self.fingers[i].state();
            match &self.outputs[i] {
                Some(o) => FingerSample {
                    state,
                    reference_mm: o.reference_mm,
                    position_mm: o.position_mm,
                    error_mm: o.reference_mm - o.position_mm,
                    rho_mm: o.control.rho_mm,
                    eps: o.control.eps,
                    u_v: o.valve_v,
                    control_u_v: if state == FingerState::Tracking {
                        o.control.u_v
                    } else {
                        o.valve_v - tpg_control::finger::VALVE_CENTRE_V
                    },
                    pa_kpa: o.pa_kpa,
                    pb_kpa: o.pb_kpa,
                    valve_code: o.valve_code,
                    fresh: self.feedback_age[i] == 0,
                    violation: o.control.violation,
                    rho_prescribed_mm: o.control.rho_prescribed_mm,
                    bound_exits: o.control.bound_exits,
                    bound_reopens: o.control.bound_reopens,
                },
                None => FingerSample {
                    state,
                    ..FingerSample::default()
                },
            }
        });
        if !self.stopped
            && self.cycle.is_multiple_of(decimation)
            && self.rt.publish_sample(CycleSample {
                cycle: self.cycle,
                t_s,
                wake_latency_ns: wake.latency_ns,
                missed_periods: self.missed_since_sample,
                fingers: fingers_sample,
            })
        {
            self.missed_since_sample = 0;
        }
        let fingers = std::array::from_fn(|i| {
            let s = &fingers_sample[i];
            FingerStatus {
                state: s.state,
                reference_mm: s.reference_mm,
                position_mm: s.position_mm,
                error_mm: s.error_mm,
                rho_mm: s.rho_mm,
                u_v: s.u_v,
                pa_kpa: s.pa_kpa,
                pb_kpa: s.pb_kpa,
                retune_id: self.retunes[i].0,
                retune_cycle: self.retunes[i].1,
                feedback_age_cycles: self.feedback_age[i],
                stop: self.fingers[i].stop_reaction(),
                bound_exits: s.bound_exits,
                bound_reopens: s.bound_reopens,
                homing: self.fingers[i].homing_status(),
                homing_required: self.fingers[i].config().homing.required,
                program_id: self.programs[i].0,
                program_segment: self.fingers[i].program_segment() as u32,
                program_end: self.programs[i].1,
            }
        });
        let status = EngineStatus {
            cycles: self.cycle + 1,
            t_s,
            first_feedback: self.first_feedback,
            estop: self.estop,
            stopped: self.stopped,
            fingers,
            rt: self.stats.counters,
            wake_latency_ns: wake.latency_ns,
            wake_latency_max_ns: self.wake_max_ns,
            exec_ns: wake.prev_exec_ns.unwrap_or(0),
            exec_max_ns: self.exec_max_ns,
            link: self.link.counters(),
            link_problem: self.link_problem,
            mcu_faults: self.mcu_faults.bits(),
            mcu_seen: self.mcu_seen,
            mcu_version: self.mcu_status.map_or(0, |m| m.version.to_byte()),
            mcu_failsafe_ms: self.mcu_status.map_or(0, |m| m.failsafe_timeout_ms),
            mcu_uptime_ms: self.mcu_status.map_or(0, |m| m.uptime_ms),
            linking_up: self.linking_up,
            drops: self.rt.shared.drops.get(),
        };
        self.rt.publish_status(&status);
    }
}

/// How far below `u32::MAX` an uptime may be for a smaller next one to be its wrap (49.7 days)
/// rather than a reboot, ms: one minute, many 10 Hz heartbeats.
const UPTIME_WRAP_MARGIN_MS: u32 = 60_000;

/// Whether `now` comes from an MCU that rebooted since `prev`: its uptime went back (except the
/// wrap after 49.7 days) or it newly reports a watchdog reset.
fn mcu_rebooted(prev: &McuStatus, now: &McuStatus) -> bool {
    let wrapped =
        prev.uptime_ms > u32::MAX - UPTIME_WRAP_MARGIN_MS && now.uptime_ms < UPTIME_WRAP_MARGIN_MS;
    (now.uptime_ms < prev.uptime_ms && !wrapped)
        || (now.faults.contains(McuFaults::WATCHDOG_RESET)
            && !prev.faults.contains(McuFaults::WATCHDOG_RESET))
}

/// Whether sequence `a` was sent before `b` (wrapping, RFC 1982-style half-range compare).
fn seq_before(a: u16, b: u16) -> bool {
    (a.wrapping_sub(b) as i16) < 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_uptime_that_goes_back_is_a_reboot_but_its_wrap_is_not() {
        let st = |uptime_ms, faults| McuStatus {
            version: tpg_protocol::ProtocolVersion::new(1, 0).unwrap(),
            faults,
            failsafe_timeout_ms: 20,
            uptime_ms,
        };
        let e = McuFaults::EMPTY;
        assert!(!mcu_rebooted(&st(1000, e), &st(1100, e)));
        assert!(!mcu_rebooted(&st(1000, e), &st(1000, e)));
        assert!(mcu_rebooted(&st(90_000, e), &st(12, e)));
        assert!(!mcu_rebooted(&st(u32::MAX - 50, e), &st(40, e)), "the wrap");
        assert!(mcu_rebooted(
            &st(5000, e),
            &st(6000, McuFaults::WATCHDOG_RESET)
        ));
        let w = McuFaults::WATCHDOG_RESET;
        assert!(!mcu_rebooted(&st(5000, w), &st(6000, w)), "still latched");
    }

    #[test]
    fn sequence_comparison_wraps() {
        assert!(seq_before(1, 2));
        assert!(!seq_before(2, 2));
        assert!(!seq_before(3, 2));
        assert!(
            seq_before(65_535, 1),
            "65535 was sent before 1 after the wrap"
        );
        assert!(!seq_before(1, 65_535));
    }
}
