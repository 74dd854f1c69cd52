//! Everything that crosses between the RT thread and the non-RT service, and how.
//!
//! # The rules (docs/architecture.md "Threads", "The cycle"; docs/realtime.md "crate facts")
//! - Every queue is a crossbeam `bounded` channel: a preallocated array, no allocation per
//!   message, no lock on the `try_*` fast path.
//! - The RT thread only ever calls `try_recv` / `try_send`. A full queue towards the service drops
//!   the message and counts it ([`DropCounters`]); the loop never waits.
//! - The service never blocks in `recv()` on a queue the RT thread sends into (samples, events,
//!   hand-backs): a `try_send` that finds a receiver parked in `recv()` takes an internal mutex and
//!   does a futex wake. The service polls them on a timer ([`ServiceEnd::drain_samples`], ...).
//! - Things that own heap memory are built off-RT and moved in ([`EngineCommand::Retune`] carries
//!   a `Box<Controller>`, [`EngineCommand::SetReference`] a [`Reference`] whose sequence owns a
//!   `Vec`); whatever they replace goes back through the hand-back queue ([`Handback`]) so it is
//!   freed off-RT too (glibc's `free` can take a lock). The engine only drains commands while the
//!   hand-back queue has room for everything they could hand back, so nothing is ever freed on
//!   the RT thread.
//! - What the service reads at any time (state, positions, counters) is a [`EngineStatus`]
//!   snapshot published every cycle through a sequence lock over atomic words ([`StatusCell`]):
//!   the writer never waits, readers retry. The heartbeat for systemd's watchdog
//!   (`service::systemd::WatchdogGate`) is a separate `Arc<AtomicU64>` bumped once per cycle.
//!
//! Everything a message carries per cycle is `Copy` and fixed-size ([`CycleSample`], [`EngineEvent`]).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use serde::Serialize;

use crate::seqlock::SeqLock;
use crate::stats::{RtCounters, RtStats};
use tpg_control::excite::{ProgramEnd, ValveProgram};
use tpg_control::finger::{FaultReason, FingerState, StopAction};
use tpg_control::homing::{HomingEvent, HomingPhase, HomingStatus};
use tpg_control::{Controller, Reference};
use tpg_link::LinkCounters;
use tpg_protocol::{DacCode, FingerId, McuFaults, FINGERS};

/// Identifies a request so its acknowledgement ([`EngineEvent::Applied`],
/// [`EngineEvent::Retuned`], [`EngineEvent::Rejected`]) can be matched. Allocate with
/// [`ServiceEnd::next_id`]; 0 is never handed out.
pub type RequestId = u64;

/// Serialises a [`FingerId`] as its index.
fn ser_finger<S: serde::Serializer>(f: &FingerId, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_u8(f.index() as u8)
}

/// Which fingers a command addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Target {
    /// All three.
    All,
    /// One finger.
    One(#[serde(serialize_with = "ser_finger")] FingerId),
}

impl Target {
    /// Whether finger `index` is addressed.
    pub fn includes(self, index: usize) -> bool {
        match self {
            Target::All => true,
            Target::One(f) => f.index() == index,
        }
    }
}

/// A command for the RT thread. Payloads that own memory were built off-RT.
#[derive(Debug)]
pub enum EngineCommand {
    /// Hold `position_mm` (a new segment: the envelope restarts).
    Move {
        /// Addressed fingers.
        target: Target,
        /// Position, mm.
        position_mm: f64,
    },
    /// Each finger with `Some` holds its own position, all from the same cycle: grip/release
    /// ([`EngineCommand::grip`], [`EngineCommand::release`]).
    MoveEach {
        /// Position per finger, mm; `None` leaves that finger alone.
        positions_mm: [Option<f64>; FINGERS],
    },
    /// Play `reference` on one finger, starting this cycle.
    SetReference {
        /// The finger.
        finger: FingerId,
        /// The trajectory (its time 0 is the cycle it is applied).
        reference: Reference,
    },
    /// Start a reference on each finger with `Some`, all in the same cycle (a step test on the
    /// whole gripper).
    SetReferences {
        /// One reference per finger.
        references: [Option<Reference>; FINGERS],
    },
    /// Hold where the finger is now (aborts a homing under way).
    Hold {
        /// Addressed fingers.
        target: Target,
    },
    /// Home the addressed fingers (`tpg_control::homing`): seek the retracted end stop, set the
    /// encoder zero there, back off and hold. Faulted fingers are skipped (all faulted: refused);
    /// refused while the e-stop is latched or link-up runs.
    Home {
        /// Addressed fingers.
        target: Target,
    },
    /// Play an open-loop valve program on one finger (`tpg_control::excite`), starting this
    /// cycle; built and validated off-RT (`ValveProgram::validate`). Acknowledged by
    /// [`EngineEvent::Applied`] at its start; its end is [`EngineEvent::ProgramEnded`] and the
    /// status's `program_*` fields. A finger in a fault, without feedback, or outside the
    /// program's window refuses it ([`RejectReason::FingerFaulted`], [`RejectReason::NoFeedback`],
    /// [`RejectReason::OutsideWindow`]); the program it replaces comes back as
    /// [`Handback::Program`].
    Excite {
        /// The finger.
        finger: FingerId,
        /// The program.
        program: Box<ValveProgram>,
    },
    /// Swap in a controller built off-RT (bumpless when its orders and memory match, see
    /// `Controller::transfer_state_from`); the old one comes back as [`Handback::Controller`].
    Retune {
        /// The finger.
        finger: FingerId,
        /// The new controller, built for the engine's period.
        controller: Box<Controller>,
    },
    /// Emergency stop: every finger faults with its safe output and the MCU gets ESTOP until a
    /// reset.
    EStop,
    /// Clear latched faults: the addressed fingers that are in a fault go Idle (healthy ones are
    /// left alone); with [`Target::All`] also the overrun fault, the e-stop and the MCU's latched
    /// faults (RESET_FAULTS until the MCU answers). A single-finger reset is refused while the
    /// e-stop is latched.
    Reset {
        /// Addressed fingers.
        target: Target,
    },
    /// Copy the RT statistics (histograms and counters) into `buffer`, a preallocated
    /// `RtStats` of the engine's histogram size, and hand it back ([`Handback::Stats`]).
    Stats {
        /// Destination, built off-RT with `RtStats::new(rt.histogram_max_us)`.
        buffer: Box<RtStats>,
    },
    /// Test hook (docs/api.md "Test hooks"): sleep `ms` inside this cycle so the heartbeat stops
    /// (the sd_notify watchdog test). The service only sends it when the daemon runs with
    /// `TPGD_TEST_HOOKS=1`; the engine caps it at [`MAX_DEBUG_STALL_MS`] and runs at most one per
    /// cycle (a second in the same cycle is refused, [`RejectReason::StallAlreadyRan`]), so
    /// concurrent stalls never add up. Compiled only into debug builds or with the `test-hooks`
    /// feature.
    #[cfg(any(debug_assertions, feature = "test-hooks"))]
    DebugStall {
        /// Stall, ms.
        ms: u32,
    },
}

