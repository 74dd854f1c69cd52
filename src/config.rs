//! The daemon's configuration: the TOML schema, validation into a [`CheckedConfig`], and the
//! [`diff`] that tells a reload what can change live.
//!
//! # Sections
//! | table         | type                               | what                                          |
//! |---------------|------------------------------------|-----------------------------------------------|
//! | `[rt]`        | [`RtConfig`]                       | priority, CPU, period, memory locking, ...    |
//! | `[engine]`    | [`EngineConfig`]                   | command budget per cycle, shutdown, link-up   |
//! | `[link]`      | [`LinkSection`]                    | `kind = "serial"`, `"can"` or `"sim"`         |
//! | `[api]`       | [`ApiConfig`]                      | socket, clients, timeouts, e-stop slots       |
//! | `[telemetry]` | [`TelemetryConfig`]                | queue sizes, decimation, drain period, records|
//! | `[reload]`    | [`ReloadConfig`]                   | watch the file for changes                    |
//! | `[metrics]`   | [`MetricsConfig`]                  | the optional Prometheus endpoint              |
//! | `[gripper]`   | [`GripperConfig`]                  | grip / release positions, homing at start     |
//! | `[motion]`    | [`MotionConfig`]                   | what a trajectory may ask of the cylinder     |
//! | `[[finger]]`  | [`FingerConfig`] × 3               | calibration, controller, limits, safe output  |
//! | `[sim]`       | [`McuConfig`]                      | the built-in simulated gripper (`--sim`)      |
//!
//! `config/tpgd.toml` documents every key (unit, default, range) and is embedded
//! ([`DEFAULT_CONFIG_TOML`]): `tpgd --sim` runs it with no file at all.
//!
//! # Validation
//! Parsing rejects unknown keys and wrong types (toml's message quotes the line and the key);
//! [`Config::check`] then checks every range and the cross-section rules, and the error names
//! the key path (`finger[1].controller.fopid.lambda = 9 is not allowed: expected ...`). A file
//! that fails is rejected whole.
//!
//! # What a reload may change ([`diff`])
//! - `finger[i].controller.*` → the finger's controller is rebuilt and swapped, bumpless or with
//!   a clean restart as [`ChangeKind`] says (`ControllerParams::change_kind`, the rule the swap
//!   itself applies): a bumpless retune unless `kind`, `fopid.lambda`, `fopid.mu` or
//!   `fopid.method` changed, which restarts that controller (a new history of the new
//!   length/orders);
//! - `[gripper]`, `[motion]`, `[reload]`, `telemetry.drain_period_ms`, `telemetry.status_period_ms`,
//!   `telemetry.record_dir` → applied by the service without touching the RT thread;
//! - everything else (rt, engine, link, api, queue sizes, a finger's calibration, limits, valve
//!   sign or safe output, the simulator) → "needs restart": reported, not applied, while the rest
//!   still applies.

/// Config fragments proposed by tools (`tpg-sim tune --plant`, `tpgctl commission`), merged
/// into a configuration file.
pub mod fragment;
/// The command-line overrides (`--sim`, `--socket`, `--rt-priority`, `--rt-cpu`).
pub mod overrides;

pub use overrides::Overrides;

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use crate::control::ChangeKind;
use crate::control::ControllerParams;
use crate::finger::{FingerConfig, FingerError};
use crate::link::{CanConfig, LinkConfig, SerialConfig};
use crate::protocol::{FingerId, FINGERS};
use crate::rt::channels::Capacities;
use crate::rt::RtConfig;
use crate::sim::mcu::{McuConfig, McuConfigError};
use crate::sim::SimError;

/// The documented default configuration, embedded in the binary.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../config/tpgd.toml");

/// Where a configuration came from, for messages.
pub const EMBEDDED_ORIGIN: &str = "<embedded config/tpgd.toml>";

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// RT thread and process set-up.
    #[serde(default)]
    pub rt: RtConfig,
    /// The engine's own knobs.
    #[serde(default)]
    pub engine: EngineConfig,
    /// The transport to the MCU.
    #[serde(default)]
    pub link: LinkSection,
    /// The operator socket.
    #[serde(default)]
    pub api: ApiConfig,
    /// Queues between the RT thread and the service, and recordings.
    #[serde(default)]
    pub telemetry: TelemetryConfig,
    /// Live reload.
    #[serde(default)]
    pub reload: ReloadConfig,
    /// The optional Prometheus endpoint (off by default).
    #[serde(default)]
    pub metrics: MetricsConfig,
    /// Grip and release positions.
    #[serde(default)]
    pub gripper: GripperConfig,
    /// Limits every operator trajectory is checked against before it is acknowledged.
    #[serde(default)]
    pub motion: MotionConfig,
    /// Exactly three `[[finger]]` tables, finger 0, 1, 2 in wire order.
    pub finger: Vec<FingerConfig>,
    /// The built-in simulated gripper (the MCU emulator), used with `link.kind = "sim"` or
    /// `tpgd --sim`.
    #[serde(default)]
    pub sim: McuConfig,
}

/// `[engine]`: how the RT loop treats commands, the MCU and shutdown.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EngineConfig {
    /// Requests taken from the command queue per cycle at most, 1–64. Default 8: a burst of
    /// operator requests cannot lengthen one cycle by more than 8 small swaps (each retune is a
    /// pointer swap plus `transfer_state_from`, a few µs with GL memory 1000); the rest wait a
    /// cycle.
    pub max_commands_per_cycle: usize,
    /// Cycles the safe outputs are sent on shutdown (SIGTERM) before the loop exits, 1–50.
    /// Default 3: one command frame suffices on a healthy link, three ride out a dropped frame;
    /// 3 ms is well inside the 100 ms shutdown budget.
    pub shutdown_cycles: u32,
    /// How long start-up waits for the MCU's first McuStatus (link-up: protocol version and
    /// failsafe check, docs/protocol.md §5), ms, 10–60 000. Default 2000 (the MCU sends one at
    /// boot and at 10 Hz).
    pub link_up_timeout_ms: u32,
    /// McuStatus fault bits that fault every finger with `McuFault`, as a bit mask of
    /// `McuFaults`. Default 0x09 = FAILSAFE (0x01: the MCU centred the valves because our
    /// commands stopped reaching it) | VALVE_SUPPLY (0x08: the valves have no power). ESTOP
    /// (0x02) always e-stops the fingers; RX_ERRORS and WATCHDOG_RESET are only logged.
    pub mcu_fault_mask: u8,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            max_commands_per_cycle: 8,
            shutdown_cycles: 3,
            link_up_timeout_ms: 2000,
            mcu_fault_mask: 0x09,
        }
    }
}

/// `[link]`: the hardware transports of `link::LinkConfig`, or the built-in simulator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum LinkSection {
    /// USB-serial or UART (`link::SerialConfig`).
    Serial(SerialConfig),
    /// SocketCAN (`link::CanConfig`).
    Can(CanConfig),
    /// The MCU emulator in-process over a `link::memory` pair (`[sim]` configures it).
    Sim(SimLinkConfig),
}

impl Default for LinkSection {
    fn default() -> Self {
        LinkSection::Serial(SerialConfig::default())
    }
}

impl LinkSection {
    /// The hardware link configuration, or `None` for the simulator.
    pub fn hardware(&self) -> Option<LinkConfig> {
        match self {
            LinkSection::Serial(c) => Some(LinkConfig::Serial(c.clone())),
            LinkSection::Can(c) => Some(LinkConfig::Can(c.clone())),
            LinkSection::Sim(_) => None,
        }
    }

    /// Short name.
    pub fn kind(&self) -> &'static str {
        match self {
            LinkSection::Serial(_) => "serial",
            LinkSection::Can(_) => "can",
            LinkSection::Sim(_) => "sim",
        }
    }
}

