//! The telemetry channels: the one definition the live view (Foxglove WebSocket) and the MCAP
//! recordings share (docs/recording.md, "Channels"). Each channel has a topic, a message type
//! here and a JSON Schema *derived* from that type ([`schemars`]), so the schema a client is
//! handed cannot drift from what the daemon sends.
//!
//! - `/tpgd/finger/0` … `/tpgd/finger/2`: one [`FingerMessage`] per published RT sample
//!   (`telemetry.sample_decimation`), built from the sample broadcast
//!   (`ServiceHandles::subscribe_samples`).
//! - `/tpgd/rt`: [`RtMessage`], the RT loop's timing counters from the lock-free status.
//! - `/tpgd/status`: [`StatusMessage`], the gripper's status (fingers' modes and faults, e-stop,
//!   MCU, link counters).
//!
//! Messages are JSON ([`MESSAGE_ENCODING`]) with `jsonschema` schemas ([`SCHEMA_ENCODING`]), the
//! encodings Foxglove and MCAP readers decode without a plugin. Unknown values (NaN: before the
//! first feedback, no reference) are `null`. Everything here runs on the tokio side; encoding
//! writes into a buffer the caller keeps ([`Encoder`]), so a steady stream does not allocate
//! per message.

use std::borrow::Cow;

use schemars::{JsonSchema, Schema, SchemaGenerator};
use serde::{Deserialize, Serialize};

use crate::control::finger::{FaultReason, FingerState, StopAction};
use crate::rt::channels::{CycleSample, EngineStatus, FingerSample};

use super::api::FINGERS;

/// The message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// The schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";

/// The per-finger topics, by finger index.
pub const FINGER_TOPICS: [&str; FINGERS] = ["/tpgd/finger/0", "/tpgd/finger/1", "/tpgd/finger/2"];
/// The RT statistics topic.
pub const RT_TOPIC: &str = "/tpgd/rt";
/// The gripper status topic.
pub const STATUS_TOPIC: &str = "/tpgd/status";

/// Schema name of [`FingerMessage`].
pub const FINGER_SCHEMA: &str = "tpgd.FingerSample";
/// Schema name of [`RtMessage`].
pub const RT_SCHEMA: &str = "tpgd.RtStatistics";
/// Schema name of [`StatusMessage`].
pub const STATUS_SCHEMA: &str = "tpgd.GripperStatus";

/// What a channel carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ChannelKind {
    /// [`FingerMessage`] of one finger (its index).
    Finger(usize),
    /// [`RtMessage`].
    Rt,
    /// [`StatusMessage`].
    Status,
}

/// One channel: topic, schema name and the derived schema.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    /// What it carries.
    pub kind: ChannelKind,
    /// The topic.
    pub topic: &'static str,
    /// The schema's name.
    pub schema_name: &'static str,
    /// The JSON Schema of its messages, as JSON text.
    pub schema: String,
}

impl ChannelKind {
    /// Every channel, fingers first, in the order of [`channels`].
    pub const ALL: [ChannelKind; FINGERS + 2] = [
        ChannelKind::Finger(0),
        ChannelKind::Finger(1),
        ChannelKind::Finger(2),
        ChannelKind::Rt,
        ChannelKind::Status,
    ];

    /// The topic.
    pub fn topic(self) -> &'static str {
        match self {
            ChannelKind::Finger(i) => FINGER_TOPICS[i.min(FINGERS - 1)],
            ChannelKind::Rt => RT_TOPIC,
            ChannelKind::Status => STATUS_TOPIC,
        }
    }

    /// The schema's name.
    pub fn schema_name(self) -> &'static str {
        match self {
            ChannelKind::Finger(_) => FINGER_SCHEMA,
            ChannelKind::Rt => RT_SCHEMA,
            ChannelKind::Status => STATUS_SCHEMA,
        }
    }

    /// The JSON Schema of its messages (derived from the message type).
    pub fn schema(self) -> Schema {
        match self {
            ChannelKind::Finger(_) => schemars::schema_for!(FingerMessage),
            ChannelKind::Rt => schemars::schema_for!(RtMessage),
            ChannelKind::Status => schemars::schema_for!(StatusMessage),
        }
    }

    /// The channel of `topic`, if it is one.
    pub fn from_topic(topic: &str) -> Option<ChannelKind> {
        Self::ALL.into_iter().find(|k| k.topic() == topic)
    }
}