/// Longest stall `EngineCommand::DebugStall` performs, ms (longer asks are cut to this).
pub const MAX_DEBUG_STALL_MS: u32 = 10_000;

impl EngineCommand {
    /// All fingers to their grip positions (config `[gripper] grip_mm`).
    pub fn grip(grip_mm: [f64; FINGERS]) -> Self {
        EngineCommand::MoveEach {
            positions_mm: grip_mm.map(Some),
        }
    }

    /// All fingers to their release positions (config `[gripper] release_mm`).
    pub fn release(release_mm: [f64; FINGERS]) -> Self {
        EngineCommand::MoveEach {
            positions_mm: release_mm.map(Some),
        }
    }

    /// Short name for logs and rejections.
    pub fn name(&self) -> &'static str {
        match self {
            EngineCommand::Move { .. } => "move",
            EngineCommand::MoveEach { .. } => "move_each",
            EngineCommand::SetReference { .. } => "set_reference",
            EngineCommand::SetReferences { .. } => "set_references",
            EngineCommand::Hold { .. } => "hold",
            EngineCommand::Home { .. } => "home",
            EngineCommand::Excite { .. } => "excite",
            EngineCommand::Retune { .. } => "retune",
            EngineCommand::EStop => "estop",
            EngineCommand::Reset { .. } => "reset",
            EngineCommand::Stats { .. } => "stats",
            #[cfg(any(debug_assertions, feature = "test-hooks"))]
            EngineCommand::DebugStall { .. } => "debug_stall",
        }
    }
}

/// A command with its id.
#[derive(Debug)]
pub struct EngineRequest {
    /// For matching the acknowledgement.
    pub id: RequestId,
    /// What to do.
    pub command: EngineCommand,
    /// The engine clock's time (`Clock::now_ns`, CLOCK_MONOTONIC in the daemon) after which the
    /// request is refused with [`RejectReason::Expired`] instead of applied (an e-stop never
    /// expires). The engine compares it with the wake-up time it reads anyway, so a request whose
    /// sender has stopped waiting for it (an engine stalled past the acknowledgement timeout)
    /// never runs later. `None`: no limit.
    pub not_after_ns: Option<u64>,
}

/// Things the RT thread gives back to be dropped (or used) off-RT.
#[derive(Debug)]
pub enum Handback {
    /// A controller replaced by a retune.
    Controller {
        /// Whose.
        finger: FingerId,
        /// The old controller.
        controller: Box<Controller>,
    },
    /// A reference replaced by a newer one (only those owning heap memory come back).
    Reference(Reference),
    /// An open-loop program replaced by a newer one.
    Program(Box<ValveProgram>),
    /// The answer to [`EngineCommand::Stats`].
    Stats {
        /// The request.
        id: RequestId,
        /// Cycle at which the copy was taken.
        cycle: u64,
        /// The copy.
        stats: Box<RtStats>,
    },
    /// A request the engine refused (see the matching [`EngineEvent::Rejected`]); its payload
    /// comes back so it is freed off-RT.
    Refused(EngineRequest),
}

/// Why the engine refused a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum RejectReason {
    /// The retune's controller was built for another period.
    PeriodMismatch,
    /// The stats buffer's histograms differ in size from the engine's.
    StatsBufferSize,
    /// The finger is in a fault: reset it first.
    FingerFaulted,
    /// The e-stop is latched: reset first.
    EStopLatched,
    /// A position or reference value is not finite.
    NotFinite,
    /// A test-hook stall already ran this cycle (stalls do not add up).
    StallAlreadyRan,
    /// The request reached the RT loop after its `not_after_ns`: it was not applied.
    Expired,
    /// No position feedback from the finger yet: an open-loop program has nothing to guard with.
    NoFeedback,
    /// The finger is outside the open-loop program's window (soft limits minus its margin).
    OutsideWindow,
    /// A position command to a finger with `homing.required` that is not homed: home it first.
    NotHomed,
    /// A position command to a finger that is homing: wait for it to finish (a `Hold` or an
    /// e-stop aborts it).
    Homing,
    /// Homing asked for while link-up runs (the valves are not enabled yet).
    LinkingUp,
}

/// Why the engine forgot that the fingers were homed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HomeLostReason {
    /// The MCU's uptime went back (or it reported a watchdog reset): it rebooted and its encoder
    /// counts restarted.
    McuRebooted,
    /// The link went away (the MCU behind it may have been power-cycled; the engine cannot tell).
    LinkLost,
}

/// A link problem, as a `Copy` value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum LinkEventKind {
    /// The transmit path was full; a command was dropped.
    WouldBlock,
    /// Commands unanswered for the link's silence timeout.
    Silent {
        /// Time since the oldest unanswered command, µs.
        silent_us: u64,
    },
    /// The peer or device is gone.
    Disconnected,
    /// Another I/O error (errno when known, else 0).
    Io {
        /// The errno.
        errno: i32,
    },
    /// Anything else the link reported.
    Other,
}