/// Which encoding the simulator's memory link carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SimWire {
    /// Serial packets (COBS + CRC), as over USB.
    #[default]
    Serial,
    /// CAN frames at `protocol::can::DEFAULT_BASE_ID`.
    Can,
}

/// `[link]` with `kind = "sim"`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimLinkConfig {
    /// Encoding on the in-memory wire. Default serial (the real encoders and decoders run).
    pub wire: SimWire,
    /// Datagrams buffered per direction, 8–4096. Default 64 (one tick needs 1 serial datagram or
    /// 3–4 CAN frames; 64 rides out a stalled emulator thread for over 10 ticks).
    pub capacity: usize,
}

impl Default for SimLinkConfig {
    fn default() -> Self {
        Self {
            wire: SimWire::Serial,
            capacity: 64,
        }
    }
}

/// `[api]`: the operator socket (served by `service::api`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApiConfig {
    /// Unix socket path (absolute). Default `/run/tpgd/tpgd.sock` (the unit's
    /// RuntimeDirectory=tpgd). `tpgd --socket PATH` overrides it (the instance unit does).
    pub socket: PathBuf,
    /// File mode of the socket, octal in TOML (`0o660`), 0o600–0o777 with owner read/write.
    /// Default 0o660: owner and group (the operators' group) may connect, nobody else. Set
    /// explicitly after bind because the unit's UMask=0027 would leave 0o640.
    pub mode: u32,
    /// Clients served at once, 1–1024. Default 16.
    pub max_clients: usize,
    /// Connections accepted beyond `max_clients` that are served exactly one `estop` request
    /// (anything else is answered `busy`), 1–64. Default 4: e-stop gets through while every
    /// ordinary slot is held (docs/api.md "E-stop always gets through").
    pub estop_slots: usize,
    /// A connection with no request waiting or running that sends nothing for this long is
    /// closed, ms, 100–86 400 000. Default 30 000: a forgotten `socat` or a crashed script gives
    /// its slot back within half a minute.
    pub idle_timeout_ms: u64,
    /// A request line must be complete this long after its first byte, a reply must be taken by
    /// the client within it, and a connection in an e-stop slot must send its request within it,
    /// ms, 100–600 000. Default 5000. A client too slow for it is disconnected.
    pub request_timeout_ms: u64,
    /// A request (other than `estop`, which always runs) that waited longer than this from its
    /// arrival until its turn is answered `expired` and not executed, ms, 10–60 000. Default 500:
    /// a flood of pipelined moves cannot keep the gripper moving after the client stopped.
    pub max_command_age_ms: u64,
}

impl Default for ApiConfig {
    fn default() -> Self {
        Self {
            socket: PathBuf::from("/run/tpgd/tpgd.sock"),
            mode: 0o660,
            max_clients: 16,
            estop_slots: 4,
            idle_timeout_ms: 30_000,
            request_timeout_ms: 5000,
            max_command_age_ms: 500,
        }
    }
}

/// `[motion]`: what an operator's trajectory may ask of a finger (on top of each finger's soft
/// limits, `finger[i].limits.soft_min_mm` / `soft_max_mm`). Checked before a request is
/// acknowledged; a request over a limit is refused naming the field and the key.
///
/// The defaults come from the simulated rig of docs/physics.md (MPYE-5 valve with an 80 Hz spool
/// bandwidth, ø50 × 75 mm cylinder, 1 kg moving mass, peak speeds near 2 m/s at 6 bar).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionConfig {
    /// Highest sine frequency, Hz, in (0, 100]. Default 5: one sixteenth of the valve spool's
    /// 80 Hz bandwidth, so the spool and the chamber pressures can follow; the paper's test
    /// sine is 0.25 Hz.
    pub max_frequency_hz: f64,
    /// Highest reference speed (a ramp's |Δ|/duration, a sine's 2π·f·amplitude), mm/s, in
    /// (0, 5000]. Default 500: a quarter of the ~2 m/s this valve can drive the piston at, so
    /// the controller keeps authority to correct the error.
    pub max_speed_mm_s: f64,
    /// Highest reference acceleration (a sine's (2π·f)²·amplitude), mm/s², in (0, 1 000 000].
    /// Default 10 000 (about 1 g): a hundredth of what the cap side's 1178 N at 6 bar could give
    /// the 1 kg moving mass, so the chamber pressures have time to build up; it is what limits a
    /// sine's amplitude above 3.2 Hz, the speed limit below.
    pub max_acceleration_mm_s2: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            max_frequency_hz: 5.0,
            max_speed_mm_s: 500.0,
            max_acceleration_mm_s2: 10_000.0,
        }
    }
}

impl MotionConfig {
    /// Checks `motion.*`.
    pub fn validate(&self) -> Result<(), Invalid> {
        for (key, v, hi, unit) in [
            (
                "motion.max_frequency_hz",
                self.max_frequency_hz,
                100.0,
                " Hz",
            ),
            (
                "motion.max_speed_mm_s",
                self.max_speed_mm_s,
                5000.0,
                " mm/s",
            ),
            (
                "motion.max_acceleration_mm_s2",
                self.max_acceleration_mm_s2,
                1_000_000.0,
                " mm/s²",
            ),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= hi) {
                return Err(Invalid::new(key, v, format!("a value in (0, {hi}]{unit}")));
            }
        }
        Ok(())
    }
}

/// `[telemetry]`: the queues between the RT thread and the service, and recordings.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryConfig {
    /// Requests queued towards the engine, 1–4096. Default 64.
    pub command_capacity: usize,
    /// Samples queued towards the service, 16–1 048 576. Default 4096: 4 s at 1 kHz, 400 drain
    /// periods of 10 ms; 1.3 MB of locked memory.
    pub sample_capacity: usize,
    /// Events queued towards the service, 16–65 536. Default 1024.
    pub event_capacity: usize,
    /// Hand-backs (replaced controllers and references, stats copies) queued towards the
    /// service, at least 3 × `engine.max_commands_per_cycle` + 1 (a cycle's worst case, so
    /// nothing is ever freed on the RT thread), at most 65 536. Default 64.
    pub handback_capacity: usize,
    /// Publish a sample every N cycles, 1–1000. Default 1 (every cycle: the recorder writes
    /// per-cycle samples).
    pub sample_decimation: u32,
    /// How often the service drains the queues, ms, 1–1000. Default 10. The sample queue must
    /// hold at least 4 drain periods of samples.
    pub drain_period_ms: u32,
    /// How often the service sends systemd STATUS= and refreshes status displays, ms,
    /// 100–60 000. Default 1000.
    pub status_period_ms: u32,
    /// Directory where every `record` request is written as it runs (absolute; created if
    /// missing, not its parents), or empty for none (the client's copy only). Default
    /// `/var/lib/tpgd/records` (under the unit's StateDirectory=tpgd).
    pub record_dir: PathBuf,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            command_capacity: 64,
            sample_capacity: 4096,
            event_capacity: 1024,
            handback_capacity: 64,
            sample_decimation: 1,
            drain_period_ms: 10,
            status_period_ms: 1000,
            record_dir: PathBuf::from("/var/lib/tpgd/records"),
        }
    }
}