/// Every channel with its schema (computed on each call: call it once per server or file).
pub fn channels() -> Vec<Channel> {
    ChannelKind::ALL
        .into_iter()
        .map(|kind| Channel {
            kind,
            topic: kind.topic(),
            schema_name: kind.schema_name(),
            schema: kind.schema().as_value().to_string(),
        })
        .collect()
}

/// A finger's mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// No reference: the stop reaction holds the valve.
    Idle,
    /// Following a reference in closed loop.
    Tracking,
    /// A latched fault (the reason is in `fault`).
    Fault,
}

impl Mode {
    /// The mode of a finger state.
    pub fn of(s: FingerState) -> Mode {
        match s {
            FingerState::Idle => Mode::Idle,
            FingerState::Tracking => Mode::Tracking,
            FingerState::Fault(_) => Mode::Fault,
        }
    }

    /// The `state` column's code (docs/recording.md): 0 idle, 1 tracking, 2 fault.
    pub fn code(self) -> f64 {
        match self {
            Mode::Idle => 0.0,
            Mode::Tracking => 1.0,
            Mode::Fault => 2.0,
        }
    }
}

/// The fault's name (`FaultReason`'s config/status name), `None` unless faulted.
pub fn fault_name(s: FingerState) -> Option<Cow<'static, str>> {
    match s {
        FingerState::Fault(r) => Some(Cow::Borrowed(r.name())),
        _ => None,
    }
}

/// The schema of a fault field: one of the fault reasons' names, or null; the list is
/// `FaultReason::ALL`, so a new reason is in the schema without editing it.
fn fault_schema(_: &mut SchemaGenerator) -> Schema {
    let mut names: Vec<serde_json::Value> = FaultReason::ALL
        .iter()
        .map(|r| serde_json::Value::from(r.name()))
        .collect();
    names.push(serde_json::Value::Null);
    schemars::json_schema!({
        "description": "The latched fault's reason (docs/operating.md), null when not faulted.",
        "enum": names,
    })
}

/// The schema of a stop action field: one of the stop actions' names, or null.
fn stop_schema(_: &mut SchemaGenerator) -> Schema {
    let names = [StopAction::Hold, StopAction::SafeOutput].map(|a| match a {
        // Exhaustive: a new stop action must be added to the list above.
        StopAction::Hold | StopAction::SafeOutput => serde_json::Value::from(a.name()),
    });
    let mut names = names.to_vec();
    names.push(serde_json::Value::Null);
    schemars::json_schema!({
        "description": "The stop reaction driving the valve (`[finger.stop]`), null while tracking.",
        "enum": names,
    })
}

/// Every property required: the daemon always sends every field, unknown values as `null`
/// (schemars leaves `Option` fields out of `required`).
fn all_required(schema: &mut Schema) {
    let names: Vec<serde_json::Value> = schema
        .get("properties")
        .and_then(|p| p.as_object())
        .map(|p| p.keys().cloned().map(serde_json::Value::from).collect())
        .unwrap_or_default();
    schema.insert("required".into(), names.into());
}

/// A known value, or `None` for NaN (JSON `null`).
fn known(v: f64) -> Option<f64> {
    (!v.is_nan()).then_some(v)
}

