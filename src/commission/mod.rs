//! Commissioning a gripper (issue 12): the checks, and the orchestration that runs them.

/// The checks through a running daemon (`tpgctl check`) and the wizard's entry point.
pub mod check_live;
/// Sensor and valve checks: the pure analysis of the experiments.
pub mod checks;