/// `[metrics]`: the optional Prometheus endpoint (`service::metrics`, docs/operating.md
/// "Metrics"). Every key needs a restart.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsConfig {
    /// Serve `GET /metrics`. Default false.
    pub enabled: bool,
    /// Address and TCP port, `IP:PORT` (IPv6 as `[::1]:9464`). Default `127.0.0.1:9464`. Port 0
    /// takes a free port (the log names it).
    pub listen: String,
    /// Allow a `listen` address other than loopback. Default false: the endpoint shows the
    /// gripper's state to whoever can reach it, so exposing it is an explicit choice.
    pub allow_remote: bool,
    /// The wake-latency and execution-time histograms are copied from the RT thread at most
    /// this often, ms, 100–60 000. Default 1000: scrapes in between get the last copy, so a
    /// scraper polling fast costs the RT thread nothing more.
    pub stats_interval_ms: u32,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            listen: "127.0.0.1:9464".into(),
            allow_remote: false,
            stats_interval_ms: 1000,
        }
    }
}

impl MetricsConfig {
    /// The parsed `listen` address (checked by [`MetricsConfig::validate`]).
    pub fn listen_addr(&self) -> Result<std::net::SocketAddr, Invalid> {
        self.listen.trim().parse().map_err(|_| {
            Invalid::new(
                "metrics.listen",
                format!("{:?}", self.listen),
                "an IP address and port, e.g. \"127.0.0.1:9464\" or \"[::1]:9464\"",
            )
        })
    }

    /// Checks `metrics.*` (also when disabled: a bad value is a mistake either way).
    pub fn validate(&self) -> Result<(), Invalid> {
        let addr = self.listen_addr()?;
        if !addr.ip().is_loopback() && !self.allow_remote {
            return Err(Invalid::new(
                "metrics.listen",
                format!("{:?}", self.listen),
                "a loopback address (127.0.0.1 or [::1]) unless metrics.allow_remote = true",
            ));
        }
        range(
            "metrics.stats_interval_ms",
            self.stats_interval_ms,
            100,
            60_000,
            " ms",
        )
    }
}

/// `[reload]`: live reload (SIGHUP always reloads).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReloadConfig {
    /// Also reload when the config file changes on disk. Default false (reload on SIGHUP /
    /// `systemctl reload` only: an editor's half-written save never retunes the gripper).
    pub watch_file: bool,
    /// Quiet time after the last file event before reloading, ms, 10–10 000. Default 250.
    pub debounce_ms: u32,
}

impl Default for ReloadConfig {
    fn default() -> Self {
        Self {
            watch_file: false,
            debounce_ms: 250,
        }
    }
}

/// `[gripper]`: the positions `grip` and `release` move the fingers to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GripperConfig {
    /// Stroke per finger when gripping, mm, inside each finger's soft limits. Default 45 mm
    /// (mid-stroke and beyond: the fingers close on an object there).
    pub grip_mm: [f64; FINGERS],
    /// Stroke per finger when released, mm, inside each finger's soft limits. Default 5 mm (open,
    /// clear of the cap-side end stop).
    pub release_mm: [f64; FINGERS],
    /// Home every finger once at start-up, once link-up is done and every finger has fed back
    /// (`[finger.homing]`). Default `false`: homing moves the fingers, and start-up must not move
    /// a finger unless the configuration says so; a rig with `homing.required = true` usually
    /// sets it. Read at start-up only (a reload does not home).
    pub home_on_start: bool,
}

impl Default for GripperConfig {
    fn default() -> Self {
        Self {
            grip_mm: [45.0; FINGERS],
            release_mm: [5.0; FINGERS],
            home_on_start: false,
        }
    }
}

/// A configuration that was rejected.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read the configuration: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The path is not a regular file (a FIFO, a device, a directory, a socket): tpgd reads
    /// only regular files, so a FIFO cannot block it and `/dev/zero` cannot fill its memory.
    #[error("{path}: cannot read the configuration: it is {kind}, not a regular file")]
    NotRegular {
        /// The file.
        path: PathBuf,
        /// What it is ("a FIFO", "a character device", ...).
        kind: &'static str,
    },
    /// The file is larger than [`MAX_CONFIG_BYTES`].
    #[error(
        "{path}: cannot read the configuration: larger than the {limit} byte limit for a \
         configuration file"
    )]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// [`MAX_CONFIG_BYTES`].
        limit: u64,
    },
    /// Not valid TOML, an unknown key or a wrong type (toml's message quotes the line).
    #[error("{origin}: {message}")]
    Parse {
        /// Where the text came from.
        origin: String,
        /// toml's message, with line, column and key.
        message: String,
    },
    /// A value out of range or a broken cross-section rule.
    #[error("{origin}: {invalid}")]
    Invalid {
        /// Where the text came from.
        origin: String,
        /// Which key and why.
        invalid: Invalid,
    },
}

impl ConfigError {
    /// The offending key path, for validation errors.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { invalid, .. } => Some(&invalid.key),
            _ => None,
        }
    }
}

/// One rejected key: its full path, the value found and what is allowed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Invalid {
    /// Full key path, e.g. `finger[1].controller.fopid.lambda`.
    pub key: String,
    /// The value found (empty for structural errors).
    pub value: String,
    /// What is allowed.
    pub allowed: String,
}

impl fmt::Display for Invalid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.value.is_empty() {
            write!(f, "{}: {}", self.key, self.allowed)
        } else {
            write!(
                f,
                "{} = {} is not allowed: expected {}",
                self.key, self.value, self.allowed
            )
        }
    }
}

impl Invalid {
    fn new(key: impl Into<String>, value: impl fmt::Display, allowed: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            value: value.to_string(),
            allowed: allowed.into(),
        }
    }
}

fn range<T: PartialOrd + fmt::Display + Copy>(
    key: &str,
    v: T,
    lo: T,
    hi: T,
    unit: &str,
) -> Result<(), Invalid> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(Invalid::new(key, v, format!("{lo}..={hi}{unit}")))
    }
}

impl EngineConfig {
    /// Checks every key (`engine.*`).
    pub fn validate(&self) -> Result<(), Invalid> {
        range(
            "engine.max_commands_per_cycle",
            self.max_commands_per_cycle,
            1,
            64,
            "",
        )?;
        range("engine.shutdown_cycles", self.shutdown_cycles, 1, 50, "")?;
        range(
            "engine.link_up_timeout_ms",
            self.link_up_timeout_ms,
            10,
            60_000,
            " ms",
        )?;
        let known = crate::protocol::McuFaults::KNOWN.bits();
        if self.mcu_fault_mask & !known != 0 {
            return Err(Invalid::new(
                "engine.mcu_fault_mask",
                format!("{:#04x}", self.mcu_fault_mask),
                format!("a mask of the MCU status fault bits {known:#04x} (docs/protocol.md, McuStatus)"),
            ));
        }
        Ok(())
    }
}

impl SimLinkConfig {
    /// Checks `link.*` for the simulator.
    pub fn validate(&self) -> Result<(), Invalid> {
        range("link.capacity", self.capacity, 8, 4096, " datagrams")
    }
}

impl ApiConfig {
    /// Checks `api.*`.
    pub fn validate(&self) -> Result<(), Invalid> {
        if !self.socket.is_absolute() {
            return Err(Invalid::new(
                "api.socket",
                format!("{:?}", self.socket),
                "an absolute path",
            ));
        }
        // sun_path is 108 bytes including the terminating NUL (unix(7)).
        if self.socket.as_os_str().len() > 107 {
            return Err(Invalid::new(
                "api.socket",
                format!("{:?}", self.socket),
                "a path of at most 107 bytes (sun_path)",
            ));
        }
        if self.mode > 0o777 || self.mode & 0o600 != 0o600 {
            return Err(Invalid::new(
                "api.mode",
                format!("{:#o}", self.mode),
                "permission bits 0o600..=0o777 including owner read/write (0o6xx or 0o7xx)",
            ));
        }
        range("api.max_clients", self.max_clients, 1, 1024, "")?;
        range("api.estop_slots", self.estop_slots, 1, 64, "")?;
        range(
            "api.idle_timeout_ms",
            self.idle_timeout_ms,
            100,
            86_400_000,
            " ms",
        )?;
        range(
            "api.request_timeout_ms",
            self.request_timeout_ms,
            100,
            600_000,
            " ms",
        )?;
        range(
            "api.max_command_age_ms",
            self.max_command_age_ms,
            10,
            60_000,
            " ms",
        )
    }
}

