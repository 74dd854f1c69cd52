//! Commissioning a gripper (issue 12): the checks, and the orchestration that runs them.

/// Sensor and valve checks: the pure analysis of the experiments.
pub mod checks;
/// The checks through a running daemon (`tpgctl check`) and the wizard's entry point.
pub mod check_live;
