//! tpgd: real-time position control of a tri-finger pneumatic gripper.
//!
//! This package is the top of the workspace (docs/architecture.md): the configuration, the
//! tokio service side and the daemon's start-up wiring, over the lower crates, which it
//! re-exports under their layer names.

/// `tpgctl commission` (homing, checks, identification, fit, tuning, the applied reload) and the
/// sensor and valve checks of `tpgctl check`.
pub mod commission;
/// The TOML configuration schema, its validation and the reload diff.
pub mod config;
/// Start-up and shutdown of the daemon: RT thread, service runtime, systemd, extension points.
pub mod daemon;
/// `tpgd --demo`: the guided grip / release / step run, and a run's own record of samples and
/// metrics (`--samples-csv`, `--metrics-json`).
pub mod demo;
/// `tpgctl identify`: the identification experiment through the running daemon (issue 12).
pub mod identify;
/// Where the log goes: natively to the journal under systemd, plain text elsewhere.
pub mod logging;
/// Non-real-time service side: API, reload, recorder, systemd notification.
pub mod service;
/// `tpgd --trajectory SPEC`: the parser of the reference every finger starts at the first cycle.
pub mod trajectory;

/// The control law (ACRPPC-FOPID and its baselines), references and metrics.
pub use tpg_control as control;
/// Conversions between raw MCU codes and mm / kPa / volts, shared by the simulator and the host.
pub use tpg_control::calibration;
/// One finger: calibration, safety limits, reference and controller behind a state machine; pure.
pub use tpg_control::finger;
/// Transports to the MCU (serial, SocketCAN, in-memory).
pub use tpg_link as link;
/// The wire protocol with the MCU (no I/O, no allocation).
pub use tpg_protocol as protocol;
/// The real-time side: set-up, periodic clock, histograms, the engine and its channels.
pub use tpg_rt as rt;
/// The simulated finger, the MCU emulator and the offline lab.
pub use tpg_sim as sim;