/// Something that happened on the RT thread. `Copy`, fixed-size; logged by the service.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum EngineEvent {
    /// The loop ran its first cycle.
    LoopStarted {
        /// Cycle (0).
        cycle: u64,
    },
    /// Feedback for all three fingers has arrived at least once (the daemon sends READY now).
    FirstFeedback {
        /// Cycle.
        cycle: u64,
    },
    /// A request was applied at `cycle`.
    Applied {
        /// The request.
        id: RequestId,
        /// What it was ([`EngineCommand::name`]).
        command: &'static str,
        /// Cycle.
        cycle: u64,
    },
    /// A retune was applied at `cycle` (the acknowledgement issue 6 asks for).
    Retuned {
        /// The request.
        id: RequestId,
        /// Whose controller.
        #[serde(serialize_with = "ser_finger")]
        finger: FingerId,
        /// Cycle of the swap.
        cycle: u64,
        /// The fractional history was kept (same orders and memory).
        bumpless: bool,
    },
    /// A request was refused.
    Rejected {
        /// The request.
        id: RequestId,
        /// What it was.
        command: &'static str,
        /// Cycle.
        cycle: u64,
        /// Why.
        reason: RejectReason,
    },
    /// A finger changed state (Idle / Tracking / Fault(reason)).
    FingerState {
        /// Whose.
        #[serde(serialize_with = "ser_finger")]
        finger: FingerId,
        /// Cycle.
        cycle: u64,
        /// Before.
        from: FingerState,
        /// After.
        to: FingerState,
    },
    /// A finger's homing started, found its stop and set the zero, finished, or failed.
    Homing {
        /// Whose.
        #[serde(serialize_with = "ser_finger")]
        finger: FingerId,
        /// Cycle.
        cycle: u64,
        /// What happened.
        event: HomingEvent,
    },
    /// Every finger is not homed any more.
    HomeLost {
        /// Cycle.
        cycle: u64,
        /// Why.
        reason: HomeLostReason,
    },
    /// A finger's open-loop program ended (the `excite` request `id`): completed, a guard
    /// tripped, a fault, or another command superseded it.
    ProgramEnded {
        /// The `excite` request.
        id: RequestId,
        /// Whose.
        #[serde(serialize_with = "ser_finger")]
        finger: FingerId,
        /// Cycle.
        cycle: u64,
        /// How.
        end: ProgramEnd,
        /// The segment that was playing.
        segment: u32,
        /// The position then, mm.
        position_mm: f64,
    },
    /// A finger's reference started a new segment (the envelope restarted).
    SegmentStarted {
        /// Whose.
        #[serde(serialize_with = "ser_finger")]
        finger: FingerId,
        /// Cycle.
        cycle: u64,
        /// The reference's segment number.
        segment: u32,
    },
    /// A cycle ran longer than the period.
    Overrun {
        /// The cycle that woke after the overrun.
        cycle: u64,
        /// Execution time of the overrunning cycle, ns.
        exec_ns: u64,
        /// Periods skipped (never run as a burst).
        missed_periods: u64,
    },
    /// The overrun detector latched: every finger faulted.
    OverrunFault {
        /// Cycle.
        cycle: u64,
        /// Overruns in a row at that moment.
        consecutive: u32,
    },
    /// The link reported a problem (emitted on the transition, not every cycle).
    LinkProblem {
        /// Cycle.
        cycle: u64,
        /// What.
        kind: LinkEventKind,
    },
    /// The link works again after a problem.
    LinkRecovered {
        /// Cycle.
        cycle: u64,
    },
    /// The MCU's fault bits changed.
    McuFaultsChanged {
        /// Cycle.
        cycle: u64,
        /// Raw bits (`McuFaults`).
        faults: u8,
    },
    /// Shutdown: the safe outputs went out `commands_sent` times (0: the link refused every one).
    Stopped {
        /// Cycle.
        cycle: u64,
        /// Safe-output commands the link accepted.
        commands_sent: u32,
    },
}

fn serialize_dac_code<S: serde::Serializer>(code: &DacCode, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_u16(code.get())
}

/// One finger in a [`CycleSample`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct FingerSample {
    /// State after this cycle.
    pub state: FingerState,
    /// Reference r(t), mm.
    pub reference_mm: f64,
    /// Measured position, mm (from the newest feedback).
    pub position_mm: f64,
    /// e = r − y, mm.
    pub error_mm: f64,
    /// Envelope ρ(t), mm.
    pub rho_mm: f64,
    /// Transformed error ε (e in mm for the plain FOPID).
    pub eps: f64,
    /// Valve command sent, V (0–10, centre 5).
    pub u_v: f64,
    /// The controller's output, V from the 5 V centre before the valve sign (the lab's `u_v`
    /// column); `u_v − 5` when the finger is not tracking.
    pub control_u_v: f64,
    /// Chamber A pressure, kPa gauge.
    pub pa_kpa: f64,
    /// Chamber B pressure, kPa gauge.
    pub pb_kpa: f64,
    /// Valve DAC code sent (serialised as its raw 12-bit number).
    #[serde(serialize_with = "serialize_dac_code")]
    pub valve_code: DacCode,
    /// Feedback for this finger arrived this cycle.
    pub fresh: bool,
    /// e left the prescribed band.
    pub violation: bool,
    /// The segment's prescribed envelope before bound-exit widening or re-opening, mm.
    pub rho_prescribed_mm: f64,
    /// The controller's guard-band entries so far (docs/control.md, "Leaving the bound").
    pub bound_exits: u32,
    /// The controller's envelope re-openings so far.
    pub bound_reopens: u32,
}

/// What the RT loop publishes per (decimated) cycle. `Copy`, fixed size.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct CycleSample {
    /// Cycle number (0 = first).
    pub cycle: u64,
    /// Time since the loop started, s (cycle × period, the control clock).
    pub t_s: f64,
    /// Wake latency of this cycle, ns.
    pub wake_latency_ns: u64,
    /// Periods the loop skipped (overruns: never run, not caught up) since the previous sample
    /// that reached the queue, so a recording can mark the gap.
    pub missed_periods: u64,
    /// Per finger.
    pub fingers: [FingerSample; FINGERS],
}

/// Counters of what the RT thread could not hand over (plain atomics, written by the RT thread
/// only).
#[derive(Debug, Default)]
pub struct DropCounters {
    /// Samples dropped because the sample queue was full.
    pub samples_dropped: AtomicU64,
    /// Events dropped because the event queue was full.
    pub events_dropped: AtomicU64,
    /// Cycles in which command draining was postponed because the hand-back queue lacked room.
    pub commands_deferred: AtomicU64,
    /// Requests applied or refused.
    pub commands_handled: AtomicU64,
}

/// A copy of [`DropCounters`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct DropCounts {
    /// See [`DropCounters::samples_dropped`].
    pub samples_dropped: u64,
    /// See [`DropCounters::events_dropped`].
    pub events_dropped: u64,
    /// See [`DropCounters::commands_deferred`].
    pub commands_deferred: u64,
    /// See [`DropCounters::commands_handled`].
    pub commands_handled: u64,
}

impl DropCounters {
    /// Current values.
    pub fn get(&self) -> DropCounts {
        DropCounts {
            samples_dropped: self.samples_dropped.load(Ordering::Relaxed),
            events_dropped: self.events_dropped.load(Ordering::Relaxed),
            commands_deferred: self.commands_deferred.load(Ordering::Relaxed),
            commands_handled: self.commands_handled.load(Ordering::Relaxed),
        }
    }
}