/// One finger in one published RT sample (topic `/tpgd/finger/<i>`). The names and units are
/// the sample schema's (docs/recording.md) except `rho_mm` / `rho_prescribed_mm` (the CSV's
/// `bound_mm` / `bound_prescribed_mm`) and `mode` / `fault` (the CSV's numeric `state`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(transform = all_required)]
pub struct FingerMessage {
    /// Time of the period on the control clock since the loop started, s.
    pub t_s: f64,
    /// Control cycle (period number) since the loop started.
    pub cycle: u64,
    /// Finger index, 0..=2.
    pub finger: u8,
    /// Reference after the soft-limit clamp, mm (null when not tracking).
    pub reference_mm: Option<f64>,
    /// Measured position, mm (null before the first feedback).
    pub position_mm: Option<f64>,
    /// reference − position, mm.
    pub error_mm: Option<f64>,
    /// The prescribed bound ρ in force, mm: the band is reference ± ρ.
    pub rho_mm: Option<f64>,
    /// The segment's prescribed bound before bound-exit widening or re-opening, mm.
    pub rho_prescribed_mm: Option<f64>,
    /// The FOPID's input: ε for CPPC/ACRPPC (dimensionless), e in mm for the plain FOPID.
    pub eps: Option<f64>,
    /// Valve setpoint sent, V (0–10; 5 is the closed centre).
    pub valve_v: Option<f64>,
    /// Controller output, V from the valve's 5 V centre (before the valve sign).
    pub u_v: Option<f64>,
    /// Chamber A (cap side) pressure, kPa gauge.
    pub pa_kpa: Option<f64>,
    /// Chamber B (rod side) pressure, kPa gauge.
    pub pb_kpa: Option<f64>,
    /// The finger's mode after this period.
    pub mode: Mode,
    /// The latched fault's reason, null unless `mode` is `fault`.
    #[schemars(schema_with = "fault_schema")]
    pub fault: Option<Cow<'static, str>>,
    /// This period's feedback was fresh.
    pub fresh: bool,
    /// The error was outside the prescribed band (or the finger was not tracking).
    pub violation: bool,
    /// The controller's guard-band entries so far.
    pub bound_exits: u32,
    /// The controller's envelope re-openings so far.
    pub bound_reopens: u32,
    /// Control periods the RT loop skipped (overruns) just before this sample.
    pub skipped_periods: u64,
    /// Samples published by the RT loop that never reached this consumer, just before this one.
    pub lost_samples: u64,
    /// Wake-up latency of the RT thread in this period, µs.
    pub wake_latency_us: f64,
}

impl FingerMessage {
    /// Finger `finger` of sample `s`; `lost_samples` is what the consumer counted
    /// (`recording::Gaps`).
    pub fn new(s: &CycleSample, finger: usize, lost_samples: u64) -> Self {
        let f: &FingerSample = &s.fingers[finger.min(FINGERS - 1)];
        FingerMessage {
            t_s: s.t_s,
            cycle: s.cycle,
            finger: finger as u8,
            reference_mm: known(f.reference_mm),
            position_mm: known(f.position_mm),
            error_mm: known(f.error_mm),
            rho_mm: known(f.rho_mm),
            rho_prescribed_mm: known(f.rho_prescribed_mm),
            eps: known(f.eps),
            valve_v: known(f.u_v),
            u_v: known(f.control_u_v),
            pa_kpa: known(f.pa_kpa),
            pb_kpa: known(f.pb_kpa),
            mode: Mode::of(f.state),
            fault: fault_name(f.state),
            fresh: f.fresh,
            violation: f.violation,
            bound_exits: f.bound_exits,
            bound_reopens: f.bound_reopens,
            skipped_periods: s.missed_periods,
            lost_samples,
            wake_latency_us: s.wake_latency_ns as f64 / 1000.0,
        }
    }

    /// The same values as a row of the sample schema (what `tpgctl plot` and the lab read).
    pub fn record(&self) -> crate::control::record::SampleRecord {
        let v = |x: Option<f64>| x.unwrap_or(f64::NAN);
        let flag = crate::control::record::flag_value;
        crate::control::record::SampleRecord {
            cycle: self.cycle as f64,
            t_s: self.t_s,
            finger: f64::from(self.finger),
            state: self.mode.code(),
            reference_mm: v(self.reference_mm),
            position_mm: v(self.position_mm),
            error_mm: v(self.error_mm),
            bound_mm: v(self.rho_mm),
            eps: v(self.eps),
            u_v: v(self.u_v),
            valve_v: v(self.valve_v),
            pa_kpa: v(self.pa_kpa),
            pb_kpa: v(self.pb_kpa),
            violation: flag(self.violation),
            fresh: flag(self.fresh),
            wake_latency_us: self.wake_latency_us,
            bound_prescribed_mm: v(self.rho_prescribed_mm),
            bound_exits: f64::from(self.bound_exits),
            bound_reopens: f64::from(self.bound_reopens),
            skipped_periods: self.skipped_periods as f64,
            lost_samples: self.lost_samples as f64,
        }
    }
}