impl TelemetryConfig {
    /// Checks `telemetry.*`; `max_commands_per_cycle` and `period_us` are for the cross-checks.
    pub fn validate(&self, max_commands_per_cycle: usize, period_us: u64) -> Result<(), Invalid> {
        range(
            "telemetry.command_capacity",
            self.command_capacity,
            1,
            4096,
            "",
        )?;
        range(
            "telemetry.sample_capacity",
            self.sample_capacity,
            16,
            1 << 20,
            "",
        )?;
        range(
            "telemetry.event_capacity",
            self.event_capacity,
            16,
            65_536,
            "",
        )?;
        let min_hb = 3 * max_commands_per_cycle + 1;
        if !(min_hb..=65_536).contains(&self.handback_capacity) {
            return Err(Invalid::new(
                "telemetry.handback_capacity",
                self.handback_capacity,
                format!(
                    "{min_hb}..=65536 (3 × engine.max_commands_per_cycle + 1: room for what one \
                     cycle's commands can hand back)"
                ),
            ));
        }
        range(
            "telemetry.sample_decimation",
            self.sample_decimation,
            1,
            1000,
            "",
        )?;
        range(
            "telemetry.drain_period_ms",
            self.drain_period_ms,
            1,
            1000,
            " ms",
        )?;
        range(
            "telemetry.status_period_ms",
            self.status_period_ms,
            100,
            60_000,
            " ms",
        )?;
        // Samples produced in four drain periods must fit.
        let per_drain = (u64::from(self.drain_period_ms) * 1000)
            .div_ceil(period_us * u64::from(self.sample_decimation));
        let need = 4 * per_drain;
        if (self.sample_capacity as u64) < need {
            return Err(Invalid::new(
                "telemetry.sample_capacity",
                self.sample_capacity,
                format!(
                    "at least {need}: four drain periods of {} ms at one sample per {} µs",
                    self.drain_period_ms,
                    period_us * u64::from(self.sample_decimation)
                ),
            ));
        }
        if !self.record_dir.as_os_str().is_empty() && !self.record_dir.is_absolute() {
            return Err(Invalid::new(
                "telemetry.record_dir",
                format!("{:?}", self.record_dir),
                "an absolute path, or \"\" for no copy on the daemon's side",
            ));
        }
        Ok(())
    }

    /// The queue sizes.
    pub fn capacities(&self) -> Capacities {
        Capacities {
            commands: self.command_capacity,
            samples: self.sample_capacity,
            events: self.event_capacity,
            handback: self.handback_capacity,
        }
    }
}

impl ReloadConfig {
    /// Checks `reload.*`.
    pub fn validate(&self) -> Result<(), Invalid> {
        range("reload.debounce_ms", self.debounce_ms, 10, 10_000, " ms")
    }
}

fn finger_invalid(i: usize, e: FingerError) -> Invalid {
    match e {
        FingerError::Param(p) => Invalid {
            key: format!("finger[{i}].{}", p.path),
            value: p.value,
            allowed: p.allowed,
        },
        FingerError::Calibration(c) => match c {
            crate::calibration::CalibrationError::OutOfRange {
                path,
                value,
                allowed,
            } => Invalid::new(format!("finger[{i}].calibration.{path}"), value, allowed),
            crate::calibration::CalibrationError::Invalid { path, reason } => Invalid {
                key: format!("finger[{i}].calibration.{path}"),
                value: String::new(),
                allowed: reason,
            },
        },
    }
}

fn sim_invalid(e: McuConfigError) -> Invalid {
    match e {
        McuConfigError::OutOfRange {
            key,
            value,
            allowed,
        } => Invalid {
            key: format!("sim.{key}"),
            value,
            allowed,
        },
        McuConfigError::Sim(SimError::OutOfRange {
            path,
            value,
            allowed,
        }) => Invalid::new(format!("sim.{path}"), value, allowed),
        McuConfigError::Sim(SimError::Invalid { path, reason }) => Invalid {
            key: format!("sim.{path}"),
            value: String::new(),
            allowed: reason,
        },
        McuConfigError::Sim(other) => Invalid {
            key: "sim".into(),
            value: String::new(),
            allowed: other.to_string(),
        },
        McuConfigError::Calibration { finger, source } => {
            let (path, value, allowed) = match source {
                crate::calibration::CalibrationError::OutOfRange {
                    path,
                    value,
                    allowed,
                } => (path, value.to_string(), allowed.to_string()),
                crate::calibration::CalibrationError::Invalid { path, reason } => {
                    (path, String::new(), reason)
                }
            };
            Invalid {
                key: format!("sim.fingers[{finger}].calibration.{path}"),
                value,
                allowed,
            }
        }
    }
}