/// Per-finger part of [`EngineStatus`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct FingerStatus {
    /// State.
    pub state: FingerState,
    /// Reference, mm.
    pub reference_mm: f64,
    /// Position, mm.
    pub position_mm: f64,
    /// Error, mm.
    pub error_mm: f64,
    /// Envelope (the prescribed bound), mm.
    pub rho_mm: f64,
    /// Valve command, V.
    pub u_v: f64,
    /// Chamber A, kPa gauge.
    pub pa_kpa: f64,
    /// Chamber B, kPa gauge.
    pub pb_kpa: f64,
    /// Id of the last applied retune (0: none yet).
    pub retune_id: RequestId,
    /// Cycle of the last applied retune.
    pub retune_cycle: u64,
    /// Cycles since this finger's last fresh feedback (0: fresh this cycle).
    pub feedback_age_cycles: u64,
    /// The stop reaction driving the valve (None while tracking).
    pub stop: Option<StopAction>,
    /// The controller's guard-band entries so far (docs/control.md, "Leaving the bound").
    pub bound_exits: u32,
    /// The controller's envelope re-openings so far.
    pub bound_reopens: u32,
    /// Not homed, homing (phase) or homed.
    pub homing: HomingStatus,
    /// `homing.required`: position commands are refused until homed.
    pub homing_required: bool,
    /// The last `excite` request started on this finger (0: none yet).
    pub program_id: RequestId,
    /// The segment of that program playing (or last played).
    pub program_segment: u32,
    /// How it ended (None: still playing, or none yet).
    pub program_end: Option<ProgramEnd>,
}

/// The live status the service reads without locks: written by the RT thread every cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct EngineStatus {
    /// Cycles run so far (0 before the first).
    pub cycles: u64,
    /// Control time, s.
    pub t_s: f64,
    /// All three fingers have had feedback at least once.
    pub first_feedback: bool,
    /// The e-stop is latched.
    pub estop: bool,
    /// The engine has sent its safe outputs and stopped.
    pub stopped: bool,
    /// Fingers.
    pub fingers: [FingerStatus; FINGERS],
    /// RT loop counters (overruns, missed periods, overrun fault).
    pub rt: RtCounters,
    /// Wake latency of the last cycle and the maximum so far, ns.
    pub wake_latency_ns: u64,
    /// Maximum wake latency so far, ns.
    pub wake_latency_max_ns: u64,
    /// Execution time of the previous cycle, ns.
    pub exec_ns: u64,
    /// Maximum execution time so far, ns.
    pub exec_max_ns: u64,
    /// Link counters.
    pub link: LinkCounters,
    /// The link is currently reporting a problem.
    pub link_problem: bool,
    /// The MCU's last reported fault bits (`McuFaults`).
    pub mcu_faults: u8,
    /// An McuStatus has been received.
    pub mcu_seen: bool,
    /// The MCU's protocol version byte (`major << 4 | minor`, docs/protocol.md §2.3).
    pub mcu_version: u8,
    /// The MCU's failsafe timeout, ms, as last reported.
    pub mcu_failsafe_ms: u16,
    /// The MCU's uptime, ms, as last reported.
    pub mcu_uptime_ms: u32,
    /// Link-up is still under way (RESET_FAULTS with ENABLE clear, docs/protocol.md §5).
    pub linking_up: bool,
    /// Queue drops and command counts.
    pub drops: DropCounts,
}

impl EngineStatus {
    /// The MCU's faults as a bit set.
    pub fn mcu_faults(&self) -> McuFaults {
        McuFaults::from_bits(self.mcu_faults)
    }
}

/// Words per [`FingerStatus`] in the sequence lock.
const FINGER_WORDS: usize = 16;
/// Words of [`LinkCounters`].
const LINK_WORDS: usize = 16;
/// Words of the whole [`EngineStatus`].
pub const STATUS_WORDS: usize = 4 + FINGERS * FINGER_WORDS + 6 + 4 + LINK_WORDS + 3 + 4;

/// Writes values into a word array in order.
struct WordWriter<'a> {
    words: &'a mut [u64],
    at: usize,
}

impl WordWriter<'_> {
    fn u64(&mut self, v: u64) {
        self.words[self.at] = v;
        self.at += 1;
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn bool(&mut self, v: bool) {
        self.u64(u64::from(v));
    }
}

/// Reads values from a word array in the same order.
struct WordReader<'a> {
    words: &'a [u64],
    at: usize,
}

impl WordReader<'_> {
    /// The next word, without consuming it.
    fn peek(&self) -> u64 {
        self.words[self.at]
    }
    fn u64(&mut self) -> u64 {
        let v = self.words[self.at];
        self.at += 1;
        v
    }
    fn f64(&mut self) -> f64 {
        f64::from_bits(self.u64())
    }
    fn bool(&mut self) -> bool {
        self.u64() != 0
    }
}