/// The RT loop's timing and hand-over counters (topic `/tpgd/rt`), from the lock-free status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(transform = all_required)]
pub struct RtMessage {
    /// Control time, s.
    pub t_s: f64,
    /// Cycles run so far.
    pub cycles: u64,
    /// Cycles whose execution time exceeded the period.
    pub overruns: u64,
    /// Periods skipped because the loop was late.
    pub missed_periods: u64,
    /// Overruns in a row at the latest wake-up.
    pub consecutive_overruns: u32,
    /// The longest run of overruns seen.
    pub max_consecutive_overruns: u32,
    /// The overrun detector has latched its fault.
    pub overrun_fault: bool,
    /// Wake latency of the latest cycle, µs.
    pub wake_latency_us: f64,
    /// Largest wake latency so far, µs.
    pub wake_latency_max_us: f64,
    /// Execution time of the previous cycle, µs.
    pub exec_us: f64,
    /// Largest execution time so far, µs.
    pub exec_max_us: f64,
    /// Samples the RT loop dropped because the sample queue was full.
    pub samples_dropped: u64,
    /// Events dropped because the event queue was full.
    pub events_dropped: u64,
    /// Cycles whose command draining was postponed (the hand-back queue lacked room).
    pub commands_deferred: u64,
    /// Requests applied or refused.
    pub commands_handled: u64,
}

impl RtMessage {
    /// From a status snapshot.
    pub fn new(s: &EngineStatus) -> Self {
        let us = |ns: u64| ns as f64 / 1000.0;
        RtMessage {
            t_s: s.t_s,
            cycles: s.cycles,
            overruns: s.rt.overruns,
            missed_periods: s.rt.missed_periods,
            consecutive_overruns: s.rt.consecutive_overruns,
            max_consecutive_overruns: s.rt.max_consecutive_overruns,
            overrun_fault: s.rt.overrun_fault,
            wake_latency_us: us(s.wake_latency_ns),
            wake_latency_max_us: us(s.wake_latency_max_ns),
            exec_us: us(s.exec_ns),
            exec_max_us: us(s.exec_max_ns),
            samples_dropped: s.drops.samples_dropped,
            events_dropped: s.drops.events_dropped,
            commands_deferred: s.drops.commands_deferred,
            commands_handled: s.drops.commands_handled,
        }
    }
}

/// One finger in [`StatusMessage`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(transform = all_required)]
pub struct FingerStatusMessage {
    /// The mode.
    pub mode: Mode,
    /// The latched fault's reason, null unless faulted.
    #[schemars(schema_with = "fault_schema")]
    pub fault: Option<Cow<'static, str>>,
    /// The stop reaction driving the valve, null while tracking.
    #[schemars(schema_with = "stop_schema")]
    pub stop: Option<Cow<'static, str>>,
    /// Cycles since this finger's last fresh feedback (0: fresh this cycle).
    pub feedback_age_cycles: u64,
    /// Id of the last applied retune (0: none yet).
    pub retune_id: u64,
    /// The controller's guard-band entries so far.
    pub bound_exits: u32,
    /// The controller's envelope re-openings so far.
    pub bound_reopens: u32,
}