impl Config {
    /// Parses TOML text; `origin` names it in messages (a path, or [`EMBEDDED_ORIGIN`]).
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })
    }

    /// The embedded default, parsed (not yet checked).
    pub fn embedded() -> Result<Self, ConfigError> {
        Self::parse(DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN)
    }

    /// Parses TOML text and also returns it as a [`toml::Table`]: the keys the file writes out
    /// (see [`CheckedConfig::file`] and [`vanished_keys`]).
    pub fn parse_with_table(text: &str, origin: &str) -> Result<(Self, toml::Table), ConfigError> {
        let config = Self::parse(text, origin)?;
        let table = text
            .parse::<toml::Table>()
            .map_err(|e| ConfigError::Parse {
                origin: origin.to_string(),
                message: e.to_string().trim_end().to_string(),
            })?;
        Ok((config, table))
    }

    /// Reads ([`read_text`]) and parses a file.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        Ok(Self::read_with_table(path)?.0)
    }

    /// Reads ([`read_text`]) and parses a file, with its table ([`Config::parse_with_table`]).
    pub fn read_with_table(path: &Path) -> Result<(Self, toml::Table), ConfigError> {
        let text = read_text(path)?;
        Self::parse_with_table(&text, &path.display().to_string())
    }

    /// The control period, s.
    pub fn period_s(&self) -> f64 {
        self.rt.period_us as f64 * 1e-6
    }

    /// Checks every key and the cross-section rules; the first problem is returned with its key
    /// path.
    pub fn validate(&self) -> Result<(), Invalid> {
        self.rt.validate().map_err(|e| Invalid {
            key: e.key.to_string(),
            value: e.value,
            allowed: e.allowed.to_string(),
        })?;
        self.engine.validate()?;
        match &self.link {
            LinkSection::Sim(s) => s.validate()?,
            other => {
                if let Some(hw) = other.hardware() {
                    hw.validate().map_err(|e| Invalid {
                        key: e.key.to_string(),
                        value: e.value,
                        allowed: e.reason,
                    })?;
                }
            }
        }
        self.api.validate()?;
        self.telemetry
            .validate(self.engine.max_commands_per_cycle, self.rt.period_us)?;
        self.reload.validate()?;
        self.metrics.validate()?;
        self.motion.validate()?;
        if self.finger.len() != FINGERS {
            return Err(Invalid {
                key: "finger".into(),
                value: String::new(),
                allowed: format!(
                    "exactly {FINGERS} [[finger]] tables (fingers 0, 1, 2 in wire order), found {}",
                    self.finger.len()
                ),
            });
        }
        let period_s = self.period_s();
        for (i, f) in self.finger.iter().enumerate() {
            f.validate(period_s).map_err(|e| finger_invalid(i, e))?;
        }
        for (i, f) in self.finger.iter().enumerate() {
            let l = &f.limits;
            for (name, v) in [
                ("grip_mm", self.gripper.grip_mm[i]),
                ("release_mm", self.gripper.release_mm[i]),
            ] {
                if !(v.is_finite() && v >= l.soft_min_mm && v <= l.soft_max_mm) {
                    return Err(Invalid::new(
                        format!("gripper.{name}[{i}]"),
                        v,
                        format!(
                            "a stroke inside finger[{i}]'s soft limits [{}, {}] mm",
                            l.soft_min_mm, l.soft_max_mm
                        ),
                    ));
                }
            }
        }
        if let LinkSection::Sim(_) = self.link {
            self.validate_sim()?;
        }
        Ok(())
    }

    /// The `[sim]` checks, including that the emulator ticks at the loop's period (lockstep: one
    /// physics tick per command).
    fn validate_sim(&self) -> Result<(), Invalid> {
        for (i, f) in self.sim.fingers.iter().enumerate() {
            if let Err(e) = f.plant.validate() {
                let mut inv = sim_invalid(McuConfigError::Sim(
                    e.prefixed(&format!("fingers[{i}].plant")),
                ));
                if inv.key == "sim" {
                    // SimError::Unstable: too few RK4 sub-steps.
                    inv.key = format!("sim.fingers[{i}].plant.substeps");
                }
                return Err(inv);
            }
        }
        self.sim.validate().map_err(sim_invalid)?;
        let period_s = self.period_s();
        for (i, f) in self.sim.fingers.iter().enumerate() {
            if (f.plant.period_s - period_s).abs() > 1e-12 {
                return Err(Invalid::new(
                    format!("sim.fingers[{i}].plant.period_s"),
                    f.plant.period_s,
                    format!(
                        "rt.period_us × 1e-6 = {period_s} s (the emulator advances one tick per \
                         command)"
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Validates into a [`CheckedConfig`]; `origin` names the source in the error.
    pub fn check(self, origin: &str) -> Result<CheckedConfig, ConfigError> {
        match self.validate() {
            Ok(()) => Ok(CheckedConfig {
                config: self,
                origin: origin.to_string(),
                file: None,
            }),
            Err(invalid) => Err(ConfigError::Invalid {
                origin: origin.to_string(),
                invalid,
            }),
        }
    }

    /// Parses and checks text.
    pub fn load_str(text: &str, origin: &str) -> Result<CheckedConfig, ConfigError> {
        let (config, table) = Self::parse_with_table(text, origin)?;
        Ok(config.check(origin)?.with_file(table))
    }

    /// Reads, parses and checks a file.
    pub fn load(path: &Path) -> Result<CheckedConfig, ConfigError> {
        let (config, table) = Self::read_with_table(path)?;
        Ok(config.check(&path.display().to_string())?.with_file(table))
    }
}

/// The largest configuration file tpgd reads, bytes: 1 MiB, some forty times the documented
/// default (`config/tpgd.toml`, every key written out with its comment).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

fn file_kind(t: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a file"
    }
}

/// Reads a configuration file's text, refusing what is not a regular file and more than
/// [`MAX_CONFIG_BYTES`]. Opened with `O_NONBLOCK` and checked with `fstat` on the open file
/// (not the path, which may change in between): opening a FIFO does not wait for a writer,
/// and nothing but a regular file is ever read.
pub fn read_text(path: &Path) -> Result<String, ConfigError> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let read_err = |source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(path)
        .map_err(read_err)?;
    let meta = file.metadata().map_err(read_err)?;
    if !meta.file_type().is_file() {
        return Err(ConfigError::NotRegular {
            path: path.to_path_buf(),
            kind: file_kind(meta.file_type()),
        });
    }
    let too_large = || ConfigError::TooLarge {
        path: path.to_path_buf(),
        limit: MAX_CONFIG_BYTES,
    };
    if meta.len() > MAX_CONFIG_BYTES {
        return Err(too_large());
    }
    // The size may grow while we read: never take more than the limit.
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(MAX_CONFIG_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(read_err)?;
    if bytes.len() as u64 > MAX_CONFIG_BYTES {
        return Err(too_large());
    }
    String::from_utf8(bytes).map_err(|e| {
        read_err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("not UTF-8 text (byte {})", e.utf8_error().valid_up_to()),
        ))
    })
}

/// Every key a parsed file writes out, as full paths in the schema's language:
/// `rt.period_us`, `finger[2].controller.fopid.kp`, `gripper.grip_mm` (an array of values is
/// one key; an array of tables is indexed). Tables count only through their keys.
pub fn key_paths(table: &toml::Table) -> std::collections::BTreeSet<String> {
    let mut out = std::collections::BTreeSet::new();
    for (k, v) in table {
        leaf_paths(k, v, &mut out);
    }
    out
}

/// The leaf key paths of `v` found at `path` (see [`key_paths`]).
fn leaf_paths(path: &str, v: &toml::Value, out: &mut std::collections::BTreeSet<String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, sub) in t {
                leaf_paths(&format!("{path}.{k}"), sub, out);
            }
        }
        toml::Value::Array(items)
            if !items.is_empty() && items.iter().all(toml::Value::is_table) =>
        {
            for (i, item) in items.iter().enumerate() {
                leaf_paths(&format!("{path}[{i}]"), item, out);
            }
        }
        _ => {
            out.insert(path.to_string());
        }
    }
}

/// The keys `old` writes out that `new` does not (full paths, sorted). A reload refuses a file
/// that drops keys: an absent key takes its built-in default, so a half-written file (cut after
/// a `[[finger]]` header) would silently reset a finger.
///
/// A key is not counted as dropped where the new file chose another variant of a
/// discriminated value, which brings its own keys: a table whose `kind` changed (`[link]`
/// serial → can), a table whose keys were all replaced by others (`method` `gl = {...}` →
/// `oustaloup = {...}`), or a table given as a plain value now (`anti_windup = "conditional"`
/// instead of `{ back_calculation = {...} }`). A cut file never does any of these.
pub fn vanished_keys(old: &toml::Table, new: &toml::Table) -> Vec<String> {
    fn join(prefix: &str, k: &str) -> String {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    }
    fn all_under(path: &str, v: &toml::Value, out: &mut Vec<String>) {
        let mut leaves = std::collections::BTreeSet::new();
        leaf_paths(path, v, &mut leaves);
        out.extend(leaves);
    }
    fn another_variant(o: &toml::Table, n: &toml::Table) -> bool {
        let kind_changed = matches!((o.get("kind"), n.get("kind")), (Some(a), Some(b)) if a != b);
        let replaced = !o.is_empty() && !n.is_empty() && o.keys().all(|k| !n.contains_key(k));
        kind_changed || replaced
    }
    fn is_table_array(v: &toml::Value) -> bool {
        matches!(v, toml::Value::Array(a) if !a.is_empty() && a.iter().all(toml::Value::is_table))
    }
    fn walk(prefix: &str, old: &toml::Table, new: &toml::Table, out: &mut Vec<String>) {
        use toml::Value;
        for (k, o) in old {
            let path = join(prefix, k);
            match (o, new.get(k)) {
                (_, None) => all_under(&path, o, out),
                (Value::Table(ot), Some(Value::Table(nt))) if !another_variant(ot, nt) => {
                    walk(&path, ot, nt, out)
                }
                (Value::Array(oa), Some(Value::Array(na))) if is_table_array(o) => {
                    for (i, item) in oa.iter().enumerate() {
                        let p = format!("{path}[{i}]");
                        match (item, na.get(i)) {
                            (Value::Table(ot), Some(Value::Table(nt))) => walk(&p, ot, nt, out),
                            (_, None) => all_under(&p, item, out),
                            _ => {}
                        }
                    }
                }
                // Present with another shape: an explicit value.
                _ => {}
            }
        }
    }
    let mut out = Vec::new();
    walk("", old, new, &mut out);
    out.sort();
    out
}