impl EngineStatus {
    /// Encodes into words (f64 as bits, enums as codes). Allocation-free.
    pub fn to_words(&self) -> [u64; STATUS_WORDS] {
        let mut words = [0u64; STATUS_WORDS];
        let mut w = WordWriter {
            words: &mut words,
            at: 0,
        };
        w.u64(self.cycles);
        w.f64(self.t_s);
        w.u64(
            u64::from(self.first_feedback)
                | u64::from(self.estop) << 1
                | u64::from(self.stopped) << 2
                | u64::from(self.link_problem) << 3
                | u64::from(self.mcu_seen) << 4
                | u64::from(self.linking_up) << 5,
        );
        // The four McuStatus fields in one word.
        w.u64(
            u64::from(self.mcu_faults)
                | u64::from(self.mcu_version) << 8
                | u64::from(self.mcu_failsafe_ms) << 16
                | u64::from(self.mcu_uptime_ms) << 32,
        );
        for f in &self.fingers {
            w.u64(encode_state(f.state) | encode_stop(f.stop));
            w.f64(f.reference_mm);
            w.f64(f.position_mm);
            w.f64(f.error_mm);
            w.f64(f.rho_mm);
            w.f64(f.u_v);
            w.f64(f.pa_kpa);
            w.f64(f.pb_kpa);
            w.u64(f.retune_id);
            w.u64(f.retune_cycle);
            w.u64(f.feedback_age_cycles);
            w.u64(u64::from(f.bound_exits));
            w.u64(u64::from(f.bound_reopens));
            w.u64(encode_homing(f.homing) | u64::from(f.homing_required) << 8);
            w.u64(f.program_id);
            w.u64(encode_program_end(f.program_end) | u64::from(f.program_segment) << 32);
        }
        let r = &self.rt;
        w.u64(r.cycles);
        w.u64(r.overruns);
        w.u64(r.missed_periods);
        w.u64(u64::from(r.consecutive_overruns));
        w.u64(u64::from(r.max_consecutive_overruns));
        w.bool(r.overrun_fault);
        w.u64(self.wake_latency_ns);
        w.u64(self.wake_latency_max_ns);
        w.u64(self.exec_ns);
        w.u64(self.exec_max_ns);
        let l = &self.link;
        for v in [
            l.frames_in,
            l.frames_out,
            l.bad_crc,
            l.bad_cobs,
            l.bad_length,
            l.bad_payload,
            l.oversize,
            l.resyncs,
            l.dropped_bytes,
            l.unknown_types,
            l.foreign_ids,
            l.wrong_direction,
            l.late_seq,
            l.duplicate_seq,
            l.would_block,
            l.silences,
        ] {
            w.u64(v);
        }
        w.u64(self.drops.samples_dropped);
        w.u64(self.drops.events_dropped);
        w.u64(self.drops.commands_deferred);
        w.u64(self.drops.commands_handled);
        w.u64(0); // reserved
        w.u64(0); // reserved
        w.u64(0); // reserved
        debug_assert_eq!(w.at, STATUS_WORDS);
        words
    }

    /// Decodes what [`EngineStatus::to_words`] wrote.
    pub fn from_words(words: &[u64; STATUS_WORDS]) -> Self {
        let mut r = WordReader { words, at: 0 };
        let cycles = r.u64();
        let t_s = r.f64();
        let flags = r.u64();
        let mcu_word = r.u64();
        let mcu_faults = mcu_word as u8;
        let fingers = std::array::from_fn(|_| FingerStatus {
            state: decode_state(r.peek()),
            stop: decode_stop(r.u64()),
            reference_mm: r.f64(),
            position_mm: r.f64(),
            error_mm: r.f64(),
            rho_mm: r.f64(),
            u_v: r.f64(),
            pa_kpa: r.f64(),
            pb_kpa: r.f64(),
            retune_id: r.u64(),
            retune_cycle: r.u64(),
            feedback_age_cycles: r.u64(),
            bound_exits: r.u64() as u32,
            bound_reopens: r.u64() as u32,
            homing: decode_homing(r.peek()),
            homing_required: (r.u64() >> 8) & 1 != 0,
            program_id: r.u64(),
            program_end: decode_program_end(r.peek()),
            program_segment: (r.u64() >> 32) as u32,
        });
        let rt = RtCounters {
            cycles: r.u64(),
            overruns: r.u64(),
            missed_periods: r.u64(),
            consecutive_overruns: r.u64() as u32,
            max_consecutive_overruns: r.u64() as u32,
            overrun_fault: r.bool(),
        };
        let wake_latency_ns = r.u64();
        let wake_latency_max_ns = r.u64();
        let exec_ns = r.u64();
        let exec_max_ns = r.u64();
        let link = LinkCounters {
            frames_in: r.u64(),
            frames_out: r.u64(),
            bad_crc: r.u64(),
            bad_cobs: r.u64(),
            bad_length: r.u64(),
            bad_payload: r.u64(),
            oversize: r.u64(),
            resyncs: r.u64(),
            dropped_bytes: r.u64(),
            unknown_types: r.u64(),
            foreign_ids: r.u64(),
            wrong_direction: r.u64(),
            late_seq: r.u64(),
            duplicate_seq: r.u64(),
            would_block: r.u64(),
            silences: r.u64(),
        };
        let drops = DropCounts {
            samples_dropped: r.u64(),
            events_dropped: r.u64(),
            commands_deferred: r.u64(),
            commands_handled: r.u64(),
        };
        EngineStatus {
            cycles,
            t_s,
            first_feedback: flags & 1 != 0,
            estop: flags & 2 != 0,
            stopped: flags & 4 != 0,
            link_problem: flags & 8 != 0,
            mcu_seen: flags & 16 != 0,
            linking_up: flags & 32 != 0,
            mcu_faults,
            mcu_version: (mcu_word >> 8) as u8,
            mcu_failsafe_ms: (mcu_word >> 16) as u16,
            mcu_uptime_ms: (mcu_word >> 32) as u32,
            fingers,
            rt,
            wake_latency_ns,
            wake_latency_max_ns,
            exec_ns,
            exec_max_ns,
            link,
            drops,
        }
    }
}

/// The status snapshot cell.
pub type StatusCell = SeqLock<STATUS_WORDS>;

/// What both sides share besides the queues.
#[derive(Debug)]
pub struct Shared {
    /// The live status.
    pub status: StatusCell,
    /// Bumped once per cycle by the RT thread (for `WatchdogGate`).
    pub heartbeat: Arc<AtomicU64>,
    /// Set by the service to make the engine send its safe outputs and stop.
    stop: AtomicBool,
    /// Drop and command counters.
    pub drops: DropCounters,
    next_id: AtomicU64,
}

impl Shared {
    fn new() -> Self {
        Self {
            status: StatusCell::default(),
            heartbeat: Arc::new(AtomicU64::new(0)),
            stop: AtomicBool::new(false),
            drops: DropCounters::default(),
            next_id: AtomicU64::new(1),
        }
    }

    /// The latest status.
    pub fn status(&self) -> EngineStatus {
        EngineStatus::from_words(&self.status.read())
    }

    /// Asks the engine to stop (SIGTERM): it sends the safe outputs and leaves its loop.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Release);
    }

    /// Whether a stop was requested.
    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }
}

/// Queue sizes (config `[telemetry]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capacities {
    /// Requests towards the engine.
    pub commands: usize,
    /// Samples towards the service.
    pub samples: usize,
    /// Events towards the service.
    pub events: usize,
    /// Hand-backs towards the service.
    pub handback: usize,
}

/// The RT thread's ends. Only `try_*` is used on them.
#[derive(Debug)]
pub struct RtEnd {
    commands: Receiver<EngineRequest>,
    samples: Sender<CycleSample>,
    events: Sender<EngineEvent>,
    handback: Sender<Handback>,
    /// Shared state.
    pub shared: Arc<Shared>,
}

