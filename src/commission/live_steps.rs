//! The checks and the identification experiment through the daemon, for [`LiveRig`].

use std::path::Path;

use super::check_live;
use super::checks::FingerCheck;
use super::live::LiveRig;
use super::{Rig as _, StepFailure};
use crate::config::Config;

/// The checks' drives swing about ±`window_half_mm` around the start: a finger closer than this
/// to a soft limit is moved to mid-stroke first, mm (the checks' own margin is half the window
/// plus 1 mm).
fn room_mm(p: &crate::commission::checks::CheckParams) -> f64 {
    0.5 * p.window_half_mm + 2.0
}

/// How long a move to mid-stroke may take before the checks run anyway, s.
const POSITION_TIMEOUT_S: f64 = 5.0;

/// The checks on `finger` ([`check_live::check_fingers`]) with the daemon's config file; with
/// `may_move`, first a closed-loop move to mid-stroke when the finger lacks room for the drives.
pub(super) fn check(
    rig: &mut LiveRig,
    finger: usize,
    may_move: bool,
) -> Result<FingerCheck, StepFailure> {
    let path = rig.config_path()?;
    let config = Config::load(&path)
        .map_err(|e| StepFailure::gripper(format!("the daemon's config: {e}")))?;
    let lim = &config.finger[finger].limits;
    let room = room_mm(&rig.check_params);
    let x = rig.status()?.fingers[finger]
        .position_mm
        .unwrap_or(f64::NAN);
    if may_move && !(x >= lim.soft_min_mm + room && x <= lim.soft_max_mm - room) {
        let mid = 0.5 * (lim.soft_min_mm + lim.soft_max_mm);
        // Refused (not homed with homing.required, a fault): the checks say why they cannot run.
        if rig
            .call(&crate::service::api::Request::Move {
                finger: Some(finger),
                position_mm: mid,
            })
            .is_ok()
        {
            let t0 = std::time::Instant::now();
            while t0.elapsed().as_secs_f64() < POSITION_TIMEOUT_S {
                std::thread::sleep(std::time::Duration::from_millis(50));
                let f = &rig.status()?.fingers[finger];
                let settled = f.position_mm.is_some_and(|p| (p - mid).abs() < 1.0);
                if settled || f.fault.is_some() {
                    break;
                }
            }
        }
    }
    let mut results =
        check_live::check_fingers(rig.socket(), &config, &[finger], &rig.check_params)
            .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
    results
        .pop()
        .ok_or_else(|| StepFailure::finger(finger, "the checks returned no result"))
}

/// The identification experiment on `finger` ([`crate::identify::run`], `tpgctl identify` with
/// its defaults), recorded to `out` (and its `.json` sidecar).
pub(super) fn identify(
    rig: &mut LiveRig,
    finger: usize,
    out: &Path,
) -> Result<String, StepFailure> {
    let opts = crate::identify::IdentifyOptions {
        finger,
        ..Default::default()
    };
    opts.validate()
        .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
    let file = crate::service::outfile::OutputFile::create(out, false)
        .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
    let socket = rig.socket().to_path_buf();
    let mut progress = |_: &str| {};
    let sum = rig
        .runtime()
        .block_on(crate::identify::run(
            &socket,
            &opts,
            file,
            out,
            &mut progress,
        ))
        .map_err(|e| StepFailure::finger(finger, e.to_string()))?;
    Ok(format!(
        "{} rows over {:.1} s of experiment to {}",
        sum.rows,
        sum.experiment_s,
        out.display()
    ))
}