/// A configuration that passed [`Config::validate`]. Read it through `Deref`; change it only
/// by building a new `Config` and checking it again.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedConfig {
    config: Config,
    origin: String,
    /// The file as parsed (its key set), when the configuration came from text.
    file: Option<std::sync::Arc<toml::Table>>,
}

impl std::ops::Deref for CheckedConfig {
    type Target = Config;
    fn deref(&self) -> &Config {
        &self.config
    }
}

impl CheckedConfig {
    /// The embedded default, checked.
    pub fn embedded() -> Result<Self, ConfigError> {
        Config::load_str(DEFAULT_CONFIG_TOML, EMBEDDED_ORIGIN)
    }

    /// The same configuration, remembering `table` as the file it came from.
    pub fn with_file(mut self, table: toml::Table) -> Self {
        self.file = Some(std::sync::Arc::new(table));
        self
    }

    /// The file this configuration was loaded from, as parsed: a reload compares its keys with
    /// the new file's ([`vanished_keys`]). `None` when it was built in code.
    pub fn file(&self) -> Option<&toml::Table> {
        self.file.as_deref()
    }

    /// Where it came from.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// The inner configuration (e.g. to modify and re-check).
    pub fn into_inner(self) -> Config {
        self.config
    }

    /// Finger `i`'s configuration (there are always three).
    pub fn finger(&self, id: FingerId) -> &FingerConfig {
        &self.config.finger[id.index()]
    }
}

/// What changed between two configurations, and what a reload can do about it.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct ConfigDiff {
    /// Per finger.
    pub fingers: [FingerDiff; FINGERS],
    /// Changed keys that only take effect after a restart (link, period, priority, CPU, ...).
    pub needs_restart: Vec<String>,
    /// Changed keys the service applies itself (gripper, reload, some telemetry keys).
    pub service: Vec<String>,
}

/// One finger's part of a [`ConfigDiff`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct FingerDiff {
    /// What happens to the controller.
    pub controller: ChangeKind,
    /// The changed controller keys (full paths).
    pub controller_keys: Vec<String>,
}

impl Default for FingerDiff {
    fn default() -> Self {
        Self {
            controller: ChangeKind::Unchanged,
            controller_keys: Vec::new(),
        }
    }
}

impl ConfigDiff {
    /// Nothing changed at all.
    pub fn is_empty(&self) -> bool {
        self.needs_restart.is_empty()
            && self.service.is_empty()
            && self
                .fingers
                .iter()
                .all(|f| f.controller == ChangeKind::Unchanged)
    }

    /// The fingers whose controller must be rebuilt and swapped, with how.
    pub fn retunes(&self) -> impl Iterator<Item = (FingerId, ChangeKind)> + '_ {
        FingerId::ALL
            .into_iter()
            .zip(self.fingers.iter())
            .filter(|(_, f)| f.controller != ChangeKind::Unchanged)
            .map(|(id, f)| (id, f.controller))
    }
}

/// Leaf key paths where two JSON trees differ (`a.b[2].c`); a key present on one side only is
/// reported at its own path.
fn changed_paths(
    prefix: &str,
    a: &serde_json::Value,
    b: &serde_json::Value,
    out: &mut Vec<String>,
) {
    use serde_json::Value;
    let join = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                match (x.get(k), y.get(k)) {
                    (Some(u), Some(v)) => changed_paths(&join(k), u, v, out),
                    _ => out.push(join(k)),
                }
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            for (i, (u, v)) in x.iter().zip(y).enumerate() {
                changed_paths(&format!("{prefix}[{i}]"), u, v, out);
            }
        }
        _ if a != b => out.push(prefix.to_string()),
        _ => {}
    }
}

/// Keys the service applies without the RT thread.
fn is_service_key(key: &str) -> bool {
    key.starts_with("gripper")
        || key.starts_with("motion")
        || key.starts_with("reload")
        || key == "telemetry.drain_period_ms"
        || key == "telemetry.status_period_ms"
        || key == "telemetry.record_dir"
}

/// Compares two configurations (see the module doc for the rules).
pub fn diff(old: &Config, new: &Config) -> ConfigDiff {
    let mut out = ConfigDiff::default();
    let (Ok(a), Ok(b)) = (serde_json::to_value(old), serde_json::to_value(new)) else {
        // Serialising plain config structs cannot fail; if it ever did, claim everything
        // needs a restart rather than applying a half-understood change.
        out.needs_restart.push("<config>".into());
        return out;
    };
    let mut keys = Vec::new();
    changed_paths("", &a, &b, &mut keys);
    for key in keys {
        let finger = (0..FINGERS).find_map(|i| {
            key.strip_prefix(&format!("finger[{i}].controller"))
                .map(|rest| (i, rest.trim_start_matches('.').to_string()))
        });
        match finger {
            Some((i, rest)) if !rest.is_empty() || key.ends_with("controller") => {
                out.fingers[i].controller_keys.push(key);
            }
            _ if is_service_key(&key) => out.service.push(key),
            _ => out.needs_restart.push(key),
        }
    }
    // How, is the control crate's decision (the same one the swap makes), not the keys'.
    for (f, (a, b)) in out
        .fingers
        .iter_mut()
        .zip(old.finger.iter().zip(&new.finger))
    {
        if !f.controller_keys.is_empty() {
            f.controller = ControllerParams::change_kind(&a.controller, &b.controller);
        }
    }
    out
}