/// The service's ends; clone it to hand parts to several tasks. Never `recv()` on the receivers
/// (see the module doc): use the `drain_*` methods or `try_recv`.
#[derive(Debug, Clone)]
pub struct ServiceEnd {
    /// Requests to the engine (`try_send` or `send`: a full queue means the engine is not
    /// draining, which only happens while the hand-back queue is full).
    pub commands: Sender<EngineRequest>,
    /// Samples from the engine.
    pub samples: Receiver<CycleSample>,
    /// Events from the engine.
    pub events: Receiver<EngineEvent>,
    /// Hand-backs from the engine.
    pub handback: Receiver<Handback>,
    /// Shared state.
    pub shared: Arc<Shared>,
}

/// Builds the queues and the shared state. All memory is allocated here.
pub fn engine_channels(cap: Capacities) -> (RtEnd, ServiceEnd) {
    let (cmd_tx, cmd_rx) = bounded(cap.commands);
    let (sample_tx, sample_rx) = bounded(cap.samples);
    let (event_tx, event_rx) = bounded(cap.events);
    let (hb_tx, hb_rx) = bounded(cap.handback);
    let shared = Arc::new(Shared::new());
    (
        RtEnd {
            commands: cmd_rx,
            samples: sample_tx,
            events: event_tx,
            handback: hb_tx,
            shared: shared.clone(),
        },
        ServiceEnd {
            commands: cmd_tx,
            samples: sample_rx,
            events: event_rx,
            handback: hb_rx,
            shared,
        },
    )
}

/// Why a request could not be queued.
#[derive(Debug, thiserror::Error)]
pub enum SubmitError {
    /// The command queue is full (the engine is not draining it).
    #[error(
        "the engine's command queue is full ({capacity} requests); the RT loop is not draining it"
    )]
    Full {
        /// The queue's capacity.
        capacity: usize,
        /// The request, returned.
        request: Box<EngineRequest>,
    },
    /// The engine is gone.
    #[error("the engine has stopped")]
    Stopped {
        /// The request, returned.
        request: Box<EngineRequest>,
    },
}

impl ServiceEnd {
    /// A fresh request id (never 0).
    pub fn next_id(&self) -> RequestId {
        self.shared.next_id.fetch_add(1, Ordering::Relaxed)
    }

    /// Queues `command` without blocking; returns its id.
    pub fn submit(&self, command: EngineCommand) -> Result<RequestId, SubmitError> {
        self.submit_as(self.next_id(), command)
    }

    /// [`ServiceEnd::submit`] under an id taken beforehand with [`ServiceEnd::next_id`], for a
    /// caller that must register the id (to route its acknowledgement) before the RT loop can
    /// answer.
    pub fn submit_as(
        &self,
        id: RequestId,
        command: EngineCommand,
    ) -> Result<RequestId, SubmitError> {
        self.submit_until(id, command, None)
    }

    /// [`ServiceEnd::submit_as`] with a time after which the engine refuses the request instead
    /// of applying it ([`Request::not_after_ns`]).
    pub fn submit_until(
        &self,
        id: RequestId,
        command: EngineCommand,
        not_after_ns: Option<u64>,
    ) -> Result<RequestId, SubmitError> {
        let request = EngineRequest {
            id,
            command,
            not_after_ns,
        };
        match self.commands.try_send(request) {
            Ok(()) => Ok(id),
            Err(TrySendError::Full(request)) => Err(SubmitError::Full {
                capacity: self.commands.capacity().unwrap_or(0),
                request: Box::new(request),
            }),
            Err(TrySendError::Disconnected(request)) => Err(SubmitError::Stopped {
                request: Box::new(request),
            }),
        }
    }

    /// Moves every queued sample into `out` without blocking; returns how many.
    pub fn drain_samples(&self, out: &mut Vec<CycleSample>) -> usize {
        let before = out.len();
        out.extend(self.samples.try_iter());
        out.len() - before
    }

    /// Moves every queued event into `out` without blocking; returns how many.
    pub fn drain_events(&self, out: &mut Vec<EngineEvent>) -> usize {
        let before = out.len();
        out.extend(self.events.try_iter());
        out.len() - before
    }

    /// Takes every queued hand-back without blocking and gives each to `f` (which drops it or
    /// uses it: a stats copy).
    pub fn drain_handbacks(&self, mut f: impl FnMut(Handback)) -> usize {
        let mut n = 0;
        for h in self.handback.try_iter() {
            f(h);
            n += 1;
        }
        n
    }

    /// The latest status snapshot.
    pub fn status(&self) -> EngineStatus {
        self.shared.status()
    }
}

impl RtEnd {
    /// Next request, if any. Never blocks.
    ///
    /// # Real-time
    ///
    /// Called on the RT thread: a non-blocking `try_recv` on a bounded lock-free channel; never
    /// waits, never allocates.
    #[inline]
    pub fn try_command(&self) -> Option<EngineRequest> {
        // Empty or disconnected (the service is gone): nothing to do either way.
        self.commands.try_recv().ok()
    }

    /// Whether requests are waiting.
    #[inline]
    pub fn commands_pending(&self) -> bool {
        !self.commands.is_empty()
    }

    /// Free slots in the hand-back queue. Only the RT thread sends into it, so this many
    /// `try_send`s will succeed until the next one.
    #[inline]
    pub fn handback_room(&self) -> usize {
        let cap = self.handback.capacity().unwrap_or(usize::MAX);
        cap.saturating_sub(self.handback.len())
    }

