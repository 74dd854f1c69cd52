//! The checks and the identification experiment on the daemon (WIP: waiting for the runners).

use std::path::Path;

use super::checks::FingerCheck;
use super::live::LiveRig;
use super::StepFailure;

pub(super) fn check(_rig: &mut LiveRig, finger: usize) -> Result<FingerCheck, StepFailure> {
    Err(StepFailure::finger(finger, "WIP"))
}

pub(super) fn identify(_rig: &mut LiveRig, finger: usize, _out: &Path) -> Result<String, StepFailure> {
    Err(StepFailure::finger(finger, "WIP"))
}