impl From<&Config> for tpg_rt::engine::EngineParams {
    /// The engine's parameters from `[rt]`, `[engine]` and `[telemetry]` of a checked config.
    fn from(c: &Config) -> Self {
        Self {
            period_ns: c.rt.period_ns(),
            overrun_limit: c.rt.overrun_limit,
            histogram_max_us: c.rt.histogram_max_us,
            max_commands_per_cycle: c.engine.max_commands_per_cycle,
            shutdown_cycles: c.engine.shutdown_cycles,
            sample_decimation: c.telemetry.sample_decimation,
            mcu_fault_mask: tpg_protocol::McuFaults::from_bits(c.engine.mcu_fault_mask),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn embedded() -> Config {
        Config::embedded().unwrap()
    }

    #[test]
    fn the_embedded_default_loads_and_checks() {
        let c = CheckedConfig::embedded().unwrap();
        assert_eq!(c.finger.len(), 3);
        assert_eq!(c.api.socket, PathBuf::from("/run/tpgd/tpgd.sock"));
        assert_eq!(c.api.mode, 0o660);
        // With the simulator selected the [sim] checks run too.
        let mut s = embedded();
        s.link = LinkSection::Sim(SimLinkConfig::default());
        s.check("x").unwrap();
    }

    #[test]
    fn record_dir_is_absolute_or_empty_for_none() {
        let mut c = embedded();
        c.telemetry.record_dir = PathBuf::new();
        c.clone().check("x").unwrap();
        c.telemetry.record_dir = PathBuf::from("records");
        let e = c.check("x").unwrap_err().to_string();
        assert!(
            e.contains("telemetry.record_dir") && e.contains("an absolute path, or \"\""),
            "{e}"
        );
    }

    #[test]
    fn the_documented_defaults_are_the_built_in_ones() {
        // config/tpgd.toml writes every key out; apart from the tuned parameters (gains, orders,
        // envelope) it must say what the code does when a key is absent.
        let c = embedded();
        assert_eq!(c.rt, RtConfig::default());
        assert_eq!(c.engine, EngineConfig::default());
        assert_eq!(c.link, LinkSection::default());
        assert_eq!(c.api, ApiConfig::default());
        assert_eq!(c.telemetry, TelemetryConfig::default());
        assert_eq!(c.reload, ReloadConfig::default());
        assert_eq!(c.gripper, GripperConfig::default());
        assert_eq!(c.motion, MotionConfig::default());
        assert_eq!(c.sim, McuConfig::default());
        for f in &c.finger {
            let f = f.clone();
            let mut d = FingerConfig::default();
            // The tuned parameters (docs/lab.md: the robust tune of the default controller)
            // are the file's own; everything else must be the code's default.
            d.controller.fopid.kp = f.controller.fopid.kp;
            d.controller.fopid.ki = f.controller.fopid.ki;
            d.controller.fopid.kd = f.controller.fopid.kd;
            d.controller.fopid.lambda = f.controller.fopid.lambda;
            d.controller.fopid.mu = f.controller.fopid.mu;
            d.controller.fopid.derivative_base = f.controller.fopid.derivative_base;
            d.controller.fopid.derivative_restart = f.controller.fopid.derivative_restart;
            d.controller.ac_ppf = f.controller.ac_ppf.clone();
            assert_eq!(f, d);
        }
    }

    #[test]
    fn a_config_round_trips_through_toml() {
        let mut c = embedded();
        c.rt.cpu = Some(1);
        c.link = LinkSection::Sim(SimLinkConfig::default());
        c.finger[1].controller.fopid.method = crate::control::FractionalMethod::oustaloup_default();
        let text = toml::to_string(&c).unwrap();
        assert_eq!(Config::parse(&text, "x").unwrap(), c);
    }

    #[test]
    fn a_missing_finger_is_named() {
        let mut c = embedded();
        c.finger.pop();
        let e = c.check("t").unwrap_err();
        assert_eq!(e.key(), Some("finger"));
        assert!(e.to_string().contains("found 2"), "{e}");
    }

    #[test]
    fn a_bad_lambda_names_the_full_path() {
        let mut c = embedded();
        c.finger[1].controller.fopid.lambda = 9.0;
        let e = c.check("t").unwrap_err();
        assert_eq!(e.key(), Some("finger[1].controller.fopid.lambda"));
        assert!(
            e.to_string()
                .starts_with("t: finger[1].controller.fopid.lambda = 9 is not allowed"),
            "{e}"
        );
    }

    #[test]
    fn section_errors_name_their_keys() {
        type Mutation = Box<dyn Fn(&mut Config)>;
        let cases: Vec<(Mutation, &str)> = vec![
            (Box::new(|c| c.rt.priority = 0), "rt.priority"),
            (
                Box::new(|c| c.engine.max_commands_per_cycle = 0),
                "engine.max_commands_per_cycle",
            ),
            (Box::new(|c| c.api.mode = 0o400), "api.mode"),
            (Box::new(|c| c.api.socket = "rel.sock".into()), "api.socket"),
            (
                Box::new(|c| c.telemetry.handback_capacity = 5),
                "telemetry.handback_capacity",
            ),
            (
                Box::new(|c| c.telemetry.sample_capacity = 16),
                "telemetry.sample_capacity",
            ),
            (Box::new(|c| c.reload.debounce_ms = 1), "reload.debounce_ms"),
            (
                Box::new(|c| c.gripper.grip_mm[2] = 80.0),
                "gripper.grip_mm[2]",
            ),
            (Box::new(|c| c.api.estop_slots = 0), "api.estop_slots"),
            (
                Box::new(|c| c.finger[1].homing.still_ms = 0.0),
                "finger[1].homing.still_ms",
            ),
            (
                // home_mm + backoff_mm = 80 mm, beyond soft_max_mm = 75.
                Box::new(|c| c.finger[2].homing.backoff_mm = 80.0),
                "finger[2].homing.backoff_mm",
            ),
            (
                Box::new(|c| c.api.idle_timeout_ms = 5),
                "api.idle_timeout_ms",
            ),
            (
                Box::new(|c| c.api.request_timeout_ms = 0),
                "api.request_timeout_ms",
            ),
            (
                Box::new(|c| c.api.max_command_age_ms = 60_001),
                "api.max_command_age_ms",
            ),
            (
                Box::new(|c| c.motion.max_frequency_hz = f64::INFINITY),
                "motion.max_frequency_hz",
            ),
            (
                Box::new(|c| c.motion.max_speed_mm_s = 0.0),
                "motion.max_speed_mm_s",
            ),
            (
                Box::new(|c| c.motion.max_acceleration_mm_s2 = -1.0),
                "motion.max_acceleration_mm_s2",
            ),
            (
                Box::new(|c| c.finger[0].calibration.encoder.counts_per_rev = 0),
                "finger[0].calibration.encoder.counts_per_rev",
            ),
            (
                Box::new(|c| c.finger[2].limits.feedback_timeout_ms = 0.1),
                "finger[2].limits.feedback_timeout_ms",
            ),
            (
                Box::new(|c| {
                    c.link = LinkSection::Serial(SerialConfig {
                        baud: 1,
                        ..SerialConfig::default()
                    })
                }),
                "link.baud",
            ),
            (
                Box::new(|c| {
                    c.link = LinkSection::Sim(SimLinkConfig::default());
                    c.sim.failsafe_timeout_ms = 20_000;
                }),
                "sim.failsafe_timeout_ms",
            ),
            (
                Box::new(|c| {
                    c.link = LinkSection::Sim(SimLinkConfig::default());
                    c.rt.period_us = 500;
                }),
                "sim.fingers[0].plant.period_s",
            ),
        ];
        for (mutate, key) in cases {
            let mut c = embedded();
            mutate(&mut c);
            let e = c.check("t").unwrap_err();
            assert_eq!(e.key(), Some(key), "{e}");
        }
    }

    #[test]
    fn unknown_keys_and_types_are_parse_errors_naming_the_key() {
        let text = DEFAULT_CONFIG_TOML.replace("[rt]\n", "[rt]\nprio = 3\n");
        let e = Config::parse(&text, "f.toml").unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }));
        assert!(e.to_string().contains("prio"), "{e}");
        let text = DEFAULT_CONFIG_TOML.replacen("priority = 49", "priority = \"high\"", 1);
        let e = Config::parse(&text, "f.toml").unwrap_err();
        assert!(e.to_string().contains("priority"), "{e}");
    }

    #[test]
    fn motion_limits_apply_live_and_api_timeouts_need_a_restart() {
        let old = embedded();
        let mut new = old.clone();
        new.motion.max_speed_mm_s = 250.0;
        new.api.max_command_age_ms = 1000;
        let d = diff(&old, &new);
        assert_eq!(d.service, vec!["motion.max_speed_mm_s".to_string()]);
        assert_eq!(d.needs_restart, vec!["api.max_command_age_ms".to_string()]);
    }

    #[test]
    fn gains_only_is_a_bumpless_retune() {
        let old = embedded();
        let mut new = old.clone();
        new.finger[0].controller.fopid.kp *= 1.1;
        new.finger[0].controller.ac_ppf.rho_inf_mm *= 0.9;
        let d = diff(&old, &new);
        assert_eq!(d.fingers[0].controller, ChangeKind::Bumpless);
        assert_eq!(d.fingers[1].controller, ChangeKind::Unchanged);
        assert_eq!(
            d.fingers[0].controller_keys,
            vec![
                "finger[0].controller.ac_ppf.rho_inf_mm".to_string(),
                "finger[0].controller.fopid.kp".to_string()
            ]
        );
        assert!(d.needs_restart.is_empty());
        assert_eq!(d.retunes().count(), 1);
        assert!(diff(&old, &old).is_empty());
    }

    #[test]
    fn structure_changes_restart_the_controller() {
        let old = embedded();
        for mutate in [
            |c: &mut Config| c.finger[2].controller.fopid.lambda = 0.5,
            |c: &mut Config| {
                c.finger[2].controller.fopid.method =
                    crate::control::FractionalMethod::Gl { memory: 10 }
            },
            |c: &mut Config| c.finger[2].controller.kind = crate::control::ControllerKind::Fopid,
        ] {
            let mut new = old.clone();
            mutate(&mut new);
            new.finger[2].controller.fopid.kp += 1.0;
            let d = diff(&old, &new);
            assert_eq!(d.fingers[2].controller, ChangeKind::Restart, "{d:?}");
        }
    }

    #[test]
    fn rt_link_and_finger_hardware_keys_need_a_restart() {
        let old = embedded();
        let mut new = old.clone();
        new.rt.period_us = 2000;
        new.rt.priority = 60;
        new.rt.cpu = Some(1);
        new.link = LinkSection::Can(CanConfig::default());
        new.finger[1].limits.soft_max_mm = 70.0;
        new.gripper.grip_mm[0] = 40.0;
        new.finger[0].controller.fopid.ki += 0.5;
        let d = diff(&old, &new);
        for key in [
            "rt.period_us",
            "rt.priority",
            "rt.cpu",
            "link.kind",
            "finger[1].limits.soft_max_mm",
        ] {
            assert!(
                d.needs_restart.iter().any(|k| k == key),
                "{key} in {:?}",
                d.needs_restart
            );
        }
        assert_eq!(d.service, vec!["gripper.grip_mm[0]".to_string()]);
        assert_eq!(
            d.fingers[0].controller,
            ChangeKind::Bumpless,
            "the rest still applies"
        );
    }

    #[test]
    fn only_regular_files_are_read_and_a_fifo_does_not_block() {
        let dir = tempfile::tempdir().unwrap();
        // A FIFO nobody writes to: refused at once (a plain open would wait for a writer).
        let fifo = dir.path().join("tpgd.toml");
        nix::unistd::mkfifo(&fifo, nix::sys::stat::Mode::from_bits_truncate(0o600)).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let f = fifo.clone();
        std::thread::spawn(move || {
            let _ = tx.send(read_text(&f).map_err(|e| e.to_string()));
        });
        let got = rx
            .recv_timeout(std::time::Duration::from_secs(5))
            .expect("reading a FIFO blocked");
        let e = got.unwrap_err();
        assert!(e.contains("a FIFO, not a regular file"), "{e}");
        assert!(e.contains("tpgd.toml"), "{e}");
        // /dev/zero would be read until memory runs out.
        let e = read_text(Path::new("/dev/zero")).unwrap_err();
        assert!(
            matches!(
                e,
                ConfigError::NotRegular {
                    kind: "a character device",
                    ..
                }
            ),
            "{e}"
        );
        let e = read_text(dir.path()).unwrap_err();
        assert!(e.to_string().contains("a directory"), "{e}");
        // Start-up reads through the same function.
        assert!(matches!(
            Config::load(Path::new("/dev/zero")),
            Err(ConfigError::NotRegular { .. })
        ));
        // A symlink to a regular file is read (the path is the operator's choice).
        let real = dir.path().join("real.toml");
        std::fs::write(&real, DEFAULT_CONFIG_TOML).unwrap();
        let link = dir.path().join("link.toml");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        assert_eq!(read_text(&link).unwrap(), DEFAULT_CONFIG_TOML);
    }

    #[test]
    fn a_file_over_the_size_limit_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.toml");
        let f = std::fs::File::create(&big).unwrap();
        f.set_len(MAX_CONFIG_BYTES + 1).unwrap();
        let e = read_text(&big).unwrap_err();
        assert!(matches!(e, ConfigError::TooLarge { .. }), "{e}");
        assert!(e.to_string().contains("1048576 byte limit"), "{e}");
        f.set_len(MAX_CONFIG_BYTES).unwrap();
        // At the limit it is read (and fails later, as text: NUL bytes are valid UTF-8).
        assert_eq!(read_text(&big).unwrap().len() as u64, MAX_CONFIG_BYTES);
    }

    #[test]
    fn key_paths_name_keys_as_the_schema_does() {
        let t: toml::Table = "[rt]\nperiod_us = 1000\n[gripper]\ngrip_mm = [1.0, 2.0, 3.0]\n\
                              [[finger]]\nvalve_sign = 1\n[finger.controller.fopid]\nkp = 1.0\n\
                              [[finger]]\n"
            .parse()
            .unwrap();
        let keys: Vec<String> = key_paths(&t).into_iter().collect();
        assert_eq!(
            keys,
            [
                "finger[0].controller.fopid.kp",
                "finger[0].valve_sign",
                "gripper.grip_mm",
                "rt.period_us"
            ]
        );
        let cut: toml::Table = "[rt]\nperiod_us = 1000\n[[finger]]\n".parse().unwrap();
        assert_eq!(
            vanished_keys(&t, &cut),
            [
                "finger[0].controller.fopid.kp",
                "finger[0].valve_sign",
                "gripper.grip_mm"
            ]
        );
        assert!(vanished_keys(&cut, &t).is_empty(), "added keys are fine");
    }

    #[test]
    fn another_variant_is_not_a_dropped_key_but_a_cut_is() {
        let t = |s: &str| s.parse::<toml::Table>().unwrap();
        let old = t(
            "[link]\nkind = \"serial\"\ndevice = \"/dev/ttyACM0\"\nbaud = 921600\n\
                     [[finger]]\n[finger.fopid]\nkp = 1.0\nki = 0.5\n\
                     anti_windup = { back_calculation = { tracking_time_s = 0.1 } }\n\
                     [finger.fopid.method]\ngl = { memory = 1000 }\n",
        );
        // Serial → CAN, GL → Oustaloup, a table value → a plain one: explicit choices.
        let switched = t("[link]\nkind = \"can\"\ninterface = \"can0\"\n\
                          [[finger]]\n[finger.fopid]\nkp = 1.0\nki = 0.5\n\
                          anti_windup = \"conditional\"\n\
                          [finger.fopid.method]\noustaloup = { order_n = 5 }\n");
        assert!(
            vanished_keys(&old, &switched).is_empty(),
            "{:?}",
            vanished_keys(&old, &switched)
        );
        // The same file cut inside [finger.fopid]: ki and what follows are dropped.
        let cut = t(
            "[link]\nkind = \"serial\"\ndevice = \"/dev/ttyACM0\"\nbaud = 921600\n\
                     [[finger]]\n[finger.fopid]\nkp = 1.0\n",
        );
        assert_eq!(
            vanished_keys(&old, &cut),
            [
                "finger[0].fopid.anti_windup.back_calculation.tracking_time_s",
                "finger[0].fopid.ki",
                "finger[0].fopid.method.gl.memory"
            ]
        );
        // The tag itself dropped: reported.
        let no_kind = t("[link]\ndevice = \"/dev/ttyACM0\"\nbaud = 921600\n");
        assert!(vanished_keys(&old, &no_kind).contains(&"link.kind".to_string()));
    }

    #[test]
    fn a_loaded_config_remembers_its_file() {
        let c = Config::load_str(DEFAULT_CONFIG_TOML, "x").unwrap();
        let keys = key_paths(c.file().unwrap());
        assert!(keys.contains("finger[2].controller.fopid.kp"), "{keys:?}");
        assert!(embedded().check("code").unwrap().file().is_none());
    }
}