    /// Hands `h` back. The engine checks [`RtEnd::handback_room`] before taking requests, so a
    /// full queue here is a logic error; should it happen the item is kept by the caller
    /// (returned) rather than freed on the RT thread.
    #[inline]
    #[allow(clippy::result_large_err)] // returned by value: boxing would allocate on the RT thread
    pub fn hand_back(&self, h: Handback) -> Result<(), Handback> {
        match self.handback.try_send(h) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(h) | TrySendError::Disconnected(h)) => Err(h),
        }
    }

    /// Publishes a sample; a full queue drops it and counts. Never blocks.
    ///
    /// # Real-time
    ///
    /// Called on the RT thread: a non-blocking `try_send`; a full queue drops the sample and
    /// counts it, the loop keeps its period.
    #[inline]
    pub fn publish_sample(&self, s: CycleSample) -> bool {
        match self.samples.try_send(s) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.shared
                    .drops
                    .samples_dropped
                    .fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Emits an event; a full queue drops it and counts. Never blocks.
    #[inline]
    pub fn emit(&self, e: EngineEvent) -> bool {
        match self.events.try_send(e) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.shared
                    .drops
                    .events_dropped
                    .fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Publishes the status snapshot. Wait-free.
    ///
    /// # Real-time
    ///
    /// Called on the RT thread: encodes into fixed words and writes the seqlock; no allocation,
    /// no lock.
    #[inline]
    pub fn publish_status(&self, s: &EngineStatus) {
        self.shared.status.write(&s.to_words());
    }

    /// Bumps the heartbeat.
    #[inline]
    pub fn beat(&self) {
        self.shared.heartbeat.fetch_add(1, Ordering::Relaxed);
    }
}

/// [`HomingStatus`] as a byte: 0 not homed, 1 seeking, 2 backing off, 3 homed.
fn encode_homing(h: HomingStatus) -> u64 {
    match h {
        HomingStatus::NotHomed => 0,
        HomingStatus::Homing(HomingPhase::Seek) => 1,
        HomingStatus::Homing(HomingPhase::Backoff) => 2,
        HomingStatus::Homed => 3,
    }
}

/// Inverse of [`encode_homing`] (low byte); an unknown code reads as not homed.
fn decode_homing(w: u64) -> HomingStatus {
    match w & 0xFF {
        1 => HomingStatus::Homing(HomingPhase::Seek),
        2 => HomingStatus::Homing(HomingPhase::Backoff),
        3 => HomingStatus::Homed,
        _ => HomingStatus::NotHomed,
    }
}

/// [`FingerState`] as one word: 0 Idle, 1 Tracking, 3 Homing, 2 + reason code × 256 + sensor
/// bits × 65 536 for a fault.
fn encode_state(s: FingerState) -> u64 {
    match s {
        FingerState::Idle => 0,
        FingerState::Tracking => 1,
        FingerState::OpenLoop => 3,
        FingerState::Homing => 4,
        FingerState::Fault(r) => {
            let (code, bits) = match r {
                FaultReason::StaleFeedback => (0, 0),
                FaultReason::SoftLimit => (1, 0),
                FaultReason::OverPressure => (2, 0),
                FaultReason::EncoderJump => (3, 0),
                FaultReason::SensorFault(b) => (4, b),
                FaultReason::NonFinite => (5, 0),
                FaultReason::EStop => (6, 0),
                FaultReason::Overrun => (7, 0),
                FaultReason::LinkFault => (8, 0),
                FaultReason::McuFault => (9, 0),
                FaultReason::FollowingError => (10, 0),
                FaultReason::Oscillation => (11, 0),
                FaultReason::ValveSafe => (12, 0),
                FaultReason::ValveSupply => (13, 0),
                FaultReason::HomingTimeout => (14, 0),
                FaultReason::HomingNoPressureRise => (15, 0),
                FaultReason::HomingWrongDirection => (16, 0),
            };
            2 | code << 8 | u64::from(bits) << 16
        }
    }
}

/// Inverse of [`encode_state`]; an unknown code reads as a link fault (never as healthy).
fn decode_state(w: u64) -> FingerState {
    match w & 0xFF {
        0 => FingerState::Idle,
        1 => FingerState::Tracking,
        3 => FingerState::OpenLoop,
        4 => FingerState::Homing,
        _ => FingerState::Fault(match (w >> 8) & 0xFF {
            0 => FaultReason::StaleFeedback,
            1 => FaultReason::SoftLimit,
            2 => FaultReason::OverPressure,
            3 => FaultReason::EncoderJump,
            4 => FaultReason::SensorFault((w >> 16) as u8),
            5 => FaultReason::NonFinite,
            6 => FaultReason::EStop,
            7 => FaultReason::Overrun,
            9 => FaultReason::McuFault,
            10 => FaultReason::FollowingError,
            11 => FaultReason::Oscillation,
            12 => FaultReason::ValveSafe,
            13 => FaultReason::ValveSupply,
            14 => FaultReason::HomingTimeout,
            15 => FaultReason::HomingNoPressureRise,
            16 => FaultReason::HomingWrongDirection,
            _ => FaultReason::LinkFault,
        }),
    }
}

/// How a program ended, in the low 32 bits: 0 none, 1 completed, 2 window, 3 speed, 4
/// superseded, 5 + the fault's [`encode_state`] code and bits × 256 for a fault.
fn encode_program_end(e: Option<ProgramEnd>) -> u64 {
    match e {
        None => 0,
        Some(ProgramEnd::Completed) => 1,
        Some(ProgramEnd::Window) => 2,
        Some(ProgramEnd::Speed) => 3,
        Some(ProgramEnd::Superseded) => 4,
        Some(ProgramEnd::Fault(r)) => 5 | (encode_state(FingerState::Fault(r)) >> 8) << 8,
    }
}

/// Inverse of [`encode_program_end`] (reads the low 32 bits).
fn decode_program_end(w: u64) -> Option<ProgramEnd> {
    let w = w & 0xFFFF_FFFF;
    match w & 0xFF {
        0 => None,
        1 => Some(ProgramEnd::Completed),
        2 => Some(ProgramEnd::Window),
        3 => Some(ProgramEnd::Speed),
        4 => Some(ProgramEnd::Superseded),
        _ => match decode_state(2 | (w >> 8) << 8) {
            FingerState::Fault(r) => Some(ProgramEnd::Fault(r)),
            _ => Some(ProgramEnd::Fault(FaultReason::LinkFault)),
        },
    }
}

/// The stop reaction in bits 24..32 of the state word (0 none, 1 hold, 2 safe output).
fn encode_stop(s: Option<StopAction>) -> u64 {
    (match s {
        None => 0u64,
        Some(StopAction::Hold) => 1,
        Some(StopAction::SafeOutput) => 2,
    }) << 24
}

/// Inverse of [`encode_stop`]; an unknown code reads as the open-loop output.
fn decode_stop(w: u64) -> Option<StopAction> {
    match (w >> 24) & 0xFF {
        0 => None,
        1 => Some(StopAction::Hold),
        _ => Some(StopAction::SafeOutput),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status_with(k: u64) -> EngineStatus {
        let f = k as f64;
        let mut s = EngineStatus {
            cycles: k,
            t_s: f * 1e-3,
            first_feedback: true,
            estop: k.is_multiple_of(2),
            stopped: false,
            link_problem: true,
            mcu_seen: true,
            mcu_faults: 0x11,
            mcu_version: 0x10,
            mcu_failsafe_ms: 20,
            mcu_uptime_ms: 0xFFFF_FFF0,
            linking_up: true,
            ..Default::default()
        };
        for (i, fs) in s.fingers.iter_mut().enumerate() {
            fs.state = match i {
                0 => FingerState::Tracking,
                1 => FingerState::Fault(FaultReason::SensorFault(0x06)),
                _ => FingerState::Fault(FaultReason::McuFault),
            };
            fs.reference_mm = f + 0.5;
            fs.position_mm = -f;
            fs.error_mm = 1.25;
            fs.rho_mm = 4.0;
            fs.u_v = 5.5;
            fs.pa_kpa = 300.0;
            fs.pb_kpa = 250.0;
            fs.retune_id = 7;
            fs.retune_cycle = k + 3;
            fs.feedback_age_cycles = i as u64;
            fs.stop = [None, Some(StopAction::Hold), Some(StopAction::SafeOutput)][i];
            fs.homing = [
                HomingStatus::Homed,
                HomingStatus::Homing(HomingPhase::Backoff),
                HomingStatus::Homing(HomingPhase::Seek),
            ][i];
            fs.homing_required = i != 1;
            fs.program_id = k + 11;
            fs.program_segment = i as u32 * 7;
            fs.program_end = [
                None,
                Some(ProgramEnd::Speed),
                Some(ProgramEnd::Fault(FaultReason::SensorFault(0x0A))),
            ][i];
        }
        s.rt.cycles = k;
        s.rt.overruns = 2;
        s.rt.consecutive_overruns = 1;
        s.rt.overrun_fault = true;
        s.link.frames_in = 99;
        s.link.silences = 4;
        s.drops.samples_dropped = 5;
        s.exec_max_ns = 12_345;
        s
    }

    #[test]
    fn status_round_trips_through_words() {
        for k in [0, 1, 12_345, u64::MAX / 3] {
            let s = status_with(k);
            assert_eq!(EngineStatus::from_words(&s.to_words()), s);
        }
        // NaN positions (before the first feedback) survive bit for bit.
        let mut s = EngineStatus::default();
        s.fingers[0].position_mm = f64::NAN;
        let back = EngineStatus::from_words(&s.to_words());
        assert!(back.fingers[0].position_mm.is_nan());
    }

    #[test]
    fn every_state_round_trips() {
        let mut reasons = FaultReason::ALL;
        reasons[4] = FaultReason::SensorFault(0xA5);
        let mut states = vec![
            FingerState::Idle,
            FingerState::Tracking,
            FingerState::OpenLoop,
            FingerState::Homing,
        ];
        states.extend(reasons.map(FingerState::Fault));
        for s in states {
            assert_eq!(decode_state(encode_state(s)), s, "{s:?}");
            for stop in [None, Some(StopAction::Hold), Some(StopAction::SafeOutput)] {
                let w = encode_state(s) | encode_stop(stop);
                assert_eq!(
                    (decode_state(w), decode_stop(w)),
                    (s, stop),
                    "{s:?} {stop:?}"
                );
            }
        }
    }

    #[test]
    fn every_program_end_round_trips() {
        let mut ends = vec![
            None,
            Some(ProgramEnd::Completed),
            Some(ProgramEnd::Window),
            Some(ProgramEnd::Speed),
            Some(ProgramEnd::Superseded),
        ];
        let mut reasons = FaultReason::ALL;
        reasons[4] = FaultReason::SensorFault(0xA5);
        ends.extend(reasons.map(|r| Some(ProgramEnd::Fault(r))));
        for e in ends {
            let w = encode_program_end(e) | 63 << 32;
            assert_eq!(decode_program_end(w), e, "{e:?}");
        }
    }

    #[test]
    fn full_queues_drop_and_count_without_blocking() {
        let (rt, svc) = engine_channels(Capacities {
            commands: 2,
            samples: 3,
            events: 2,
            handback: 1,
        });
        for _ in 0..3 {
            assert!(rt.publish_sample(CycleSample::default()));
        }
        assert!(!rt.publish_sample(CycleSample::default()));
        assert!(!rt.publish_sample(CycleSample::default()));
        assert_eq!(svc.shared.drops.get().samples_dropped, 2);
        for _ in 0..2 {
            assert!(rt.emit(EngineEvent::LoopStarted { cycle: 0 }));
        }
        assert!(!rt.emit(EngineEvent::LoopStarted { cycle: 0 }));
        assert_eq!(svc.shared.drops.get().events_dropped, 1);
        let mut out = Vec::new();
        assert_eq!(svc.drain_samples(&mut out), 3);
        assert!(
            rt.publish_sample(CycleSample::default()),
            "room again after a drain"
        );
        // Hand-back room is what try_send will accept.
        assert_eq!(rt.handback_room(), 1);
        let r = Reference::Hold { position_mm: 1.0 };
        assert!(rt.hand_back(Handback::Reference(r.clone())).is_ok());
        assert_eq!(rt.handback_room(), 0);
        assert!(rt.hand_back(Handback::Reference(r)).is_err());
        assert_eq!(svc.drain_handbacks(drop), 1);
    }

    #[test]
    fn submit_hands_out_ids_and_reports_a_full_queue() {
        let (rt, svc) = engine_channels(Capacities {
            commands: 1,
            samples: 1,
            events: 1,
            handback: 1,
        });
        let a = svc.submit(EngineCommand::EStop).unwrap();
        assert!(a > 0);
        match svc.submit(EngineCommand::EStop) {
            Err(SubmitError::Full { capacity, request }) => {
                assert_eq!(capacity, 1);
                assert_ne!(request.id, a);
            }
            other => panic!("{other:?}"),
        }
        let got = rt.try_command().unwrap();
        assert_eq!(got.id, a);
        assert!(rt.try_command().is_none());
        drop(rt);
        assert!(matches!(
            svc.submit(EngineCommand::EStop),
            Err(SubmitError::Stopped { .. })
        ));
    }

    #[test]
    fn targets_and_grip_commands() {
        let f1 = FingerId::new(1).unwrap();
        assert!(Target::All.includes(2));
        assert!(Target::One(f1).includes(1));
        assert!(!Target::One(f1).includes(0));
        match EngineCommand::grip([10.0, 20.0, 30.0]) {
            EngineCommand::MoveEach { positions_mm } => {
                assert_eq!(positions_mm, [Some(10.0), Some(20.0), Some(30.0)])
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(EngineCommand::release([0.0; 3]).name(), "move_each");
    }
}