/// The link's frame counters (docs/protocol.md), as in `tpgctl status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(transform = all_required)]
pub struct LinkMessage {
    /// Frames received.
    pub frames_in: u64,
    /// Frames sent.
    pub frames_out: u64,
    /// Frames with a bad CRC.
    pub bad_crc: u64,
    /// Frames whose COBS framing was bad.
    pub bad_cobs: u64,
    /// Frames of a wrong length.
    pub bad_length: u64,
    /// Frames whose payload did not decode.
    pub bad_payload: u64,
    /// Frames longer than the largest message.
    pub oversize: u64,
    /// Times the decoder resynchronised.
    pub resyncs: u64,
    /// Bytes thrown away while resynchronising.
    pub dropped_bytes: u64,
    /// Messages of an unknown type.
    pub unknown_types: u64,
    /// CAN frames of another node.
    pub foreign_ids: u64,
    /// Messages only the other end sends.
    pub wrong_direction: u64,
    /// Feedback older than the newest seen.
    pub late_seq: u64,
    /// Feedback seen twice.
    pub duplicate_seq: u64,
    /// Writes that would have blocked.
    pub would_block: u64,
    /// Silences of the link longer than the feedback timeout.
    pub silences: u64,
}

impl LinkMessage {
    fn new(c: &crate::link::LinkCounters) -> Self {
        // Destructured without `..`: a new counter is a compile error here until it is added.
        let crate::link::LinkCounters {
            frames_in,
            frames_out,
            bad_crc,
            bad_cobs,
            bad_length,
            bad_payload,
            oversize,
            resyncs,
            dropped_bytes,
            unknown_types,
            foreign_ids,
            wrong_direction,
            late_seq,
            duplicate_seq,
            would_block,
            silences,
        } = *c;
        LinkMessage {
            frames_in,
            frames_out,
            bad_crc,
            bad_cobs,
            bad_length,
            bad_payload,
            oversize,
            resyncs,
            dropped_bytes,
            unknown_types,
            foreign_ids,
            wrong_direction,
            late_seq,
            duplicate_seq,
            would_block,
            silences,
        }
    }
}

/// The gripper's status (topic `/tpgd/status`), from the lock-free status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(transform = all_required)]
pub struct StatusMessage {
    /// Control time, s.
    pub t_s: f64,
    /// Cycles run so far.
    pub cycles: u64,
    /// All three fingers have had feedback at least once.
    pub first_feedback: bool,
    /// The e-stop is latched.
    pub estop: bool,
    /// The engine has sent its safe outputs and stopped.
    pub stopped: bool,
    /// Link-up is still under way.
    pub linking_up: bool,
    /// The link is reporting a problem.
    pub link_problem: bool,
    /// An MCU status has been received.
    pub mcu_seen: bool,
    /// The MCU's protocol version byte (major << 4 | minor).
    pub mcu_version: u8,
    /// The MCU's last reported fault bits (docs/protocol.md).
    pub mcu_faults: u8,
    /// The MCU's failsafe timeout, ms.
    pub mcu_failsafe_ms: u16,
    /// The MCU's uptime, ms.
    pub mcu_uptime_ms: u32,
    /// The fingers, by index.
    pub fingers: [FingerStatusMessage; FINGERS],
    /// The link's counters.
    pub link: LinkMessage,
}

impl StatusMessage {
    /// From a status snapshot.
    pub fn new(s: &EngineStatus) -> Self {
        StatusMessage {
            t_s: s.t_s,
            cycles: s.cycles,
            first_feedback: s.first_feedback,
            estop: s.estop,
            stopped: s.stopped,
            linking_up: s.linking_up,
            link_problem: s.link_problem,
            mcu_seen: s.mcu_seen,
            mcu_version: s.mcu_version,
            mcu_faults: s.mcu_faults,
            mcu_failsafe_ms: s.mcu_failsafe_ms,
            mcu_uptime_ms: s.mcu_uptime_ms,
            fingers: std::array::from_fn(|i| {
                let f = &s.fingers[i];
                FingerStatusMessage {
                    mode: Mode::of(f.state),
                    fault: fault_name(f.state),
                    stop: f.stop.map(|a| Cow::Borrowed(a.name())),
                    feedback_age_cycles: f.feedback_age_cycles,
                    retune_id: f.retune_id,
                    bound_exits: f.bound_exits,
                    bound_reopens: f.bound_reopens,
                }
            }),
            link: LinkMessage::new(&s.link),
        }
    }
}

