//! Commissioning a gripper (issue 12): `tpgctl commission`, from a wired-up gripper to fingers
//! tracking inside their bounds (docs/commissioning.md), the checks, and the orchestration that
//! runs them.

/// Merging a config fragment into the running config file, the diff, the atomic write and the
/// acknowledged reload.
pub mod apply;
/// Sensor and valve checks: the pure analysis of the experiments.
pub mod checks;
