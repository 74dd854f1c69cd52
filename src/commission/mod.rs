//! `tpgctl commission`: from a wired-up gripper to fingers tracking inside their bounds
//! (docs/commissioning.md).

/// Merging a config fragment into the running config file, the diff, the atomic write and the
/// acknowledged reload.
pub mod apply;