/// Encodes messages as JSON into one buffer it keeps: after the first few messages a steady
/// stream no longer allocates. The returned bytes are valid until the next call.
#[derive(Debug, Default)]
pub struct Encoder {
    buf: Vec<u8>,
}

impl Encoder {
    /// An encoder with room for a few messages.
    pub fn new() -> Self {
        Self {
            buf: Vec::with_capacity(1024),
        }
    }

    /// `msg` as JSON.
    pub fn encode<T: Serialize>(&mut self, msg: &T) -> &[u8] {
        self.buf.clear();
        // Serialising these plain structs into a Vec cannot fail (no maps with non-string
        // keys, no I/O); should it ever, the message is sent empty rather than half-written.
        if serde_json::to_writer(&mut self.buf, msg).is_err() {
            self.buf.clear();
        }
        &self.buf
    }

    /// Finger `finger` of sample `s` ([`FingerMessage::new`]).
    pub fn finger(&mut self, s: &CycleSample, finger: usize, lost_samples: u64) -> &[u8] {
        self.encode(&FingerMessage::new(s, finger, lost_samples))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::finger::FingerState;

    fn sample(cycle: u64) -> CycleSample {
        let mut s = CycleSample {
            cycle,
            t_s: cycle as f64 * 1e-3,
            wake_latency_ns: 12_500,
            missed_periods: 3,
            fingers: [FingerSample::default(); FINGERS],
        };
        s.fingers[0].reference_mm = f64::NAN;
        s.fingers[0].position_mm = f64::NAN;
        s.fingers[1].state = FingerState::Tracking;
        s.fingers[1].position_mm = 30.5;
        s.fingers[1].reference_mm = 31.0;
        s.fingers[1].u_v = 5.2;
        s.fingers[1].control_u_v = 0.2;
        s.fingers[1].fresh = true;
        s.fingers[2].state = FingerState::Fault(FaultReason::StaleFeedback);
        s
    }

    fn validator(kind: ChannelKind) -> jsonschema::Validator {
        jsonschema::validator_for(kind.schema().as_value())
            .unwrap_or_else(|e| panic!("{kind:?}: the derived schema does not compile: {e}"))
    }

    fn assert_valid(kind: ChannelKind, json: &[u8]) {
        let v: serde_json::Value = serde_json::from_slice(json).unwrap();
        let errors: Vec<String> = validator(kind)
            .iter_errors(&v)
            .map(|e| e.to_string())
            .collect();
        assert!(errors.is_empty(), "{kind:?}: {v}: {errors:?}");
    }

    fn status() -> EngineStatus {
        let mut s = EngineStatus {
            cycles: 40,
            t_s: 0.04,
            first_feedback: true,
            ..EngineStatus::default()
        };
        s.fingers[0].state = FingerState::Fault(FaultReason::SensorFault(0x02));
        s.fingers[0].stop = Some(StopAction::SafeOutput);
        s.fingers[1].state = FingerState::Tracking;
        s.fingers[2].stop = Some(StopAction::Hold);
        s.link.frames_in = 120;
        s.rt.overruns = 2;
        s.wake_latency_ns = 8_000;
        s
    }

    #[test]
    fn every_message_validates_against_its_derived_schema() {
        let mut enc = Encoder::new();
        let s = sample(9);
        for i in 0..FINGERS {
            let json = enc.finger(&s, i, 4).to_vec();
            assert_valid(ChannelKind::Finger(i), &json);
        }
        assert_valid(ChannelKind::Rt, enc.encode(&RtMessage::new(&status())));
        assert_valid(
            ChannelKind::Status,
            enc.encode(&StatusMessage::new(&status())),
        );
        // Every fault reason's name is in the schema.
        for r in FaultReason::ALL {
            let mut s = sample(1);
            s.fingers[0].state = FingerState::Fault(r);
            let json = enc.finger(&s, 0, 0).to_vec();
            assert_valid(ChannelKind::Finger(0), &json);
        }
    }

    #[test]
    fn the_schemas_reject_what_the_daemon_never_sends() {
        let bad = [
            // A fault name no reason has.
            (ChannelKind::Finger(0), {
                let mut m = serde_json::to_value(FingerMessage::new(&sample(1), 2, 0)).unwrap();
                m["fault"] = "gremlins".into();
                m
            }),
            // A missing field.
            (ChannelKind::Finger(1), {
                let mut m = serde_json::to_value(FingerMessage::new(&sample(1), 1, 0)).unwrap();
                m.as_object_mut().unwrap().remove("position_mm");
                m
            }),
            // A string where a number goes.
            (ChannelKind::Rt, {
                let mut m = serde_json::to_value(RtMessage::new(&status())).unwrap();
                m["overruns"] = "two".into();
                m
            }),
            (ChannelKind::Status, {
                let mut m = serde_json::to_value(StatusMessage::new(&status())).unwrap();
                m["fingers"][0]["stop"] = "coast".into();
                m
            }),
        ];
        for (kind, v) in bad {
            assert!(!validator(kind).is_valid(&v), "{kind:?} accepted {v}");
        }
    }

    #[test]
    fn the_topic_list_is_complete_and_each_topic_is_one_channel() {
        let ch = channels();
        let topics: Vec<&str> = ch.iter().map(|c| c.topic).collect();
        assert_eq!(
            topics,
            [
                "/tpgd/finger/0",
                "/tpgd/finger/1",
                "/tpgd/finger/2",
                "/tpgd/rt",
                "/tpgd/status"
            ]
        );
        for c in &ch {
            assert_eq!(ChannelKind::from_topic(c.topic), Some(c.kind));
            let schema: serde_json::Value = serde_json::from_str(&c.schema).unwrap();
            assert_eq!(schema["type"], "object", "{}", c.topic);
        }
        // Every finger has its channel.
        for i in 0..FINGERS {
            assert!(ch.iter().any(|c| c.kind == ChannelKind::Finger(i)));
        }
        assert_eq!(ChannelKind::from_topic("/tpgd/finger/3"), None);
    }

    #[test]
    fn a_finger_message_carries_the_sample_and_reads_back_as_its_record() {
        let s = sample(9);
        let mut enc = Encoder::new();
        let m: FingerMessage = serde_json::from_slice(enc.finger(&s, 1, 4)).unwrap();
        assert_eq!(m, FingerMessage::new(&s, 1, 4));
        assert_eq!((m.cycle, m.finger, m.mode), (9, 1, Mode::Tracking));
        assert_eq!(
            (m.valve_v, m.u_v, m.position_mm),
            (Some(5.2), Some(0.2), Some(30.5))
        );
        assert_eq!((m.skipped_periods, m.lost_samples), (3, 4));
        assert_eq!(m.wake_latency_us, 12.5);
        let unknown: FingerMessage = serde_json::from_slice(enc.finger(&s, 0, 0)).unwrap();
        assert_eq!((unknown.reference_mm, unknown.position_mm), (None, None));
        let text = std::str::from_utf8(enc.finger(&s, 2, 0))
            .unwrap()
            .to_owned();
        assert!(text.contains("\"fault\":\"stale_feedback\""), "{text}");
        // The record is the CSV's row of the same sample.
        let mut want = super::super::recorder::sample_records(&s)[1];
        want.lost_samples = 4.0;
        assert_eq!(m.record(), want);
    }

    #[test]
    fn the_encoder_reuses_its_buffer() {
        let mut enc = Encoder::new();
        let s = sample(1);
        let _ = enc.finger(&s, 0, 0);
        let cap = enc.buf.capacity();
        let ptr = enc.buf.as_ptr();
        for c in 0..100 {
            let _ = enc.finger(&sample(c), (c % 3) as usize, 0);
        }
        assert_eq!((enc.buf.capacity(), enc.buf.as_ptr()), (cap, ptr));
    }
}
